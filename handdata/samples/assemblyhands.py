"""Writes a tiny AssemblyHands egocentric tree in the release's layout, for tests and the demo.

Layout (formats/assemblyhands_egoexo4d_h2o.md §1.1-1.6):
  annotations/skeleton.txt                     `name joint_id parent_id` lines (InterHand2.6M's naming), as the
                                               toolkit's and WildHands' loaders read it (load_skeleton)
  annotations/{split}/assemblyhands_{split}_{ego_data,joint_3d,ego_calib}_v1-1.json
  images/ego_images_rectified/{split}/<seq>/HMC_<serial>_mono10bit/<frame:06d>.jpg
Both headsets (HMC_2117* and HMC_8434* cameras) appear, 4 cameras each; frame keys step by 2 on the 60 fps grid
(one sequence on odd numbers); one frame lacks one camera's extrinsics; one frame is missing from joint_3d; one
hand has partly invalid joints; one box is null; in one frame the 3D file's joint_valid disagrees with ego_data's;
the two sequences store 3D joint_valid as (42,) and (42, 1), and their JPEGs as 1-channel and 3-channel (both
UNVERIFIED readings). Images show the projected skeleton. ego_data is COCO as pycocotools reads it: with
`categories`, every annotation has a `category_id` (COCO's index requires it; both official loaders use COCO).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import linalg
from handdata.core.joints import ASSEMBLYHANDS21_NAMES, MANO21_NAMES, SKELETON_EDGES
from handdata.samples.arctic import canonical_hand

HEADSETS = {
    "A": ["HMC_21176875", "HMC_21176623", "HMC_21110305", "HMC_21179183"],
    "B": ["HMC_84346135", "HMC_84347414", "HMC_84355350", "HMC_84358933"],
}
SEQUENCES = {  # sequence -> (headset, first frame key, 3D joint_valid nested as (42, 1), grey JPEG)
    "nusar-2021_action_both_9081-c11b_9081_user_id_2021-02-12_161433": ("A", 6667, False, True),
    "nusar-2021_action_both_9012-c07c_9012_user_id_2021-02-01_164345": ("B", 1200, True, False),
}
IMAGE_SIZE = (636, 480)  # (w, h) rectified ego frames
CALIB_SUFFIX = "_mono10bit"


@dataclass
class AssemblyHandsSample:
    root: Path
    split: str
    ego_data: dict = field(default_factory=dict)
    joint_3d: dict = field(default_factory=dict)
    calib: dict = field(default_factory=dict)
    dropped_extrinsics: tuple[str, str, str] = ("", "", "")  # (seq, frame key, camera) without extrinsics
    dropped_joint_3d: tuple[str, str] = ("", "")  # (seq, frame key) missing from joint_3d
    partial_validity: tuple[int, str] = (0, "")  # (image id, side) with some joints invalid
    null_box: tuple[int, str] = (0, "")  # (image id, side) whose box is null
    valid_3d_disagrees: tuple = ("", "", [])  # (seq, frame key, joints) marked invalid in joint_3d only


def _world_hands(t: float) -> np.ndarray:
    """(42, 3) world joints in mm, AssemblyHands order: right 0-20 then left 21-41, each InterHand layout."""
    return two_hands_mm(((60.0, 20.0, 0.0), (-70.0, 30.0, 20.0)), 15 * np.sin(t + np.arange(3)))


def two_hands_mm(bases: tuple, wobble: np.ndarray) -> np.ndarray:
    """(42, 3) world joints in mm in InterHand2.6M's two-hand layout, which AssemblyHands keeps (right 0-20 then
    left 21-41, each tip -> wrist): each side's canonical_hand (m -> mm), moved to its base (right, left) + wobble."""
    out = np.zeros((42, 3))
    for offset, side, base in ((0, "right", bases[0]), (21, "left", bases[1])):
        hand = canonical_hand(side) * 1000 + np.array(base) + wobble
        for i, name in enumerate(ASSEMBLYHANDS21_NAMES):
            out[offset + i] = hand[MANO21_NAMES.index(name)]
    return out


def _camera_pose(camera_index: int, t: float) -> np.ndarray:
    """3x4 world -> camera (mm) of a head-mounted camera looking at the hands ~450 mm ahead."""
    yaw = (camera_index - 1.5) * 0.25 + 0.05 * np.sin(t)
    R = cv2.Rodrigues(np.array([0.2, yaw, 0.0]))[0]
    centre = np.array([0.0, 0.0, 0.0])
    eye = np.array([0.0, -250.0, -380.0]) + 10 * np.array([np.sin(t), np.cos(t), 0])
    t_vec = -linalg.matmul(R, eye) + linalg.matmul(R, centre)  # core/linalg.py: no BLAS in what is written
    return np.hstack([R, t_vec[:, None]])


def write_assemblyhands_sample(root: str | Path, split: str = "train", frames_per_sequence: int = 4,
                               seed: int = 0) -> AssemblyHandsSample:
    root = Path(root)
    rng = np.random.default_rng(seed)
    sample = AssemblyHandsSample(root, split)
    images, annotations = [], []
    joint_3d: dict = {}
    calib: dict = {}
    image_id = 0
    first_seq = next(iter(SEQUENCES))
    for seq, (headset, first_frame, nested_valid, grey) in SEQUENCES.items():
        cameras = HEADSETS[headset]
        K = {cam: [[133.7 + rng.random(), 0, 321.2 + rng.normal()], [0, 133.9 + rng.random(), 237.8 + rng.normal()],
                   [0, 0, 1]] for cam in cameras}
        calib[seq] = {"intrinsics": {cam + CALIB_SUFFIX: K[cam] for cam in cameras}, "extrinsics": {}}
        joint_3d[seq] = {}
        for f in range(frames_per_sequence):
            frame = first_frame + 2 * f  # annotations at 30 Hz on the 60 fps index grid
            key = f"{frame:06d}"
            t = 0.3 * f
            world = _world_hands(t)
            valid_3d = np.ones(42)
            if seq == first_seq and f == 0:  # the 3D file's own flags disagree with ego_data's for two joints
                valid_3d[[5, 6]] = 0
                sample.valid_3d_disagrees = (seq, key, [5, 6])
            joint_3d[seq][key] = {"world_coord": world.round(3).tolist(),
                                  "joint_valid": (valid_3d[:, None] if nested_valid else valid_3d).tolist()}
            calib[seq]["extrinsics"][key] = {}
            for c, cam in enumerate(cameras):
                Rt = _camera_pose(c, t)
                calib[seq]["extrinsics"][key][cam + CALIB_SUFFIX] = Rt.round(6).tolist()
                image_id += 1
                Xc = linalg.transform(Rt, world)
                uv = Xc[:, :2] / Xc[:, 2:] * np.diag(np.array(K[cam]))[:2] + np.array(K[cam])[:2, 2]
                joint_valid = np.ones(42, dtype=int)
                boxes = {}
                for side, part in (("right", slice(0, 21)), ("left", slice(21, 42))):
                    pts = uv[part]
                    boxes[side] = [*(pts.min(0) - 8).round(2).tolist(), *(pts.max(0) + 8).round(2).tolist()]
                if seq == first_seq and f == 1 and c == 0:
                    joint_valid[[0, 1, 4]] = 0  # right thumb tip, thumb IP, index tip not annotated
                    sample.partial_validity = (image_id, "right")
                if seq == first_seq and f == 2 and c == 1:
                    boxes["left"] = None
                    sample.null_box = (image_id, "left")
                file_name = f"ego_images_rectified/{split}/{seq}/{cam}{CALIB_SUFFIX}/{key}.jpg"
                images.append({"id": image_id, "file_name": file_name, "width": IMAGE_SIZE[0],
                               "height": IMAGE_SIZE[1], "seq_name": seq, "camera": cam, "frame_idx": frame})
                annotations.append({"id": image_id, "image_id": image_id, "category_id": 1,
                                    "joint_valid": joint_valid.tolist(), "bbox": boxes})
                _write_image(root / "images" / file_name, uv, grey)
    # A camera without extrinsics in one frame; a frame without 3D joints.
    seq_b = list(SEQUENCES)[1]
    key_b = f"{SEQUENCES[seq_b][1] + 2:06d}"
    cam_b = HEADSETS[SEQUENCES[seq_b][0]][2]
    del calib[seq_b]["extrinsics"][key_b][cam_b + CALIB_SUFFIX]
    sample.dropped_extrinsics = (seq_b, key_b, cam_b)
    key_a = f"{SEQUENCES[first_seq][1] + 2 * (frames_per_sequence - 1):06d}"
    del joint_3d[first_seq][key_a]
    sample.dropped_joint_3d = (first_seq, key_a)
    sample.ego_data = {"info": {"description": "handdata sample"}, "images": images, "annotations": annotations,
                       "categories": [{"id": 1, "name": "hand"}]}
    sample.joint_3d = {"info": "handdata sample", "annotations": joint_3d}
    sample.calib = {"calibration": calib}
    folder = root / "annotations" / split
    folder.mkdir(parents=True, exist_ok=True)
    (root / "annotations" / "skeleton.txt").write_text(skeleton_text())
    for kind, value in (("ego_data", sample.ego_data), ("joint_3d", sample.joint_3d), ("ego_calib", sample.calib)):
        (folder / f"assemblyhands_{split}_{kind}_v1-1.json").write_text(json.dumps(value))
    return sample


def skeleton_text() -> str:
    """annotations/skeleton.txt: the 42 joints (right 0-20, left 21-41) in InterHand2.6M's naming (`r_thumb4` ...
    `r_wrist`), each with its parent's id (a finger's joint -> the next one towards the wrist; the wrist -1)."""
    lines = ["# joint_name joint_id parent_joint_id"]
    wrist = ASSEMBLYHANDS21_NAMES.index("wrist")
    for offset, prefix in ((0, "r"), (21, "l")):
        for i, name in enumerate(ASSEMBLYHANDS21_NAMES):
            parent = -1 if name == "wrist" else offset + (wrist if name.endswith("1") else i + 1)
            lines.append(f"{prefix}_{name} {offset + i} {parent}")
    return "\n".join(lines) + "\n"


def _write_image(path: Path, uv_assembly: np.ndarray, grey: bool) -> None:
    w, h = IMAGE_SIZE
    image = np.broadcast_to(np.linspace(40, 160, w, dtype=np.uint8)[None, :], (h, w)).copy()
    draw_two_hands(image, uv_assembly, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image if grey else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))


def draw_two_hands(image: np.ndarray, uv: np.ndarray, thickness: int, valid: np.ndarray | None = None) -> None:
    """Draws both hands' skeletons in white on the grey `image`, in place, at the (42, 2) pixels `uv` in the
    two-hand layout of `two_hands_mm`; an edge with an end not `valid` ((42,), all by default) is left out."""
    for offset in (0, 21):
        mano = [uv[offset + ASSEMBLYHANDS21_NAMES.index(name)] for name in MANO21_NAMES]
        ok = [valid is None or bool(valid[offset + ASSEMBLYHANDS21_NAMES.index(name)]) for name in MANO21_NAMES]
        for a, b in SKELETON_EDGES:
            if ok[a] and ok[b]:
                cv2.line(image, tuple(np.round(mano[a]).astype(int)), tuple(np.round(mano[b]).astype(int)), 255,
                         thickness)
