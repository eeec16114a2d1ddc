"""The `interhand` protocol: InterHand2.6M's evaluation (facebookresearch/InterHand2.6M@5d0e456,
data/InterHand2.6M/dataset.py:145-272, `Dataset.evaluate`, run by main/test.py).

- Hand type per image: right, left or interacting, as the annotation's hand_type (here: which hands the row has;
  the interhand converter sets `{side}_valid` from it). Single-hand images are the right and left ones (:208).
- MPJPE: both prediction and GT made relative to each hand's own root, the wrist (:200-203); per joint slot (42:
  right 21, left 21), the distances of the instances where that joint is valid (:206-211), valid meaning the
  source's flag with the loader's rule that a hand whose wrist is not valid counts no joint (:80-83); the mean per
  slot, then the mean over the 42 slots: for all, single-hand and interacting images (:246-272). Joint-weighted,
  not frame-weighted; the sides' slots are averaged alike whatever they hold.
- MRRPE: on interacting images whose two wrists are valid, || (pred left root - pred right root) - (GT left root -
  GT right root) || (:177-190), the mean over them (:243).
- Handedness accuracy over images with hand_type_valid (meta; a row without it counts) and a prediction: right when
  only the right hand is predicted, left alike, interacting when both are (:213-221, the predicted probabilities
  > 0.5). An image with no hand predicted is a missing prediction (counted), not a handedness error.
Units: mm (the annotation's).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from handdata.core.joints import MANO21_NAMES
from handdata.core.schema import SIDES
from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol

MM = 1000.0
ROOT = MANO21_NAMES.index("wrist")
SUBSETS = ("all", "single", "interacting")


def _hand_type_valid(batch: Batch) -> np.ndarray:
    """Per row, the annotation's hand_type_valid (meta), True where the row does not say."""
    out = np.ones(len(batch), bool)
    for i, text in enumerate(batch.meta.to_pylist()):
        if text and '"hand_type_valid"' in text:
            out[i] = bool(json.loads(text)["hand_type_valid"])
    return out


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    present = {side: batch.hands[side].present for side in SIDES}
    predicted, roots = {}, {}
    for side in SIDES:
        hand, pred = batch.hands[side], batch.pred[(side, "3d")]
        gt = hand.joints_3d
        # the loader's validity (dataset.py:80-83): the joint's flag, and its hand's root's
        valid = hand.annotated & hand.annotated[:, ROOT : ROOT + 1] & np.isfinite(gt).all(-1)
        predicted[side] = np.isfinite(pred).all((1, 2))
        errors = metrics.joint_errors(pred - pred[:, ROOT : ROOT + 1], gt - gt[:, ROOT : ROOT + 1]) * MM
        out[f"{side}_errors"] = np.where(valid & predicted[side][:, None], errors, np.nan)
        out[f"{side}_missing"] = valid.any(1) & ~predicted[side]
        roots[side] = (valid[:, ROOT], gt[:, ROOT], pred[:, ROOT])
    interacting = present["right"] & present["left"]
    out["interacting"] = interacting
    out["single"] = present["right"] ^ present["left"]
    pair = interacting & roots["right"][0] & roots["left"][0] & predicted["right"] & predicted["left"]
    relative = metrics.lengths((roots["left"][2] - roots["right"][2]) - (roots["left"][1] - roots["right"][1])) * MM
    out["mrrpe"] = np.where(pair, relative, np.nan)
    out["mrrpe_missing"] = interacting & roots["right"][0] & roots["left"][0] & ~pair
    typed = (out["single"] | interacting) & _hand_type_valid(batch) & (predicted["right"] | predicted["left"])
    same = (predicted["right"] == present["right"]) & (predicted["left"] == present["left"])
    out["handedness"] = typed & same
    out["handedness_counted"] = typed
    return out


def _per_slot(slots: np.ndarray) -> np.ndarray:
    """(n, 42) errors (NaN: not counted) -> (42,) the mean of each slot's instances, NaN for a slot without one."""
    finite = np.isfinite(slots)
    with np.errstate(invalid="ignore"):
        return np.where(finite.any(0), np.nansum(slots, 0) / np.maximum(finite.sum(0), 1), np.nan)


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    slots = np.concatenate([v[f"{s}_errors"] for s in SIDES], axis=1)  # (n, 42): right then left, mano21 each
    masks = {"all": rows & (v["single"] | v["interacting"]), "single": rows & v["single"],
             "interacting": rows & v["interacting"]}
    metrics_out: dict[str, Any] = {}
    per_joint = {}
    for subset, mask in masks.items():
        per_slot = _per_slot(slots[mask])
        metrics_out[f"mpjpe_{subset}_mm"] = metrics.nanmean(per_slot)
        per_joint[subset] = {f"{side[0]}_{MANO21_NAMES[j]}": (None if np.isnan(per_slot[k * 21 + j])
                                                               else float(per_slot[k * 21 + j]))
                             for k, side in enumerate(SIDES) for j in range(21)}
    metrics_out["mrrpe_mm"] = metrics.nanmean(v["mrrpe"][rows])
    counted = v["handedness_counted"] & rows
    metrics_out["handedness_accuracy"] = float(v["handedness"][counted].mean()) if counted.any() else None
    metrics_out["mpjpe_per_joint_mm"] = per_joint
    return {"metrics": metrics_out,
            "counts": {"single_hand_images": int(masks["single"].sum()),
                       "interacting_images": int(masks["interacting"].sum()),
                       "mrrpe_pairs": int(np.isfinite(v["mrrpe"][rows]).sum()),
                       "handedness_images": int(counted.sum()),
                       "hands_missing": int(sum((v[f"{s}_missing"] & rows).sum() for s in SIDES)),
                       "hands_missing_mrrpe": int((v["mrrpe_missing"] & rows).sum())}}


PROTOCOL = Protocol(
    name="interhand",
    title="InterHand2.6M's per-joint root-relative MPJPE (all, single, interacting), MRRPE and handedness",
    source="facebookresearch/InterHand2.6M@5d0e456 data/InterHand2.6M/dataset.py:80-83, 145-272",
    choices={"root": "each hand's wrist (InterHand joints 20 and 41)",
             "alignment": "root-relative: prediction and GT each minus their own wrist; no Procrustes",
             "joints": "the valid joints (the source's flag and its hand's wrist's), whatever the hand type says",
             "averaging": "per joint slot (42) over the instances of that subset, then the mean over the slots",
             "2d_normaliser": "-", "quantisation": "none",
             "missing_hands": "left out and counted (the official code has a prediction for every image)",
             "subsets": "single: images with one hand (hand_type right or left); interacting: both",
             "mrrpe": "interacting images with both wrists valid: the error of left root - right root",
             "handedness": "images with hand_type_valid and a prediction: the predicted hands (finite ones) are the "
                           "GT's sides",
             "units": "mm"},
    headline=(("MPJPE all mm", ("mpjpe_all_mm",)), ("MPJPE single mm", ("mpjpe_single_mm",)),
              ("MPJPE interacting mm", ("mpjpe_interacting_mm",)), ("MRRPE mm", ("mrrpe_mm",))),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d", "annotated", "meta"}),
    rows=rows, reduce=reduce, datasets=("interhand",),
    departs=("the predictions are 3D already: the official code lifts its heatmap (x, y, relative depth) with the GT "
             "root depth (or RootNet's) and the GT intrinsics first (:167-198); per joint it then compares the same "
             "root-relative positions, and its MRRPE the same root difference",
             "a joint slot with no valid instance in a subset is left out of that subset's mean (the official code "
             "stops there: np.stack of an empty list raises, :249, :259, :268)",
             "handedness from which hands are predicted (finite), not from a probability (handdata predictions "
             "carry none): a model's own classifier decides it by leaving a hand out"),
    quoted_by="InterHand2.6M (ECCV 2020), InterNet and the two-hand papers after it",
)
