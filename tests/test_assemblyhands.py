"""AssemblyHands converter: joints against an independent computation from the raw JSON, and its edge cases."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pytest

import handdata

from handdata.converters import convert
from handdata.samples.assemblyhands import write_assemblyhands_sample
from handdata.core.schema import fixed_list_to_numpy
from handdata.dataset.manifest import read_manifest
from handdata.quality.validate import validate

from cases import no_value

# formats/joints.md: canonical[i] = source[MAP[i]], per hand (left hand: the same MAP into joints 21..41)
DOC_MAP = [20, 7, 6, 5, 11, 10, 9, 19, 18, 17, 15, 14, 13, 3, 2, 1, 0, 4, 8, 12, 16]


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return write_assemblyhands_sample(tmp_path_factory.mktemp("ah") / "assembly")


@pytest.fixture(scope="module")
def out(sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("ah_out") / "out"
    convert("assemblyhands", sample.root, out, workers=2)
    return out


@pytest.fixture(scope="module")
def table(out) -> pa.Table:
    return handdata.open(out).to_table()


def raw(sample):
    folder = sample.root / "annotations" / sample.split
    load = lambda kind: json.loads((folder / f"assemblyhands_{sample.split}_{kind}_v1-1.json").read_text())
    return load("ego_data"), load("joint_3d"), load("ego_calib")


def test_joints_match_an_independent_computation(sample, table):
    ego, joints, calib = raw(sample)
    images = {im["id"]: im for im in ego["images"]}
    anns = {a["image_id"]: a for a in ego["annotations"]}
    assert table.num_rows == len(images)
    j3 = {s: fixed_list_to_numpy(table.column(f"{s}_joints_3d")) for s in ("right", "left")}
    j2 = {s: fixed_list_to_numpy(table.column(f"{s}_joints_2d")) for s in ("right", "left")}
    checked = 0
    for i, row in enumerate(table.to_pylist()):
        meta = json.loads(row["meta"])
        image = images[meta["image_id"]]
        key, cam = f"{image['frame_idx']:06d}", image["camera"] + "_mono10bit"
        assert row["sample_id"] == f"assemblyhands/{image['seq_name']}/{image['camera']}/{image['frame_idx']}"
        assert row["image"]["bytes"] == (sample.root / "images" / image["file_name"]).read_bytes()
        K = np.array(calib["calibration"][image["seq_name"]]["intrinsics"][cam])
        np.testing.assert_allclose(row["intrinsics"], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-6)
        assert row["distortion"] is None  # rectified images
        Rt = calib["calibration"][image["seq_name"]]["extrinsics"][key].get(cam)
        frame = joints["annotations"][image["seq_name"]].get(key)
        for side, offset in (("right", 0), ("left", 21)):
            box = anns[image["id"]]["bbox"][side]
            assert row[f"{side}_valid"] is (box is not None)
            assert no_value(row[f"{side}_bbox"]) if box is None else row[f"{side}_bbox"] == pytest.approx(box, rel=1e-6)
            if Rt is None or frame is None:
                assert no_value(row[f"{side}_joints_3d"]) and not any(row[f"{side}_joints_valid"])
                continue
            world = np.array(frame["world_coord"])[offset : offset + 21]  # mm, world
            R, t = np.array(Rt)[:, :3], np.array(Rt)[:, 3]
            cam_m = (world @ R.T + t) / 1000.0  # camera frame, metres
            expected = cam_m[DOC_MAP]
            np.testing.assert_allclose(j3[side][i], expected, rtol=1e-5, atol=1e-6)
            uv = np.stack([K[0, 0] * expected[:, 0] / expected[:, 2] + K[0, 2],
                           K[1, 1] * expected[:, 1] / expected[:, 2] + K[1, 2]], -1)
            np.testing.assert_allclose(j2[side][i], uv, atol=1e-3)
            # validity is ego_data's alone, as the toolkit's dataset.py reads it (not the 3D file's)
            valid_2d = np.array(anns[image["id"]]["joint_valid"])[offset : offset + 21][DOC_MAP] > 0
            assert row[f"{side}_joints_valid"] == list(valid_2d & (box is not None))
            assert meta["joint_valid"] == anns[image["id"]]["joint_valid"]  # both raw arrays kept
            assert meta["joint_valid_3d"] == np.array(frame["joint_valid"]).reshape(-1).astype(int).tolist()
            assert meta["extrinsics_mm"] == Rt
            checked += 1
    assert checked > 40


def test_2d_joints_are_opencv_projections_of_the_raw_world_joints(sample, table):
    """Independent of handdata's geometry: cv2.projectPoints of the raw world joints (mm) with the raw K, R, t."""
    import cv2

    ego, joints, calib = raw(sample)
    images = {im["id"]: im for im in ego["images"]}
    checked = 0
    for row in table.to_pylist():
        image = images[json.loads(row["meta"])["image_id"]]
        seq, key, cam = image["seq_name"], f"{image['frame_idx']:06d}", image["camera"] + "_mono10bit"
        Rt, frame = calib["calibration"][seq]["extrinsics"][key].get(cam), joints["annotations"][seq].get(key)
        if Rt is None or frame is None:
            assert np.isnan(np.array(row["right_joints_2d"], float)).all()  # no 3D, no 2D: NaN, never 0
            continue
        Rt, K = np.array(Rt), np.array(calib["calibration"][seq]["intrinsics"][cam])
        rvec = cv2.Rodrigues(Rt[:, :3])[0]
        uv = cv2.projectPoints(np.array(frame["world_coord"], np.float64), rvec, Rt[:, 3], K, None)[0][:, 0]
        for side, offset in (("right", 0), ("left", 21)):
            np.testing.assert_allclose(np.array(row[f"{side}_joints_2d"]), uv[offset : offset + 21][DOC_MAP], atol=1e-2)
            checked += 1
    assert checked > 40


def test_the_3d_files_own_validity_is_kept_and_counted(sample, table, out):
    seq, key, joints_off = sample.valid_3d_disagrees
    rows = [r for r in table.to_pylist() if r["sequence"] == seq and r["frame"] == int(key)]
    mano = [DOC_MAP.index(j) for j in joints_off]  # the AssemblyHands joints 5, 6 in mano21
    assert len(rows) == 4 and all(r["right_joints_valid"][m] for r in rows for m in mano)
    assert all(json.loads(r["meta"])["joint_valid_3d"][j] == 0 for r in rows for j in joints_off)
    assert read_manifest(out)["counts"]["observed"]["joint_valid_3d_disagrees"] == 2 * 4


def test_edge_cases_are_counted(sample, table, out):
    rows = {json.loads(r["meta"])["image_id"]: r for r in table.to_pylist()}
    image_id, side = sample.partial_validity
    valid = rows[image_id][f"{side}_joints_valid"]
    # AssemblyHands joints 0 (thumb tip), 1 (thumb IP), 4 (index tip) are mano21 16, 15, 17
    assert [i for i, v in enumerate(valid) if not v] == [15, 16, 17]
    image_id, side = sample.null_box
    assert rows[image_id][f"{side}_valid"] is False and no_value(rows[image_id][f"{side}_bbox"])
    seq, key, cam = sample.dropped_extrinsics
    row = next(r for r in rows.values() if r["sequence"] == seq and r["camera"] == cam and r["frame"] == int(key))
    assert no_value(row["right_joints_3d"]) and row["right_valid"] and not no_value(row["right_bbox"])
    counts = read_manifest(out)["counts"]
    assert counts["skipped"] == {"joints_no_extrinsics": 1, "joints_no_joint_3d": 4}
    assert counts["frames"] == 32 and counts["right"]["with_3d"] == 27
    channels = {r["sequence"]: json.loads(r["meta"])["channels"] for r in rows.values()}
    assert sorted(channels.values()) == [1, 3]  # grey and 3-channel JPEGs both read
    assert sorted({r["camera"][:6] for r in rows.values()}) == ["HMC_21", "HMC_84"]  # both headsets


def test_validate_passes(out):
    report = validate(out, workers=1)
    assert report.ok and report.rows == 32


def test_calibration_keys_without_the_suffix(sample, tmp_path, table):
    root = tmp_path / "assembly"
    shutil.copytree(sample.root, root)
    path = root / "annotations/train/assemblyhands_train_ego_calib_v1-1.json"
    calib = json.loads(path.read_text())
    for seq in calib["calibration"].values():
        seq["intrinsics"] = {k.replace("_mono10bit", ""): v for k, v in seq["intrinsics"].items()}
        for frame in seq["extrinsics"].values():
            for key in list(frame):
                frame[key.replace("_mono10bit", "")] = frame.pop(key)
    path.write_text(json.dumps(calib))
    convert("assemblyhands", root, tmp_path / "out", workers=1)
    other = handdata.open(tmp_path / "out").to_table()
    np.testing.assert_array_equal(fixed_list_to_numpy(other.column("right_joints_3d")),  # NaN where none, alike
                                  fixed_list_to_numpy(table.column("right_joints_3d")))


def test_bad_input(sample, tmp_path, cli):
    root = tmp_path / "assembly"
    shutil.copytree(sample.root, root)
    calib_path = root / "annotations/train/assemblyhands_train_ego_calib_v1-1.json"
    calib = json.loads(calib_path.read_text())
    seq = next(iter(calib["calibration"]))
    key = next(iter(calib["calibration"][seq]["extrinsics"]))
    cam = next(iter(calib["calibration"][seq]["extrinsics"][key]))
    calib["calibration"][seq]["extrinsics"][key][cam] = [[1, 2, 3]]
    calib_path.write_text(json.dumps(calib))
    result = cli("convert", "assemblyhands", root, tmp_path / "a")
    assert result.exit_code == 2 and "expected shape (3, 4), got (1, 3)" in result.stderr and str(calib_path) in result.stderr
    result = cli("convert", "assemblyhands", root, tmp_path / "b", "--on-error", "skip")
    assert result.exit_code == 1
    assert read_manifest(tmp_path / "b")["errors"][0]["item"] == f"{seq} extrinsics {key} {cam}"
    ego_path = root / "annotations/train/assemblyhands_train_ego_data_v1-1.json"
    ego = json.loads(ego_path.read_text())
    ego["annotations"][0]["bbox"]["right"] = [1, 2, 3]
    ego["annotations"][1]["joint_valid"] = [1] * 21
    ego_path.write_text(json.dumps(ego))
    result = cli("convert", "assemblyhands", root, tmp_path / "d", "--on-error", "skip")
    reasons = sorted(e["reason"] for e in read_manifest(tmp_path / "d")["errors"])
    assert result.exit_code == 1 and reasons == [
        "its annotation: bbox.right: expected [x0, y0, x1, y1] or null, got [1, 2, 3]",
        "its annotation: joint_valid: expected shape (42,) or (42, 1), got (21,)"]
    ego_path.write_text(json.dumps(ego)[:-50])
    result = cli("convert", "assemblyhands", root, tmp_path / "e")
    assert result.exit_code == 2 and "ego_data_v1-1.json: malformed JSON" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    shutil.copy(sample.root / "annotations/train/assemblyhands_train_ego_data_v1-1.json", ego_path)
    (root / "annotations/train/assemblyhands_train_joint_3d_v1-1.json").unlink()
    result = cli("convert", "assemblyhands", root, tmp_path / "c", "--on-error", "skip")
    assert result.exit_code == 2 and "joint_3d_v1-1.json: missing annotation file" in result.stderr


def test_a_joint_3d_file_of_another_shape_is_refused(sample, tmp_path, cli):
    """A joint_3d file that is a list (or whose sequence is one) would leave every frame without 3D, exit 0."""
    root = tmp_path / "assembly"
    shutil.copytree(sample.root, root)
    path = root / "annotations/train/assemblyhands_train_joint_3d_v1-1.json"
    joints = json.loads(path.read_text())
    path.write_text(json.dumps(list(joints["annotations"].values())))
    result = cli("convert", "assemblyhands", root, tmp_path / "a", "--on-error", "skip")
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
    assert f"{path}: holds no annotations {{seq:" in result.stderr
    seq = next(iter(joints["annotations"]))
    path.write_text(json.dumps({"annotations": {**joints["annotations"], seq: [1, 2]}}))
    result = cli("convert", "assemblyhands", root, tmp_path / "b", "--on-error", "skip")
    assert result.exit_code == 1
    errors = read_manifest(tmp_path / "b")["errors"]
    assert [e["item"] for e in errors] == [f"annotations.{seq}"] and "its frames have no 3D" in errors[0]["reason"]
