"""Writing a label layer: files aligned row for row and row group for row group with the frame shards.

A stage (hands23.py, wildhands.py) gives a `Labeler`: a picklable object that makes the label columns of one
frame row group from the frame columns it reads (never the image bytes) and the row's place in the dataset.
`write_layer` runs it one frame shard at a time, as a job of the local process pool or a Ray task (--executor
ray; the frame columns travel in the job, the stage's input files are read where they are, so on a cluster they
sit on a shared file system), writes OUT/labels/<name>/<shard file name> with the same row groups, under the
dataset's lock, into a fresh folder that then takes the old layer's place in one step (renameat2
RENAME_EXCHANGE on Linux), and records the layer in the manifest: its stage, options, the checksums of its input
files, its shard files' checksums, and its counts. Re-running a stage replaces its layer.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Protocol

import pyarrow as pa

from handdata.dataset.card import write_card
from handdata.core.options import RunOptions
from handdata.execution.jobs import run_jobs
from handdata.core.context import Context
from handdata.io.errors import EnvironmentFailure, HanddataError, first_line
from handdata.core.options import OnError
from handdata.dataset.store import open_store
from handdata.core.schema import load
from handdata.dataset.shards import LABELS_DIR, ShardWriter, open_shard
from handdata.dataset.manifest import LAYER_NAME, MANIFEST, Manifest, ShardInfo, listed_path
from handdata.dataset.outdir import refuse_links
from handdata.io.atomic import file_digest

# The frame columns a stage may read (image.path is the image's name; its bytes are never read).
FRAME_COLUMNS = ("sample_id", "dataset", "sequence", "camera", "frame", "image.path", "image_width", "image_height",
                 "right_valid", "right_bbox", "right_mask", "left_valid", "left_bbox", "left_mask")


class Labeler(Protocol):
    def __call__(self, table: pa.Table, row0: int, ctx: Context) -> Mapping[str, object]:
        """The label columns of a row group whose first row is row `row0` of the dataset; problems go to ctx
        (ctx.error), what is counted to ctx.observe (added to the layer's counts)."""

    def part(self, row0: int, rows: int) -> "Labeler":
        """The same labeler holding only what rows row0 .. row0 + rows - 1 need (what a job carries)."""


@dataclass
class LayerSummary:
    dataset: Path
    name: str
    entry: dict  # the manifest's layers[name]

    @property
    def counts(self) -> dict:
        return self.entry["counts"]

    @property
    def errors(self) -> list[dict]:
        """The items the stage skipped (file, item, reason)."""
        return self.entry["errors"]


def input_record(path: Path) -> dict:
    """How the manifest remembers an input file: path, size and sha256."""
    path = Path(path)
    return {"path": str(path.resolve()), "bytes": path.stat().st_size, "sha256": file_digest(path)}  # regular files only


def read_frame_columns(dataset, manifest: Manifest):
    """Yield (shard index, row group index, table of FRAME_COLUMNS) over the whole dataset, in order; `dataset` is
    a folder, a pyarrow.fs URI or a store."""
    store = dataset if hasattr(dataset, "open_input") else open_store(dataset)
    for s, shard in enumerate(manifest.shards):
        with store.open_input(listed_path(shard.path, f"{store.display}/{MANIFEST}")) as f:
            parquet = open_shard(f, f"{store.display}/{shard.path}")
            for k in range(parquet.num_row_groups):
                try:
                    table = parquet.read_row_group(k, columns=list(FRAME_COLUMNS))
                except (pa.ArrowException, OSError, ValueError) as exc:
                    raise HanddataError(f"{store.display}/{shard.path}", f"row group {k}",
                                        f"unreadable ({first_line(exc)})") from None
                i = table.column_names.index("image")
                paths = table.column("image").combine_chunks().field("path")  # the struct's one field read
                yield s, k, table.set_column(i, "image_path", paths)


@contextmanager
def locked(dataset, name: str) -> Iterator:
    """The dataset's store, its lock held, for writing layer `name`: a stage that reads the dataset to make its
    labels (the audit) reads it under the lock it writes the layer with (`write_layer(..., store=...)`), so no other
    run changes it between. A linked labels/ or labels/<name> is refused first, as convert refuses it: what the
    stage writes or deletes stays in the dataset."""
    store = open_store(dataset)
    try:
        refuse_links(store, (LABELS_DIR, f"{LABELS_DIR}/{name}"))
        with store.lock():
            yield store
    finally:
        store.close()


def write_layer(dataset, name: str, labeler: Labeler, entry: dict, run: RunOptions | None = None,
                store=None) -> LayerSummary:
    """Write layer `name` of `dataset` (a folder or a pyarrow.fs URI) with `labeler`; `entry` is what the manifest
    records besides the files (stage, options, inputs, counts, errors); the jobs' counts and errors are added to
    it. `run`: how the jobs run and the error policy (RunOptions). `store`: the dataset's store from
    `locked(dataset, name)` (its lock already held), else it is opened and locked here."""
    run = run if run is not None else RunOptions()
    if not LAYER_NAME.fullmatch(name):
        raise HanddataError(None, None, f"--name {name!r}: a layer name is lowercase letters, digits and _")
    if store is None:
        with locked(dataset, name) as held:
            return write_layer(dataset, name, labeler, entry, run, store=held)
    schema = load("labels")  # what follows runs under the lock `store` holds
    manifest = Manifest.read(store)
    rel = f"{LABELS_DIR}/{name}"
    staged = store.staging(rel)
    try:
        results = _run_jobs(_jobs(store, manifest, labeler, run.on_error), staged, run)
        shards = [_shard_record(r.file) for r in results]
        store.commit_folder(staged, rel)
    except OSError as exc:
        store.discard_staging(staged)
        raise EnvironmentFailure.from_os_error(exc, store.display) from None
    except BaseException:
        store.discard_staging(staged)
        raise
    counts = dict(entry.get("counts", {}))  # the stage's own, in its order; what the jobs counted added in
    errors = list(entry.get("errors", []))
    for r in results:
        for key, n in sorted(r.observed.items()):
            counts[key] = counts.get(key, 0) + n
        errors += r.errors
    entry = {"schema": schema.name, "schema_version": schema.version, **entry, "counts": counts,
             "errors": errors, "shards": [dict(s, path=f"{rel}/{s['path']}") for s in shards]}
    manifest = manifest.with_layer(name, entry)
    write_card(store, manifest)  # the licence of the card there stays
    manifest.write(store)
    return LayerSummary(store.display, name, entry)


@dataclass
class _ShardJob:
    shard: str  # the frame shard's file name, which the layer file takes
    row0: int  # the dataset row of its first row
    tables: list  # its row groups' frame columns
    labeler: Labeler
    on_error: OnError


@dataclass
class _ShardResult:
    shard: str
    file: ShardInfo  # the layer file as written: rows, bytes, sha256 and row groups
    errors: list[dict]
    observed: dict


def _jobs(dataset, manifest: Manifest, labeler: Labeler, on_error: OnError) -> Iterator[_ShardJob]:
    shard_names = [Path(s.path).name for s in manifest.shards]  # a layer file takes its frame shard's name
    row0, current, tables = 0, None, []
    for s, _, table in read_frame_columns(dataset, manifest):
        if s != current and tables:
            yield _job(shard_names[current], row0, tables, labeler, on_error)
            row0 += sum(t.num_rows for t in tables)
            tables = []
        current = s
        tables.append(table)
    if tables:
        yield _job(shard_names[current], row0, tables, labeler, on_error)


def _job(shard: str, row0: int, tables: list, labeler: Labeler, on_error: OnError) -> _ShardJob:
    rows = sum(t.num_rows for t in tables)
    return _ShardJob(shard, row0, tables, labeler.part(row0, rows), on_error)


class _LabelTask:
    """One frame shard's layer file, written in `folder` (ShardWriter: one row group per frame row group)."""

    def __call__(self, job: _ShardJob, folder: Path) -> tuple[_ShardResult, list[str]]:
        schema = load("labels")
        ctx = Context(job.on_error)
        writer = ShardWriter(folder, job.shard, schema, dest="", name=job.shard)
        row0 = job.row0
        try:
            for k, table in enumerate(job.tables):
                columns = dict(job.labeler(table, row0, ctx))
                columns["sample_id"] = table.column("sample_id")
                batch = schema.batch(columns, table.num_rows)
                schema.check(batch, f"label layer row group {k} of {job.shard}")
                writer.write_row_group(pa.Table.from_batches([batch]))
                row0 += table.num_rows
            [written] = writer.close()
        except BaseException:
            writer.abort()
            raise
        return _ShardResult(job.shard, written, ctx.errors, dict(ctx.observed)), [job.shard]

    @staticmethod
    def failure(job: _ShardJob, message: str):
        raise HanddataError(None, job.shard, message)


def _run_jobs(jobs: Iterator[_ShardJob], folder: Path, run: RunOptions) -> list[_ShardResult]:
    """Every job's layer file in `folder`; the results in the frame shards' order, whatever order they finished in."""
    order: list[str] = []
    listed = (order.append(job.shard) or job for job in jobs)
    done = {r.shard: r for _, r in run_jobs(_LabelTask(), listed, run, name=lambda j: j.shard, folder=folder,
                                            bar="label shards")}
    return [done[shard] for shard in order]


def _shard_record(file: ShardInfo) -> dict:
    """The manifest's record of a layer file (a frame shard's record without `unit`)."""
    return {"path": Path(file.path).name, "rows": file.rows, "bytes": file.bytes, "sha256": file.sha256,
            "row_groups": file.row_groups}

