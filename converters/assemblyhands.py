"""AssemblyHands (Ohkawa et al., CVPR 2023), egocentric: one row per image, both hands, 2D + 3D joints.

Reads, under ROOT = the folder holding annotations/ and images/ (formats/assemblyhands_egoexo4d_h2o.md §1;
facebookresearch/assemblyhands-toolkit src/dataset/AssemblyHands-Ego/dataset.py):
  annotations/{split}/assemblyhands_{split}_ego_data_v1-1.json   COCO-like: images[] {id, file_name, width, height,
                                                                 seq_name, camera "HMC_<serial>", frame_idx},
                                                                 annotations[] {image_id, joint_valid (42),
                                                                 bbox {right, left: [x0, y0, x1, y1] | null}}
  annotations/{split}/assemblyhands_{split}_joint_3d_v1-1.json   annotations[seq]["%06d"] = {world_coord (42, 3) mm,
                                                                 joint_valid (42,) or (42, 1)}
  annotations/{split}/assemblyhands_{split}_ego_calib_v1-1.json  calibration[seq] = {intrinsics[cam] 3x3,
                                                                 extrinsics["%06d"][cam] 3x4 world -> camera, mm}
  images/<file_name>                                             rectified monochrome JPEGs (no distortion)

- 42 joints: right 0-20, left 21-41, each hand in the InterHand2.6M layout; remapped to mano21.
- Camera frame: X_cam = R @ X_world + t (mm), then / 1000 -> metres; 2D = the pinhole projection with K.
- Calibration keys carry the `_mono10bit` suffix that `images[].camera` lacks (either form is accepted).
- A side whose box is null is absent. A joint is valid when ego_data's `annotations[].joint_valid` says so, as the
  toolkit's dataset.py and WildHands read it, and it lies in front of the camera (the joint_3d file's own
  `joint_valid`, which only the toolkit's visualizer reads, is kept in meta beside it; joints where the two
  disagree are counted in the manifest, `counts.observed.joint_valid_3d_disagrees`). The frame's 3x4 world ->
  camera extrinsics (mm) are in meta too: WildHands' test mode reads them.
- An image whose frame has no extrinsics for its camera, or no 3D joints, keeps its boxes but has no joints;
  it is counted (`joints_no_extrinsics`, `joints_no_joint_3d`). The toolkit's own filter (>= 10 valid joints per crop) is a
  training choice and is not applied.
"""

from __future__ import annotations

from array import array
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import ijson
import numpy as np

from handdata.core import geometry, linalg
from handdata.core.converter import Unit, unit_id
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.io.fields import MAX_FRAME, AnyOf, Array, Choice, Int, Invalid, Optional, Record, Str, check
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import ASSEMBLYHANDS21_TO_MANO21, ASSEMBLYHANDS42_SIDES
from handdata.io.jsonfiles import streaming
from handdata.core.options import SourceOptions, option
from handdata.core.schema import SIDES

DATASET = "assemblyhands"
ROOT_HELP = "The folder holding annotations/ and images/."
ROOT_MARKER = "annotations"  # what ROOT holds (a wrong folder level is located from it)
LICENSE = "AssemblyHands (Assembly101) is distributed for non-commercial research under CC BY-NC 4.0 (https://assemblyhands.github.io); it binds these shards."
ANNOTATION_VERSION = "v1-1"
CALIB_SUFFIX = "_mono10bit"
NUM_JOINTS = 42
MM_PER_M = 1000.0
NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]*"  # a sequence or camera name: one plain path component
# What the three annotation files hold (the fields read; others are ignored). formats/assemblyhands_egoexo4d_h2o.md §1
BOX = Optional(AnyOf((Choice(("None",)), Array(((4,),), min=-1e6, max=1e6)), "[x0, y0, x1, y1] or null"))  # x0, y0, x1, y1 px; null or "None": side absent
IMAGE = Record(id=Int(), file_name=Str(), seq_name=Str(NAME), camera=Str(NAME), frame_idx=Int(0, MAX_FRAME),
               width=Optional(Int(1, 100_000)), height=Optional(Int(1, 100_000)))
ANNOTATION = Record(image_id=Int(), joint_valid=Array(((NUM_JOINTS,), (NUM_JOINTS, 1))), bbox=Record(right=BOX, left=BOX))
JOINTS_3D = Record(world_coord=Array(((NUM_JOINTS, 3),), min=-1e7, max=1e7),  # mm: within 10 km of the origin
                   joint_valid=Optional(Array(((NUM_JOINTS,), (NUM_JOINTS, 1)))))
INTRINSICS = Array(((3, 3),), min=-1e6, max=1e6)
EXTRINSICS = Array(((3, 4),), min=-1e7, max=1e7)  # world -> camera, mm


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"
    demo = "demo"


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.train, "Split to convert.")


@dataclass(frozen=True)
class AssemblyHandsUnit:
    """One (sequence, camera): its extracts, written at discovery from the three annotation files."""

    root: Path
    split: str
    seq: str
    camera: str  # HMC_<serial>, without the calibration's _mono10bit suffix
    ego: Path  # <unit>.ego.npz: frame_idx, image_id, file_name, size, box, joint_valid
    calib: Path  # <unit>.calib.npz: intrinsics (3, 3), extrinsics (N, 3, 4) world -> camera, mm
    joints: Path | None  # <sequence>.joints.npz: frame_idx, world (M, 42, 3) mm, valid_3d (M, 42)


def annotation_path(root: Path, split: str, kind: str) -> Path:
    """kind: ego_data, joint_3d or ego_calib."""
    return root / "annotations" / split / f"assemblyhands_{split}_{kind}_{ANNOTATION_VERSION}.json"


# ---------------------------------------------------------------------------------------------- discovery


def source_version(root: Path, options) -> str | None:
    """The annotation version the file names state (`..._v1-1.json`), recorded in the manifest's provenance."""
    return ANNOTATION_VERSION

def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    """One unit per (sequence, camera). Each annotation file is streamed once (ijson: one sequence in memory at a
    time, never the whole file as Python objects) and its part of every unit this run converts is written to
    ctx.scratch: <unit>.ego.npz, <unit>.calib.npz, and <sequence>.joints.npz (3D joints once per frame, shared
    by the sequence's cameras). Workers read only their unit's extracts."""
    split = options.split.value
    frames, wanted = _read_ego_data(annotation_path(root, split, "ego_data"), ctx)
    needed = {key: frame_idx for key, frame_idx in frames.items() if unit_id(*key) in wanted}
    _read_calibration(annotation_path(root, split, "ego_calib"), needed, ctx)
    _read_joints(annotation_path(root, split, "joint_3d"), needed, ctx)
    out = []
    for (seq, camera), frame_idx in sorted(frames.items()):
        uid = unit_id(seq, camera)
        joints = ctx.scratch / f"{unit_id(seq)}.joints.npz"
        payload = AssemblyHandsUnit(root, split, seq, camera, ego=ctx.scratch / f"{uid}.ego.npz",
                                    calib=ctx.scratch / f"{uid}.calib.npz", joints=joints if joints.exists() else None)
        out.append(Unit(uid, payload, frames=len(frame_idx)))
    return out


class _Annotations:
    """Every annotation of ego_data in compact columns (about 110 bytes each, no per-item Python objects):
    joint_valid as 42 bytes, boxes as 8 doubles (NaN = null side). A malformed one keeps only why, to be
    reported with its image's name."""

    def __init__(self, path: Path):
        self.path = path
        self.row_of: dict[int, int] = {}  # image id -> row (-1: more than one annotation; -2: malformed)
        self.joint_valid = bytearray()
        self.boxes = array("d")
        self.malformed: dict[int, str] = {}

    def add(self, index: int, ann, ctx: Context) -> None:
        try:
            image_id = Int()(ann.get("image_id") if isinstance(ann, dict) else ann, "image_id")
        except Invalid as exc:  # no image to report it with
            ctx.error(HanddataError(self.path, f"annotation {index}", str(exc)))
            return
        if image_id in self.row_of:
            self.row_of[image_id] = -1
            return
        try:
            value = ANNOTATION(ann)
        except Invalid as exc:
            self.malformed[image_id] = str(exc)
            self.row_of[image_id] = -2
            return
        boxes = [np.full(4, np.nan) if isinstance(b, str) or b is None else b for b in
                 (value["bbox"]["right"], value["bbox"]["left"])]  # null or "None": the side is absent
        self.row_of[image_id] = len(self.boxes) // 8
        self.joint_valid += (value["joint_valid"].reshape(-1) > 0).astype(np.uint8).tobytes()
        self.boxes.extend(np.concatenate(boxes).tolist())

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.boxes) // 8
        return (np.frombuffer(bytes(self.joint_valid), np.uint8).reshape(n, NUM_JOINTS).astype(bool),
                np.frombuffer(self.boxes, np.float64).reshape(n, 2, 4))


def _read_ego_data(path: Path, ctx: Context) -> tuple[dict[tuple[str, str], np.ndarray], set[str]]:
    """Two streaming passes: annotations (compact, by image id), then images joined to them and grouped by
    unit. Writes <unit>.ego.npz for the units this run converts; returns every unit's frame numbers (sorted)
    and the ids of the units this run converts."""
    annotations = _Annotations(path)
    with streaming(path, "annotation file") as f:
        for index, ann in enumerate(ijson.items(f, "annotations.item", use_float=True)):
            annotations.add(index, ann, ctx)
    joint_valid, boxes = annotations.arrays()
    units: dict[tuple[str, str], dict[str, list | array]] = {}
    seen = used = 0
    with streaming(path, "annotation file") as f:
        for index, raw in enumerate(ijson.items(f, "images.item", use_float=True)):
            seen += 1
            found = _image_and_row(index, raw, annotations, ctx)
            if found is None:
                continue
            image, row = found
            used += 1
            key = (image["seq_name"], _camera_name(image["camera"]))
            if key not in units:
                units[key] = {"frame_idx": array("q"), "image_id": array("q"), "size": array("q"),
                              "row": array("q"), "file_name": []}
            unit = units[key]
            unit["frame_idx"].append(image["frame_idx"])
            unit["image_id"].append(image["id"])
            unit["size"].extend((image["width"] or -1, image["height"] or -1))
            unit["row"].append(row)
            unit["file_name"].append(image["file_name"])
    if not seen:
        raise HanddataError(path, None, "no images (missing key 'images' or an empty list)")
    if len(annotations.row_of) > used:
        ctx.skip("annotation_without_image", len(annotations.row_of) - used)
    frames = {}
    wanted = ctx.wanted(unit_id(*key) for key in units)
    for key in sorted(units):
        unit = units.pop(key)
        frame_idx = np.frombuffer(unit["frame_idx"], np.int64)
        order = np.argsort(frame_idx, kind="stable")
        if len(np.unique(frame_idx)) != len(frame_idx):
            raise HanddataError(path, f"{key[0]} {key[1]}", "two images of one camera share a frame_idx")
        frames[key] = frame_idx[order]
        if unit_id(*key) not in wanted:
            continue
        rows = np.frombuffer(unit["row"], np.int64)[order]
        np.savez(ctx.scratch / f"{unit_id(*key)}.ego.npz", frame_idx=frame_idx[order],
                 image_id=np.frombuffer(unit["image_id"], np.int64)[order],
                 file_name=np.array(unit["file_name"], dtype=str)[order],
                 size=np.frombuffer(unit["size"], np.int64).reshape(-1, 2)[order],
                 box=boxes[rows], joint_valid=joint_valid[rows])
    return frames, wanted


def _image_and_row(index: int, raw, annotations: _Annotations, ctx: Context) -> tuple[dict, int] | None:
    """An image record checked against IMAGE, and its annotation row; None when there is none (counted) or
    either is bad (reported)."""
    path = annotations.path
    name = raw.get("id", index) if isinstance(raw, dict) else index
    try:
        image = check(IMAGE, raw, path, f"image {name}")
        item = f"image {image['id']} ({image['file_name']})"
        row = annotations.row_of.get(image["id"])
        if row is None:
            ctx.skip("no_annotation")
            return None
        if row == -1:
            raise HanddataError(path, item, "several annotations for one image, expected 1")
        if row == -2:
            raise HanddataError(path, item, f"its annotation: {annotations.malformed[image['id']]}")
        return image, row
    except HanddataError as exc:
        seq, camera = (raw.get("seq_name"), raw.get("camera")) if isinstance(raw, dict) else (None, None)
        unit = unit_id(seq, _camera_name(camera)) if isinstance(seq, str) and isinstance(camera, str) else None
        ctx.error(exc, unit=unit)
        return None


def _camera_name(camera: str) -> str:
    """images[].camera is 'HMC_21176875'; calib keys are 'HMC_21176875_mono10bit'. Rows use the short form."""
    return camera[: -len(CALIB_SUFFIX)] if camera.endswith(CALIB_SUFFIX) else camera


def _calib_entry(table, camera: str) -> tuple[str, object]:
    """(key, value) of a camera in a calibration dict, under its `_mono10bit` key or, failing that, the short one."""
    if not isinstance(table, dict):
        return camera, None
    key = camera + CALIB_SUFFIX if camera + CALIB_SUFFIX in table else camera
    return key, table.get(key)


def _units_by_sequence(frames: dict[tuple[str, str], np.ndarray]) -> dict[str, list[tuple[str, np.ndarray]]]:
    by_seq: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
    for (seq, camera), frame_idx in frames.items():
        by_seq[seq].append((camera, frame_idx))
    return by_seq


def _read_calibration(path: Path, frames: dict[tuple[str, str], np.ndarray], ctx: Context) -> None:
    """Stream calibration[seq]; write <unit>.calib.npz: K (3, 3) and the unit's per-frame 3x4 world->camera (mm),
    NaN where missing."""
    by_seq = _units_by_sequence(frames)
    written = set()
    with streaming(path, "annotation file") as f:
        for seq, seq_calib in ijson.kvitems(f, "calibration", use_float=True):
            if not isinstance(seq_calib, dict):
                seq_calib = {}
            for camera, frame_idx in by_seq.get(seq, []):
                K = np.full((3, 3), np.nan)
                extrinsics = np.full((len(frame_idx), 3, 4), np.nan)
                key, value = _calib_entry(seq_calib.get("intrinsics"), camera)
                if value is not None:
                    try:
                        K = check(INTRINSICS, value, path, f"{seq} intrinsics {key}")
                    except HanddataError as exc:
                        ctx.error(exc, unit=unit_id(seq, camera))
                per_frame = seq_calib.get("extrinsics")
                per_frame = per_frame if isinstance(per_frame, dict) else {}
                for i, frame in enumerate(frame_idx):
                    key, Rt = _calib_entry(per_frame.get(f"{frame:06d}"), camera)
                    if Rt is None:
                        continue
                    try:
                        extrinsics[i] = check(EXTRINSICS, Rt, path, f"{seq} extrinsics {frame:06d} {key}")
                    except HanddataError as exc:  # under skip the frame keeps its boxes, without joints
                        ctx.error(exc, unit=unit_id(seq, camera))
                np.savez(ctx.scratch / f"{unit_id(seq, camera)}.calib.npz", intrinsics=K, extrinsics=extrinsics)
                written.add((seq, camera))
    for seq, camera in set(frames) - written:  # a sequence the calibration file does not list
        np.savez(ctx.scratch / f"{unit_id(seq, camera)}.calib.npz", intrinsics=np.full((3, 3), np.nan),
                 extrinsics=np.full((len(frames[(seq, camera)]), 3, 4), np.nan))


def _read_joints(path: Path, frames: dict[tuple[str, str], np.ndarray], ctx: Context) -> None:
    """Stream annotations[seq]; write <seq>.joints.npz: the frames any camera of the sequence needs, with
    (42, 3) world mm (NaN where missing) and (42,) validity."""
    by_seq = _units_by_sequence(frames)
    listed = 0
    with streaming(path, "annotation file") as f:
        for seq, seq_joints in ijson.kvitems(f, "annotations", use_float=True):
            listed += 1
            if seq not in by_seq:
                continue
            if not isinstance(seq_joints, dict):
                ctx.error(HanddataError(path, f"annotations.{seq}", "expected {\"%06d\" frame: {world_coord, "
                                        "joint_valid}}: its frames have no 3D"), unit=unit_id(seq, by_seq[seq][0][0]))
                seq_joints = {}
            needed = np.unique(np.concatenate([frame_idx for _, frame_idx in by_seq[seq]]))
            world = np.full((len(needed), NUM_JOINTS, 3), np.nan)
            valid_3d = np.zeros((len(needed), NUM_JOINTS), dtype=bool)
            for i, frame in enumerate(needed):
                entry = seq_joints.get(f"{frame:06d}")
                if entry is None:
                    continue
                try:
                    entry = check(JOINTS_3D, entry, path, f"{seq} frame {frame:06d}")
                except HanddataError as exc:
                    ctx.error(exc, unit=unit_id(seq, by_seq[seq][0][0]))
                    continue
                world[i] = entry["world_coord"]
                # joint_valid is stored as (42,) or (42, 1) (UNVERIFIED): reshape(-1) reads both
                valid_3d[i] = True if entry["joint_valid"] is None else entry["joint_valid"].reshape(-1) > 0
            np.savez(ctx.scratch / f"{unit_id(seq)}.joints.npz", frame_idx=needed, world=world, valid_3d=valid_3d)
    if not listed:  # a list, another file, or an empty object: no frame would have 3D
        raise HanddataError(path, None, "holds no annotations {seq: {\"%06d\" frame: {world_coord, joint_valid}}} "
                            "(not AssemblyHands' joint_3d file?)")


# ------------------------------------------------------------------------------------------------ convert


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    """The unit's frames: boxes from ego_data, 3D joints from joint_3d moved into this camera, 2D by projection."""
    job: AssemblyHandsUnit = unit.payload
    with np.load(job.ego) as ego, np.load(job.calib) as calib:
        data = {k: ego[k] for k in ego.files}
        K, data["extrinsics"] = calib["intrinsics"], calib["extrinsics"]
    n = len(data["frame_idx"])
    data["world"] = np.full((n, NUM_JOINTS, 3), np.nan)
    data["valid_3d"] = np.zeros((n, NUM_JOINTS), dtype=bool)
    if job.joints is not None:
        with np.load(job.joints) as joints:
            rows = np.searchsorted(joints["frame_idx"], data["frame_idx"])  # every unit frame is in there
            data["world"], data["valid_3d"] = joints["world"][rows], joints["valid_3d"][rows]
    if not np.isfinite(K).all():
        raise HanddataError(annotation_path(job.root, job.split, "ego_calib"), f"{job.seq} {job.camera}",
                            "no intrinsics for this camera")
    if n:
        yield _frames(data, K, job, ctx)


def camera_frame_joints(world_mm: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """World joints (N, J, 3) in mm -> camera frame (N, J, 3) in metres: X_cam = R X + t, then / 1000."""
    return linalg.transform(extrinsics, world_mm) / MM_PER_M  # products in a fixed order (core/linalg.py)


def _frames(data: dict[str, np.ndarray], K: np.ndarray, job: AssemblyHandsUnit, ctx: Context) -> Frames:
    """Frames of the unit (`data`: per-frame arrays; K: the camera's 3x3 intrinsics, rectified images)."""
    n = len(data["frame_idx"])
    k4 = geometry.intrinsics_from_matrix(K)
    has_pose = np.isfinite(data["extrinsics"]).all((1, 2))
    has_3d = np.isfinite(data["world"]).all((1, 2))
    ctx.skip("joints_no_extrinsics", int((~has_pose & has_3d).sum()))  # rows kept, with boxes but no joints
    ctx.skip("joints_no_joint_3d", int((~has_3d).sum()))
    joints_cam = camera_frame_joints(np.nan_to_num(data["world"]), np.nan_to_num(data["extrinsics"]))
    joints_cam[~(has_pose & has_3d)] = np.nan
    hands = {}
    for side in SIDES:
        part = ASSEMBLYHANDS42_SIDES[side]
        j3 = joints_cam[:, part][:, ASSEMBLYHANDS21_TO_MANO21]  # 42 -> this side's 21 -> mano21
        j2, in_front = geometry.project_in_front(j3, k4)
        box = data["box"][:, SIDES.index(side)]
        present = np.isfinite(box).all(1)  # a null box: this side is not annotated
        annotated = data["joint_valid"][:, part][:, ASSEMBLYHANDS21_TO_MANO21] & present[:, None]
        # The toolkit (dataset.py) and WildHands (assembly_dataset.py) take validity from ego_data alone; the 3D
        # file's joint_valid is kept in meta, and where the two disagree it is counted.
        with_3d = annotated & (has_pose & has_3d)[:, None]
        ctx.observe("joint_valid_3d_disagrees", int((with_3d != (data["valid_3d"][:, part][:, ASSEMBLYHANDS21_TO_MANO21]
                                                               & with_3d)).sum()))
        ctx.observe("joints_behind_camera", int((with_3d & ~in_front).sum()))  # not projectable: invalid
        hands[side] = Hand(valid=present, joints_2d=j2, joints_valid=annotated & in_front, joints_3d=j3, bbox=box)
    ego_data = annotation_path(job.root, job.split, "ego_data")
    images = [ImageRef.under(job.root / "images", name, ego_data, f"image {image_id}")
              for name, image_id in zip(data["file_name"], data["image_id"])]
    images = [ImageRef(f"images/{ref.rel}", file=ref.file, problem=ref.problem) for ref in images]
    return Frames(
        dataset=DATASET, split=job.split, sequence=job.seq, camera=job.camera, frame=data["frame_idx"],
        images=images, hands=hands,
        intrinsics=np.repeat(k4[None], n, axis=0),
        meta=[{"image_id": int(image_id), "joint_valid": jv.astype(int).tolist(), "joint_valid_3d": v3.astype(int).tolist(),
               "extrinsics_mm": None if not np.isfinite(rt).all() else rt.tolist()}  # 3x4 world -> camera
              for image_id, jv, v3, rt in zip(data["image_id"], data["joint_valid"], data["valid_3d"], data["extrinsics"])],
        meta_channels=True, expected_size=data["size"],
        expected_size_note="(the size ego_data gives; the intrinsics are for it)",
        label_file=ego_data)
