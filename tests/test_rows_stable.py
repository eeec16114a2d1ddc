"""The rows each converter writes for its sample tree, as value digests recorded from an earlier version.

The digests in `tests/data/row_digests.json` were recorded before the converters were rewritten on
`frames.assemble` (issue 8), so a rewrite that changes any value of any row fails here. A change of reading that
is meant (a format fix) re-records the affected case with `python tests/test_rows_stable.py --record CASE` and
says why in its commit. The digest covers every column, in row order; `meta` is compared as the JSON value it
holds, and image bytes are checked against the source files instead of hashed (JPEG encoders differ across
OpenCV builds; the sample images are written by OpenCV).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

DIGESTS = Path(__file__).parent / "data" / "row_digests.json"


@dataclass(frozen=True)
class Case:
    source: str
    write: Callable[[Path], Any]
    options: dict
    images: str = "embed"
    on_error: str = "fail"
    root_in: str = ""  # the converter's ROOT below the written tree


def _arctic(**kw):
    from handdata.samples.arctic import write_arctic_sample

    return lambda root: write_arctic_sample(root, num_frames=24, **kw)


def _arctic_processed_only(root):
    sample = _arctic(protocols=("p2",), image_sets=("cropped",), processed=True)(root)
    (root / "splits" / "p2_val.npy").unlink()  # no split file: the processed sequences are read
    return sample


def _assemblyhands(root):
    from handdata.samples.assemblyhands import write_assemblyhands_sample

    return write_assemblyhands_sample(root)


def _visor(root):
    from handdata.samples.visor import write_visor_sample

    real = Path(__file__).resolve().parents[2] / "shared" / "real"
    corrections = json.loads((real / "visor" / "correct.json").read_text())
    return write_visor_sample(root, corrections=corrections)


def _visor_zip_only(root):
    from handdata.samples.visor import write_visor_sample

    return write_visor_sample(root, extracted=False)


def _ego4d(root):
    from handdata.samples.ego4d import write_ego4d_sample

    return write_ego4d_sample(root)


CASES = {
    "arctic_p2": Case("arctic", _arctic(protocols=("p2",), image_sets=("cropped",)), {"protocol": "p2"}),
    "arctic_p1": Case("arctic", _arctic(protocols=("p1",), image_sets=("cropped",)), {"protocol": "p1"}),
    "arctic_p2_full_reference": Case("arctic", _arctic(protocols=("p2",), image_sets=("full",)),
                                     {"protocol": "p2", "image_set": "full"}, images="reference"),
    "arctic_processed_val": Case("arctic", _arctic_processed_only,
                                 {"protocol": "p2", "split": "val", "processed": "{root}/processed"}),
    "assemblyhands": Case("assemblyhands", _assemblyhands, {}),
    "visor": Case("visor", _visor, {"correct": "{real}/visor/correct.json",
                                    "classes": "{real}/visor/EPIC_100_noun_classes_v2.csv"}),
    "visor_val_zip": Case("visor", lambda root: _visor_zip_only(root), {"split": "val"}),
    "ego4d": Case("ego4d", _ego4d, {"scenarios": ("Cooking", "Making coffee"), "every": 0.5},
                  on_error="skip"),  # the coffee video is shorter than its metadata: those frames are skipped
}


def _canonical(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return "NaN"
    if isinstance(value, list):
        return [_canonical(v) for v in value]
    if isinstance(value, dict):
        return {k: _canonical(v) for k, v in value.items()}
    return value


def table_digest(table: pa.Table) -> dict[str, str]:
    """sha256 per column of its values in row order (image: the paths only; meta: the parsed JSON)."""
    digests = {}
    for name in table.column_names:
        values = table.column(name).to_pylist()
        if name == "image":
            values = [v["path"] for v in values]
        elif name == "meta":
            values = [json.loads(v) for v in values]
        text = json.dumps(_canonical(values), sort_keys=True)
        digests[name] = hashlib.sha256(text.encode()).hexdigest()
    return digests


def convert_case(name: str, tmp: Path, real: Path) -> tuple[pa.Table, Path]:
    from handdata.run import convert
    from handdata.shards import shard_paths
    from handdata.converters import get

    case = CASES[name]
    root = tmp / "root"
    case.write(root)
    options = {k: (v.format(root=root, real=real) if isinstance(v, str) else v) for k, v in case.options.items()}
    converter = get(case.source)
    out = tmp / "out"
    convert(case.source, root, out, converter.Options(**options), workers=1, images=case.images,
            on_error=case.on_error)
    table = pa.concat_tables([pq.read_table(p) for p in shard_paths(out)])
    return table, root


@pytest.mark.parametrize("name", sorted(CASES))
def test_rows_are_unchanged(name, tmp_path, real_dir):
    recorded = json.loads(DIGESTS.read_text())[name]
    table, root = convert_case(name, tmp_path, real_dir)
    assert table.num_rows == recorded["rows"]
    digest = table_digest(table)
    changed = sorted(c for c in set(digest) | set(recorded["columns"]) if digest.get(c) != recorded["columns"].get(c))
    assert not changed, f"{name}: values changed in {changed}"
    if CASES[name].source != "ego4d":  # image bytes are the source's: a file, or a member of the video's zip
        for image in table.column("image").to_pylist()[:8]:
            if image["bytes"] is not None:
                assert image["bytes"] == _source_bytes(root, image["path"])


def _source_bytes(root: Path, rel: str) -> bytes:
    import zipfile

    path = root / rel
    if path.is_file():
        return path.read_bytes()
    with zipfile.ZipFile(path.parent.with_suffix(".zip")) as archive:
        return archive.read(path.name)


def _record(names: list[str]) -> None:
    import tempfile

    real = Path(__file__).resolve().parents[2] / "shared" / "real"
    recorded = json.loads(DIGESTS.read_text()) if DIGESTS.exists() else {}
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            table, _ = convert_case(name, Path(tmp), real)
            recorded[name] = {"rows": table.num_rows, "columns": table_digest(table)}
            print(f"{name}: {table.num_rows} rows")
    DIGESTS.parent.mkdir(exist_ok=True)
    DIGESTS.write_text(json.dumps(dict(sorted(recorded.items())), indent=1) + "\n")


if __name__ == "__main__":
    if sys.argv[1:2] != ["--record"]:
        sys.exit("usage: python tests/test_rows_stable.py --record [CASE ...]")
    _record(sys.argv[2:] or sorted(CASES))
