"""`handdata preview`: a contact sheet of a dataset's rows with what it knows drawn over each image.

Rows are taken evenly over the dataset (the same ones every time). Each tile keeps its image's aspect: tiles are
packed in rows of a common height, each row scaled to the sheet's width (no letterbox bars). Drawn per hand: the
GT box, the 2D joints and bones (a filled dot a valid joint, a ring an invalid one, a cross an occluded one), the
mask outline; per label layer, in that layer's colour, its detection box (dashed), its mask outline and its grasp
class. Under each tile, its sample_id; above the sheet, a legend. A JSON beside the image (X.json for X.png)
lists each tile's place and sample_id (for tests and tools); a file there that is not an earlier preview's list
is never replaced.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from handdata.core import masks
from handdata.core.joints import SKELETON_EDGES
from handdata.core.schema import SIDES
from handdata.io.atomic import check_output, check_owned, json_bytes, replacing
from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import read_json

SIDE_COLOURS = {"right": (0, 140, 255), "left": (255, 200, 0)}  # BGR: orange right, cyan left
LAYER_COLOURS = [(80, 220, 80), (220, 80, 220), (80, 80, 240), (240, 240, 80)]  # BGR, one per layer in order
GRASP_NAMES = ("NP-Palm", "NP-Fin", "Pow-Pris", "Pre-Pris", "Pow-Circ", "Pre-Circ", "Lat", "Other")
CAPTION = 22  # px under each tile for its sample_id
LEGEND = 34  # px above the sheet
TILES_FORMAT = "handdata-preview-tiles"  # the tile list's "format": what makes it a preview's own file


@dataclass
class PreviewSummary:
    path: Path
    tiles: list[dict]  # {"sample_id", "box": [x0, y0, x1, y1] of the image part of the tile in the sheet}


def preview(dataset: str | Path, out: str | Path, n: int = 16, layers: Sequence[str] = (), width: int = 1600,
            row_height: int = 300) -> PreviewSummary:
    """Write the contact sheet of `n` rows of `dataset` (with its label `layers`) to `out` (.png or .jpg)."""
    from handdata.dataset.open import Dataset

    out = Path(out)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise HanddataError(out, None, "give a .png or .jpg file")
    check_output(out)  # before the work: no link, no folder, no file on the way; the tile list beside it ours
    tiles_json = check_owned(out.with_suffix(".json"), _earlier_tiles, "an earlier preview's tile list")
    data = Dataset(dataset, layers=list(layers), decode=False)
    if not len(data):
        raise HanddataError(dataset, None, "has no rows to preview")
    picks = np.unique(np.linspace(0, len(data) - 1, min(n, len(data))).round().astype(int))
    tiles = [(_tile(data, int(i), list(layers), row_height), data[int(i)]["sample_id"]) for i in picks]
    sheet, placed = _pack(tiles, width, row_height)
    sheet = np.vstack([_legend(width, list(layers)), sheet])
    for tile in placed:
        tile["box"][1] += LEGEND
        tile["box"][3] += LEGEND
    ok, encoded = cv2.imencode(out.suffix.lower(), sheet)
    if not ok:
        raise HanddataError(out, None, "could not encode the sheet")
    listing = {"format": TILES_FORMAT, "dataset": str(dataset), "layers": list(layers), "tiles": placed}
    with replacing({out: encoded.tobytes(), tiles_json: json_bytes(listing)}, parents=True):
        pass
    return PreviewSummary(out, placed)


def _earlier_tiles(path: Path) -> bool:
    """Whether `path` is the tile list a preview wrote (with its format, or, before it had one, its three keys)."""
    try:
        value = read_json(path)
    except HanddataError:
        return False
    return isinstance(value, dict) and (value.get("format") == TILES_FORMAT or set(value) == {"dataset", "layers",
                                                                                              "tiles"})


def _tile(data, i: int, layers: list[str], height: int) -> np.ndarray:
    """Row i at about the sheet's row height, drawn at that size (marks stay legible whatever the image's)."""
    row = data[i]
    image = data.image(row["image"])[:, :, ::-1]  # BGR for drawing
    scale = 1.25 * height / image.shape[0]
    image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    thick = 2
    for side in SIDES:
        colour = SIDE_COLOURS[side]
        if row.get(f"{side}_mask") is not None:
            _outline(image, row[f"{side}_mask"], colour, thick)
        if not row[f"{side}_valid"]:
            continue
        if row.get(f"{side}_bbox") is not None:
            x0, y0, x1, y1 = (np.asarray(row[f"{side}_bbox"]) * scale).round().astype(int)
            cv2.rectangle(image, (x0, y0), (x1, y1), colour, thick)
        uv = np.asarray(row[f"{side}_joints_2d"], np.float64) * scale
        valid = np.asarray(row[f"{side}_joints_valid"], bool)
        occluded = row.get(f"{side}_joints_occluded")
        for a, b in SKELETON_EDGES:
            if valid[a] and valid[b] and np.isfinite(uv[[a, b]]).all():
                cv2.line(image, _pt(uv[a]), _pt(uv[b]), colour, thick, cv2.LINE_AA)
        for j, point in enumerate(uv):
            if not np.isfinite(point).all():
                continue
            if occluded is not None and occluded[j] == 1:  # 1 occluded, 0 not, -1 no label
                r = 3 * thick
                cv2.line(image, _pt(point - r), _pt(point + r), colour, thick)
                cv2.line(image, _pt(point + [r, -r]), _pt(point + [-r, r]), colour, thick)
            cv2.circle(image, _pt(point), 3 * thick, colour, -1 if valid[j] else thick, cv2.LINE_AA)
    for k, layer in enumerate(layers):
        colour = LAYER_COLOURS[k % len(LAYER_COLOURS)]
        for side in SIDES:
            box = row.get(f"{side}_det_bbox")
            if box is not None:
                _dashed_box(image, np.asarray(box) * scale, colour, thick)
                grasp = row.get(f"{side}_grasp")
                if grasp is not None and 0 <= grasp < len(GRASP_NAMES):
                    x0, y0 = (np.asarray(box[:2]) * scale).astype(int)
                    cv2.putText(image, f"{side[0].upper()} {GRASP_NAMES[grasp]}", (x0, max(12, y0 - 4)),
                                cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thick, colour, thick, cv2.LINE_AA)
            if row.get(f"{side}_det_mask") is not None:
                _outline(image, row[f"{side}_det_mask"], colour, thick)
    return image


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def _outline(image: np.ndarray, rle: dict, colour, thick: int) -> None:
    mask = cv2.resize(masks.decode(rle), (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(image, contours, -1, colour, thick)


def _dashed_box(image: np.ndarray, box: np.ndarray, colour, thick: int, dash: int = 8) -> None:
    x0, y0, x1, y1 = box.round().astype(int)
    for (ax, ay), (bx, by) in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        length = max(abs(bx - ax), abs(by - ay), 1)
        for t in range(0, length, 2 * dash):
            s, e = t / length, min(t + dash, length) / length
            cv2.line(image, (int(ax + (bx - ax) * s), int(ay + (by - ay) * s)),
                     (int(ax + (bx - ax) * e), int(ay + (by - ay) * e)), colour, thick)


def _pack(tiles: list[tuple[np.ndarray, str]], width: int, row_height: int) -> tuple[np.ndarray, list[dict]]:
    """Rows of tiles at a common height, each row scaled to `width` (its images' aspects kept, no bars)."""
    rows, current, current_width = [], [], 0.0
    for image, sample_id in tiles:
        w = image.shape[1] * row_height / image.shape[0]
        current.append((image, sample_id, w))
        current_width += w
        if current_width >= width:
            rows.append(current)
            current, current_width = [], 0.0
    if current:
        rows.append(current)
    bands, placed, y = [], [], 0
    for k, row in enumerate(rows):
        total = sum(w for _, _, w in row)
        last_short = k == len(rows) - 1 and total < width
        scale = 1.0 if last_short else width / total  # a short last row keeps its height (no stretching)
        h = max(1, int(round(row_height * scale)))
        parts, x = [], 0
        for image, sample_id, w in row:
            tile_w = max(1, int(round(w * scale)))
            part = cv2.resize(image, (tile_w, h), interpolation=cv2.INTER_AREA)
            caption = np.full((CAPTION, tile_w, 3), 32, np.uint8)
            cv2.putText(caption, sample_id, (4, CAPTION - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (235, 235, 235), 1,
                        cv2.LINE_AA)
            parts.append(np.vstack([part, caption]))
            placed.append({"sample_id": sample_id, "box": [x, y, x + tile_w, y + h]})
            x += tile_w
        band = np.hstack(parts)
        if band.shape[1] < width:
            band = np.hstack([band, np.full((band.shape[0], width - band.shape[1], 3), 32, np.uint8)])
        bands.append(band[:, :width])
        y += h + CAPTION
    return np.vstack(bands), placed


def _legend(width: int, layers: list[str]) -> np.ndarray:
    band = np.full((LEGEND, width, 3), 245, np.uint8)
    x = 8
    items = [(SIDE_COLOURS["right"], "right hand"), (SIDE_COLOURS["left"], "left hand")]
    items += [(LAYER_COLOURS[k % len(LAYER_COLOURS)], f"layer {name} (dashed: detection)") for k, name in enumerate(layers)]
    for colour, text in items:
        cv2.rectangle(band, (x, 10), (x + 14, 24), colour, -1)
        cv2.putText(band, text, (x + 20, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        x += 28 + 8 * len(text)
    note = "dot: valid joint  ring: invalid  cross: occluded  line: box, mask outline"
    cv2.putText(band, note, (x + 10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return band
