"""The `freihand` protocol: FreiHAND's keypoint scores (lmb-freiburg/freihand@5ea4ab97, eval.py:71-94, 222-284,
utils/eval_util.py:4-94).

- unaligned: || P - G || in the camera frame, absolute (no root subtraction);
- aligned: the prediction mapped onto the GT by align_w_scale: both centred and scaled to unit norm (+ 1e-8),
  scipy's orthogonal_procrustes (a reflection may be chosen), the singular values' sum as scale;
- EvalUtil: per keypoint the mean and the median error and the AUC of its PCK curve over 100 thresholds 0-50 mm;
  each the mean over keypoints; reported as scores.txt does, errors in cm.
FreiHAND feeds every keypoint as visible and aligns on all 21 (eval.py:224-228, 244, 253-257); on a dataset with
invalid joints only the valid ones are fed and used for the alignment (a departure: FreiHAND's GT has all 21).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol
from handdata.core.schema import SIDES

THRESHOLDS_M = np.linspace(0.0, 0.05, 100)  # get_measures(0.0, 0.05, 100)
CM = 100.0


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    for side in SIDES:
        hand = batch.hands[side]
        pred = batch.pred[(side, "3d")]
        valid = hand.joints_valid & np.isfinite(hand.joints_3d).all(-1) & np.isfinite(pred).all((1, 2))[:, None]
        out[f"{side}_raw"] = np.where(valid, metrics.joint_errors(pred, hand.joints_3d), np.nan)
        aligned = metrics.freihand_align(hand.joints_3d, pred, valid)
        out[f"{side}_aligned"] = np.where(valid, metrics.joint_errors(aligned, hand.joints_3d), np.nan)
        out[f"{side}_missing"] = (hand.joints_valid & np.isfinite(hand.joints_3d).all(-1)).any(1) & \
            ~np.isfinite(pred).all((1, 2))
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    out = {}
    for key, name in (("raw", "xyz"), ("aligned", "xyz_al")):
        errors = np.concatenate([v[f"{s}_{key}"][rows] for s in SIDES])
        m = metrics.per_keypoint(errors, np.isfinite(errors), THRESHOLDS_M)
        out[f"{name}_mean3d_cm"] = None if m["mean"] is None else m["mean"] * CM
        out[f"{name}_median3d_cm"] = None if m["median"] is None else m["median"] * CM
        out[f"{name}_auc3d"] = m["auc"]
    hands = int(sum(np.isfinite(v[f"{s}_raw"][rows]).any(1).sum() for s in SIDES))
    return {"metrics": out, "counts": {"hands": hands, "hands_missing": int(sum((v[f"{s}_missing"] & rows).sum()
                                                                                for s in SIDES))}}


PROTOCOL = Protocol(
    name="freihand",
    title="FreiHAND's keypoint error and AUC, unaligned and aligned",
    source="lmb-freiburg/freihand@5ea4ab97 eval.py:71-94, 222-284; utils/eval_util.py:4-94",
    choices={"root": "none: absolute camera-frame keypoints (unaligned)",
             "alignment": "aligned: unit-norm scaling + orthogonal Procrustes (reflections allowed) + scale",
             "joints": "every keypoint (here: the valid ones)",
             "averaging": "per keypoint over hands (mean, median, AUC), then over keypoints",
             "2d_normaliser": "-", "quantisation": "none", "missing_hands": "left out and counted",
             "units": "cm (errors), AUC over 0-50 mm in 100 steps"},
    headline=(("KP err cm", ("xyz_mean3d_cm",)), ("AUC", ("xyz_auc3d",)),
              ("KP err aligned cm", ("xyz_al_mean3d_cm",)), ("AUC aligned", ("xyz_al_auc3d",))),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d", "joints_valid"}),
    rows=rows, reduce=reduce,
    departs=("only a hand's valid joints are fed to EvalUtil and used for the alignment: FreiHAND feeds all 21 as "
             "visible and aligns on all 21 (eval.py:224-228, 244, 253-257), its GT having every joint; on a dataset "
             "whose hands all have 21 valid joints the two are the same",),
    quoted_by="FreiHAND (ICCV 2019) and every paper on its Codalab leaderboard (aligned numbers)",
)
