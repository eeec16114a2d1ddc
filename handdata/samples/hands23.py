"""Writes Hands23 detector output for a handdata dataset, in the detector's real format, for tests and the demo.

The layout is demo.py's (formats/visor_hands23_ego4d.md §2.5; a real example is in ../shared/real/hands23_demo):
result.json with one entry per image (named as `export-images` names it, the detector's usual input), every
number a string, JSON null for absent boxes and score maps and the string "None" for absent scores and touch;
masks/2_{hand_id}_{stem}.png, 3-channel 0/255 at the image's size. Detections follow the rows' ground truth
(box jittered a little, the mask where there is one, else the box filled) with seeded grasp classes and scores;
a row without ground truth gets one detection per side at a seeded box; every fifth image also gets a spurious
detection, so that some detections are left unassigned.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import masks
from handdata.core.file_names import export_names
from handdata.labels.layer import read_frame_columns
from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.dataset.manifest import read_manifest

RESULT_GRASP_NAMES = ("NP-Palm", "NP-Fin", "Pow-Pris", "Pre-Pris", "Pow-Circ", "Pre-Circ", "Later", "Other")
CONTACTS = ("no_contact", "object_contact", "self_contact", "other_person_contact")


@dataclass
class Hands23Sample:
    result: Path
    masks: Path
    truth: dict[tuple[str, str], dict] = field(default_factory=dict)  # (sample_id, side) -> the detection written


def _text(x: float, digits: int = 4) -> str:
    return str(round(float(x), digits))


def write_hands23_result(dataset: str | Path, out: str | Path, seed: int = 0) -> Hands23Sample:
    dataset, out = Path(dataset), Path(out)
    rng = np.random.default_rng(seed)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    sample = Hands23Sample(out / "result.json", out / "masks")
    manifest = read_manifest(dataset)
    tables = [t for _, _, t in read_frame_columns(dataset, manifest)]
    ids = [i for t in tables for i in t.column("sample_id").to_pylist()]
    names = export_names(ids)
    images = []
    row = 0
    for table in tables:
        for k in range(table.num_rows):
            sample_id = ids[row]
            row += 1
            w, h = table.column("image_width")[k].as_py(), table.column("image_height")[k].as_py()
            file_name = f"{names[sample_id]}.jpg"
            predictions = []
            for side in SIDES:
                valid = table.column(f"{side}_valid")[k].as_py()
                box = fixed_list_to_numpy(table.column(f"{side}_bbox").slice(k, 1))[0]
                rle = table.column(f"{side}_mask")[k].as_py()
                if valid and np.isfinite(box).all():
                    box = box + rng.normal(0, 2, 4)
                elif valid or table.column("dataset")[k].as_py() != "ego4d":
                    continue  # a hand the detector misses, or none there
                else:
                    x, y = rng.uniform(0.1, 0.6) * w, rng.uniform(0.1, 0.6) * h
                    box = np.array([x, y, x + 0.25 * w, y + 0.3 * h])
                box = np.clip(box, 0, [w - 1, h - 1, w - 1, h - 1])
                predictions.append(_prediction(len(predictions), side, box, rng))
                mask = masks.decode(rle) if rle is not None else _box_mask(box, w, h)
                _write_mask(out / "masks" / f"2_{predictions[-1]['hand_id']}_{names[sample_id]}.png", mask)
                sample.truth[(sample_id, side)] = predictions[-1]
            if row % 5 == 0:  # a spurious detection: a small box in a corner, never the best match
                predictions.append(_prediction(len(predictions), "right", np.array([0, 0, 0.05 * w, 0.05 * h]), rng))
            images.append({"file_name": file_name, "predictions": predictions})
    sample.result.write_text(json.dumps({"save_dir": f"{out}/", "images": images}, indent=1))
    return sample


def _prediction(hand_id: int, side: str, box: np.ndarray, rng: np.random.Generator) -> dict:
    logits = rng.normal(0, 2, 8)
    exp = np.array([math.exp(v) for v in logits])  # libm's: numpy's float64 exp differs with AVX-512 (core/linalg.py)
    scores = exp / exp.sum()
    grasp = int(np.argmax(scores))
    in_contact = rng.random() < 0.6
    return {
        "hand_id": hand_id, "hand_bbox": [str(float(v)) for v in box],
        "contact_state": CONTACTS[1] if in_contact else CONTACTS[0], "hand_side": f"{side}_hand",
        "obj_bbox": [str(float(v)) for v in box + 10] if in_contact else None,
        "obj_touch": "tool_,_held" if in_contact else "None",
        "obj_touch_scores": {"tool_,_held": "0.9"} if in_contact else None, "second_obj_bbox": None,
        "grasp": RESULT_GRASP_NAMES[grasp],
        "grasp_scores": {name: _text(s) for name, s in zip(RESULT_GRASP_NAMES, scores)},
        "hand_pred_score": _text(rng.uniform(0.7, 1.0), 2),
        "obj_pred_score": _text(rng.uniform(0.5, 1.0), 2) if in_contact else "None", "sec_obj_pred_score": "None",
    }


def _box_mask(box: np.ndarray, w: int, h: int) -> np.ndarray:
    mask = np.zeros((h, w), np.uint8)
    x0, y0, x1, y1 = np.round(box).astype(int)
    mask[max(y0, 0) : y1, max(x0, 0) : x1] = 1
    return mask


def _write_mask(path: Path, mask: np.ndarray) -> None:
    """As demo.py writes them: 3 channels, 0 / 255."""
    cv2.imwrite(str(path), np.repeat((mask > 0)[:, :, None].astype(np.uint8) * 255, 3, axis=2))

