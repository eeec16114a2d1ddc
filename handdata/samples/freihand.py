"""Writes a tiny FreiHAND (FreiHAND_pub_v2 with its released evaluation annotations) tree in the release's layout.

Layout (formats/next_datasets.md §4; lmb-freiburg/freihand@5ea4ab9 utils/fh_utils.py:110-187, eval.py:185-186,
pred.py:19-20):
  training_{K,xyz,mano}.json         one entry per unique training sample: K 3x3, xyz 21x3 (m, camera frame,
                                     OpenPose order), mano [[61]] (pose 48, shape 10, uv_root 2, scale 1)
  training/rgb/%08d.jpg              four versions of each sample: file number = id + 32560 x version index
                                     (gs, hom, sample, auto), whatever the number of samples written
  training/mask/%08d.jpg             one per sample
  evaluation_{K,scale,xyz,verts,mano}.json, evaluation/rgb/%08d.jpg   the evaluation set (gs only)
224x224 images showing the projected skeleton over a background per version. Numbers are float32 values, so that
a scorer reading the JSON (float64) and a dataset storing float32 see the same ground truth.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from handdata.core import linalg
from handdata.core.joints import MANO21_NAMES, OPENPOSE21_NAMES, SKELETON_EDGES
from handdata.samples.arctic import canonical_hand

VERSIONS = ("gs", "hom", "sample", "auto")  # fh_utils.py:146-156, in file-number order
TRAINING_SIZE = 32560  # fh_utils.py:113: the version offset, fixed by the release
SIZE = 224
BACKGROUNDS = {"gs": (40, 170, 40), "hom": (120, 120, 120), "sample": (60, 90, 150), "auto": (150, 110, 70)}


@dataclass
class FreiHANDSample:
    root: Path
    training: int  # unique training samples written
    evaluation: int


def _float32(values) -> list:
    return np.asarray(values, dtype=np.float64).astype(np.float32).astype(np.float64).tolist()


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.sqrt((q * q).sum())
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _hand(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (21, 3) m in OpenPose order, K 3x3) of a right hand filling a 224 px crop, as FreiHAND's are."""
    mano21 = linalg.transform(_rotation(rng), canonical_hand("right"))  # written out: xyz lands in the files
    mano21 = mano21 - mano21.mean(0) + np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), rng.uniform(0.5, 0.8)])
    xyz = np.round(np.stack([mano21[MANO21_NAMES.index(name)] for name in OPENPOSE21_NAMES]), 5)
    f = np.round(rng.uniform(0.85, 1.1) * SIZE * xyz[:, 2].mean() / 0.16, 3)
    cx, cy = np.round(SIZE / 2 + rng.normal(0, 2, 2), 3)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return np.array(_float32(xyz)), np.array(_float32(K))


def _uv(xyz: np.ndarray, K: np.ndarray) -> np.ndarray:
    return xyz[:, :2] / xyz[:, 2:] * np.diag(K)[:2] + K[:2, 2]


def _mano(rng: np.random.Generator, xyz: np.ndarray, K: np.ndarray) -> list:
    """[[61]]: pose 48, shape 10, the root keypoint's (9) uv and the weak-perspective scale (utils/model.py:33-62)."""
    uv_root = _uv(xyz, K)[9]
    scale = 0.5 * (K[0, 0] + K[1, 1]) / xyz[9, 2]
    theta = np.concatenate([rng.normal(0, 0.8, 3), rng.normal(0, 0.2, 45), rng.normal(0, 0.5, 10), uv_root, [scale]])
    return [_float32(np.round(theta, 5))]


def write_freihand_sample(root: str | Path, training: int = 5, evaluation: int = 4, seed: int = 0) -> FreiHANDSample:
    root = Path(root)
    rng = np.random.default_rng(seed)
    files = {}
    for set_name, n in (("training", training), ("evaluation", evaluation)):
        K_list, xyz_list, mano_list, verts, scale = [], [], [], [], []
        for i in range(n):
            xyz, K = _hand(rng)
            K_list.append(K.tolist())
            xyz_list.append(xyz.tolist())
            mano_list.append(_mano(rng, xyz, K))
            uv = _uv(xyz, K)
            versions = VERSIONS if set_name == "training" else VERSIONS[:1]
            for v, version in enumerate(versions):
                _write_image(root / set_name / "rgb" / f"{i + TRAINING_SIZE * v:08d}.jpg", uv, BACKGROUNDS[version])
            if set_name == "training":
                _write_mask(root / "training" / "mask" / f"{i:08d}.jpg", uv)
            else:  # the scorer's mesh input: 778 points about the joints (no MANO model here)
                verts.append(_float32(np.round(xyz[rng.integers(21, size=778)] + rng.normal(0, 0.004, (778, 3)), 5)))
                scale.append(float(np.float32(np.sqrt(((xyz[9] - xyz[10]) ** 2).sum()))))
        files[f"{set_name}_K.json"] = K_list
        files[f"{set_name}_xyz.json"] = xyz_list
        files[f"{set_name}_mano.json"] = mano_list
        if set_name == "evaluation":
            files["evaluation_verts.json"] = verts
            files["evaluation_scale.json"] = scale  # pred.py:59-66: |xyz[9] - xyz[10]| per sample
    for name, value in files.items():
        (root / name).write_text(json.dumps(value))
    return FreiHANDSample(root, training, evaluation)


def _write_image(path: Path, uv: np.ndarray, background: tuple[int, int, int]) -> None:
    image = np.empty((SIZE, SIZE, 3), np.uint8)
    image[:] = background
    mano = [uv[OPENPOSE21_NAMES.index(name)] for name in MANO21_NAMES]
    for a, b in SKELETON_EDGES:
        cv2.line(image, tuple(np.round(mano[a]).astype(int)), tuple(np.round(mano[b]).astype(int)), (230, 220, 200), 3)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)


def _write_mask(path: Path, uv: np.ndarray) -> None:
    mask = np.zeros((SIZE, SIZE), np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 255)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), mask)
