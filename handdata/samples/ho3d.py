"""Writes a small HO-3D v3 (or H2O-3D) tree in the release's layout (formats/next_datasets.md §3, §12), for tests and
the demo.

train.txt and evaluation.txt list `<SEQ>/<ID>` lines; `<split>/<SEQ>/rgb/<ID>.jpg` (one sequence's frames as
.png, as v2 stores them) and `<split>/<SEQ>/meta/<ID>.pkl`, pickles (protocol 2) of dicts of numpy arrays, the
annotations in HO-3D's OpenGL camera frame (the hand on -z) and MANO's joint order. Train frames have the 21
joints, camMat, MANO parameters and the object's pose; one train frame is unannotated (its hand and object fields
None); evaluation frames have only the root joint (3,) and the hand's box. H2O-3D (`release="h2o3d"`) has both
hands under rightHand*/leftHand* keys. HO-3D's ground-truth release of the evaluation split (2024) is written
beside: evaluation_xyz.json (21 joints a frame, OpenGL m) and evaluation_verts.json (778 points a frame near the
joints: not a MANO mesh). Depth, seg and calibration/ are not written (nothing here reads them).
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core.joints import HO3D21_NAMES, MANO21_NAMES, SKELETON_EDGES
from handdata.samples.arctic import canonical_hand

SIZE = (640, 480)
TO_HO3D = np.array([MANO21_NAMES.index(name) for name in HO3D21_NAMES])  # ho3d[k] = mano21[TO_HO3D[k]]
SEQUENCES = {"ho3d": {"train": (("ABF10", 3, ".jpg"), ("MC1", 2, ".png")),
                      "evaluation": (("MPM10", 4, ".jpg"), ("SM1", 6, ".jpg"))},
             "h2o3d": {"train": (("ABBF1", 2, ".jpg"),), "evaluation": (("ABBF2", 1, ".jpg"),)}}
UNANNOTATED = ("train", "ABF10", 1)  # (split, sequence, frame position): objRot None, no hand
OBJECTS = ("003_cracker_box", "021_bleach_cleanser", "006_mustard_bottle")  # YCB names, as objName holds them


@dataclass
class HO3DSample:
    root: Path
    release: str
    frames: dict[str, dict] = field(default_factory=dict)  # "<split>/<SEQ>/<ID>" -> the pickled dict


def _cam_mat(k: int) -> np.ndarray:
    return np.array([[614.627 + k, 0.0, 320.262 - k], [0.0, 614.101 + k, 238.469 + k], [0.0, 0.0, 1.0]], np.float32)


def write_ho3d_sample(root: str | Path, release: str = "ho3d", seed: int = 0) -> HO3DSample:
    root = Path(root)
    rng = np.random.default_rng(seed)
    sample = HO3DSample(root, release)
    sides = {"ho3d": {"right": "hand"}, "h2o3d": {"right": "rightHand", "left": "leftHand"}}[release]
    truth_xyz, truth_verts = [], []  # the ground-truth release of the evaluation split (2024): HO-3D only
    for split, sequences in SEQUENCES[release].items():
        lines = []
        for s, (seq, count, ext) in enumerate(sequences):
            for folder in ("rgb", "meta"):
                (root / split / seq / folder).mkdir(parents=True, exist_ok=True)
            for f in range(count):
                frame_id = f"{4 * f + 2:04d}"
                lines.append(f"{seq}/{frame_id}")
                cam = _cam_mat(s + f)
                annotated = (split, seq, f) != UNANNOTATED
                meta: dict = {"camMat": cam, "objName": OBJECTS[(s + f) % 3],
                              "objRot": rng.normal(0, 1, (3, 1)).astype(np.float32) if annotated else None,
                              "objTrans": np.array([0.02, -0.05, -0.5], np.float32) if annotated else None,
                              "objCorners3DRest": rng.normal(0, 0.05, (8, 3)).astype(np.float32),
                              "handBeta": rng.normal(0, 0.5, 10).astype(np.float32) if annotated else None}
                drawn = []
                for side, prefix in sides.items():
                    offset = np.array([0.06 if side == "right" else -0.08, rng.normal(0, 0.03), 0.5 + rng.normal(0, 0.03)])
                    cv = (canonical_hand(side) + offset)[TO_HO3D]  # OpenCV camera frame, HO-3D's order
                    gl = (cv * np.array([1.0, -1.0, -1.0])).astype(np.float32)  # as HO-3D stores it: OpenGL
                    if not annotated:
                        meta.update({f"{prefix}Joints3D": None, f"{prefix}Pose": None, f"{prefix}Trans": None})
                        continue
                    uv = _project(cam, gl)
                    drawn.append(uv)
                    if split == "evaluation":  # the root joint only, and the hand's box
                        truth_xyz.append(gl.astype(np.float64).tolist())
                        truth_verts.append((gl[np.arange(778) % 21] + rng.normal(0, 0.004, (778, 3))).round(6).tolist())
                        meta[f"{prefix}Joints3D"] = gl[0].copy()
                        meta[f"{prefix}BoundingBox"] = np.array([*(uv.min(0) - 12), *(uv.max(0) + 12)], np.float32)
                    else:
                        meta[f"{prefix}Joints3D"] = gl
                        meta[f"{prefix}Pose"] = rng.normal(0, 0.3, 48).astype(np.float32)
                        meta[f"{prefix}Trans"] = gl[0] + rng.normal(0, 0.01, 3).astype(np.float32)
                with open(root / split / seq / "meta" / f"{frame_id}.pkl", "wb") as out:
                    pickle.dump(meta, out, protocol=2)
                _write_image(root / split / seq / "rgb" / f"{frame_id}{ext}", drawn)
                sample.frames[f"{split}/{seq}/{frame_id}"] = meta
        (root / f"{split}.txt").write_text("".join(f"{line}\n" for line in lines))
    if release == "ho3d":  # the GT release's files, beside the tree (eval.py reads them from its input folder)
        (root / "evaluation_xyz.json").write_text(json.dumps(truth_xyz))
        (root / "evaluation_verts.json").write_text(json.dumps(truth_verts))
    return sample


def _project(cam: np.ndarray, gl: np.ndarray) -> np.ndarray:
    """Pixels of OpenGL points: flip to OpenCV, then the pinhole camera."""
    x, y, z = gl[:, 0].astype(np.float64), -gl[:, 1].astype(np.float64), -gl[:, 2].astype(np.float64)
    return np.stack([cam[0, 0] * x / z + cam[0, 2], cam[1, 1] * y / z + cam[1, 2]], -1)


def _write_image(path: Path, hands: list[np.ndarray]) -> None:
    image = np.full((SIZE[1], SIZE[0], 3), 60, np.uint8)
    cv2.rectangle(image, (400, 260), (520, 420), (30, 120, 200), -1)  # the object
    for uv in hands:
        mano = uv[np.argsort(TO_HO3D)]
        for a, b in SKELETON_EDGES:
            cv2.line(image, tuple(int(v) for v in np.round(mano[a])), tuple(int(v) for v in np.round(mano[b])),
                     (210, 225, 240), 3)
    ok, data = cv2.imencode(path.suffix, image)
    path.write_bytes(data.tobytes())
