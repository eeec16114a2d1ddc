"""The official WildHands dataset classes, one record each: what handdata's adapter must return for a dataset and task.

`CLASSES[(handdata dataset, task)]` says which official class a row stands in for (ap229997/hands@83032775,
src/datasets/*_dataset.py) and that class's constants: its `meta_info["dataset"]`, the loss switches it sets,
where its hand boxes come from, its crop scale, how it decides a hand is valid, and the few keys and types only
it has. `hand_source(row, ...)` reads, from a handdata row (and its label layers), what that class reads from its
own files. Task families as the official classes group them: "pose" (ARCTIC, AssemblyHands, H2O, Ego-Exo4D,
EpicHands), "grasp" and "mask" (VISOR, Ego4D).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from handdata.core.joints import ASSEMBLYHANDS21_TO_MANO21, ASSEMBLYHANDS42_SIDES
from handdata.dataset.rows import meta as row_meta

TASKS = ("pose", "grasp", "mask")
NO_GRASP = 8  # "no grasp": the classifier's ninth class (epic_grasp_dataset.py:430-436)
# The dummy betas of the classes without MANO fits, "mean value from val set" (epic_dataset.py:228-229)
MEAN_BETA = {"r": np.array([0.82747316, 0.13775729, -0.39435294, 0.17889787, -0.73901576, 0.7788163, -0.5702684,
                            0.4947751, -0.24890041, 1.5943261], np.float32),
             "l": np.array([-0.19330633, -0.08867972, -2.5790455, -0.10344583, -0.71684015, -0.28285977, 0.55171007,
                            -0.8403888, -0.8490544, -1.3397144], np.float32)}
SWITCHES = ("is_j2d_loss", "is_j3d_loss", "is_beta_loss", "is_pose_loss", "is_cam_loss", "is_grasp_loss",
            "is_mask_loss")


@dataclass(frozen=True)
class OfficialClass:
    """One official dataset class.

    box: where the hand box in 224 px comes from: "joints" (the min/max of the 2D targets, x 223/224: ARCTIC and
      H2O over all 21 joints, EpicHands and Ego-Exo4D over the valid ones), or "source" (a box in image pixels
      mapped through the letterbox: AssemblyHands' annotation, the VISOR/Ego4D pseudo-label box).
    validity: "row" (the source's flag), "box" (the box is there), "visible" (more than 3 valid 2D joints).
    """

    name: str  # meta_info["dataset"]
    source: str  # the official file and the lines these constants come from
    switches: tuple[int, ...]  # in SWITCHES order
    box: str
    joints_for_box: str = "all"  # "all" or "valid" (box == "joints")
    crop_scale: float = 1.5
    validity: str = "row"
    clip_source_box: bool = False  # EpicHands' predicted-box branch clips; the others do not
    valid_type: type = float  # the Python type of right_valid / left_valid / is_valid
    joints_valid: str = "ones"  # "ones" x valid, "annotation" (as given), "visible" x valid, "zeros"
    joints_valid_dtype: str = "float64"
    j2d: str = "letterbox"  # "letterbox" (quantised targets) or "zeros"
    j3d: str = "row"  # "row" or "zeros"
    pose: str = "zeros"  # "row" (mano_pose), "h2o" (H2O's own flat_hand_mean pose), "zeros"
    beta: str = "mean"  # "row" or "mean"
    grasp: bool = False  # grasp.* from the layer (else 8), grasp_valid a float (box present)
    grasp_valid_float: bool = False
    render: bool = False  # render.* from a mask, render_valid a float
    extra_targets: tuple[str, ...] = ()  # "mano.trans" (H2O), "joints3d_valid" (Ego-Exo4D)
    meta_keys: tuple[str, ...] = ("dist", "center", "rot_angle")
    dist: str = "zeros"  # "row" (ARCTIC's egocentric distortion) or "zeros"
    intrinsics: str = "row"  # "row" or "weak_perspective"
    jitter: bool = False  # training box jitter (jitter_bbox): ARCTIC and AssemblyHands only
    integer_centre: bool = False  # AssemblyHands: the letterbox centre is (W // 2, H // 2) for points and image
    bbox_og: str = "box224"  # inputs["r_bbox_og"]: "box224" ([x0, y0, w, h] int16 in 224 px) or "image" (the source
    # box x0, y0, x1, y1 in image px, int16: the grasp and mask classes)
    needs_3d: bool = False  # the class loads only frames with 3D joints (the rows without them are not samples)


def _switches(*on: str) -> tuple[int, ...]:
    return tuple(int(s in on) for s in SWITCHES)


CLASSES: dict[tuple[str, str], OfficialClass] = {
    ("arctic", "pose"): OfficialClass(
        "hands", "hands_light_dataset.py:137-152 (boxes), 165 (scale), 475-498 (switches, validity)",
        _switches("is_j2d_loss", "is_j3d_loss", "is_beta_loss", "is_pose_loss", "is_cam_loss"),
        box="joints", pose="row", beta="row", dist="row", jitter=True),
    ("assemblyhands", "pose"): OfficialClass(
        "assembly", "assembly_dataset.py:371-392 (boxes), 403 (scale 1.75), 688-712 (switches, validity)",
        _switches("is_j2d_loss", "is_j3d_loss"), box="source", crop_scale=1.75, validity="box", valid_type=int,
        joints_valid="annotation", joints_valid_dtype="float32", integer_centre=True, jitter=True,
        needs_3d=True),  # it reads every frame's extrinsics and joint_3d at load (:219-231): KeyError without them
    ("h2o", "pose"): OfficialClass(
        "h2o3d", "h2o_dataset.py:164-179 (boxes), 181 (scale), 224-233, 475-497 (switches, validity)",
        _switches("is_j2d_loss", "is_j3d_loss", "is_beta_loss", "is_pose_loss", "is_cam_loss"),
        box="joints", pose="h2o", beta="row", valid_type=np.float64, extra_targets=("mano.trans",)),
    ("egoexo4d", "pose"): OfficialClass(
        "egoexo", "ego_exo_dataset.py:154-180 (boxes), 182 (scale), 469-500 (switches, validity)",
        _switches("is_j2d_loss", "is_j3d_loss"), box="joints", joints_for_box="valid", validity="visible",
        joints_valid="visible", extra_targets=("joints3d_valid",)),
    ("epichands", "pose"): OfficialClass(
        "epic", "epic_dataset.py:135-161 (boxes), 196 (scale), 483-508 (switches, validity)",
        _switches("is_j2d_loss"), box="joints", joints_for_box="valid", validity="visible", joints_valid="visible",
        j3d="zeros", intrinsics="weak_perspective", meta_keys=()),
    ("visor", "grasp"): OfficialClass(
        "epic_grasp", "epic_grasp_dataset.py:102-128 (boxes), 130 (scale), 416-455 (switches, grasp, validity)",
        _switches("is_grasp_loss"), box="source", validity="box", joints_valid="zeros", j2d="zeros", j3d="zeros",
        grasp=True, grasp_valid_float=True, intrinsics="weak_perspective", bbox_og="image"),
    ("visor", "mask"): OfficialClass(
        "epic_seg", "epic_seg_dataset.py:118-178 (boxes, masks), 180 (scale), 466-501 (switches, validity)",
        _switches("is_mask_loss"), box="source", validity="box", joints_valid="zeros", j2d="zeros", j3d="zeros",
        grasp_valid_float=True, render=True, intrinsics="weak_perspective", bbox_og="image"),
    ("ego4d", "grasp"): OfficialClass(
        "ego_grasp", "ego_grasp_dataset.py:102-128 (boxes), 130 (scale), 416-455 (switches, grasp, validity)",
        _switches("is_grasp_loss"), box="source", validity="box", joints_valid="zeros", j2d="zeros", j3d="zeros",
        grasp=True, grasp_valid_float=True, intrinsics="weak_perspective", bbox_og="image"),
    ("ego4d", "mask"): OfficialClass(
        "ego_seg", "ego_seg_dataset.py:118-178 (boxes, masks), 180 (scale), 466-501 (switches, validity)",
        _switches("is_mask_loss"), box="source", validity="box", joints_valid="zeros", j2d="zeros", j3d="zeros",
        grasp_valid_float=True, render=True, intrinsics="weak_perspective", bbox_og="image"),
}


def official_class(dataset: str, task: str) -> OfficialClass:
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    found = CLASSES.get((dataset, task))
    if found is None:
        known = ", ".join(f"{d} ({t})" for d, t in CLASSES)
        raise ValueError(f"no official WildHands dataset class reads {dataset} for task {task!r}; the classes are: "
                         f"{known}")
    return found


@dataclass
class HandSource:
    """What an official class reads of one hand, from a handdata row (image pixels, metres, mano21)."""

    joints_2d: np.ndarray  # (21, 2); (0, 0) where the source has none, as the official dummy hands hold
    joints_valid: np.ndarray  # (21,) float: the class's per-joint 2D validity before its hand validity
    valid: float  # the class's hand validity (before is_valid)
    box: np.ndarray | None = None  # the source box x0, y0, x1, y1 in image px (box == "source")
    joints_3d: np.ndarray = field(default_factory=lambda: np.zeros((21, 3), np.float32))
    joints_3d_valid: np.ndarray = field(default_factory=lambda: np.zeros(21))
    pose: np.ndarray | None = None
    beta: np.ndarray | None = None
    trans: np.ndarray | None = None
    grasp: int | None = None
    mask: dict | None = None  # RLE in image px
    unoccluded: bool | None = None


def hand_source(spec: OfficialClass, row: dict, side: str, box_layer_columns: dict, mask_source: str) -> HandSource:
    """The hand of `row` on `side` as `spec`'s class reads it. `box_layer_columns`: the row's label-layer values
    for this side (det_bbox, det_mask, grasp, unoccluded) from the layer that gives the boxes, or {}."""
    joints = row.get(f"{side}_joints_2d")
    joints_2d = np.zeros((21, 2)) if joints is None else np.nan_to_num(np.asarray(joints, np.float64))
    annotated = np.asarray(row[f"{side}_joints_valid"], bool)
    if row.get(f"{side}_joints_2d_valid") is not None:  # Ego-Exo4D: 2D validity of its own
        annotated = np.asarray(row[f"{side}_joints_2d_valid"], bool)
    present = bool(row[f"{side}_valid"])
    meta = row_meta(row)
    if spec.name == "egoexo":  # a joint without a 2D annotation is (0, 0) (ego_exo_dataset.py:107-109)
        joints_2d = np.where(annotated[:, None], joints_2d, 0.0)
    hand = HandSource(joints_2d=joints_2d, joints_valid=annotated.astype(np.float64), valid=float(present))
    if spec.name == "assembly":  # the raw ego_data joint_valid, not the hand's presence (assembly_dataset.py:707),
        # where the row gives the joint a position: a frame kept without joints, or a joint behind the camera, has
        # none (the raw flag says 1 there; the class never loads such a frame)
        raw = meta.get("joint_valid")
        if raw is not None:
            raw = np.asarray(raw, bool)
            part = raw[ASSEMBLYHANDS42_SIDES[side]][ASSEMBLYHANDS21_TO_MANO21]
            placed = np.isfinite(np.asarray(joints, np.float64)).all(1) if joints is not None else np.zeros(21, bool)
            hand.joints_valid = (part & placed).astype(np.float64)
        box = row.get(f"{side}_bbox")
        hand.box = np.asarray(box, np.float64) if present and box is not None else None
    if spec.validity == "visible":
        hand.valid = float(annotated.sum() > 3)  # "at least 3 joints are visible": the code is > 3
    if spec.j3d == "row" and row.get(f"{side}_joints_3d") is not None:
        hand.joints_3d = np.nan_to_num(np.asarray(row[f"{side}_joints_3d"], np.float32))
    if spec.name == "egoexo":
        hand.joints_3d_valid = np.asarray(row[f"{side}_joints_valid"], np.float64)
        hand.joints_3d = np.where(hand.joints_3d_valid[:, None] > 0, hand.joints_3d, 0).astype(np.float32)
    if spec.pose == "row" and row.get(f"{side}_mano_pose") is not None:
        hand.pose = np.asarray(row[f"{side}_mano_pose"], np.float64)
    if spec.beta == "row" and row.get(f"{side}_mano_shape") is not None:
        hand.beta = np.array(row[f"{side}_mano_shape"], np.float32)  # a copy: row arrays may be read-only views
    if spec.pose == "h2o":  # H2O's own fit (flat_hand_mean=True), as h2o_dataset.py:86-95 reads it
        fit = meta.get(f"{side}_mano_flat_hand_mean")
        if fit is not None:
            hand.pose, hand.trans = np.asarray(fit["pose"], np.float64), np.asarray(fit["trans"], np.float32)
    if spec.box == "source" and spec.name != "assembly":
        box = box_layer_columns.get("det_bbox")
        if box is None and present and row.get(f"{side}_bbox") is not None and not box_layer_columns:
            box = row[f"{side}_bbox"]  # no label layer: the row's own hand box
        hand.box = None if box is None else np.asarray(box, np.float64)
        hand.valid = float(hand.box is not None)
        grasp = box_layer_columns.get("grasp")
        hand.grasp = None if grasp is None else int(grasp)
        hand.unoccluded = box_layer_columns.get("unoccluded")
        hand.mask = box_layer_columns.get("det_mask") if mask_source == "predicted" else row.get(f"{side}_mask")
    return hand
