"""HO-3D v2/v3 (Hampali et al., CVPR 2020) and H2O-3D (CVPR 2022, the same format with two hands): one row per
listed frame, 3D joints in the OpenCV camera frame, 2D by projection with the frame's camMat.

Reads, under ROOT = the folder holding train/, evaluation/, train.txt and evaluation.txt (formats/next_datasets.md
§3; shreyashampali/ho3d@2fd6ee1 utils/vis_utils.py:400-479, vis_HO3D.py, vis_H2O3D.py, pred.py):
  {train,evaluation}.txt                       one frame a line: <SEQ>/<ID> (pred.py:20-24)
  <split>/<SEQ>/rgb/<ID>.png or .jpg           v2 PNG, v3 JPEG (the official reader tries .png first,
                                               vis_utils.py:434-440); stored as it is
  <split>/<SEQ>/meta/<ID>.pkl                  a dict of numpy arrays (Python 2 pickles: latin1), read by the
                                               project's restricted unpickler
HO-3D meta: handJoints3D (21, 3), camMat (3, 3), handPose (48), handTrans (3), handBeta (10), objRot, objTrans,
objName, objCorners3DRest. H2O-3D: rightHandJoints3D / leftHandJoints3D, rightHandPose / leftHandPose,
rightHandTrans / leftHandTrans, handBeta (vis_H2O3D.py:143-157). The evaluation split gives only the root
(wrist) joint, (3,), and the hand's box {,right,left}HandBoundingBox [x0, y0, x1, y1] (vis_HO3D.py:143-145,
190-192): the row has that one joint valid, its projection, and the box; the other 20 joints are NaN and invalid.

- Camera: HO-3D's annotations are in an OpenGL camera frame (x right, y up, the hand on -z; README.md:131-133):
  X_cv = (x, -y, -z) turns them into the schema's OpenCV frame (x right, y down, z forward), the flip
  project_3D_points applies before projecting (vis_utils.py:412-432). 2D = the pinhole projection with the frame's
  own camMat (intrinsics per row; no distortion).
- Joints are in MANO's order with the tips after (HO3D21_NAMES, by name from vis_HO3D.py's jointsMapManoToSimple),
  metres; remapped to mano21 by name (the identity).
- A frame whose hand field is None (frames without annotation: objRot is None, vis_HO3D.py:123-130) has that hand
  absent. MANO: handPose is a fullpose for flat_hand_mean=True in the OpenGL frame (vis_HO3D.py:57-75), not the
  contract's pose: it stays in meta with handTrans; handBeta goes to `{side}_mano_shape`. The object's name and
  pose (OpenGL) are in meta too; `list_index` is the frame's line in <split>.txt (the order pred.json follows).
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np

from handdata.core.context import Context, listed_lines
from handdata.core.converter import Unit, unit_id
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import HO3D_TO_MANO21, NUM_JOINTS
from handdata.core.options import SourceOptions, option
from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.paths import read_regular
from handdata.io.fields import Array, Invalid, Optional, Str
from handdata.io.safepickle import load_path

DATASET = "ho3d"
ROOT_HELP = "The folder holding train/, evaluation/, train.txt and evaluation.txt (HO-3D v2, v3, or H2O-3D)."
ROOT_MARKER = "train.txt"
LICENSE = ("HO-3D and H2O-3D are for academic, non-commercial research only, without redistribution (their "
           "README's terms of use); they bind these shards.")
CAMERA = "rgb"
LINE = re.compile(r"^(?P<seq>[A-Za-z0-9][A-Za-z0-9_-]*)/(?P<id>\d{1,8})$")
OPENGL_TO_OPENCV = np.array([1.0, -1.0, -1.0])  # diag(1, -1, -1): y and z flipped (vis_utils.py:420)
SIDE_KEYS = {"ho3d": {"right": "hand"}, "h2o3d": {"right": "rightHand", "left": "leftHand"}}
JOINTS = Optional(Array(((NUM_JOINTS, 3), (3,), (1, 3)), min=-1e3, max=1e3))  # metres, OpenGL camera frame
CAM_MAT = Optional(Array(((3, 3),), min=-1e6, max=1e6))
BOX = Optional(Array(((4,),), min=-1e6, max=1e6))
POSE, TRANS, BETA = (Optional(Array(((n,), (1, n)), min=-1e3, max=1e3)) for n in (48, 3, 10))
OBJECT_POSE = Optional(Array(((3,), (3, 1), (1, 3)), min=-1e3, max=1e3))


class Split(str, Enum):
    train = "train"
    evaluation = "evaluation"


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.train, "Split to convert (<split>.txt, <split>/).")
    evaluation_xyz: Path | None = option(None, "With --split evaluation: HO-3D's released evaluation ground truth "
                                               "(evaluation_xyz.json, 21 joints a frame in evaluation.txt's order, "
                                               "OpenGL m): every row gets its 21 joints instead of the root alone.")


@dataclass(frozen=True)
class HO3DUnit:
    root: Path
    split: str
    sequence: str
    frames: tuple[tuple[int, str, int], ...]  # (frame number, the ID as listed, line index in <split>.txt)
    listing: Path
    ground_truth: np.ndarray | None = None  # (frames, 21, 3) OpenGL m from --evaluation-xyz, in `frames` order
    ground_truth_file: Path | None = None


def explain_empty(root: Path, options: Options) -> str | None:
    present = [s.value for s in Split if (root / f"{s.value}.txt").is_file() and (root / f"{s.value}.txt").stat().st_size]
    return f"the split files with lines here: {', '.join(present) or 'none'} (--split)"


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    split = options.split.value
    listing = root / f"{split}.txt"
    try:
        data = read_regular(listing)
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise HanddataError(listing, None, f"missing (HO-3D lists a split's frames in {split}.txt)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise HanddataError(listing, None, f"unreadable ({exc})") from None
    provenance.note(listing, data)
    sequences: dict[str, dict[int, tuple[int, str, int]]] = defaultdict(dict)
    for number, match in listed_lines(text.splitlines(), LINE, listing, "<SEQ>/<ID>", ctx):
        frame = int(match["id"])
        if frame in sequences[match["seq"]]:
            raise HanddataError(listing, f"line {number}", f"{match.string} is listed twice")
        sequences[match["seq"]][frame] = (frame, match["id"], number - 1)  # the 0-based line index
    truth = _ground_truth(options, sum(len(f) for f in sequences.values()))
    out = []
    for seq, frames in sorted(sequences.items()):
        listed = tuple(v for _, v in sorted(frames.items()))
        joints = None if truth is None else truth[[line for _, _, line in listed]]
        out.append(Unit(unit_id(split, seq), HO3DUnit(root, split, seq, listed, listing, joints, options.evaluation_xyz),
                        frames=len(frames)))
    return out


def _ground_truth(options: Options, lines: int) -> np.ndarray | None:
    """evaluation_xyz.json as (lines, 21, 3) OpenGL m, checked against evaluation.txt's length."""
    if options.evaluation_xyz is None:
        return None
    if options.split is not Split.evaluation:
        raise HanddataError(options.evaluation_xyz, None, "--evaluation-xyz is the evaluation split's ground truth: "
                            "use it with --split evaluation")
    from handdata.io.fields import check
    from handdata.io.jsonfiles import read_json

    value = read_json(options.evaluation_xyz, "ground-truth file")
    joints = check(Array(((None, NUM_JOINTS, 3),), min=-1e3, max=1e3), value, options.evaluation_xyz)
    if len(joints) != lines:
        raise HanddataError(options.evaluation_xyz, None, f"{len(joints)} frames, evaluation.txt lists {lines}")
    return joints


@dataclass
class _Frame:
    """What one meta pickle says, checked: per side the joints (21 or 1, 3) OpenGL m, or None; the camera."""

    number: int
    image: str
    line: int
    release: str
    cam: np.ndarray | None
    joints: dict[str, np.ndarray | None]
    boxes: dict[str, np.ndarray | None]
    shape: dict[str, np.ndarray | None]
    meta: dict


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    job: HO3DUnit = unit.payload
    folder = job.root / job.split / job.sequence
    rows = []
    for k, (number, listed, line) in enumerate(job.frames):
        try:
            row = _read(folder, number, listed, line)
        except HanddataError as exc:
            ctx.error(exc)
            continue
        if job.ground_truth is not None and row.joints.get("right") is not None:
            released = job.ground_truth[k]  # the released 21 joints; the pickle holds their root
            ctx.observe("ground_truth_root_differs_1mm", int(np.abs(released[0] - row.joints["right"][0]).max() > 1e-3))
            row.joints["right"] = released
            row.meta["ground_truth"] = "evaluation_xyz.json"
        rows.append(row)
    if not rows:
        return
    n = len(rows)
    cams = np.array([r.cam if r.cam is not None else np.full((3, 3), np.nan) for r in rows])
    k4 = np.stack([cams[:, 0, 0], cams[:, 1, 1], cams[:, 0, 2], cams[:, 1, 2]], -1)  # fx, fy, cx, cy; NaN: none
    hands = {}
    for side in ("right", "left"):
        if not any(side in r.joints for r in rows):
            continue
        joints_3d = np.full((n, NUM_JOINTS, 3), np.nan)
        for i, r in enumerate(rows):
            given = r.joints.get(side)
            if given is None:
                continue
            cv = given * OPENGL_TO_OPENCV  # OpenGL camera (y up, z backward) -> OpenCV (y down, z forward)
            if len(cv) == NUM_JOINTS:
                joints_3d[i] = cv[HO3D_TO_MANO21]  # HO-3D's order -> mano21, by name
            else:
                joints_3d[i, 0] = cv[0]  # the evaluation split's root joint, the wrist
        present = np.array([r.joints.get(side) is not None for r in rows])
        ctx.observe("hand_not_annotated", int((~present).sum()))
        known = np.isfinite(joints_3d).all(-1)
        z = joints_3d[..., 2]
        in_front = known & (z > 0)
        with np.errstate(invalid="ignore", divide="ignore"):  # written out: rows must not depend on a BLAS kernel
            u = k4[:, None, 0] * joints_3d[..., 0] / z + k4[:, None, 2]
            v = k4[:, None, 1] * joints_3d[..., 1] / z + k4[:, None, 3]
        projected = in_front & np.isfinite(k4).all(1)[:, None]
        joints_2d = np.where(projected[..., None], np.stack([u, v], -1), np.nan)
        ctx.observe("joints_behind_camera", int((known & ~in_front).sum()))
        boxes = np.array([r.boxes.get(side) if r.boxes.get(side) is not None else np.full(4, np.nan) for r in rows])
        shape = np.array([r.shape.get(side) if r.shape.get(side) is not None else np.full(10, np.nan) for r in rows])
        hands[side] = Hand(valid=present, joints_3d=joints_3d, joints_valid=in_front & present[:, None],
                           joints_2d=joints_2d, joints_2d_valid=projected & present[:, None], bbox=boxes,
                           mano_shape=np.where(present[:, None], shape, np.nan))
    images = [ImageRef.under(job.root, f"{job.split}/{job.sequence}/rgb/{r.image}", job.listing) for r in rows]
    yield Frames(
        dataset=DATASET, split=job.split, sequence=job.sequence, camera=CAMERA,
        frame=np.array([r.number for r in rows], np.int64), images=images, hands=hands, intrinsics=k4,
        meta=[{"list_index": r.line, "release": r.release, **r.meta} for r in rows], label_file=folder / "meta")


def _read(folder: Path, number: int, listed: str, line: int) -> _Frame:
    path = folder / "meta" / f"{listed}.pkl"
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise HanddataError(path, None, "not a regular file: not read")
    value = load_path(path)
    if type(value) is not dict:
        raise HanddataError(path, None, f"holds a {type(value).__name__}, expected a plain dict of arrays (HO-3D's "
                            "meta pickles)")
    release = "h2o3d" if "rightHandJoints3D" in value or "leftHandJoints3D" in value else "ho3d"
    image = next((f"{listed}{ext}" for ext in (".png", ".jpg") if (folder / "rgb" / f"{listed}{ext}").is_file()),
                 f"{listed}.jpg")  # the official reader's order (vis_utils.py:434-440); missing: the row's error
    try:
        cam = _field(CAM_MAT, value, "camMat")
        if cam is not None and (cam[0, 1] != 0 or cam[2].tolist() != [0, 0, 1]):
            raise Invalid("camMat", f"expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {cam.tolist()}")
        joints, boxes, shape, meta = {}, {}, {}, {}
        for side, prefix in SIDE_KEYS[release].items():
            given = _field(JOINTS, value, f"{prefix}Joints3D")
            joints[side] = None if given is None else given.reshape(-1, 3)
            boxes[side] = _field(BOX, value, f"{prefix}BoundingBox")
            beta = _field(BETA, value, "handBeta")
            shape[side] = None if beta is None else beta.reshape(10)
            pose, trans = _field(POSE, value, f"{prefix}Pose"), _field(TRANS, value, f"{prefix}Trans")
            if pose is not None and trans is not None:
                meta[f"{side}_mano_flat_hand_mean_opengl"] = {"pose": pose.reshape(48).tolist(),
                                                              "trans": trans.reshape(3).tolist()}
        name = value.get("objName")
        if name is not None:
            meta["object"] = Str(r"[A-Za-z0-9_.-]+", 200)(name, "objName")
        for key, out in (("objRot", "object_rot_opengl"), ("objTrans", "object_trans_opengl")):
            pose = _field(OBJECT_POSE, value, key)
            if pose is not None:
                meta[out] = pose.reshape(3).tolist()
    except Invalid as exc:
        raise HanddataError(path, None, str(exc)) from None
    return _Frame(number, image, line, release, cam, joints, boxes, shape, meta)


def _field(spec, value: dict, key: str):
    return spec(value.get(key), key)
