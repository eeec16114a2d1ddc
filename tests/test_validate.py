"""`handdata validate` finds what is wrong; `handdata info` summarizes."""

import json
import shutil

import pytest

from handdata.converters.arctic import Options
from handdata.run import convert
from handdata.validate import validate


@pytest.fixture
def dataset(arctic_sample, tmp_path):
    out = tmp_path / "ds"
    convert("arctic", arctic_sample.root, out, Options(), workers=1)
    return out


def test_a_good_dataset_passes(dataset, cli):
    report = validate(dataset, workers=2)
    assert report.ok and (report.rows, report.images, report.shards) == (12, 12, 2)
    result = cli("validate", dataset)
    assert result.exit_code == 0 and "12 rows, 12 images decoded, 2 shards: ok" in result.stdout


def test_a_changed_shard_is_caught(dataset, cli):
    path = sorted((dataset / "shards").iterdir())[0]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    report = validate(dataset, workers=1)
    assert any("sha256 differs" in p for p in report.problems)
    assert cli("validate", dataset).exit_code == 2


def test_manifest_counts_and_duplicate_rows_are_caught(dataset):
    manifest = json.loads((dataset / "manifest.json").read_text())
    first = manifest["shards"][0]
    copy = dict(first, path=first["path"].replace(".parquet", "-copy.parquet"))
    shutil.copy(dataset / first["path"], dataset / copy["path"])
    manifest["shards"].append(copy)
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    problems = validate(dataset, workers=1).problems
    assert any("duplicate sample_id arctic/s01/box_grab_01/0/10" in p for p in problems)
    assert any("counts.frames is 12, the shards hold 18 rows" in p for p in problems)


def test_a_broken_referenced_image_is_caught(arctic_copy, tmp_path):
    out = tmp_path / "ref"
    convert("arctic", arctic_copy, out, workers=1, images="reference")
    path = arctic_copy / "cropped_images/s01/box_grab_01/0/00014.jpg"
    path.write_bytes(path.read_bytes()[:2000])
    problems = validate(out, workers=1).problems
    assert len(problems) == 1 and "truncated JPEG" in problems[0] and "arctic/s01/box_grab_01/0/14" in problems[0]


def test_missing_shard_and_not_a_dataset(dataset, tmp_path, cli):
    sorted((dataset / "shards").iterdir())[1].unlink()
    assert any("missing shard file" in p for p in validate(dataset, workers=1).problems)
    result = cli("validate", tmp_path)
    assert result.exit_code == 2 and "no manifest: not a handdata dataset" in result.stderr


def test_info(dataset, cli):
    result = cli("info", dataset)
    assert result.exit_code == 0
    assert "arctic (protocol=p2, split=train, image_set=cropped)" in result.stdout
    assert "12 frames in 2 shards" in result.stdout
    summary = json.loads(cli("info", dataset, "--json").stdout)
    assert summary["rows"] == 12 and summary["counts"]["right"]["valid"] == summary["counts"]["right"]["with_3d"]
