"""Predictions: their sample ids placed against the dataset's rows, then their values read in the dataset's order.

A predictions file is Parquet (a file, or a folder of them) with `sample_id` and, per side, any of
`{side}_joints_3d` (21 x 3, metres, the dataset's camera frame, mano21 order) and `{side}_joints_2d` (21 x 2,
pixels of the stored image); a null or NaN value is "no prediction for that hand" (`handdata.write_predictions`
writes one). `align` reads the sample ids only: every id known and given once, only known columns, the columns'
shapes. The values are read later, a batch at a time, in the dataset's order (`Predictions.part(a, b).pieces()`):
straight from the file when it lists its rows in the dataset's order (what a loop over the dataset writes), else
from buckets of dataset rows that one pass over the file writes to a private temporary folder (`spill`). Memory
stays bounded by a batch either way. Values are checked where they are read: infinite, huge or partly NaN hands are
errors naming the file and the sample id.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from handdata.core.joints import NUM_JOINTS
from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.io.errors import HanddataError, first_line
from handdata.io.paths import regular_file

log = logging.getLogger(__name__)
PREDICTION_COLUMNS = {f"{side}_joints_{kind}": (side, kind) for side in SIDES for kind in ("3d", "2d")}
MAX_COORDINATE = 1e6  # no hand is a million metres or pixels away: such values are garbage (and overflow errors)
READ_ROWS = 1 << 14  # prediction rows decoded at a time
BUCKET_ROWS = 1 << 16  # dataset rows per spilled bucket (more for datasets of over MAX_BUCKETS x this)
MAX_BUCKETS = 256  # bucket files open at once while spilling
READ_BUFFER = 1 << 20  # Parquet reads stream a column chunk through a buffer this size (not the whole chunk)


class PredictionSource:
    """The predictions' rows in the file's order: Parquet files read a batch at a time, or an Arrow table."""

    def __init__(self, name: str, table: pa.Table | None = None, files: tuple[Path, ...] = ()):
        self.name, self.table, self.files = name, table, tuple(files)
        if table is not None:
            self.schema, self.group_rows = table.schema, [[table.num_rows]]
            return
        schemas = []
        self.group_rows = []
        for path in self.files:
            metadata = self._open(path).metadata
            schemas.append(metadata.schema.to_arrow_schema())
            self.group_rows.append([metadata.row_group(k).num_rows for k in range(metadata.num_row_groups)])
        self.schema = schemas[0]
        for path, schema in zip(self.files, schemas):
            if schema.names != self.schema.names:
                raise HanddataError(path, None, f"columns {', '.join(schema.names)} differ from {self.files[0].name}'s "
                                    f"({', '.join(self.schema.names)}): one predictions folder, one set of columns")

    @classmethod
    def of(cls, predictions) -> "PredictionSource":
        """A Parquet file or folder (its files as pyarrow's dataset discovery lists them, in path order), or a table."""
        if isinstance(predictions, pa.Table):
            return cls("<table>", table=predictions)
        path = _existing(predictions)
        if path.is_file():
            return cls(str(path), files=(path,))
        import pyarrow.dataset as pads

        try:
            files = sorted(Path(f) for f in pads.dataset(path, format="parquet").files)
        except (pa.ArrowException, OSError) as exc:
            raise HanddataError(path, None, f"not readable as Parquet ({first_line(exc)})") from None
        if not files:
            raise HanddataError(path, None, "holds no Parquet file")
        return cls(str(path), files=tuple(files))

    @property
    def column_names(self) -> list[str]:
        return self.schema.names

    @property
    def num_rows(self) -> int:
        return sum(sum(rows) for rows in self.group_rows)

    def _open(self, path: Path) -> pq.ParquetFile:
        try:
            return pq.ParquetFile(regular_file(path), pre_buffer=False, buffer_size=READ_BUFFER)
        except (pa.ArrowException, OSError) as exc:
            raise HanddataError(path, None, f"not readable as Parquet ({first_line(exc)})") from None

    def read(self, columns: list[str], lo: int = 0, hi: int | None = None) -> Iterator[tuple[int, pa.Table]]:
        """(first row, table) pieces of rows lo..hi of `columns`, in the file's order, READ_ROWS at a time."""
        hi = self.num_rows if hi is None else hi
        if self.table is not None:
            for start in range(lo, hi, READ_ROWS):
                yield start, self.table.select(columns).slice(start, min(READ_ROWS, hi - start))
            return
        first = 0
        for path, groups in zip(self.files, self.group_rows):
            parquet = None  # opened once for the file's row groups this read needs
            for k, rows in enumerate(groups):
                if first + rows > lo and first < hi:
                    parquet = parquet or self._open(path)
                    yield from self._read_group(parquet, path, k, columns, first, lo, hi)
                first += rows

    def _read_group(self, parquet: pq.ParquetFile, path: Path, k: int, columns: list[str], first: int, lo: int,
                    hi: int):
        try:
            for batch in parquet.iter_batches(batch_size=READ_ROWS, row_groups=[k], columns=columns):
                start, first = first, first + batch.num_rows
                if first > lo and start < hi:  # the rows of this batch inside lo..hi
                    cut = max(lo - start, 0)
                    yield start + cut, pa.Table.from_batches([batch.slice(cut, min(hi, first) - start - cut)])
                if first >= hi:
                    return
        except (pa.ArrowException, OSError) as exc:  # damaged after its footer
            raise HanddataError(path, f"row group {k}", f"unreadable ({first_line(exc)})") from None

    def sample_id(self, row: int) -> str:
        """The sample id of one row (read again for a message: the ids are not kept with the values)."""
        return next(self.read(["sample_id"], row, row + 1))[1].column(0)[0].as_py()

    def column(self, name: str) -> pa.Array:
        """One column over every file, in the first file's type (a file that stores it otherwise is cast to it)."""
        typ = self.schema.field(name).type
        try:
            chunks = [c.cast(typ) for _, t in self.read([name]) for c in t.column(name).chunks]
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
            raise HanddataError(self.name, name, f"its type differs between the files ({str(exc)[:120]})") from None
        return pa.chunked_array(chunks, typ).combine_chunks() if chunks else pa.array([], typ)


@dataclass
class Predictions:
    """The predictions' source and, for each of its rows, the dataset row it predicts."""

    data: PredictionSource
    rows: np.ndarray  # (m,) dataset row of each prediction row, in the file's order
    kinds: set[str]
    source: str
    dataset_rows: int  # how many rows the dataset has
    columns: list[str] = field(default_factory=list)  # the prediction columns it has
    ordered: bool = True  # rows increase: the file lists them in the dataset's order
    spilled: "Spill | None" = None

    def part(self, a: int = 0, b: int | None = None) -> "PredictionPart":
        """What dataset rows a..b (default: all of them) need of the predictions (picklable: a worker reads it)."""
        b = self.dataset_rows if b is None else b
        if self.ordered:
            lo, hi = (int(x) for x in np.searchsorted(self.rows, [a, b]))
            return PredictionPart(self.source, self.columns, self.rows[lo:hi], a, b, data=self.data, span=(lo, hi))
        if self.data.table is not None:
            picked = np.flatnonzero((self.rows >= a) & (self.rows < b))
            picked = picked[np.argsort(self.rows[picked])]
            return PredictionPart(self.source, self.columns, self.rows[picked], a, b,
                                  table=self.data.table.select(self.columns + ["sample_id"]).take(pa.array(picked)))
        if self.spilled is None:
            self.spilled = Spill(self)
        return PredictionPart(self.source, self.columns, np.zeros(0, np.int64), a, b, spill=self.spilled.buckets(a, b))

    def close(self) -> None:
        if self.spilled is not None:
            self.spilled.close()
            self.spilled = None


@dataclass
class PredictionPart:
    """The predictions of dataset rows a..b, read in the dataset's order: rows span of `data` (ordered), a table
    (already sorted), or spilled bucket files (each sorted when read)."""

    source: str
    columns: list[str]
    rows: np.ndarray  # dataset rows of the predictions, increasing (ordered and table parts)
    a: int
    b: int
    data: PredictionSource | None = None
    span: tuple[int, int] = (0, 0)
    table: pa.Table | None = None
    spill: list[str] = field(default_factory=list)

    def pieces(self) -> Iterator[tuple[np.ndarray, Callable[[int], str], pa.Table]]:
        """(dataset rows, the sample id of a piece's row k (for messages), values) in increasing dataset row order."""
        if self.data is not None:
            lo, hi = self.span
            for start, table in self.data.read(self.columns, lo, hi):
                k = start - lo
                yield self.rows[k : k + table.num_rows], lambda i, at=start: self.data.sample_id(at + i), table
        elif self.table is not None:
            ids = self.table.column("sample_id")
            for k in range(0, self.table.num_rows, READ_ROWS):
                yield self.rows[k : k + READ_ROWS], lambda i, at=k: ids[at + i].as_py(), self.table.slice(k, READ_ROWS)
        else:
            for path in self.spill:
                with pa.memory_map(path) as source:
                    table = pa.ipc.open_file(source).read_all()
                rows = table.column("__row").to_numpy()
                keep = np.flatnonzero((rows >= self.a) & (rows < self.b))
                keep = keep[np.argsort(rows[keep])]
                table = table.take(pa.array(keep))
                ids = table.column("__id")
                yield rows[keep], lambda i, ids=ids: ids[i].as_py(), table.drop_columns(["__row", "__id"])


class Spill:
    """Predictions out of the dataset's order, written once into bucket files of BUCKET_ROWS dataset rows (Arrow
    IPC, in a private temporary folder removed by close()), so that any range of dataset rows reads only its
    buckets."""

    def __init__(self, pred: Predictions):
        self.bucket_rows = max(BUCKET_ROWS, -(-pred.dataset_rows // MAX_BUCKETS))
        self.folder = tempfile.mkdtemp(prefix="handdata-eval-")
        self._remove = weakref.finalize(self, shutil.rmtree, self.folder, True)  # also if the caller forgets close()
        log.info("%s: predictions not in the dataset's order; sorting them into %s", pred.source, self.folder)
        writers: dict[int, pa.ipc.RecordBatchFileWriter] = {}
        try:
            for start, table in pred.data.read(pred.columns + ["sample_id"]):
                rows = pred.rows[start : start + table.num_rows]
                bucket = rows // self.bucket_rows
                order = np.argsort(bucket, kind="stable")
                for part in np.split(order, np.flatnonzero(np.diff(bucket[order])) + 1):
                    b = int(bucket[part[0]])
                    piece = table.take(pa.array(part)).rename_columns(pred.columns + ["__id"])
                    piece = piece.append_column("__row", pa.array(rows[part]))
                    if b not in writers:
                        writers[b] = pa.ipc.new_file(self._path(b), piece.schema)
                    writers[b].write_table(piece)
        except BaseException:
            for writer in writers.values():
                writer.close()
            self.close()
            raise
        for writer in writers.values():
            writer.close()
        self.written = set(writers)

    def _path(self, bucket: int) -> str:
        return os.path.join(self.folder, f"{bucket:06d}.arrow")

    def buckets(self, a: int, b: int) -> list[str]:
        span = range(a // self.bucket_rows, (max(b, a + 1) - 1) // self.bucket_rows + 1)
        return [self._path(k) for k in span if k in self.written]

    def close(self) -> None:
        self._remove()


def align(predictions, sample_ids: pa.Array, source: str | None = None, ids_read: pa.Array | None = None) -> Predictions:
    """The predictions (a Parquet path, an Arrow table or a PredictionSource) checked and placed: every sample_id
    known and given once, only known columns, each of the shape it must have. `ids_read`: their sample_id column,
    if the caller has read it already."""
    data = predictions if isinstance(predictions, PredictionSource) else PredictionSource.of(predictions)
    source = source or data.name
    names = data.column_names
    if "sample_id" not in names:
        raise HanddataError(source, None, f"no sample_id column (has: {', '.join(names)})")
    unknown_columns = [c for c in names if c != "sample_id" and c not in PREDICTION_COLUMNS]
    if unknown_columns:
        close = {c: _closest(c, list(PREDICTION_COLUMNS)) for c in unknown_columns}
        hint = "; ".join(f"{c} (did you mean {m}?)" if m else c for c, m in close.items())
        raise HanddataError(source, None, f"unknown prediction column{'s' * (len(close) > 1)} {hint}; the columns are "
                            f"sample_id and {', '.join(PREDICTION_COLUMNS)}")
    columns = [c for c in PREDICTION_COLUMNS if c in names]
    if not columns:
        raise HanddataError(source, None, "no prediction columns ({right,left}_joints_3d, {right,left}_joints_2d)")
    kinds = {PREDICTION_COLUMNS[c][1] for c in columns}
    ids = ids_read if ids_read is not None else data.column("sample_id")
    if not pa.types.is_string(ids.type) and not pa.types.is_large_string(ids.type):
        raise HanddataError(source, None, f"sample_id is {ids.type}, expected strings")
    if ids.null_count:
        raise HanddataError(source, None, "sample_id has nulls")
    if ids.equals(sample_ids.cast(ids.type) if ids.type != sample_ids.type else sample_ids):
        index = np.arange(len(ids))  # one prediction per row, in the dataset's order: nothing to look up
    else:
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
    if len(rows):  # the columns' shapes here, on the first row (cheap); the values batch by batch, as they are scored
        head = next(data.read(columns, 0, 1))[1]
        for name in columns:
            joints(head.column(name), PREDICTION_COLUMNS[name][1], source, name, lambda k: ids[k].as_py())
    return Predictions(data, rows, kinds, source, len(sample_ids), columns, bool((np.diff(rows) > 0).all()))


def _closest(name: str, known: list[str]) -> str | None:
    import difflib

    found = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    return found[0] if found else None


def joints(column: pa.ChunkedArray | pa.Array, kind: str, source: str, name: str,
           id_of: Callable[[int], str]) -> np.ndarray:
    """A (nested) list column -> (n, 21, dims) float64; null rows and NaN rows are NaN (no prediction). Fixed-size
    lists of floats (what write_predictions writes) are read as they are; other list types are cast first."""
    dims = 3 if kind == "3d" else 2
    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    typ = column.type
    is_fixed = (pa.types.is_fixed_size_list(typ) and typ.list_size == NUM_JOINTS and
                pa.types.is_fixed_size_list(typ.value_type) and typ.value_type.list_size == dims and
                pa.types.is_floating(typ.value_type.value_type))
    fixed = column if is_fixed else None
    if fixed is None:
        try:
            fixed = column.cast(pa.list_(pa.list_(pa.float64(), dims), NUM_JOINTS))
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError):
            values = column.to_pylist()
            bad = next((i for i, v in enumerate(values) if v is not None and np.shape(v) != (NUM_JOINTS, dims)), None)
            raise HanddataError(source, f"sample_id {id_of(bad or 0)}",
                                f"{name}: expected {NUM_JOINTS} x {dims} numbers per row" +
                                (f", got shape {np.shape(values[bad])}" if bad is not None else f" (type {typ})"))
    if fixed.values.null_count or fixed.values.values.null_count:  # a null joint inside a given row
        inner = fixed.values.values.is_null().to_numpy(zero_copy_only=False).reshape(len(fixed), -1).any(1)
        inner |= fixed.values.is_null().to_numpy(zero_copy_only=False).reshape(len(fixed), -1).any(1)
        inner &= fixed.is_valid().to_numpy(zero_copy_only=False)
        if inner.any():
            raise HanddataError(source, f"sample_id {id_of(int(np.argmax(inner)))}",
                                f"{name}: null values inside a row (write NaN for the whole hand: no prediction)")
    values = fixed_list_to_numpy(fixed).astype(np.float64, copy=False)
    check_values(values, source, name, id_of)
    return values


def check_values(values: np.ndarray, source: str, name: str, id_of: Callable[[int], str]) -> None:
    """Every joint of a given hand is finite and under MAX_COORDINATE: NaN for all 21 is "no prediction", anything
    else an error. One pass finds the hands to look at: those whose sum of squares is not under MAX_COORDINATE^2
    (NaN, infinite, or large)."""
    flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
    with np.errstate(invalid="ignore", over="ignore"):  # a sum of squares under MAX^2: every value under MAX
        suspect = np.flatnonzero(~(np.einsum("nj,nj->n", flat, flat) <= MAX_COORDINATE ** 2))
    if not len(suspect):
        return
    rows = flat[suspect]
    with np.errstate(invalid="ignore"):
        bad = ~np.isnan(rows).all(1) & ~(np.abs(rows) <= MAX_COORDINATE).all(1)
    if bad.any():
        k = int(np.argmax(bad))
        first, row = int(suspect[k]), rows[k]
        with np.errstate(invalid="ignore"):
            what = ("infinite values" if np.isinf(row).any() else
                    f"values beyond {MAX_COORDINATE:g} (metres or pixels)" if (np.abs(row) > MAX_COORDINATE).any() else
                    "NaN for some joints (NaN for all 21 means no prediction)")
        raise HanddataError(source, f"sample_id {id_of(first)}", f"{name}: {what}")


def read_predictions(path: str | Path) -> pa.Table:
    """A predictions file or folder, whole (for submissions that need every column at once)."""
    path = _existing(path)
    try:
        return pq.read_table(path if path.is_dir() else regular_file(path), memory_map=True)
    except (pa.ArrowException, OSError) as exc:
        raise HanddataError(path, None, f"not readable as Parquet ({first_line(exc)})") from None


def _existing(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise HanddataError(path, None, "missing predictions (a Parquet file or folder; handdata.write_predictions "
                            "writes one)")
    return path
