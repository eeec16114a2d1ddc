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
from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol
from handdata.core.schema import SIDES

MM = 1000.0
THRESHOLDS_MM = np.linspace(0.0, 50.0, 100)
PCK_2D_FRACTIONS = (0.05, 0.1, 0.15)
CROP_SIZE = 224


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for side in SIDES:
        hand = batch.hands[side]
        g3, g2 = hand.joints_3d, hand.joints_2d
        p3, p2 = batch.pred[(side, "3d")], batch.pred[(side, "2d")]
        root_known = np.isfinite(g3[:, 0]).all(-1)
        valid_3d = hand.joints_valid & np.isfinite(g3).all(-1) & root_known[:, None]
        pred_3d = np.isfinite(p3).all((1, 2))
        relative = metrics.joint_errors(p3 - p3[:, :1], g3 - g3[:, :1]) * MM
        aligned = metrics.similarity_align(p3, g3, valid_3d & pred_3d[:, None])
        pa = metrics.joint_errors(aligned, g3) * MM
        valid_2d = hand.joints_2d_valid & np.isfinite(g2).all(-1)
        pred_2d = np.isfinite(p2).all((1, 2))
        crop = np.where(np.isfinite(hand.eval_box).all(1, keepdims=True), hand.eval_box,
                        geometry.crop_box(hand.bbox, 1.5))
        crop_side = crop[:, 2] - crop[:, 0]
        box_side = np.maximum(hand.bbox[:, 2] - hand.bbox[:, 0], hand.bbox[:, 3] - hand.bbox[:, 1])
        px = metrics.joint_errors(p2, g2)
        with np.errstate(invalid="ignore", divide="ignore"):
            px_crop = px * CROP_SIZE / crop_side[:, None]
        valid_2d &= (np.isfinite(crop_side) & (crop_side > 0))[:, None]
        out.update({f"{side}_mpjpe": relative, f"{side}_pa": pa, f"{side}_px": px, f"{side}_px_crop": px_crop,
                    f"{side}_box_side": box_side, f"{side}_valid_3d": valid_3d, f"{side}_valid_2d": valid_2d,
                    f"{side}_pred_3d": pred_3d, f"{side}_pred_2d": pred_2d})
    gt_r, gt_l = batch.hands["right"].joints_3d[:, 0], batch.hands["left"].joints_3d[:, 0]
    p_r, p_l = batch.pred[("right", "3d")][:, 0], batch.pred[("left", "3d")][:, 0]
    both = batch.hands["right"].joints_valid[:, 0] & batch.hands["left"].joints_valid[:, 0]
    both &= np.isfinite(gt_r).all(1) & np.isfinite(gt_l).all(1) & np.isfinite(p_r).all(1) & np.isfinite(p_l).all(1)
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
        gt3, gt2 = v[f"{s}_valid_3d"].any(1) & rows, v[f"{s}_valid_2d"].any(1) & rows
        hand = (gt3 & has_3d) | (gt2 & has_2d)
        predicted = hand & ((~(gt3 & has_3d) | v[f"{s}_pred_3d"]) & (~(gt2 & has_2d) | v[f"{s}_pred_2d"]))
        counts["hands"] += int(hand.sum())
        counts["hands_predicted"] += int(predicted.sum())
        counts["hands_missing"] += int((hand & ~predicted).sum())
        if has_3d:
            counts["hands_3d"] += int(gt3.sum())
            counts["hands_3d_predicted"] += int((gt3 & v[f"{s}_pred_3d"]).sum())
            counts["hands_too_few_joints_for_procrustes"] += int(
                ((v[f"{s}_valid_3d"].sum(1) < metrics.MIN_JOINTS_PROCRUSTES) & gt3 & v[f"{s}_pred_3d"]).sum())
        if has_2d:
            counts["hands_2d"] += int(gt2.sum())
            counts["hands_2d_predicted"] += int((gt2 & v[f"{s}_pred_2d"]).sum())
    out: dict[str, Any] = {}

    def per_hand(key: str, kind: str, sides: list[str]) -> float | None:
        means = [metrics.hand_means(v[f"{s}_{key}"], v[f"{s}_valid_{kind}"])[rows & v[f"{s}_pred_{kind}"]]
                 for s in sides]
        return metrics.nanmean(np.concatenate(means))

    if has_3d:
        out["mpjpe_mm"] = {g: per_hand("mpjpe", "3d", sides) for g, sides in groups.items()}
        out["pa_mpjpe_mm"] = {g: per_hand("pa", "3d", sides) for g, sides in groups.items()}
        for key, name in (("auc_3d_0_50mm", "mpjpe"), ("auc_pa_3d_0_50mm", "pa")):
            out[key] = {}
            for g, sides in groups.items():
                errors = np.concatenate([v[f"{s}_{name}"][rows] for s in sides])
                valid = np.concatenate([(v[f"{s}_valid_3d"] & v[f"{s}_pred_3d"][:, None])[rows] for s in sides])
                valid &= np.isfinite(errors)
                out[key][g] = metrics.auc(metrics.pck_curve(errors, valid, THRESHOLDS_MM), THRESHOLDS_MM) \
                    if valid.any() else None
        out["mrrpe_mm"] = metrics.nanmean(v["mrrpe"][rows])
    if has_2d:
        out["l2_crop224_px"] = {g: per_hand("px_crop", "2d", sides) for g, sides in groups.items()}
        for fraction in PCK_2D_FRACTIONS:
            out[f"pck_2d_{fraction:g}"] = {}
            for g, sides in groups.items():
                hits = total = 0
                for s in sides:
                    scored = (v[f"{s}_valid_2d"] & v[f"{s}_pred_2d"][:, None])[rows] & \
                        np.isfinite(v[f"{s}_box_side"][rows])[:, None]
                    with np.errstate(invalid="ignore"):
                        hits += int((v[f"{s}_px"][rows] <= fraction * v[f"{s}_box_side"][rows][:, None])[scored].sum())
                    total += int(scored.sum())
                out[f"pck_2d_{fraction:g}"][g] = hits / total if total else None
    return {"metrics": out, "counts": counts}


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
    kinds=frozenset({"3d", "2d"}), rows=rows, reduce=reduce,
    quoted_by="handdata's reports; the definitions DexYCB, FreiHAND and HOT3D use for AUC",
)
