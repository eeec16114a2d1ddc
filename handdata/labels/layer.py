"""Writing a label layer: files aligned row for row and row group for row group with the frame shards.

A stage (hands23.py, wildhands.py) gives a function from the frame columns it reads (never the image bytes) to
its label columns, one frame row group at a time. `write_layer` writes OUT/labels/<name>/<shard file name> with
the same row groups, under the dataset's lock, into a fresh folder that then takes the old layer's place in one
step (renameat2 RENAME_EXCHANGE on Linux), and records the layer in the manifest: its stage, options, the
checksums of its input files, its shard files' checksums, and its counts. Re-running a stage replaces its layer.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import pyarrow as pa
import pyarrow.parquet as pq

from handdata.card import write_card
from handdata.errors import EnvironmentFailure, HanddataError
from handdata.outdir import OutputLock
from handdata.schema import load
from handdata.shards import LABELS_DIR, MANIFEST, read_manifest, sha256_file, write_json_atomic, writer_options

LAYER_NAME = re.compile(r"[a-z][a-z0-9_]{0,39}")
# The frame columns a stage may read (image.path is the image's name; its bytes are never read).
FRAME_COLUMNS = ("sample_id", "dataset", "sequence", "camera", "frame", "image.path", "image_width", "image_height",
                 "right_valid", "right_bbox", "right_mask", "left_valid", "left_bbox", "left_mask")

RowGroupLabels = Callable[[pa.Table], Mapping[str, object]]


@dataclass
class LayerSummary:
    dataset: Path
    name: str
    entry: dict  # the manifest's layers[name]

    @property
    def counts(self) -> dict:
        return self.entry["counts"]


def input_record(path: Path) -> dict:
    """How the manifest remembers an input file: path, size and sha256."""
    path = Path(path)
    with open(path, "rb") as f:
        digest = hashlib.file_digest(f, "sha256").hexdigest()
    return {"path": str(path.resolve()), "bytes": path.stat().st_size, "sha256": digest}


def read_frame_columns(dataset: Path, manifest: dict):
    """Yield (shard index, row group index, table of FRAME_COLUMNS) over the whole dataset, in order."""
    for s, shard in enumerate(manifest["shards"]):
        parquet = pq.ParquetFile(dataset / shard["path"], pre_buffer=False)
        for k in range(parquet.num_row_groups):
            table = parquet.read_row_group(k, columns=list(FRAME_COLUMNS))
            i = table.column_names.index("image")
            paths = table.column("image").combine_chunks().field("path")  # the struct's one field read
            yield s, k, table.set_column(i, "image_path", paths)


def write_layer(dataset: str | Path, name: str, labels: RowGroupLabels, entry: dict) -> LayerSummary:
    """Write layer `name` of `dataset` with `labels` (frame row group -> label columns); `entry` is what the
    manifest records besides the files (stage, options, inputs, counts), filled in while `labels` runs."""
    dataset = Path(dataset)
    if not LAYER_NAME.fullmatch(name):
        raise HanddataError(None, None, f"--name {name!r}: a layer name is lowercase letters, digits and _")
    schema = load("labels")
    with OutputLock(dataset):
        manifest = read_manifest(dataset)
        folder = dataset / LABELS_DIR / name
        fresh = dataset / LABELS_DIR / f".{name}.new"
        try:
            shutil.rmtree(fresh, ignore_errors=True)
            fresh.mkdir(parents=True)
            shards = _write_files(dataset, manifest, fresh, labels, schema)
            _take_place(fresh, folder)
        except OSError as exc:
            shutil.rmtree(fresh, ignore_errors=True)
            raise EnvironmentFailure.from_os_error(exc, dataset) from None
        except BaseException:
            shutil.rmtree(fresh, ignore_errors=True)
            raise
        shutil.rmtree(fresh, ignore_errors=True)  # the old layer, after the exchange
        entry = {"schema": schema.name, "schema_version": schema.version, **entry,
                 "shards": [dict(s, path=f"{LABELS_DIR}/{name}/{s['path']}") for s in shards]}
        manifest.setdefault("layers", {})[name] = entry
        manifest["layers"] = dict(sorted(manifest["layers"].items()))
        write_card(dataset, manifest, _converter(manifest))
        write_json_atomic(dataset / MANIFEST, manifest)
    return LayerSummary(dataset, name, entry)


def _write_files(dataset: Path, manifest: dict, folder: Path, labels: RowGroupLabels, schema) -> list[dict]:
    options = writer_options(schema.arrow, image_columns=())
    out: list[dict] = []
    writer, current, groups, path = None, None, [], None
    for s, k, table in read_frame_columns(dataset, manifest):
        if s != current:
            if writer is not None:
                writer.close()
                out.append(_shard_record(path, groups))
            current, groups = s, []
            path = folder / Path(manifest["shards"][s]["path"]).name
            writer = pq.ParquetWriter(path, schema.arrow, **options)
        columns = dict(labels(table))
        columns["sample_id"] = table.column("sample_id")
        batch = schema.batch(columns, table.num_rows)
        schema.check(batch, f"label layer row group {k} of {manifest['shards'][s]['path']}")
        writer.write_table(pa.Table.from_batches([batch]), row_group_size=max(table.num_rows, 1))
        groups.append(table.num_rows)
    if writer is not None:
        writer.close()
        out.append(_shard_record(path, groups))
    return out


def _shard_record(path: Path, groups: list[int]) -> dict:
    return {"path": path.name, "rows": sum(groups), "bytes": path.stat().st_size, "sha256": sha256_file(path),
            "row_groups": groups}


def _take_place(fresh: Path, folder: Path) -> None:
    """Put `fresh` where `folder` is, in one step when the system allows (the old one ends up at `fresh`)."""
    if not folder.exists():
        os.rename(fresh, folder)
        return
    if _exchange(fresh, folder):
        return
    old = folder.with_name(f".{folder.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    os.rename(folder, old)
    os.rename(fresh, folder)
    os.rename(old, fresh)


def _exchange(a: Path, b: Path) -> bool:
    """renameat2(RENAME_EXCHANGE): swap two paths atomically (Linux 3.15+, glibc 2.28+); False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def _converter(manifest: dict):
    from handdata.converters import CONVERTERS

    return CONVERTERS.get(manifest.get("source", {}).get("dataset"))
