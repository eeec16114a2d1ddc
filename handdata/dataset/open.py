"""`handdata.open`: a dataset (a folder or a pyarrow.fs URI) as a map-style dataset of frames, with Hugging Face
`datasets`' names and meanings, and as column scans.

Random access goes through a row-group index built from the manifest: `ds[i]` reads the label columns of the
row group that holds row i (only the columns asked for; row groups stay in a cache bounded in bytes) and the
row's image bytes alone: sliced out of the memory-mapped file for a local folder, read as the one data page that
holds them for a dataset on an object store (`handdata.dataset.shardfile`), so a random row costs about what
reading a loose JPEG does. Rows come in a form (`with_format`, `handdata.dataset.rows`): "python" (the Arrow row,
fixed-size lists as numpy arrays, a null and an optional list without a value (NaN or -1 throughout, as stored:
core/schema.py) None, the image RGB uint8 (H, W, 3)), "numpy" and "torch" (never None,
one rule, so that `DataLoader(ds.with_format("torch"))` collates; torch images CHW uint8). `meta` is its JSON
text in every form. Label layers (`layers=[...]`) are files aligned row for row and row group for row group with
the frame shards; they are read in step, never joined on strings.

Views (`select`, `filter`, `shuffle`, `train_test_split`, `select_columns`, `with_format`, `with_offsets`, ...)
share the dataset's files and nothing is copied; a view's rows may come in any order (`shuffle`), scans read them
a row group at a time either way. `with_offsets((-2, -1, 0))` gives temporal windows as LeRobot's
`delta_timestamps`: each row with its neighbours in the same sequence and camera (in frame order), a missing one
padded with the nearest frame there is and flagged.
"""

from __future__ import annotations

import bisect
import copy
import difflib
import json
import logging
import mmap
import threading
import warnings
from collections.abc import Mapping
from dataclasses import asdict
from math import ceil, floor
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Sequence

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from handdata.core.extras import require
from handdata.core.joints import JOINT_ORDERS
from handdata.core.schema import Feature, feature, fixed_list_to_numpy, frame_schema, given, load
from handdata.dataset import rows as forms
from handdata.dataset.manifest import MANIFEST, LayerInfo, Manifest, dataset_file, read_manifest
from handdata.dataset.pages import image_column_index, image_offsets
from handdata.dataset.shardfile import LocalShard, LruCache, RemoteShard
from handdata.dataset.shards import LABELS_DIR, count_differences, schema_difference
from handdata.dataset.store import LocalStore, location, open_store
from handdata.io.errors import ColumnNotFound, HanddataError, first_line
from handdata.io.media import decode
from handdata.io.paths import open_regular, read_under

if TYPE_CHECKING:  # pandas is imported by to_pandas: a command that never makes a DataFrame starts without it
    import pandas as pd

log = logging.getLogger(__name__)

GROUP_CACHE_BYTES = 256 << 20  # label columns of row groups kept in memory (per process), image bytes excluded
PAGE_CACHE_BYTES = 64 << 20  # image pages read from an object store, kept for the rows after
OPEN_FILES = 64
SCAN_ROWS = 1 << 16  # a view in another order than the folder's is scanned this many rows at a time


class Dataset:
    """A handdata dataset: `len(ds)` / `num_rows`, `ds[i]` (a row), `ds[i:j]`, `ds[[i, j]]` (a batch: column ->
    values), `ds["column"]` (its values); views `select(indices)`, `select_columns`, `remove_columns`,
    `filter(function | expression | mask)`, `shuffle(seed)`, `train_test_split(test_size, by="sequence")`,
    `slice`, `with_format` / `set_format`, `with_transform`, `with_offsets`; `features`, `metadata`; scans
    `iter_batches`, `to_table`, `to_pandas`; `validate`, `info` (docs/python.md).

    Args:
        path: the dataset folder, or the pyarrow.fs URI it was written to (`s3://bucket/prefix?endpoint_override=
            ...`: the URI's query carries the file system's options).
        layers: label layers read beside the frame columns.
        decode: decode the image (False: `{"bytes", "path"}`).
        root: where the source tree of an `--images reference` dataset is now, when it has moved.
        offsets: temporal windows (`with_offsets`).
    """

    def __init__(self, path: str | Path, layers: Sequence[str] | None = None, decode: bool = True,
                 columns: Sequence[str] | None = None, rows: np.ndarray | None = None, format: str | None = "python",
                 transform: Callable[[dict], dict] | None = None, root: str | Path | None = None,
                 offsets=None, joint_order: str | None = None):
        self.path = location(path)
        self.store = open_store(self.path)
        self.manifest: Manifest = read_manifest(self.store)
        _check_version(self._where(MANIFEST), self.manifest)
        self._frame_shards = self.manifest.shards  # ShardInfo records, in row order
        self.layers = self._checked_layers(layers)
        self.decode = decode
        self._form, self._joint_order = forms.format_name(format), forms.check_joint_order(joint_order)
        self._format_columns: list[str] | None = None
        self._output_all = False
        self.transform = transform
        self._columns = None
        if columns is not None:
            self._columns = self._known(columns)
        self._rows = None if rows is None else np.asarray(rows, np.int64)
        self._index: tuple[np.ndarray, list[tuple[int, int]], int] | None = None
        self._windows: tuple | None = None
        self._offsets = _offsets(offsets, self.column_names)
        # --images reference: the source tree the rows' image paths are under; `root` when it has moved
        self._root = Path(root) if root is not None else Path(self.manifest.source.root)
        self._root_given = root
        self._fresh_caches()

    def _checked_layers(self, layers: Sequence[str] | None) -> tuple[str, ...]:
        layers = tuple(layers or ())
        recorded = self.manifest.layers
        for layer in layers:
            if layer not in recorded:
                known = ", ".join(recorded) or "none"
                raise HanddataError(self.store.display, None, f"no label layer {layer!r} (layers: {known})")
            _check_layer_version(self._where(MANIFEST), recorded[layer])
        _check_distinct_columns(self.store.display, self.manifest, layers)
        return layers

    def _fresh_caches(self) -> None:
        self._files = LruCache(max_items=OPEN_FILES)
        self._pages = LruCache(max_bytes=PAGE_CACHE_BYTES)
        self._groups = LruCache(max_bytes=GROUP_CACHE_BYTES)
        self._lock = threading.Lock()

    def _where(self, rel: str) -> str:
        return f"{self.store.display}/{rel}"

    # ------------------------------------------------------------------------------------------ the shape

    @property
    def shards(self) -> list[dict]:
        """The frame shard files as the manifest lists them (path, rows, bytes, sha256, unit, row_groups); typed,
        as ShardInfo records: `metadata.shards`."""
        return [asdict(s) for s in self._frame_shards]

    @property
    def metadata(self) -> Manifest:
        """The manifest as typed metadata (LeRobot's `LeRobotDatasetMetadata`): `source`, `counts`,
        `total_frames`, `splits`, `layers`, `provenance`, `shards`, ... (handdata.dataset.manifest)."""
        return self.manifest

    @property
    def column_names(self) -> list[str]:
        if self._columns is not None:
            return list(self._columns)
        return frame_schema().names + self._layer_columns()

    @property
    def whole(self) -> bool:
        """Every row of the folder, in its order (not a view of some rows, or of them in another order)."""
        return self._rows is None

    @property
    def num_rows(self) -> int:
        return len(self)

    @property
    def num_columns(self) -> int:
        return len(self.column_names)

    @property
    def features(self) -> dict[str, Feature]:
        """Each column's dtype, shape (of one value in the numpy form), unit and frame, from schemas/ (the joint
        columns' `names` in this view's joint order)."""
        names = JOINT_ORDERS[self._joint_order or "mano21"]
        return {name: feature(name, names) for name in self.column_names}

    @property
    def format(self) -> dict:
        """As `datasets.Dataset.format`: type, columns, output_all_columns (and joint_order)."""
        return {"type": None if self._form == "python" else self._form, "columns": self._format_columns,
                "output_all_columns": self._output_all, "joint_order": self._joint_order or "mano21"}

    def __len__(self) -> int:
        return len(self._rows) if self._rows is not None else self._row_groups()[2]

    def __repr__(self) -> str:
        layers = f", layers={list(self.layers)}" if self.layers else ""
        return f"Dataset({str(self.path)!r}, num_rows={len(self)}, columns={len(self.column_names)}{layers})"

    def __getstate__(self) -> dict:  # picklable for DataLoader workers: handles and caches stay behind
        state = dict(self.__dict__)
        for name in ("_files", "_pages", "_groups", "_lock"):
            state.pop(name)
        state["store"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.store = open_store(self.path)
        self._fresh_caches()

    def __iter__(self) -> Iterator[dict]:
        for i in range(len(self)):
            yield self[i]

    # ------------------------------------------------------------------------------------ random access

    def __getitem__(self, key):
        """`ds[i]`: row i (in this view's form, through its transform); `ds[i:j]`, `ds[[i, j]]`, a range or an
        integer array: those rows as a batch (column -> values; numpy and torch stack them); `ds["column"]`: the
        column's values over the view."""
        if isinstance(key, str):
            return self.column(key)
        if isinstance(key, (int, np.integer)) and not isinstance(key, (bool, np.bool_)):
            return self._row(int(key))
        if isinstance(key, slice):
            return self._batch(range(*key.indices(len(self))))
        if isinstance(key, (list, tuple, range, np.ndarray)):
            return self._batch(_indices(key, len(self), "rows are chosen by integers (a boolean mask goes to "
                                                        "ds.filter)").tolist())
        raise TypeError(f"a dataset is indexed by an int, a slice, a list of ints or a column name, not "
                        f"{type(key).__name__}")

    def _row(self, i: int) -> dict[str, Any]:
        row = self._window_row(i) if self._offsets is not None else self._formed(self.raw_row(i), self._output_all)
        return self.transform(row) if self.transform is not None else row

    def _formed(self, row: dict, output_all: bool) -> dict:
        """A python-form row in this view's form and output columns."""
        if self._format_columns is None:
            return forms.convert(row, self._form, self._joint_order)
        formatted = forms.convert({c: row[c] for c in self._format_columns}, self._form, self._joint_order)
        if output_all:
            formatted.update({c: v for c, v in row.items() if c not in formatted})
        return formatted

    def _batch(self, indices) -> dict[str, Any]:
        rows = [self._row(i) for i in indices]
        names = list(rows[0]) if rows else list(self._format_columns or self.column_names)
        return {name: forms.stack([r[name] for r in rows], self._form) for name in names}

    def column(self, name: str):
        """The values of one column over the view: fixed-size lists as one array (n, *shape) (python: NaN where
        null; numpy, torch: the missing value of the rule), other columns as a list (numpy and torch: stacked
        where they stack)."""
        self._known([name])
        if name == "image":
            return forms.stack([forms.convert({"image": self.raw_row(i)["image"]}, self._form)["image"]
                                for i in range(len(self))], self._form)
        column = self.to_table([name]).column(name)
        if pa.types.is_fixed_size_list(column.type):
            values = fixed_list_to_numpy(column)
            valid = column.is_valid().to_numpy(zero_copy_only=False)
            return forms.numpy_column(name, values, valid, self._form, self._joint_order)
        values = [_python_value(name, v) for v in column.to_pylist()]
        return forms.numpy_column(name, values, None, self._form, self._joint_order)

    def raw_row(self, i: int, decode: bool | None = None) -> dict[str, Any]:
        """Row i as stored, in the python form (numpy arrays, mano21), without this view's form, joint order or
        transform (`ds[i]` applies them); `decode` overrides the dataset's setting."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"row {i} of a dataset of {n} rows")
        row = int(self._rows[i % n]) if self._rows is not None else i % n
        return self._folder_row(row, self.decode if decode is None else decode)

    def get(self, i: int, decode: bool | None = None) -> dict[str, Any]:
        """Deprecated: `raw_row` (the name says how it differs from `ds[i]`)."""
        warnings.warn("Dataset.get is deprecated: use Dataset.raw_row (row i as stored) or ds[i] (in the view's "
                      "form, through its transform)", DeprecationWarning, stacklevel=2)
        return self.raw_row(i, decode)

    def folder_row(self, row: int, decode: bool | None = None) -> dict[str, Any]:
        """Row `row` of the folder (not of this view: a window's neighbours are folder rows), in the python form."""
        return self._folder_row(int(row), self.decode if decode is None else decode)

    def _folder_row(self, row: int, decode_image: bool) -> dict[str, Any]:
        starts, groups, _ = self._row_groups()
        g = bisect.bisect_right(starts, row) - 1
        group = self._group(g, groups[g])
        return group.row(row - int(starts[g]), decode_image, self)

    def _row_groups(self) -> tuple[np.ndarray, list[tuple[int, int]], int]:
        """(first row of each row group over the whole dataset, (shard, row group) of each, rows in all), from
        the shard files' footers: the manifest's rows and row groups are checked against them, never trusted to
        size or index anything (a file of another schema, or of other rows, is a HanddataError naming it)."""
        if self._index is None:
            starts, groups, offset = [], [], 0
            for s, shard in enumerate(self._frame_shards):
                parquet = self._shard_file(s).parquet
                problem = schema_difference(parquet, frame_schema()) or next(iter(count_differences(parquet, shard)),
                                                                              None)
                if problem is not None:
                    raise HanddataError(self._where(self._shard_rel(s)), None, f"{problem}: not the file the manifest "
                                        "lists (run handdata validate)")
                for k in range(parquet.metadata.num_row_groups):
                    starts.append(offset)
                    groups.append((s, k))
                    offset += parquet.metadata.row_group(k).num_rows
            self._index = (np.array(starts, dtype=np.int64), groups, offset)
        return self._index

    def _shard_rel(self, shard: int, layer: str | None = None) -> str:
        rel = self._frame_shards[shard].path
        return f"{LABELS_DIR}/{layer}/{Path(rel).name}" if layer is not None else rel

    def _shard_file(self, shard: int, layer: str | None = None) -> LocalShard | RemoteShard:
        rel = self._shard_rel(shard, layer)

        def load():
            if isinstance(self.store, LocalStore):
                return LocalShard(dataset_file(self.store.path, rel)), 1
            try:
                handle = self.store.open_input(rel)
            except (OSError, ValueError, pa.ArrowException) as exc:
                raise HanddataError(self._where(rel), None, f"unreadable shard ({first_line(exc)})") from None
            return RemoteShard(handle, self._where(rel), self._pages), 1

        return self._files.get((shard, layer), load)

    def _group(self, g: int, where: tuple[int, int]) -> "_Group":
        wanted = self._read_columns()

        def load():
            shard, k = where
            file = self._shard_file(shard)
            places = "image" in wanted and file.image_places(k)
            # with the images' places known, the row group is read without its image bytes (image.path only)
            columns = [("image.path" if c == "image" else c) for c in wanted] if places else list(wanted)
            group = _Group(self._read_group(shard, k, columns), shard, k, places, list(wanted))
            return group, group.nbytes

        return self._groups.get((g, tuple(wanted)), load)

    def _read_columns(self) -> list[str]:
        """The columns a row of this view needs read."""
        if self._format_columns is not None and not self._output_all and self._offsets is None:
            return list(self._format_columns)
        return self.column_names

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
                raise HanddataError(self._where(self._shard_rel(shard, layer)), f"row group {k}",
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
        rel = self._shard_rel(shard, layer)
        try:
            if scan is None:
                return self._shard_file(shard, layer).read_row_group(k, columns)
            if (shard, layer) not in scan:
                scan[(shard, layer)] = self._scan_reader(rel)
            return scan[(shard, layer)].read_row_group(k, columns=columns)
        except (pa.ArrowException, OSError) as exc:  # a file damaged after its footer
            raise HanddataError(self._where(rel), f"row group {k}", f"unreadable ({first_line(exc)})") from None

    def _scan_reader(self, rel: str) -> pq.ParquetFile:
        if isinstance(self.store, LocalStore):
            return pq.ParquetFile(dataset_file(self.store.path, rel))
        return pq.ParquetFile(self.store.open_input(rel), pre_buffer=True)

    def _layer_columns(self) -> list[str]:
        from handdata.core.schema import load

        names = []
        recorded = self.manifest.layers
        for layer in self.layers:
            names += [n for n in load(recorded[layer].schema).names if n != "sample_id"]
        return names

    def _known(self, columns: Iterable[str]) -> list[str]:
        """`columns` as a list, each one this dataset has (ColumnNotFound, a KeyError, naming the first that is
        not)."""
        columns = [columns] if isinstance(columns, str) else list(columns)
        known = self.column_names if getattr(self, "_columns", None) is not None else (
            frame_schema().names + self._layer_columns())
        for name in columns:
            if name not in known:
                close = difflib.get_close_matches(name, known, n=3)
                hint = f"did you mean {', '.join(close)}? " if close else ""
                layer = "" if self.layers or name not in frame_schema().names + _all_layer_columns() else \
                    " (a label layer's: handdata.open(path, layers=[...]))"
                raise ColumnNotFound(self.store.display, None, f"no column {name!r}{layer}; {hint}ds.column_names "
                                     f"lists the {len(known)} there are")
        return columns

    def image_bytes(self, value: dict) -> bytes:
        """The encoded bytes of a row's `image` value: stored, or (reference mode) read from the source root the
        manifest names, under a path that must stay inside it."""
        if value["bytes"] is not None:
            return value["bytes"]
        if not self._root.is_dir():
            raise HanddataError(self._root, None, "is not there: this --images reference dataset reads its images "
                                "from it (moved? handdata.open(path, root=NEW_ROOT))")
        return read_under(self._root, value["path"], self._where(MANIFEST))

    def image(self, value: dict, reduce: int = 1) -> np.ndarray:
        """Decode a row's `image` value ({"bytes", "path"}) to RGB uint8 (H, W, 3), at 1/reduce of the size
        (JPEG DCT scaling)."""
        pixels = decode(self.image_bytes(value), reduce=reduce)
        if pixels is None:
            raise HanddataError(value["path"], None, "image does not decode")
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)

    # ------------------------------------------------------------------------------------------ formats

    def with_format(self, type: str | None = None, columns: Sequence[str] | None = None,  # noqa: A002 (datasets')
                    output_all_columns: bool = False, joint_order: str | None = None) -> "Dataset":
        """A view whose rows and batches come in form `type`: None or "python", "numpy" ("np"), "torch" ("pt")
        (handdata.dataset.rows); `columns`: only those in the rows (the others too, in the python form, with
        `output_all_columns`); `joint_order`: the joint columns in that order (handdata.core.joints.JOINT_ORDERS)."""
        view = self._view()
        view.set_format(type, columns, output_all_columns, joint_order)
        return view

    def set_format(self, type: str | None = None, columns: Sequence[str] | None = None,  # noqa: A002
                   output_all_columns: bool = False, joint_order: str | None = None) -> None:
        """`with_format` in place, as `datasets.Dataset.set_format`."""
        form, order = forms.format_name(type), forms.check_joint_order(joint_order)
        format_columns = None if columns is None else self._known(columns)
        self._form, self._joint_order, self._format_columns, self._output_all = form, order, format_columns, \
            bool(output_all_columns)
        self._groups = LruCache(max_bytes=GROUP_CACHE_BYTES)

    def reset_format(self) -> None:
        self.set_format()

    def with_transform(self, transform: Callable[[dict], dict] | None) -> "Dataset":
        """A view that passes every row it reads (ds[i], batches, iteration) through `transform(row) -> row`
        (after the form's conversion, torchvision style: one row, not a batch); None removes it. Picklable
        transforms work in DataLoader workers."""
        return self._view(transform=transform)

    def with_offsets(self, offsets) -> "Dataset":
        """Temporal windows, as LeRobot's `delta_timestamps` (in rows of a sequence rather than seconds): each row
        comes with the rows at these offsets among the rows of its sequence and camera in frame order (0: itself).
        A tuple (-2, -1, 0) windows every column, each value stacked along a first axis of len(offsets) (python
        form: a list), with `is_pad` (bool per offset); a dict {column: offsets} windows those columns only, each
        with its `{column}_is_pad` (LeRobot's keys). A neighbour past the sequence's first or last row is that
        row again, flagged (LeRobot's padding). None removes the windows."""
        return self._view(offsets=_offsets(offsets, self.column_names))

    # ------------------------------------------------------------------------------------------- views

    def _view(self, **changes) -> "Dataset":
        view = copy.copy(self)
        for name, value in changes.items():
            setattr(view, "_rows" if name == "rows" else "_offsets" if name == "offsets" else
                    "_columns" if name == "columns" else name, value)
        view._groups = LruCache(max_bytes=GROUP_CACHE_BYTES)  # another view reads other columns; files are shared
        return view

    def with_layers(self, layers: Sequence[str]) -> "Dataset":
        """This view (its rows, form, offsets) with these label layers read beside the frames instead; its
        columns are every column then, unless the view had chosen some."""
        layers = self._checked_layers(layers)
        columns = None if self._columns is None else [c for c in self._columns if c in frame_schema().names]
        return self._view(layers=layers, columns=columns, _format_columns=None)

    def raw(self, layers: Sequence[str] = ()) -> "Dataset":
        """This view's rows (in its order) as the python form gives them, images not decoded, without transform
        or windows, every column, with these label layers: what the loaders read a view through."""
        view = self._view(columns=None).with_layers(layers)
        view.set_format(None)
        view.transform, view._offsets, view.decode = None, None, False
        return view

    def _base_rows(self) -> np.ndarray:
        return self._rows if self._rows is not None else np.arange(len(self), dtype=np.int64)

    def select(self, indices: Iterable[int]) -> "Dataset":
        """A view of these rows of this view, in this order (as `datasets.Dataset.select`: a range, a list, an
        array of ints; negative ints count from the end)."""
        if isinstance(indices, (list, tuple)) and indices and all(isinstance(i, str) for i in indices):
            raise TypeError("select takes row indices (as datasets.Dataset.select); columns: select_columns")
        picked = _indices(indices if isinstance(indices, (list, tuple, range, np.ndarray)) else list(indices),
                          len(self), "select takes integer row indices")
        return self._view(rows=self._base_rows()[picked])

    def select_columns(self, column_names: str | Sequence[str]) -> "Dataset":
        """A view with only these columns (frame and layer columns), in this order."""
        return self._view(columns=self._known(column_names), _format_columns=None)

    def remove_columns(self, column_names: str | Sequence[str]) -> "Dataset":
        """A view without these columns."""
        removed = set(self._known(column_names))
        return self._view(columns=[c for c in self.column_names if c not in removed], _format_columns=None)

    def slice(self, start: int, stop: int) -> "Dataset":
        """A view of rows start..stop of this view (read a row group at a time, like the whole)."""
        return self._view(rows=self._base_rows()[start:stop])

    def shuffle(self, seed: int | None = None, generator: np.random.Generator | None = None) -> "Dataset":
        """A view of the rows in a random order: `generator.permutation(len(ds))`, the generator
        `np.random.default_rng(seed)` (`datasets.Dataset.shuffle`'s, so a seed orders rows as it does there)."""
        if seed is not None and generator is not None:
            raise ValueError("give seed or generator, not both")
        generator = generator if generator is not None else np.random.default_rng(seed)
        return self._view(rows=self._base_rows()[generator.permutation(len(self))])

    def train_test_split(self, test_size: float | int | None = None, train_size: float | int | None = None,
                         shuffle: bool = True, seed: int | None = None, generator: np.random.Generator | None = None,
                         by: str | None = "sequence") -> dict[str, "Dataset"]:
        """{"train": view, "test": view}. `by` (default "sequence"): whole groups of rows sharing that column's
        value go to one side, so no sequence is on both: sizes count groups (a fraction of them, or a number),
        groups drawn by `generator.permutation` (as sklearn's GroupShuffleSplit), each side's rows in this view's
        order. `by=None`: rows, exactly as `datasets.Dataset.train_test_split` (sizes in rows, each side in the
        permutation's order). A test_size and train_size both None is a quarter for the test."""
        if seed is not None and generator is not None:
            raise ValueError("give seed or generator, not both")
        if generator is None and shuffle:
            generator = np.random.default_rng(seed)
        if by is None:
            n_train, n_test = _split_sizes(len(self), test_size, train_size, "rows")
            order = generator.permutation(len(self)) if shuffle else np.arange(len(self))
            test, train = (order[:n_test], order[n_test:n_test + n_train]) if shuffle else (
                order[n_train:n_train + n_test], order[:n_train])
            return {"train": self.select(train), "test": self.select(test)}
        column = self.to_table(self._known([by])).column(by)
        if not pa.types.is_string(column.type):
            raise ValueError(f"by={by!r}: a string column (sequence, camera, dataset, ...)")
        groups, inverse = np.unique(np.asarray(column.to_pylist(), dtype=str), return_inverse=True)
        n_train, n_test = _split_sizes(len(groups), test_size, train_size, f"{by} values")
        order = generator.permutation(len(groups)) if shuffle else np.arange(len(groups))
        test_groups, train_groups = (order[:n_test], order[n_test:n_test + n_train]) if shuffle else (
            order[n_train:n_train + n_test], order[:n_train])
        return {"train": self.select(np.flatnonzero(np.isin(inverse, train_groups))),
                "test": self.select(np.flatnonzero(np.isin(inverse, test_groups)))}

    def filter(self, function=None, with_indices: bool = False, input_columns: str | Sequence[str] | None = None,
               batched: bool = False, batch_size: int | None = 1000, fn_kwargs: dict | None = None) -> "Dataset":
        """A view of the rows where the condition holds, in this view's order:
        - a function, as `datasets.Dataset.filter`: `function(row) -> bool` (the row in this view's form; the image
          decoded only if the function reads it), or with `batched=True` `function(batch) -> bools` over batches of
          `batch_size` rows; `with_indices` passes the row's (or batch's) indices after it, `input_columns` passes
          those columns' values as the arguments instead of the row, `fn_kwargs` as keywords;
        - a pyarrow expression over the columns (`pc.field("right_valid") & (pc.field("frame") > 100)`);
        - a boolean mask of len(ds)."""
        if isinstance(function, pc.Expression):
            return self._view(rows=self._matching(function))
        if isinstance(function, (np.ndarray, list, tuple)) and not callable(function):
            mask = np.asarray(function)
            if mask.dtype != bool or mask.shape != (len(self),):
                raise ValueError(f"a mask must be {len(self)} booleans, got {mask.dtype} {mask.shape}")
            return self._view(rows=self._base_rows()[mask])
        if function is None:
            return self._view()
        if not callable(function):
            raise TypeError(f"filter takes a function, a pyarrow expression or a boolean mask, not "
                            f"{type(function).__name__}")
        columns = None if input_columns is None else self._known(input_columns)
        kwargs = fn_kwargs or {}
        keep = np.zeros(len(self), bool)
        step = len(self) if not batch_size or batch_size <= 0 else batch_size
        for start in range(0, len(self), step if batched else SCAN_ROWS):
            positions = np.arange(start, min(start + (step if batched else SCAN_ROWS), len(self)))
            if batched:
                batch = _LazyBatch(self, positions)
                args = [batch[c] for c in columns] if columns is not None else [batch]
                extra = [positions.tolist()] if with_indices else []
                found = np.asarray(function(*args, *extra, **kwargs), dtype=bool).reshape(-1)
                if len(found) != len(positions):
                    raise ValueError(f"a batched filter function gave {len(found)} values for {len(positions)} rows")
                keep[positions] = found
            else:
                for i in positions:
                    row = _LazyRow(self, int(i))
                    args = [row[c] for c in columns] if columns is not None else [row]
                    keep[i] = bool(function(*args, *([int(i)] if with_indices else []), **kwargs))
        return self._view(rows=self._base_rows()[keep])

    def _matching(self, expression: pc.Expression) -> np.ndarray:
        columns = [c for c in self.column_names if c != "image"]
        try:
            matches = [table.filter(expression).column("__row").to_numpy()
                       for table in self._iter_tables(columns)]
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError, TypeError) as exc:
            message = first_line(exc)
            if "No match for FieldRef" in message:
                name = message.split("FieldRef.Name(", 1)[-1].split(")", 1)[0]
                raise ColumnNotFound(self.store.display, None, f"the filter names no column of it: {name!r} "
                                     "(ds.column_names lists them)") from None
            raise HanddataError(self.store.display, None, f"the filter expression does not apply ({message})") from None
        return np.concatenate(matches) if matches else np.zeros(0, np.int64)

    # ----------------------------------------------------------------------------------------- scans

    def iter_batches(self, columns: Sequence[str] | None = None) -> Iterator[pa.RecordBatch]:
        """The rows in this view's order, a row group at a time, as record batches (bounded memory)."""
        columns = self._known(columns) if columns is not None else self._columns
        for table in self._iter_tables(columns, with_row=False):
            yield from table.to_batches()

    def _iter_tables(self, columns: list[str] | None, with_row: bool = True) -> Iterator[pa.Table]:
        """The rows of this view in its order, each with its dataset row number as `__row`: a row group at a
        time where the view keeps the folder's order, else SCAN_ROWS rows at a time (each read from its row
        groups, then put in the view's order)."""
        rows = self._rows
        if rows is None or not len(rows) or (np.diff(rows) >= 0).all():
            yield from self._ordered_tables(rows, columns, with_row)
            return
        for start in range(0, len(rows), SCAN_ROWS):
            chunk = rows[start : start + SCAN_ROWS]
            order = np.argsort(chunk, kind="stable")
            parts = list(self._ordered_tables(chunk[order], columns, with_row))
            table = pa.concat_tables(parts)
            inverse = np.empty_like(order)
            inverse[order] = np.arange(len(order))
            yield table.take(pa.array(inverse))

    def _ordered_tables(self, rows: np.ndarray | None, columns: list[str] | None, with_row: bool) -> Iterator[pa.Table]:
        for _, _, table, picked, first in self._groups_in_order(rows, columns):
            yield table.append_column("__row", pa.array(first + picked)) if with_row else table

    def _groups_in_order(self, rows: np.ndarray | None, columns: list[str] | None
                         ) -> Iterator[tuple[int, int, pa.Table, np.ndarray, int]]:
        """(shard, row group, its table of `columns` holding `rows` (ascending folder rows; None: all), the picked
        rows' indices in the group, the group's first folder row) for each row group `rows` touch, in order."""
        starts, groups, total = self._row_groups()
        ends = np.append(starts[1:], total)
        readers: dict = {}  # the current shard's (and its layers') readers, opened once for its row groups
        for g, (shard, k) in enumerate(groups):
            first = int(starts[g])
            if rows is not None:
                lo, hi = np.searchsorted(rows, [first, ends[g]])
                if lo == hi:
                    continue
            if readers and next(iter(readers))[0] != shard:
                readers.clear()
            table = self._read_group(shard, k, columns, scan=readers)
            picked = np.arange(table.num_rows, dtype=np.int64)
            if rows is not None:
                picked = (rows[lo:hi] - first).astype(np.int64)
                contiguous = picked[-1] - picked[0] == len(picked) - 1
                table = table.slice(int(picked[0]), len(picked)) if contiguous else table.take(pa.array(picked))
            yield shard, k, table, picked, first

    def iter_image_places(self, columns: Sequence[str]) -> Iterator[tuple[pa.RecordBatch, Path | None, np.ndarray | None]]:
        """The rows in order (a view in the folder's order), a row group at a time, as (a batch of `columns`, its
        shard file, and where each row's image bytes lie verbatim in that file: (n, 2) int64 offset and length),
        for copying images without reading them through Arrow. The file and places are None where they are not
        known (a folder on an object store; a row group whose images are not stored plainly): read the image then."""
        rows = self._rows
        if rows is not None and len(rows) and not (np.diff(rows) >= 0).all():
            raise HanddataError(self.store.display, None, "iter_image_places reads rows in the folder's order")
        local = isinstance(self.store, LocalStore)
        for shard, k, table, picked, _ in self._groups_in_order(rows, list(columns)):
            path, offsets = None, None
            if local:
                shard_file = self._shard_file(shard)  # its footer, read once (the index)
                path, offsets = shard_file.path, _scan_places(shard_file.path, shard_file.parquet.metadata, k)
                offsets = None if offsets is None else offsets[picked]
            for batch in table.to_batches():
                yield batch, path if offsets is not None else None, offsets
                offsets = None if offsets is None else offsets[batch.num_rows:]

    def to_table(self, columns: Sequence[str] | None = None) -> pa.Table:
        """The rows (of this view, in its order) as one Arrow table; `columns` to leave the image bytes out."""
        tables = list(self._iter_tables(self._known(columns) if columns is not None else self._columns,
                                        with_row=False))
        return pa.concat_tables(tables) if tables else frame_schema().arrow.empty_table()

    def to_pandas(self, columns: Sequence[str] | None = None) -> pd.DataFrame:
        """A DataFrame of the rows; fixed-size lists come out as numpy arrays of their shape."""
        import pandas as pd

        table = self.to_table(columns)
        frame = {}
        for name in table.column_names:
            column = table.column(name)
            if pa.types.is_fixed_size_list(column.type):
                values = fixed_list_to_numpy(column)  # None where a row has no value, as the python rows
                frame[name] = [v if ok else None for v, ok in zip(values, _has_value(name, column, values))]
            else:
                frame[name] = column.to_pandas()
        return pd.DataFrame(frame)

    def view_row_groups(self) -> np.ndarray:
        """(len(ds),) the folder row group (its number over the whole folder) each row of this view is in: the unit
        a streaming reader reads at once."""
        starts = self._row_groups()[0]
        return np.searchsorted(starts, self._base_rows(), side="right") - 1

    def row_group_starts(self) -> np.ndarray:
        """The first row of each row group, over the whole folder."""
        return self._row_groups()[0].copy()

    # ---------------------------------------------------------------------------------------- windows

    def window_rows(self, i: int, offsets: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """(folder rows, is_pad) of the window of view row i: the rows at `offsets` among its sequence and
        camera's rows in frame order, clamped to that sequence's first and last (is_pad True there)."""
        sorted_rows, position, first, last = self._window_index()
        n = len(self)
        row = int(self._rows[i % n]) if self._rows is not None else i % n
        wanted = position[row] + np.asarray(offsets, np.int64)
        pad = (wanted < first[row]) | (wanted > last[row])
        return sorted_rows[np.clip(wanted, first[row], last[row])], pad

    def _window_index(self) -> tuple:
        """Over the folder: its rows sorted by (sequence, camera, frame); each row's place in that order and
        its sequence-and-camera's first and last places."""
        with self._lock:
            if self._windows is None:
                whole = self._view(rows=None, columns=None, _format_columns=None, _offsets=None)
                table = whole.to_table(["sequence", "camera", "frame"])
                sequence = pc.dictionary_encode(table.column("sequence").combine_chunks()).indices.to_numpy()
                camera = pc.dictionary_encode(table.column("camera").combine_chunks()).indices.to_numpy()
                frame = table.column("frame").to_numpy()
                order = np.lexsort((np.arange(len(frame)), frame, camera, sequence))
                key = sequence[order].astype(np.int64) * (int(camera.max(initial=0)) + 1) + camera[order]
                starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
                ends = np.r_[starts[1:], len(order)] - 1
                which = np.cumsum(np.r_[True, key[1:] != key[:-1]]) - 1
                position = np.empty(len(order), np.int64)
                position[order] = np.arange(len(order))
                first = np.empty(len(order), np.int64)
                last = np.empty(len(order), np.int64)
                first[order], last[order] = starts[which], ends[which]
                self._windows = (order.astype(np.int64), position, first, last)
            return self._windows

    def _window_row(self, i: int) -> dict:
        mode, spec = self._offsets
        if mode == "all":
            rows, pad = self.window_rows(i, spec)
            frames = [self._formed(self._folder_row(int(r), self.decode), self._output_all) for r in rows]
            out = {name: forms.stack([f[name] for f in frames], self._form) for name in frames[0]}
            out["is_pad"] = _pad_value(pad, self._form)
            return out
        out = self._formed(self.raw_row(i), self._output_all)
        for name, offsets in spec.items():
            rows, pad = self.window_rows(i, offsets)
            values = [self._formed(self._folder_row(int(r), self.decode), True)[name] for r in rows]
            out[name] = forms.stack(values, self._form)
            out[f"{name}_is_pad"] = _pad_value(pad, self._form)
        return out

    # ------------------------------------------------------------------------------------------ checks

    def validate(self, **run_options):
        """`handdata validate` of this view: the shard files that hold its rows (size, checksum, schema) and each of
        its rows; a view of the whole folder checks the folder (RunOptions fields as keywords: workers, ...)."""
        from handdata.quality.validate import validate

        rows = None if self._rows is None else np.unique(self._rows)
        return validate(self.path, rows=rows, root=self._root_given, **run_options)

    def info(self) -> dict:
        """The folder's summary (`handdata info`), and for a view its own rows and columns (`view`)."""
        from handdata.quality.validate import info

        summary = info(self.path)
        if self._rows is not None or self._columns is not None or self.layers:
            summary["view"] = {"rows": len(self), "columns": self.column_names, "layers": list(self.layers)}
        return summary


def _scan_places(path: Path, metadata: pq.FileMetaData, k: int) -> np.ndarray | None:
    """(n, 2) int64 offset and length of each image of row group k of a local shard (handdata.dataset.pages), or
    None; the page headers read through a memory map closed again at once: the shard's own map would keep every
    page the scan touched (the headers sit between the images) mapped, and counted in the process's memory."""
    column = image_column_index(metadata)
    if column is None:
        return None
    try:
        with open_regular(path) as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
            view = memoryview(mapped)
            try:
                found = image_offsets(view, metadata.row_group(k), column)
            finally:
                view.release()
    except (OSError, ValueError) as exc:
        raise HanddataError(path, f"row group {k}", f"unreadable ({first_line(exc)})") from None
    return None if found is None else np.asarray(found, dtype=np.int64)


class _Group:
    """One row group, read (without image bytes when their places are known), columns converted once."""

    def __init__(self, table: pa.Table, shard: int, k: int, places: bool, names: list[str]):
        self.table, self.shard, self.k, self.places, self.names = table, shard, k, places, names
        self.nbytes = table.nbytes
        self._converted: dict[str, Any] = {}
        self._lock = threading.Lock()

    def column(self, name: str) -> Any:
        with self._lock:
            if name not in self._converted:
                column = self.table.column(name).combine_chunks()
                if pa.types.is_fixed_size_list(column.type):  # the python form's None: a row without a value
                    values = fixed_list_to_numpy(column)
                    self._converted[name] = (values, _has_value(name, column, values))
                elif name == "image":
                    self._converted[name] = column
                else:
                    self._converted[name] = column.to_pylist()
            return self._converted[name]

    def image(self, k: int, dataset: Dataset) -> dict:
        value = self.column("image")[k].as_py()
        if not self.places:
            return value
        return {"bytes": dataset._shard_file(self.shard).image(self.k, k), "path": value["path"]}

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
                out[name] = values[k].copy() if valid[k] else None  # a copy: writable, the cached group unchanged
            else:
                out[name] = _python_value(name, value[k])
        return out


def _all_layer_columns() -> list[str]:
    from handdata.core.schema import load

    return load("labels").names


def _python_value(name: str, value):
    """A non-fixed-size value as the python form gives it (lists of floats as float32 arrays)."""
    if name in ("distortion", "camera_params"):
        return None if value is None else np.asarray(value, dtype=np.float32)
    return value


class _LazyRow(Mapping):
    """Row i of a view, in its form, for a filter function: the image decoded only when the function reads it."""

    def __init__(self, dataset: Dataset, i: int):
        self._dataset, self._i = dataset, i
        if dataset.transform is not None or dataset._offsets is not None:
            self._values, self._image = dataset._row(i), None
            return
        raw = dataset.raw_row(i, decode=False)
        image = raw.get("image")
        if image is not None:
            raw["image"] = None  # the key stays; its value is made on first read
        self._values = dataset._formed(raw, dataset._output_all)
        self._image = image if "image" in self._values else None

    def __getitem__(self, name: str):
        value = self._values[name]
        if name == "image" and self._image is not None:
            ds = self._dataset
            value = self._values["image"] = forms.convert(
                {"image": ds.image(self._image) if ds.decode else self._image}, ds._form)["image"]
            self._image = None
        return value

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)


class _LazyBatch(Mapping):
    """A batch of a view's rows for a batched filter function: column -> values (stacked as the form stacks)."""

    def __init__(self, dataset: Dataset, positions: np.ndarray):
        self._rows = [_LazyRow(dataset, int(i)) for i in positions]
        self._form = dataset._form
        self._names = list(self._rows[0]) if self._rows else []
        self._cache: dict[str, Any] = {}

    def __getitem__(self, name: str):
        if name not in self._cache:
            self._cache[name] = forms.stack([r[name] for r in self._rows], self._form)
        return self._cache[name]

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


def _indices(key, n: int, what: str) -> np.ndarray:
    """Row positions of a view of n rows from integers (negative ones from the end), IndexError out of range."""
    indices = np.asarray(key if not isinstance(key, range) else np.arange(key.start, key.stop, key.step))
    if indices.dtype == bool or (indices.size and not np.issubdtype(indices.dtype, np.integer)):
        raise TypeError(what)
    indices = indices.astype(np.int64).reshape(-1)
    if indices.size and (indices.min() < -n or indices.max() >= n):
        raise IndexError(f"row {int(indices.min() if indices.min() < -n else indices.max())} of a dataset of {n} rows")
    return np.where(indices < 0, indices + n, indices)


def _split_sizes(n: int, test_size, train_size, what: str) -> tuple[int, int]:
    """(n_train, n_test) as datasets.Dataset.train_test_split computes them (ceil for the test's fraction, floor
    for the train's)."""
    if test_size is None and train_size is None:
        test_size = 0.25
    n_test = ceil(test_size * n) if isinstance(test_size, float) else test_size
    n_train = floor(train_size * n) if isinstance(train_size, float) else train_size
    if n_test is None:
        n_test = n - n_train
    if n_train is None:
        n_train = n - n_test
    if n_train < 0 or n_test < 0 or n_train + n_test > n:
        raise ValueError(f"train {n_train} + test {n_test} {what}: more than the {n} there are")
    if n_train == 0 or n_test == 0:
        raise ValueError(f"{n} {what} split into train {n_train} and test {n_test}: one side would be empty")
    return int(n_train), int(n_test)


def _offsets(offsets, columns: list[str]):
    """("all", offsets) for a sequence, ("keys", {column: offsets}) for a dict, None."""
    if offsets is None:
        return None
    if isinstance(offsets, Mapping):
        spec = {}
        for name, values in offsets.items():
            if name not in columns:
                raise ColumnNotFound(None, None, f"with_offsets: no column {name!r}")
            spec[name] = tuple(int(v) for v in values)
            if not spec[name]:
                raise ValueError(f"with_offsets: no offsets for {name}")
        return ("keys", spec) if spec else None
    values = tuple(int(v) for v in offsets)
    if not values:
        raise ValueError("with_offsets: at least one offset (0 is the row itself)")
    return ("all", values)


def _pad_value(pad: np.ndarray, form: str):
    if form == "torch":
        return require("torch", 'with_format("torch")').from_numpy(pad.copy())
    return pad.copy() if form == "numpy" else pad.tolist()


def _check_distinct_columns(where: str, manifest: Manifest, layers: tuple[str, ...]) -> None:
    """Layers read side by side must not share a column name (a row holds one value per name)."""
    from handdata.core.schema import load

    owner: dict[str, str] = {}
    recorded = manifest.layers
    for layer in layers:
        for name in load(recorded[layer].schema).names:
            if name != "sample_id" and name in owner:
                raise HanddataError(where, None, f"layers {owner[name]} and {layer} both have the column {name}: "
                                    "open them one at a time (handdata.open(p, layers=[name]))")
            owner.setdefault(name, layer)


def _check_layer_version(where: str, layer: LayerInfo) -> None:
    from handdata.core.schema import load

    schema = load(layer.schema)
    if layer.schema_version != schema.version:
        raise HanddataError(where, f"layer {layer.name}", f"written with {schema.name} schema version "
                            f"{layer.schema_version}; this handdata reads version {schema.version} (run the "
                            "label stage again)")


def _has_value(name: str, column: pa.Array, values: np.ndarray) -> np.ndarray:
    """Per row of a fixed-size list column: not null, and for an optional column not NaN / -1 throughout (what
    handdata writes for "no value": core/schema.py); the python form gives None elsewhere."""
    if name in frame_schema().required | load("labels").required:
        return column.is_valid().to_numpy(zero_copy_only=False)
    return given(column, values)


def _check_version(where: str, manifest: Manifest) -> None:
    supported = frame_schema().version
    version = manifest.schema_version
    if version != supported:
        raise HanddataError(where, None, f"written with schema version {version}; this handdata "
                            f"reads version {supported} (convert again, or use the handdata that wrote it)")
