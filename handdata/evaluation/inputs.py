"""What every protocol scores: the dataset's ground truth and the predictions, aligned row for row, in batches.

Predictions: a Parquet file or folder with `sample_id` and, per side, any of `{side}_joints_3d` (21 x 3, metres,
the dataset's camera frame, mano21 order) and `{side}_joints_2d` (21 x 2, pixels of the stored image); a null or
NaN value is "no prediction for that hand" (`handdata.write_predictions` writes the file). The ground truth is
read from the dataset's columns in batches of `BATCH_ROWS` rows, only the columns scoring needs; the predictions
table is read once and each batch takes its rows from it, so memory stays bounded by one batch plus the
predictions. Every value is checked where it is read: unknown or repeated sample ids, columns of another shape,
unknown columns, infinite values are errors naming the file and the first offending row.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from handdata.io.errors import HanddataError
from handdata.core.joints import NUM_JOINTS
from handdata.core.schema import SIDES, fixed_list_to_numpy

log = logging.getLogger(__name__)
BATCH_ROWS = 1 << 16
PER_SIDE = ("valid", "joints_2d", "joints_3d", "joints_valid", "bbox", "eval_box", "joints_2d_valid",
            "joints_occluded")
GT_COLUMNS = ["sample_id", "dataset", "sequence", "camera", "frame", "image_width", "image_height", "intrinsics",
              "meta"] + [f"{side}_{name}" for side in SIDES for name in PER_SIDE] + [f"{s}_audit_flags" for s in SIDES]
PREDICTION_COLUMNS = {f"{side}_joints_{kind}": (side, kind) for side in SIDES for kind in ("3d", "2d")}
GROUPS = ("sequence", "camera", "dataset", "source")
"""--by: an identity column, or `source`: where the frame comes from (HInt: ego4d, epick, newdays, from its camera
`<source>-...`; other datasets: the dataset)."""
MAX_COORDINATE = 1e6  # no hand is a million metres or pixels away: such values are garbage (and overflow errors)


@dataclass
class Hands:
    """One side of a batch of rows, as arrays. NaN where the dataset has no value."""

    present: np.ndarray  # (n,) the source gives this hand (`{side}_valid`)
    joints_3d: np.ndarray  # (n, 21, 3) metres, camera frame
    joints_2d: np.ndarray  # (n, 21, 2) stored-image pixels
    joints_valid: np.ndarray  # (n, 21) the joint's validity (3D where the row has 3D), and the hand present
    joints_2d_valid: np.ndarray  # (n, 21) 2D validity: `{side}_joints_2d_valid`, else joints_valid
    occluded: np.ndarray  # (n, 21) HInt's occlusion label (False where there is none)
    has_occlusion: np.ndarray  # (n,) the row has occlusion labels
    bbox: np.ndarray  # (n, 4)
    eval_box: np.ndarray  # (n, 4)
    annotated: np.ndarray  # (n, 21) the source's own per-joint validity, the hand's presence left out


@dataclass
class Batch:
    """Rows `start .. start + n` of the dataset with their predictions."""

    start: int
    sample_id: np.ndarray
    dataset: np.ndarray
    groups: dict[str, np.ndarray]
    frame: np.ndarray
    size: np.ndarray  # (n, 2) width, height
    intrinsics: np.ndarray  # (n, 4), NaN where unknown
    meta: pa.Array  # JSON strings, parsed on demand (meta_of)
    hands: dict[str, Hands]
    pred: dict[tuple[str, str], np.ndarray]  # (side, "3d" | "2d") -> (n, 21, k), NaN rows: no prediction

    def __len__(self) -> int:
        return len(self.sample_id)

    def meta_of(self, i: int) -> dict:
        value = self.meta[i].as_py()
        return json.loads(value) if value else {}


@dataclass
class Predictions:
    """The predictions table and, for each of its rows, the dataset row it predicts."""

    table: pa.Table
    rows: np.ndarray  # (m,) dataset row of each prediction row
    kinds: set[str]
    source: str
    where: np.ndarray = field(default=None)  # (n dataset rows,) prediction row of each dataset row, or -1


def read_predictions(path: str | Path) -> pa.Table:
    path = Path(path)
    if not path.exists():
        raise HanddataError(path, None, "missing predictions (a Parquet file or folder; handdata.write_predictions "
                            "writes one)")
    try:
        return pq.read_table(path, memory_map=True)
    except (pa.ArrowException, OSError) as exc:
        raise HanddataError(path, None, f"not readable as Parquet ({str(exc).splitlines()[0][:160]})") from None


def align(table: pa.Table, sample_ids: pa.Array, source: str) -> Predictions:
    """The predictions checked and placed: every sample_id known and given once, only known columns."""
    if "sample_id" not in table.column_names:
        raise HanddataError(source, None, f"no sample_id column (has: {', '.join(table.column_names)})")
    unknown_columns = [c for c in table.column_names if c != "sample_id" and c not in PREDICTION_COLUMNS]
    if unknown_columns:
        close = {c: _closest(c, list(PREDICTION_COLUMNS)) for c in unknown_columns}
        hint = "; ".join(f"{c} (did you mean {m}?)" if m else c for c, m in close.items())
        raise HanddataError(source, None, f"unknown prediction column{'s' * (len(close) > 1)} {hint}; the columns are "
                            f"sample_id and {', '.join(PREDICTION_COLUMNS)}")
    kinds = {PREDICTION_COLUMNS[c][1] for c in table.column_names if c in PREDICTION_COLUMNS}
    if not kinds:
        raise HanddataError(source, None, "no prediction columns ({right,left}_joints_3d, {right,left}_joints_2d)")
    ids = table.column("sample_id").combine_chunks()
    if not pa.types.is_string(ids.type) and not pa.types.is_large_string(ids.type):
        raise HanddataError(source, None, f"sample_id is {ids.type}, expected strings")
    if ids.null_count:
        raise HanddataError(source, None, "sample_id has nulls")
    index = pc.index_in(ids, value_set=sample_ids).to_numpy(zero_copy_only=False)
    unknown = np.isnan(index) if index.dtype.kind == "f" else np.zeros(len(index), bool)
    if unknown.any():
        first = ids[int(np.argmax(unknown))].as_py()
        raise HanddataError(source, f"sample_id {first}", f"not in the dataset ({int(unknown.sum())} unknown ids; "
                            "predictions for another dataset?)")
    rows = index.astype(np.int64)
    order = np.argsort(rows, kind="stable")
    repeated = np.flatnonzero(np.diff(rows[order]) == 0)
    if len(repeated):
        raise HanddataError(source, f"sample_id {ids[int(order[repeated[0]])].as_py()}", "predicted more than once")
    where = np.full(len(sample_ids), -1, np.int64)
    where[rows] = np.arange(len(rows))
    for name in PREDICTION_COLUMNS:  # shapes here (cheap); values batch by batch, as they are scored
        if name in table.column_names:
            _joints(table.column(name).slice(0, 1), PREDICTION_COLUMNS[name][1], source, name, ids)
    return Predictions(table, rows, kinds, source, where)


def _closest(name: str, known: list[str]) -> str | None:
    import difflib

    found = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    return found[0] if found else None


def _check_values(values: np.ndarray, source: str, name: str, ids: pa.Array) -> None:
    """Every joint of a given hand is finite: NaN for all 21 is "no prediction", anything else an error."""
    given = ~np.isnan(values).all((1, 2))
    with np.errstate(invalid="ignore"):
        huge = (np.abs(values) > MAX_COORDINATE).any((1, 2))
    bad = given & (~np.isfinite(values).all((1, 2)) | huge)
    if bad.any():
        first = int(np.argmax(bad))
        what = ("infinite values" if np.isinf(values[first]).any() else
                f"values beyond {MAX_COORDINATE:g} (metres or pixels)" if huge[first] else
                "NaN for some joints (NaN for all 21 means no prediction)")
        raise HanddataError(source, f"sample_id {ids[first].as_py()}", f"{name}: {what}")


def _joints(column: pa.ChunkedArray | pa.Array, kind: str, source: str, name: str, ids: pa.Array) -> np.ndarray:
    """A (nested) list column -> (n, 21, dims) float64; null rows and NaN rows are NaN (no prediction)."""
    dims = 3 if kind == "3d" else 2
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
    if fixed.values.null_count or fixed.values.values.null_count:  # a null joint inside a given row
        inner = fixed.values.values.is_null().to_numpy(zero_copy_only=False).reshape(len(fixed), -1).any(1)
        inner &= fixed.is_valid().to_numpy(zero_copy_only=False)
        if inner.any():
            raise HanddataError(source, f"sample_id {ids[int(np.argmax(inner))].as_py()}",
                                f"{name}: null values inside a row (write NaN for the whole hand: no prediction)")
    return fixed_list_to_numpy(fixed)


def batches(dataset, predictions: Predictions, batch_rows: int = BATCH_ROWS, exclude_flags=()) -> Iterator[Batch]:
    """The dataset's rows in order, `batch_rows` at a time, with their predictions (NaN where none); hands the
    audit flagged for a reason in `exclude_flags` are absent."""
    columns = [c for c in GT_COLUMNS if c in dataset.column_names]
    start = 0
    for record in dataset.iter_batches(columns):
        table = pa.Table.from_batches([record])
        for lo in range(0, table.num_rows, batch_rows):
            part = table.slice(lo, batch_rows)
            yield _batch(part, start, predictions, set(exclude_flags))
            start += part.num_rows


def _batch(table: pa.Table, start: int, predictions: Predictions, exclude: set[str] = frozenset()) -> Batch:
    n = table.num_rows

    def arr(name, shape):
        if name not in table.column_names:
            return np.full((n, *shape), np.nan)
        return fixed_list_to_numpy(table.column(name)).astype(np.float64).reshape(n, *shape)

    def bools(name, fallback):
        if name not in table.column_names:
            return fallback
        column = table.column(name)
        values = np.nan_to_num(arr(name, (NUM_JOINTS,))).astype(bool)
        given = column.is_valid().to_numpy(zero_copy_only=False)
        return np.where(given[:, None], values, fallback)

    hands = {}
    for side in SIDES:
        present = table.column(f"{side}_valid").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
        if exclude and f"{side}_audit_flags" in table.column_names:  # flagged by the audit: left out
            present &= ~np.array([bool(set(f or ()) & exclude) for f in table.column(f"{side}_audit_flags").to_pylist()],
                                 dtype=bool)
        annotated = np.nan_to_num(arr(f"{side}_joints_valid", (NUM_JOINTS,))).astype(bool)
        valid = annotated & present[:, None]
        occluded_column = f"{side}_joints_occluded"
        has_occlusion = (table.column(occluded_column).is_valid().to_numpy(zero_copy_only=False)
                         if occluded_column in table.column_names else np.zeros(n, bool))
        hands[side] = Hands(present=present, joints_3d=arr(f"{side}_joints_3d", (NUM_JOINTS, 3)),
                            joints_2d=arr(f"{side}_joints_2d", (NUM_JOINTS, 2)), joints_valid=valid,
                            joints_2d_valid=bools(f"{side}_joints_2d_valid", annotated) & present[:, None],
                            occluded=bools(occluded_column, np.zeros((n, NUM_JOINTS), bool)),
                            has_occlusion=has_occlusion, bbox=arr(f"{side}_bbox", (4,)),
                            eval_box=arr(f"{side}_eval_box", (4,)), annotated=annotated)
    where = predictions.where[start : start + n]
    has = where >= 0
    if has.all() and n and where[-1] - where[0] == n - 1 and (np.diff(where) == 1).all():
        taken = predictions.table.slice(int(where[0]), n)  # predictions in the dataset's order: no copy
    else:
        taken = predictions.table.take(pa.array(np.where(has, where, 0)))
    ids = taken.column("sample_id")
    pred = {}
    for name, (side, kind) in PREDICTION_COLUMNS.items():
        dims = 3 if kind == "3d" else 2
        out = np.full((n, NUM_JOINTS, dims), np.nan)
        if name in taken.column_names:
            values = _joints(taken.column(name), kind, predictions.source, name, ids)
            _check_values(values[has], predictions.source, name, ids.filter(pa.array(has)))
            out[has] = values[has]
        pred[(side, kind)] = out
    return Batch(start=start, sample_id=np.array(table.column("sample_id").to_pylist(), dtype=object),
                 dataset=np.array(table.column("dataset").to_pylist(), dtype=object),
                 groups=_groups(table),
                 frame=table.column("frame").to_numpy(),
                 size=np.stack([table.column("image_width").to_numpy(), table.column("image_height").to_numpy()], 1),
                 intrinsics=arr("intrinsics", (4,)), meta=table.column("meta").combine_chunks(), hands=hands, pred=pred)


def _groups(table) -> dict[str, np.ndarray]:
    from handdata.converters.hint import subset

    out = {g: np.array(table.column(g).to_pylist(), dtype=object) for g in GROUPS if g != "source"}
    out["source"] = np.array([subset(c) if d == "hint" else d for d, c in zip(out["dataset"], out["camera"])],
                             dtype=object)
    return out
