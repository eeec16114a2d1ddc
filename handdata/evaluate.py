"""`handdata eval`: a model's predictions scored against a converted dataset with the metrics WildHands reports,
one vectorized code path for every dataset.

Predictions: a Parquet file or folder with `sample_id` and, per side, any of `{side}_joints_3d` (21 x 3, metres,
the dataset's camera frame, mano21 order) and `{side}_joints_2d` (21 x 2, pixels of the stored image); a null value
is "no prediction for that hand". The ground truth is the dataset's own columns. Per hand:
- MPJPE (mm): root-relative (the wrist, mano21 joint 0, subtracted from both, the GT wrist needing only to be
  known), the mean L2 over the GT-valid joints; the means are over hands.
- PA-MPJPE (mm): the same after the similarity Procrustes alignment (scale, rotation, translation) of the
  prediction onto the GT over the valid joints (hands with at least 3 of them).
- MRRPE (mm): frames where both GT wrists are valid and both hands predicted:
  || (pred_left_root - pred_right_root) - (gt_left_root - gt_right_root) ||.
- 2D L2 (px at 224): the pixel error scaled by 224 / the crop's side, the crop being `{side}_eval_box` (EpicHands)
  or else geometry.crop_box(bbox, 1.5) of the GT box.
- 3D PCK and its AUC over 0-50 mm (root-relative, and after Procrustes): per joint index, the fraction of its
  errors under each threshold; the curve is the mean over joint indices (FreiHAND's EvalUtil, which DexYCB and
  HOT3D use), and the AUC the trapezoid area under it over 100 thresholds, divided by 50 mm.
- 2D PCK at 0.05, 0.1, 0.15: a joint is correct when its pixel error is under that fraction of the longer side of
  the GT box (`{side}_bbox`, not the crop); the fraction of all valid joints.
A GT hand without a prediction is counted (`hands_missing`) and left out of the means; a prediction for a
sample_id the dataset does not have is an error naming it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from handdata import geometry
from handdata.errors import HanddataError
from handdata.joints import NUM_JOINTS, OPENPOSE21_TO_MANO21
from handdata.schema import SIDES, fixed_list_to_numpy

log = logging.getLogger(__name__)
MM_PER_M = 1000.0
CROP_SIZE = 224
PCK_3D_THRESHOLDS_MM = np.linspace(0.0, 50.0, 100)
PCK_2D_FRACTIONS = (0.05, 0.1, 0.15)
MIN_JOINTS_PROCRUSTES = 3
GT_COLUMNS = ["sample_id", "sequence", "camera", "frame", "meta"] + [
    f"{side}_{name}" for side in SIDES for name in ("valid", "joints_2d", "joints_3d", "joints_valid", "bbox", "eval_box")]
GROUPS = ("sequence", "camera")


@dataclass
class GroundTruth:
    """The dataset's columns as arrays: per side (N, 21, 3) 3D, (N, 21, 2) 2D, (N, 21) valid, (N,) present, boxes."""

    sample_id: np.ndarray
    groups: dict[str, np.ndarray]
    joints_3d: dict[str, np.ndarray]
    joints_2d: dict[str, np.ndarray]
    joints_valid: dict[str, np.ndarray]
    present: dict[str, np.ndarray]
    bbox: dict[str, np.ndarray]
    eval_box: dict[str, np.ndarray]
    meta: list[str] = field(default_factory=list)
    frame: np.ndarray | None = None


@dataclass
class Predictions:
    """Aligned with the ground truth rows: per side and kind ("3d", "2d") an (N, 21, k) array, NaN rows where
    there is no prediction; `kinds` the kinds the file gives at all."""

    joints: dict[tuple[str, str], np.ndarray]
    kinds: set[str]
    source: str


def load_ground_truth(dataset) -> GroundTruth:
    table = dataset.to_table(columns=[c for c in GT_COLUMNS if c in dataset.column_names])
    n = table.num_rows

    def arr(name, shape):
        if name not in table.column_names:
            return np.full((n, *shape), np.nan)
        return fixed_list_to_numpy(table.column(name)).astype(np.float64).reshape(n, *shape)

    present, valid = {}, {}
    for side in SIDES:
        present[side] = table.column(f"{side}_valid").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
        valid[side] = np.nan_to_num(arr(f"{side}_joints_valid", (NUM_JOINTS,))).astype(bool) & present[side][:, None]
    return GroundTruth(
        sample_id=np.array(table.column("sample_id").to_pylist(), dtype=object),
        groups={g: np.array(table.column(g).to_pylist(), dtype=object) for g in GROUPS},
        joints_3d={s: arr(f"{s}_joints_3d", (NUM_JOINTS, 3)) for s in SIDES},
        joints_2d={s: arr(f"{s}_joints_2d", (NUM_JOINTS, 2)) for s in SIDES},
        joints_valid=valid, present=present,
        bbox={s: arr(f"{s}_bbox", (4,)) for s in SIDES}, eval_box={s: arr(f"{s}_eval_box", (4,)) for s in SIDES},
        meta=table.column("meta").to_pylist(), frame=table.column("frame").to_numpy())


def read_predictions(path: str | Path) -> pa.Table:
    path = Path(path)
    if not path.exists():
        raise HanddataError(path, None, "missing predictions (a Parquet file or folder)")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise HanddataError(path, None, f"not readable as Parquet ({str(exc).splitlines()[0][:160]})") from None


def align_predictions(table: pa.Table, gt: GroundTruth, source: str) -> Predictions:
    """The predictions reordered to the GT rows; unknown or repeated sample ids, wrong shapes and non-finite
    values are errors naming the file and the first offending sample."""
    if "sample_id" not in table.column_names:
        raise HanddataError(source, None, f"no sample_id column (has: {', '.join(table.column_names)})")
    ids = table.column("sample_id").cast(pa.string())
    if ids.null_count:
        raise HanddataError(source, None, "sample_id has nulls")
    index = pc.index_in(ids, value_set=pa.array(gt.sample_id.tolist(), pa.string())).to_numpy(zero_copy_only=False)
    unknown = np.isnan(index) if index.dtype.kind == "f" else np.zeros(len(index), bool)
    if unknown.any():
        first = ids[int(np.argmax(unknown))].as_py()
        raise HanddataError(source, f"sample_id {first}", f"not in the dataset ({int(unknown.sum())} unknown ids)")
    rows = index.astype(np.int64)
    if len(np.unique(rows)) != len(rows):
        seen, dup = set(), None
        for r in rows:
            if r in seen:
                dup = gt.sample_id[r]
                break
            seen.add(r)
        raise HanddataError(source, f"sample_id {dup}", "predicted more than once")
    joints, kinds = {}, set()
    n = len(gt.sample_id)
    for side in SIDES:
        for kind, dims in (("3d", 3), ("2d", 2)):
            name = f"{side}_joints_{kind}"
            out = np.full((n, NUM_JOINTS, dims), np.nan)
            if name in table.column_names:
                kinds.add(kind)
                values = _joints_column(table.column(name), dims, source, name, ids)
                out[rows] = values
            joints[(side, kind)] = out
    if not kinds:
        raise HanddataError(source, None, "no prediction columns ({right,left}_joints_3d, {right,left}_joints_2d)")
    return Predictions(joints, kinds, source)


def _joints_column(column: pa.ChunkedArray, dims: int, source: str, name: str, ids: pa.Array) -> np.ndarray:
    """A (nested) list column -> (N, 21, dims) float64, NaN for null rows."""
    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    target = pa.list_(pa.list_(pa.float64(), dims), NUM_JOINTS)
    try:
        fixed = column.cast(target)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError):
        fixed = None
    if fixed is None:
        values = column.to_pylist()
        bad = next((i for i, v in enumerate(values) if v is not None and np.shape(v) != (NUM_JOINTS, dims)), None)
        raise HanddataError(source, f"sample_id {ids[bad or 0].as_py()}",
                            f"{name}: expected {NUM_JOINTS} x {dims} numbers per row" +
                            (f", got shape {np.shape(values[bad])}" if bad is not None else f" (type {column.type})"))
    values = fixed_list_to_numpy(fixed)
    rows_given = fixed.is_valid().to_numpy(zero_copy_only=False)
    finite = np.isfinite(values).all((1, 2))
    if (rows_given & ~finite).any():
        first = int(np.argmax(rows_given & ~finite))
        raise HanddataError(source, f"sample_id {ids[first].as_py()}", f"{name}: holds NaN, infinite or null values")
    return values


# --------------------------------------------------------------------------------------------- the metrics


def procrustes_align(pred: np.ndarray, gt: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The similarity transform (s, R, t) minimising sum_j w_j || s R pred_j + t - gt_j ||^2, applied to pred.
    (N, J, 3) points, (N, J) 0/1 weights; rows with fewer than 3 weighted joints come back unaligned (NaN)."""
    w = weights.astype(np.float64)[..., None]
    count = w.sum(1, keepdims=True)
    enough = count[:, 0, 0] >= MIN_JOINTS_PROCRUSTES
    count = np.maximum(count, 1)
    pred0, gt0 = np.nan_to_num(pred), np.nan_to_num(gt)
    mu_p, mu_g = (w * pred0).sum(1, keepdims=True) / count, (w * gt0).sum(1, keepdims=True) / count
    p, g = (pred0 - mu_p) * w, (gt0 - mu_g) * w
    cov = np.matmul(g.transpose(0, 2, 1), p)  # sum_j g_j p_j^T
    u, sigma, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))  # no reflections
    fix = np.ones_like(sigma)
    fix[:, -1] = d
    rotation = u @ (fix[:, :, None] * vt)
    var_p = (p ** 2).sum((1, 2))
    scale = (sigma * fix).sum(1) / np.where(var_p > 0, var_p, 1)
    aligned = scale[:, None, None] * np.matmul(pred0 - mu_p, rotation.transpose(0, 2, 1)) + mu_g
    aligned[~enough] = np.nan
    return aligned


def pck_curve(errors: np.ndarray, valid: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """FreiHAND's EvalUtil: per joint index, the fraction of its valid errors <= each threshold; then the mean over
    joint indices that have any. errors, valid (N, J) -> (T,)."""
    per_joint = []
    for j in range(errors.shape[1]):
        e = np.sort(errors[valid[:, j], j])
        if len(e):
            per_joint.append(np.searchsorted(e, thresholds, side="right") / len(e))  # the share <= each threshold
    return np.mean(per_joint, 0) if per_joint else np.full(len(thresholds), np.nan)


def auc(curve: np.ndarray, thresholds: np.ndarray) -> float:
    return float(np.trapezoid(curve, thresholds) / (thresholds[-1] - thresholds[0]))


@dataclass
class HandErrors:
    """Per-hand results of one side: errors per joint (N, 21) (NaN where not scored) and which hands count."""

    mpjpe: np.ndarray  # (N, 21) mm, root-relative
    pa: np.ndarray  # (N, 21) mm, after Procrustes
    px224: np.ndarray  # (N, 21) px in the 224 crop
    px: np.ndarray  # (N, 21) px in the image
    box_side: np.ndarray  # (N,) the GT box's longer side, px
    valid_3d: np.ndarray  # (N, 21) joints scored in 3D
    valid_2d: np.ndarray
    gt_3d: np.ndarray  # (N,) hands with scorable 3D GT
    gt_2d: np.ndarray
    pred_3d: np.ndarray  # (N,) hands predicted in 3D
    pred_2d: np.ndarray


def hand_errors(gt: GroundTruth, pred: Predictions, side: str) -> HandErrors:
    g3, g2, valid = gt.joints_3d[side], gt.joints_2d[side], gt.joints_valid[side]
    p3, p2 = pred.joints[(side, "3d")], pred.joints[(side, "2d")]
    root_known = np.isfinite(g3[:, 0]).all(-1)
    valid_3d = valid & np.isfinite(g3).all(-1) & root_known[:, None]
    gt_3d = valid_3d.any(1)
    pred_3d = np.isfinite(p3).all((1, 2))
    with np.errstate(invalid="ignore"):
        rel_error = np.linalg.norm((p3 - p3[:, :1]) - (g3 - g3[:, :1]), axis=-1) * MM_PER_M
        aligned = procrustes_align(p3, g3, valid_3d & pred_3d[:, None])
        pa_error = np.linalg.norm(aligned - g3, axis=-1) * MM_PER_M
    scored_3d = valid_3d & pred_3d[:, None]
    valid_2d = valid & np.isfinite(g2).all(-1)
    pred_2d = np.isfinite(p2).all((1, 2))
    crop = np.where(np.isfinite(gt.eval_box[side]).all(1, keepdims=True), gt.eval_box[side],
                    geometry.crop_box(gt.bbox[side], 1.5))
    crop_side = crop[:, 2] - crop[:, 0]
    box_side = np.maximum(gt.bbox[side][:, 2] - gt.bbox[side][:, 0], gt.bbox[side][:, 3] - gt.bbox[side][:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        px = np.linalg.norm(p2 - g2, axis=-1)
        px224 = px * CROP_SIZE / crop_side[:, None]
    usable_crop = np.isfinite(crop_side) & (crop_side > 0)
    valid_2d &= usable_crop[:, None]
    gt_2d = valid_2d.any(1)
    scored_2d = valid_2d & pred_2d[:, None]
    nan = np.float64(np.nan)
    return HandErrors(mpjpe=np.where(scored_3d, rel_error, nan), pa=np.where(scored_3d, pa_error, nan),
                      px224=np.where(scored_2d, px224, nan), px=np.where(scored_2d, px, nan), box_side=box_side,
                      valid_3d=scored_3d, valid_2d=scored_2d, gt_3d=gt_3d, gt_2d=gt_2d, pred_3d=pred_3d, pred_2d=pred_2d)


def _hand_means(errors: np.ndarray, hands: np.ndarray) -> np.ndarray:
    """Per hand, the mean over its scored joints (the rows of `hands`)."""
    e = errors[hands]
    counts = np.isfinite(e).sum(1)
    with np.errstate(invalid="ignore"):
        return np.nansum(e, 1)[counts > 0] / counts[counts > 0]


def _mean(values: list[np.ndarray]) -> float | None:
    values = np.concatenate(values) if values else np.zeros(0)
    return float(values.mean()) if len(values) else None


def score(gt: GroundTruth, pred: Predictions, rows: np.ndarray | None = None) -> dict[str, Any]:
    """The metrics and counts over the GT rows `rows` (a boolean mask; all by default)."""
    n = len(gt.sample_id)
    rows = np.ones(n, bool) if rows is None else rows
    per_side = {side: hand_errors(gt, pred, side) for side in SIDES}
    metrics: dict[str, Any] = {}
    counts = {"hands": 0, "hands_predicted": 0, "hands_missing": 0, "frames_mrrpe": 0,
              "hands_3d": 0, "hands_3d_predicted": 0, "hands_2d": 0, "hands_2d_predicted": 0,
              "hands_too_few_joints_for_procrustes": 0}
    groups = {"right": ["right"], "left": ["left"], "all": list(SIDES)}
    has_3d, has_2d = "3d" in pred.kinds, "2d" in pred.kinds
    for side, e in per_side.items():
        gt_hand = ((e.gt_3d & has_3d) | (e.gt_2d & has_2d)) & rows
        predicted = gt_hand & ((~(e.gt_3d & has_3d) | e.pred_3d) & (~(e.gt_2d & has_2d) | e.pred_2d))
        counts["hands"] += int(gt_hand.sum())
        counts["hands_predicted"] += int(predicted.sum())
        counts["hands_missing"] += int((gt_hand & ~predicted).sum())
        if has_3d:
            counts["hands_3d"] += int((e.gt_3d & rows).sum())
            counts["hands_3d_predicted"] += int((e.gt_3d & e.pred_3d & rows).sum())
            counts["hands_too_few_joints_for_procrustes"] += int(
                ((e.valid_3d.sum(1) < MIN_JOINTS_PROCRUSTES) & e.gt_3d & e.pred_3d & rows).sum())
        if has_2d:
            counts["hands_2d"] += int((e.gt_2d & rows).sum())
            counts["hands_2d_predicted"] += int((e.gt_2d & e.pred_2d & rows).sum())
    if has_3d:
        for key, attr in (("mpjpe_mm", "mpjpe"), ("pa_mpjpe_mm", "pa")):
            metrics[key] = {name: _mean([_hand_means(getattr(per_side[s], attr), per_side[s].gt_3d & per_side[s].pred_3d
                                                     & rows) for s in sides]) for name, sides in groups.items()}
        for key, attr in (("auc_3d_0_50mm", "mpjpe"), ("auc_pa_3d_0_50mm", "pa")):
            metrics[key] = {}
            for name, sides in groups.items():
                errors = np.concatenate([getattr(per_side[s], attr)[rows] for s in sides])
                valid = np.isfinite(errors)
                metrics[key][name] = None if not valid.any() else auc(pck_curve(errors, valid, PCK_3D_THRESHOLDS_MM),
                                                                       PCK_3D_THRESHOLDS_MM)
        metrics["mrrpe_mm"], counts["frames_mrrpe"] = _mrrpe(gt, pred, rows)
    if has_2d:
        metrics["l2_224_px"] = {name: _mean([_hand_means(per_side[s].px224, per_side[s].gt_2d & per_side[s].pred_2d
                                                         & rows) for s in sides]) for name, sides in groups.items()}
        for fraction in PCK_2D_FRACTIONS:
            metrics[f"pck_2d_{fraction:g}"] = {}
            for name, sides in groups.items():
                hits, total = 0, 0
                for s in sides:
                    e = per_side[s]
                    scored = e.valid_2d[rows] & np.isfinite(e.box_side[rows])[:, None]
                    with np.errstate(invalid="ignore"):
                        hits += int((e.px[rows] <= fraction * e.box_side[rows][:, None])[scored].sum())
                    total += int(scored.sum())
                metrics[f"pck_2d_{fraction:g}"][name] = hits / total if total else None
    return {"metrics": metrics, "counts": counts}


def _mrrpe(gt: GroundTruth, pred: Predictions, rows: np.ndarray) -> tuple[float | None, int]:
    wrists_valid = gt.joints_valid["right"][:, 0] & gt.joints_valid["left"][:, 0]
    gt_r, gt_l = gt.joints_3d["right"][:, 0], gt.joints_3d["left"][:, 0]
    p_r, p_l = pred.joints[("right", "3d")][:, 0], pred.joints[("left", "3d")][:, 0]
    usable = rows & wrists_valid & np.isfinite(gt_r).all(1) & np.isfinite(gt_l).all(1)
    usable &= np.isfinite(p_r).all(1) & np.isfinite(p_l).all(1)
    if not usable.any():
        return None, 0
    error = np.linalg.norm((p_l - p_r)[usable] - (gt_l - gt_r)[usable], axis=1) * MM_PER_M
    return float(error.mean()), int(usable.sum())


# ------------------------------------------------------------------------------------------------ the command


@dataclass
class EvalInputs:
    """A dataset's ground truth and the predictions aligned to its rows, read once (for scoring and exporting)."""

    dataset: str
    gt: GroundTruth
    pred: Predictions


def load_inputs(dataset, predictions: str | Path | pa.Table) -> EvalInputs:
    from handdata import open as open_dataset

    data = dataset if hasattr(dataset, "to_table") else open_dataset(dataset)
    source = str(predictions) if not isinstance(predictions, pa.Table) else "<table>"
    table = predictions if isinstance(predictions, pa.Table) else read_predictions(predictions)
    gt = load_ground_truth(data)
    return EvalInputs(str(getattr(data, "path", dataset)), gt, align_predictions(table, gt, source))


def evaluate(dataset, predictions: str | Path | pa.Table, by: str | None = None) -> dict[str, Any]:
    """The JSON report: {"dataset", "predictions", "metrics", "counts"} (+ "by": {group: {metrics, counts}})."""
    return report(load_inputs(dataset, predictions), by)


def report(inputs: EvalInputs, by: str | None = None) -> dict[str, Any]:
    gt, pred = inputs.gt, inputs.pred
    result = {"dataset": inputs.dataset, "predictions": pred.source, **score(gt, pred)}
    if by is not None:
        if by not in GROUPS:
            raise HanddataError(None, None, f"--by {by!r}: expected one of {', '.join(GROUPS)}")
        keys = gt.groups[by]
        result["by"] = {str(k): score(gt, pred, keys == k) for k in sorted(set(keys.tolist()))}
    counts = result["counts"]
    if counts["hands_missing"]:
        log.warning("%d of %d hands have no prediction; they are left out of the means", counts["hands_missing"],
                    counts["hands"])
    return result


def export_egoexo4d(inputs: EvalInputs, path: str | Path) -> int:
    """Predictions in Ego-Exo4D's evaluation format, {take_uid: {frame: {"right_hand_3d", "left_hand_3d"}}} (21 x 3,
    metres, Aria camera frame, the OpenPose joint order its evaluate.py compares), for the official script.
    Returns the number of hands written."""
    from handdata.shards import write_json_atomic

    gt, pred, source = inputs.gt, inputs.pred, inputs.pred.source
    if "3d" not in pred.kinds:
        raise HanddataError(source, None, "--export egoexo4d needs {right,left}_joints_3d predictions")
    to_openpose = np.argsort(OPENPOSE21_TO_MANO21)  # openpose[k] = mano21[to_openpose[k]]
    out: dict[str, dict[str, dict]] = {}
    written = 0
    for i, meta in enumerate(gt.meta):
        take = json.loads(meta).get("take_uid") if meta else None
        if take is None:
            raise HanddataError(inputs.dataset, gt.sample_id[i], "no take_uid in meta: not an Ego-Exo4D dataset")
        for side in SIDES:
            joints = pred.joints[(side, "3d")][i]
            if np.isfinite(joints).all():
                out.setdefault(take, {}).setdefault(str(int(gt.frame[i])), {})[f"{side}_hand_3d"] = \
                    joints[to_openpose].tolist()
                written += 1
    write_json_atomic(Path(path), out)
    return written
