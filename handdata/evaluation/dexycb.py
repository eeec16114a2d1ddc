"""The `dexycb` protocol: dex-ycb-toolkit's HPE scores (NVlabs/dex-ycb-toolkit@64551b0 dex_ycb_toolkit/hpe_eval.py:
62-77, 154-174; the FreiHAND fork it pins, ywchao/freihand@b48ca4e eval.py:70-93 align_w_scale, utils/eval_util.py).

Samples: every row of a DexYCB split whose hand is labelled (joint_3d not all -1: the converter's valid hand),
all 21 joints weighted 1 (`vis = ones`, hpe_eval.py:162), in millimetres (hpe_eval.py:75). Three alignments:
absolute (camera frame), root-relative (both minus their joint 0, the wrist, hpe_eval.py:166) and Procrustes
(FreiHAND's align_w_scale on the mm coordinates: unit-norm scaling + 1e-8, orthogonal Procrustes (a reflection may
be chosen), the singular values' sum as scale). EvalUtil: per keypoint the mean error and the AUC of its PCK curve
over linspace(0, 50, 100) mm, then the mean over keypoints (hpe_eval.py:24-26, 169-174). The keypoint order does
not change a mean over keypoints, so mano21 rows give the toolkit's numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.core.schema import SIDES
from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol

MM = 1000.0
THRESHOLDS_MM = np.linspace(0.0, 50.0, 100)  # _AUC_VAL_MIN, _AUC_VAL_MAX, _AUC_STEPS
ALIGNMENTS = ("absolute", "root_relative", "procrustes")


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    for side in SIDES:
        hand = batch.hands[side]
        gt, pred = hand.joints_3d * MM, batch.pred[(side, "3d")] * MM
        sample = hand.present & hand.joints_valid.all(1) & np.isfinite(gt).all((1, 2))
        scored = sample & np.isfinite(pred).all((1, 2))
        weights = np.repeat(scored[:, None], gt.shape[1], 1)
        errors = {"absolute": metrics.joint_errors(pred, gt),
                  "root_relative": metrics.joint_errors(pred - pred[:, :1], gt - gt[:, :1]),
                  "procrustes": metrics.joint_errors(metrics.freihand_align(gt, pred, weights), gt)}
        for name, value in errors.items():
            out[f"{side}_{name}"] = np.where(scored[:, None], value, np.nan)
        out[f"{side}_missing"] = sample & ~scored
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    out = {}
    for name in ALIGNMENTS:
        errors = np.concatenate([v[f"{s}_{name}"][rows] for s in SIDES])
        m = metrics.per_keypoint(errors, np.isfinite(errors), THRESHOLDS_MM)
        out[name] = {"mpjpe_mm": m["mean"], "auc": m["auc"]}
    samples = int(sum(np.isfinite(v[f"{s}_absolute"][rows]).all(1).sum() for s in SIDES))
    return {"metrics": out, "counts": {"samples": samples,
                                       "hands_missing": int(sum((v[f"{s}_missing"] & rows).sum() for s in SIDES))}}


PROTOCOL = Protocol(
    name="dexycb",
    title="DexYCB's HPE scores: absolute, root-relative and Procrustes MPJPE (mm) and AUC",
    source="NVlabs/dex-ycb-toolkit@64551b0 dex_ycb_toolkit/hpe_eval.py:62-77, 154-174; ywchao/freihand@b48ca4e "
           "eval.py:70-93, utils/eval_util.py:53-94",
    choices={"root": "absolute: none; root-relative: joint 0 (the wrist) of each; Procrustes: FreiHAND's",
             "alignment": "none / wrist / align_w_scale (unit-norm + orthogonal Procrustes, reflections allowed, "
                          "+ scale), in mm",
             "joints": "all 21 of every labelled hand (vis = ones)",
             "averaging": "per keypoint over samples (mean, PCK AUC), then the mean over keypoints",
             "2d_normaliser": "-", "quantisation": "none", "missing_hands": "left out and counted",
             "units": "mm; AUC over linspace(0, 50, 100) mm"},
    headline=(("MPJPE mm", ("absolute", "mpjpe_mm")), ("RR MPJPE mm", ("root_relative", "mpjpe_mm")),
              ("PA MPJPE mm", ("procrustes", "mpjpe_mm")), ("PA AUC", ("procrustes", "auc"))),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d", "joints_valid"}),
    rows=rows, reduce=reduce, datasets=("dexycb",),
    departs=("a labelled hand without a prediction is left out and counted: the toolkit asserts every sample of "
             "the split has a line (hpe_eval.py:161); `handdata submit dexycb` refuses such predictions",),
    quoted_by="DexYCB (CVPR 2021) and the papers reporting its s0 test split (HaMeR, WiLoR, HandOccNet, ...)",
)
