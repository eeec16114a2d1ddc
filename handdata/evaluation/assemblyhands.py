"""The `assemblyhands` protocol: the AssemblyHands toolkit's MPJPE (facebookresearch/assemblyhands-toolkit@73fe9638,
src/dataset/AssemblyHands-Ego/dataset.py:158-186, 520-624).

Samples are single-hand crops: one per hand with a GT box, with at least 10 valid joints (the toolkit skips the
others, dataset.py:182-186). Per sample, both prediction and GT are made relative to the hand's root (the wrist:
joints 20 / 41 there), whatever its validity; for each of the 42 joint slots (right 21, left 21) the error is kept
where the joint is valid; the mean per slot, then np.nanmean over the slots: "MPJPE for single hand sequences"
(per joint then over joints, not per hand). No interacting-hand samples exist in this version of the toolkit, so
its MRRPE and "interacting" summaries never run.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol
from handdata.core.schema import SIDES

MM = 1000.0
MIN_VALID = 10


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    for side in SIDES:
        hand = batch.hands[side]
        pred = batch.pred[(side, "3d")]
        sample = hand.present & (hand.annotated.sum(1) >= MIN_VALID) & np.isfinite(hand.joints_3d[:, 0]).all(1)
        predicted = np.isfinite(pred).all((1, 2))
        errors = metrics.joint_errors(pred - pred[:, :1], hand.joints_3d - hand.joints_3d[:, :1]) * MM
        valid = hand.annotated & sample[:, None] & predicted[:, None] & np.isfinite(errors)
        out[f"{side}_errors"] = np.where(valid, errors, np.nan)
        out[f"{side}_missing"] = sample & ~predicted
        out[f"{side}_sample"] = sample
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    slots = np.concatenate([v[f"{s}_errors"][rows] for s in SIDES], axis=1)  # (n, 42)
    finite = np.isfinite(slots)
    with np.errstate(invalid="ignore"):
        per_slot = np.where(finite.any(0), np.nansum(slots, 0) / np.maximum(finite.sum(0), 1), np.nan)
    return {"metrics": {"mpjpe_single_hand_mm": metrics.nanmean(per_slot),
                        "mpjpe_per_joint_mm": {f"{side}_{j}": (None if np.isnan(per_slot[k * 21 + j]) else
                                                               float(per_slot[k * 21 + j]))
                                               for k, side in enumerate(SIDES) for j in range(21)},
                        "mrrpe_mm": None},
            "counts": {"samples": int(sum((v[f"{s}_sample"] & rows).sum() for s in SIDES)),
                       "hands_missing": int(sum((v[f"{s}_missing"] & rows).sum() for s in SIDES))}}


PROTOCOL = Protocol(
    name="assemblyhands",
    title="The AssemblyHands toolkit's per-joint MPJPE (single hands)",
    source="facebookresearch/assemblyhands-toolkit@73fe9638 src/dataset/AssemblyHands-Ego/dataset.py:158-186, 520-624",
    choices={"root": "the wrist of each hand, valid or not", "alignment": "none",
             "joints": "the valid joints of hands with a box and at least 10 valid joints",
             "averaging": "per joint slot (42: right 21, left 21) over samples, then np.nanmean over slots",
             "2d_normaliser": "-", "quantisation": "none", "missing_hands": "left out and counted",
             "units": "mm (the toolkit works in the annotation's mm)"},
    headline=(("MPJPE single hand mm", ("mpjpe_single_hand_mm",)),),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d", "annotated"}),
    rows=rows, reduce=reduce,
    departs=("the predictions are 3D already: the toolkit's own lifting (heatmap xy and relative depth put at the "
             "GT root depth) is the model's business; per joint it compares the same root-relative positions",
             "mrrpe_mm is null: the toolkit makes no interacting-hand sample"),
    quoted_by="AssemblyHands (CVPR 2023) and the papers using its toolkit",
)
