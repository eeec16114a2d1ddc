"""Shard files: the one Parquet writer (ShardWriter), placing finished files, and reading shards back.

On disk (DESIGN.md §4; names in handdata.dataset.layout): a unit's frame rows in OUT/shards/<unit-id>-NNNNN.parquet
(a new file past FILE_BYTES), a label layer's in OUT/labels/<layer>/<the frame shard's file name>, with the frame
shard's row groups. A file is written in the store's tmp_dir (OUT/_work/tmp/ for a folder, a local temporary folder
for a URI) and hashed as it is written; the process holding OUT's lock then puts it in place (`place_shards`:
os.replace, or an upload and a move), so a killed run leaves no half file visible. The manifest lists each file
with its rows, bytes, sha256 and row groups.
Parquet settings (`writer_options`, after Hugging Face's writer): image bytes uncompressed, plain-encoded, without
statistics or dictionary, in data pages v1 (handdata.dataset.pages finds an image's bytes from the page headers);
other columns zstd, dictionaries only for repeating top-level strings, statistics for top-level scalars; a page
index; row groups of about ROW_GROUP_BYTES (a random row costs one row group read); the schema's `huggingface`
metadata kept.
"""
from __future__ import annotations

import hashlib
from functools import cache
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from handdata.dataset.layout import LABELS_DIR, SHARDS_DIR, dataset_file, listed_path  # noqa: F401
from handdata.dataset.manifest import Manifest, ShardInfo, read_manifest
from handdata.io.errors import HanddataError, first_line
from handdata.core.schema import TableSchema, frame_schema

ROW_GROUP_BYTES = 32 << 20  # uncompressed Arrow bytes per row group; random access reads images by place (pages.py)
FILE_BYTES = 1 << 30  # start a new file once a shard holds this many bytes
UNIQUE_STRINGS = frozenset({"sample_id", "meta"})  # one value per row: a dictionary would only cost


class _HashingFile:
    """A write-only file object that hashes what passes through it (no second read for the checksum).

    No fsync: the rename into place is what protects a killed run; damage from a power loss shows as a sha256
    mismatch in `handdata validate`."""

    def __init__(self, path: Path):
        self._file = open(path, "wb")
        self._sha = hashlib.sha256()
        self.size = 0
        self.closed = False

    def write(self, data) -> int:
        self._sha.update(data)
        self.size += len(data)
        return self._file.write(data)

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self.closed:
            self._file.close()
            self.closed = True

    @property
    def hexdigest(self) -> str:
        return self._sha.hexdigest()


@cache
def _leaf_paths(schema: pa.Schema) -> tuple[str, ...]:
    """Parquet leaf column paths of an Arrow schema (e.g. 'image.bytes', 'right_bbox.list.element')."""
    sink = pa.BufferOutputStream()
    pq.ParquetWriter(sink, schema).close()
    parquet_schema = pq.ParquetFile(pa.BufferReader(sink.getvalue())).schema
    return tuple(parquet_schema.column(i).path for i in range(len(parquet_schema)))


def writer_options(schema: pa.Schema, image_columns: tuple[str, ...] = ("image",)) -> dict:
    """ParquetWriter keyword arguments: embedded media raw (no compression, statistics or dictionary), every
    other column zstd; dictionaries only for top-level strings that repeat (dataset, sequence, camera ...),
    statistics only for top-level scalars (the ones a reader can filter on)."""
    leaves = _leaf_paths(schema.remove_metadata())  # pyarrow < 16 cannot hash a schema with metadata
    top = {p: schema.field(p.split(".")[0]) for p in leaves}
    is_bytes = [p.split(".")[0] in image_columns and p.endswith(".bytes") for p in leaves]
    scalars = [p for p in leaves if "." not in p]
    repeating = [p for p in scalars if pa.types.is_string(top[p].type) and p not in UNIQUE_STRINGS]
    return {
        "compression": {p: ("NONE" if b else "ZSTD") for p, b in zip(leaves, is_bytes)},
        "use_dictionary": repeating,
        "write_statistics": [p for p in scalars if not pa.types.is_binary(top[p].type)],
        "column_encoding": {p: "PLAIN" for p, b in zip(leaves, is_bytes) if b},
        "write_page_index": True,
        "data_page_version": "1.0",  # handdata.dataset.pages reads the image places from v1 page headers
    }


class ShardWriter:
    """The one Parquet writer of handdata's files (frame shards, label layers): writes batches into files
    `<unit>-NNNNN.parquet`, placed in `dest` only when complete, hashed as they are written.

    Frame shards: `write(batch)`, row groups of about `row_group_bytes`, a new file past `file_bytes`. A label layer
    file (`name=`, one file of that name): `write_row_group(table)`, each call one row group, so that the layer's
    row groups are the frame shard's."""

    def __init__(self, tmp_dir: Path, unit: str, schema: TableSchema, dest: str = SHARDS_DIR,
                 row_group_bytes: int = ROW_GROUP_BYTES, file_bytes: int = FILE_BYTES, name: str | None = None):
        """Files are written in `tmp_dir` (a local folder); their records name them `dest/<file>`."""
        self.unit, self.schema, self.dest, self.name = unit, schema, dest, name
        if name is not None:
            file_bytes = 1 << 62  # one file, never split
        self.row_group_bytes, self.file_bytes = row_group_bytes, file_bytes
        self.tmp_dir = Path(tmp_dir)
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        self._options = writer_options(schema.arrow)
        self._pending: list[pa.RecordBatch] = []
        self._pending_bytes = 0
        self._writer: pq.ParquetWriter | None = None
        self._file: _HashingFile | None = None
        self._file_rows = 0
        self._group_rows: list[int] = []
        self._tmp_paths: list[Path] = []
        self.shards: list[ShardInfo] = []

    def write(self, batch: pa.RecordBatch) -> None:
        if batch.num_rows == 0:
            return
        self._pending.append(batch)
        self._pending_bytes += batch.nbytes
        if self._pending_bytes >= self.row_group_bytes:
            self._flush_row_groups(final=False)

    def _flush_row_groups(self, final: bool) -> None:
        """Write the pending rows as row groups of about `row_group_bytes` (a large batch is sliced); keep a
        short remainder pending unless `final`."""
        if not self._pending:
            return
        table = pa.Table.from_batches(self._pending, schema=self.schema.arrow)
        rows_per_group = max(1, table.num_rows * self.row_group_bytes // max(table.nbytes, 1))
        start = 0
        while table.num_rows - start >= rows_per_group or (final and start < table.num_rows):
            chunk = table.slice(start, rows_per_group)
            self._write_row_group(chunk)
            start += chunk.num_rows
        rest = table.slice(start)
        self._pending = rest.to_batches() if rest.num_rows else []
        self._pending_bytes = table.nbytes * rest.num_rows // max(table.num_rows, 1)

    def write_row_group(self, table: pa.Table) -> None:
        """`table` as one row group of its own (after what `write` left pending)."""
        self._flush_row_groups(final=True)
        self._write_row_group(table)

    def _write_row_group(self, table: pa.Table) -> None:
        if self._writer is None:
            name = self.name or f"{self.unit}-{len(self.shards):05d}.parquet"
            tmp = self.tmp_dir / name
            self._tmp_paths.append(tmp)
            self._file = _HashingFile(tmp)
            self._writer = pq.ParquetWriter(self._file, self.schema.arrow, **self._options)
        self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self._file_rows += table.num_rows
        self._group_rows.append(table.num_rows)
        if self._file.size >= self.file_bytes:
            self._finish_file()

    def _finish_file(self) -> None:
        self._writer.close()
        self._file.close()
        tmp = self._tmp_paths[-1]
        rel = f"{self.dest}/{tmp.name}"
        self.shards.append(ShardInfo(rel, self._file_rows, self._file.size, self._file.hexdigest, self.unit,
                                     list(self._group_rows)))
        self._writer, self._file, self._file_rows, self._group_rows = None, None, 0, []

    def close(self) -> list[ShardInfo]:
        """Flush and finish every file in tmp_dir; `place_shards` (by the process holding the lock) puts them in
        place."""
        self._flush_row_groups(final=True)
        if self._writer is not None:
            self._finish_file()
        return self.shards

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._file.close()
        for tmp in self._tmp_paths:
            tmp.unlink(missing_ok=True)


def place_shards(store, shards: list[ShardInfo]) -> None:
    """Put a unit's finished files from the store's tmp_dir into place (handdata.dataset.store: atomic either way)."""
    for folder in sorted({str(Path(s.path).parent) for s in shards}):
        store.makedirs(folder)
    for shard in shards:
        store.put(store.tmp_dir / Path(shard.path).name, shard.path)


def shard_paths(dataset: str | Path, manifest: Manifest | None = None) -> list[Path]:
    manifest = manifest or read_manifest(dataset)
    return [dataset_file(dataset, s.path) for s in manifest.shards]


def iter_batches(dataset, columns: list[str] | None = None,
                 manifest: Manifest | None = None) -> Iterator[pa.RecordBatch]:
    """Every row of the dataset (a folder, a pyarrow.fs URI or a store) in manifest order, one row group at a time
    (bounded memory: no pre-buffering of the whole file)."""
    from handdata.dataset.store import location, open_store

    store = dataset if hasattr(dataset, "source") else open_store(location(dataset))
    manifest = manifest or read_manifest(store)
    for shard in manifest.shards:
        rel = listed_path(shard.path, f"{store.display}/manifest.json")
        for _, batches in row_groups(store.source(rel), columns, where=f"{store.display}/{rel}"):
            yield from batches


def schema_difference(parquet: pq.ParquetFile, schema: TableSchema) -> str | None:
    """How a shard file's columns differ from `schema` (None when they are the same)."""
    arrow = parquet.schema_arrow
    if arrow.remove_metadata() == schema.arrow.remove_metadata():
        return None
    differing = [f.name for f in schema.arrow if f.name not in arrow.names or arrow.field(f.name) != f]
    shown = ", ".join(differing[:4]) + (f" and {len(differing) - 4} more" if len(differing) > 4 else "")
    return f"schema differs from {schema.name} v{schema.version} in {shown or 'column order'}"


def count_differences(parquet: pq.ParquetFile, entry: ShardInfo) -> list[str]:
    """Where a shard file's rows and row groups differ from its manifest entry (what readers index it by)."""
    out = []
    if parquet.metadata.num_rows != entry.rows:
        out.append(f"{parquet.metadata.num_rows} rows, manifest says {entry.rows}")
    groups = [parquet.metadata.row_group(i).num_rows for i in range(parquet.num_row_groups)]
    if entry.row_groups and entry.row_groups != groups:  # [] when the manifest lists none
        out.append(f"row groups of {groups} rows, manifest says {entry.row_groups}")
    return out


def open_shard(path: str | Path | object, where: str | Path | None = None) -> pq.ParquetFile:
    """A frame shard file (a path or an open file) as Parquet; a damaged one, or one of another schema, is a
    HanddataError naming it."""
    try:
        parquet = pq.ParquetFile(path, pre_buffer=False)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise HanddataError(where or path, None, f"unreadable shard ({first_line(exc)})") from None
    difference = schema_difference(parquet, frame_schema())
    if difference is not None:
        raise HanddataError(where or path, None, f"{difference}: not a frame shard of this handdata")
    return parquet


def row_groups(path, columns: list[str] | None = None, batch_size: int = 1 << 16, where: str | None = None):
    """Yield (row group index, its record batches read now) of one shard (a path or an open file); damage is a
    HanddataError naming the file (`where`) and the row group, never an Arrow exception."""
    where = where or path
    parquet = open_shard(path, where)
    for i in range(parquet.num_row_groups):
        try:
            batches = list(parquet.iter_batches(row_groups=[i], columns=columns, batch_size=batch_size))
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise HanddataError(where, f"row group {i}", f"unreadable ({first_line(exc)})") from None
        yield i, batches
