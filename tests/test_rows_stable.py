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
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cases import CASES, convert_case

DIGESTS = Path(__file__).parent / "data" / "row_digests.json"


def read_with_pyarrow(out: Path) -> pa.Table:
    """The dataset read with plain pyarrow, independently of handdata's reader."""
    manifest = json.loads((out / "manifest.json").read_text())
    return pa.concat_tables([pq.read_table(out / s["path"]) for s in manifest["shards"]])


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


@pytest.mark.parametrize("name", sorted(CASES))
def test_rows_are_unchanged(name, case_output):
    recorded = json.loads(DIGESTS.read_text())[name]
    out, root = case_output(name)
    table = read_with_pyarrow(out)
    assert table.num_rows == recorded["rows"]
    nulls = {f.name: table.column(f.name).null_count for f in table.schema if pa.types.is_fixed_size_list(f.type)}
    assert not any(nulls.values()), f"nulls in fixed-size lists (pyarrow <= 25 cannot read them): {nulls}"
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
    if ".tar#" in rel:  # HOT3D: a member of the clip's tar
        import tarfile

        tar, member = rel.split("#", 1)
        with tarfile.open(root / tar) as archive:
            return archive.extractfile(member).read()
    with zipfile.ZipFile(path.parent.with_suffix(".zip")) as archive:
        return archive.read(path.name)


def _record(names: list[str]) -> None:
    import tempfile

    from cases import REAL as real

    recorded = json.loads(DIGESTS.read_text()) if DIGESTS.exists() else {}
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            out, _ = convert_case(name, Path(tmp), real)
            table = read_with_pyarrow(out)
            recorded[name] = {"rows": table.num_rows, "columns": table_digest(table)}
            print(f"{name}: {table.num_rows} rows")
    DIGESTS.parent.mkdir(exist_ok=True)
    DIGESTS.write_text(json.dumps(dict(sorted(recorded.items())), indent=1) + "\n")


if __name__ == "__main__":
    if sys.argv[1:2] != ["--record"]:
        sys.exit("usage: python tests/test_rows_stable.py --record [CASE ...]")
    _record(sys.argv[2:] or sorted(CASES))
