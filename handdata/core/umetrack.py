"""UmeTrack hand model and forward kinematics (HOT3D's hand annotation), in NumPy, batched over hands.

Follows facebookresearch/hand_tracking_toolkit@ffb20d0 hand_models/umetrack_hand_model.py (from_json: positions in
the file are millimetres, converted to metres; forward_kinematics: the model is a LEFT hand, a right hand negates the
X column of its wrist transform) and hand_models/umetrack_skinning.py (each of the 20 joints rotates about its axis
by its angle, about its rest position; a finger's 4 joint transforms chain from the wrist and give 3 bone frames,
the first combining joints 0 and 1; 17 frames = root and wrist (both the wrist transform) + 5 x 3; a landmark is
the weighted sum of its rest position carried by up to 3 bone frames, linear blend skinning).

Units and frames: joint angles in radians; `wrist` is T_world_from_wrist (4 x 4, metres); landmarks come out in
the wrist transform's frame (HOT3D: world, metres). Landmark order is HOT3D's LANDMARK enum
(hot3d/data_loaders/hand_common.py:20-66): 0-4 fingertips (thumb, index, middle, ring, pinky), 5 wrist, 6-7 thumb
intermediate and distal, 8-19 proximal, intermediate, distal of index, middle, ring, pinky, 20 palm centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handdata.core import linalg
from handdata.core.joints import UMETRACK21_TO_MANO21
from handdata.io.fields import Array, Num, Optional, Record, check

MM_TO_M = 1e-3
NUM_FRAMES = 17  # root + wrist + 3 per finger
NUM_ANGLES = 20  # 5 digits x 4 degrees of freedom (files hold 22; the last two are unused)
MODEL = Record(
    joint_rotation_axes=Array(((22, 3), (20, 3))), joint_rest_positions=Array(((22, 3), (20, 3)), min=-1e4, max=1e4),
    landmark_rest_positions=Array(((21, 3),), min=-1e4, max=1e4),
    landmark_rest_bone_indices=Array(((21, 3),), integer=True, min=0, max=NUM_FRAMES - 1),
    landmark_rest_bone_weights=Array(((21, 3),), min=0, max=1), hand_scale=Optional(Num(above=0, max=100)),
)


@dataclass(frozen=True)
class HandModel:
    """A user's UmeTrack hand (metres): what the landmarks' forward kinematics needs."""

    rotation_axes: np.ndarray  # (20, 3) unit axes, in the wrist frame at rest
    rest_positions: np.ndarray  # (20, 3) m, the joints' rotation centres at rest
    landmark_rest: np.ndarray  # (21, 3) m
    skinning: np.ndarray  # (21, 17) landmark weights per bone frame

    @classmethod
    def from_json(cls, data, where: object = None) -> "HandModel":
        """From `umetrack_hand_user_profile.json["hand_model"]` or `__hand_shapes.json__["umetrack"]` (mm)."""
        model = check(MODEL, data, where, "UmeTrack hand model")
        skinning = np.zeros((21, NUM_FRAMES))
        rows = np.repeat(np.arange(21), 3).reshape(21, 3)
        nonzero = model["landmark_rest_bone_weights"] != 0  # the toolkit writes only the non-zero weights
        skinning[rows[nonzero], model["landmark_rest_bone_indices"][nonzero]] = model["landmark_rest_bone_weights"][nonzero]
        return cls(model["joint_rotation_axes"][:NUM_ANGLES], model["joint_rest_positions"][:NUM_ANGLES] * MM_TO_M,
                   model["landmark_rest_positions"] * MM_TO_M, skinning)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) axis x angle (rad) -> (..., 3, 3); the identity below 1e-6 rad, as the toolkit."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1)
    small = theta < 1e-6
    k = aa / np.where(small, 1.0, theta)[..., None]
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    c, s = np.cos(theta), np.sin(theta)
    v = 1 - c
    out = np.stack([c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s,
                    kx * ky * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s,
                    kx * kz * v - ky * s, ky * kz * v + kx * s, c + kz * kz * v], -1).reshape(*aa.shape[:-1], 3, 3)
    return np.where(small[..., None, None], np.eye(3), out)


def bone_frames(model: HandModel, joint_angles: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """(N, 17, 4, 4) bone frames for (N, >= 20) joint angles and (N, 4, 4) wrist transforms (sides applied)."""
    angles = np.asarray(joint_angles, dtype=np.float64)[:, :NUM_ANGLES]
    n = len(angles)
    rotation = axis_angle_to_matrix(model.rotation_axes[None] * angles[..., None])  # (N, 20, 3, 3)
    local = np.tile(np.eye(4), (n, NUM_ANGLES, 1, 1))
    local[..., :3, :3] = rotation
    # products written out (core/linalg.py): the landmarks land in rows, and BLAS's last bits depend on the CPU
    local[..., :3, 3] = model.rest_positions[None] - linalg.matmul(rotation, model.rest_positions[None, :, :, None])[..., 0]
    frames = [wrist, wrist]
    for finger in range(5):
        chain = wrist
        for j in range(4):
            chain = linalg.matmul(chain, local[:, 4 * finger + j])
            if j >= 1:
                frames.append(chain)
    return np.stack(frames, 1)


def landmarks(model: HandModel, joint_angles: np.ndarray, wrist: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(N, 21, 3) landmarks (HOT3D order, metres, the wrist transform's frame) of N hands; `right` (N,) bool."""
    wrist = np.array(wrist, dtype=np.float64)
    wrist[np.asarray(right, bool), :, 0] *= -1  # the model is a left hand: a right hand mirrors it
    frames = bone_frames(model, joint_angles, wrist)  # (N, 17, 4, 4)
    rest = np.concatenate([model.landmark_rest, np.ones((21, 1))], -1)  # (21, 4)
    carried = linalg.matmul(frames[:, None], rest[None, :, None, :, None])[..., 0]  # (N, 21, 17, 4): each landmark
    # carried by each bone frame, then weighted by the skinning, bone 0 first (a fixed order, as linalg's products)
    out = carried[:, :, 0] * model.skinning[None, :, 0, None]
    for b in range(1, carried.shape[2]):
        out = out + carried[:, :, b] * model.skinning[None, :, b, None]
    return out[..., :3]


def to_mano21(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 21, 3) HOT3D landmarks -> (..., 21, 3) mano21 joints and (21,) validity (thumb1: none, NaN)."""
    valid = UMETRACK21_TO_MANO21 >= 0
    out = points[..., np.where(valid, UMETRACK21_TO_MANO21, 0), :].copy()
    out[..., ~valid, :] = np.nan
    return out, valid
