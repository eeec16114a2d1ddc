"""Writes a tiny H2O tree in the release's layout (formats/assemblyhands_egoexo4d_h2o.md §3), for tests and the demo.

label_split/pose_{train,val,test}.txt list cam4 frames as subjectN/<env>/<take>/cam4/rgb/NNNNNN.png; the frames
live under subjectN_ego/ (the egocentric archives' extraction) for one subject and subjectN/ for another. Each
frame has hand_pose (128 floats, LEFT first, OpenPose order, metres, cam4 frame), hand_pose_MANO or (one take)
hand_pose_mano (124 floats), cam_pose (4x4 camera -> world) and a 1280x720 PNG showing the projected hands; one
frame's right hand has flag 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core.joints import MANO21_NAMES, OPENPOSE21_NAMES, SKELETON_EDGES
from handdata.samples.arctic import canonical_hand

SIZE = (1280, 720)
K = (636.66, 636.25, 635.28, 366.87)  # a cam4's values (formats §3.4)
TAKES = {"val": [("subject3", "k2", 0, True), ("subject3", "o1", 1, True)], "train": [("subject1", "h1", 0, False)]}


@dataclass
class H2OSample:
    root: Path
    frames: dict[str, dict] = field(default_factory=dict)  # list line -> {"left": (21,3) openpose or None, ...}


def write_h2o_sample(root: str | Path, frames_per_take: int = 4, seed: int = 0) -> H2OSample:
    root = Path(root)
    rng = np.random.default_rng(seed)
    sample = H2OSample(root)
    (root / "label_split").mkdir(parents=True, exist_ok=True)
    for split in ("train", "val", "test"):
        lines = []
        for t, (subject, env, take, ego) in enumerate(TAKES.get(split, [])):
            cam = root / (f"{subject}_ego" if ego else subject) / env / str(take) / "cam4"
            for folder in ("rgb", "hand_pose", "cam_pose", "hand_pose_mano" if t == 1 else "hand_pose_MANO"):
                (cam / folder).mkdir(parents=True, exist_ok=True)
            (cam / "cam_intrinsics.txt").write_text(" ".join(map(str, (*K, *SIZE))) + "\n")
            for f in range(frames_per_take):
                frame = 20 + 3 * f
                line = f"{subject}/{env}/{take}/cam4/rgb/{frame:06d}.png"
                lines.append(line)
                hands = {}
                for side, base in (("left", (-0.1, 0.05, 0.5)), ("right", (0.09, 0.06, 0.45))):
                    mano21 = canonical_hand(side) + np.array(base) + rng.normal(0, 0.01, 3)
                    hands[side] = np.stack([mano21[MANO21_NAMES.index(name)] for name in OPENPOSE21_NAMES])
                flags = {"left": 1, "right": 0 if (split == "val" and t == 0 and f == 1) else 1}
                values = []
                for side in ("left", "right"):  # the file's order: left first
                    values += [flags[side], *hands[side].reshape(-1)]
                (cam / "hand_pose" / f"{frame:06d}.txt").write_text(" ".join(f"{v:.6f}" for v in values))
                mano = []
                for side in ("left", "right"):
                    mano += [flags[side], *rng.normal(0, 0.1, 3), *rng.normal(0, 0.3, 48), *rng.normal(0, 1, 10)]
                mano_dir = cam / ("hand_pose_mano" if t == 1 else "hand_pose_MANO")
                (mano_dir / f"{frame:06d}.txt").write_text(" ".join(f"{v:.6f}" for v in mano))
                pose = np.eye(4)
                pose[:3, 3] = rng.normal(0, 0.2, 3)
                (cam / "cam_pose" / f"{frame:06d}.txt").write_text(" ".join(f"{v:.6f}" for v in pose.reshape(-1)))
                _write_image(cam / "rgb" / f"{frame:06d}.png", {s: h for s, h in hands.items() if flags[s]})
                sample.frames[line] = {s: (hands[s] if flags[s] else None) for s in hands}
        (root / "label_split" / f"pose_{split}.txt").write_text("".join(f"{line}\n" for line in lines))
    return sample


def _write_image(path: Path, hands: dict) -> None:
    image = np.full((SIZE[1], SIZE[0], 3), 80, np.uint8)
    fx, fy, cx, cy = K
    for openpose in hands.values():
        uv = np.stack([fx * openpose[:, 0] / openpose[:, 2] + cx, fy * openpose[:, 1] / openpose[:, 2] + cy], -1)
        mano = np.stack([uv[OPENPOSE21_NAMES.index(name)] for name in MANO21_NAMES])
        for a, b in SKELETON_EDGES:
            cv2.line(image, tuple(np.round(mano[a]).astype(int)), tuple(np.round(mano[b]).astype(int)), (200, 220, 240), 3)
    cv2.imwrite(str(path), image)
