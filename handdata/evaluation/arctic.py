"""The `arctic` protocol: ARCTIC's pose metrics that need joints only (zc-alexfan/arctic@49f3eb4b,
src/utils/eval_modules.py:96-174, scripts_method/evaluate_metrics.py:52-62).

- mpjpe.ra (mpjpe/ra/h): per hand the mean over its 21 joints of || (P_j - P_0) - (G_j - G_0) ||, NaN unless the
  hand is valid (right_valid x is_valid: handdata's `{side}_valid` for ARCTIC); per frame the nanmean of the two
  hands; x 1000 (mm);
- mrrpe (mrrpe/r/l): frames with both hands valid, || (P_l0 - P_r0) - (G_l0 - G_r0) ||, mm;
- one np.nanmean over every frame of the split: frame-weighted, not a mean of per-sequence means.
The object metrics (AAE, success rate, CDev, MDev, MRRPE r/o) need the object's pose and mesh: not here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol
from handdata.evaluation.wildhands import _nanmean_pair

MM = 1000.0


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    roots = {}
    for side, s in (("right", "r"), ("left", "l")):
        hand = batch.hands[side]
        pred = batch.pred[(side, "3d")]
        predicted = np.isfinite(pred).all((1, 2))
        valid = hand.present & np.isfinite(hand.joints_3d).all((1, 2))
        error = metrics.joint_errors(pred - pred[:, :1], hand.joints_3d - hand.joints_3d[:, :1]).mean(1) * MM
        out[f"ra_{s}"] = np.where(valid & predicted, error, np.nan)
        out[f"valid_{s}"], out[f"missing_{s}"] = valid, valid & ~predicted
        roots[s] = (hand.joints_3d[:, 0], pred[:, 0])
    both = out["valid_r"] & out["valid_l"]
    with np.errstate(invalid="ignore"):
        mrrpe = np.linalg.norm((roots["l"][1] - roots["r"][1]) - (roots["l"][0] - roots["r"][0]), axis=1) * MM
    out["mrrpe"] = np.where(both, mrrpe, np.nan)
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    return {"metrics": {"mpjpe/ra/h": metrics.nanmean(_nanmean_pair(v["ra_r"], v["ra_l"])[rows]),
                        "mrrpe/r/l": metrics.nanmean(v["mrrpe"][rows])},
            "counts": {"frames": int(rows.sum()), "frames_scored": int(np.isfinite(_nanmean_pair(v["ra_r"], v["ra_l"])[rows]).sum()),
                       "frames_mrrpe": int(np.isfinite(v["mrrpe"][rows]).sum()),
                       "hands_missing": int((v["missing_r"] & rows).sum() + (v["missing_l"] & rows).sum())}}


PROTOCOL = Protocol(
    name="arctic",
    title="ARCTIC's MPJPE-RA and MRRPE (hands), frame-weighted over the split",
    source="zc-alexfan/arctic@49f3eb4b src/utils/eval_modules.py:96-174, scripts_method/evaluate_metrics.py:52-62",
    choices={"root": "joint 0 (the wrist) of prediction and GT", "alignment": "none",
             "joints": "all 21 joints of a valid hand", "hand_validity": "right_valid x is_valid",
             "averaging": "per hand over joints, per frame over the valid hands (nanmean), then over frames "
                          "(np.nanmean: frame-weighted)",
             "2d_normaliser": "-", "quantisation": "none", "missing_hands": "left out and counted",
             "units": "mm"},
    headline=(("MPJPE-RA mm", ("mpjpe/ra/h",)), ("MRRPE mm", ("mrrpe/r/l",))),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d"}),
    rows=rows, reduce=reduce,
    departs=("only the hand metrics: the object metrics need the object's predicted pose and mesh",),
    quoted_by="the ARCTIC leaderboard's MR tasks and the papers reporting ARCTIC hand MPJPE",
)
