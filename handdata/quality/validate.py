"""`handdata validate` and `handdata info`: check a dataset folder against its manifest and the contract.

validate checks the manifest's own structure (a manifest missing keys is one error line, exit 2), that shards/
holds only the files it lists, then per shard: the file is there with the manifest's size and sha256; its Arrow
schema is the frame schema (with the Hugging Face metadata); its rows and row groups; then per row: required
columns hold values, every image decodes strictly (a corrupt scan that libjpeg only warns about is a problem) at
the stored width and height, joints are finite where valid, boxes are ordered, meta is a JSON object; and over
the dataset: no sample_id twice, and the manifest's counts equal the ones recomputed from the rows.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.io.errors import HanddataError, first_line
from handdata.io.jsonfiles import parse
from handdata.io.media import decode_strict
from handdata.io.paths import read_under
from handdata.core.options import RunOptions
from handdata.dataset.manifest import Manifest, ShardInfo, count_batch, empty_counts, listed_path
from handdata.execution.jobs import run_jobs
from handdata.core.schema import SIDES, fixed_list_to_numpy, frame_schema, given
from handdata.dataset.shards import SHARDS_DIR, count_differences, schema_difference
from handdata.dataset.manifest import MANIFEST, read_manifest
from handdata.dataset.store import location, open_store

MAX_PROBLEMS_PER_SHARD = 20


@dataclass
class ShardCheck:
    path: str
    rows: int = 0
    images: int = 0
    problems: list[str] = field(default_factory=list)
    sample_ids: list[str] = field(default_factory=list)
    counts: dict = field(default_factory=empty_counts)

    def problem(self, text: str) -> None:
        if len(self.problems) < MAX_PROBLEMS_PER_SHARD:
            self.problems.append(f"{self.path}: {text}")


@dataclass
class ValidationReport:
    dataset: str | Path
    shards: int
    rows: int
    images: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


class _CheckShard:
    """One shard's checks, as a job of the runner."""

    def __call__(self, job: tuple, folder) -> tuple[ShardCheck, list[str]]:
        return check_shard(*job), []

    @staticmethod
    def failure(job: tuple, message: str) -> ShardCheck:
        result = ShardCheck(job[1].path)
        result.problem(f"checking it, {message}")
        return result


def validate(dataset: str | Path, run: RunOptions | None = None, rows: np.ndarray | None = None,
             root: str | Path | None = None, source: str | Path | None = None, **run_options) -> ValidationReport:
    """Check every shard of `dataset` (jobs of the runner: `run`, or RunOptions fields as keywords); raises
    HanddataError only when the manifest is missing or malformed. `rows` (sorted dataset rows, a view's): only
    the shards that hold them (whole files: size, checksum, schema) and those rows; the folder-wide checks
    (files not listed, the manifest's counts, the layers) are then left out. `source`: the source ROOT to compare
    with what the conversion read (source_changes)."""
    run = RunOptions.of(run, run_options)
    dataset = location(dataset)
    store = open_store(dataset)
    manifest = read_manifest(store)  # checked: every key read below is there, of its type
    where = f"{store.display}/{MANIFEST}"
    problems: list[str] = []
    schema = frame_schema()
    if manifest.schema_version != schema.version:
        problems.append(f"{where}: schema_version {manifest.schema_version}, this handdata reads "
                        f"{schema.version}")
    listed = {Path(s.path).name for s in manifest.shards}
    if rows is None and store.kind(SHARDS_DIR) == "dir":
        for name in store.listdir(SHARDS_DIR):
            if name not in listed:
                problems.append(f"{store.display}/{SHARDS_DIR}/{name}: not listed in the manifest (readers of "
                                "shards/*.parquet would take it)")
    root = str(root) if root is not None else manifest.source.root  # reference mode: where ROOT is now
    jobs = [(str(dataset), shard, root, part) for shard, part in zip(manifest.shards, _rows_by_shard(manifest, rows))
            if part is None or len(part)]
    done = {id(job): result for job, result in run_jobs(_CheckShard(), jobs, run, name=lambda j: j[1].path,
                                                        bar="validate shards", total=len(jobs))}
    checks = [done[id(job)] for job in jobs]  # in the manifest's order
    seen: set[str] = set()
    counts = empty_counts()
    for shard_check in checks:
        problems.extend(shard_check.problems)
        for sample_id in shard_check.sample_ids:
            if sample_id in seen:
                problems.append(f"{shard_check.path}: duplicate sample_id {sample_id}")
            seen.add(sample_id)
        for key, value in shard_check.counts.items():
            counts[key] = value + counts[key] if isinstance(value, int) else {
                k: v + counts[key][k] for k, v in value.items()}
    recorded = {key: asdict(manifest.counts)[key] for key in counts}
    if rows is None and recorded != counts:
        problems.append(f"{where}: counts {_differences(recorded, counts)} (manifest, then rows)")
    if rows is None:
        problems += check_layers(store, manifest)
    if source is not None:
        problems += source_changes(store, manifest, Path(source))
    rows = sum(c.rows for c in checks)
    return ValidationReport(dataset, len(checks), rows, sum(c.images for c in checks), problems)


def source_changes(store, manifest: Manifest, root: Path) -> list[str]:
    """The source files that are not as the conversion read them (handdata.io.provenance), named with the units
    that read them: a file discovery read concerns every unit."""
    from handdata.io import provenance

    if not root.is_dir():
        return [f"{root}: the source ROOT is not a folder"]
    if not manifest.provenance.recorded:
        return [f"{store.display}/{MANIFEST}: no provenance (converted before handdata recorded it): convert again to "
                "record it"]
    problems = [f"{root / rel}: {what} since the conversion (read at discovery: every unit depends on it)"
                for rel, what in provenance.changes(manifest.provenance.files, root)]
    for unit in manifest.units:
        problems += [f"unit {unit.id}: {root / rel}: {what} since the conversion"
                     for rel, what in provenance.changes(unit.input_files, root)]
        if unit.input_images:
            paths = [p for s in unit.shards for p in pq.read_table(store.source(listed_path(s.path, None)),
                                                                    columns=["image.path"]).column(0).to_pylist()]
            what = provenance.image_changes(unit.input_images, paths, root, lambda: _embedded_images(store, unit))
            if what:
                problems.append(f"unit {unit.id}: {what} since the conversion")
    return problems


def _embedded_images(store, unit) -> Iterator[tuple[str, bytes]]:
    """(image.path, image.bytes) of each of a unit's rows, read a row group at a time (bounded memory): the
    bytes a conversion in embed mode read, for provenance.image_changes to compare with the source's."""
    for shard in unit.shards:
        parquet = pq.ParquetFile(store.source(listed_path(shard.path, None)), pre_buffer=False)
        for group in range(parquet.num_row_groups):
            image = parquet.read_row_group(group, columns=["image.path", "image.bytes"]).column("image")
            for chunk in image.chunks:
                for rel, data in zip(chunk.field("path").to_pylist(), chunk.field("bytes")):
                    yield rel, data.as_py()


def _differences(recorded: dict, counted: dict) -> str:
    out = []
    for key in counted:
        if isinstance(counted[key], dict):
            out += [f"{key}.{k} {recorded[key][k]} != {v}" for k, v in counted[key].items() if recorded[key][k] != v]
        elif recorded[key] != counted[key]:
            out.append(f"{key} {recorded[key]} != {counted[key]}")
    return ", ".join(out)


def _rows_by_shard(manifest: Manifest, rows: np.ndarray | None) -> list[np.ndarray | None]:
    """Each shard's own row numbers among `rows` (dataset rows); None for every shard when rows is None."""
    shard_rows = [s.rows for s in manifest.shards]
    if rows is None:
        return [None] * len(shard_rows)
    ends = np.cumsum(shard_rows)
    starts = ends - shard_rows
    rows = np.asarray(rows, np.int64)
    return [rows[(rows >= lo) & (rows < hi)] - lo for lo, hi in zip(starts, ends)]


def check_shard(dataset: str, shard: ShardInfo, root: str, rows: np.ndarray | None = None) -> ShardCheck:
    """A shard file against its manifest entry and the schema, then its rows (all, or the shard rows `rows`)."""
    check_ = ShardCheck(shard.path)
    store = open_store(location(dataset))
    try:
        rel = listed_path(shard.path, f"{store.display}/{MANIFEST}")
        source = store.source(rel)
        if store.kind(rel) != "file":
            check_.problem("missing shard file")
            return check_
        if store.size(rel) != shard.bytes:
            check_.problem(f"size {store.size(rel)} bytes, manifest says {shard.bytes}")
            return check_
        if store.sha256(rel) != shard.sha256:
            check_.problem("sha256 differs from the manifest (file changed or corrupt)")
            return check_
    except HanddataError as exc:
        check_.problem(str(exc))
        return check_
    except OSError as exc:  # an object store that fails the read
        check_.problem(f"cannot be read ({first_line(exc)})")
        return check_
    schema = frame_schema()
    try:
        parquet = pq.ParquetFile(source, pre_buffer=False)
    except (pa.ArrowException, OSError) as exc:
        check_.problem(f"not a readable Parquet file ({exc})")
        return check_
    difference = schema_difference(parquet, schema)
    if difference is not None:
        check_.problem(difference)
        return check_
    if b"huggingface" not in (parquet.schema_arrow.metadata or {}):
        check_.problem("no huggingface features metadata (images would not decode in datasets)")
    for difference in count_differences(parquet, shard):
        check_.problem(difference)
    first = 0
    for i in range(parquet.num_row_groups):
        table = parquet.read_row_group(i)
        if rows is not None:
            picked = rows[(rows >= first) & (rows < first + table.num_rows)] - first
            first += table.num_rows
            if not len(picked):
                continue
            table = table.take(pa.array(picked))
        _check_rows(table, check_, Path(root), f"{store.display}/{MANIFEST}")
        for batch in table.to_batches():
            count_batch(batch, check_.counts)
    return check_


def _check_rows(table: pa.Table, check_: ShardCheck, root: Path, manifest_path: str) -> None:
    schema = frame_schema()
    for name in schema.required:
        nulls = table.column(name).null_count
        if nulls:
            check_.problem(f"{nulls} null value(s) in required column {name}")
    for field in schema.arrow:
        if pa.types.is_fixed_size_list(field.type) and field.name not in schema.required \
                and table.column(field.name).null_count:
            check_.problem(f"{table.column(field.name).null_count} null value(s) in {field.name}: a fixed-size list "
                           "holds NaN for 'no value' (pyarrow <= 25 cannot read a null there)")
    ids = [str(i) for i in table.column("sample_id").to_pylist()]
    check_.sample_ids.extend(ids)
    check_.rows += table.num_rows
    widths = table.column("image_width").to_numpy(zero_copy_only=False)
    heights = table.column("image_height").to_numpy(zero_copy_only=False)
    for row, image in enumerate(table.column("image").to_pylist()):
        where = f"row {ids[row]}"
        if image is None:
            continue  # reported as a null in a required column
        data = image["bytes"]
        if data is None and not root.is_dir():
            check_.problem(f"the source root {root} the rows' images are under is not there (moved? validate "
                           "--root NEW_ROOT)")
            break
        if data is None:  # --images reference: the file must be there, under the source root
            try:
                data = read_under(root, image["path"], manifest_path, ids[row])
            except HanddataError as exc:
                check_.problem(str(exc))
                continue
        try:
            pixels = decode_strict(data, where, reduce=8)
        except HanddataError as exc:
            check_.problem(str(exc))
            continue
        expected = (-(-int(heights[row]) // 8), -(-int(widths[row]) // 8))
        full = (int(heights[row]), int(widths[row]))
        if pixels.shape[:2] not in (expected, full):
            check_.problem(f"{where}: image decodes to {pixels.shape[1]}x{pixels.shape[0]} (at 1/8 for JPEG), "
                           f"columns say {widths[row]}x{heights[row]}")
        else:
            check_.images += 1
    for side in SIDES:
        joints_valid = fixed_list_to_numpy(table.column(f"{side}_joints_valid")).astype(bool)
        joints_2d = fixed_list_to_numpy(table.column(f"{side}_joints_2d"))
        bad = (joints_valid & ~np.isfinite(joints_2d).all(-1)).any(-1)
        joints_3d = fixed_list_to_numpy(table.column(f"{side}_joints_3d"))
        has_3d = given(table.column(f"{side}_joints_3d"), joints_3d)
        bad |= has_3d & (joints_valid & ~np.isfinite(joints_3d).all(-1)).any(-1)
        for row in np.flatnonzero(bad)[:3]:
            check_.problem(f"row {ids[row]}: {side} joints not finite where valid")
        boxes = fixed_list_to_numpy(table.column(f"{side}_bbox"))
        has_box = given(table.column(f"{side}_bbox"), boxes)
        if has_box.any():
            disordered = has_box & ~((boxes[:, 0] <= boxes[:, 2]) & (boxes[:, 1] <= boxes[:, 3]))
            for row in np.flatnonzero(disordered)[:3]:
                check_.problem(f"row {ids[row]}: {side}_bbox is not x0 <= x1, y0 <= y1")
    for row, meta in enumerate(table.column("meta").to_pylist()):
        try:
            if not isinstance(parse(meta, check_.path, ids[row]), dict):
                raise HanddataError(check_.path, ids[row], "not an object")
        except (TypeError, HanddataError) as exc:
            check_.problem(f"row {ids[row]}: meta is not a JSON object ({getattr(exc, 'reason', 'null')})")


def check_layers(store, manifest: Manifest) -> list[str]:
    """Each label layer: its files as the manifest lists them (size, sha256), the labels schema, and row for row
    and row group for row group in step with the frame shards (sample_id equal)."""
    from handdata.core.schema import load

    problems = []
    schema = load("labels")
    frame_shards = manifest.shards
    for name, layer in manifest.layers.items():
        if [Path(s.path).name for s in layer.shards] != [Path(s.path).name for s in frame_shards]:
            problems.append(f"layer {name}: its files are not one per frame shard, in order")
            continue
        for frame_shard, shard in zip(frame_shards, layer.shards):
            where = f"layer {name}: {shard.path}"
            try:
                rel = listed_path(shard.path, f"{store.display}/{MANIFEST}")
                store.source(rel)
                if store.kind(rel) != "file":
                    problems.append(f"{where}: missing")
                elif store.size(rel) != shard.bytes or store.sha256(rel) != shard.sha256:
                    problems.append(f"{where}: size or sha256 differs from the manifest (changed since the stage "
                                    "wrote it)")
                else:
                    problems += _check_layer_file(store, rel, listed_path(frame_shard.path, None), schema, where)
            except HanddataError as exc:
                problems.append(str(exc))
    return problems


def _check_layer_file(store, rel: str, frame_rel: str, schema, where: str) -> list[str]:
    try:
        layer, frames = pq.ParquetFile(store.source(rel)), pq.ParquetFile(store.source(frame_rel))
    except (pa.ArrowException, OSError) as exc:
        return [f"{where}: not readable ({first_line(exc)})"]
    if layer.schema_arrow.remove_metadata() != schema.arrow.remove_metadata():
        return [f"{where}: schema differs from labels v{schema.version}"]
    groups = [layer.metadata.row_group(i).num_rows for i in range(layer.num_row_groups)]
    frame_groups = [frames.metadata.row_group(i).num_rows for i in range(frames.num_row_groups)]
    if groups != frame_groups:
        return [f"{where}: row groups of {groups} rows, the frame shard has {frame_groups}"]
    for k in range(len(groups)):
        ids = layer.read_row_group(k, columns=["sample_id"]).column("sample_id")
        if not ids.equals(frames.read_row_group(k, columns=["sample_id"]).column("sample_id")):
            return [f"{where}: row group {k} is out of step with its frame shard (sample_id differs)"]
    return []


def info(dataset: str | Path) -> dict:
    """A summary of a dataset from its manifest: source, rows, shards, bytes, counts, layers, errors."""
    dataset = location(dataset)
    store = open_store(dataset)
    return {"dataset": str(dataset), **read_manifest(store).summary()}

