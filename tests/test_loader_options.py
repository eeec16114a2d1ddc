"""The crop datasets' and the streaming loader's options: flip (checked by projecting with the flipped K, written
out here), joint_order (against OpenPose's own list), transform, temporal windows (against a pandas groupby),
views kept, prefetch."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.loaders.crops import HandCrops, flip_sample
from window_rows import window_rows

SIZE = 224


def _project(joints_3d: np.ndarray, k: np.ndarray) -> np.ndarray:
    """u = fx X / Z + cx, v = fy Y / Z + cy, in float64."""
    x, y, z = (joints_3d[:, i].astype(np.float64) for i in range(3))
    fx, fy, cx, cy = (float(v) for v in k)
    return np.stack([fx * x / z + cx, fy * y / z + cy], 1)


@pytest.mark.parametrize("name", ["arctic_p2", "h2o", "assemblyhands"])
def test_a_flipped_left_hand_projects_through_its_flipped_intrinsics(demo_dir, name):
    """These sources' 2D joints are their 3D joints projected (within 1e-4 px): so must the flipped crop's be."""
    plain = HandCrops(demo_dir / name)
    flipped = HandCrops(demo_dir / name, flip="left_to_right")
    lefts = 0
    for i, (_, _, side) in enumerate(plain.index):
        before, after = plain[i], flipped[i]
        if side == 0:  # a right hand is left as it is
            assert after["side"] == "right" and not after["flipped"]
            np.testing.assert_array_equal(after["joints_2d"], before["joints_2d"])
            continue
        lefts += 1
        assert (after["side"], after["is_right"], after["flipped"]) == ("right", True, True)
        np.testing.assert_array_equal(after["image"], before["image"][:, ::-1])  # the mirrored pixels
        np.testing.assert_array_equal(after["mask"], before["mask"][:, ::-1])
        valid = after["joints_valid"]
        if after["has_3d"] and after["has_intrinsics"] and valid.any():
            projected = _project(after["joints_3d"], after["intrinsics"])
            assert np.abs(projected - after["joints_2d"])[valid].max() < 1e-3
        # the pixel a joint is on, mirrored: x -> size - 1 - x
        np.testing.assert_allclose(after["joints_2d"][valid, 0], SIZE - 1 - before["joints_2d"][valid, 0], atol=1e-4)
        # KPE of the flipped crop: its own K and the mirrored crop box (x0, x1) = (-1, size - 1), written out
        fx, fy, cx, cy = (float(v) for v in after["intrinsics"])
        cx0 = SIZE - 1 - cx  # the unflipped crop's cx
        k_src = before["intrinsics"].astype(np.float64)
        assert abs(k_src[2] - cx0) < 1e-3
        xs = [(SIZE - 2) / 2, -1, -1, SIZE - 1, SIZE - 1]
        ys = [SIZE / 2, 0, SIZE, 0, SIZE]
        expected = np.array([[np.arctan((x - cx) / fx), np.arctan((y - cy) / fy)] for x, y in zip(xs, ys)]).reshape(10)
        if after["has_intrinsics"]:
            np.testing.assert_allclose(after["kpe_angles"], expected, atol=1e-5)
        pose = before["mano_pose"].reshape(16, 3)
        np.testing.assert_array_equal(after["mano_pose"].reshape(16, 3), pose * [1, -1, -1])  # HaMeR's fliplr
    assert lefts


def test_a_double_flip_is_the_identity(demo_dir):
    crops = HandCrops(demo_dir / "hot3d", crop="perspective")  # fisheye: the crop camera turned, a rotation
    for i in range(0, len(crops), 37):
        sample = crops[i]
        twice = flip_sample(flip_sample(sample, SIZE), SIZE)
        assert twice.keys() == sample.keys()
        for key, value in sample.items():
            if key in ("joints_2d", "joints_2d_norm", "intrinsics", "kpe_angles", "kpe"):
                # size - 1 - x twice, in float32: the same value or its neighbour (x < 64 has a finer step)
                np.testing.assert_allclose(twice[key], value, rtol=0, atol=3e-5, err_msg=key)
            elif isinstance(value, np.ndarray):
                np.testing.assert_array_equal(twice[key], value, err_msg=key)  # pixels, 3D, MANO, rotation: exact
            else:
                assert twice[key] == value, key
        rotation = flip_sample(sample, SIZE)["crop_rotation"].astype(np.float64)
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)  # still a rotation
        assert np.linalg.det(rotation) > 0


def test_joint_order_on_the_crops(demo_dir):
    # OpenPose's order as its own list gives it (formats/joints.md): wrist, thumb CMC..tip, index MCP..tip, ...
    openpose = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
    plain, reordered = HandCrops(demo_dir / "h2o"), HandCrops(demo_dir / "h2o", joint_order="openpose21")
    a, b = plain[0], reordered[0]
    for key in ("joints_2d", "joints_3d", "joints_valid", "joints_2d_norm"):
        np.testing.assert_array_equal(b[key], a[key][openpose])
    with pytest.raises(ValueError, match="joint_order"):
        HandCrops(demo_dir / "h2o", joint_order="coco17")


def test_a_transform_gets_the_finished_sample_and_a_view_keeps_its_rows(demo_dir):
    ds = handdata.open(demo_dir / "assemblyhands", decode=False)
    view = ds.filter(lambda r: r["frame"] % 2 == 0)
    crops = HandCrops(view, transform=lambda s: {**s, "seen": s["image"].shape}, flip="left_to_right")
    ids = set(view["sample_id"])
    assert len(crops) and all(crops[i]["sample_id"] in ids for i in range(len(crops)))
    assert crops[0]["seen"] == (SIZE, SIZE, 3)
    expected = sum(int(r["right_valid"] and r["right_bbox"] is not None) + int(r["left_valid"] and r["left_bbox"]
                   is not None) for r in view)
    assert len(crops) == expected < len(HandCrops(ds))


def test_crop_windows_stay_in_the_sequence_and_flag_what_is_missing(demo_dir):
    manifest = json.loads((demo_dir / "hot3d" / "manifest.json").read_text())
    table = pa.concat_tables([pq.read_table(demo_dir / "hot3d" / s["path"]) for s in manifest["shards"]])
    offsets = (-2, -1, 0)
    windows = window_rows(table, offsets)
    ids = table.column("sample_id").to_pylist()
    present = {s: [bool(v) for v in table.column(f"{s}_valid").to_pylist()] for s in ("right", "left")}
    crops = HandCrops(demo_dir / "hot3d", offsets=offsets)
    flagged = 0
    for i in range(0, len(crops), 29):
        _, row, side = (int(v) for v in crops.index[i])
        side = ("right", "left")[side]
        sample = crops[i]
        expected = list(zip(*windows[row]))  # (row, is pad) per offset
        pad = [p or not present[side][r] for r, p in expected]
        assert sample["is_pad"].tolist() == pad and sample["image"].shape == (3, SIZE, SIZE, 3)
        assert sample["sample_id"][-1] == ids[row]
        for t, (r, _) in enumerate(expected):
            if not pad[t]:
                assert sample["sample_id"][t] == ids[r]
        flagged += sum(pad)
    assert flagged


def test_the_stream_with_prefetch_gives_the_plans_samples_and_windows(demo_dir):
    pytest.importorskip("torch")
    from handdata.loaders.torch import FrameStream

    one = list(FrameStream(demo_dir / "egoexo4d", batch_size=4, seed=3, prefetch=0))
    ahead = list(FrameStream(demo_dir / "egoexo4d", batch_size=4, seed=3, prefetch=8))
    assert [s["sample_id"] for s in one] == [s["sample_id"] for s in ahead]
    for a, b in zip(one, ahead):
        np.testing.assert_array_equal(a["image"], b["image"])
    windows = list(FrameStream(demo_dir / "egoexo4d", batch_size=4, seed=3, offsets=(-1, 0), prefetch=4))
    assert [w["sample_id"][-1] for w in windows] == [s["sample_id"] for s in one]
    assert windows[0]["joints_2d"].shape == (2, 21, 2) and windows[0]["is_pad"].dtype == bool
