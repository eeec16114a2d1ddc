"""H2O converter: joints against an independent reading of the text files, projection, left-first, flags, layouts."""

from __future__ import annotations

import json

import numpy as np
import pytest

import handdata
from handdata.io.errors import HanddataError
from handdata.converters import h2o
from handdata.converters import convert
from handdata.samples.h2o import K, write_h2o_sample
from handdata.core.schema import fixed_list_to_numpy

from cases import no_value

# formats/joints.md, the OpenPose / MediaPipe row (H2O): canonical[i] = source[MAP[i]]
DOC_MAP = [0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20]


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return write_h2o_sample(tmp_path_factory.mktemp("h2o") / "h2o")


@pytest.fixture(scope="module")
def val(sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("h2o_out") / "val"
    convert("h2o", sample.root, out, h2o.Options(split=h2o.Split.val), workers=2)
    return handdata.open(out).to_table()


def _raw(sample, row):
    """The row's hand_pose file read with numpy alone: (left (21,3) or None, right ...), the file's left-first order."""
    rel = row["image"]["path"].replace("/rgb/", "/hand_pose/").replace(".png", ".txt")
    values = np.loadtxt(sample.root / rel)
    assert values.shape == (128,)
    left, right = values[:64], values[64:]
    return {"left": left[1:].reshape(21, 3) if left[0] == 1 else None,
            "right": right[1:].reshape(21, 3) if right[0] == 1 else None}


def test_joints_equal_an_independent_reading(sample, val):
    rows = val.to_pylist()
    listed = (sample.root / "label_split" / "pose_val.txt").read_text().split()
    assert len(rows) == len(listed) == 8
    seen_absent = 0
    for i, row in enumerate(rows):
        raw = _raw(sample, row)
        for side in ("left", "right"):
            j3 = fixed_list_to_numpy(val.column(f"{side}_joints_3d").slice(i, 1))
            if raw[side] is None:
                seen_absent += 1
                assert row[f"{side}_valid"] is False and no_value(row[f"{side}_joints_3d"])
                assert not any(row[f"{side}_joints_valid"])
                continue
            assert row[f"{side}_valid"] is True
            np.testing.assert_allclose(j3[0], raw[side][DOC_MAP], atol=1e-6)  # metres, OpenPose -> mano21
    assert seen_absent == 1  # the sample's one right hand with flag 0


def test_left_hand_is_first_in_the_file(sample, val):
    """The sample places the left hand at negative x and the right at positive x (camera frame): a swapped reading
    would put the right column's wrist left of the image centre."""
    right = fixed_list_to_numpy(val.column("right_joints_3d"))
    right = right[~np.isnan(right).all((1, 2))]  # the frames that have the right hand (NaN: no value)
    left = fixed_list_to_numpy(val.column("left_joints_3d"))
    assert (right[:, 0, 0] > 0).all() and (left[:, 0, 0] < 0).all()
    line = (sample.root / "label_split" / "pose_val.txt").read_text().split()[0]
    np.testing.assert_allclose(left[0], np.array(sample.frames[line]["left"])[DOC_MAP], atol=1e-6)


def test_projection_gives_the_2d_joints(val):
    fx, fy, cx, cy = K
    for side in ("left", "right"):
        mask = np.array(val.column(f"{side}_valid").to_pylist())
        j3 = fixed_list_to_numpy(val.column(f"{side}_joints_3d").filter(mask))
        j2 = fixed_list_to_numpy(val.column(f"{side}_joints_2d").filter(mask))
        expected = np.stack([fx * j3[..., 0] / j3[..., 2] + cx, fy * j3[..., 1] / j3[..., 2] + cy], -1)
        np.testing.assert_allclose(j2, expected, atol=1e-3)
    np.testing.assert_allclose(fixed_list_to_numpy(val.column("intrinsics")), np.tile(K, (val.num_rows, 1)), rtol=1e-6)
    assert set(val.column("image_width").to_pylist()) == {1280} and set(val.column("image_height").to_pylist()) == {720}


def test_image_bytes_mano_and_cam_pose(sample, val):
    row = val.to_pylist()[0]
    assert row["image"]["bytes"] == (sample.root / row["image"]["path"]).read_bytes()  # the PNG as it is
    assert row["image"]["path"].startswith("subject3_ego/")  # found under the _ego extraction
    meta = json.loads(row["meta"])
    cam = (sample.root / row["image"]["path"]).parents[1]
    name = f"{row['frame']:06d}.txt"
    np.testing.assert_allclose(np.array(meta["cam_pose"]).reshape(-1), np.loadtxt(cam / "cam_pose" / name), atol=1e-9)
    mano_dir = next(p for p in (cam / "hand_pose_MANO", cam / "hand_pose_mano") if p.is_dir())
    mano = np.loadtxt(mano_dir / name)
    assert mano.shape == (124,)  # 62 per hand, left first (formats §3.3; the README's 59 is wrong)
    np.testing.assert_allclose(meta["left_mano_flat_hand_mean"]["trans"], mano[1:4], atol=1e-9)
    np.testing.assert_allclose(meta["left_mano_flat_hand_mean"]["pose"], mano[4:52], atol=1e-9)
    np.testing.assert_allclose(row["left_mano_shape"], mano[52:62], atol=1e-6)
    np.testing.assert_allclose(row["right_mano_shape"], mano[114:124], atol=1e-6)
    assert no_value(row["right_mano_pose"])  # flat_hand_mean=True pose is not the contract's (module docstring)


def test_the_lowercase_mano_folder_is_read_too(val):
    takes = {json.loads(m)["take"]: m for m in val.column("meta").to_pylist()}
    assert all("left_mano_flat_hand_mean" in json.loads(m) for m in takes.values())
    assert {"subject3/k2/0", "subject3/o1/1"} <= set(takes)  # take 1 of the sample has hand_pose_mano/


def test_train_reads_the_plain_subject_folder(sample, tmp_path):
    convert("h2o", sample.root, tmp_path / "train", h2o.Options(split=h2o.Split.train), workers=1)
    table = handdata.open(tmp_path / "train").to_table()
    assert table.num_rows == 4 and all(
        im["path"].startswith("subject1/h1/0/") for im in table.column("image").to_pylist())
    assert set(table.column("split").to_pylist()) == {"train"}


@pytest.mark.parametrize("stored", ["zeros", "values"])
def test_a_flag_zero_hand_is_absent_whatever_the_file_holds(tmp_path, stored):
    """Whether a 0-flag hand's 63 numbers are zeros or coordinates is unverified (formats §3.2): both read as absent."""
    sample = write_h2o_sample(tmp_path / "h2o", frames_per_take=2)
    path = sample.root / "subject3_ego/k2/0/cam4/hand_pose/000023.txt"
    values = np.loadtxt(path)
    assert values[64] == 0
    if stored == "zeros":
        values[65:] = 0
        path.write_text(" ".join(map(str, values)))
    convert("h2o", sample.root, tmp_path / "out", h2o.Options(split=h2o.Split.val), workers=1)
    table = handdata.open(tmp_path / "out").to_table()
    row = next(r for r in table.to_pylist() if r["frame"] == 23 and r["sequence"] == "subject3/k2/0")
    assert row["right_valid"] is False and no_value(row["right_joints_3d"]) and row["left_valid"] is True


def test_bad_files_are_named(tmp_path):
    sample = write_h2o_sample(tmp_path / "h2o", frames_per_take=2)
    pose = sample.root / "subject3_ego/k2/0/cam4/hand_pose/000020.txt"
    pose.write_text("1 2 3")
    with pytest.raises(HanddataError, match="expected 128 finite numbers"):
        convert("h2o", sample.root, tmp_path / "a", h2o.Options(split=h2o.Split.val), workers=1)
    skipped = convert("h2o", sample.root, tmp_path / "b", h2o.Options(split=h2o.Split.val), workers=1, on_error="skip")
    assert skipped.errors[0]["file"] == str(pose) and skipped.manifest["counts"]["frames"] == 3
    (sample.root / "label_split" / "pose_val.txt").write_text("subject3/k2/0/cam4/rgb/x.png\n")
    with pytest.raises(HanddataError, match="line 1"):
        convert("h2o", sample.root, tmp_path / "c", h2o.Options(split=h2o.Split.val), workers=1)
    (sample.root / "label_split" / "pose_val.txt").unlink()
    with pytest.raises(HanddataError, match="label_split"):
        convert("h2o", sample.root, tmp_path / "d", h2o.Options(split=h2o.Split.val), workers=1)
