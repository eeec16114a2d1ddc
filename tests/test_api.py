"""handdata.open with Hugging Face `datasets`' names and meanings, the numpy and torch forms, typed metadata and
temporal windows, on every demo dataset (label layers included), each against an independent reading: pyarrow
on the shard files, json on the manifest, `datasets` itself (its results recorded from a run of
huggingface/datasets 5.2.0 @b7cb10b, `/work/oot/api/hf/run_hf.py`, and a live run in the slow test)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

import handdata
from window_rows import window_rows

DEMOS = ("arctic_p2", "assemblyhands", "visor", "ego4d", "h2o", "egoexo4d", "hot3d", "hint", "epichands")

# huggingface/datasets@b7cb10b src/datasets/arrow_dataset.py: shuffle (4836-4970: np.random.default_rng(seed)
# .permutation) and train_test_split (4971-5240: ceil(test_size * n) test rows first in the permutation), run on
# Dataset.from_dict({"i": range(n)}) with datasets 5.2.0
HF_SHUFFLE_42_11 = [6, 7, 0, 10, 3, 5, 2, 4, 9, 1, 8]
HF_SPLIT_SEED3_11 = {"train": [2, 1, 4, 6, 10, 5, 3, 8], "test": [9, 7, 0]}
HF_SPLIT_NO_SHUFFLE_11 = {"train": [0, 1, 2, 3, 4, 5, 6, 7], "test": [8, 9, 10]}
# the same run on the demo's visor shards (Dataset.from_parquet of shards/*.parquet in order)
HF_VISOR_SELECT_5_0_2 = ["visor/P01_01/0/530", "visor/P01_01/0/140", "visor/P01_01/0/305"]
HF_VISOR_RIGHT_VALID = ["visor/P01_01/0/140", "visor/P01_01/0/212", "visor/P01_01/0/305", "visor/P01_01/0/388",
                        "visor/P01_01/0/451", "visor/P01_01/0/530", "visor/P02_03/0/140", "visor/P02_03/0/212",
                        "visor/P03_101/0/140", "visor/P03_101/0/212"]
HF_VISOR_FRAME_OVER_200 = ["visor/P01_01/0/212", "visor/P01_01/0/305", "visor/P01_01/0/388", "visor/P01_01/0/451",
                           "visor/P01_01/0/530", "visor/P01_01/0/602", "visor/P02_03/0/212", "visor/P03_101/0/212"]


def _opened(demo_dir: Path, name: str, **kwargs):
    layers = list(json.loads((demo_dir / name / "manifest.json").read_text()).get("layers") or {})
    return handdata.open(demo_dir / name, layers=layers, **kwargs)


def _table(demo_dir: Path, name: str):
    """The frame rows as pyarrow reads the shard files, in the manifest's order."""
    manifest = json.loads((demo_dir / name / "manifest.json").read_text())
    import pyarrow as pa

    return pa.concat_tables([pq.read_table(demo_dir / name / s["path"]) for s in manifest["shards"]])


@pytest.mark.parametrize("name", DEMOS)
def test_numpy_and_torch_rows_collate_hold_no_none_and_arrays_are_writable(demo_dir, name):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    ds = _opened(demo_dir, name, decode=False)
    n = len(ds)
    for form in ("numpy", "torch"):
        view = ds.with_format(form)
        batch = next(iter(DataLoader(view, batch_size=n)))  # every column of every row, in one default_collate
        assert set(batch) == set(ds.column_names) and len(batch["sample_id"]) == n
        for i in range(n):
            row = view[i]
            assert not [k for k, v in row.items() if v is None], (name, form, i)
            assert not [k for k, v in row.items() if isinstance(v, np.ndarray) and not v.flags.writeable]
    row = ds.with_format("numpy")[0]
    before = row["right_joints_2d"].copy()
    row["right_joints_2d"][:, 0] *= -1  # the user's copy: the dataset's rows are not changed
    np.testing.assert_array_equal(ds.with_format("numpy")[0]["right_joints_2d"], before)
    assert isinstance(batch["right_joints_3d"], torch.Tensor) and batch["right_joints_3d"].shape == (n, 21, 3)


def test_missing_values_follow_the_one_rule(demo_dir):
    """The numpy form's value of each null (schemas/frame.json "missing"), read against pyarrow's nulls."""
    ds = _opened(demo_dir, "visor").with_format("numpy")
    table = _table(demo_dir, "visor")
    layer = pq.read_table(demo_dir / "visor/labels/hands23" / Path(ds.shards[0]["path"]).name)
    for i in range(table.num_rows):
        row, stored = ds[i], table.slice(i, 1).to_pylist()[0]
        if stored["intrinsics"] is None:
            assert np.isnan(row["intrinsics"]).all() and row["intrinsics"].shape == (4,)
        if stored["right_mask"] is None:
            assert row["right_mask"]["counts"] == "" and row["right_mask"]["size"].tolist() == [0, 0]
        if stored["right_contact"] is None:
            assert row["right_contact"] == ""
        assert row["distortion_model"] == (stored["distortion_model"] or "")
        assert row["distortion"].shape == (14,) and row["camera_params"].shape == (16,)
        assert isinstance(row["meta"], str) and json.loads(row["meta"]) == json.loads(stored["meta"])
    first = layer.slice(0, 1).to_pylist()[0]
    row = ds[0]
    assert row["right_audit_flags"] == json.dumps(first["right_audit_flags"] or [])
    assert row["right_grasp"] == (-1 if first["right_grasp"] is None else first["right_grasp"])
    assert list(ds["meta"]) == table.column("meta").to_pylist()  # one type: the column and the rows


def test_camera_params_in_one_shape_and_torch_images_chw(demo_dir):
    torch = pytest.importorskip("torch")
    ds = handdata.open(demo_dir / "hot3d")
    table = _table(demo_dir, "hot3d")
    params = table.column("camera_params").to_pylist()
    rows = {len(p): i for i, p in enumerate(params)}
    assert set(rows) == {15, 16}  # Aria's single focal length, Quest 3's two
    numpy = ds.with_format("numpy")
    for length, i in rows.items():
        expected = params[i] if length == 16 else [params[i][0]] + params[i]  # f given as fx and fy
        np.testing.assert_array_equal(numpy[i]["camera_params"], np.array(expected, np.float32))
    image = ds.with_format("torch")[rows[15]]["image"]
    data = table.column("image")[rows[15]].as_py()["bytes"]
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert image.dtype == torch.uint8 and image.is_contiguous()
    np.testing.assert_array_equal(image.numpy(), rgb.transpose(2, 0, 1))


def test_select_shuffle_and_filter_give_the_rows_datasets_gives(demo_dir):
    ds = handdata.open(demo_dir / "visor", decode=False)
    ids = _table(demo_dir, "visor").column("sample_id").to_pylist()
    assert ds.num_rows == len(ds) == 11
    assert ds.select([5, 0, 2])["sample_id"] == HF_VISOR_SELECT_5_0_2
    assert ds.select(range(3, 5))["sample_id"] == ids[3:5]
    shuffled = ds.shuffle(seed=42)
    assert shuffled["sample_id"] == [ids[k] for k in HF_SHUFFLE_42_11]
    assert shuffled.to_table(["sample_id"]).column(0).to_pylist() == [ids[k] for k in HF_SHUFFLE_42_11]
    assert [r["sample_id"] for r in shuffled] == [ids[k] for k in HF_SHUFFLE_42_11]
    assert ds.filter(lambda r: r["right_valid"])["sample_id"] == HF_VISOR_RIGHT_VALID
    assert ds.filter(lambda b: [f > 200 for f in b["frame"]], batched=True, batch_size=4)["sample_id"] == \
        HF_VISOR_FRAME_OVER_200
    assert ds.filter(lambda frame: frame > 200, input_columns="frame")["sample_id"] == HF_VISOR_FRAME_OVER_200
    assert ds.filter(lambda r, i: i % 2 == 0, with_indices=True)["sample_id"] == ids[::2]
    assert ds.filter([True, False] * 5 + [True])["sample_id"] == ids[::2]
    assert ds.filter(pc.field("frame") > 200)["sample_id"] == HF_VISOR_FRAME_OVER_200
    # a filter of a shuffled view keeps its order (as datasets' does)
    assert shuffled.filter(lambda r: r["frame"] > 200)["sample_id"] == [ids[k] for k in HF_SHUFFLE_42_11
                                                                        if ids[k] in HF_VISOR_FRAME_OVER_200]
    decoded = handdata.open(demo_dir / "visor")
    means = decoded.filter(lambda r: r["image"].mean() > 0)  # the image is decoded when the function reads it
    assert len(means) == 11
    with pytest.raises(TypeError, match="select_columns"):
        ds.select(["sample_id"])


def test_train_test_split_as_datasets_and_by_sequence(demo_dir):
    ds = handdata.open(demo_dir / "visor", decode=False)
    ids = ds["sample_id"]
    rows = ds.train_test_split(test_size=0.25, seed=3, by=None)
    assert {k: v["sample_id"] for k, v in rows.items()} == {k: [ids[i] for i in v] for k, v in HF_SPLIT_SEED3_11.items()}
    plain = ds.train_test_split(test_size=0.25, shuffle=False, by=None)
    assert {k: v["sample_id"] for k, v in plain.items()} == {k: [ids[i] for i in v] for k, v in HF_SPLIT_NO_SHUFFLE_11.items()}
    table = _table(demo_dir, "hot3d")
    hot3d = handdata.open(demo_dir / "hot3d", decode=False)
    split = hot3d.train_test_split(test_size=0.25, seed=0)
    sequences = table.column("sequence").to_pylist()
    train, test = (set(split[k]["sequence"]) for k in ("train", "test"))
    assert not train & test and train | test == set(sequences)
    assert len(test) == math.ceil(0.25 * len(set(sequences)))
    assert len(split["train"]) + len(split["test"]) == len(sequences)
    assert split["test"]["sample_id"] == [s for s, q in zip(table.column("sample_id").to_pylist(), sequences)
                                          if q in test]  # each side in the folder's order


def test_columns_features_and_a_missing_column(demo_dir):
    ds = _opened(demo_dir, "visor", decode=False)
    assert ds.select_columns(["frame", "sample_id"]).column_names == ["frame", "sample_id"]
    assert ds.remove_columns(["image"]).column_names[:3] == ["sample_id", "dataset", "split"]
    assert "image" not in ds.remove_columns("image")[0]
    features = ds.features
    # datasets' own features of these shards: List(List(Value('float32'), length=3), length=21), List(bool, 21)
    assert (features["right_joints_3d"].dtype, features["right_joints_3d"].shape) == ("float32", (21, 3))
    assert (features["right_joints_valid"].dtype, features["right_joints_valid"].shape) == ("bool", (21,))
    assert (features["right_joints_3d"].unit, features["right_joints_3d"].frame) == ("m", "camera")
    assert (features["right_joints_2d"].unit, features["right_joints_2d"].frame) == ("px", "image")
    assert features["right_det_bbox"].unit == "px" and features["frame"].shape == ()
    assert features["right_joints_3d"].names[0] == "wrist"
    assert ds.with_format("numpy", joint_order="openpose21").features["right_joints_3d"].names[1] == "thumb1"
    for bad in (lambda: ds["nope"], lambda: ds.select_columns(["sample_id", "right_joints"]),
                lambda: ds.filter(pc.field("rigth_valid")), lambda: ds.with_format("numpy", columns=["nope"])):
        with pytest.raises(KeyError) as caught:
            bad()
        assert isinstance(caught.value, handdata.HanddataError) and len(str(caught.value)) < 300
    assert "right_joints_2d" in str(pytest.raises(KeyError, ds.select_columns, ["right_joints"]).value)  # close names


def test_with_format_columns_and_joint_order(demo_dir):
    torch = pytest.importorskip("torch")
    ds = handdata.open(demo_dir / "h2o", decode=False)
    view = ds.with_format("torch", columns=["right_joints_2d", "frame"])
    assert set(view[0]) == {"right_joints_2d", "frame"}  # as datasets: only the formatted columns
    assert view[0]["frame"].dtype == torch.int64 and view[0]["right_joints_2d"].dtype == torch.float32
    everything = ds.with_format("torch", columns=["frame"], output_all_columns=True)[0]
    assert isinstance(everything["frame"], torch.Tensor) and isinstance(everything["right_joints_2d"], np.ndarray)
    ds.set_format("numpy", joint_order="openpose21")
    assert ds.format["type"] == "numpy" and ds.format["joint_order"] == "openpose21"
    # OpenPose's order by its own list (formats/joints.md): wrist, thumb CMC..tip, index MCP..tip, ...
    openpose = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
    plain = handdata.open(demo_dir / "h2o", decode=False)[0]
    np.testing.assert_array_equal(ds[0]["right_joints_3d"], plain["right_joints_3d"][openpose])
    np.testing.assert_array_equal(ds[0]["right_joints_valid"], plain["right_joints_valid"][openpose])
    np.testing.assert_array_equal(ds["right_joints_2d"][0], plain["right_joints_2d"][openpose])
    ds.reset_format()
    assert ds.format["type"] is None


def test_metadata_is_the_manifest_typed(demo_dir):
    written = json.loads((demo_dir / "visor" / "manifest.json").read_text())
    meta = handdata.open(demo_dir / "visor").metadata
    assert meta.source.dataset == written["source"]["dataset"] and meta.source.split == written["source"]["options"]["split"]
    assert meta.total_frames == sum(s["rows"] for s in written["shards"]) == written["counts"]["frames"]
    assert meta.counts.right.valid == written["counts"]["right"]["valid"]
    assert meta.counts.skipped == written["counts"]["skipped"]
    assert meta.splits == {written["source"]["options"]["split"]: written["counts"]["frames"]}
    assert list(meta.layers) == list(written["layers"]) and meta.layers["hands23"].stage == "hands23"
    assert meta.layers["hands23"].inputs[0]["sha256"] == written["layers"]["hands23"]["inputs"][0]["sha256"]
    assert meta.shards[0].sha256 == written["shards"][0]["sha256"] and meta.total_units == len(written["units"])
    assert meta.provenance.files == written["provenance"]["discovery"]["files"] and meta.provenance.recorded
    assert meta.total_bytes == sum(s["bytes"] for s in written["shards"]) and meta.card == written["card"]
    assert [s.path for s in meta.layers["hands23"].shards] == [s["path"] for s in written["layers"]["hands23"]["shards"]]
    unit = written["units"][0]
    assert meta.units[0].id == unit["id"] and [s.sha256 for s in meta.units[0].shards] == [s["sha256"] for s in unit["shards"]]
    assert meta.units[0].input_files == unit["inputs"].get("files", {})
    assert meta.summary()["source"] == written["source"] and meta.summary()["layers"] == written["layers"]
    assert meta["counts"] == written["counts"]  # and still the dict every reader indexes


def test_temporal_windows_stay_in_their_sequence_and_camera(demo_dir):
    table = _table(demo_dir, "hot3d")
    offsets = (-2, -1, 0)
    expected = window_rows(table, offsets)
    ids = table.column("sample_id").to_pylist()
    ds = handdata.open(demo_dir / "hot3d", decode=False).with_offsets(offsets)
    numpy = ds.with_format("numpy")
    padded = 0
    for i in range(len(ds)):
        rows, pad = expected[i]
        row = ds[i]
        assert row["sample_id"] == [ids[r] for r in rows] and row["is_pad"] == pad
        assert len(set(row["sequence"])) == 1 and len(set(row["camera"])) == 1
        padded += sum(pad)
    assert padded >= 2  # the first rows of each sequence and camera
    batch = numpy[0:4]
    assert batch["right_joints_3d"].shape == (4, 3, 21, 3) and batch["is_pad"].shape == (4, 3)
    keyed = handdata.open(demo_dir / "hot3d", decode=False).with_offsets({"right_joints_3d": (-1, 0, 1)})
    row = keyed.with_format("numpy")[5]
    rows, pad = window_rows(table, (-1, 0, 1))[5]
    assert row["right_joints_3d"].shape == (3, 21, 3) and row["right_joints_3d_is_pad"].tolist() == pad
    assert row["sample_id"] == ids[5]  # a column without offsets is the row's own
    first = ds.shuffle(seed=0)[0]  # a view's row keeps its window in the folder
    same = ds[ids.index(first["sample_id"][-1])]
    assert first["sample_id"] == same["sample_id"] and first["is_pad"] == same["is_pad"]


def test_windows_collate_in_the_torch_form(demo_dir):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    ds = handdata.open(demo_dir / "h2o", decode=False).with_offsets((-1, 0)).with_format("torch")
    batch = next(iter(DataLoader(ds, batch_size=4)))
    assert batch["right_joints_2d"].shape == (4, 2, 21, 2) and batch["is_pad"].dtype == torch.bool


@pytest.mark.slow
def test_datasets_itself_on_the_demo_shards(demo_dir, tmp_path):
    """The live anchor: Hugging Face datasets on the same Parquet files gives the rows handdata's views give."""
    datasets = pytest.importorskip("datasets")
    ds = handdata.open(demo_dir / "hot3d", decode=False)
    files = [str(demo_dir / "hot3d" / s["path"]) for s in ds.shards]
    hf = datasets.Dataset.from_parquet(files, cache_dir=str(tmp_path))
    assert hf.num_rows == ds.num_rows
    assert hf.shuffle(seed=7)["sample_id"][:] == ds.shuffle(seed=7)["sample_id"]
    assert hf.select([9, 3, 50])["sample_id"][:] == ds.select([9, 3, 50])["sample_id"]
    assert hf.filter(lambda r: r["left_valid"])["sample_id"][:] == ds.filter(lambda r: r["left_valid"])["sample_id"]
    split = hf.train_test_split(test_size=0.3, seed=11)
    ours = ds.train_test_split(test_size=0.3, seed=11, by=None)
    assert {k: split[k]["sample_id"][:] for k in split} == {k: v["sample_id"] for k, v in ours.items()}
    assert hf.select_columns(["frame", "sample_id"]).column_names == ds.select_columns(["frame", "sample_id"]).column_names
