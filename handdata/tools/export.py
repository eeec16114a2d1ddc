"""`handdata export-images`: a dataset's images as files, the input a detector such as Hands23 reads.

Each image is written under a file-system-safe name made from its sample_id (no dots but the extension's:
Hands23 cuts a file name at its first dot to name its masks), with `image_list.txt` (one file name a line, for
the detector's --image_list_txt) and `sample_ids.tsv` (file name, sample_id) to map detections back to rows.
Names are unique: two ids that read the same once made safe (`visor/P01_01/0/140` and `visor__P01_01__0__140`)
get the second a short hash of its id (handdata.core.file_names.export_names: the label stages join detections
back by it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from handdata.core.file_names import export_names, safe_name  # noqa: F401 (their home: core)
from handdata.io.atomic import make_folder, output_folder, write_atomic
from handdata.io.errors import HanddataError
from handdata.io.media import probe
from handdata.io.paths import read_regular, read_under
from handdata.dataset.shards import iter_batches
from handdata.dataset.manifest import MANIFEST, read_manifest
from handdata.dataset.store import location, open_store

EXTENSIONS = {"jpeg": ".jpg", "png": ".png"}


def _earlier_export(directory: Path) -> set[str] | None:
    """The files an earlier export wrote in `directory` (its sample_ids.tsv lists them), or None."""
    try:
        listing = read_regular(directory / "sample_ids.tsv", directory).decode("utf-8")
    except (OSError, HanddataError, UnicodeDecodeError):
        return None
    return {line.split("\t", 1)[0] for line in listing.splitlines() if line} | {"sample_ids.tsv", "image_list.txt"}


def _clear_previous_export(directory: Path) -> None:
    """The output-folder rule (handdata.io.atomic.output_folder): a folder is new (empty), or an earlier export
    (which is replaced: its listed files removed), or refused; old and new images are never mixed."""
    output_folder(directory, _earlier_export, "an earlier export")
    for path in sorted(directory.iterdir()):
        if path.is_file() or path.is_symlink():
            path.unlink()


@dataclass
class ExportSummary:
    directory: Path
    images: int
    bytes: int


def export_images(dataset: str | Path, directory: str | Path) -> ExportSummary:
    dataset, directory = location(dataset), Path(directory)
    store = open_store(dataset)
    manifest = read_manifest(store)
    root = Path(manifest.source.root or ".")
    _clear_previous_export(make_folder(directory))
    ids = [i for b in iter_batches(store, columns=["sample_id"], manifest=manifest)
           for i in b.column("sample_id").to_pylist()]
    names = export_names(ids)
    listed, total = [], 0
    pairs = []
    try:
        for batch in iter_batches(store, columns=["sample_id", "image"], manifest=manifest):
            for sample_id, image in zip(batch.column("sample_id").to_pylist(), batch.column("image").to_pylist()):
                data = image["bytes"]
                if data is None:  # --images reference: from the source, a path that must stay under it
                    data = read_under(root, image["path"], f"{store.display}/{MANIFEST}", sample_id)
                name = names[sample_id] + EXTENSIONS[probe(data, sample_id).format]
                write_atomic(directory / name, data)
                listed.append(name)
                total += len(data)
                pairs.append(f"{name}\t{sample_id}\n")
        write_atomic(directory / "sample_ids.tsv", "".join(pairs))
        write_atomic(directory / "image_list.txt", "".join(f"{n}\n" for n in listed))
    except OSError as exc:
        raise HanddataError(exc.filename or directory, None, f"cannot write ({exc.strerror})") from None
    return ExportSummary(directory, len(listed), total)
