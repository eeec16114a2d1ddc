"""`handdata validate` and `handdata info`: check a dataset folder against its manifest and the contract.

validate checks, per shard: the file is there with the manifest's size and sha256; its Arrow schema is the
frame schema (with the Hugging Face metadata); its row count; then per row: required columns hold values,
every image decodes at the stored width and height, joints are finite where valid, boxes are ordered, meta is
a JSON object; and over the dataset: no sample_id twice, the frame count matches the manifest.
"""

from __future__ import annotations

import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.media import decode, probe
from handdata.run import worker_context
from handdata.errors import HanddataError
from handdata.schema import SIDES, fixed_list_to_numpy, frame_schema
from handdata.shards import read_manifest, sha256_file

MAX_PROBLEMS_PER_SHARD = 20


@dataclass
class ShardCheck:
    path: str
    rows: int = 0
    images: int = 0
    problems: list[str] = field(default_factory=list)
    sample_ids: list[str] = field(default_factory=list)

    def problem(self, text: str) -> None:
        if len(self.problems) < MAX_PROBLEMS_PER_SHARD:
            self.problems.append(f"{self.path}: {text}")


@dataclass
class ValidationReport:
    dataset: Path
    shards: int
    rows: int
    images: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


def validate(dataset: str | Path, workers: int | None = None) -> ValidationReport:
    """Check every shard of `dataset`; raises HanddataError only when there is no readable manifest."""
    dataset = Path(dataset)
    manifest = read_manifest(dataset)
    problems: list[str] = []
    schema = frame_schema()
    if manifest.get("schema_version") != schema.version:
        problems.append(f"{dataset / 'manifest.json'}: schema_version {manifest.get('schema_version')}, "
                        f"this handdata reads {schema.version}")
    root = Path(manifest.get("source", {}).get("root", "."))
    jobs = [(str(dataset), shard, str(root)) for shard in manifest["shards"]]
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    if workers == 1:
        checks = [check_shard(*job) for job in jobs]
    else:
        with ProcessPoolExecutor(workers, mp_context=worker_context()) as pool:
            checks = list(pool.map(check_shard, *zip(*jobs)))
    seen: set[str] = set()
    for check in checks:
        problems.extend(check.problems)
        for sample_id in check.sample_ids:
            if sample_id in seen:
                problems.append(f"{check.path}: duplicate sample_id {sample_id}")
            seen.add(sample_id)
    rows = sum(c.rows for c in checks)
    frames = manifest.get("counts", {}).get("frames")
    if frames != rows:
        problems.append(f"{dataset / 'manifest.json'}: counts.frames is {frames}, the shards hold {rows} rows")
    return ValidationReport(dataset, len(checks), rows, sum(c.images for c in checks), problems)


def check_shard(dataset: str, shard: dict, root: str) -> ShardCheck:
    path = Path(dataset) / shard["path"]
    check = ShardCheck(shard["path"])
    if not path.is_file():
        check.problem("missing shard file")
        return check
    if path.stat().st_size != shard["bytes"]:
        check.problem(f"size {path.stat().st_size} bytes, manifest says {shard['bytes']}")
        return check
    if sha256_file(path) != shard["sha256"]:
        check.problem("sha256 differs from the manifest (file changed or corrupt)")
        return check
    schema = frame_schema()
    try:
        parquet = pq.ParquetFile(path, pre_buffer=False)
    except pa.ArrowException as exc:
        check.problem(f"not a readable Parquet file ({exc})")
        return check
    arrow = parquet.schema_arrow
    if arrow.remove_metadata() != schema.arrow.remove_metadata():
        differing = [f.name for f in schema.arrow if f.name not in arrow.names or arrow.field(f.name) != f]
        check.problem(f"schema differs from frame v{schema.version} in {differing or 'column order'}")
        return check
    if b"huggingface" not in (arrow.metadata or {}):
        check.problem("no huggingface features metadata (images would not decode in datasets)")
    if parquet.metadata.num_rows != shard["rows"]:
        check.problem(f"{parquet.metadata.num_rows} rows, manifest says {shard['rows']}")
    for i in range(parquet.num_row_groups):
        batch = parquet.read_row_group(i)
        _check_rows(batch, check, Path(root))
    return check


def _check_rows(table: pa.Table, check: ShardCheck, root: Path) -> None:
    schema = frame_schema()
    for name in schema.required:
        nulls = table.column(name).null_count
        if nulls:
            check.problem(f"{nulls} null value(s) in required column {name}")
    ids = table.column("sample_id").to_pylist()
    check.sample_ids.extend(ids)
    check.rows += table.num_rows
    widths = table.column("image_width").to_numpy()
    heights = table.column("image_height").to_numpy()
    for row, image in enumerate(table.column("image").to_pylist()):
        data = image["bytes"]
        where = f"row {ids[row]}"
        if data is None:  # --images reference: the file must be there under the source root
            try:
                data = (root / image["path"]).read_bytes()
            except OSError:
                check.problem(f"{where}: referenced image {root / image['path']} is not readable")
                continue
        try:
            info = probe(data, where)
        except HanddataError as exc:
            check.problem(str(exc))
            continue
        reduce = 8 if info.format == "jpeg" else 1
        pixels = decode(data, reduce=reduce, color=False)
        expected = (math.ceil(heights[row] / reduce), math.ceil(widths[row] / reduce))
        if pixels is None:
            check.problem(f"{where}: image does not decode")
        elif pixels.shape[:2] != expected or (info.width, info.height) != (widths[row], heights[row]):
            check.problem(f"{where}: image is {info.width}x{info.height}, columns say {widths[row]}x{heights[row]}")
        else:
            check.images += 1
    for side in SIDES:
        joints_valid = fixed_list_to_numpy(table.column(f"{side}_joints_valid"))
        joints_2d = fixed_list_to_numpy(table.column(f"{side}_joints_2d"))
        bad = (joints_valid & ~np.isfinite(joints_2d).all(-1)).any(-1)
        joints_3d_col = table.column(f"{side}_joints_3d")
        has_3d = joints_3d_col.is_valid().to_numpy(zero_copy_only=False)
        if has_3d.any():
            joints_3d = fixed_list_to_numpy(joints_3d_col)
            bad |= has_3d & (joints_valid & ~np.isfinite(joints_3d).all(-1)).any(-1)
        for row in np.flatnonzero(bad)[:3]:
            check.problem(f"row {ids[row]}: {side} joints not finite where valid")
        bbox_col = table.column(f"{side}_bbox")
        has_box = bbox_col.is_valid().to_numpy(zero_copy_only=False)
        if has_box.any():
            boxes = fixed_list_to_numpy(bbox_col)
            disordered = has_box & ~((boxes[:, 0] <= boxes[:, 2]) & (boxes[:, 1] <= boxes[:, 3]))
            for row in np.flatnonzero(disordered)[:3]:
                check.problem(f"row {ids[row]}: {side}_bbox is not x0 <= x1, y0 <= y1")
    for row, meta in enumerate(table.column("meta").to_pylist()):
        try:
            if not isinstance(json.loads(meta), dict):
                raise ValueError
        except (TypeError, ValueError):
            check.problem(f"row {ids[row]}: meta is not a JSON object")


def info(dataset: str | Path) -> dict:
    """A summary of a dataset from its manifest: source, rows, shards, bytes, counts, layers, errors."""
    manifest = read_manifest(dataset)
    return {
        "dataset": str(dataset),
        "source": manifest["source"],
        "schema_version": manifest["schema_version"],
        "handdata_version": manifest["handdata_version"],
        "rows": sum(s["rows"] for s in manifest["shards"]),
        "shards": len(manifest["shards"]),
        "bytes": sum(s["bytes"] for s in manifest["shards"]),
        "counts": manifest["counts"],
        "layers": sorted(manifest.get("layers", {})),
        "errors": len(manifest["errors"]),
    }
