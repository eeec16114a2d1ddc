"""A handdata hand as HaMeR's reader takes it: one `data.pyd` dict, and what HaMeR's read-time filters do to it.

The dict (hamer@3a01849f hamer/datasets/image_dataset.py:357-368 reads it; every array float32, flags 0-d):
- `keypoints_2d` (21, 3): x, y in the stored image's pixels (pixel centres on integers, as handdata's and as
  HaMeR's flip x -> W - 1 - x assumes, utils.py:423), confidence 1.0 where the row labels the joint in 2D
  (`{side}_joints_2d_valid`, else `{side}_joints_valid`), else 0 with x = y = 0: HaMeR multiplies the loss by the
  confidence (models/losses.py:31, 66), and 0 x NaN would still be NaN.
- `keypoints_3d` (21, 4): x, y, z in metres in the camera frame, confidence 1.0 where valid in 3D, zeros without
  3D. HaMeR's 3D loss subtracts joint 0 (the wrist) from both sides (losses.py:62-63): the camera-frame origin
  does not matter.
- joints in OpenPose order (wrist, then thumb, index, middle, ring, pinky, each from the hand outward): the order
  HaMeR's MANO wrapper gives its joints in (models/mano_wrapper.py:20, mano_to_openpose), remapped by name from
  mano21 (handdata.core.joints.joint_map).
- `center` (2,) px and `scale` (2,): the hand box's centre, and its width and height times `box_scale` / 200.
  HaMeR's tar reader crops a square of side max(scale * 200) (expanded to MODEL.BBOX_SHAPE's aspect first when
  the config sets one, image_dataset.py:375) and applies no factor of its own, while its demo and its HInt
  evaluation crop 2.0 x the hand's keypoint box (demo.py --rescale_factor 2.0, eval.py:63): the factor is written
  into `scale`, so training sees hands as HaMeR sees them at test time. The box is the valid 2D joints' tight box
  (what the demo's ViTPose keypoints give), else the row's `{side}_bbox`.
- `hand_pose` (48,): global orientation (camera frame) then the 15 joints' full articulation, axis-angle; `betas`
  (10,); `has_hand_pose`, `has_betas` 1.0 only with the user's MANO files (handdata.tools.hamer.mano) and the row's
  parameters, else 0 with zeros.
- `right` 1.0 or 0.0. Left hands are written as they are: HaMeR flips them itself (utils.py:551-552).
- `extra_info`: `sample_id`, `side` (and a perspective view's camera, handdata.tools.hamer.views).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from handdata.core.joints import MANO21_TO_OPENPOSE21, NUM_JOINTS
from handdata.core.schema import fixed_list_to_numpy, given

OPENPOSE_FROM_MANO21 = MANO21_TO_OPENPOSE21
"""openpose[i] = mano21[OPENPOSE_FROM_MANO21[i]] (handdata.core.joints' map, derived from the joints' names)."""
BOX_SCALE = 2.0
HAND_COLUMNS = ("valid", "joints_2d", "joints_valid", "joints_2d_valid", "joints_3d", "bbox", "mano_pose",
                "mano_shape")

# Export-time reasons a valid hand is not written (every other valid hand is).
NO_BOX = "no_box"  # no valid 2D joint box and no {side}_bbox
BOX_UNDER_1PX = "box_under_1px"  # HaMeR stops in breakpoint() on a crop under 1 px (image_dataset.py:375-377)


@dataclass
class SideArrays:
    """One side of a batch of rows as float64 arrays (NaN where a row has no value), validity as bools."""

    present: np.ndarray  # (n,)
    joints_2d: np.ndarray  # (n, 21, 2) px
    valid_2d: np.ndarray  # (n, 21)
    joints_3d: np.ndarray  # (n, 21, 3) m
    valid_3d: np.ndarray  # (n, 21)
    bbox: np.ndarray  # (n, 4)
    pose: np.ndarray  # (n, 48) rows' convention (articulation relative to the mean)
    has_pose: np.ndarray  # (n,)
    shape: np.ndarray  # (n, 10)
    has_shape: np.ndarray  # (n,)

    def take(self, rows) -> "SideArrays":
        return SideArrays(**{k: v[rows] for k, v in self.__dict__.items()})


def _all_last(mask: np.ndarray) -> np.ndarray:
    """mask.all(-1) for a short last axis (2 to 4), as ands of its columns: numpy's reduction over it takes about
    ten times as long (250 hands' joints: 250 us against 20)."""
    out = mask[..., 0].copy()
    for k in range(1, mask.shape[-1]):
        out &= mask[..., k]
    return out


def side_arrays(batch: pa.RecordBatch | pa.Table, side: str) -> SideArrays:
    n = batch.num_rows
    names = batch.schema.names

    def floats(name: str, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        if name not in names:
            return np.full((n, *shape), np.nan), np.zeros(n, bool)
        column = batch.column(name)
        values = fixed_list_to_numpy(column)
        return values.astype(np.float64).reshape(n, *shape), given(column, values)  # all NaN: no value

    def bools(name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in names:
            return np.zeros((n, NUM_JOINTS), bool), np.zeros(n, bool)
        column = batch.column(name)
        values = fixed_list_to_numpy(column)
        has = given(column, values)  # another writer's null (v4 writes none)
        return values.astype(bool).reshape(n, NUM_JOINTS) & has[:, None], has

    present = batch.column(f"{side}_valid").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
    joints_2d, _ = floats(f"{side}_joints_2d", (NUM_JOINTS, 2))
    joints_3d, has_3d = floats(f"{side}_joints_3d", (NUM_JOINTS, 3))
    valid, _ = bools(f"{side}_joints_valid")
    valid_2d, own_2d = bools(f"{side}_joints_2d_valid")  # none: the same as joints_valid (v4 writes that copy)
    valid_2d = np.where(own_2d[:, None], valid_2d, valid) & _all_last(np.isfinite(joints_2d)) & present[:, None]
    valid_3d = valid & has_3d[:, None] & _all_last(np.isfinite(joints_3d)) & present[:, None]
    bbox, _ = floats(f"{side}_bbox", (4,))
    pose, has_pose = floats(f"{side}_mano_pose", (48,))
    shape, has_shape = floats(f"{side}_mano_shape", (10,))
    return SideArrays(present, joints_2d, valid_2d, joints_3d, valid_3d, bbox, pose,
                      has_pose & np.isfinite(pose).all(-1), shape, has_shape & np.isfinite(shape).all(-1))


@dataclass
class HamerHands:
    """HaMeR's values of n hands (float32), and `dropped`: the export-time reason per hand, or ''."""

    keypoints_2d: np.ndarray  # (n, 21, 3)
    keypoints_3d: np.ndarray  # (n, 21, 4)
    center: np.ndarray  # (n, 2)
    scale: np.ndarray  # (n, 2)
    hand_pose: np.ndarray  # (n, 48)
    betas: np.ndarray  # (n, 10)
    has_hand_pose: np.ndarray  # (n,)
    has_betas: np.ndarray  # (n,)
    dropped: np.ndarray  # (n,) object: '' or a reason


def hamer_hands(hands: SideArrays, means: np.ndarray | None, box_scale: float = BOX_SCALE) -> HamerHands:
    """HaMeR's values of the hands of one side; `means` that side's MANO hands_mean (45,), or None (no MANO)."""
    n = len(hands.present)
    order = OPENPOSE_FROM_MANO21
    valid_2d, valid_3d = hands.valid_2d[:, order], hands.valid_3d[:, order]
    keypoints_2d = np.zeros((n, NUM_JOINTS, 3), np.float32)
    keypoints_2d[..., :2] = np.where(valid_2d[..., None], hands.joints_2d[:, order], 0.0)
    keypoints_2d[..., 2] = valid_2d
    keypoints_3d = np.zeros((n, NUM_JOINTS, 4), np.float32)
    keypoints_3d[..., :3] = np.where(valid_3d[..., None], hands.joints_3d[:, order], 0.0)
    keypoints_3d[..., 3] = valid_3d

    # the box: the valid 2D joints' tight box, else the row's (a joint box with no extent is no box)
    labelled, x, y = hands.valid_2d, hands.joints_2d[..., 0], hands.joints_2d[..., 1]  # float64: not rounded
    has_joint_box = labelled.any(1)
    joint_box = np.stack([np.where(labelled, x, np.inf).min(1), np.where(labelled, y, np.inf).min(1),
                          np.where(labelled, x, -np.inf).max(1), np.where(labelled, y, -np.inf).max(1)], 1)
    joint_box[~has_joint_box] = np.nan
    extent = np.nan_to_num(np.maximum(joint_box[:, 2] - joint_box[:, 0], joint_box[:, 3] - joint_box[:, 1]))
    use_joints = has_joint_box & (hands.valid_2d.sum(1) >= 2) & (extent > 0)
    box = np.where(use_joints[:, None], joint_box, hands.bbox)
    size = box[:, 2:] - box[:, :2]
    has_box = _all_last(np.isfinite(box)) & _all_last(size >= 0) & (np.maximum(size[:, 0], size[:, 1]) > 0)
    box = np.where(has_box[:, None], box, 0.0)
    center = (box[:, :2] + box[:, 2:]) / 2
    scale = box_scale * (box[:, 2:] - box[:, :2]) / 200.0
    dropped = np.full(n, "", dtype=object)
    dropped[has_box & (np.maximum(scale[:, 0], scale[:, 1]) * 200.0 < 1.0)] = BOX_UNDER_1PX
    dropped[~has_box] = NO_BOX
    dropped[~hands.present] = "absent"

    has_pose = hands.has_pose & (means is not None)
    has_betas = hands.has_shape & (means is not None)
    hand_pose = np.zeros((n, 48), np.float32)
    if means is not None:  # the rows' articulation is relative to the mean pose; HaMeR's is the whole of it
        full = hands.pose.copy()
        full[:, 3:] += means
        hand_pose[has_pose] = full[has_pose]
    betas = np.where(has_betas[:, None], np.nan_to_num(hands.shape), 0.0).astype(np.float32)
    return HamerHands(keypoints_2d, keypoints_3d, center.astype(np.float32), scale.astype(np.float32), hand_pose,
                      betas, has_pose.astype(np.float32), has_betas.astype(np.float32), dropped)


def record(h: HamerHands, i: int, right: bool, extra_info: dict) -> dict:
    """The `data.pyd` dict of hand i (0-d float32 arrays for the flags: HaMeR copies them, utils.py:390-392)."""
    return {
        "keypoints_2d": h.keypoints_2d[i], "keypoints_3d": h.keypoints_3d[i],
        "center": h.center[i], "scale": h.scale[i], "hand_pose": h.hand_pose[i], "betas": h.betas[i],
        "right": np.array(1.0 if right else 0.0, np.float32),
        "has_hand_pose": np.array(h.has_hand_pose[i], np.float32), "has_betas": np.array(h.has_betas[i], np.float32),
        "extra_info": extra_info,
    }


# HaMeR's read-time filters at the settings its training uses (configs_hydra/data_filtering/low1.yaml, BETAS_REG
# from experiment/default.yaml), counted on the exported hands; off-by-default ones at the value that turns them on.
FILTERS = {
    "suppress_bad_kps": "keypoints set to confidence 0 (SUPPRESS_KP_CONF_THRESH 0.3): confidences here are 0 or 1",
    "supress_bad_betas": "has_betas cleared (SUPPRESS_BETAS_THRESH 3.0: some |beta| > 3)",
    "poses_betas_simultaneous": "has_hand_pose and has_betas cleared (POSES_BETAS_SIMULTANEOUS: one without the other)",
    "filter_numkp": "hands dropped (FILTER_NUM_KP 4: 4 or fewer keypoints with confidence > 0)",
    "filter_reproj_error": "hands dropped (FILTER_REPROJ_THRESH 31000: no fitting_loss is written, none is)",
    "filter_bbox_size": "hands dropped if FILTER_MIN_BBOX_SIZE were 1 (off in low1: the box's shorter side <= 1 px)",
    "filter_no_poses": "hands dropped if FILTER_NO_POSES were True (off in low1: no hand_pose after the above)",
}


def filter_flags(h: HamerHands) -> np.ndarray:
    """(n, len(FILTERS)) bool: whether each of HaMeR's read-time filters (FILTERS, in order) changes or drops hand i."""
    conf = h.keypoints_2d[:, :, 2]
    has_pose, has_betas = h.has_hand_pose > 0, h.has_betas > 0
    bad_betas = has_betas & (np.abs(h.betas) > 3.0).any(1)
    has_betas = has_betas & ~bad_betas
    flags = {
        "suppress_bad_kps": ((conf > 0) & (conf < 0.3)).any(1),
        "supress_bad_betas": bad_betas,
        "poses_betas_simultaneous": has_pose != has_betas,
        "filter_numkp": (conf > 0).sum(1) <= 4,
        "filter_reproj_error": np.zeros(len(conf), bool),
        "filter_bbox_size": h.scale.min(1, initial=np.inf) * 200.0 <= 1.0,
        "filter_no_poses": ~(has_pose & has_betas),
    }
    return np.stack([flags[name] for name in FILTERS], 1)
