"""The `handdata` protocol (the default): one principled definition of each metric for every dataset.

Per hand (a GT hand counts when it has what the metric needs; a hand without a prediction is counted,
`hands_missing`, and left out of the means):
- mpjpe_mm: root-relative (the wrist, mano21 joint 0, subtracted from prediction and GT; the GT wrist needs only
  to be known), the mean L2 over the GT-valid joints; the mean over hands.
- pa_mpjpe_mm: after the similarity Procrustes (scale, rotation without reflection, translation) of the prediction
  onto the GT over the valid joints (at least 3).
- mrrpe_mm: frames with both GT wrists valid and both hands predicted:
  || (pred_left_root - pred_right_root) - (gt_left_root - gt_right_root) ||.
- l2_crop224_px: the pixel error scaled by 224 / the side of the hand's crop (`{side}_eval_box`, EpicHands', else
  the square 1.5 x the GT box's longer side), per hand then over hands: the error a 224 px crop of the hand shows.
  (WildHands' `pix_err` is another measure: pixels of the whole image letterboxed to 224, protocol `wildhands`.)
- auc_3d_0_50mm, auc_pa_3d_0_50mm: per joint index the share of its errors under each threshold, the curve the
  mean over joint indices (FreiHAND's EvalUtil), the trapezoid area over 100 thresholds 0-50 mm / 50 mm.
- pck_2d_0.05, _0.1, _0.15: the share of valid 2D joints (the 2D validity where the source keeps one) whose
  pixel error is under that fraction of the GT box's longer side (`{side}_bbox`, not the crop).
Each is reported for right, left and all (the two sides pooled).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.core import geometry
from handdata.core.joints import NUM_JOINTS
from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol
from handdata.core.schema import SIDES

MM = 1000.0
THRESHOLDS_MM = np.linspace(0.0, 50.0, 100)
PCK_2D_FRACTIONS = (0.05, 0.1, 0.15)
CROP_SIZE = 224


NOT_SCORED = metrics.NOT_SCORED
HISTOGRAM_ROWS = 1 << 15  # rows per bincount in the reduction (its int64 copy stays small)


def rows(batch: Batch) -> dict[str, np.ndarray]:
    """Per row and side, what the reduction needs and no more (a few bytes per joint, so that a million rows fit):
    the hand means (NaN: not scored), the valid joint counts, whether the hand is predicted, and per joint the bin
    of its error among THRESHOLDS_MM (the index of the first threshold >= the error) and the number of
    PCK_2D_FRACTIONS it misses (NOT_SCORED where the joint does not count). Hands without a prediction or a valid
    joint are not computed at all."""
    out: dict[str, np.ndarray] = {}
    n = len(batch)
    for side in SIDES:
        hand = batch.hands[side]
        g3, g2 = hand.joints_3d, hand.joints_2d
        p3, p2 = batch.pred[(side, "3d")], batch.pred[(side, "2d")]
        pred_3d, pred_2d = ~np.isnan(p3[:, 0, 0]), ~np.isnan(p2[:, 0, 0])  # a given hand is finite throughout
        finite_3d = metrics.finite(g3)
        valid_3d = hand.joints_valid & finite_3d & finite_3d[:, :1]  # the root known
        crop = np.where(metrics.finite(hand.eval_box)[:, None], hand.eval_box, geometry.crop_box(hand.bbox, 1.5))
        crop_side = crop[:, 2] - crop[:, 0]
        box_side = np.maximum(hand.bbox[:, 2] - hand.bbox[:, 0], hand.bbox[:, 3] - hand.bbox[:, 1])
        valid_2d = hand.joints_2d_valid & metrics.finite(g2) & (np.isfinite(crop_side) & (crop_side > 0))[:, None]
        out.update({f"{side}_n3d": valid_3d.sum(1).astype(np.uint8), f"{side}_n2d": valid_2d.sum(1).astype(np.uint8),
                    f"{side}_pred_3d": pred_3d, f"{side}_pred_2d": pred_2d})
        for key in ("mpjpe", "pa", "px_crop"):
            out[f"{side}_{key}"] = np.full(n, np.nan)
        for key in ("mpjpe_bin", "pa_bin", "pck_missed"):
            out[f"{side}_{key}"] = np.full((n, NUM_JOINTS), NOT_SCORED, np.uint8)

        k = np.flatnonzero(pred_3d & valid_3d.any(1))  # the hands 3D scores
        if len(k):
            g, p, valid = g3[k], p3[k], valid_3d[k]
            difference = p - g
            relative = metrics.lengths(difference - difference[:, :1]) * MM  # (p - p_0) - (g - g_0)
            pa = metrics.similarity_errors(p, g, valid) * MM
            for key, errors in (("mpjpe", relative), ("pa", pa)):
                out[f"{side}_{key}"][k] = metrics.hand_means(errors, valid)
                counted = valid & np.isfinite(errors)
                bins = metrics.threshold_bins(np.where(counted, errors, 0.0), THRESHOLDS_MM)
                out[f"{side}_{key}_bin"][k] = np.where(counted, bins, NOT_SCORED)
        k = np.flatnonzero(pred_2d & valid_2d.any(1))  # the hands 2D scores
        if len(k):
            px = metrics.joint_errors(p2[k], g2[k])
            valid = valid_2d[k]
            with np.errstate(invalid="ignore", divide="ignore"):
                out[f"{side}_px_crop"][k] = metrics.hand_means(px * CROP_SIZE / crop_side[k, None], valid)
                boxed = valid & np.isfinite(box_side[k])[:, None]
                missed = sum((~(px <= fraction * box_side[k, None])).astype(np.uint8) for fraction in PCK_2D_FRACTIONS)
            out[f"{side}_pck_missed"][k] = np.where(boxed, missed, NOT_SCORED)
    gt_r, gt_l = batch.hands["right"].joints_3d[:, 0], batch.hands["left"].joints_3d[:, 0]
    p_r, p_l = batch.pred[("right", "3d")][:, 0], batch.pred[("left", "3d")][:, 0]
    both = batch.hands["right"].joints_valid[:, 0] & batch.hands["left"].joints_valid[:, 0]
    both &= metrics.finite(gt_r) & metrics.finite(gt_l) & metrics.finite(p_r) & metrics.finite(p_l)
    with np.errstate(invalid="ignore"):
        out["mrrpe"] = np.where(both, np.linalg.norm((p_l - p_r) - (gt_l - gt_r), axis=1) * MM, np.nan)
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    groups = {"right": ["right"], "left": ["left"], "all": list(SIDES)}
    counts = {"hands": 0, "hands_predicted": 0, "hands_missing": 0, "frames_mrrpe": int(np.isfinite(v["mrrpe"][rows]).sum()),
              "hands_3d": 0, "hands_3d_predicted": 0, "hands_2d": 0, "hands_2d_predicted": 0,
              "hands_too_few_joints_for_procrustes": 0}
    has_3d = bool(np.any([v[f"{s}_pred_3d"].any() for s in SIDES]))
    has_2d = bool(np.any([v[f"{s}_pred_2d"].any() for s in SIDES]))
    for s in SIDES:
        gt3, gt2 = (v[f"{s}_n3d"] > 0) & rows, (v[f"{s}_n2d"] > 0) & rows
        hand = (gt3 & has_3d) | (gt2 & has_2d)
        predicted = hand & ((~(gt3 & has_3d) | v[f"{s}_pred_3d"]) & (~(gt2 & has_2d) | v[f"{s}_pred_2d"]))
        counts["hands"] += int(hand.sum())
        counts["hands_predicted"] += int(predicted.sum())
        counts["hands_missing"] += int((hand & ~predicted).sum())
        if has_3d:
            counts["hands_3d"] += int(gt3.sum())
            counts["hands_3d_predicted"] += int((gt3 & v[f"{s}_pred_3d"]).sum())
            counts["hands_too_few_joints_for_procrustes"] += int(
                ((v[f"{s}_n3d"] < metrics.MIN_JOINTS_PROCRUSTES) & gt3 & v[f"{s}_pred_3d"]).sum())
        if has_2d:
            counts["hands_2d"] += int(gt2.sum())
            counts["hands_2d_predicted"] += int((gt2 & v[f"{s}_pred_2d"]).sum())
    out: dict[str, Any] = {}

    def per_hand(key: str, kind: str, sides: list[str]) -> float | None:
        return metrics.nanmean(np.concatenate([v[f"{s}_{key}"][rows & v[f"{s}_pred_{kind}"]] for s in sides]))

    every = bool(rows.all())

    def histogram(key: str, side: str) -> np.ndarray:
        """(21, 256) per joint index, how many of the counted rows' joints hold each value of v[key]: one
        bincount of (joint index, value) codes per block of rows."""
        values = v[f"{side}_{key}"] if every else v[f"{side}_{key}"][rows]
        offsets = (np.arange(values.shape[1], dtype=np.uint16) << 8)[None, :]
        size = values.shape[1] << 8
        counts = np.zeros(size, np.int64)
        for start in range(0, len(values), HISTOGRAM_ROWS):
            codes = values[start : start + HISTOGRAM_ROWS].astype(np.uint16) + offsets
            counts += np.bincount(codes.reshape(-1), minlength=size)
        return counts.reshape(values.shape[1], NOT_SCORED + 1)

    if has_3d:
        out["mpjpe_mm"] = {g: per_hand("mpjpe", "3d", sides) for g, sides in groups.items()}
        out["pa_mpjpe_mm"] = {g: per_hand("pa", "3d", sides) for g, sides in groups.items()}
        for key, name in (("auc_3d_0_50mm", "mpjpe"), ("auc_pa_3d_0_50mm", "pa")):
            counts_of = {s: histogram(f"{name}_bin", s) for s in SIDES}
            out[key] = {}
            for g, sides in groups.items():
                curve = binned_pck_curve(sum(counts_of[s] for s in sides), len(THRESHOLDS_MM))
                out[key][g] = metrics.auc(curve, THRESHOLDS_MM) if np.isfinite(curve).all() else None
        out["mrrpe_mm"] = metrics.nanmean(v["mrrpe"][rows])
    if has_2d:
        out["l2_crop224_px"] = {g: per_hand("px_crop", "2d", sides) for g, sides in groups.items()}
        missed_of = {s: histogram("pck_missed", s).sum(0) for s in SIDES}  # how many joints miss 0, 1, ... fractions
        for q, fraction in enumerate(PCK_2D_FRACTIONS):
            out[f"pck_2d_{fraction:g}"] = {}
            for g, sides in groups.items():
                missed = sum(missed_of[s] for s in sides)
                total = int(missed[: len(PCK_2D_FRACTIONS) + 1].sum())
                out[f"pck_2d_{fraction:g}"][g] = int(missed[: q + 1].sum()) / total if total else None
    return {"metrics": out, "counts": counts}


def binned_pck_curve(counts: np.ndarray, thresholds: int) -> np.ndarray:
    """FreiHAND's EvalUtil curve from each joint index's histogram of error bins (J, >= thresholds + 1; bin i: the
    errors whose first threshold >= them is i, bin `thresholds`: beyond the last): per joint index the share of its
    errors <= each threshold (those of bin <= i), then the mean over the joint indices that have any."""
    counted = counts[:, : thresholds + 1]
    totals = counted.sum(1)
    have = totals > 0
    if not have.any():
        return np.full(thresholds, np.nan)
    return (np.cumsum(counted[have, :thresholds], 1) / totals[have, None]).mean(0)


PROTOCOL = Protocol(
    name="handdata",
    title="handdata's own definitions, the same for every dataset",
    source="handdata (this package): handdata/evaluation/handdata_protocol.py",
    choices={"root": "the wrist (mano21 joint 0) of prediction and GT; the GT wrist needs only to be known",
             "alignment": "pa_mpjpe: similarity (scale, rotation without reflection, translation) on the valid joints",
             "joints": "the GT-valid joints (2D: the source's 2D validity)",
             "averaging": "per hand over its joints, then over hands; AUC per joint index, then over joints",
             "2d_normaliser": "l2_crop224_px: 224 / the hand's crop side (eval_box, else 1.5 x the box's longer "
                              "side); pck_2d: the GT box's longer side",
             "quantisation": "none", "missing_hands": "counted (hands_missing) and left out of the means",
             "units": "mm, px"},
    headline=(("MPJPE mm", ("mpjpe_mm", "all")), ("PA-MPJPE mm", ("pa_mpjpe_mm", "all")), ("MRRPE mm", ("mrrpe_mm",)),
              ("L2 crop224 px", ("l2_crop224_px", "all")), ("PCK@0.1", ("pck_2d_0.1", "all"))),
    kinds=frozenset({"3d", "2d"}),
    reads=frozenset({"joints_3d", "joints_2d", "joints_valid", "joints_2d_valid", "bbox", "eval_box"}),
    rows=rows, reduce=reduce,
    quoted_by="handdata's reports; the definitions DexYCB, FreiHAND and HOT3D use for AUC",
)
