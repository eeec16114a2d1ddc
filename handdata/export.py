"""`handdata export-images`: a dataset's images as files, the input a detector such as Hands23 reads.

Each image is written under a file-system-safe name made from its sample_id (no dots but the extension's:
Hands23 cuts a file name at its first dot to name its masks), with `image_list.txt` (one file name a line, for
the detector's --image_list_txt) and `sample_ids.tsv` (file name, sample_id) to map detections back to rows.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from handdata.errors import HanddataError
from handdata.media import probe
from handdata.shards import iter_batches, read_manifest

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")
EXTENSIONS = {"jpeg": ".jpg", "png": ".png"}


def safe_name(sample_id: str) -> str:
    """'ego4d/0a1b-.../0/120' -> 'ego4d__0a1b-...__0__120': '/' becomes '__', anything else unsafe '-'."""
    return "__".join(_UNSAFE.sub("-", part) for part in sample_id.split("/"))


@dataclass
class ExportSummary:
    directory: Path
    images: int
    bytes: int


def export_images(dataset: str | Path, directory: str | Path) -> ExportSummary:
    dataset, directory = Path(dataset), Path(directory)
    manifest = read_manifest(dataset)
    root = Path(manifest["source"].get("root", "."))
    directory.mkdir(parents=True, exist_ok=True)
    names, total = [], 0
    with open(directory / ".sample_ids.tsv.tmp", "w") as ids:
        for batch in iter_batches(dataset, columns=["sample_id", "image"], manifest=manifest):
            for sample_id, image in zip(batch.column("sample_id").to_pylist(), batch.column("image").to_pylist()):
                data = image["bytes"]
                if data is None:  # --images reference: from the source
                    try:
                        data = (root / image["path"]).read_bytes()
                    except OSError:
                        raise HanddataError(root / image["path"], sample_id, "referenced image is not readable") from None
                name = safe_name(sample_id) + EXTENSIONS[probe(data, sample_id).format]
                tmp = directory / f".{name}.tmp"
                tmp.write_bytes(data)
                os.replace(tmp, directory / name)
                names.append(name)
                total += len(data)
                ids.write(f"{name}\t{sample_id}\n")
    os.replace(directory / ".sample_ids.tsv.tmp", directory / "sample_ids.tsv")
    (directory / "image_list.txt").write_text("".join(f"{n}\n" for n in names))
    return ExportSummary(directory, len(names), total)
