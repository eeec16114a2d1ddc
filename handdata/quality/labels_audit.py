"""`handdata audit DATASET --report DIR`: checks of every hand's labels, for any dataset, vectorised over hands.

Each check has a reason code, a per-hand measure and a threshold (all in THRESHOLDS, with why):
  bone_length_3d   a 3D bone whose length differs from the same sequence's and side's median length of that bone
                   by more than 25% (a hand's bones do not change length: a bad fit, a swapped joint). value: ratio
  reprojection_2d  2D joints farther from the projection of the 3D joints through the row's camera (pinhole
                   intrinsics or fisheye624) than max(8 px, 8% of the hand's 2D size): 2D and 3D disagree. value: px
  temporal_jump    a frame whose mean joint acceleration |X(t+1) - 2 X(t) + X(t-1)| (3D, same camera, equal frame
                   steps) is at once above 1 cm and above the sequence's median + 10 MADs, and the largest of its two
                   neighbours' (a spike, not the frames around it). value: m
  frame_offset     a sequence whose 2D agrees better with the 3D of another frame (offsets -3..3) than with its own:
                   the median reprojection error at the best offset below 60% of the error at offset 0 (and above
                   3 px there): a sequence shifted in time. Every hand of the sequence is flagged. value: offset
  side_swap        a hand closer (mean joint distance, 3D, else 2D) to the other side's hand in the previous and
                   next frames than to its own, by a factor 2: left and right exchanged in that frame. value: ratio
  outside_image, duplicate_joint, collapsed_hand, finger_order: the 2D checks of the EpicHands audit
                   (handdata.quality.audit), vectorised, on hands whose 2D is annotated alone (no 3D); a hand
                   with 3D is checked for duplicate joints in 3D (within 1% of its 3D size).
Outputs in DIR: flags.parquet (sample_id, side, joint, reason, value, threshold, unit), summary.json, report.html
(histograms of each measure with its threshold, and a gallery of flagged hands), and a label layer `audit` with
`{side}_audit_flags` (the reasons per hand), which `HandCrops(exclude_flags=...)` and `handdata eval
--exclude-flags` use to leave flagged hands out.
"""

from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.core import fisheye, geometry
from handdata.core.joints import MANO21_NAMES, SKELETON_EDGES, finger_chains
from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.io.atomic import output_folder, replacing
from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import read_json

log = logging.getLogger(__name__)
THRESHOLDS = {  # reason -> (threshold, unit, why)
    "bone_length_3d": (0.25, "ratio", "bones keep their length; 25% is beyond fitting noise and foreshortening-free"),
    "reprojection_2d": (8.0, "px", "max(8 px, 8% of the hand's 2D size): annotation noise is a few px"),
    "temporal_jump": (0.01, "m", "1 cm of acceleration in one frame, and 10 MADs above the sequence's own"),
    "frame_offset": (0.6, "ratio", "another offset's error below 60% of the aligned one's: a time shift"),
    "side_swap": (2.0, "ratio", "twice closer to the other hand than to its own, before and after"),
    "outside_image": (0.0, "px", "a valid joint outside the image"),
    "duplicate_joint": (0.01, "of the hand's size", "two joints at one place (at least 1 px)"),
    "collapsed_hand": (8.0, "px", "all valid joints within 8 px"),
    "finger_order": (-0.8, "cosine", "a finger doubling back (consecutive bones opposite)"),
}
REPROJECTION_FRACTION = 0.08
JUMP_MADS = 10.0
OFFSETS = range(-3, 4)
OFFSET_MIN_PX = 3.0
MIN_ROWS_FOR_SEQUENCE = 8
COLUMNS = ["sample_id", "sequence", "camera", "frame", "image_width", "image_height", "intrinsics"]
PARENTS = np.array([p for p, _ in SKELETON_EDGES])
CHILDREN = np.array([c for _, c in SKELETON_EDGES])


def check_reasons(names, option: str = "exclude_flags") -> None:
    """HanddataError naming the first of `names` that is not a reason the audit gives (THRESHOLDS), with a close one."""
    import difflib

    for name in names:
        if name not in THRESHOLDS:
            close = difflib.get_close_matches(str(name), list(THRESHOLDS), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise HanddataError(None, None, f"{option}: unknown reason {name!r}{hint}; the audit's: "
                                f"{', '.join(THRESHOLDS)}")


@dataclass
class AuditSummary:
    report: Path
    hands: int
    flagged: int
    counts: dict[str, int]
    flags: pa.Table


def _load(dataset) -> tuple[dict, dict]:
    from handdata.dataset.open import Dataset

    ds = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
    extra = [c for c in ("camera_model", "camera_params") if c in ds.column_names]
    per_side = [f"{s}_{c}" for s in SIDES for c in ("valid", "joints_2d", "joints_valid", "joints_3d")]
    table = ds.to_table(columns=COLUMNS + extra + per_side)
    n = table.num_rows
    rows = {"sample_id": np.array(table.column("sample_id").to_pylist(), dtype=object),
            "sequence": np.array(table.column("sequence").to_pylist(), dtype=object),
            "camera": np.array(table.column("camera").to_pylist(), dtype=object),
            "frame": table.column("frame").to_numpy(),
            "size": np.stack([table.column("image_width").to_numpy(), table.column("image_height").to_numpy()], 1),
            "intrinsics": fixed_list_to_numpy(table.column("intrinsics")).reshape(n, 4).astype(np.float64),
            "model": np.array(table.column("camera_model").to_pylist() if "camera_model" in extra else ["pinhole"] * n,
                              dtype=object),
            "params": table.column("camera_params").to_pylist() if "camera_params" in extra else [None] * n}
    hands = {}
    for side in SIDES:
        present = table.column(f"{side}_valid").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
        valid = np.nan_to_num(fixed_list_to_numpy(table.column(f"{side}_joints_valid")).reshape(n, 21)).astype(bool)
        j2 = fixed_list_to_numpy(table.column(f"{side}_joints_2d")).reshape(n, 21, 2).astype(np.float64)
        j3 = fixed_list_to_numpy(table.column(f"{side}_joints_3d")).reshape(n, 21, 3).astype(np.float64)
        valid &= present[:, None]
        hands[side] = {"present": present, "valid": valid, "j2": np.where(valid[..., None], j2, np.nan),
                       "j3": np.where(valid[..., None], j3, np.nan)}
    return rows, hands


def _project(rows: dict, points: np.ndarray) -> np.ndarray:
    """(n, 21, 3) camera-frame points -> (n, 21, 2) px through each row's camera; NaN where it has none."""
    out = np.full(points.shape[:-1] + (2,), np.nan)
    pinhole = (rows["model"] == "pinhole") & np.isfinite(rows["intrinsics"]).all(1)
    out[pinhole] = geometry.project_in_front(points[pinhole], rows["intrinsics"][pinhole])[0]
    groups: dict[tuple, list[int]] = {}  # rows of one calibration are projected together
    for i in np.flatnonzero(rows["model"] == "fisheye624"):
        if rows["params"][i] is not None:
            groups.setdefault(tuple(rows["params"][i]), []).append(i)
    for params, members in groups.items():
        out[members] = fisheye.project(points[members], np.array(params))
    return out


def _order(rows: dict) -> np.ndarray:
    """Row indices sorted by (sequence, camera, frame)."""
    return np.lexsort((rows["frame"], rows["camera"].astype(str), rows["sequence"].astype(str)))


def _neighbours(rows: dict, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row: the previous and next row of the same (sequence, camera) at an equal frame step (-1: none)."""
    n = len(order)
    prev, nxt = np.full(len(rows["frame"]), -1), np.full(len(rows["frame"]), -1)
    if n < 3:
        return prev, nxt
    key = rows["sequence"][order].astype(str).astype(object) + "\0" + rows["camera"][order].astype(str)
    same = key[1:] == key[:-1]  # row t and t + 1 (in order) belong to one sequence and camera
    step = np.diff(rows["frame"][order])
    inner = same[:-1] & same[1:] & (step[:-1] == step[1:]) & (step[1:] > 0)  # for t = 1 .. n - 2
    prev[order[1:-1][inner]] = order[:-2][inner]
    nxt[order[1:-1][inner]] = order[2:][inner]
    return prev, nxt


def audit_flags(rows: dict, hands: dict) -> tuple[list[tuple], dict[str, np.ndarray]]:
    """Every check over every hand: ([(row, side, joint, reason, value, threshold)], {reason: per-hand measures})."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN hands (no 3D, absent sides) are expected
        return _audit_flags(rows, hands)


def _audit_flags(rows: dict, hands: dict) -> tuple[list[tuple], dict[str, np.ndarray]]:
    from concurrent.futures import ThreadPoolExecutor

    flags: list[tuple] = []
    measures: dict[str, list] = {r: [] for r in THRESHOLDS}
    order = _order(rows)
    prev, nxt = _neighbours(rows, order)
    with ThreadPoolExecutor(max_workers=2) as pool:  # the sides in parallel: numpy releases the GIL
        done = list(pool.map(lambda side: _side_flags(rows, hands, side, prev, nxt), SIDES))
    for side_flags, side_measures, _ in done:
        flags += side_flags
        for reason, values in side_measures.items():
            measures[reason] += values
    aligned = {side: error for side, (_, _, error) in zip(SIDES, done)}  # the offset-0 errors, computed once
    flags += _offset_flags(rows, hands, order, measures, aligned)
    return flags, {k: np.asarray(v, np.float64) for k, v in measures.items()}


def _side_flags(rows: dict, hands: dict, side: str, prev: np.ndarray, nxt: np.ndarray
                ) -> tuple[list, dict, np.ndarray]:
    """The per-hand checks of one side: (flags, {reason: measures}, (n, 21) reprojection errors in px)."""
    flags: list[tuple] = []
    measures: dict[str, list] = {r: [] for r in THRESHOLDS}
    n = len(rows["frame"])
    h = hands[side]
    other = hands["left" if side == "right" else "right"]
    present = h["present"]
    # bone lengths (3D) against the (sequence, side) median of each bone
    lengths = np.linalg.norm(h["j3"][:, CHILDREN] - h["j3"][:, PARENTS], axis=-1)  # (n, 20), NaN if unknown
    frame = pd.DataFrame(lengths)
    frame["sequence"] = rows["sequence"]
    median = frame.groupby("sequence").transform("median").to_numpy()
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = lengths / median
    deviation = np.abs(ratio - 1)
    worst = np.nanmax(np.where(np.isfinite(deviation), deviation, -1), axis=1)
    measures["bone_length_3d"] += list(worst[present & (worst >= 0)])
    for i, b in zip(*np.nonzero(deviation > THRESHOLDS["bone_length_3d"][0])):
        flags.append((int(i), side, int(CHILDREN[b]), "bone_length_3d", float(ratio[i, b]), THRESHOLDS["bone_length_3d"][0]))
    # reprojection (2D against the 3D through the row's camera)
    projected = _project(rows, h["j3"])
    error = np.linalg.norm(projected - h["j2"], axis=-1)  # (n, 21), NaN where either is missing
    extent = np.nanmax(h["j2"], axis=1) - np.nanmin(h["j2"], axis=1) if n else np.zeros((0, 2))
    size = np.hypot(extent[:, 0], extent[:, 1]) if n else np.zeros(0)
    threshold = np.maximum(THRESHOLDS["reprojection_2d"][0], REPROJECTION_FRACTION * np.nan_to_num(size))
    hand_error = np.nanmax(np.where(np.isfinite(error), error, -1), axis=1)
    measures["reprojection_2d"] += list(hand_error[present & (hand_error >= 0)])
    for i in np.flatnonzero(hand_error > threshold):
        flags.append((int(i), side, -1, "reprojection_2d", float(hand_error[i]), float(threshold[i])))
    # temporal: acceleration spikes
    has = (prev >= 0) & present
    centre = np.where(has, np.arange(n), 0)
    acc = np.full(n, np.nan)
    p, q = np.maximum(prev, 0), np.maximum(nxt, 0)
    with np.errstate(invalid="ignore"):
        a = np.nanmean(np.linalg.norm(h["j3"][q] - 2 * h["j3"][centre] + h["j3"][p], axis=-1), axis=1)
    acc[has] = a[has]
    seq = pd.Series(acc).groupby(rows["sequence"].astype(str))
    med = seq.transform("median").to_numpy()
    mad = seq.transform(lambda s: np.nanmedian(np.abs(s - np.nanmedian(s)))).to_numpy() * 1.4826
    spike = np.isfinite(acc) & (acc > THRESHOLDS["temporal_jump"][0]) & (acc > med + JUMP_MADS * mad)
    neighbour_max = np.fmax(np.where(prev >= 0, acc[p], np.nan), np.where(nxt >= 0, acc[q], np.nan))
    spike &= ~(neighbour_max > acc)
    measures["temporal_jump"] += list(acc[np.isfinite(acc)])
    for i in np.flatnonzero(spike):
        flags.append((int(i), side, -1, "temporal_jump", float(acc[i]), THRESHOLDS["temporal_jump"][0]))
    # left/right swap: closer to the other side's hand before and after than to its own
    use3 = np.isfinite(h["j3"]).any((1, 2))
    points = np.where(use3[:, None, None], np.nan_to_num(h["j3"]), 0)
    other_points = np.nan_to_num(other["j3"])
    if not use3.any():
        points, other_points = np.nan_to_num(h["j2"]), np.nan_to_num(other["j2"])
    both = (prev >= 0) & (nxt >= 0) & present & other["present"][p] & other["present"][q] & present[p] & present[q]
    own_prev = np.linalg.norm(points - points[p], axis=-1).mean(1)
    own_next = np.linalg.norm(points - points[q], axis=-1).mean(1)
    cross_prev = np.linalg.norm(points - other_points[p], axis=-1).mean(1)
    cross_next = np.linalg.norm(points - other_points[q], axis=-1).mean(1)
    factor = THRESHOLDS["side_swap"][0]
    with np.errstate(invalid="ignore", divide="ignore"):
        swap_ratio = np.minimum(own_prev / np.maximum(cross_prev, 1e-9), own_next / np.maximum(cross_next, 1e-9))
    measures["side_swap"] += list(swap_ratio[both])
    for i in np.flatnonzero(both & (swap_ratio > factor)):
        flags.append((int(i), side, -1, "side_swap", float(swap_ratio[i]), factor))
    flags += _two_d_flags(h, rows["size"], side, measures)
    return flags, measures, error


def _two_d_flags(h: dict, size: np.ndarray, side: str, measures: dict) -> list[tuple]:
    """The 2D shape checks (shape_checks) on the hands whose 2D is annotated alone; a hand with 3D has its 2D
    checked against it (reprojection_2d), and its joints for duplicates in 3D (two joints within 1% of the hand's
    3D size): projected 2D joints may lie outside the image (amodal) or over each other (one finger behind another)
    without anything being wrong."""
    has_3d = np.isfinite(h["j3"]).all(-1).any(-1)
    flags, per_hand = shape_checks(h["j2"], h["valid"] & ~has_3d[:, None], h["present"] & ~has_3d, size)
    for code in ("collapsed_hand", "finger_order"):
        values = per_hand[code]
        measures[code] += list(values[np.isfinite(values)])
    return [(i, side, j, code, value, limit) for i, j, code, value, limit in flags] + \
        _three_d_duplicates(h, side, h["present"] & has_3d)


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


def _three_d_duplicates(h: dict, side: str, hands: np.ndarray) -> list[tuple]:
    out = []
    rows = np.flatnonzero(hands)
    a, b = np.triu_indices(21, 1)
    for start in range(0, len(rows), 100_000):
        sel = rows[start : start + 100_000]
        j3 = h["j3"][sel].astype(np.float32)
        extent = np.nanmax(j3, axis=1) - np.nanmin(j3, axis=1)
        limit = THRESHOLDS["duplicate_joint"][0] * np.sqrt((extent ** 2).sum(-1))
        gaps = np.sqrt(((j3[:, a] - j3[:, b]) ** 2).sum(-1))
        for i, pair in zip(*np.nonzero(gaps < limit[:, None])):
            for joint in (a[pair], b[pair]):
                out.append((int(sel[i]), side, int(joint), "duplicate_joint", float(gaps[i, pair]), float(limit[i])))
    return out


def _offset_flags(rows: dict, hands: dict, order: np.ndarray, measures: dict, aligned: dict) -> list[tuple]:
    """Per (sequence, camera) at equal frame steps: the offset k in -3..3 whose 3D(t + k) best matches 2D(t), from
    the median over the sequence's hands of the mean reprojection error (one vectorised pass per offset; offset 0
    is `aligned`, each side's (n, 21) reprojection errors, already computed by the reprojection check)."""
    n = len(order)
    if n < MIN_ROWS_FOR_SEQUENCE:
        return []
    key = rows["sequence"][order].astype(str).astype(object) + "\0" + rows["camera"][order].astype(str)
    group = np.zeros(n, np.int64)
    group[1:] = np.cumsum(key[1:] != key[:-1])
    steps = pd.Series(np.r_[np.diff(rows["frame"][order]), 0]).groupby(group).transform(
        lambda s: s.iloc[:-1].nunique() if len(s) > 1 else 0).to_numpy()
    sizes = np.bincount(group)
    usable = (steps == 1) & (sizes[group] >= MIN_ROWS_FOR_SEQUENCE)  # one frame step, long enough
    errors = {}
    for k in OFFSETS:
        shifted = np.arange(n) + k
        inside = (shifted >= 0) & (shifted < n)
        shifted = np.clip(shifted, 0, n - 1)
        ok = inside & (group[shifted] == group) & usable
        rows_2d, rows_3d = order, order[shifted]  # 2D of row t against 3D of row t + k, camera of row t
        parts = []
        for side in SIDES:
            h = hands[side]
            e = aligned[side][rows_2d] if k == 0 else \
                np.sqrt(((_project_rows(rows, rows_2d, h["j3"][rows_3d]) - h["j2"][rows_2d]) ** 2).sum(-1))
            parts.append(np.where(ok[:, None], e, np.nan))
        per_row = np.nanmean(np.concatenate(parts, axis=1), axis=1)
        errors[k] = pd.Series(per_row).groupby(group).median().to_numpy()
    table = np.stack([errors[k] for k in OFFSETS], 1)  # (groups, offsets)
    zero = table[:, list(OFFSETS).index(0)]
    finite = np.isfinite(table).any(1) & np.isfinite(zero)
    best = np.array(list(OFFSETS))[np.nanargmin(np.where(np.isfinite(table), table, np.inf), axis=1)]
    ratio = np.nanmin(table, axis=1) / np.where(zero > 0, zero, np.nan)
    measures["frame_offset"] += list(ratio[finite & np.isfinite(ratio)])
    out = []
    for g in np.flatnonzero(finite & (best != 0) & (zero > OFFSET_MIN_PX) & (ratio < THRESHOLDS["frame_offset"][0])):
        idx = order[group == g]
        log.info("%s camera %s: 2D agrees with the 3D %+d frames away (%.2f of the aligned error)",
                 rows["sequence"][idx[0]], rows["camera"][idx[0]], best[g], ratio[g])
        for i in idx:
            for side in SIDES:
                if hands[side]["present"][i]:
                    out.append((int(i), side, -1, "frame_offset", float(best[g]), THRESHOLDS["frame_offset"][0]))
    return out


def _project_rows(rows: dict, which: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (m, 21, 3) projected through the cameras of rows `which` (m,)."""
    sub = {"model": rows["model"][which], "intrinsics": rows["intrinsics"][which],
           "params": [rows["params"][i] for i in which] if (rows["model"][which] == "fisheye624").any() else
           [None] * len(which)}
    return _project(sub, points)


def audit(dataset, report_dir: str | Path, layer: bool = True, gallery: int = 40) -> AuditSummary:
    """Run every check on `dataset`, write the report to `report_dir` and (by default) the `audit` layer. With the
    layer, the dataset's lock is taken before its rows are read and held until the layer is written: the flags are
    those of the rows the layer is aligned with (another run writing the dataset meanwhile is refused)."""
    from contextlib import nullcontext

    from handdata.labels.layer import locked

    report_dir = report_folder(report_dir)
    with locked(dataset, "audit") if layer else nullcontext() as store:
        return _audit(dataset, report_dir, store, gallery)


def _audit(dataset, report_dir: Path, store, gallery: int) -> AuditSummary:
    from handdata.dataset.open import Dataset

    ds = Dataset(dataset, decode=False)
    rows, hands = _load(ds)
    flags, measures = audit_flags(rows, hands)
    table = pa.table({
        "sample_id": pa.array([rows["sample_id"][f[0]] for f in flags], pa.string()),
        "side": pa.array([f[1] for f in flags], pa.string()),
        "joint": pa.array([f[2] for f in flags], pa.int8()),
        "joint_name": pa.array([MANO21_NAMES[f[2]] if f[2] >= 0 else "hand" for f in flags], pa.string()),
        "reason": pa.array([f[3] for f in flags], pa.string()),
        "value": pa.array([f[4] for f in flags], pa.float32()),
        "threshold": pa.array([f[5] for f in flags], pa.float32()),
        "unit": pa.array([THRESHOLDS[f[3]][1] for f in flags], pa.string())})
    hands_total = int(sum(hands[s]["present"].sum() for s in SIDES))
    by_hand: dict[tuple[int, str], set[str]] = {}
    for f in flags:
        by_hand.setdefault((f[0], f[1]), set()).add(f[3])
    counts = {reason: sum(reason in r for r in by_hand.values()) for reason in THRESHOLDS}
    summary = {"dataset": str(dataset), "hands": hands_total, "hands_flagged": len(by_hand),
               "checks": {r: {"hands": counts[r], "threshold": t, "unit": u, "why": why}
                          for r, (t, u, why) in THRESHOLDS.items()}}
    with replacing(report_files(report_dir, table, summary, _report(ds, summary, measures, flags, rows, gallery)),
                   parents=True):  # the report lands only with the layer: a failure leaves neither changed
        if store is not None:
            _write_layer(ds, by_hand, hands, rows, store)
    return AuditSummary(report_dir / "report.html", hands_total, len(by_hand), counts, table)


REPORT_FILES = ("flags.parquet", "summary.json", "report.html")
REPORT_FORMAT = "handdata-audit-report"  # summary.json's "format": what makes a folder an earlier report


def report_folder(folder: str | Path) -> Path:
    """An audit's --report folder, looked at before the work: new, empty, or an earlier audit report and nothing
    else (handdata.io.atomic.output_folder): the report never replaces a file of the user's."""
    return output_folder(folder, _earlier_report, "an earlier audit report")


def _earlier_report(folder: Path) -> set[str] | None:
    try:
        summary = read_json(folder / "summary.json", root=folder)  # a link out of the folder is not read
    except HanddataError:
        return None
    legacy = {"dataset", "hands", "hands_flagged", "checks"}  # a report written before summaries had a format
    if isinstance(summary, dict) and (summary.get("format") == REPORT_FORMAT or legacy <= set(summary)):
        return set(REPORT_FILES)
    return None


def report_files(folder: Path, flags: pa.Table, summary: dict, html: str) -> dict:
    """An audit report's files (flags.parquet, summary.json, report.html), for handdata.io.atomic.replacing."""
    return {folder / "flags.parquet": lambda f: pq.write_table(flags, f),
            folder / "summary.json": json.dumps({"format": REPORT_FORMAT, **summary}, indent=1) + "\n",
            folder / "report.html": html}


def _report(ds, summary: dict, measures: dict, flags: list, rows: dict, gallery: int) -> str:
    import html

    from handdata.quality.audit import HandAudit, _crop_jpeg, _histogram_svg

    figures = "".join(_histogram_svg(list(measures[r][np.isfinite(measures[r])]), r, THRESHOLDS[r][1],
                                     THRESHOLDS[r][0]) for r in THRESHOLDS if len(measures[r]))
    table = "".join(f"<tr><td><code>{r}</code></td><td>{html.escape(c['why'])}</td><td>{c['threshold']} "
                    f"{html.escape(c['unit'])}</td><td>{c['hands']}</td></tr>" for r, c in summary["checks"].items())
    shown: dict[tuple[int, str], HandAudit] = {}
    for i, side, joint, reason, value, _ in flags:
        hand = shown.setdefault((i, side), HandAudit(rows["sample_id"][i], side, row=i))
        hand.flags.append((joint, reason, value))
    tiles = []
    decoded = ds.__class__(ds.path, decode=True)
    for hand in list(shown.values())[:gallery]:
        try:
            image = _crop_jpeg(decoded, hand)
        except Exception:  # noqa: BLE001 - a picture that cannot be drawn leaves its tile out, not the report
            continue
        reasons = ", ".join(sorted({c for _, c, _ in hand.flags}))
        tiles.append(f'<figure><img src="data:image/jpeg;base64,{image}"><figcaption>{html.escape(hand.sample_id)} '
                     f'{hand.side}: {html.escape(reasons)}</figcaption></figure>')
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>handdata audit</title><style>body{{font-family:"
            f"sans-serif;margin:2em}}figure{{display:inline-block;margin:6px}}figcaption{{font-size:12px;max-width:"
            f"240px}}td,th{{padding:2px 8px}}</style></head><body><h1>Audit of {html.escape(summary['dataset'])}</h1>"
            f"<p>{summary['hands']} hands, {summary['hands_flagged']} flagged.</p><table><tr><th>reason</th><th>why"
            f"</th><th>threshold</th><th>hands</th></tr>{table}</table><h2>Measures</h2>{figures}<h2>Flagged hands"
            f"</h2>{''.join(tiles)}</body></html>")


def _write_layer(ds, by_hand: dict, hands: dict, rows: dict, store) -> None:
    """The `audit` label layer: `{side}_audit_flags` per row (the reasons; empty for an audited hand without any,
    null where there is no hand), written under the lock `store` holds."""
    from handdata.labels.layer import write_layer

    index = {sid: i for i, sid in enumerate(rows["sample_id"])}
    write_layer(ds.path, "audit", _Flags(by_hand, index, {s: hands[s]["present"] for s in SIDES}),
                {"stage": "audit", "options": {"thresholds": {r: t for r, (t, _, _) in THRESHOLDS.items()}},
                 "inputs": [], "counts": {}}, store=store)


@dataclass
class _Flags:
    by_hand: dict
    index: dict
    present: dict

    def __call__(self, table: pa.Table, row0: int, ctx) -> dict:
        ids = table.column("sample_id").to_pylist()
        out = {}
        for side in SIDES:
            out[f"{side}_audit_flags"] = [
                sorted(self.by_hand.get((self.index[sid], side), ())) if self.present[side][self.index[sid]] else None
                for sid in ids]
        return out

    def part(self, row0: int, rows: int) -> "_Flags":
        return self
