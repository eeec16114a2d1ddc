"""Writes WildHands' pseudo-label files for a handdata dataset, in their released layout, for tests and the demo.

grasp_visor_train.pkl: {image name: {"right_bbox": (x0, y0, x1, y1) | None, "left_bbox": ..., "right_grasp": str |
None, "left_grasp": ...}} (a pickled dict); visor_pred_masks_train.npz: {image name: H x W x 3 uint8} with channel 0
255 on the right hand and 127 on the left (formats/arctic_and_wildhands.md §8.6-8.7). Keys are the rows' image base
names, as WildHands' files name VISOR frames. Boxes and masks follow the rows' ground truth; grasps are seeded.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from handdata import masks
from handdata.labels.layer import read_frame_columns
from handdata.samples.hands23 import RESULT_GRASP_NAMES
from handdata.schema import fixed_list_to_numpy
from handdata.shards import read_manifest


@dataclass
class WildHandsSample:
    grasp: Path
    masks: Path
    entries: dict[str, dict] = field(default_factory=dict)


def write_wildhands_files(dataset: str | Path, out: str | Path, seed: int = 0) -> WildHandsSample:
    dataset, out = Path(dataset), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    sample = WildHandsSample(out / "grasp_visor_train.pkl", out / "visor_pred_masks_train.npz")
    arrays = {}
    for _, _, table in read_frame_columns(dataset, read_manifest(dataset)):
        for k in range(table.num_rows):
            key = PurePosixPath(table.column("image_path")[k].as_py()).name
            w, h = table.column("image_width")[k].as_py(), table.column("image_height")[k].as_py()
            entry, mask = {}, np.zeros((h, w, 3), np.uint8)
            for side, value in (("left", 127), ("right", 255)):  # right drawn last: it wins where they touch
                box = fixed_list_to_numpy(table.column(f"{side}_bbox").slice(k, 1))[0]
                valid = table.column(f"{side}_valid")[k].as_py() and np.isfinite(box).all()
                entry[f"{side}_bbox"] = tuple(float(v) for v in box) if valid else None
                entry[f"{side}_grasp"] = (RESULT_GRASP_NAMES[int(rng.integers(8))] if rng.random() < 0.85 else None
                                          ) if valid else None
                rle = table.column(f"{side}_mask")[k].as_py()
                if valid and rle is not None:
                    mask[masks.decode(rle) > 0, 0] = value
            sample.entries[key] = entry
            arrays[key] = mask
    sample.grasp.write_bytes(pickle.dumps(sample.entries, protocol=4))
    np.savez_compressed(sample.masks, **arrays)
    return sample
