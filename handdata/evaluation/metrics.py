"""The arithmetic the protocols share, vectorized over hands: alignments, per-keypoint measures, PCK curves.

Points are (N, J, 3) arrays in metres; a weight or validity mask is (N, J). Nothing here knows a benchmark: each
protocol module says which of these it uses, on which joints, averaged how.
"""

from __future__ import annotations

import numpy as np

MIN_JOINTS_PROCRUSTES = 3
NOT_SCORED = 255  # a joint's uint8 per-row value (an error's bin, the thresholds it misses) where it does not count
BLOCK_ROWS = 4096  # hands per block of the vectorized arithmetic: its arrays stay in the cache


def similarity_align(pred: np.ndarray, gt: np.ndarray, weights: np.ndarray,
                     min_joints: int = MIN_JOINTS_PROCRUSTES) -> np.ndarray:
    """The similarity transform (s, R, t) minimising sum_j w_j || s R pred_j + t - gt_j ||^2 over the joints with
    w_j true (`weights`: a validity mask), reflections removed (det R = +1), applied to pred: Umeyama's solution,
    the one the 3DPW code (WildHands' compute_similarity_transform) and Ego-Exo4D's p_mpjpe compute. Rows with
    fewer than `min_joints` valid joints come back NaN (3 by default; the official scorers that align 2 joints,
    which a similarity maps exactly, pass 2), and so do rows with a NaN at a valid joint."""
    out = np.full(pred.shape, np.nan)
    for rows, planes in _similarity(pred, gt, weights, min_joints):
        out[rows] = np.stack(planes, -1)
    return out


def similarity_errors(pred: np.ndarray, gt: np.ndarray, weights: np.ndarray,
                      min_joints: int = MIN_JOINTS_PROCRUSTES) -> np.ndarray:
    """|| similarity_align(pred, gt, weights) - gt || per joint, (N, J), without making the aligned points."""
    out = np.full(pred.shape[:2], np.nan)
    for rows, planes in _similarity(pred, gt, weights, min_joints):
        g = np.moveaxis(gt[rows], -1, 0)
        out[rows] = np.sqrt(sum((a - b) ** 2 for a, b in zip(planes, g)))
    return out


def _similarity(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, min_joints: int):
    """(rows, [aligned coordinate planes (n, J)]) for blocks of BLOCK_ROWS rows (NaN: fewer than min_joints).

    Computed on the coordinates as separate (n, J) arrays: numpy's batched operations on (N, J, 3) with a
    broadcast or a small matrix product are an order of magnitude slower than the same arithmetic on planes, and
    blocks of BLOCK_ROWS hands keep the planes in the cache."""
    valid = valid.astype(bool)
    count = valid.sum(1)
    for start in range(0, len(pred), BLOCK_ROWS):
        rows = slice(start, start + BLOCK_ROWS)  # a view: rows without enough joints are computed, then dropped
        enough = count[rows] >= max(min_joints, 2)
        if not enough.any():
            continue
        w, share = valid[rows], 1.0 / np.maximum(count[rows], 1)
        P, G = np.moveaxis(pred[rows], -1, 0), np.moveaxis(gt[rows], -1, 0)  # x, y, z planes
        mu_p = [np.einsum("nj->n", np.where(w, v, 0.0)) * share for v in P]
        mu_g = [np.einsum("nj->n", np.where(w, v, 0.0)) * share for v in G]
        centred = [v - m[:, None] for v, m in zip(P, mu_p)]
        weighted = [np.where(w, v, 0.0) for v in centred]
        target = [np.where(w, v - m[:, None], 0.0) for v, m in zip(G, mu_g)]
        cov = np.stack([np.einsum("nj,nj->n", gk, pl) for gk in target for pl in weighted],
                       1).reshape(-1, len(P), len(P))  # sum_j w_j (g_j - mu_g)(p_j - mu_p)^T
        var_p = sum(np.einsum("nj,nj->n", v, v) for v in weighted)
        var_g = sum(np.einsum("nj,nj->n", v, v) for v in target)
        rotation = np.full(cov.shape, np.nan)  # NaN for the rows without enough joints: their points come out NaN
        rotation[enough] = best_rotation(cov[enough], np.sqrt(var_p * var_g)[enough])  # bound: Cauchy-Schwarz
        scale = np.einsum("nij,nij->n", rotation, cov) / np.where(var_p > 0, var_p, 1)  # trace(R^T cov)
        sr = rotation * scale[:, None, None]
        yield rows, [sum(sr[:, k, l, None] * centred[l] for l in range(len(P))) + mu_g[k][:, None]
                     for k in range(len(P))]


def best_rotation(cov: np.ndarray, bound: np.ndarray | None = None) -> np.ndarray:
    """The rotation R (det +1) maximising trace(R^T cov) for each (3, 3) matrix: U diag(1, 1, det(U V^T)) V^T of
    cov's SVD (Umeyama). Found for all matrices at once as Horn's unit quaternion (`quaternion_rotation`, several
    times faster than a LAPACK SVD per matrix); where that optimum is not unique or not well separated (a zero or
    rank-1 cov) and for matrices of another size than 3 x 3, through the SVD. `bound`: an upper bound of the
    largest trace(R^T cov), where the caller knows one (a closer start for quaternion_rotation)."""
    if cov.shape[1:] == (3, 3):
        rotation, done = quaternion_rotation(cov, bound)
    else:
        rotation, done = np.full(cov.shape, np.nan), np.zeros(len(cov), bool)
    rest = ~done & np.isfinite(cov).all((1, 2))  # a NaN at a valid joint: no rotation (NaN)
    if rest.any():
        u, _, vt = np.linalg.svd(cov[rest])
        fix = np.ones((int(rest.sum()), cov.shape[-1]))
        fix[:, -1] = np.sign(np.linalg.det(u @ vt))
        rotation[rest] = u @ (fix[:, :, None] * vt)
    return rotation


NEWTON_STEPS = 60
NEWTON_TOLERANCE = 1e-15  # relative size of the last Newton step on the largest eigenvalue
MIN_SEPARATION = 1e-2  # the adjugate column's length |P'(x)| >= (this x the scale)^3: a separated optimum


def quaternion_rotation(cov: np.ndarray, bound: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(R, done) for each (3, 3) cov = sum_j g_j p_j^T: the rotation taking p towards g that maximises
    trace(R^T cov), from the unit quaternion that is the eigenvector of the largest eigenvalue of Horn's symmetric
    4 x 4 matrix N of S = cov^T (Horn, JOSA A 4(4), 1987, sec. 4). Its largest eigenvalue is found as Theobald's
    QCP does (Acta Cryst. A61, 2005): Newton's method on N's characteristic polynomial
    x^4 + c2 x^2 + c1 x + c0 (c2 = -2 ||S||_F^2, c1 = -8 det S, c0 = det N), from sqrt(3) ||S||_F or `bound` if
    smaller, which bound it from above (Newton from above the largest root of a polynomial with real roots
    descends to it); the eigenvector is the largest column of the adjugate of N - x I. Written on the entries as
    separate arrays. done is False where the largest eigenvalue is not well separated (the optimum is not unique:
    a zero or rank-1 cov) or Newton has not settled."""
    n = len(cov)
    sxx, syx, szx, sxy, syy, szy, sxz, syz, szz = np.ascontiguousarray(cov.reshape(n, 9).T)  # S_ab = sum p_a g_b
    trace = sxx + syy + szz
    m = [[trace, syz - szy, szx - sxz, sxy - syx],
         [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
         [szx - sxz, sxy + syx, syy - sxx - szz, syz + szy],
         [sxy - syx, szx + sxz, syz + szy, szz - sxx - syy]]
    squares = sum(v * v for v in (sxx, syx, szx, sxy, syy, szy, sxz, syz, szz))
    c2, c0 = -2.0 * squares, _det4(m)
    c1 = -8.0 * (sxx * (syy * szz - syz * szy) - sxy * (syx * szz - syz * szx) + sxz * (syx * szy - syy * szx))
    x = np.sqrt(3.0 * squares) if bound is None else np.minimum(np.sqrt(3.0 * squares), bound)
    settled = np.zeros(n, bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(NEWTON_STEPS):
            x2 = x * x
            step = ((x2 + c2) * x2 + c1 * x + c0) / ((4.0 * x2 + 2.0 * c2) * x + c1)
            x = np.where(np.isfinite(step), x - step, x)
            settled = np.abs(step) <= NEWTON_TOLERANCE * np.abs(x)
            if settled.all():
                break
        for i in range(4):
            m[i][i] = m[i][i] - x
        adjugate = _adjugate4(m)  # symmetric: its columns are its rows
        lengths = np.stack([sum(v * v for v in row) for row in adjugate])
        best = np.argmax(lengths, 0)
        q = [np.choose(best, [adjugate[i][j] for i in range(4)]) for j in range(4)]
        length = np.sqrt(lengths.max(0))
        scale = np.maximum(np.abs(x), np.sqrt(squares))
        done = settled & (length > (MIN_SEPARATION * scale) ** 3) & (length > 0)
        w, a, b, c = (v / length for v in q)
    rotation = np.stack([w * w + a * a - b * b - c * c, 2 * (a * b - w * c), 2 * (a * c + w * b),
                         2 * (a * b + w * c), w * w - a * a + b * b - c * c, 2 * (b * c - w * a),
                         2 * (a * c - w * b), 2 * (b * c + w * a), w * w - a * a - b * b + c * c], 1).reshape(n, 3, 3)
    rotation[~done] = np.nan
    return rotation, done


def _minors(m):
    """The 2 x 2 minors of a 4 x 4 matrix's top rows (s) and bottom rows (c), the pieces of its determinant and
    adjugate (Laplace expansion along the row pairs)."""
    s = [m[0][0] * m[1][1] - m[1][0] * m[0][1], m[0][0] * m[1][2] - m[1][0] * m[0][2],
         m[0][0] * m[1][3] - m[1][0] * m[0][3], m[0][1] * m[1][2] - m[1][1] * m[0][2],
         m[0][1] * m[1][3] - m[1][1] * m[0][3], m[0][2] * m[1][3] - m[1][2] * m[0][3]]
    c = [m[2][0] * m[3][1] - m[3][0] * m[2][1], m[2][0] * m[3][2] - m[3][0] * m[2][2],
         m[2][0] * m[3][3] - m[3][0] * m[2][3], m[2][1] * m[3][2] - m[3][1] * m[2][2],
         m[2][1] * m[3][3] - m[3][1] * m[2][3], m[2][2] * m[3][3] - m[3][2] * m[2][3]]
    return s, c


def _det4(m):
    s, c = _minors(m)
    return s[0] * c[5] - s[1] * c[4] + s[2] * c[3] + s[3] * c[2] - s[4] * c[1] + s[5] * c[0]


def _adjugate4(m):
    s, c = _minors(m)
    return [[m[1][1] * c[5] - m[1][2] * c[4] + m[1][3] * c[3], -m[0][1] * c[5] + m[0][2] * c[4] - m[0][3] * c[3],
             m[3][1] * s[5] - m[3][2] * s[4] + m[3][3] * s[3], -m[2][1] * s[5] + m[2][2] * s[4] - m[2][3] * s[3]],
            [-m[1][0] * c[5] + m[1][2] * c[2] - m[1][3] * c[1], m[0][0] * c[5] - m[0][2] * c[2] + m[0][3] * c[1],
             -m[3][0] * s[5] + m[3][2] * s[2] - m[3][3] * s[1], m[2][0] * s[5] - m[2][2] * s[2] + m[2][3] * s[1]],
            [m[1][0] * c[4] - m[1][1] * c[2] + m[1][3] * c[0], -m[0][0] * c[4] + m[0][1] * c[2] - m[0][3] * c[0],
             m[3][0] * s[4] - m[3][1] * s[2] + m[3][3] * s[0], -m[2][0] * s[4] + m[2][1] * s[2] - m[2][3] * s[0]],
            [-m[1][0] * c[3] + m[1][1] * c[1] - m[1][2] * c[0], m[0][0] * c[3] - m[0][1] * c[1] + m[0][2] * c[0],
             -m[3][0] * s[3] + m[3][1] * s[1] - m[3][2] * s[0], m[2][0] * s[3] - m[2][1] * s[1] + m[2][2] * s[0]]]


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
    m = np.matmul(a.transpose(0, 2, 1), b)  # orthogonal_procrustes(a, b): R = U V^T of m's SVD
    rotation = orthogonal_factor(m)
    scale = np.einsum("nij,nij->n", rotation, m)[:, None, None]  # trace(R^T m): the singular values' sum
    return np.matmul((pred0 - t2) / s2, rotation.transpose(0, 2, 1)) * scale * s1 + t1


POLAR_STEPS = 30
POLAR_TOLERANCE = 1e-14  # the largest change of an entry of R (entries are at most 1) in the last step
POLAR_MIN_DET = 1e-9  # |det m| / ||m||_F^3 below this: near singular, left to the SVD


def orthogonal_factor(m: np.ndarray) -> np.ndarray:
    """U V^T of each (3, 3) matrix's SVD (its orthogonal polar factor; a reflection where det m < 0), by Newton's
    iteration X <- (g X + X^-T / g) / 2 with Higham's Frobenius-norm scaling g (Higham, Functions of Matrices, 2008,
    sec. 8.6), written on the nine entries as arrays (X^-T is the cofactor matrix over the determinant); near
    singular matrices, and any the iteration has not settled, through the SVD."""
    n = len(m)
    x = list(np.ascontiguousarray(m.reshape(n, 9).T))
    a, b, c, d, e, f, g, h, i = x
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    with np.errstate(invalid="ignore"):
        usable = np.abs(det) > POLAR_MIN_DET * np.sqrt(sum(v * v for v in x)) ** 3
    x = [v[usable] for v in x]
    change = np.zeros(len(x[0]))
    for _ in range(POLAR_STEPS if len(x[0]) else 0):
        a, b, c, d, e, f, g, h, i = x
        cof = [e * i - f * h, f * g - d * i, d * h - e * g, c * h - b * i, a * i - c * g, b * g - a * h,
               b * f - c * e, c * d - a * f, a * e - b * d]
        inverse_det = 1.0 / (a * cof[0] + b * cof[1] + c * cof[2])
        gamma = np.sqrt(np.sqrt(sum(v * v for v in cof) / sum(v * v for v in x)) * np.abs(inverse_det))
        keep, add = 0.5 * gamma, 0.5 * inverse_det / gamma
        new = [keep * xv + add * cv for xv, cv in zip(x, cof)]
        change = np.max([np.abs(nv - xv) for nv, xv in zip(new, x)], axis=0)
        x = new
        if change.max() < POLAR_TOLERANCE:
            break
    out = np.empty((n, 9))
    if len(change):
        out[usable] = np.stack(x, 1)
    done = np.zeros(n, bool)
    done[np.flatnonzero(usable)[change < 100 * POLAR_TOLERANCE]] = True
    out = out.reshape(n, 3, 3)
    if (~done).any():
        u, _, vt = np.linalg.svd(m[~done])
        out[~done] = u @ vt
    return out


def finite(points: np.ndarray, axes: int = 1) -> np.ndarray:
    """np.isfinite(points).all() over the last `axes` axes, from one sum (a NaN or an infinity makes the sum not
    finite; numpy's all() over a small last axis is slow)."""
    letters = "abcdefgh"[: points.ndim]
    with np.errstate(invalid="ignore", over="ignore"):
        return np.isfinite(np.einsum(f"{letters}->{letters[: points.ndim - axes]}", points))


def joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """|| pred - gt || per joint, (N, J)."""
    return lengths(pred - gt)


def lengths(vectors: np.ndarray) -> np.ndarray:
    """|| v || over the last axis."""
    return np.sqrt(np.einsum("...k,...k->...", vectors, vectors))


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
    """FreiHAND's EvalUtil.get_measures (utils/eval_util.py:53-94): per keypoint index, the mean and the median of
    its valid errors and the AUC of its PCK curve (PCK(t) = share <= t; trapezoid area / trapezoid of ones); then
    the mean over the keypoints that have a measurement. errors, valid (N, J)."""
    means, medians, aucs, curves = [], [], [], []
    norm = trapezoid(np.ones_like(thresholds), thresholds)
    for j in range(errors.shape[1]):
        e = np.sort(errors[valid[:, j], j])
        if not len(e):
            continue
        curve = np.searchsorted(e, thresholds, side="right") / len(e)
        means.append(e.mean())
        medians.append(np.median(e))
        aucs.append(trapezoid(curve, thresholds) / norm)
        curves.append(curve)
    if not means:
        return {"mean": None, "median": None, "auc": None}
    return {"mean": float(np.mean(means)), "median": float(np.mean(medians)), "auc": float(np.mean(aucs))}


def threshold_bins(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """np.searchsorted(thresholds, errors): for each (finite) error the index of the first threshold >= it, or
    len(thresholds) past the last. For evenly spaced thresholds (t_k = t_0 + k step exactly, as np.linspace makes
    them) by arithmetic, one step back or forward where the division rounded across a threshold: a binary search
    per error costs several times more. Returns float64 (small integers)."""
    n, t0 = len(thresholds), thresholds[0]
    step = (thresholds[-1] - t0) / (n - 1)
    if n < 2 or not np.array_equal(t0 + np.arange(n) * step, thresholds):
        return np.searchsorted(thresholds, errors).astype(np.float64)
    bins = np.ceil((errors - t0) / step)
    np.clip(bins, 0, n, out=bins)
    bins -= (bins > 0) & (t0 + (bins - 1) * step >= errors)
    bins += (bins < n) & (t0 + bins * step < errors)
    return bins


def trapezoid(y: np.ndarray, x: np.ndarray) -> float:
    """The trapezoidal rule's area under y(x), as numpy 2's np.trapezoid computes it (numpy 1.x names it trapz)."""
    y, x = np.asarray(y, np.float64), np.asarray(x, np.float64)
    return float((np.diff(x) * (y[1:] + y[:-1]) / 2.0).sum())


def auc(curve: np.ndarray, thresholds: np.ndarray) -> float:
    return float(trapezoid(curve, thresholds) / (thresholds[-1] - thresholds[0]))
