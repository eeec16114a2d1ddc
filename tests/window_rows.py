"""The rows a temporal window should hold, computed by pandas (independent of the loaders that tests check)."""

from __future__ import annotations

import numpy as np


def window_rows(table, offsets) -> dict[int, tuple[list[int], list[bool]]]:
    """Each row's window: rows of its (sequence, camera) sorted by frame, clamped at both ends, and which are pads."""
    frame = table.select(["sequence", "camera", "frame"]).to_pandas()
    frame["row"] = np.arange(len(frame))
    out = {}
    for _, group in frame.sort_values(["sequence", "camera", "frame", "row"]).groupby(["sequence", "camera"]):
        order = group["row"].tolist()
        for p, row in enumerate(order):
            wanted = [p + o for o in offsets]
            out[row] = ([order[min(max(w, 0), len(order) - 1)] for w in wanted],
                        [not 0 <= w < len(order) for w in wanted])
    return out
