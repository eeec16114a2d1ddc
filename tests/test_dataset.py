"""`handdata.open` and `handdata.convert`: every sample dataset read through the API equals plain pyarrow."""

from __future__ import annotations

import json
import mmap
import pickle
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings, strategies as st

import handdata
from cases import CASES, convert_case
from handdata.io.errors import HanddataError
from handdata.dataset.pages import image_column_index, image_offsets
from handdata.core.schema import frame_schema
from test_rows_stable import read_with_pyarrow, table_digest


@pytest.fixture(scope="module", params=sorted(CASES))
def converted(request, case_output):
    out, root = case_output(request.param)
    return request.param, out, root


def _expected(value, typ: pa.DataType, required: bool = False):
    """A pyarrow row value in the form the API documents (numpy for fixed-size lists, dict for meta; None for an
    optional fixed-size list without a value: NaN or -1 throughout, as stored, schemas/frame.json)."""
    if value is None:
        return None
    if pa.types.is_fixed_size_list(typ):
        leaf = _leaf(typ)
        array = np.array(value, dtype=bool if pa.types.is_boolean(leaf) else np.int64 if pa.types.is_integer(leaf)
                         else np.float32)
        empty = np.isnan(array).all() if array.dtype.kind == "f" else (array == -1).all() if array.dtype.kind == "i" \
            else False
        return None if empty and not required else array
    return value


def _leaf(typ):
    while pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ):
        typ = typ.value_type
    return typ


def test_rows_equal_pyarrow(converted):
    name, out, _ = converted
    table = read_with_pyarrow(out)
    ds = handdata.open(out, decode=False)
    assert len(ds) == table.num_rows and ds.column_names == table.column_names
    for i, row in enumerate(table.to_pylist()):
        got = ds[i]
        assert list(got) == table.column_names
        for column in table.column_names:
            expected = _expected(row[column], table.schema.field(column).type, column in frame_schema().required)
            if isinstance(expected, np.ndarray):
                assert got[column].shape == expected.shape, column
                np.testing.assert_array_equal(got[column], expected, err_msg=f"{name} row {i} {column}")
            elif column in ("distortion", "camera_params") and expected is not None:
                np.testing.assert_array_equal(got[column], np.array(expected, np.float32))
            else:
                assert got[column] == expected, (name, i, column)  # meta too: its JSON text, as stored


def test_decoded_images_equal_opencv(converted):
    import cv2

    name, out, root = converted
    table = read_with_pyarrow(out)
    ds = handdata.open(out)
    for i in (0, table.num_rows - 1):
        image = table.column("image")[i].as_py()
        data = image["bytes"] if image["bytes"] is not None else (root / image["path"]).read_bytes()
        expected = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(ds[i]["image"], expected)
        assert ds[i]["image"].shape == (table.column("image_height")[i].as_py(), table.column("image_width")[i].as_py(), 3)


def test_views_and_scans(converted):
    name, out, _ = converted
    table = read_with_pyarrow(out)
    ds = handdata.open(out, decode=False)
    valid = np.array(table.column("right_valid").to_pylist())
    right = ds.filter(pc.field("right_valid"))
    assert len(right) == valid.sum()
    assert [r["sample_id"] for r in right] == [s for s, v in zip(table.column("sample_id").to_pylist(), valid) if v]
    narrowed = right.filter(pc.field("frame") > int(np.median(table.column("frame").to_numpy())))
    expected = [s for s, v, f in zip(table.column("sample_id").to_pylist(), valid, table.column("frame").to_pylist())
                if v and f > int(np.median(table.column("frame").to_numpy()))]
    assert narrowed.to_table(columns=["sample_id"]).column("sample_id").to_pylist() == expected
    mask = np.arange(len(ds)) % 2 == 0
    assert ds.filter(mask).to_table().column("sample_id").to_pylist() == table.column("sample_id").to_pylist()[::2]
    picked = ds.select_columns(["sample_id", "right_joints_2d"])
    assert list(picked[0]) == ["sample_id", "right_joints_2d"]
    assert sum(b.num_rows for b in ds.iter_batches()) == table.num_rows
    whole = ds.to_table()
    assert table_digest(whole) == table_digest(table)  # NaN-aware value digest of every column
    assert whole.column("image").to_pylist() == table.column("image").to_pylist()
    frame = ds.to_pandas(columns=["sample_id", "right_joints_2d", "right_joints_3d"])
    assert list(frame["sample_id"]) == table.column("sample_id").to_pylist()
    assert frame["right_joints_2d"].iloc[0].shape == (21, 2)
    assert ds[-1]["sample_id"] == table.column("sample_id")[-1].as_py()
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_image_places_agree_with_the_column(converted):
    """handdata.dataset.pages finds every image where pyarrow does (or says None for reference-mode shards)."""
    name, out, _ = converted
    manifest = json.loads((out / "manifest.json").read_text())
    for shard in manifest["shards"]:
        path = out / shard["path"]
        parquet = pq.ParquetFile(path)
        with open(path, "rb") as f:
            data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        for k in range(parquet.num_row_groups):
            places = image_offsets(memoryview(data), parquet.metadata.row_group(k), image_column_index(parquet.metadata))
            values = parquet.read_row_group(k, columns=["image"]).column("image").to_pylist()
            if CASES[name].images == "reference":
                assert places is None
                continue
            assert places is not None and len(places) == len(values)
            for (offset, length), value in zip(places, values):
                assert data[offset : offset + length] == value["bytes"]


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_image_places_never_trust_a_damaged_file(tmp_path_factory, data):
    """Mutated bytes in a shard: image_offsets answers None or places inside the file, never raises."""
    global _SHARD
    if "_SHARD" not in globals():
        out, _ = convert_case("visor_val_zip", tmp_path_factory.mktemp("pages"))  # (hypothesis: no fixture here)
        manifest = json.loads((out / "manifest.json").read_text())
        path = out / manifest["shards"][0]["path"]
        _SHARD = (path.read_bytes(), pq.ParquetFile(path).metadata)
    raw, metadata = _SHARD
    damaged = bytearray(raw)
    column = image_column_index(metadata)
    start = metadata.row_group(0).column(column).data_page_offset
    for _ in range(data.draw(st.integers(1, 8))):
        where = data.draw(st.integers(start, min(start + 4096, len(raw) - 1)))
        damaged[where] = data.draw(st.integers(0, 255))
    places = image_offsets(memoryview(bytes(damaged)), metadata.row_group(0), column)
    if places is not None:
        assert (places[:, 0] >= 0).all() and (places.sum(1) <= len(damaged)).all()


def test_a_dataset_pickles_for_dataloader_workers(converted):
    name, out, _ = converted
    ds = handdata.open(out, decode=False)
    first = ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    assert clone[0]["sample_id"] == first["sample_id"] and len(clone) == len(ds)


def test_an_other_schema_version_is_refused(tmp_path, case_output):
    out = tmp_path / "copy"
    shutil.copytree(case_output("arctic_p2")[0], out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["schema_version"] = 99
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(HanddataError, match="written with schema version 99; this handdata reads version 4"):
        handdata.open(out)


def test_load_dataset_on_the_folder(tmp_path, case_output):
    datasets = pytest.importorskip("datasets")
    out, _ = case_output("arctic_p2")
    loaded = datasets.load_dataset(str(out), cache_dir=str(tmp_path / "cache"))
    assert list(loaded) == ["train"]
    table = read_with_pyarrow(out)
    train = loaded["train"]
    assert train["sample_id"] == table.column("sample_id").to_pylist()
    assert train[0]["image"].size == (840, 600)  # decoded by datasets' Image feature
    card = (out / "README.md").read_text()
    assert "ARCTIC is distributed under its own licence" in card and "| `right_joints_3d` |" in card


def test_convert_api_checks_its_keywords(arctic_sample, tmp_path):
    with pytest.raises(HanddataError, match="unknown option protokol; this source takes: protocol, split"):
        handdata.convert("arctic", arctic_sample.root, tmp_path / "a", protokol="p1")
    with pytest.raises(HanddataError, match="--protocol: 'p3' is not one of p1, p2"):
        handdata.convert("arctic", arctic_sample.root, tmp_path / "a", protocol="p3")
    with pytest.raises(HanddataError, match="unknown source 'arktik'; known sources: arctic, assemblyhands"):
        handdata.convert("arktik", arctic_sample.root, tmp_path / "a")
    summary = handdata.convert("arctic", arctic_sample.root, tmp_path / "b", protocol="p1", workers=1, on_error="skip")
    assert summary.counts["frames"] == 96 and not (tmp_path / "a").exists()


def test_options_coerce_and_check_each_type():
    from handdata.converters import ego4d

    options = ego4d.Options(scenarios="Cooking", every="0.5", frames="x.csv")
    assert options.scenarios == ("Cooking",) and options.every == 0.5 and str(options.frames) == "x.csv"
    for bad, message in ((dict(every=0), "--every: must be at least 0.001"),
                         (dict(max_per_video=2.5), "--max-per-video: expected a whole number"),
                         (dict(kitchen="yes"), "--kitchen: expected true or false"),
                         (dict(scenarios=[1]), "--scenarios: expected names"),
                         (dict(every="fast"), "--every: expected a number")):
        with pytest.raises(HanddataError, match=message):
            ego4d.Options(**bad)


def test_limit_then_the_whole_run_resumes(arctic_sample, tmp_path):
    out = tmp_path / "out"
    first = handdata.convert("arctic", arctic_sample.root, out, protocol="p1", limit=1, workers=1)
    assert first.counts["frames"] == 48
    whole = handdata.convert("arctic", arctic_sample.root, out, protocol="p1", workers=1)
    assert (whole.converted, whole.resumed) == (1, 1) and whole.counts["frames"] == 96


def test_a_copied_dataset_opens_where_it_is(tmp_path, case_output):
    out, _ = case_output("visor")
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    assert handdata.open(moved, decode=False)[0]["sample_id"] == handdata.open(out, decode=False)[0]["sample_id"]


# ------------------------------------------------------------------- indexing, formats, transforms, views


@pytest.fixture(scope="module")
def arctic_two_shards(arctic_sample, tmp_path_factory):
    from handdata.converters import arctic

    out = tmp_path_factory.mktemp("api") / "arctic"
    handdata.convert("arctic", arctic_sample.root, out, protocol="p1", workers=1, row_group_bytes=1)
    assert len(handdata.open(out).shards) >= 2
    del arctic
    return out


def test_slices_lists_and_columns_as_hf_datasets_index(arctic_two_shards):
    table = read_with_pyarrow(arctic_two_shards)
    ds = handdata.open(arctic_two_shards, decode=False)
    ids = table.column("sample_id").to_pylist()
    batch = ds[1:4]
    assert batch["sample_id"] == ids[1:4] and len(batch["right_joints_2d"]) == 3
    np.testing.assert_array_equal(batch["right_joints_2d"][2], np.array(table.column("right_joints_2d")[3].as_py(),
                                                                         np.float32))
    assert ds[[5, 0, 2]]["sample_id"] == [ids[5], ids[0], ids[2]]
    assert ds[np.array([3])]["frame"] == [table.column("frame")[3].as_py()]
    assert ds["sample_id"] == ids
    joints = ds["right_joints_3d"]
    expected = np.array([v if v is not None else np.full((21, 3), np.nan) for v in
                         table.column("right_joints_3d").to_pylist()], np.float32)
    assert joints.shape == (len(ids), 21, 3)
    np.testing.assert_array_equal(joints, expected)
    numpy = ds.with_format("numpy")[0:3]
    assert numpy["right_joints_2d"].shape == (3, 21, 2) and numpy["frame"].dtype.kind == "i"
    with pytest.raises(TypeError, match="ds.filter"):
        ds[np.ones(len(ds), bool)]
    with pytest.raises(HanddataError, match="no column 'nope'"):
        ds["nope"]


def test_the_torch_format_collates_with_default_collate(arctic_two_shards):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    plain = handdata.open(arctic_two_shards).select_columns(["sample_id", "image", "right_joints_3d", "left_joints_3d",
                                                      "right_valid", "right_joints_valid", "meta", "frame"])
    ds = plain.with_format("torch")
    batch = next(iter(DataLoader(ds, batch_size=4, shuffle=False)))  # torch's default_collate
    assert batch["image"].dtype == torch.uint8 and batch["image"].shape[:2] == (4, 3)  # CHW, as HF's torch formatter
    assert batch["right_joints_3d"].shape == (4, 21, 3) and batch["right_joints_valid"].dtype == torch.bool
    assert batch["sample_id"] == [plain[i]["sample_id"] for i in range(4)]
    for i in range(4):
        row = plain[i]
        assert batch["meta"][i] == row["meta"] and isinstance(json.loads(row["meta"]), dict)  # JSON text everywhere
        for side in ("right", "left"):
            got = batch[f"{side}_joints_3d"][i].numpy()
            if row[f"{side}_joints_3d"] is None:
                assert np.isnan(got).all()  # a missing value is NaN in this format
            else:
                np.testing.assert_array_equal(got, row[f"{side}_joints_3d"])


def test_a_transform_sees_every_row_it_reads(arctic_two_shards):
    ds = handdata.open(arctic_two_shards, decode=False).select_columns(["sample_id", "frame"])
    doubled = ds.with_transform(lambda row: {**row, "frame": row["frame"] * 2})
    assert [r["frame"] for r in doubled] == [2 * f for f in ds["frame"]]
    assert doubled[0:2]["frame"] == [2 * f for f in ds["frame"][:2]]
    assert doubled.with_transform(None)[0]["frame"] == ds[0]["frame"]


def test_validate_and_info_of_a_view_cover_the_view(arctic_two_shards, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(arctic_two_shards, out)
    data = handdata.open(out, decode=False)
    first, last = data.shards[0], data.shards[-1]
    view = data.filter(np.arange(len(data)) < first["rows"])  # the first shard's rows only
    with open(out / last["path"], "r+b") as f:  # the last shard damaged: outside the view
        f.seek(100)
        f.write(b"\0" * 8)
    report = view.validate(workers=1)
    assert report.ok and report.rows == first["rows"] and report.shards == 1
    whole = data.validate(workers=1)
    assert not whole.ok and any("sha256" in p for p in whole.problems)
    info = view.info()
    assert info["view"]["rows"] == first["rows"] and info["rows"] == len(data)


def test_raw_row_is_the_row_as_stored_and_get_its_deprecated_name(case_output):
    """ds[i] is the row in the view's form through its transform; raw_row(i) the row as stored (python form,
    mano21), whatever the view's transform; get(i), its former name, still answers, with a DeprecationWarning."""
    out, _ = case_output("arctic_p2")
    ds = handdata.open(out, decode=False).with_transform(lambda row: {"sample_id": row["sample_id"] + "!"})
    raw = ds.raw_row(1)
    assert ds[1] == {"sample_id": raw["sample_id"] + "!"}
    assert raw["sample_id"] == read_with_pyarrow(out).column("sample_id")[1].as_py()
    with pytest.warns(DeprecationWarning, match="raw_row"):
        old = ds.get(1)
    assert old["sample_id"] == raw["sample_id"] and np.array_equal(old["right_joints_3d"], raw["right_joints_3d"],
                                                                    equal_nan=True)
