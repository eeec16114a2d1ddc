"""convert hot3d on clips written in the release's layout with the real UmeTrack profiles and the real Aria and
Quest 3 calibrations: every row against an independent reading of the tar, the options, the counts, bad input."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import handdata
from handdata.converters import hot3d
from handdata.core import umetrack
from handdata.core.joints import MANO21_NAMES
from handdata.converters import convert
from handdata.io.errors import HanddataError
from handdata.samples.hot3d import write_hot3d_sample
from test_hot3d_core import _aria_formula, _cameras, _folder

from cases import no_value

# HOT3D's LANDMARK enum (hot3d/data_loaders/hand_common.py:20-66) by the mano21 joint each one is
HOT3D_INDEX = {"thumb4": 0, "index4": 1, "middle4": 2, "ring4": 3, "pinky4": 4, "wrist": 5, "thumb2": 6, "thumb3": 7,
               "index1": 8, "index2": 9, "index3": 10, "middle1": 11, "middle2": 12, "middle3": 13, "ring1": 14,
               "ring2": 15, "ring3": 16, "pinky1": 17, "pinky2": 18, "pinky3": 19}


def _matrix(pose: dict) -> np.ndarray:
    w, x, y, z = pose["quaternion_wxyz"]
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    out[:3, 3] = pose["translation_xyz"]
    return out


@pytest.fixture(scope="module")
def real_sample(real_dir, tmp_path_factory):
    """Clips posed with the real Aria user profile, seen by the real Aria and Quest 3 calibrations, converted."""
    profile = json.loads((_folder(real_dir, "Aria") / "umetrack_hand_user_profile.json").read_text())["hand_model"]
    cameras = {}
    for device, name in (("Aria", "aria"), ("Quest3", "quest3")):
        for stream, (device_from_camera, params, size) in _cameras(real_dir, device).items():
            cameras[(name, stream)] = (params.tolist(), size, device_from_camera)
    tmp = tmp_path_factory.mktemp("hot3d")
    sample = write_hot3d_sample(tmp / "clips", frames=6, hand_model=profile, cameras=cameras)
    convert("hot3d", sample.root, tmp / "out", workers=1)
    return sample, tmp / "out"


def _tar(path: Path) -> dict[str, bytes]:
    with tarfile.open(path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}


def test_rows_are_the_tars_own_geometry(real_sample):
    sample, out = real_sample
    table = handdata.open(out).to_table()
    assert set(table.column("camera").to_pylist()) == {"214-1", "1201-1", "1201-2"}
    seen = behind = 0
    for clip in ("train_aria/clip-000001", "train_quest3/clip-000002"):
        members = _tar(sample.root / f"{clip}.tar")
        shapes = json.loads(members["__hand_shapes.json__"])
        model = umetrack.HandModel.from_json(shapes["umetrack"])
        rows = [r for r in table.to_pylist() if r["sequence"] == clip.split("/")[1]]
        assert len(rows) == 6 * (3 if "aria" in clip else 2)
        for row in rows:
            key, stream = f"{row['frame']:06d}", row["camera"]
            camera = json.loads(members[f"{key}.cameras.json"])[stream]
            hands = json.loads(members[f"{key}.hands.json"])
            assert row["image"]["bytes"] == members[f"{key}.image_{stream}.jpg"]  # passed through
            assert row["camera_model"] == "fisheye624" and no_value(row["intrinsics"])
            params = np.array(camera["calibration"]["projection_params"])
            np.testing.assert_allclose(row["camera_params"], params, rtol=1e-6)  # float32 in the shards
            assert (row["image_width"], row["image_height"]) == (camera["calibration"]["image_width"],
                                                                 camera["calibration"]["image_height"])
            camera_from_world = np.linalg.inv(_matrix(camera["T_world_from_camera"]))
            meta = json.loads(row["meta"])
            for side in ("right", "left"):
                hand = hands.get(side)
                if hand is None or hand["visibilities_modeled"][stream] <= 0:
                    assert not row[f"{side}_valid"]
                    continue
                pose = hand["umetrack_pose"]
                wrist = _matrix(pose["T_world_from_wrist"]) if "T_world_from_wrist" in pose else np.array(pose["wrist_xform"])
                world = umetrack.landmarks(model, np.array([pose["joint_angles"]]), wrist[None], np.array([side == "right"]))[0]
                camera_points = world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
                got = np.array(row[f"{side}_joints_3d"], float)
                got2d = np.array(row[f"{side}_joints_2d"], float)
                for j, name in enumerate(MANO21_NAMES):
                    if name == "thumb1":  # HOT3D has no thumb CMC
                        assert not row[f"{side}_joints_valid"][j] and np.isnan(got[j]).all()
                        continue
                    want = camera_points[HOT3D_INDEX[name]]
                    np.testing.assert_allclose(got[j], want, atol=1e-6)  # float32 metres
                    if want[2] <= 0:  # behind the camera (a SLAM camera sees the hand's other end): no 2D
                        assert np.isnan(got2d[j]).all() and not row[f"{side}_joints_valid"][j]
                        behind += 1
                        continue
                    np.testing.assert_allclose(got2d[j], _aria_formula(want, params), atol=2e-3)
                    assert row[f"{side}_joints_valid"][j]
                if stream in hand["boxes_amodal"]:
                    np.testing.assert_allclose(row[f"{side}_bbox"], hand["boxes_amodal"][stream], atol=1e-3)
                else:  # no amodal box (a landmark behind the camera): the box of the valid 2D joints
                    uv = got2d[np.array(row[f"{side}_joints_valid"])]
                    np.testing.assert_allclose(row[f"{side}_bbox"], [*uv.min(0), *uv.max(0)], atol=1e-3)
                assert meta[side]["mano_thetas"] == (hand["mano_pose"]["thetas"] if "mano_pose" in hand else None)
                seen += 1
    assert seen > 20 and behind < seen


def test_the_counts_are_the_tars(real_sample):
    sample, out = real_sample
    observed = handdata.open(out).manifest["counts"]["observed"]
    want: dict[str, int] = {}
    for clip in ("train_aria/clip-000001", "train_quest3/clip-000002"):
        members = _tar(sample.root / f"{clip}.tar")
        for key in sorted({n.split(".")[0] for n in members if n[0].isdigit()}):
            cameras = json.loads(members[f"{key}.cameras.json"])
            hands = json.loads(members[f"{key}.hands.json"])
            crops = json.loads(members[f"{key}.hand_crops.json"])
            for stream in cameras:
                want[f"{stream}_frames"] = want.get(f"{stream}_frames", 0) + 1
                for side, hand in hands.items():
                    if hand is None:
                        continue
                    if stream not in crops.get(side, {}):
                        want[f"{stream}_hands_without_crop_camera"] = want.get(f"{stream}_hands_without_crop_camera", 0) + 1
                    if hand["visibilities_modeled"][stream] > 0:
                        want[f"{stream}_hands_umetrack"] = want.get(f"{stream}_hands_umetrack", 0) + 1
                        if "mano_pose" in hand:
                            want[f"{stream}_hands_mano"] = want.get(f"{stream}_hands_mano", 0) + 1
    assert {k: v for k, v in observed.items() if k[0].isdigit()} == want
    assert any("without_crop_camera" in k for k in want)  # frame 7 is beyond 6 frames: see the synthetic case


def test_one_row_per_frame_names_the_challenges_entries(real_sample):
    sample, out = real_sample
    rows = handdata.open(out).to_table(columns=["sequence", "frame", "camera", "meta"]).to_pylist()
    entries = {}
    for row in rows:
        meta = json.loads(row["meta"])
        if "hot3d_entry" in meta:
            assert (row["sequence"], row["frame"]) not in entries
            entries[(row["sequence"], row["frame"])] = (row["camera"], meta["hot3d_entry"])
    assert len(entries) == 12  # 6 frames x 2 clips
    for (clip, frame), (camera, sides) in entries.items():
        folder = "train_aria" if clip == "clip-000001" else "train_quest3"
        crops = json.loads(_tar(sample.root / folder / f"{clip}.tar")[f"{frame:06d}.hand_crops.json"])
        assert camera == ("214-1" if folder == "train_aria" else "1201-1")
        assert sorted(sides) == sorted(s for s, c in crops.items() if c)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("hot3d_synthetic") / "clips"
    return write_hot3d_sample(root, frames=10)


@pytest.mark.parametrize("options,cameras", [
    ({"streams": "rgb"}, {"214-1"}), ({"streams": "slam", "device": "aria"}, {"1201-1", "1201-2"}),
    ({"device": "quest3"}, {"1201-1", "1201-2"})])
def test_streams_and_devices(synthetic, tmp_path, options, cameras):
    convert("hot3d", synthetic.root, tmp_path / "out", hot3d.Options(**options), workers=1)
    table = handdata.open(tmp_path / "out").to_table(columns=["sequence", "camera"])
    assert set(table.column("camera").to_pylist()) == cameras
    devices = {"clip-000001": "aria", "clip-000002": "quest3"}
    want_devices = {"aria", "quest3"} if options.get("device", "all") == "all" else {options["device"]}
    if options.get("streams") == "rgb":
        want_devices = {"aria"}  # Quest 3 has no RGB stream
    assert {devices[s] for s in table.column("sequence").to_pylist()} == want_devices


def test_test_clips_have_frames_and_no_hands(synthetic, tmp_path):
    convert("hot3d", synthetic.root, tmp_path / "out", hot3d.Options(split="test"), workers=1)
    manifest = handdata.open(tmp_path / "out").manifest
    assert manifest["counts"]["frames"] == 10 * 3 and manifest["counts"]["right"]["valid"] == 0
    assert manifest["counts"]["left"]["valid"] == 0


def test_a_hand_out_of_a_streams_view_has_no_crop_camera(synthetic, tmp_path):
    convert("hot3d", synthetic.root, tmp_path / "out", workers=1)
    observed = handdata.open(tmp_path / "out").manifest["counts"]["observed"]
    assert observed["1201-2_hands_without_crop_camera"] == 2  # frame 7's left hand, in Aria's and Quest 3's right
    assert observed.get("214-1_hands_without_crop_camera", 0) <= 1


def _rewrite(tar: Path, change, extra: tuple = ()) -> None:
    """The tar with its regular members changed by `change` ({name: bytes} -> {name: bytes}), then `extra`
    (TarInfo, bytes or None) members appended."""
    members = change(_tar(tar))
    with tarfile.open(tar, "w") as out:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            out.addfile(info, io.BytesIO(data))
        for info, data in extra:
            out.addfile(info, None if data is None else io.BytesIO(data))


def _copy(synthetic, tmp_path) -> Path:
    root = tmp_path / "clips"
    shutil.copytree(synthetic.root, root)
    return root


@pytest.mark.parametrize("member,data,says", [
    ("000002.hands.json", b"{not json", "malformed JSON"),
    ("000002.cameras.json", b"[]", "expected {stream: camera}"),
    ("000002.hands.json", json.dumps({"left": {"umetrack_pose": {"joint_angles": [0.1] * 7,
                                                                 "T_world_from_wrist": None}}}).encode(), "joint_angles")])
def test_a_bad_member_is_named(synthetic, tmp_path, member, data, says):
    root = _copy(synthetic, tmp_path)
    tar = root / "train_aria" / "clip-000001.tar"
    _rewrite(tar, lambda m: {**m, member: data})
    with pytest.raises(HanddataError) as caught:
        convert("hot3d", root, tmp_path / "out", workers=1)
    assert str(tar) in str(caught.value) and member in str(caught.value) and says in str(caught.value)
    skipped = convert("hot3d", root, tmp_path / "skip", workers=1, on_error="skip")
    assert skipped.errors and skipped.manifest["counts"]["frames"] == 10 * 5 - 3  # that frame's 3 Aria rows
    # (the frame is left out in every stream; the other frames and the Quest 3 clip are converted)


def test_a_truncated_tar_is_named(synthetic, tmp_path):
    root = _copy(synthetic, tmp_path)
    tar = root / "train_quest3" / "clip-000002.tar"
    tar.write_bytes(tar.read_bytes()[:700])
    with pytest.raises(HanddataError) as caught:
        convert("hot3d", root, tmp_path / "out", workers=1)
    assert str(tar) in str(caught.value)


def test_links_and_foreign_members_are_never_read(synthetic, tmp_path):
    root = _copy(synthetic, tmp_path)
    tar = root / "train_aria" / "clip-000001.tar"
    link = tarfile.TarInfo("000000.image_9999-1.jpg")
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    evil = tarfile.TarInfo("../../outside.json")
    evil.size = 2
    _rewrite(tar, lambda members: members, extra=((link, None), (evil, b"{}")))
    summary = convert("hot3d", root, tmp_path / "out", workers=1)
    assert summary.manifest["counts"]["observed"]["tar_members_ignored"] == 2
    assert not (tmp_path / "outside.json").exists() and not (root.parent / "outside.json").exists()


def test_each_row_names_the_clip_splits_that_list_its_clip(synthetic, tmp_path):
    splits = json.loads((synthetic.root / "clip_splits.json").read_text())
    for split in ("train", "test"):
        convert("hot3d", synthetic.root, tmp_path / split, hot3d.Options(split=split), workers=1)
        for row in handdata.open(tmp_path / split).to_table(columns=["sequence", "meta"]).to_pylist():
            meta = json.loads(row["meta"])
            clip = int(row["sequence"].split("-")[1])
            device = {"aria": "Aria", "quest3": "Quest3"}[meta["device"]]
            assert meta["clip_splits"] == sorted(s for s, d in splits.items() if clip in d.get(device, []))
            assert meta["clip_splits"]  # every sample clip is listed
    root = _copy(synthetic, tmp_path)
    (root / "clip_splits.json").write_text(json.dumps({"train": {"Aria": ["one"]}}))
    with pytest.raises(HanddataError) as caught:
        convert("hot3d", root, tmp_path / "bad", workers=1)
    assert "clip_splits.json" in str(caught.value) and "integer clip ids" in str(caught.value)


def test_one_clip_id_in_two_device_folders_is_refused(synthetic, tmp_path):
    """clip-000002 under train_aria/ and train_quest3/: its sample ids (hot3d/<clip>/<stream>/<frame>) would repeat
    (the mono streams are on both devices)."""
    root = _copy(synthetic, tmp_path)
    shutil.copy(root / "train_quest3" / "clip-000002.tar", root / "train_aria" / "clip-000002.tar")
    with pytest.raises(HanddataError, match=r"train_quest3/clip-000002.tar: the clip id of "
                                            r"train_aria/clip-000002.tar too: one id is one recording"):
        convert("hot3d", root, tmp_path / "out", workers=1)
    summary = convert("hot3d", root, tmp_path / "skip", workers=1, on_error="skip")
    assert len(summary.errors) == 1 and summary.manifest["counts"]["frames"] == 10 * 3 + 10 * 2  # the two in train_aria/
    ids = handdata.open(tmp_path / "skip").to_table(columns=["sample_id"]).column("sample_id").to_pylist()
    assert len(ids) == len(set(ids))


def test_a_zero_quaternion_is_an_error_naming_its_member(synthetic, tmp_path):
    root = _copy(synthetic, tmp_path)
    tar = root / "train_aria" / "clip-000001.tar"

    def zero(members):
        cameras = json.loads(members["000004.cameras.json"])
        cameras["214-1"]["T_world_from_camera"]["quaternion_wxyz"] = [0.0, 0.0, 0.0, 0.0]
        return {**members, "000004.cameras.json": json.dumps(cameras).encode()}
    _rewrite(tar, zero)
    with pytest.raises(HanddataError, match=r"000004.cameras.json: 214-1: T_world_from_camera.quaternion_wxyz: "
                                            r"norm 0, expected 0.99 to 1.01"):
        convert("hot3d", root, tmp_path / "out", workers=1)
    convert("hot3d", root, tmp_path / "skip", workers=1, on_error="skip")
    for row in handdata.open(tmp_path / "skip", decode=False).to_table(columns=["meta"]).to_pylist():
        json.loads(row["meta"], parse_constant=lambda token: pytest.fail(f"{token} in meta: not JSON"))
