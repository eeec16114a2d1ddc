"""The `wildhands` protocol: WildHands' validation metrics (ap229997/hands@83032775, src/utils/eval_modules.py), as
its validation loop computes them on each of its evaluation sets.

The ground truth is what each official dataset class makes of the dataset (formats/evaluation.md §1.2-1.4):
- hand validity: H2O the file's flag, AssemblyHands the GT box, ARCTIC right_valid x is_valid, Ego-Exo4D and
  EpicHands more than 3 valid 2D joints (epic_dataset.py:499-503: EpicHands' own joint validity, whatever
  handdata's build filter decided);
- 2D: pixels of the whole image letterboxed into 224 px (side max(W, H), centred; AssemblyHands' centre W // 2,
  H // 2), the GT truncated toward zero plus one (`int(x') + 1`, data_utils.py:42-44), the prediction continuous
  (as the model's projection gives it); joints valid as the class says (H2O and ARCTIC all 21 of a valid hand);
- 3D: all 21 joints of a valid hand (per-joint validity ignored, eval_modules.py:97-134); Ego-Exo4D's missing
  joints are (0, 0, 0) (ego_exo_dataset.py:81-84), and its PA-MPJPE takes the valid 3D joints only, rooted at the
  first of them (eval_modules.py:231-317).
Metrics, each a per-image value, then one np.nanmean over the images (common/abstract_pl.py:126-137):
- mpjpe/ra/h: per hand the mean over 21 joints of the root-relative error, NaN if invalid; per image the nanmean of
  the two hands; x 1000 (mm);
- mpjpe/pa/ra/{r,l,h}: per hand the similarity-Procrustes error; an invalid hand counts 0 mm, not NaN
  (eval_modules.py:217, reproduced); Ego-Exo4D adds mpjpe/pa/abs/* (no alignment) and mpjpe/pa/rao/* (root = the
  first valid joint);
- mrrpe/r/l: images with both hands valid; || (P_l0 - P_r0) - (G_l0 - G_r0) ||, mm;
- pix_err/{r,l,h}: the 2D error of every valid joint, pooled (h: both hands' joints pooled), letterbox px.
EpicHands is scored with pix_err only (wrapper.py:51-54). A valid hand without a prediction is left out and
counted (the official loop predicts every hand).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol

MM = 1000.0
RES = 224
CLASS = {"arctic": "hands", "assemblyhands": "assembly", "h2o": "h2o3d", "egoexo4d": "egoexo", "epichands": "epic"}
SHORT = {"right": "r", "left": "l"}


def _letterbox(batch: Batch, kinds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(scale (n,), centre (n, 2)) of each row's letterbox: x' = scale (x - centre) + 112."""
    w, h = batch.size[:, 0].astype(np.float64), batch.size[:, 1].astype(np.float64)
    assembly = kinds == "assembly"  # assembly_dataset.py:332: bbox = [W // 2, H // 2, ...]
    centre = np.stack([np.where(assembly, np.floor(w / 2), w / 2), np.where(assembly, np.floor(h / 2), h / 2)], 1)
    return RES / np.maximum(w, h), centre


def _pa_egoexo(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per hand, the PA error over its valid joints as compute_similarity_transform (eval_modules.py:136-187) gives
    it on the (k, 3) array of them: it transposes to coordinates-by-points only when k is neither 2 nor 3, so a hand
    with 2 or 3 valid joints is aligned as 3 points in k dimensions (its columns), reproduced; one joint is NaN."""
    out = metrics.hand_means(metrics.joint_errors(metrics.similarity_align(pred, gt, valid, min_joints=4), gt), valid)
    for i in np.flatnonzero(np.isin(valid.sum(1), (2, 3))):
        p, g = pred[i][valid[i]].T[None], gt[i][valid[i]].T[None]  # (1, 3 points, k coordinates)
        aligned = metrics.similarity_align(p, g, np.ones(p.shape[:2], bool))[0].T
        out[i] = metrics.joint_errors(aligned, gt[i][valid[i]]).mean()
    return out


def rows(batch: Batch) -> dict[str, np.ndarray]:
    kinds = np.array([CLASS.get(d, "") for d in batch.dataset])
    scale, centre = _letterbox(batch, kinds)
    egoexo, epic = kinds == "egoexo", kinds == "epic"
    out: dict[str, np.ndarray] = {"scored": kinds != "", "epic": epic}
    for side, s in SHORT.items():
        hand = batch.hands[side]
        visible_2d = np.where(egoexo[:, None], hand.joints_2d_valid, hand.annotated)
        valid = np.where(egoexo | epic, visible_2d.sum(1) > 3, hand.present)  # "at least 3": the code is > 3
        joints_valid = np.where((kinds == "hands")[:, None] | (kinds == "h2o3d")[:, None], True, visible_2d)
        joints_valid = joints_valid & valid[:, None]
        gt_2d = np.trunc(scale[:, None, None] * (hand.joints_2d - centre[:, None]) + RES / 2) + 1
        pred_2d = scale[:, None, None] * (batch.pred[(side, "2d")] - centre[:, None]) + RES / 2
        px = metrics.joint_errors(pred_2d, gt_2d)
        counted = joints_valid & np.isfinite(px)  # pooled over joints: per row the sum and the count suffice
        out[f"pix_sum_{s}"] = np.where(counted, px, 0.0).sum(1)
        out[f"pix_n_{s}"] = counted.sum(1).astype(np.uint8)
        out[f"valid_{s}"] = valid
        out[f"missing_2d_{s}"] = joints_valid.any(1) & ~np.isfinite(pred_2d).all((1, 2))
        # ego_exo_dataset.py:81-84: a joint without 3D is (0, 0, 0)
        gt_3d = np.where(egoexo[:, None, None] & ~hand.joints_valid[..., None], 0.0, hand.joints_3d)
        pred_3d = batch.pred[(side, "3d")]
        predicted = np.isfinite(pred_3d).all((1, 2))
        gt_rel, pred_rel = gt_3d - gt_3d[:, :1], pred_3d - pred_3d[:, :1]
        ra = metrics.joint_errors(pred_rel, gt_rel).mean(1) * MM
        out[f"ra_{s}"] = np.where(valid & predicted, ra, np.nan)
        aligned = metrics.similarity_align(pred_rel, gt_rel, np.ones(gt_rel.shape[:2], bool))
        pa = metrics.joint_errors(aligned, gt_rel).mean(1) * MM
        pa = np.where(valid, np.where(predicted, pa, np.nan), 0.0)  # eval_modules.py:217: mean * valid[i]
        # Ego-Exo4D's branch: the valid 3D joints only, rooted at the first of them
        valid_3d = hand.joints_valid & valid[:, None] & np.isfinite(hand.joints_3d).all(-1)
        first = np.argmax(valid_3d, axis=1)
        rows_ = np.arange(len(first))
        ok = valid_3d.any(1) & predicted
        g_o, p_o = hand.joints_3d - hand.joints_3d[rows_, first][:, None], pred_3d - pred_3d[rows_, first][:, None]
        abs_ = metrics.hand_means(metrics.joint_errors(pred_3d, hand.joints_3d), valid_3d) * MM
        rao = metrics.hand_means(metrics.joint_errors(p_o, g_o), valid_3d) * MM
        pa_egoexo = _pa_egoexo(p_o, g_o, valid_3d) * MM
        out[f"pa_{s}"] = np.where(egoexo, np.where(ok, pa_egoexo, np.nan), pa)
        out[f"abs_{s}"] = np.where(egoexo & ok, abs_, np.nan)
        out[f"rao_{s}"] = np.where(egoexo & ok, rao, np.nan)
        out[f"missing_3d_{s}"] = valid & ~predicted & ~epic
        out[f"root_{s}"], out[f"pred_root_{s}"] = gt_3d[:, 0], pred_3d[:, 0]
    both = out["valid_r"] & out["valid_l"] & ~epic
    with np.errstate(invalid="ignore"):
        mrrpe = np.linalg.norm((out["pred_root_l"] - out["pred_root_r"]) - (out["root_l"] - out["root_r"]), axis=1)
    out["mrrpe"] = np.where(both, mrrpe * MM, np.nan)
    for key in ("root_r", "root_l", "pred_root_r", "pred_root_l"):
        del out[key]
    return out


def _nanmean_pair(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """torch_utils.nanmean over the two hands: NaN only where both are."""
    stacked = np.stack([a, b], 1)
    with np.errstate(invalid="ignore"):
        return np.nansum(stacked, 1) / np.isfinite(stacked).sum(1)


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    scored = rows & v["scored"]
    three_d = scored & ~v["epic"]
    out: dict[str, Any] = {}
    if three_d.any():
        out["mpjpe/ra/h"] = metrics.nanmean(_nanmean_pair(v["ra_r"], v["ra_l"])[three_d])
        predicted = any(((v[f"valid_{s}"] & ~v[f"missing_3d_{s}"]) & three_d).any() for s in SHORT.values())
        for key, name in (("pa", "ra"), ("abs", "abs"), ("rao", "rao")):
            if key != "pa" and not np.isfinite(v[f"{key}_r"][three_d]).any() and not np.isfinite(v[f"{key}_l"][three_d]).any():
                continue
            if not predicted:  # the 0 mm of invalid hands (reproduced below) is no score when no valid hand is predicted
                continue
            out[f"mpjpe/pa/{name}/r"] = metrics.nanmean(v[f"{key}_r"][three_d])
            out[f"mpjpe/pa/{name}/l"] = metrics.nanmean(v[f"{key}_l"][three_d])
            out[f"mpjpe/pa/{name}/h"] = metrics.nanmean(_nanmean_pair(v[f"{key}_r"], v[f"{key}_l"])[three_d])
        out["mrrpe/r/l"] = metrics.nanmean(v["mrrpe"][three_d])
    pix = {s: (float(v[f"pix_sum_{s}"][scored].sum()), int(v[f"pix_n_{s}"][scored].sum())) for s in ("r", "l")}
    for name, sides in (("r", "r"), ("l", "l"), ("h", "rl")):
        total, n = sum(pix[s][0] for s in sides), sum(pix[s][1] for s in sides)
        out[f"pix_err/{name}"] = total / n if n else None  # the mean over every valid joint pooled
    counts = {"images": int(scored.sum()), "hands_valid": int((v["valid_r"] & scored).sum() + (v["valid_l"] & scored).sum()),
              "joints_2d": pix["r"][1] + pix["l"][1],
              "hands_missing_3d": int((v["missing_3d_r"] & three_d).sum() + (v["missing_3d_l"] & three_d).sum()),
              "hands_missing_2d": int((v["missing_2d_r"] & scored).sum() + (v["missing_2d_l"] & scored).sum()),
              "images_not_a_wildhands_set": int((rows & ~v["scored"]).sum())}
    return {"metrics": out, "counts": counts}


PROTOCOL = Protocol(
    name="wildhands",
    title="WildHands' validation loop (ECCV 2024), per evaluation set as its dataset classes read it",
    source="ap229997/hands@83032775 src/utils/eval_modules.py:97-428, common/abstract_pl.py:126-137, "
           "common/data_utils.py:37-44, src/datasets/{h2o,assembly,ego_exo,epic}_dataset.py",
    choices={"root": "joint 0 of prediction and GT (Ego-Exo4D's PA: the first valid 3D joint)",
             "alignment": "mpjpe/pa: similarity (3DPW's compute_similarity_transform, no reflection) on all 21 "
                          "root-aligned joints (Ego-Exo4D: its valid 3D joints)",
             "joints": "3D: all 21 of a valid hand; 2D: the class's joint validity x the hand's",
             "hand_validity": "H2O flag, AssemblyHands box, ARCTIC right_valid x is_valid, Ego-Exo4D and EpicHands "
                              "more than 3 valid 2D joints",
             "averaging": "per hand over joints, per image the nanmean of the hands, then np.nanmean over images; "
                          "pix_err pooled over every valid joint",
             "2d_normaliser": "none: pixels of the whole image letterboxed to 224 (224 / max(W, H))",
             "quantisation": "GT 2D int(x') + 1 in the letterbox; predictions continuous",
             "missing_hands": "left out and counted (hands_missing_*)", "units": "mm, letterbox px"},
    headline=(("MPJPE mm", ("mpjpe/ra/h",)), ("PA-MPJPE mm", ("mpjpe/pa/ra/h",)), ("MRRPE mm", ("mrrpe/r/l",)),
              ("pix_err 224 px", ("pix_err/h",))),
    kinds=frozenset({"3d", "2d"}),
    reads=frozenset({"joints_3d", "joints_2d", "joints_valid", "joints_2d_valid", "annotated", "size"}),
    rows=rows, reduce=reduce, datasets=tuple(CLASS),
    reproduces=("PA-MPJPE counts an invalid hand as 0 mm outside Ego-Exo4D (eval_modules.py:217), lowering "
                "mpjpe/pa/ra/* wherever a frame has one hand",
                "Ego-Exo4D's mpjpe/ra/h and mrrpe include its zero-filled unannotated joints (ego_exo_dataset.py:81-84)",
                "Ego-Exo4D's PA-MPJPE of a hand with 2 or 3 valid 3D joints aligns the transposed array "
                "(compute_similarity_transform transposes only other shapes, eval_modules.py:144-147)",
                "GT 2D truncated and shifted by one pixel: a perfect prediction scores about 0.77 px"),
    departs=("every image once: the official loop's multi-GPU logging keeps rank 0's share only (abstract_pl.py:159-162)",
             "each image's own intrinsics (the dataset classes cache the first image's, hands_light_dataset.py:240-245)",
             "AssemblyHands' joint validity excludes the few joints behind the camera (they have no image position)"),
    quoted_by="WildHands (ECCV 2024) and the work that follows its zero-shot protocol",
)
