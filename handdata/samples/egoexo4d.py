"""Writes a tiny Ego-Exo4D hand-pose tree in the release's layout, with the baseline's processed output beside it.

Layout (formats/assemblyhands_egoexo4d_h2o.md §2): takes.json, annotations/splits.json,
annotations/ego_pose/val/camera_pose/<uid>.json (take A in the current layout, take B in the pre-2024 one),
annotations/ego_pose/val/hand/annotation/<uid>.json (raw: world frame, num_views_for_3d, Aria and exo 2D), and,
under the processed folder, annotation/manual/ego_pose_gt_anno_val_public.json (bare NaN tokens, `[]` for an
absent hand, the wrist always present) and image/undistorted/val/<take_name>/<frame:06d>.jpg (512x512, one missing).

The hands are built in the Aria camera frame (the truth, kept in `EgoExoSample.truth`) and written to the raw files
in world coordinates. What the processed file holds is what the baseline's rules make of the raw file, stated here
per planted case rather than computed:
  A/0   right pinky tip 5x further along its finger, its 2D where that projects: a bone too long -> invalid
  A/3   no left hand in annotation3D -> left []
  A/6   right index_2 triangulated from 2 views (manual needs 3) -> invalid; left ring tip's 2D 40 px off -> invalid
  A/9   its image is missing (frame counted, no row)
  B/0   right wrist without a 2D annotation: still valid (the wrist is exempt from the 2D test)
  B/3   left hand with 8 annotated joints (< 10) -> left []
  B/6   annotation3D empty -> not in the processed file
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import linalg
from handdata.core.joints import MANO21_NAMES, OPENPOSE21_NAMES, SKELETON_EDGES
from handdata.samples.arctic import canonical_hand

K = np.array([[150.0, 0.0, 255.5], [0.0, 150.0, 255.5], [0.0, 0.0, 1.0]])  # the undistorted 512x512 Aria camera
SIZE = 512
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
NAMES = ("wrist", *(f"{finger}_{k}" for finger in FINGERS for k in (1, 2, 3, 4)))  # OpenPose order
TAKES = {  # uid: (take_name, aria camera, camera_pose layout, frames)
    "3c5b2f1a-0000-4000-8000-00000000000a": ("cmu_bike01_2", "aria01", "current", (0, 3, 6, 9)),
    "7d1e9c2b-0000-4000-8000-00000000000b": ("unc_music_04-26-23_02_5", "aria02", "per_frame", (0, 3, 6)),
}
OTHER_TAKE = ("9f00aa11-0000-4000-8000-00000000000c", "iiith_cooking_23_1")  # in takes.json, in train, not annotated


@dataclass
class EgoExoSample:
    root: Path
    processed: Path
    truth: dict = field(default_factory=dict)  # (take_name, frame) -> {side: (21, 3) OpenPose, camera frame, or None}
    valid: dict = field(default_factory=dict)  # (take_name, frame) -> {side: (21,) bool as the baseline makes it}
    uids: dict = field(default_factory=dict)  # take_name -> uid
    missing_image: tuple = ("cmu_bike01_2", 9)


def _hand(side: str, rng: np.random.Generator) -> np.ndarray:
    """An OpenPose-order hand in the Aria camera frame (m), tilted to face the camera."""
    mano = canonical_hand(side)
    openpose = np.stack([mano[MANO21_NAMES.index(name)] for name in OPENPOSE21_NAMES])
    angle = rng.normal(0, 0.2)
    c, s = np.cos(angle), np.sin(angle)
    rotation = linalg.matmul(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]))
    base = np.array([0.09 if side == "right" else -0.1, 0.12, 0.42]) + rng.normal(0, 0.01, 3)
    return linalg.transform(rotation, openpose) + base  # core/linalg.py: no BLAS in what is written


def _pose(rng: np.random.Generator) -> np.ndarray:
    """A 3x4 world -> camera (m): a random rotation and translation."""
    rotation = cv2.Rodrigues(rng.normal(0, 0.6, 3))[0]
    return np.hstack([rotation, rng.normal(0, 1.0, (3, 1))])


def write_egoexo4d_sample(root: str | Path, processed: str | Path | None = None, raw: bool = True,
                          seed: int = 0) -> EgoExoSample:
    """ROOT (the download) and the processed folder (default: ROOT itself, as the baseline's --gt_output_dir)."""
    root = Path(root)
    processed = Path(processed) if processed is not None else root
    rng = np.random.default_rng(seed)
    sample = EgoExoSample(root, processed)
    ego_pose = root / "annotations" / "ego_pose" / "val"
    for folder in (ego_pose / "camera_pose", ego_pose / "hand" / "annotation", processed / "annotation" / "manual"):
        folder.mkdir(parents=True, exist_ok=True)
    takes, gt = [], {}
    for uid, (name, aria, layout, frames) in TAKES.items():
        sample.uids[name] = uid
        takes.append(_take_record(uid, name, aria))
        camera_pose, annotation, gt[uid] = {"metadata": {"take_uid": uid, "take_name": name}}, {}, {}
        (processed / "image" / "undistorted" / "val" / name).mkdir(parents=True, exist_ok=True)
        for frame in frames:
            E = _pose(rng)
            if layout == "current":
                camera_pose.setdefault(aria, {"camera_intrinsics": K.tolist(), "camera_extrinsics": {}})
                camera_pose[aria]["camera_extrinsics"][str(frame)] = E.tolist()
            else:
                camera_pose[str(frame)] = {"metadata": {"frame_number": frame},
                                           aria: {"camera_intrinsics": K.tolist(), "camera_extrinsics": E.tolist()},
                                           "cam01": {"camera_intrinsics": np.eye(3).tolist(),
                                                     "camera_extrinsics": np.eye(3, 4).tolist()}}
            truth = {side: _hand(side, rng) for side in ("right", "left")}
            entry, valid, hands_2d = _frame(name, frame, truth, E, aria, rng)
            annotation[str(frame)] = [entry]
            sample.truth[(name, frame)] = {s: (truth[s] if valid[s] is not None else None) for s in truth}
            sample.valid[(name, frame)] = valid
            if any(v is not None for v in valid.values()):
                gt[uid][str(frame)] = _processed_frame(uid, name, frame, truth, valid, hands_2d)
            if (name, frame) != sample.missing_image:
                _write_image(processed / "image" / "undistorted" / "val" / name / f"{frame:06d}.jpg",
                             [truth[s] for s in truth if valid[s] is not None])
        (ego_pose / "camera_pose" / f"{uid}.json").write_text(json.dumps(camera_pose))
        if raw:
            (ego_pose / "hand" / "annotation" / f"{uid}.json").write_text(json.dumps(annotation))
    takes.append(_take_record(OTHER_TAKE[0], OTHER_TAKE[1], "aria01"))
    (root / "takes.json").write_text(json.dumps(takes, indent=1))
    val = list(TAKES)
    (root / "annotations" / "splits.json").write_text(json.dumps({
        "split_to_take_uids": {"train": [OTHER_TAKE[0]], "val": val, "test": []},
        "take_uid_to_benchmark": {uid: ["ego_pose", "keystep"] for uid in [*val, OTHER_TAKE[0]]}}))
    gt_file = processed / "annotation" / "manual" / "ego_pose_gt_anno_val_public.json"
    gt_file.write_text(json.dumps(gt))  # json.dumps writes NaN as the bare token NaN, as the baseline's file has it
    return sample


def _take_record(uid: str, name: str, aria: str) -> dict:
    return {"take_uid": uid, "take_name": name, "root_dir": f"takes/{name}", "scenario_name": "Bike Repair",
            "capture": {"capture_name": name.rsplit("_", 1)[0], "cameras": [
                {"cam_id": aria, "is_ego": True, "device_type": "aria"},
                {"cam_id": "cam01", "is_ego": False, "device_type": "gopro"},
                {"cam_id": "cam02", "is_ego": False, "device_type": "gopro"}]},
            "frame_aligned_videos": {aria: {"rgb": {"relative_path": f"frame_aligned_videos/{aria}_214-1.mp4"}},
                                     "cam01": {"0": {"relative_path": "frame_aligned_videos/cam01.mp4"}}}}


def _frame(name: str, frame: int, truth: dict, E: np.ndarray, aria: str, rng):
    """The raw annotation entry of a frame and, per side, the valid joints the baseline would keep (None: absent)."""
    R, t = E[:, :3], E[:, 3]
    a3d, a2d, exo = {}, {}, {}
    valid: dict = {}
    hands_2d = {}
    for side, joints in truth.items():
        uv = linalg.transform(K, joints)[:, :2] / joints[:, 2:]
        annotated = np.ones(21, bool)
        views = np.full(21, 4)
        written = joints.copy()
        uv_written = uv + rng.uniform(-2, 2, uv.shape)
        ok = np.ones(21, bool)
        if name == "cmu_bike01_2" and frame == 0 and side == "right":
            written[20] = joints[19] + 5 * (joints[20] - joints[19])  # the last bone 5x longer (> 8 cm), annotated
            uv_written[20] = linalg.transform(K, written[20:21])[0, :2] / written[20][2] + rng.uniform(-2, 2, 2)  # where it projects
            ok[20] = False
        if name == "cmu_bike01_2" and frame == 3 and side == "left":
            annotated[:] = False
        if name == "cmu_bike01_2" and frame == 6:
            if side == "right":
                views[6] = 2
                ok[6] = False
            else:
                uv_written[16] += (40.0, 0.0)
                ok[16] = False
        if name == "unc_music_04-26-23_02_5" and frame == 3 and side == "left":
            annotated[8:] = False
        if name == "unc_music_04-26-23_02_5" and frame == 6:
            annotated[:] = False
        world = linalg.transform(R.T, written - t)  # camera -> world: X_w = R^T (X_c - t)
        missing_2d_wrist = name == "unc_music_04-26-23_02_5" and frame == 0 and side == "right"
        for j, joint in enumerate(NAMES):
            key = f"{side}_{joint}"
            if annotated[j]:
                a3d[key] = {"x": world[j, 0], "y": world[j, 1], "z": world[j, 2], "num_views_for_3d": int(views[j])}
            if not (missing_2d_wrist and j == 0) and annotated[j]:
                a2d[key] = {"x": uv_written[j, 0], "y": uv_written[j, 1], "placement": "manual"}
                exo[key] = {"x": 1000.0 + j, "y": 500.0, "placement": "auto"}
        present = (annotated & ok).sum() >= 10
        valid[side] = (annotated & ok) if present else None
        uv_2d = np.where(annotated[:, None], uv_written, np.nan)
        if missing_2d_wrist:
            uv_2d[0] = np.nan
        hands_2d[side] = uv_2d
    return {"annotation3D": a3d, "annotation2D": {aria: a2d, "cam01": exo}}, valid, hands_2d


def _processed_frame(uid: str, name: str, frame: int, truth: dict, valid: dict, hands_2d: dict) -> dict:
    """The baseline's output for the frame: camera-frame 3D with NaN where invalid and the wrist restored, the
    annotated 2D, the padded box of the valid projections, the flags; [] for an absent hand."""
    entry = {}
    for side in ("right", "left"):
        if valid[side] is None:
            entry.update({f"{side}_hand_{k}": [] for k in ("3d", "2d", "bbox", "valid_3d")})
            continue
        j3 = np.where(valid[side][:, None], truth[side], np.nan)
        j3[0] = truth[side][0]
        uv = linalg.transform(K, truth[side])[:, :2] / truth[side][:, 2:]
        box = np.clip([*(uv[valid[side]].min(0) - 20), *(uv[valid[side]].max(0) + 20)], 0, SIZE - 1)
        entry.update({f"{side}_hand_3d": j3.tolist(), f"{side}_hand_2d": hands_2d[side].tolist(),
                      f"{side}_hand_bbox": box.tolist(), f"{side}_hand_valid_3d": valid[side].tolist()})
    entry["metadata"] = {"take_uid": uid, "take_name": name, "frame_number": frame}
    return entry


def _write_image(path: Path, hands: list) -> None:
    image = np.full((SIZE, SIZE, 3), 60, np.uint8)
    for joints in hands:
        uv = linalg.transform(K, joints)[:, :2] / joints[:, 2:]
        mano = np.stack([uv[OPENPOSE21_NAMES.index(name)] for name in MANO21_NAMES])
        for a, b in SKELETON_EDGES:
            cv2.line(image, tuple(np.round(mano[a]).astype(int)), tuple(np.round(mano[b]).astype(int)), (220, 200, 180), 2)
    cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
