"""The arithmetic the protocols share, vectorized over hands: alignments, per-keypoint measures, PCK curves.

Points are (N, J, 3) arrays in metres; a weight or validity mask is (N, J). Nothing here knows a benchmark: each
protocol module says which of these it uses, on which joints, averaged how.
"""

from __future__ import annotations

import numpy as np

MIN_JOINTS_PROCRUSTES = 3


def similarity_align(pred: np.ndarray, gt: np.ndarray, weights: np.ndarray,
                     min_joints: int = MIN_JOINTS_PROCRUSTES) -> np.ndarray:
    """The similarity transform (s, R, t) minimising sum_j w_j || s R pred_j + t - gt_j ||^2, reflections removed
    (det R = +1), applied to pred: Umeyama's solution, the one the 3DPW code (WildHands' compute_similarity_transform)
    and Ego-Exo4D's p_mpjpe compute. Rows with fewer than `min_joints` weighted joints come back NaN (3 by default;
    the official scorers that align 2 joints, which a similarity maps exactly, pass 2)."""
    w = weights.astype(np.float64)[..., None]
    count = w.sum(1, keepdims=True)
    enough = count[:, 0, 0] >= max(min_joints, 2)
    count = np.maximum(count, 1)
    pred0, gt0 = np.nan_to_num(pred), np.nan_to_num(gt)
    mu_p, mu_g = (w * pred0).sum(1, keepdims=True) / count, (w * gt0).sum(1, keepdims=True) / count
    p, g = (pred0 - mu_p) * w, (gt0 - mu_g) * w
    cov = np.matmul(g.transpose(0, 2, 1), p)  # sum_j g_j p_j^T
    rotation = best_rotation(cov)
    var_p = (p ** 2).sum((1, 2))
    scale = np.einsum("nij,nij->n", rotation, cov) / np.where(var_p > 0, var_p, 1)  # trace(R^T cov)
    aligned = scale[:, None, None] * np.matmul(pred0 - mu_p, rotation.transpose(0, 2, 1)) + mu_g
    aligned[~enough] = np.nan
    return aligned


def best_rotation(cov: np.ndarray) -> np.ndarray:
    """The rotation R (det +1) maximising trace(R^T cov) for each (3, 3) matrix: U diag(1, 1, det(U V^T)) V^T of
    cov's SVD (Umeyama)."""
    u, _, vt = np.linalg.svd(cov)
    fix = np.ones(cov.shape[:-1])
    fix[:, -1] = np.sign(np.linalg.det(u @ vt))
    return u @ (fix[:, :, None] * vt)


def freihand_align(gt: np.ndarray, pred: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """FreiHAND's align_w_scale (eval.py:71-94) over the weighted joints: both sets centred and scaled to unit
    Frobenius norm (+ 1e-8), scipy's orthogonal_procrustes (no det constraint: a reflection may be chosen), the
    singular values' sum as the scale, mapped back into the GT's scale and centroid."""
    w = weights.astype(np.float64)[..., None]
    count = np.maximum(w.sum(1, keepdims=True), 1)
    gt0, pred0 = np.nan_to_num(gt), np.nan_to_num(pred)
    t1, t2 = (w * gt0).sum(1, keepdims=True) / count, (w * pred0).sum(1, keepdims=True) / count
    a, b = (gt0 - t1) * w, (pred0 - t2) * w
    s1 = np.sqrt((a ** 2).sum((1, 2)))[:, None, None] + 1e-8
    s2 = np.sqrt((b ** 2).sum((1, 2)))[:, None, None] + 1e-8
    a, b = a / s1, b / s2
    u, sigma, vt = np.linalg.svd(np.matmul(a.transpose(0, 2, 1), b))  # orthogonal_procrustes(a, b): R = U V^T
    rotation = u @ vt
    scale = sigma.sum(1)[:, None, None]
    return np.matmul((pred0 - t2) / s2, rotation.transpose(0, 2, 1)) * scale * s1 + t1


def joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """|| pred - gt || per joint, (N, J)."""
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(pred - gt, axis=-1)


def hand_means(errors: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per hand, the mean over its valid joints, (N,); NaN for a hand without one."""
    counts = valid.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, np.where(valid, errors, 0).sum(1) / counts, np.nan)


def nanmean(values: np.ndarray) -> float | None:
    """The mean of the finite values (np.nanmean), None when there is none."""
    values = np.asarray(values, np.float64)
    finite = np.isfinite(values)
    return float(values[finite].mean()) if finite.any() else None


def per_keypoint(errors: np.ndarray, valid: np.ndarray, thresholds: np.ndarray) -> dict:
    """FreiHAND's EvalUtil.get_measures (utils/eval_util.py:60-100): per keypoint index, the mean and the median of
    its valid errors and the AUC of its PCK curve (PCK(t) = share <= t; trapezoid area / trapezoid of ones); then
    the mean over the keypoints that have a measurement. errors, valid (N, J)."""
    means, medians, aucs, curves = [], [], [], []
    norm = np.trapezoid(np.ones_like(thresholds), thresholds)
    for j in range(errors.shape[1]):
        e = np.sort(errors[valid[:, j], j])
        if not len(e):
            continue
        curve = np.searchsorted(e, thresholds, side="right") / len(e)
        means.append(e.mean())
        medians.append(np.median(e))
        aucs.append(np.trapezoid(curve, thresholds) / norm)
        curves.append(curve)
    if not means:
        return {"mean": None, "median": None, "auc": None}
    return {"mean": float(np.mean(means)), "median": float(np.mean(medians)), "auc": float(np.mean(aucs))}


def pck_curve(errors: np.ndarray, valid: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Per joint index the share of its valid errors <= each threshold, then the mean over joint indices that have
    any (FreiHAND's EvalUtil curve). errors, valid (N, J) -> (T,)."""
    per_joint = []
    for j in range(errors.shape[1]):
        e = np.sort(errors[valid[:, j], j])
        if len(e):
            per_joint.append(np.searchsorted(e, thresholds, side="right") / len(e))
    return np.mean(per_joint, 0) if per_joint else np.full(len(thresholds), np.nan)


def auc(curve: np.ndarray, thresholds: np.ndarray) -> float:
    return float(np.trapezoid(curve, thresholds) / (thresholds[-1] - thresholds[0]))
