"""Writes a small HOT3D-Clips tree in the release's layout: `{train,test}_{aria,quest3}/clip-<6 digits>.tar` and
`clip_splits.json` (formats/hot3d_hint.md §1.3; facebookresearch/hot3d hot3d/clips/README.md:13-120).

Each tar holds, per frame `<6 digits>`: `image_<stream>.jpg` (Aria: 214-1 RGB, 1201-1 and 1201-2 mono; Quest 3 the
two mono), `cameras.json` (calibration + T_world_from_camera per stream), `hands.json` (UmeTrack pose, MANO pose,
amodal boxes and visibilities per stream; absent in test clips), `hand_crops.json` (a crop camera per stream where a
hand's visibility > 0.1), `info.json`; and `__hand_shapes.json__` (MANO betas and the UmeTrack hand model, mm). The
images show each hand's landmarks drawn through the camera's Fisheye624 model, so a wrong projection is visible.
Hands are UmeTrack poses of `hand_model` (default: a synthetic hand in UmeTrack's format; tests pass the real
profile) seen by `cameras` (default: synthetic Fisheye624 calibrations; tests pass the real ones). Variants real
clips have: a hand absent in a frame, a frame without MANO, the README's 4x4 `wrist_xform` instead of the toolkit's
`T_world_from_wrist` (clip 2), a hand far to the left (frame 7: out of some streams' view, without their crop
cameras), and `__hand_shapes.json__` first in one tar and last in another.
"""

from __future__ import annotations

import io
import json
import math
import tarfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import fisheye, linalg, umetrack

STREAMS = {"aria": ("214-1", "1201-1", "1201-2"), "quest3": ("1201-1", "1201-2")}
LABELS = {"214-1": "camera-rgb", "1201-1": "camera-slam-left", "1201-2": "camera-slam-right"}
K6 = [0.02, -0.03, 0.01, -0.004, 0.0005, 0.0]  # a mild fisheye: radial k0..k5
SYNTHETIC_CAMERAS = {  # stream -> (Fisheye624 parameters, (w, h), yaw of the camera about +y in degrees)
    ("aria", "214-1"): ([300.0, 352.0, 352.0, *K6, 1e-4, -2e-4, 1e-4, 0, -1e-4, 0], (704, 704), 0.0),
    ("aria", "1201-1"): ([241.0, 320.0, 240.0, *K6, 0, 0, 0, 0, 0, 0], (640, 480), -30.0),
    ("aria", "1201-2"): ([241.0, 320.0, 240.0, *K6, 0, 0, 0, 0, 0, 0], (640, 480), 30.0),
    ("quest3", "1201-1"): ([250.0, 250.0, 320.0, 256.0, *K6, 0, 0, 0, 0, 0, 0], (640, 512), -25.0),
    ("quest3", "1201-2"): ([250.0, 250.0, 320.0, 256.0, *K6, 0, 0, 0, 0, 0, 0], (640, 512), 25.0),
}
BONES = [(5, 6), (6, 7), (7, 0)] + [(5, a) for a in (8, 11, 14, 17)] + [
    (a + k, a + k + 1) for a in (8, 11, 14, 17) for k in (0, 1)] + [(10, 1), (13, 2), (16, 3), (19, 4)]


@dataclass
class Hot3DSample:
    root: Path
    clips: dict[str, dict] = field(default_factory=dict)  # "train_aria/clip-000001" -> {"frames", "device", ...}


def synthetic_hand_model() -> dict:
    """An UmeTrack-format left hand (mm, the keys hand_tracking_toolkit's UmeTrackHandModelData requires, mesh
    left out): fingers along +x, spread along z, palm normal +y."""
    bases = {"index": (96, -5, 24), "middle": (96, -3, 2), "ring": (89, -7, -17), "pinky": (78, -14, -35)}
    lengths = {"index": (38, 24, 22), "middle": (42, 27, 23), "ring": (37, 26, 23), "pinky": (29, 19, 20)}
    thumb = np.array([(20, -12, 10), (36, -19, 28), (59, -34, 45), (83, -44, 67), (97, -51, 86)], float)
    thumb_axes = [(0.9, 0.45, 0.0), (-0.5, 0.25, 0.8), (0.5, 0.85, -0.1), (0.4, 0.9, 0.0)]
    rest, axes, fingers = [], [], {}
    for j in range(4):
        rest.append(thumb[j])
        axes.append(np.array(thumb_axes[j]) / linalg.norm(np.array(thumb_axes[j])))
    for name in ("index", "middle", "ring", "pinky"):
        base = np.array(bases[name], float)
        points = [base, base + (lengths[name][0], -2, 0)]
        points.append(points[-1] + (lengths[name][1], -2, 0))
        points.append(points[-1] + (lengths[name][2], -2, 0))  # the tip
        fingers[name] = points
        rest += [base, base, points[1], points[2]]
        axes += [np.array([0.0, -1, 0]), np.array([0.0, 0, -1]), np.array([0.0, 0, -1]), np.array([0.0, 0, -1])]
    rest += [np.zeros(3), np.zeros(3)]
    axes += [np.array([0.0, 1, 0]), np.array([0.0, 0, 1])]
    landmarks = [thumb[4], *(fingers[n][3] for n in ("index", "middle", "ring", "pinky")), np.zeros(3), thumb[2],
                 thumb[3]]
    bones = [[4] * 3, [7] * 3, [10] * 3, [13] * 3, [16] * 3, [1] * 3, [2] * 3, [3] * 3]
    for f, name in enumerate(("index", "middle", "ring", "pinky")):
        landmarks += [fingers[name][0], fingers[name][1], fingers[name][2]]
        bones += [[1] * 3, [5 + 3 * f] * 3, [6 + 3 * f] * 3]
    landmarks.append(np.array([82.0, -21, 4]))
    bones.append([1, 8, 5])
    weights = [[1.0, 0, 0]] * 20 + [[0.9, 0.06, 0.04]]
    none = 255.0  # the toolkit's "no joint" in the topology arrays
    topology = {"joint_frame_index": [], "joint_parent": [], "joint_first_child": [], "joint_next_sibling": []}
    for f in range(5):  # each digit a chain of 4 joints; joints 20 and 21 belong to the wrist
        topology["joint_frame_index"] += [none, 2.0 + 3 * f, 3.0 + 3 * f, 4.0 + 3 * f]
        topology["joint_parent"] += [none, 4.0 * f, 4.0 * f + 1, 4.0 * f + 2]
        topology["joint_first_child"] += [4.0 * f + 1, 4.0 * f + 2, 4.0 * f + 3, none]
        topology["joint_next_sibling"] += [4.0 * f + 4, none, none, none]
    for key, (a, b) in {"joint_frame_index": (none, 0.0), "joint_parent": (none, 20.0),
                        "joint_first_child": (21.0, none), "joint_next_sibling": (none, none)}.items():
        topology[key] += [a, b]
    return {"joint_rotation_axes": np.array(axes).tolist(), "joint_rest_positions": np.array(rest).tolist(),
            **topology, "landmark_rest_positions": np.array(landmarks).tolist(), "landmark_rest_bone_indices": bones,
            "landmark_rest_bone_weights": weights, "hand_scale": 1.0, "joint_limits": [[-0.6, 1.6]] * 22}


def _rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Extrinsic rotations about y, then x, then z (degrees): R = Rz(roll) Rx(pitch) Ry(yaw)."""
    (cy, sy), (cx, sx), (cz, sz) = ((math.cos(math.radians(a)), math.sin(math.radians(a)))
                                    for a in (yaw_deg, pitch_deg, roll_deg))
    about_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    about_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    about_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return linalg.matmul(about_z, linalg.matmul(about_x, about_y))


def _pose_json(matrix: np.ndarray) -> dict:
    """{quaternion_wxyz, translation_xyz} of a 4 x 4 (Shepperd's method: from the largest of the trace and the
    diagonal, the quaternion's sign as it falls, not normalised to w >= 0)."""
    m = np.asarray(matrix, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    q = np.empty(4)  # x, y, z, w
    i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2], trace]))
    if i == 3:
        q[:] = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], 1 + trace
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i], q[j], q[k], q[3] = 1 - trace + 2 * m[i, i], m[j, i] + m[i, j], m[k, i] + m[i, k], m[k, j] - m[j, k]
    x, y, z, w = q / linalg.norm(q)
    return {"quaternion_wxyz": [float(w), float(x), float(y), float(z)], "translation_xyz": m[:3, 3].tolist()}


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_from_crop_camera: at `centre`, +z towards `target`, +y as close to world +y (down) as it goes."""
    z = (target - centre) / linalg.norm(target - centre)
    x = np.cross([0.0, 1, 0], z)
    x /= linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    out[:3, 3] = centre
    return out


def write_hot3d_sample(root: str | Path, *, frames: int = 12, seed: int = 0, hand_model: dict | None = None,
                       cameras: dict | None = None, clips: tuple = (("train", "aria", 1), ("train", "quest3", 2),
                                                                     ("test", "aria", 3))) -> Hot3DSample:
    """`cameras`: {(device, stream): (parameters, (w, h), T_device_from_camera 4x4 or yaw degrees)}."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    model_json = hand_model or synthetic_hand_model()
    model = umetrack.HandModel.from_json(model_json)
    sample = Hot3DSample(root)
    splits: dict = {"train": {"Aria": [], "Quest3": []}, "test_ht_pose": {"Aria": [], "Quest3": []}}
    for split, device, clip_id in clips:
        name = f"clip-{clip_id:06d}"
        folder = root / f"{split}_{device}"
        folder.mkdir(parents=True, exist_ok=True)
        splits["train" if split == "train" else "test_ht_pose"][{"aria": "Aria", "quest3": "Quest3"}[device]].append(clip_id)
        rigs = {}
        for stream in STREAMS[device]:
            params, size, mount = (cameras or SYNTHETIC_CAMERAS)[(device, stream)] if cameras is None or \
                (device, stream) in cameras else SYNTHETIC_CAMERAS[(device, stream)]
            device_from_camera = np.asarray(mount, float) if np.ndim(mount) == 2 else np.eye(4)
            if np.ndim(mount) == 0:
                device_from_camera[:3, :3] = _rotation(float(mount))
                device_from_camera[:3, 3] = [0.05 * np.sign(float(mount)), 0, 0]
            rigs[stream] = (list(map(float, params)), size, device_from_camera)
        members: list[tuple[str, bytes]] = []
        truth = {}
        for frame in range(frames):
            world_from_device = np.eye(4)
            world_from_device[:3, :3] = _rotation(2.0 * np.sin(frame / 5), 1.5 * np.cos(frame / 7))
            world_from_device[:3, 3] = [0.002 * frame, 0.0, 0.001 * frame]
            hands, crops, poses = {}, {}, {}
            for side, x, yaw in (("left", -0.08, -90.0), ("right", 0.08, 90.0)):
                if split == "train" and frame == 3 and side == "left":
                    hands[side] = None  # the hand is not annotated in this frame
                    continue
                wrist = np.eye(4)
                wrist[:3, :3] = _rotation(yaw + rng.normal(0, 8), rng.normal(55, 5), rng.normal(0, 8))  # fingers up
                place = [x if (frame, side) != (7, "left") else -0.5, 0.12 + rng.normal(0, 0.01), 0.25]
                wrist[:3, 3] = linalg.transform(world_from_device, np.array([place]))[0]  # frame 7: left far out
                angles = np.concatenate([rng.uniform(-0.1, 0.6, 20), [0.0, 0.0]])
                world = umetrack.landmarks(model, angles[None], wrist[None], np.array([side == "right"]))[0]
                pose = {"joint_angles": angles.tolist()}
                if clip_id == 2:
                    pose["wrist_xform"] = wrist.tolist()  # the clips README's 4x4 form
                else:
                    pose["T_world_from_wrist"] = _pose_json(wrist)
                entry = {"umetrack_pose": pose, "boxes_amodal": {}, "visibilities_modeled": {}}
                if not (frame == 5 and side == "right"):  # MANO fitting failed in this frame
                    entry["mano_pose"] = {"thetas": rng.normal(0, 0.5, 15).tolist(),
                                          "wrist_xform": [*rng.normal(0, 1, 3).tolist(), *wrist[:3, 3].tolist()]}
                crops[side] = {}
                for stream, (params, (w, h), device_from_camera) in rigs.items():
                    world_from_camera = linalg.matmul(world_from_device, device_from_camera)
                    points = linalg.transform(linalg.rigid_inverse(world_from_camera), world)
                    uv = fisheye.project(points, params)
                    seen = np.isfinite(uv).all(1) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & \
                        (uv[:, 1] < h - 0.5)
                    visibility = float(seen.mean())
                    entry["visibilities_modeled"][stream] = visibility
                    if np.isfinite(uv).all():
                        entry["boxes_amodal"][stream] = [*uv.min(0).tolist(), *uv.max(0).tolist()]
                    if visibility > 0.1:
                        look = _look_at(world_from_camera[:3, 3], world.mean(0))
                        local = linalg.transform(linalg.rigid_inverse(look), world)
                        fov = 2 * float(linalg.arctan(np.abs(local[:, :2] / local[:, 2:]).max())) * 1.1
                        crops[side][stream] = {"T_world_from_crop_camera": _pose_json(look), "crop_camera_fov": float(fov)}
                hands[side] = entry
                poses[side] = world
            cameras_json = {stream: {"calibration": {
                "label": LABELS[stream], "stream_id": stream, "serial_number": f"sample-{stream}", "image_width": w,
                "image_height": h, "projection_model_type": "CameraModelType.FISHEYE624", "projection_params": params,
                "T_device_from_camera": _pose_json(device_from_camera), "max_solid_angle": 1.48},
                "T_world_from_camera": _pose_json(linalg.matmul(world_from_device, device_from_camera))}
                for stream, (params, (w, h), device_from_camera) in rigs.items()}
            key = f"{frame:06d}"
            timestamp = 56752108188860 + frame * 33_333_333
            members.append((f"{key}.cameras.json", json.dumps(cameras_json).encode()))
            members.append((f"{key}.hand_crops.json", json.dumps(crops).encode()))
            if split == "train":
                members.append((f"{key}.hands.json", json.dumps(hands).encode()))
            for stream, (params, (w, h), device_from_camera) in rigs.items():
                members.append((f"{key}.image_{stream}.jpg", _image(poses, linalg.matmul(world_from_device, device_from_camera),
                                                                   params, (w, h), stream == "214-1")))
            members.append((f"{key}.info.json", json.dumps({"device": {"aria": "Aria", "quest3": "Quest3"}[device],
                                                           "image_timestamps_ns": {s: timestamp for s in rigs}}).encode()))
            members.append((f"{key}.objects.json", b"{}"))
            truth[frame] = {"world": poses, "hands": hands, "crops": crops, "cameras": cameras_json}
        shapes = json.dumps({"mano": rng.normal(0, 1, 10).tolist(), "umetrack": model_json}).encode()
        if split == "test" and device == "aria":
            members.append(("__hand_shapes.json__", shapes))
        else:
            members.insert(0, ("__hand_shapes.json__", shapes))
        _write_tar(folder / f"{name}.tar", members)
        sample.clips[f"{split}_{device}/{name}"] = {"frames": frames, "device": device, "truth": truth}
    (root / "clip_splits.json").write_text(json.dumps(splits))
    return sample


def _image(world_points: dict, world_from_camera: np.ndarray, params, size, colour: bool) -> bytes:
    w, h = size
    image = np.full((h, w, 3) if colour else (h, w), 70, np.uint8)
    camera_from_world = linalg.rigid_inverse(world_from_camera)
    for points in world_points.values():
        uv = fisheye.project(linalg.transform(camera_from_world, points), params)
        for a, b in BONES:
            if np.isfinite(uv[[a, b]]).all():
                cv2.line(image, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)),
                         (210, 230, 250) if colour else 230, 2)
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def _write_tar(path: Path, members: list[tuple[str, bytes]]) -> None:
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(data), 1_700_000_000, 0o644
            tar.addfile(info, io.BytesIO(data))
