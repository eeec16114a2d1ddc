"""Ego-Exo4D converter: the processed route against an independent reading of the baseline's file, the raw route
against the planted cases (the sample states what the baseline's rules keep), both camera_pose layouts, errors."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

import handdata
from handdata.converters import egoexo4d
from handdata.io.errors import HanddataError
from handdata.converters import convert
from handdata.samples.egoexo4d import K, write_egoexo4d_sample
from handdata.core.schema import fixed_list_to_numpy
from handdata.dataset.manifest import read_manifest

# formats/joints.md, the OpenPose row (Ego-Exo4D): canonical[i] = source[MAP[i]]
DOC_MAP = [0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20]


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return write_egoexo4d_sample(tmp_path_factory.mktemp("egoexo") / "egoexo")


@pytest.fixture(scope="module")
def processed(sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("egoexo_out") / "processed"
    convert("egoexo4d", sample.root, out, workers=2)
    return out


@pytest.fixture(scope="module")
def raw_route(sample, tmp_path_factory):
    """The same tree without the processed file: the raw annotations are read."""
    copy = tmp_path_factory.mktemp("egoexo_raw") / "egoexo"
    shutil.copytree(sample.root, copy)
    (copy / "annotation" / "manual" / "ego_pose_gt_anno_val_public.json").unlink()
    out = copy.parent / "out"
    convert("egoexo4d", copy, out, workers=1)
    return out


def _rows(out):
    table = handdata.open(out).to_table()
    return table, {row["sample_id"]: (i, row) for i, row in enumerate(table.to_pylist())}


def _array(table, column, i):
    return fixed_list_to_numpy(table.column(column).slice(i, 1))[0]


def test_processed_route_equals_an_independent_reading_of_the_file(sample, processed):
    gt = json.loads((sample.root / "annotation/manual/ego_pose_gt_anno_val_public.json").read_text())  # NaN tokens
    takes = {t["take_uid"]: t for t in json.loads((sample.root / "takes.json").read_text())}
    table, rows = _rows(processed)
    expected_ids = []
    for uid, frames in gt.items():
        aria = next(c["cam_id"] for c in takes[uid]["capture"]["cameras"] if c["is_ego"])
        for frame, entry in frames.items():
            sid = f"egoexo4d/{takes[uid]['take_name']}/{aria}/{frame}"
            if (takes[uid]["take_name"], int(frame)) == sample.missing_image:
                assert sid not in rows
                continue
            expected_ids.append(sid)
            i, row = rows[sid]
            assert json.loads(row["meta"])["take_uid"] == uid
            for side in ("right", "left"):
                if entry[f"{side}_hand_3d"] == []:
                    assert row[f"{side}_valid"] is False
                    continue
                j3 = np.array(entry[f"{side}_hand_3d"], float)[DOC_MAP]
                j2 = np.array(entry[f"{side}_hand_2d"], float)[DOC_MAP]
                valid = np.array(entry[f"{side}_hand_valid_3d"])[DOC_MAP]
                got3, got2 = _array(table, f"{side}_joints_3d", i), _array(table, f"{side}_joints_2d", i)
                np.testing.assert_allclose(got3[valid], j3[valid], atol=1e-6)  # camera frame, metres, as the file
                assert np.isfinite(got3[0]).all()  # the wrist, always in the file
                assert (np.array(row[f"{side}_joints_valid"]) == valid).all()
                has_2d = np.isfinite(j2).all(1)
                np.testing.assert_allclose(got2[has_2d], j2[has_2d], atol=1e-4)  # the file's 2D, 512x512 pixels
                np.testing.assert_allclose(row[f"{side}_bbox"], entry[f"{side}_hand_bbox"], atol=1e-4)
    assert sorted(expected_ids) == sorted(rows)
    assert set(table.column("image_width").to_pylist()) == {512}


def test_a_valid_wrist_without_its_2d_annotation_is_projected(sample, processed):
    table, rows = _rows(processed)
    i, row = rows["egoexo4d/unc_music_04-26-23_02_5/aria02/0"]
    wrist = _array(table, "right_joints_3d", i)[0]
    expected = (K @ wrist)[:2] / wrist[2]
    np.testing.assert_allclose(_array(table, "right_joints_2d", i)[0], expected, atol=1e-4)
    assert row["right_joints_valid"][0]
    assert read_manifest(processed)["counts"]["observed"]["joints_2d_projected"] == 1


def test_both_routes_recover_the_camera_frame_truth(sample, processed, raw_route):
    for out in (processed, raw_route):
        table, rows = _rows(out)
        assert len(rows) == 5
        for sid, (i, row) in rows.items():
            _, take, _, frame = sid.split("/")
            truth, valid = sample.truth[(take, int(frame))], sample.valid[(take, int(frame))]
            for side in ("right", "left"):
                if valid[side] is None:
                    assert row[f"{side}_valid"] is False, (sid, side)
                    continue
                expected_valid = valid[side][DOC_MAP]
                assert (np.array(row[f"{side}_joints_valid"]) == expected_valid).all(), (out.name, sid, side)
                got = _array(table, f"{side}_joints_3d", i)
                np.testing.assert_allclose(got[expected_valid], truth[side][DOC_MAP][expected_valid], atol=1e-6)


def test_the_raw_route_counts_what_it_leaves_out_and_says_so(raw_route, processed):
    counts = read_manifest(raw_route)["counts"]
    assert counts["observed"]["takes_from_raw_annotations"] == 2
    assert counts["skipped"] == {"frame_no_3d": 1, "hand_under_10_valid_joints": 1, "image_missing": 1}
    assert read_manifest(processed)["counts"]["observed"]["takes_from_processed_gt"] == 2
    assert read_manifest(processed)["counts"]["skipped"] == {"image_missing": 1}
    a, b = handdata.open(processed).to_table(), handdata.open(raw_route).to_table()
    for column in ("right_bbox", "left_bbox"):
        np.testing.assert_allclose(np.array([x or [math.nan] * 4 for x in a.column(column).to_pylist()]),
                                   np.array([x or [math.nan] * 4 for x in b.column(column).to_pylist()]), atol=1e-3)


def test_intrinsics_from_both_camera_pose_layouts(sample, processed):
    table, rows = _rows(processed)
    layouts = set()
    for uid in sample.uids.values():
        data = json.loads((sample.root / f"annotations/ego_pose/val/camera_pose/{uid}.json").read_text())
        layouts.add("current" if any("camera_intrinsics" in v for v in data.values() if isinstance(v, dict))
                    else "per_frame")
    assert layouts == {"current", "per_frame"}
    np.testing.assert_allclose(fixed_list_to_numpy(table.column("intrinsics")),
                               np.tile([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], (table.num_rows, 1)))


def test_a_separate_processed_folder(sample, tmp_path):
    root, processed = tmp_path / "download", tmp_path / "baseline_out"
    write_egoexo4d_sample(root, processed=processed)
    convert("egoexo4d", root, tmp_path / "out", egoexo4d.Options(processed=processed), workers=1)
    table = handdata.open(tmp_path / "out").to_table()
    image = table.column("image").to_pylist()[0]
    assert image["path"].startswith("image/undistorted/val/") and image["bytes"] == (processed / image["path"]).read_bytes()
    with pytest.raises(HanddataError, match="is outside ROOT"):  # reference paths are resolved against ROOT
        convert("egoexo4d", root, tmp_path / "ref", egoexo4d.Options(processed=processed), images="reference")
    inside = root / "baseline"
    shutil.copytree(processed, inside)
    convert("egoexo4d", root, tmp_path / "ref", egoexo4d.Options(processed=inside), images="reference", workers=1)
    data = handdata.open(tmp_path / "ref")
    first = data.to_table().column("image").to_pylist()[0]
    assert first["path"].startswith("baseline/image/undistorted/val/") and first["bytes"] is None
    assert data.image_bytes(first) == (root / first["path"]).read_bytes()


def test_automatic_annotations_skip_the_view_count(tmp_path):
    sample = write_egoexo4d_sample(tmp_path / "egoexo")
    (sample.root / "annotation/manual/ego_pose_gt_anno_val_public.json").unlink()
    hand = sample.root / "annotations/ego_pose/val/hand"
    shutil.copytree(hand / "annotation", hand / "automatic")
    for path in (hand / "automatic").glob("*.json"):  # auto 3D carries num_views_for_3d too; the rule ignores it
        data = json.loads(path.read_text())
        for entries in data.values():
            for point in entries[0]["annotation3D"].values():
                point["num_views_for_3d"] = 1
        path.write_text(json.dumps(data))
    convert("egoexo4d", sample.root, tmp_path / "auto", egoexo4d.Options(annotations="auto"), workers=1)
    table, rows = _rows(tmp_path / "auto")
    i, row = rows["egoexo4d/cmu_bike01_2/aria01/6"]
    assert row["right_joints_valid"][DOC_MAP.index(6)]  # index_2: 2 views in manual (invalid), no rule in auto
    for path in (hand / "annotation").glob("*.json"):
        data = json.loads(path.read_text())
        for entries in data.values():
            for point in entries[0]["annotation3D"].values():
                point["num_views_for_3d"] = 1
        path.write_text(json.dumps(data))
    with pytest.raises(HanddataError) as caught:  # every manual joint now has 1 view: no hand survives
        convert("egoexo4d", sample.root, tmp_path / "manual", workers=1)
    assert "2 units, 0 frames (frame_no_3d 1, frame_no_valid_hand 6)" in str(caught.value)  # counted, not silent
    assert not (tmp_path / "manual" / "manifest.json").exists()


def test_portrait_view_output_is_refused(tmp_path):
    sample = write_egoexo4d_sample(tmp_path / "egoexo")
    path = sample.root / "annotation/manual/ego_pose_gt_anno_val_public.json"
    gt = json.loads(path.read_text())
    for frames in gt.values():
        for entry in frames.values():
            for side in ("right", "left"):
                if entry[f"{side}_hand_2d"]:
                    uv = np.array(entry[f"{side}_hand_2d"], float)
                    entry[f"{side}_hand_2d"] = np.stack([511 - uv[:, 1], uv[:, 0]], 1).tolist()  # utils.aria_landscape_to_portrait
    path.write_text(json.dumps(gt))
    with pytest.raises(HanddataError, match="portrait"):
        convert("egoexo4d", sample.root, tmp_path / "out", workers=1)


def test_bad_inputs_are_named(tmp_path):
    sample = write_egoexo4d_sample(tmp_path / "egoexo")
    uid = sample.uids["cmu_bike01_2"]
    pose = sample.root / f"annotations/ego_pose/val/camera_pose/{uid}.json"
    pose.unlink()
    with pytest.raises(HanddataError) as failure:
        convert("egoexo4d", sample.root, tmp_path / "a", workers=1)
    assert str(pose) in str(failure.value) and "missing" in str(failure.value)
    skipped = convert("egoexo4d", sample.root, tmp_path / "b", workers=1, on_error="skip")
    assert skipped.manifest["counts"]["frames"] == 2 and skipped.errors[0]["file"] == str(pose)
    gt_path = sample.root / "annotation/manual/ego_pose_gt_anno_val_public.json"
    gt = json.loads(gt_path.read_text())
    gt["not-a-take"] = {}
    frames = gt[sample.uids["unc_music_04-26-23_02_5"]]
    frames["3"]["right_hand_3d"] = [[1, 2]] * 21
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(HanddataError, match="not-a-take"):
        convert("egoexo4d", sample.root, tmp_path / "c", workers=1)
    del gt["not-a-take"]
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(HanddataError, match=r"frame 3: right_hand_3d: expected shape \(21, 3\)"):
        convert("egoexo4d", sample.root, tmp_path / "d", workers=1)
    (sample.root / "takes.json").write_text("[{\"take_uid\": ")
    with pytest.raises(HanddataError, match="takes.json: malformed JSON"):
        convert("egoexo4d", sample.root, tmp_path / "e", workers=1)
    gt_path.unlink()
    shutil.rmtree(sample.root / "annotations/ego_pose/val/hand")
    with pytest.raises(HanddataError, match="ego_pose_gt_anno_val_public.json: missing, and so is"):
        convert("egoexo4d", sample.root, tmp_path / "f", workers=1)


def test_implausible_joints_follow_the_baselines_thresholds():
    """joint_dist_angle_check's numbers (utils.py): bones 5 mm - 8 cm, wrist -> MCP 6 - 12 cm, angle minima."""
    straight = np.zeros((21, 3))
    for finger, first in enumerate((1, 5, 9, 13, 17)):
        direction = np.array([np.cos(0.3 * finger), np.sin(0.3 * finger), 0.0])
        start = 0.03 if first == 1 else 0.09
        for k in range(4):
            straight[first + k] = direction * (start + 0.03 * k)
    assert not egoexo4d.implausible_joints(straight).any()  # straight fingers: 180 degrees, in range
    long_bone = straight.copy()
    long_bone[8] = straight[7] + (straight[8] - straight[7]) * 3.0  # index tip bone 9 cm > 8 cm
    assert set(np.nonzero(egoexo4d.implausible_joints(long_bone))[0]) == {8}
    short_mcp = straight.copy()
    short_mcp[5:9] -= straight[5] * (1 - 0.05 / np.linalg.norm(straight[5]))  # wrist -> index MCP 5 cm < 6 cm
    assert 5 in np.nonzero(egoexo4d.implausible_joints(short_mcp))[0]
    bent = straight.copy()
    bent[3] = straight[2] + np.linalg.norm(straight[3] - straight[2]) * np.array([-1.0, 0.2, 0.0]) / np.hypot(1, 0.2)
    assert 2 in np.nonzero(egoexo4d.implausible_joints(bent))[0]  # folded back at thumb_2: ~ 11 degrees < 90
    missing = straight.copy()
    missing[10] = np.nan
    assert not egoexo4d.implausible_joints(missing).any()  # a missing joint flags nothing


def _extrinsics(pose: dict, aria: str, frame: int) -> np.ndarray:
    """World -> camera of a frame, in either camera_pose layout (read here, independently of the converter)."""
    entry = pose[aria]["camera_extrinsics"][str(frame)] if aria in pose else pose[str(frame)][aria]["camera_extrinsics"]
    return np.array(entry, float)


def test_the_raw_route_keeps_joints_behind_the_camera_as_the_baseline_does(tmp_path):
    """A hand mirrored through the camera centre (X_cam -> -X_cam) projects where it did, with the same bones: the
    baseline's in-image test (dataloader.py one_hand_kpts_valid_check) keeps it; in_front_only drops it."""
    sample = write_egoexo4d_sample(tmp_path / "egoexo")
    (sample.root / "annotation/manual/ego_pose_gt_anno_val_public.json").unlink()
    uid = sample.uids["cmu_bike01_2"]
    ego_pose = sample.root / "annotations/ego_pose/val"
    pose = json.loads((ego_pose / "camera_pose" / f"{uid}.json").read_text())
    path = ego_pose / "hand/annotation" / f"{uid}.json"
    data = json.loads(path.read_text())
    E = _extrinsics(pose, "aria01", 0)
    moved = 0
    for name, point in data["0"][0]["annotation3D"].items():
        if name.startswith("right_"):
            world = np.array([point["x"], point["y"], point["z"]])
            cam = E[:, :3] @ world + E[:, 3]
            point["x"], point["y"], point["z"] = (E[:, :3].T @ (-cam - E[:, 3])).tolist()
            moved += 1
    path.write_text(json.dumps(data))
    expected_valid = sample.valid[("cmu_bike01_2", 0)]["right"][DOC_MAP]
    assert moved == 21 and expected_valid.sum() >= 10

    summary = convert("egoexo4d", sample.root, tmp_path / "baseline", workers=1)
    table, rows = _rows(tmp_path / "baseline")
    i, row = rows["egoexo4d/cmu_bike01_2/aria01/0"]
    assert row["right_valid"] and (np.array(row["right_joints_valid"]) == expected_valid).all()
    truth = sample.truth[("cmu_bike01_2", 0)]["right"][DOC_MAP]
    got = _array(table, "right_joints_3d", i)
    np.testing.assert_allclose(got[expected_valid], -truth[expected_valid], atol=1e-6)  # behind: z < 0
    assert summary.manifest["counts"]["observed"]["joints_behind_camera_kept"] == int(expected_valid[1:].sum()) + 1

    strict = convert("egoexo4d", sample.root, tmp_path / "strict", egoexo4d.Options(in_front_only=True), workers=1)
    _, rows = _rows(tmp_path / "strict")
    assert rows["egoexo4d/cmu_bike01_2/aria01/0"][1]["right_valid"] is False
    assert strict.manifest["counts"]["skipped"]["joint_behind_camera"] >= 10
