"""The `hamer` protocol: HaMeR's 2D PCK on HInt (geopavlakos/hamer@3a01849f, hamer/utils/pose_utils.py:283-322,
eval.py:57-63).

A keypoint of a hand counts where the GT marks it valid (confidence > 0.5: handdata's 2D validity). It is correct
when || p - g || <= thr x the hand box's longer side (the un-expanded box: box_size / bbox_expand_factor,
pose_utils.py:338-341; handdata's `{side}_bbox`), thr in 0.05, 0.1, 0.15, in the image's pixels. PCK per keypoint
over all hands (correct / valid), then `kpAvg` the unweighted mean over the 21 keypoints; keypoints are numbered
as HaMeR numbers them (the OpenPose order). Subsets: ALL; VIS and OCC (the valid keypoints not labelled occluded,
and those labelled occluded) where the dataset has HInt's occlusion labels. A keypoint with no valid instance is
reported as missing and left out of kpAvg (the official mean is NaN then).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol
from handdata.core.joints import MANO21_TO_OPENPOSE21
from handdata.core.schema import SIDES

THRESHOLDS = (0.05, 0.1, 0.15)
NOT_SCORED = metrics.NOT_SCORED


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    for side in SIDES:
        hand = batch.hands[side]
        pred = batch.pred[(side, "2d")]
        with np.errstate(invalid="ignore"):
            dist = np.linalg.norm(pred - hand.joints_2d, axis=-1)[:, MANO21_TO_OPENPOSE21]  # HaMeR's order
        scale = np.maximum(hand.bbox[:, 2] - hand.bbox[:, 0], hand.bbox[:, 3] - hand.bbox[:, 1])
        valid = (hand.joints_2d_valid & np.isfinite(hand.joints_2d).all(-1))[:, MANO21_TO_OPENPOSE21]
        valid &= np.isfinite(scale)[:, None]
        predicted = np.isfinite(pred).all((1, 2))
        scored = valid & predicted[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(scored, dist / np.where(scale > 0, scale, np.nan)[:, None], np.inf)
        # per keypoint the number of THRESHOLDS it misses (correct at thr_q: missed <= q), NOT_SCORED if not valid
        missed = sum((~(ratio <= thr)).astype(np.uint8) for thr in THRESHOLDS)
        out[f"{side}_missed"] = np.where(scored, missed, NOT_SCORED).astype(np.uint8)
        out[f"{side}_occluded"] = hand.occluded[:, MANO21_TO_OPENPOSE21]
        out[f"{side}_labelled"] = hand.has_occlusion
        out[f"{side}_missing"] = valid.any(1) & ~predicted
    return out


def _pck(missed: np.ndarray, valid: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {}
    counts = valid.sum(0)
    for q, thr in enumerate(THRESHOLDS):
        correct = ((missed <= q) & valid).sum(0)
        per_kp = np.where(counts > 0, correct / np.maximum(counts, 1), np.nan)
        out.update({f"kp{i}_pck_{thr}": float(p) for i, p in enumerate(per_kp) if counts[i] > 0})
        out[f"kpAvg_pck_{thr}"] = float(np.nanmean(per_kp)) if (counts > 0).any() else None
    out["keypoints_missing"] = [int(i) for i in np.flatnonzero(counts == 0)]
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    missed = np.concatenate([v[f"{s}_missed"][rows] for s in SIDES])
    valid = missed != NOT_SCORED
    occluded = np.concatenate([v[f"{s}_occluded"][rows] for s in SIDES])
    labelled = np.concatenate([v[f"{s}_labelled"][rows] for s in SIDES])
    out = {"ALL": _pck(missed, valid)}
    if labelled.any():
        out["VIS"] = _pck(missed, valid & labelled[:, None] & ~occluded)
        out["OCC"] = _pck(missed, valid & labelled[:, None] & occluded)
    return {"metrics": out, "counts": {"hands": int(valid.any(1).sum()), "keypoints": int(valid.sum()),
                                       "hands_missing": int(sum((v[f"{s}_missing"] & rows).sum() for s in SIDES))}}


PROTOCOL = Protocol(
    name="hamer",
    title="HaMeR's 2D PCK at 0.05 / 0.1 / 0.15 of the hand box (HInt)",
    source="geopavlakos/hamer@3a01849f hamer/utils/pose_utils.py:283-322, eval.py:57-63",
    choices={"root": "-", "alignment": "none", "joints": "the GT-valid keypoints (ALL), not occluded (VIS), "
             "occluded (OCC)", "averaging": "per keypoint over hands (correct / valid), then the mean over keypoints",
             "2d_normaliser": "the longer side of the un-expanded hand box", "quantisation": "none",
             "missing_hands": "left out and counted", "units": "share of keypoints"},
    headline=(("PCK@0.05", ("ALL", "kpAvg_pck_0.05")), ("PCK@0.1", ("ALL", "kpAvg_pck_0.1")),
              ("PCK@0.15", ("ALL", "kpAvg_pck_0.15"))),
    kinds=frozenset({"2d"}),
    reads=frozenset({"joints_2d", "joints_2d_valid", "bbox", "occluded", "has_occlusion"}),
    rows=rows, reduce=reduce,
    departs=("a keypoint with no valid instance is reported in keypoints_missing and left out of kpAvg; the "
             "official mean over keypoints is NaN then",),
    quoted_by="HaMeR (CVPR 2024), WiLoR, Hamba and the models after them on HInt",
)
