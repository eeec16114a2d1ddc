"""`handdata validate` finds what is wrong; `handdata info` summarizes."""

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from handdata.converters.arctic import Options
from handdata.converters import convert
from handdata.core.schema import frame_schema
from handdata.dataset.shards import writer_options
from handdata.io.atomic import file_digest
from handdata.quality.validate import validate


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
    assert cli("validate", dataset).exit_code == 1


def test_manifest_counts_and_duplicate_rows_are_caught(dataset):
    manifest = json.loads((dataset / "manifest.json").read_text())
    first = manifest["shards"][0]
    copy = dict(first, path=first["path"].replace(".parquet", "-copy.parquet"))
    shutil.copy(dataset / first["path"], dataset / copy["path"])
    manifest["shards"].append(copy)
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    problems = validate(dataset, workers=1).problems
    assert any("duplicate sample_id arctic/s01/box_grab_01/0/10" in p for p in problems)
    assert any("counts frames 12 != 18" in p for p in problems)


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


def _rewrite(dataset, change, schema=None):
    """Apply `change(table) -> table` to the first shard, then seal the manifest again (size, sha256), so that
    only the check aimed at the change can notice it."""
    manifest = json.loads((dataset / "manifest.json").read_text())
    entry = manifest["shards"][0]
    path = dataset / entry["path"]
    table = change(pq.read_table(path))
    schema = schema or table.schema
    with pq.ParquetWriter(path, schema, **writer_options(schema)) as writer:
        writer.write_table(table, row_group_size=table.num_rows)
    entry.update(bytes=path.stat().st_size, sha256=file_digest(path), row_groups=[table.num_rows])
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    return manifest


def _set(table, name, values):
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, type=table.schema.field(i).type))


def _only(dataset, fragment):
    problems = validate(dataset, workers=1).problems
    assert len(problems) == 1 and fragment in problems[0], problems
    return problems[0]


def test_schema_mismatch(dataset):
    _rewrite(dataset, lambda t: t.drop_columns(["right_contact"]))
    problems = validate(dataset, workers=1).problems  # the shard is not read further: its rows are not counted
    assert "schema differs from frame v4 in right_contact" in problems[0] and "counts frames" in problems[1]


def test_missing_huggingface_metadata(dataset):
    _rewrite(dataset, lambda t: t.replace_schema_metadata(None))
    _only(dataset, "no huggingface features metadata")


def test_row_count_and_row_groups_against_the_manifest(dataset):
    manifest = json.loads((dataset / "manifest.json").read_text())
    manifest["shards"][0]["row_groups"] = [1, 5]
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    _only(dataset, "row groups of [6] rows, manifest says [1, 5]")
    manifest["shards"][0]["rows"] = 7
    manifest["shards"][0]["row_groups"] = [6]
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    _only(dataset, "6 rows, manifest says 7")


def test_a_corrupt_scan_that_libjpeg_only_warns_about(dataset):
    def corrupt(table):
        images = table.column("image").to_pylist()
        data = bytearray(images[2]["bytes"])
        data[len(data) // 2 : len(data) // 2 + 64] = b"\x55" * 64
        images[2]["bytes"] = bytes(data)
        return _set(table, "image", images)

    _rewrite(dataset, corrupt)
    assert "corrupt JPEG data" in _only(dataset, "arctic/s01/box_grab_01/0/12")


def test_an_image_that_does_not_decode(dataset):
    def garbage(table):
        images = table.column("image").to_pylist()
        images[0]["bytes"] = images[0]["bytes"][:200] + b"\x00" * 500 + b"\xff\xd9"
        return _set(table, "image", images)

    _rewrite(dataset, garbage)
    _only(dataset, "row arctic/s01/box_grab_01/0/10")


def test_an_image_of_another_size_than_its_columns(dataset):
    _rewrite(dataset, lambda t: _set(t, "image_width", [840] * 5 + [640]))
    _only(dataset, "columns say 640x600")


def test_non_finite_joints_where_valid(dataset):
    def nan_joint(table):
        joints = np.array(table.column("left_joints_3d").to_pylist(), dtype=np.float32)
        valid = np.array(table.column("left_joints_valid").to_pylist())
        row = int(np.flatnonzero(valid.all(1))[0])
        joints[row, 3] = np.nan
        return _set(table, "left_joints_3d", joints.tolist())

    _rewrite(dataset, nan_joint)
    _only(dataset, "left joints not finite where valid")


def test_a_box_out_of_order(dataset):
    def flip(table):
        boxes = table.column("right_bbox").to_pylist()
        row = next(i for i, b in enumerate(boxes) if b is not None)
        x0, y0, x1, y1 = boxes[row]
        boxes[row] = [x1, y0, x0, y1]
        return _set(table, "right_bbox", boxes)

    _rewrite(dataset, flip)
    _only(dataset, "right_bbox is not x0 <= x1, y0 <= y1")


def test_meta_that_is_not_a_json_object(dataset):
    _rewrite(dataset, lambda t: _set(t, "meta", ["[1, 2]"] + t.column("meta").to_pylist()[1:]))
    _only(dataset, "meta is not a JSON object")


def test_a_null_in_a_required_column(dataset):
    _rewrite(dataset, lambda t: _set(t, "camera", [None] + t.column("camera").to_pylist()[1:]),
             schema=frame_schema().arrow)
    _only(dataset, "1 null value(s) in required column camera")


def test_counts_recomputed_from_the_rows(dataset):
    manifest = json.loads((dataset / "manifest.json").read_text())
    manifest["counts"]["left"]["valid"] += 1
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    _only(dataset, "left.valid")


def test_a_file_the_manifest_does_not_list(dataset):
    shutil.copy(next((dataset / "shards").iterdir()), dataset / "shards" / "stray.parquet")
    _only(dataset, "stray.parquet: not listed in the manifest")


def test_a_shard_of_another_size(dataset):
    path = next((dataset / "shards").iterdir())
    path.write_bytes(path.read_bytes() + b"\0")
    assert "bytes, manifest says" in validate(dataset, workers=1).problems[0]


@pytest.mark.parametrize("key", ["shards", "counts", "source"])
def test_a_manifest_missing_keys_is_exit_2(dataset, cli, key):
    manifest = json.loads((dataset / "manifest.json").read_text())
    del manifest[key]
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    for command in ("validate", "info"):
        result = cli(command, dataset)
        assert result.exit_code == 2 and f"{key}: missing" in result.stderr and "Traceback" not in result.output


def test_a_referenced_path_leaving_the_root_is_refused_everywhere(arctic_sample, tmp_path, cli):
    import handdata
    from handdata.io.errors import HanddataError

    out = tmp_path / "ref"
    convert("arctic", arctic_sample.root, out, workers=1, images="reference")

    def escape(table):
        images = table.column("image").to_pylist()
        images[0]["path"] = "../../../../etc/hostname"
        return _set(table, "image", images)

    _rewrite(out, escape)
    _only(out, "path '../../../../etc/hostname' leaves the dataset root")
    result = cli("export-images", out, tmp_path / "exported")
    assert result.exit_code == 2 and "leaves the dataset root" in result.stderr
    with pytest.raises(HanddataError, match="leaves the dataset root"):
        handdata.open(out)[0]
