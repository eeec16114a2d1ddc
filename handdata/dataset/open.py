"""`handdata.open`: a dataset folder as a map-style dataset of frames (numpy) and as column scans.

Random access goes through a row-group index built from the manifest: `ds[i]` reads the label columns of the
row group that holds row i (only the columns asked for, from a kept-open file; row groups stay in a cache
bounded in bytes), and slices the row's image bytes straight out of the memory-mapped file (`handdata.dataset.pages`:
the bytes are stored verbatim), so a random row costs about what reading a loose JPEG does. A row comes back
with fixed-size lists as numpy arrays ((21, 2) float32 joints, (21,) bool validity, ...), nulls as None, `meta`
as a dict, and the image as an RGB uint8 array (H, W, 3), or with `decode=False` as `{"bytes", "path"}`. Label layers (`layers=[...]`) are files aligned row for row and row
group for row group with the frame shards; they are read in step, never joined on strings.
"""

from __future__ import annotations

import bisect
import json
import logging
import mmap
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from handdata.io.errors import HanddataError, first_line
from handdata.io.media import decode
from handdata.dataset.pages import image_column_index, image_offsets
from handdata.io.paths import read_under
from handdata.core.schema import fixed_list_to_numpy, frame_schema
from handdata.dataset.shards import LABELS_DIR
from handdata.dataset.manifest import dataset_file, read_manifest

log = logging.getLogger(__name__)

GROUP_CACHE_BYTES = 256 << 20  # label columns of row groups kept in memory (per process), image bytes excluded
OPEN_FILES = 64


FORMATS = ("python", "numpy", "torch")


class Dataset:
    """A handdata dataset folder: `len(ds)`, `ds[i]` (a row), `ds[i:j]` and `ds[[i, j]]` (a batch: column ->
    values), `ds["column"]` (its values), `select`, `filter`, `with_format`, `with_transform`, `iter_batches`,
    `to_table`, `to_pandas`, `validate`, `info`. Views made by `select`, `filter`, `with_format` and
    `with_transform` share the folder; nothing is copied.

    Formats (`with_format`): "python" (the default: fixed-size lists as numpy arrays, nulls as None, `meta` a
    dict), "numpy" (arrays, never None: a missing list or number is NaN / False / -1 of its shape; batches and
    columns stacked into arrays), "torch" (every value a tensor, a
    number or a string, so `torch.utils.data.default_collate` takes the rows: a missing list or number is NaN
    for floats, False for bools, -1 for integers, "" for anything else; `meta` and masks are their JSON text;
    with decode=False the image is its encoded bytes as a uint8 tensor; the row's `{side}_valid` and validity
    columns say what is there)."""

    def __init__(self, path: str | Path, layers: Sequence[str] | None = None, decode: bool = True,
                 columns: Sequence[str] | None = None, rows: np.ndarray | None = None, format: str = "python",
                 transform: Callable[[dict], dict] | None = None, root: str | Path | None = None):
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        _check_version(self.path, self.manifest)
        self.layers = tuple(layers or ())
        for layer in self.layers:
            if layer not in self.manifest.get("layers", {}):
                known = ", ".join(self.manifest.get("layers", {})) or "none"
                raise HanddataError(self.path, None, f"no label layer {layer!r} (layers: {known})")
            _check_layer_version(self.path, layer, self.manifest["layers"][layer])
        _check_distinct_columns(self.path, self.manifest, self.layers)
        self.decode = decode
        if format not in FORMATS:
            raise HanddataError(None, None, f"format {format!r}: expected one of {', '.join(FORMATS)}")
        self.format, self.transform = format, transform
        self._columns = list(columns) if columns is not None else None
        self._rows = rows
        self._index: tuple[np.ndarray, list[tuple[int, int]]] | None = None
        self._files: OrderedDict = OrderedDict()
        self._groups: OrderedDict = OrderedDict()
        self._group_bytes = 0
        # --images reference: the source tree the rows' image paths are under; `root` when it has moved
        self._root = Path(root) if root is not None else Path(self.manifest["source"]["root"])
        self._root_given = root

    # ------------------------------------------------------------------------------------------ the shape

    @property
    def shards(self) -> list[dict]:
        return self.manifest["shards"]

    @property
    def column_names(self) -> list[str]:
        names = self._columns if self._columns is not None else frame_schema().names
        return names + [c for c in self._layer_columns() if self._columns is None or c in self._columns]

    def __len__(self) -> int:
        return len(self._rows) if self._rows is not None else sum(s["rows"] for s in self.shards)

    def __repr__(self) -> str:
        layers = f", layers={list(self.layers)}" if self.layers else ""
        return f"Dataset({str(self.path)!r}, {len(self)} rows{layers})"

    def __getstate__(self) -> dict:  # picklable for DataLoader workers: handles and caches stay behind
        state = dict(self.__dict__)
        state["_files"], state["_groups"], state["_group_bytes"] = OrderedDict(), OrderedDict(), 0
        return state

    def __iter__(self) -> Iterator[dict]:
        for i in range(len(self)):
            yield self[i]

    # ------------------------------------------------------------------------------------ random access

    def __getitem__(self, key):
        """`ds[i]`: row i (in this view's format, through its transform); `ds[i:j]`, `ds[[i, j]]` or an integer
        array: those rows as a batch (column -> list; numpy/torch formats stack them); `ds["column"]`: the
        column's values over the view."""
        if isinstance(key, str):
            return self.column(key)
        if isinstance(key, slice):
            return self._batch(range(*key.indices(len(self))))
        if isinstance(key, (list, tuple, np.ndarray)):
            indices = np.asarray(key)
            if indices.dtype == bool or (indices.size and not np.issubdtype(indices.dtype, np.integer)):
                raise TypeError("rows are chosen by integers (a boolean mask goes to ds.filter)")
            return self._batch(indices.tolist())
        if isinstance(key, (int, np.integer)):
            return self._row(int(key))
        raise TypeError(f"a dataset is indexed by an int, a slice, a list of ints or a column name, not "
                        f"{type(key).__name__}")

    def _row(self, i: int) -> dict[str, Any]:
        row = self.get(i)
        if self.format == "torch":
            row = {name: _torch_value(value, name) for name, value in row.items()}
        elif self.format == "numpy":
            row = {name: _numpy_value(value, name) for name, value in row.items()}
        return self.transform(row) if self.transform is not None else row

    def _batch(self, indices) -> dict[str, Any]:
        rows = [self._row(i) for i in indices]
        names = list(rows[0]) if rows else list(self.column_names)
        batch = {name: [r[name] for r in rows] for name in names}
        if self.format == "numpy":
            return {name: _stack_numpy(values) for name, values in batch.items()}
        if self.format == "torch":
            return {name: _stack_torch(values) for name, values in batch.items()}
        return batch

    def column(self, name: str):
        """The values of one column over the view: fixed-size lists as one array (n, *shape), NaN where null;
        other columns as a list (numpy format: an array)."""
        if name not in self.column_names:
            raise HanddataError(self.path, None, f"no column {name!r} (columns: {', '.join(self.column_names)})")
        if name == "image":
            return [self._row(i)["image"] for i in range(len(self))]
        column = self.to_table([name]).column(name)
        if pa.types.is_fixed_size_list(column.type):
            values = fixed_list_to_numpy(column)
            return _torch().from_numpy(np.array(values)) if self.format == "torch" else values
        values = column.to_pylist()
        return np.asarray(values) if self.format in ("numpy", "torch") else values

    def with_format(self, format: str) -> "Dataset":  # noqa: A002 (the name HF datasets uses)
        """A view whose rows and batches come in `format`: "python", "numpy" or "torch" (class docstring)."""
        return self._view(format=format)

    def with_transform(self, transform: Callable[[dict], dict] | None) -> "Dataset":
        """A view that passes every row it reads (ds[i], batches, iteration) through `transform(row) -> row`
        (after the format's conversion); None removes it. Picklable transforms work in DataLoader workers."""
        return self._view(transform=transform)

    def _view(self, **changes) -> "Dataset":
        values = dict(path=self.path, layers=self.layers, decode=self.decode, columns=self._columns, rows=self._rows,
                      format=self.format, transform=self.transform, root=self._root_given)
        values.update(changes)
        return Dataset(**values)

    def slice(self, start: int, stop: int) -> "Dataset":
        """A view of rows start..stop of this view (read a row group at a time, like the whole)."""
        base = self._rows if self._rows is not None else np.arange(len(self), dtype=np.int64)
        return self._view(rows=base[start:stop])

    def row_group_starts(self) -> np.ndarray:
        """The first row of each row group, over the whole folder (a view's rows are rows of the folder): the
        unit a streaming reader reads at once."""
        return self._row_groups()[0].copy()

    def get(self, i: int, decode: bool | None = None) -> dict[str, Any]:
        """Row i as a dict of numpy arrays and Python values (the python format, no transform); `decode` overrides
        the dataset's setting."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"row {i} of a dataset of {n} rows")
        row = int(self._rows[i % n]) if self._rows is not None else i % n
        starts, groups = self._row_groups()
        g = bisect.bisect_right(starts, row) - 1
        group = self._group(g, groups[g])
        return group.row(row - int(starts[g]), self.decode if decode is None else decode, self)

    def _row_groups(self) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """(first row of each row group over the whole dataset, (shard, row group) of each)."""
        if self._index is None:
            starts, groups, offset = [], [], 0
            for s, shard in enumerate(self.shards):
                sizes = shard.get("row_groups")
                if sizes is None:  # written before the manifest listed them: read the footer
                    metadata = self._file(s).metadata
                    sizes = [metadata.row_group(k).num_rows for k in range(metadata.num_row_groups)]
                for k, size in enumerate(sizes):
                    starts.append(offset)
                    groups.append((s, k))
                    offset += size
            self._index = (np.array(starts, dtype=np.int64), groups)
        return self._index

    def _file(self, shard: int, layer: str | None = None) -> pq.ParquetFile:
        return self._open(shard, layer).parquet

    def _open(self, shard: int, layer: str | None = None) -> "_ShardFile":
        key = (shard, layer)
        if key in self._files:
            self._files.move_to_end(key)
            return self._files[key]
        handle = _ShardFile(self._shard_path(shard, layer))
        self._files[key] = handle
        if len(self._files) > OPEN_FILES:
            self._files.popitem(last=False)[1].close()
        return handle

    def _shard_path(self, shard: int, layer: str | None = None) -> Path:
        rel = self.shards[shard]["path"]
        if layer is not None:
            rel = f"{LABELS_DIR}/{layer}/{Path(rel).name}"
        return dataset_file(self.path, rel)

    def _group(self, g: int, where: tuple[int, int]) -> "_Group":
        if g in self._groups:
            self._groups.move_to_end(g)
            return self._groups[g]
        shard, k = where
        wanted = self._columns if self._columns is not None else self.column_names
        images = self._open(shard).image_offsets(k) if "image" in wanted else None
        # with the images' places known, the row group is read without its image bytes (image.path only)
        columns = [("image.path" if c == "image" else c) for c in wanted] if images is not None else list(wanted)
        group = _Group(self._read_group(shard, k, columns), shard, images, list(wanted))
        self._groups[g] = group
        self._group_bytes += group.nbytes
        while self._group_bytes > GROUP_CACHE_BYTES and len(self._groups) > 1:
            self._group_bytes -= self._groups.popitem(last=False)[1].nbytes
        return group

    def _read_group(self, shard: int, k: int, columns: list[str] | None = None,
                    scan: dict | None = None) -> pa.Table:
        """One row group of the frame shard and of each layer, side by side (the layer's sample_id checked).
        `scan`: read by a scan, through readers of its own (kept in this dict while the scan is in the shard) rather
        than the shard's memory map (a scan's pages would stay mapped, and counted in the process's memory, until
        the map is closed)."""
        wanted = columns if columns is not None else self._columns
        frame_columns = None if wanted is None else [c for c in wanted if c in frame_schema().names or c == "image.path"]
        if wanted is not None and self.layers and "sample_id" not in frame_columns:
            frame_columns = frame_columns + ["sample_id"]
        table = self._read(shard, None, k, frame_columns, scan)
        if frame_columns is not None and "image.path" in frame_columns:
            table = table.rename_columns(["image" if c == "image.path" else c for c in table.column_names])
        for layer in self.layers:
            part = self._read(shard, layer, k, None, scan)
            if part.num_rows != table.num_rows or not part.column("sample_id").equals(table.column("sample_id")):
                raise HanddataError(self._shard_path(shard, layer), f"row group {k}",
                                    "label layer is out of step with its frame shard (re-run the label stage)")
            for name in part.column_names:
                if name != "sample_id" and (wanted is None or name in wanted):
                    table = table.append_column(part.schema.field(name), part.column(name))
        if wanted is not None:
            table = table.select([("image" if c == "image.path" else c) for c in wanted
                                  if ("image" if c == "image.path" else c) in table.column_names])
        return table

    def _read(self, shard: int, layer: str | None, k: int, columns: list[str] | None,
              scan: dict | None = None) -> pa.Table:
        try:
            if scan is None:
                reader = self._file(shard, layer)
            elif (shard, layer) in scan:
                reader = scan[(shard, layer)]
            else:
                reader = scan[(shard, layer)] = pq.ParquetFile(self._shard_path(shard, layer))
            return reader.read_row_group(k, columns=columns)
        except (pa.ArrowException, OSError) as exc:  # a file damaged after its footer
            raise HanddataError(self._shard_path(shard, layer), f"row group {k}",
                                f"unreadable ({first_line(exc)})") from None

    def _layer_columns(self) -> list[str]:
        from handdata.core.schema import load

        names = []
        for layer in self.layers:
            kind = self.manifest["layers"][layer].get("schema", "labels")
            names += [n for n in load(kind).names if n != "sample_id"]
        return names

    def image_bytes(self, value: dict) -> bytes:
        """The encoded bytes of a row's `image` value: stored, or (reference mode) read from the source root the
        manifest names, under a path that must stay inside it."""
        if value["bytes"] is not None:
            return value["bytes"]
        if not self._root.is_dir():
            raise HanddataError(self._root, None, "is not there: this --images reference dataset reads its images "
                                "from it (moved? handdata.open(path, root=NEW_ROOT))")
        return read_under(self._root, value["path"], self.path / "manifest.json")

    def image(self, value: dict, reduce: int = 1) -> np.ndarray:
        """Decode a row's `image` value ({"bytes", "path"}) to RGB uint8 (H, W, 3), at 1/reduce of the size
        (JPEG DCT scaling)."""
        pixels = decode(self.image_bytes(value), reduce=reduce)
        if pixels is None:
            raise HanddataError(value["path"], None, "image does not decode")
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)

    # ------------------------------------------------------------------------------------------- views

    def select(self, columns: Sequence[str]) -> "Dataset":
        """A view reading only `columns` (frame and layer columns)."""
        known = set(frame_schema().names) | set(self._layer_columns())
        unknown = [c for c in columns if c not in known]
        if unknown:
            raise HanddataError(self.path, None, f"no column {', '.join(unknown)} (columns: {', '.join(sorted(known))})")
        return self._view(columns=list(columns))

    def filter(self, condition: pc.Expression | np.ndarray) -> "Dataset":
        """A view of the rows where `condition` holds: a pyarrow expression over the columns (e.g.
        `pc.field("right_valid") & (pc.field("frame") > 100)`), or a boolean mask of len(self)."""
        if isinstance(condition, np.ndarray):
            if condition.dtype != bool or condition.shape != (len(self),):
                raise ValueError(f"a mask must be bool of shape ({len(self)},), got {condition.dtype} {condition.shape}")
            rows = (self._rows if self._rows is not None else np.arange(len(self), dtype=np.int64))[condition]
        else:
            columns = [c for c in self.column_names if c != "image"]
            matches = [table.filter(condition).column("__row").to_numpy() for table in self._iter_tables(columns)]
            rows = np.concatenate(matches) if matches else np.zeros(0, np.int64)
        return self._view(rows=rows)

    # ----------------------------------------------------------------------------------------- scans

    def iter_batches(self, columns: Sequence[str] | None = None) -> Iterator[pa.RecordBatch]:
        """The rows in order, one row group at a time, as record batches (bounded memory)."""
        columns = list(columns) if columns is not None else self._columns
        for table in self._iter_tables(columns, with_row=False):
            yield from table.to_batches()

    def _iter_tables(self, columns: list[str] | None, with_row: bool = True) -> Iterator[pa.Table]:
        """Each row group with the rows of this view (in order), with their dataset row numbers as `__row`."""
        for _, _, _, rows, table in self._iter_groups(columns):
            yield table.append_column("__row", pa.array(rows)) if with_row else table

    def _iter_groups(self, columns: list[str] | None) -> Iterator[tuple[int, int, int, np.ndarray, pa.Table]]:
        """(shard, row group, its first dataset row, the view's dataset rows in it, their table) for each row group
        holding rows of it."""
        starts, groups = self._row_groups()
        ends = np.append(starts[1:], sum(s["rows"] for s in self.shards))
        readers: dict = {}  # the current shard's (and its layers') readers, opened once for its row groups
        for g, (shard, k) in enumerate(groups):
            first = int(starts[g])
            if self._rows is not None:  # views keep dataset order (filter makes them so)
                lo, hi = np.searchsorted(self._rows, [first, ends[g]])
                if lo == hi:
                    continue
            if readers and next(iter(readers))[0] != shard:
                readers.clear()
            table = self._read_group(shard, k, columns, scan=readers)
            rows = np.arange(first, first + table.num_rows, dtype=np.int64)
            if self._rows is not None:
                picked = self._rows[lo:hi] - first
                contiguous = picked[-1] - picked[0] == len(picked) - 1  # (views keep dataset order)
                table = table.slice(int(picked[0]), len(picked)) if contiguous else table.take(pa.array(picked))
                rows = rows[picked]
            yield shard, k, first, rows, table

    def iter_image_places(self, columns: Sequence[str]) -> Iterator[tuple[pa.RecordBatch, Path, np.ndarray | None]]:
        """The rows in order, a row group at a time, as (a batch of `columns`, its shard file, and where each row's
        image bytes lie verbatim in that file: (n, 2) int64 offset and length), for copying images without
        reading them through Arrow. The places are None for a row group that does not store its images plainly
        (then `columns` should hold "image")."""
        footers: dict[int, pq.FileMetaData] = {}  # the current shard's, read once for its row groups
        for shard, k, first, rows, table in self._iter_groups(list(columns)):
            if shard not in footers:
                footers.clear()
                footers[shard] = self._read_footer(shard)
            offsets = image_offsets_of(self._shard_path(shard), k, footers[shard])
            if offsets is not None:
                offsets = offsets[rows - first]
            for batch in table.to_batches() or [pa.RecordBatch.from_pylist([], schema=table.schema)]:
                yield batch, self._shard_path(shard), offsets
                offsets = None if offsets is None else offsets[batch.num_rows:]

    def _read_footer(self, shard: int) -> pq.FileMetaData:
        try:
            return pq.ParquetFile(self._shard_path(shard)).metadata
        except (OSError, ValueError, pa.ArrowException) as exc:
            raise HanddataError(self._shard_path(shard), None, f"unreadable ({first_line(exc)})") from None

    def to_table(self, columns: Sequence[str] | None = None) -> pa.Table:
        """The rows (of this view) as one Arrow table; `columns` to leave the image bytes out."""
        tables = list(self._iter_tables(list(columns) if columns is not None else self._columns, with_row=False))
        return pa.concat_tables(tables) if tables else frame_schema().arrow.empty_table()

    def to_pandas(self, columns: Sequence[str] | None = None) -> pd.DataFrame:
        """A DataFrame of the rows; fixed-size lists come out as numpy arrays of their shape."""
        table = self.to_table(columns)
        frame = {}
        for name in table.column_names:
            column = table.column(name)
            if pa.types.is_fixed_size_list(column.type):
                values = fixed_list_to_numpy(column)
                valid = column.is_valid().to_numpy(zero_copy_only=False)
                frame[name] = [v if ok else None for v, ok in zip(values, valid)]
            else:
                frame[name] = column.to_pandas()
        return pd.DataFrame(frame)

    def validate(self, **run_options):
        """`handdata validate` of this view: the shard files that hold its rows (size, checksum, schema) and each of
        its rows; a view of the whole folder checks the folder (RunOptions fields as keywords: workers, ...)."""
        from handdata.quality.validate import validate

        return validate(self.path, rows=self._rows, root=self._root_given, **run_options)

    def info(self) -> dict:
        """The folder's summary (`handdata info`), and for a view its own rows and columns (`view`)."""
        from handdata.quality.validate import info

        summary = info(self.path)
        if self._rows is not None or self._columns is not None or self.layers:
            summary["view"] = {"rows": len(self), "columns": self.column_names, "layers": list(self.layers)}
        return summary


def image_offsets_of(path: Path, k: int, metadata: pq.FileMetaData | None = None) -> np.ndarray | None:
    """(n, 2) offset and length of each image of row group k of a shard file (handdata.dataset.pages), or None;
    read from the page headers through a memory map that is closed again (no image page is touched). `metadata`:
    the file's footer, when the caller has read it."""
    try:
        metadata = metadata if metadata is not None else pq.ParquetFile(path).metadata
        column = image_column_index(metadata)
        if column is None:
            return None
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
            view = memoryview(mapped)
            try:
                found = image_offsets(view, metadata.row_group(k), column)
            finally:
                view.release()
            return None if found is None else np.array(found, dtype=np.int64)
    except (OSError, ValueError, pa.ArrowException) as exc:
        raise HanddataError(path, f"row group {k}", f"unreadable ({first_line(exc)})") from None


class _ShardFile:
    """An open shard: its Parquet reader, a read-only memory map, and the images' places per row group."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.parquet = pq.ParquetFile(path, memory_map=True, pre_buffer=False)
            with open(path, "rb") as f:
                self.map = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError, pa.ArrowException) as exc:
            raise HanddataError(path, None, f"unreadable shard ({exc})") from None
        self._column = image_column_index(self.parquet.metadata)
        self._offsets: dict[int, np.ndarray | None] = {}

    def image_offsets(self, k: int) -> np.ndarray | None:
        if k not in self._offsets:
            found = None
            if self._column is not None:
                found = image_offsets(memoryview(self.map), self.parquet.metadata.row_group(k), self._column)
            if found is None:
                log.debug("%s row group %d: image places unknown, reading the column", self.path, k)
            self._offsets[k] = found
        return self._offsets[k]

    def image_bytes(self, offset: int, length: int) -> memoryview:
        return memoryview(self.map)[offset : offset + length]

    def close(self) -> None:
        try:
            self.map.close()
        except BufferError:  # a row's image still points into the map: the map closes when it is collected
            pass
        close = getattr(self.parquet, "close", None)
        if close is not None:
            close()


class _Group:
    """One row group, read (without image bytes when their places are known), columns converted once."""

    def __init__(self, table: pa.Table, shard: int, images: np.ndarray | None, names: list[str]):
        self.table, self.shard, self.images, self.names = table, shard, images, names  # shard: its index
        self.nbytes = table.nbytes
        self._converted: dict[str, Any] = {}
        self._paths: list[str] | None = None

    def column(self, name: str) -> Any:
        if name not in self._converted:
            column = self.table.column(name).combine_chunks()
            if pa.types.is_fixed_size_list(column.type):
                values = fixed_list_to_numpy(column)
                valid = column.is_valid().to_numpy(zero_copy_only=False)
                self._converted[name] = (values, valid)
            elif name == "image":
                self._converted[name] = column
            else:
                self._converted[name] = column.to_pylist()
        return self._converted[name]

    def image(self, k: int, dataset: "Dataset") -> dict:
        value = self.column("image")[k].as_py()
        if self.images is None:
            return value
        offset, length = self.images[k]  # the bytes, straight from the memory-mapped file (reopened if evicted)
        return {"bytes": bytes(dataset._open(self.shard).image_bytes(int(offset), int(length))), "path": value["path"]}

    def row(self, k: int, decode_image: bool, dataset: Dataset) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in self.names:
            if name == "image":
                image = self.image(k, dataset)
                out[name] = dataset.image(image) if decode_image else image
                continue
            value = self.column(name)
            if isinstance(value, tuple):
                values, valid = value
                out[name] = values[k] if valid[k] else None
            elif name == "meta":
                out[name] = json.loads(value[k]) if value[k] is not None else None
            elif name == "distortion":
                out[name] = None if value[k] is None else np.asarray(value[k], dtype=np.float32)
            else:
                out[name] = value[k]
        return out


def _check_distinct_columns(path: Path, manifest: dict, layers: tuple[str, ...]) -> None:
    """Layers read side by side must not share a column name (a row holds one value per name)."""
    from handdata.core.schema import load

    owner: dict[str, str] = {}
    for layer in layers:
        for name in load(manifest["layers"][layer].get("schema", "labels")).names:
            if name != "sample_id" and name in owner:
                raise HanddataError(path, None, f"layers {owner[name]} and {layer} both have the column {name}: "
                                    "open them one at a time (handdata.open(p, layers=[name]))")
            owner.setdefault(name, layer)


def _check_layer_version(path: Path, name: str, entry: dict) -> None:
    from handdata.core.schema import load

    schema = load(entry.get("schema", "labels"))
    if entry.get("schema_version") != schema.version:
        raise HanddataError(path / "manifest.json", f"layer {name}", f"written with {schema.name} schema version "
                            f"{entry.get('schema_version')}; this handdata reads version {schema.version} (run the "
                            "label stage again)")


def _check_version(path: Path, manifest: dict) -> None:
    supported = frame_schema().version
    version = manifest.get("schema_version")
    if version != supported:
        raise HanddataError(path / "manifest.json", None, f"written with schema version {version}; this handdata "
                            f"reads version {supported} (convert again, or use the handdata that wrote it)")


def _torch():
    from handdata.core.extras import require

    return require("torch", "format 'torch'")


_MISSING = {"f": float("nan"), "b": False, "i": -1, "u": 0}


def _torch_value(value, name: str):
    """One value of a row as default_collate takes it (Dataset's class docstring)."""
    torch = _torch()
    if isinstance(value, np.ndarray):  # a copy when it views Arrow's read-only memory (tensors are writable)
        return torch.from_numpy(value if value.flags.writeable and value.flags.c_contiguous else np.array(value))
    if isinstance(value, dict):
        if name == "image":  # decode=False: the encoded bytes (of varying length)
            return torch.frombuffer(bytearray(value["bytes"]), dtype=torch.uint8) if value["bytes"] else value["path"]
        return json.dumps(value)  # meta, an RLE mask: their JSON text
    if value is None:
        kind = _null_kind(name)
        return torch.full(kind[1], _MISSING[kind[0]], dtype=kind[2]) if kind else ""
    return value


def _null_kind(name: str):
    """(dtype kind, shape, torch dtype) of a nullable column, from the schema."""
    from handdata.core.schema import column_shape_and_kind

    found = column_shape_and_kind(name)
    if found is None:
        return None
    kind, shape = found
    torch = _torch()
    dtype = {"f": torch.float32, "b": torch.bool, "i": torch.int64, "u": torch.int64}[kind]
    return kind, shape, dtype


def _numpy_value(value, name: str):
    """A missing list or number as an array of its shape: NaN floats, False bools, -1 integers (one "no value")."""
    if value is not None:
        return value
    from handdata.core.schema import column_shape_and_kind

    found = column_shape_and_kind(name)
    if found is None:
        return value
    kind, shape = found
    return np.full(shape, _MISSING[kind], dtype={"f": np.float32, "b": bool, "i": np.int64, "u": np.int64}[kind])


def _stack_numpy(values: list):
    if values and all(isinstance(v, np.ndarray) and v.shape == values[0].shape for v in values):
        return np.stack(values)
    if values and all(isinstance(v, (int, float, bool, np.number, np.bool_)) for v in values):
        return np.asarray(values)
    return values


def _stack_torch(values: list):
    torch = _torch()
    if values and all(isinstance(v, torch.Tensor) and v.shape == values[0].shape for v in values):
        return torch.stack(values)
    if values and all(isinstance(v, (int, float, bool)) for v in values):
        return torch.tensor(values)
    return values
