"""The 2D shape rules of a hand's keypoints, vectorised over hands: a joint outside the image, a collapsed hand,
two joints at one place, a finger doubling back. Both audits apply them: the audit of every dataset
(handdata.quality.audit) and the EpicHands audit (handdata.quality.epichands_audit); thresholds in
handdata.core.audit_flags."""

from __future__ import annotations

import warnings

import numpy as np

from handdata.core.audit_flags import THRESHOLDS
from handdata.core.joints import finger_chains


def shape_checks(j2: np.ndarray, valid: np.ndarray, present: np.ndarray, size: np.ndarray
                 ) -> tuple[list[tuple], dict[str, np.ndarray]]:
    """The 2D keypoint rules the EpicHands audit introduced, vectorised over hands (n, 21, 2) px with validity
    (n, 21), presence (n,) and image sizes (n, 2): a valid joint outside the image (outside_image); all valid
    joints within 8 px (collapsed_hand: the shape rules below then say nothing); two joints closer than 1% of the
    hand's size, at least 1 px (duplicate_joint); a finger doubling back, consecutive bones with a cosine below -0.8
    (finger_order, bones shorter than the duplicate limit left out). Returns ([(hand, joint or -1, reason, value,
    threshold)], {reason: (n,) each hand's worst measure, NaN where not measured})."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # hands without valid joints give all-NaN slices
        return _shape_checks(j2, valid, present, size)


def _shape_checks(j2: np.ndarray, valid: np.ndarray, present: np.ndarray, size: np.ndarray
                  ) -> tuple[list[tuple], dict[str, np.ndarray]]:
    n = len(j2)
    out: list[tuple] = []
    j2 = np.where(valid[..., None], j2, np.nan)
    measures = {code: np.full(n, np.nan) for code in ("outside_image", "duplicate_joint", "collapsed_hand",
                                                        "finger_order")}
    w, hgt = size[:, 0:1].astype(float), size[:, 1:2].astype(float)
    with np.errstate(invalid="ignore"):
        outside = np.fmax.reduce([-j2[..., 0], j2[..., 0] - (w - 1), -j2[..., 1], j2[..., 1] - (hgt - 1)])
    has = present & valid.any(1)
    measures["outside_image"][has] = np.maximum(np.nanmax(np.where(valid, outside, -np.inf), axis=1), 0)[has]
    for i, j in zip(*np.nonzero(valid & (outside > 0))):
        out.append((int(i), int(j), "outside_image", float(outside[i, j]), 0.0))
    count = valid.sum(1)
    with np.errstate(invalid="ignore"):
        extent = np.nanmax(j2, axis=1) - np.nanmin(j2, axis=1)
    span = np.hypot(extent[:, 0], extent[:, 1])
    several = present & (count > 1)
    measures["collapsed_hand"][several] = span[several]
    collapsed = several & (span < THRESHOLDS["collapsed_hand"][0])
    for i in np.flatnonzero(collapsed):
        out.append((int(i), -1, "collapsed_hand", float(span[i]), THRESHOLDS["collapsed_hand"][0]))
    shape = several & ~collapsed
    limit = np.maximum(1.0, THRESHOLDS["duplicate_joint"][0] * np.nan_to_num(span))
    first, second = np.triu_indices(21, 1)  # the 210 joint pairs
    for start in range(0, n, 100_000):  # in chunks: (n, 210) distances
        sel = slice(start, start + 100_000)
        x, y = j2[sel, :, 0].astype(np.float32), j2[sel, :, 1].astype(np.float32)
        gaps = np.sqrt((x[:, first] - x[:, second]) ** 2 + (y[:, first] - y[:, second]) ** 2)  # NaN: never close
        closest = np.nanmin(np.where(np.isfinite(gaps), gaps, np.inf), axis=1)
        measures["duplicate_joint"][sel] = np.where(shape[sel] & np.isfinite(closest), closest, np.nan)
        close = (gaps < limit[sel, None]) & shape[sel, None]
        for i, pair in zip(*np.nonzero(close)):
            for joint in (first[pair], second[pair]):
                out.append((int(i + start), int(joint), "duplicate_joint", float(gaps[i, pair]), float(limit[i + start])))
    worst = np.ones(n)
    for chain in finger_chains():
        for a, b, c in zip(chain, chain[1:], chain[2:]):
            u, v = j2[:, b] - j2[:, a], j2[:, c] - j2[:, b]
            nu, nv = np.sqrt((u ** 2).sum(-1)), np.sqrt((v ** 2).sum(-1))
            with np.errstate(invalid="ignore", divide="ignore"):
                cosine = (u * v).sum(-1) / (nu * nv)
            ok = shape & np.isfinite(cosine) & (nu >= limit) & (nv >= limit)
            worst = np.where(ok, np.minimum(worst, cosine), worst)
            for i in np.flatnonzero(ok & (cosine < THRESHOLDS["finger_order"][0])):
                out.append((int(i), int(b), "finger_order", float(cosine[i]), THRESHOLDS["finger_order"][0]))
    measures["finger_order"][shape] = worst[shape]
    return out, measures
