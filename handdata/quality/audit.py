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
                   (handdata.quality.epichands_audit), vectorised, on hands whose 2D is annotated alone (no 3D); a hand
                   with 3D is checked for duplicate joints in 3D (within 1% of its 3D size).
Outputs in DIR: flags.parquet (sample_id, side, joint, reason, value, threshold, unit), summary.json, report.html
(histograms of each measure with its threshold, and a gallery of flagged hands), and a label layer `audit` with
`{side}_audit_flags` (the reasons per hand), which `HandCrops(exclude_flags=...)` and `handdata eval
--exclude-flags` use to leave flagged hands out.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from handdata.core import fisheye, geometry
from handdata.core.joints import MANO21_NAMES, SKELETON_EDGES, finger_chains
from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.io.atomic import replacing
from handdata.io.errors import HanddataError
from handdata.core.audit_flags import THRESHOLDS, check_reasons  # noqa: F401 (check_reasons: read here too)
from handdata.core.options import RunOptions
from handdata.quality.hand_report import HandAudit, crop_jpeg, histogram_svg, report_files, report_folder
from handdata.quality.shape_rules import shape_checks

log = logging.getLogger(__name__)
REPROJECTION_FRACTION = 0.08
JUMP_MADS = 10.0
OFFSETS = range(-3, 4)
OFFSET_MIN_PX = 3.0
MIN_ROWS_FOR_SEQUENCE = 8
COLUMNS = ["sample_id", "sequence", "camera", "frame", "image_width", "image_height", "intrinsics"]
PARENTS = np.array([p for p, _ in SKELETON_EDGES])
CHILDREN = np.array([c for _, c in SKELETON_EDGES])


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


def audit_flags(rows: dict, hands: dict, swap_in_3d: dict[str, bool] | None = None
                ) -> tuple[list[tuple], dict[str, np.ndarray]]:
    """Every check over every hand: ([(row, side, joint, reason, value, threshold)], {reason: per-hand measures}).
    `swap_in_3d`: per side, whether side_swap compares hands in 3D (default: where any hand of the side has 3D;
    a job over part of a dataset is given the whole dataset's answer)."""
    if swap_in_3d is None:
        swap_in_3d = {side: bool(np.isfinite(hands[side]["j3"]).any()) for side in SIDES}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN hands (no 3D, absent sides) are expected
        return _audit_flags(rows, hands, swap_in_3d)


def _audit_flags(rows: dict, hands: dict, swap_in_3d: dict[str, bool]) -> tuple[list[tuple], dict[str, np.ndarray]]:
    from concurrent.futures import ThreadPoolExecutor

    flags: list[tuple] = []
    measures: dict[str, list] = {r: [] for r in THRESHOLDS}
    order = _order(rows)
    prev, nxt = _neighbours(rows, order)
    with ThreadPoolExecutor(max_workers=2) as pool:  # the sides in parallel: numpy releases the GIL
        done = list(pool.map(lambda side: _side_flags(rows, hands, side, prev, nxt, swap_in_3d[side]), SIDES))
    for side_flags, side_measures, _ in done:
        flags += side_flags
        for reason, values in side_measures.items():
            measures[reason] += values
    aligned = {side: error for side, (_, _, error) in zip(SIDES, done)}  # the offset-0 errors, computed once
    flags += _offset_flags(rows, hands, order, measures, aligned)
    return flags, {k: np.asarray(v, np.float64) for k, v in measures.items()}


def _side_flags(rows: dict, hands: dict, side: str, prev: np.ndarray, nxt: np.ndarray, swap_in_3d: bool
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
    if not swap_in_3d:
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


# ------------------------------------------------------------------------------------ the checks as jobs

JOB_ROWS = 1 << 16  # rows per job, at least (whole sequences: every check looks within one sequence at most)
_SIDE_SECTIONS = ("bone_length_3d", "reprojection_2d", "temporal_jump", "side_swap", "outside_image",
                  "collapsed_hand", "duplicate_joint", "finger_order")  # _side_flags' order; 3D duplicates last


def _sequence_jobs(rows: dict, job_rows: int | None = None) -> list[np.ndarray]:
    """The dataset's rows in jobs of whole sequences (sorted by name), each about `job_rows` rows or more; the
    rows of a job in dataset order."""
    job_rows = JOB_ROWS if job_rows is None else job_rows
    sequences = rows["sequence"].astype(str)
    names, which = np.unique(sequences, return_inverse=True)
    sizes = np.bincount(which, minlength=len(names))
    jobs, current, count = [], [], 0
    for k in range(len(names)):
        current.append(k)
        count += sizes[k]
        if count >= job_rows:
            jobs.append(np.flatnonzero(np.isin(which, current)))
            current, count = [], 0
    if current:
        jobs.append(np.flatnonzero(np.isin(which, current)))
    return jobs


def _take(rows: dict, hands: dict, idx: np.ndarray) -> tuple[dict, dict]:
    part = {k: ([v[i] for i in idx] if isinstance(v, list) else v[idx]) for k, v in rows.items()}
    return part, {side: {k: v[idx] for k, v in h.items()} for side, h in hands.items()}


@dataclass
class _AuditJob:
    rows: np.ndarray  # the dataset rows it checks
    columns: dict  # their columns (_load's rows)
    hands: dict  # their hands (_load's hands)


@dataclass
class _AuditTask:
    """The checks of one job's sequences; flags come back with dataset row numbers."""

    swap_in_3d: dict

    def __call__(self, job: _AuditJob, folder) -> tuple[tuple[list, dict], list]:
        flags, measures = audit_flags(job.columns, job.hands, self.swap_in_3d)
        return ([(int(job.rows[i]), *rest) for i, *rest in flags], measures), []

    @staticmethod
    def failure(job: _AuditJob, message: str):
        raise HanddataError(None, f"rows {job.rows[0]}..{job.rows[-1]}", f"auditing them, {message}")


def _checks_as_jobs(rows: dict, hands: dict, run: RunOptions) -> tuple[list[tuple], dict[str, np.ndarray]]:
    """audit_flags over the whole dataset, as jobs of whole sequences on the job runner; the flags in the order
    one pass over the dataset gives them, the measures (histograms) concatenated."""
    swap_in_3d = {side: bool(np.isfinite(hands[side]["j3"]).any()) for side in SIDES}
    parts = _sequence_jobs(rows)
    if len(parts) <= 1:
        return audit_flags(rows, hands, swap_in_3d)
    from handdata.execution.jobs import run_jobs

    jobs = (_AuditJob(idx, *_take(rows, hands, idx)) for idx in parts)
    done = {job.rows[0]: result for job, result in run_jobs(_AuditTask(swap_in_3d), jobs, run, bar="audit",
                                                            name=lambda j: f"rows {j.rows[0]}", total=len(parts))}
    results = [done[idx[0]] for idx in parts]
    flags = sorted((f for found, _ in results for f in found), key=lambda f: _flag_order(f, rows, hands))
    measures = {reason: np.concatenate([m[reason] for _, m in results]) for reason in THRESHOLDS}
    return flags, measures


def _flag_order(flag: tuple, rows: dict, hands: dict) -> tuple:
    """Where a flag stands in one pass over the whole dataset (audit_flags): per side its sections in order, rows
    ascending in each (finger_order: by the finger's joint first); then frame_offset, by (sequence, camera, frame)."""
    row, side, joint, reason = flag[:4]
    if reason == "frame_offset":
        return (1, str(rows["sequence"][row]), str(rows["camera"][row]), int(rows["frame"][row]), row,
                SIDES.index(side))
    section = len(_SIDE_SECTIONS) if reason == "duplicate_joint" and _has_3d(hands[side], row) else \
        _SIDE_SECTIONS.index(reason)
    return (0, SIDES.index(side), section, _FINGER_ORDER.get(joint, 0) if reason == "finger_order" else 0, row)


_FINGER_ORDER = {joint: k for k, joint in enumerate(b for chain in finger_chains() for b in chain[1:-1])}
"""finger_order's joint (the middle one of three along a finger) -> its place in shape_checks' loop."""


def _has_3d(hand: dict, row: int) -> bool:
    return bool(np.isfinite(hand["j3"][row]).all(-1).any())


def audit(dataset, report_dir: str | Path, layer: bool = True, gallery: int = 40,
          run: RunOptions | None = None) -> AuditSummary:
    """Run every check on `dataset`, write the report to `report_dir` and (by default) the `audit` layer. `run`:
    how the checks and the layer run (RunOptions: workers, executor; jobs of whole sequences). With the layer, the
    dataset's lock is taken before its rows are read and held until the layer is written: the flags are those of
    the rows the layer is aligned with (another run writing the dataset meanwhile is refused)."""
    from contextlib import nullcontext

    from handdata.labels.layer import locked

    report_dir = report_folder(report_dir)
    with locked(dataset, "audit") if layer else nullcontext() as store:
        return _audit(dataset, report_dir, store, gallery, run)


def _audit(dataset, report_dir: Path, store, gallery: int, run: RunOptions | None) -> AuditSummary:
    from handdata.dataset.open import Dataset

    ds = Dataset(dataset, decode=False)
    rows, hands = _load(ds)
    flags, measures = _checks_as_jobs(rows, hands, run if run is not None else RunOptions())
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
            _write_layer(ds, by_hand, hands, rows, store, run)
    return AuditSummary(report_dir / "report.html", hands_total, len(by_hand), counts, table)


def _report(ds, summary: dict, measures: dict, flags: list, rows: dict, gallery: int) -> str:
    import html


    figures = "".join(histogram_svg(list(measures[r][np.isfinite(measures[r])]), r, THRESHOLDS[r][1],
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
            image = crop_jpeg(decoded, hand)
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


def _write_layer(ds, by_hand: dict, hands: dict, rows: dict, store, run: RunOptions | None) -> None:
    """The `audit` label layer: `{side}_audit_flags` per row (the reasons; empty for an audited hand without any,
    null where there is no hand), written under the lock `store` holds."""
    from handdata.labels.layer import write_layer

    index = {sid: i for i, sid in enumerate(rows["sample_id"])}
    write_layer(ds.path, "audit", _Flags(by_hand, index, {s: hands[s]["present"] for s in SIDES}),
                {"stage": "audit", "options": {"thresholds": {r: t for r, (t, _, _) in THRESHOLDS.items()}},
                 "inputs": [], "counts": {}}, run, store=store)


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
