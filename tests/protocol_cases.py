"""Fixed predictions for the dexycb and ho3d protocols' parity tests, made from a converted dataset's ground truth by
a formula (no state): the same arrays were scored by the official scorers out of tree (test_protocols_hands3d.py).

Each hand gets one of the edge cases of the formats by its index (DexYCB's `dexycb_index`, HO-3D's `list_index`):
1 cm noise; 10 cm off (absolute errors past the AUC's range); mirrored in x (Procrustes may reflect); scaled 1.2
about the wrist; rotated 30 degrees about z; all zeros (HO-3D's zero predictor: align_sc_tr's s = 0 branch);
5 mm noise. Rows with no labelled hand (DexYCB's -1 frame) get a hand anyway: both scorers ignore it.
"""

from __future__ import annotations

import json
import math

import numpy as np

import handdata
from handdata.evaluation import write_predictions
from handdata.core.schema import SIDES, fixed_list_to_numpy


def _case(gt: np.ndarray, index: int) -> np.ndarray:
    rng = np.random.default_rng(1000 + index)
    noise = rng.normal(0.0, 1.0, gt.shape)
    kind = index % 7
    if kind == 0:
        return gt + 0.01 * noise
    if kind == 1:
        return gt + 0.03 * noise + np.array([0.1, 0.0, 0.0])
    if kind == 2:
        centre = gt.mean(0)
        return (gt - centre) * np.array([-1.0, 1.0, 1.0]) + centre + 0.005 * noise
    if kind == 3:
        return (gt - gt[:1]) * 1.2 + gt[:1] + 0.004 * noise
    if kind == 4:
        c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
        centre = gt.mean(0)
        d = gt - centre
        return np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], -1) + centre
    if kind == 5:
        return np.zeros_like(gt)
    return gt + 0.005 * noise


def _predictions(dataset, path, key: str, drop=()) -> str:
    table = handdata.open(dataset).to_table(columns=["sample_id", "meta"] + [f"{s}_{c}" for s in SIDES
                                                                             for c in ("valid", "joints_3d")])
    n = table.num_rows
    out = {side: np.full((n, 21, 3), np.nan) for side in SIDES}
    valid = {s: np.array(table.column(f"{s}_valid").to_pylist()) for s in SIDES}
    joints = {s: fixed_list_to_numpy(table.column(f"{s}_joints_3d")) for s in SIDES}
    for i, meta in enumerate(table.column("meta").to_pylist()):
        index = json.loads(meta)[key]
        if index in drop:
            continue
        sides = [s for s in SIDES if valid[s][i]] or ["right"]
        for side in sides:
            gt = joints[side][i].astype(np.float64)
            if not np.isfinite(gt).all():  # no labelled hand: any hand
                gt = np.random.default_rng(index).normal(0, 0.05, (21, 3)) + np.array([0.0, 0.0, 0.5])
            out[side][i] = _case(gt, index)
    write_predictions(path, table.column("sample_id").to_pylist(), right_joints_3d=out["right"],
                               left_joints_3d=out["left"])
    return str(path)


def dexycb_predictions(dataset, path, drop=()) -> str:
    return _predictions(dataset, path, "dexycb_index", drop)


def ho3d_predictions(dataset, path, drop=()) -> str:
    return _predictions(dataset, path, "list_index", drop)
