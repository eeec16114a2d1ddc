"""HOT3D's geometry on its real files (facebookresearch/hot3d data_loaders/tests/data_sample, through
HANDDATA_REAL): Fisheye624 against Project Aria's own implementation and the header's formula, its Newton
unprojection over every pixel of each real calibration, UmeTrack forward kinematics against hand_tracking_toolkit's,
rigid bones, and landmarks projected through the real headset trajectory into the real 2D hand boxes."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handdata.core import fisheye, umetrack

SEQUENCES = {"Aria": "P0003_c701bd11", "Quest3": "P0002_273c2819"}
ARIA_STREAMS = {"camera-rgb": "214-1", "camera-slam-left": "1201-1", "camera-slam-right": "1201-2"}
ARIA_SIZES = {"camera-rgb": (1408, 1408), "camera-slam-left": (640, 480), "camera-slam-right": (640, 480)}
# facebookresearch/hand_tracking_toolkit@ffb20d0 hand_models/umetrack_hand_model.py:105-146 (forward_kinematics,
# 20 landmarks) run out of tree on each sequence's first pose (torch, float64): tests/data/htt_umetrack_fk.json
HTT_FK = json.loads((Path(__file__).parent / "data" / "htt_umetrack_fk.json").read_text())


def _se3(t, q_wxyz) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]]).as_matrix()
    m[:3, 3] = t
    return m


def _folder(real_dir: Path, device: str) -> Path:
    return real_dir / "hot3d" / device / SEQUENCES[device]


def _cameras(real_dir: Path, device: str) -> dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]]:
    """stream id -> (T_device_camera, Fisheye624 parameters, (w, h)), from the sequence's own calibration files."""
    base = _folder(real_dir, device)
    if device == "Quest3":
        return {c["stream_id"]: (_se3(c["T_Device_Camera"]["translation_xyz"], c["T_Device_Camera"]["quaternion_wxyz"]),
                                 np.array(c["projectionParams"]), (c["imageWidth"], c["imageHeight"]))
                for c in json.loads((base / "camera_models.json").read_text())}
    line = json.loads((base / "mps" / "slam" / "online_calibration.jsonl").read_text().splitlines()[0])
    out = {}
    for c in line["CameraCalibrations"]:
        if c["Label"] in ARIA_STREAMS:
            t = c["T_Device_Camera"]
            q = t["UnitQuaternion"]
            out[ARIA_STREAMS[c["Label"]]] = (_se3(t["Translation"], [q[0], *q[1]]), np.array(c["Projection"]["Params"]),
                                             ARIA_SIZES[c["Label"]])
    return out


def _model(real_dir: Path, device: str) -> umetrack.HandModel:
    profile = json.loads((_folder(real_dir, device) / "umetrack_hand_user_profile.json").read_text())
    return umetrack.HandModel.from_json(profile["hand_model"])


def _poses(real_dir: Path, device: str) -> list[dict]:
    return [json.loads(line) for line in (_folder(real_dir, device) / "umetrack_hand_pose_trajectory.jsonl").open()]


def _hands(real_dir: Path, device: str, side: str):
    poses = [p for p in _poses(real_dir, device) if side in p["hand_poses"]]
    angles = np.array([p["hand_poses"][side]["joint_angles"] for p in poses])
    wrists = np.stack([_se3(p["hand_poses"][side]["wrist_xform"]["t_xyz"], p["hand_poses"][side]["wrist_xform"]["q_wxyz"])
                       for p in poses])
    return poses, angles, wrists


# ------------------------------------------------------------------------------------------------ Fisheye624


def _aria_formula(point, params) -> tuple[float, float]:
    """FisheyeRadTanThinPrism.h's projection, one point, written from its class comment (15 or 16 parameters)."""
    if len(params) == 15:
        fu = fv = params[0]
        cu, cv, rest = params[1], params[2], params[3:]
    else:
        fu, fv, cu, cv, rest = params[0], params[1], params[2], params[3], params[4:]
    k, (p0, p1), (s0, s1, s2, s3) = rest[:6], rest[6:8], rest[8:12]
    xr, yr = point[0] / point[2], point[1] / point[2]
    r = math.hypot(xr, yr)
    th = math.atan(r)
    th_radial = th * (1 + sum(k[i] * th ** (2 * i + 2) for i in range(6)))
    factor = th_radial / r if r > 0 else 1.0
    u, v = xr * factor, yr * factor
    rd2 = u * u + v * v
    ud = u + (2 * u * u + rd2) * p0 + 2 * u * v * p1 + s0 * rd2 + s1 * rd2 * rd2
    vd = v + (2 * v * v + rd2) * p1 + 2 * u * v * p0 + s2 * rd2 + s3 * rd2 * rd2
    return fu * ud + cu, fv * vd + cv


@pytest.mark.parametrize("device", sorted(SEQUENCES))
def test_fisheye624_projection_is_the_aria_formula(real_dir, device):
    rng = np.random.default_rng(0)
    points = rng.normal(0, 1, (500, 3))
    points[:, 2] = np.abs(points[:, 2]) + 0.05  # in front, up to ~87 degrees off axis
    for stream, (_, params, _) in _cameras(real_dir, device).items():
        want = np.array([_aria_formula(p, params) for p in points])
        np.testing.assert_allclose(fisheye.project(points, params), want, rtol=1e-12, atol=1e-8, err_msg=stream)
    assert np.isnan(fisheye.project(np.array([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0]]), params)).all()  # behind: none


@pytest.mark.parametrize("device", sorted(SEQUENCES))
def test_fisheye624_equals_projectaria_tools(real_dir, device):
    calibration = pytest.importorskip("projectaria_tools.core.calibration", reason="the aria extra (CI installs it)")
    from projectaria_tools.core.sophus import SE3

    rng = np.random.default_rng(1)
    for stream, (_, params, (w, h)) in _cameras(real_dir, device).items():
        # projectaria_tools' FISHEYE624 has one focal length (15 parameters); Quest 3's 16 have fx == fy
        single = params if len(params) == 15 else np.delete(params, 1)
        assert len(params) == 15 or params[0] == params[1]
        camera = calibration.CameraCalibration(stream, calibration.CameraModelType.FISHEYE624, single, SE3(), w, h,
                                               None, math.pi, "test")
        points = rng.normal(0, 1, (300, 3))
        points[:, 2] = np.abs(points[:, 2]) + 0.05
        theirs = np.array([camera.project_no_checks(p) for p in points])
        np.testing.assert_allclose(fisheye.project(points, params), theirs, rtol=1e-12, atol=1e-8, err_msg=stream)
        pixels = np.stack(np.meshgrid(np.arange(0, w, 37.0), np.arange(0, h, 29.0)), -1).reshape(-1, 2)
        ours = fisheye.unproject(pixels, params)
        theirs = np.array([camera.unproject_no_checks(p) for p in pixels])
        ok = np.isfinite(ours).all(1)
        rays = lambda a: a / np.linalg.norm(a, axis=1, keepdims=True)  # noqa: E731
        np.testing.assert_allclose(rays(ours[ok]), rays(theirs[ok]), rtol=0, atol=1e-9, err_msg=stream)


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
@pytest.mark.parametrize("device", sorted(SEQUENCES))
def test_fisheye624_round_trip_over_every_pixel(real_dir, device):
    """Every pixel of each real calibration: unproject then project within 1e-6 px. The pixels no forward ray
    reaches (beyond 90 degrees: the sensor's corners, outside the lens image) are NaN, and only there."""
    for stream, (_, params, (w, h)) in _cameras(real_dir, device).items():
        pixels = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), -1).reshape(-1, 2)
        rays = fisheye.unproject(pixels, params)
        ok = np.isfinite(rays).all(1)
        error = np.linalg.norm(fisheye.project(rays[ok], params) - pixels[ok], axis=1)
        assert error.max() < 1e-6, (stream, error.max())
        assert ok.mean() > 0.94, (stream, ok.mean())  # Aria SLAM 98%, Quest 3 94.5%, Aria RGB 100%
        if not ok.all():  # what is left out lies beyond the image of the 90-degree cone
            turn = np.linspace(0, 2 * np.pi, 720, endpoint=False)
            edge = fisheye.project(np.stack([np.cos(turn), np.sin(turn), np.full_like(turn, 1e-4)], -1), params)
            centre = fisheye.split_params(params)[1]
            nearest_edge = np.linalg.norm(edge - centre, axis=1).min()
            assert np.linalg.norm(pixels[~ok] - centre, axis=1).min() > nearest_edge - 1, stream


# ------------------------------------------------------------------------------------------------ UmeTrack


@pytest.mark.parametrize("device", sorted(SEQUENCES))
def test_umetrack_landmarks_equal_the_toolkit(real_dir, device):
    model = _model(real_dir, device)
    first = _poses(real_dir, device)[0]
    for side in ("0", "1"):
        pose = first["hand_poses"][side]
        wrist = _se3(pose["wrist_xform"]["t_xyz"], pose["wrist_xform"]["q_wxyz"])
        ours = umetrack.landmarks(model, np.array([pose["joint_angles"]]), wrist[None], np.array([side == "1"]))[0]
        reference = HTT_FK[f"{device}/{side}"]
        assert reference["t_ns"] == first["timestamp_ns"]
        np.testing.assert_allclose(ours[:20], reference["landmarks20"], rtol=0, atol=2e-8)  # the file: 1e-9 m
        np.testing.assert_allclose(ours[20], reference["landmarks21_palm"], rtol=0, atol=2e-8)


def test_rest_pose_gives_the_rest_landmarks(real_dir):
    model = _model(real_dir, "Aria")
    rest = umetrack.landmarks(model, np.zeros((1, 22)), np.eye(4)[None], np.array([False]))[0]
    np.testing.assert_allclose(rest, model.landmark_rest, atol=1e-8)
    mirrored = umetrack.landmarks(model, np.zeros((1, 22)), np.eye(4)[None], np.array([True]))[0]
    np.testing.assert_allclose(mirrored, model.landmark_rest * [-1, 1, 1], atol=1e-8)  # a right hand: X mirrored


CHAINS = [(5, 6, 7, 0), (5, 8, 9, 10, 1), (5, 11, 12, 13, 2), (5, 14, 15, 16, 3), (5, 17, 18, 19, 4)]


@pytest.mark.parametrize("device", sorted(SEQUENCES))
def test_bones_keep_the_models_rest_lengths(real_dir, device):
    """Every landmark segment that one bone carries keeps its rest length (1e-6 m) on every real pose. The segment
    wrist -> thumb MCP spans the thumb's two base joints (rotation centres 0 and 1, 30 mm apart), so it is not
    rigid in the toolkit's FK either (up to 10 mm here); its rigid part, joint 1's centre -> MCP, is checked."""
    model = _model(real_dir, device)
    rest = model.landmark_rest
    for side in ("0", "1"):
        poses, angles, wrists = _hands(real_dir, device, side)
        points = umetrack.landmarks(model, angles, wrists, np.full(len(angles), side == "1"))
        for chain in CHAINS:
            for a, b in zip(chain[:-1], chain[1:]):
                if (a, b) == (5, 6):
                    continue
                lengths = np.linalg.norm(points[:, a] - points[:, b], axis=1)
                np.testing.assert_allclose(lengths, np.linalg.norm(rest[a] - rest[b]), rtol=0, atol=1e-6)
        # thumb: joint 1's centre carried by the wrist and joint 0 (an independent Rodrigues, scipy's)
        mirror = np.diag([-1.0, 1, 1]) if side == "1" else np.eye(3)
        r0, r1 = model.rest_positions[0], model.rest_positions[1]
        for i in range(len(angles)):
            turn = Rotation.from_rotvec(model.rotation_axes[0] * angles[i, 0]).as_matrix()
            centre = wrists[i, :3, :3] @ mirror @ (turn @ (r1 - r0) + r0) + wrists[i, :3, 3]
            assert abs(np.linalg.norm(points[i, 6] - centre) - np.linalg.norm(rest[6] - r1)) < 1e-6


@pytest.mark.parametrize("device", sorted(SEQUENCES))
def test_landmarks_fall_in_the_real_2d_boxes(real_dir, device):
    """UmeTrack FK, world -> device (headset_trajectory.csv) -> camera (the sequence's calibration) -> Fisheye624,
    against box2d_hands.csv of the same timestamp and stream: Aria 99.5% of the landmarks inside, at most 1.4 px
    outside; Quest 3 all inside."""
    base = _folder(real_dir, device)
    model, cameras = _model(real_dir, device), _cameras(real_dir, device)
    poses = {p["timestamp_ns"]: p["hand_poses"] for p in _poses(real_dir, device)}
    headset = {int(r["timestamp[ns]"]): _se3([float(r[f"t_wo_{a}[m]"]) for a in "xyz"],
                                             [float(r[f"q_wo_{a}"]) for a in "wxyz"])
               for r in csv.DictReader((base / "headset_trajectory.csv").open())}
    inside, worst, boxes, empty = [], 0.0, 0, 0
    for row in csv.DictReader((base / "box2d_hands.csv").open()):
        t, side = int(row["timestamp[ns]"]), row["hand_index"]
        if not row["x_min[pixel]"]:
            empty += 1  # the hand is not in this stream's image
            continue
        pose = poses[t][side]
        world = umetrack.landmarks(model, np.array([pose["joint_angles"]]),
                                   _se3(pose["wrist_xform"]["t_xyz"], pose["wrist_xform"]["q_wxyz"])[None],
                                   np.array([side == "1"]))[0]
        device_from_camera, params, _ = cameras[row["stream_id"]]
        camera_from_world = np.linalg.inv(headset[t] @ device_from_camera)
        uv = fisheye.project(world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3], params)
        x0, x1, y0, y1 = (float(row[k]) for k in ("x_min[pixel]", "x_max[pixel]", "y_min[pixel]", "y_max[pixel]"))
        outside = np.maximum.reduce([x0 - 0.5 - uv[:, 0], uv[:, 0] - x1 - 0.5, y0 - 0.5 - uv[:, 1], uv[:, 1] - y1 - 0.5,
                                     np.zeros(21)])
        inside.append((outside == 0).mean())
        worst = max(worst, float(outside.max()))
        boxes += 1
    assert boxes > 50
    assert np.mean(inside) > (0.99 if device == "Aria" else 0.999) and worst < 2.0, (np.mean(inside), worst)
