"""InterHand2.6M (Moon et al., ECCV 2020), release v1.0: one row per annotated image, both hands, 2D + 3D, MANO.

Reads, under ROOT = the folder holding annotations/ and images/ (formats/next_datasets.md §5; the official loader
facebookresearch/InterHand2.6M@5d0e456 data/InterHand2.6M/dataset.py:38-108, whose reading the rows equal):
  annotations/{split}/InterHand2.6M_{split}_data.json      COCO: images[] {id, file_name, width, height, capture,
                                                           seq_name, camera, frame_idx}, annotations[] {image_id,
                                                           bbox [x, y, w, h], joint_valid (42) or (42, 1),
                                                           hand_type right|left|interacting, hand_type_valid}
  annotations/{split}/InterHand2.6M_{split}_camera.json    {capture: {campos, camrot, focal, princpt: {camera: ..}}}
  annotations/{split}/InterHand2.6M_{split}_joint_3d.json  {capture: {frame_idx: {world_coord (42, 3) mm,
                                                           joint_valid, hand_type, hand_type_valid}}}
  annotations/{split}/InterHand2.6M_{split}_MANO_NeuralAnnot.json (optional: the loader does not read it)
                                                           {capture: {frame_idx: {right, left: {pose 48, shape 10,
                                                           trans 3} | null}}}
  images/{split}/<file_name>                               Capture<c>/<seq_name>/cam<camera>/image<frame>.jpg

- Rows are the loader's datalist: one per annotation (dataset.py:63); an image without one is skipped, counted.
  A unit is one (capture, sequence), every camera of it: `sequence` is `<split>/Capture<c>/<seq_name>`, the
  image folder (captures are numbered per split, images/test/Capture0 is not images/train/Capture0, and sequence
  names repeat across captures), `camera` the data file's camera id, `frame` its frame_idx.
- 42 joints: right 0-20, left 21-41, each hand in the InterHand layout (skeleton.txt), remapped to mano21.
- Validity is the data file's joint_valid with the loader's rule: a hand whose root (wrist, joints 20 and 41) is
  not valid has no valid joint (dataset.py:80-83). Both raw flag sets (data's, and joint_3d's own, which only
  tool/MANO_world_to_camera/convert.py:72 reads) are in meta; joints where they differ are counted.
- Sides: `hand_type` names the hands the image annotates (right, left, both for interacting) -> `{side}_valid`.
  The release fills the world_coord of joints it does not annotate with [1, 1, 1] mm: those joints have no value
  (NaN), and a side the image does not name and with no valid joint has no values (NaN arrays). The annotation's
  box is one hand's for a single-hand image (its `{side}_bbox`); an interacting image's covers both hands and stays
  in meta (its hands get their valid joints' boxes).
- MANO NeuralAnnot fits are smplx MANO with use_pca=False and flat_hand_mean=False (convert.py:32), the schema's
  convention: `{side}_mano_shape` as given, `{side}_mano_pose` with the global orient turned into the camera frame
  (R_cam = camrot R_world, convert.py:101-104) and the 45 articulation values as given. `trans` is in world
  metres and its camera-frame form needs MANO's root joint (convert.py:113-117): it stays in meta,
  `mano_trans_world_m`.
- Images: the decoded size (the data file's width and height are in meta: cam400412's are transposed against its
  JPEGs, InterHand2.6M#157); intrinsics focal, princpt; no distortion (the release gives none).
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import ijson
import numpy as np

from handdata.core import geometry, linalg
from handdata.core.context import Context
from handdata.core.converter import Unit, unit_id
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import INTERHAND21_TO_MANO21
from handdata.core.options import SourceOptions, option
from handdata.core.schema import SIDES
from handdata.io.errors import HanddataError
from handdata.io.fields import MAX_FRAME, AnyOf, Array, Bool, Choice, Int, Invalid, Num, Optional, Record, Str, check
from handdata.io.jsonfiles import streaming

DATASET = "interhand"
ROOT_HELP = "The folder holding annotations/ and images/ (InterHand2.6M v1.0, 5 or 30 fps)."
ROOT_MARKER = "annotations"
LICENSE = ("InterHand2.6M is released by Meta under CC BY-NC 4.0 (https://mks0601.github.io/InterHand2.6M/); "
           "it binds these shards.")
NUM_JOINTS = 42
SIDE_JOINTS = {"right": slice(0, 21), "left": slice(21, 42)}
ROOT_JOINT = {"right": 20, "left": 41}  # the wrists (dataset.py:36)
HAND_TYPES = ("right", "left", "interacting")
MM_PER_M = 1000.0
PLACEHOLDER_MM = 1.0  # the world_coord (x = y = z) the release gives a joint it does not annotate
NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]*"
FLAG = AnyOf((Bool(), Num(0, 1)), "0, 1, true or false")
IMAGE = Record(id=Int(), file_name=Str(), capture=Int(0, 1_000_000), seq_name=Str(NAME), camera=Str(NAME),
               frame_idx=Int(0, MAX_FRAME), width=Optional(Int(1, 100_000)), height=Optional(Int(1, 100_000)))
ANNOTATION = Record(image_id=Int(), bbox=Array(((4,),), min=-1e6, max=1e6),
                    joint_valid=Array(((NUM_JOINTS,), (NUM_JOINTS, 1)), integer=True, min=0, max=1),
                    hand_type=Choice(HAND_TYPES), hand_type_valid=FLAG)
CAMERA_FIELDS = {"campos": Array(((3,),), min=-1e7, max=1e7), "camrot": Array(((3, 3),), min=-10, max=10),
                 "focal": Array(((2,),), min=1e-3, max=1e6), "princpt": Array(((2,),), min=-1e6, max=1e6)}
JOINTS_3D = Record(world_coord=Array(((NUM_JOINTS, 3),), min=-1e7, max=1e7),
                   joint_valid=Optional(Array(((NUM_JOINTS,), (NUM_JOINTS, 1)), integer=True, min=0, max=1)))
MANO_HAND = Optional(Record(pose=Array(((48,),), min=-100, max=100), shape=Array(((10,),), min=-100, max=100),
                            trans=Array(((3,),), min=-1e4, max=1e4)))


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.train, "Split to convert.")


@dataclass(frozen=True)
class InterHandUnit:
    """One (capture, sequence) with every camera of it: its extracts, written at discovery."""

    root: Path
    split: str
    capture: int
    seq: str
    extracts: Path  # <unit>.*.npz in scratch: data (images and annotations), camera, joints, mano


def annotation_path(root: Path, split: str, kind: str) -> Path:
    """kind: data, camera, joint_3d or MANO_NeuralAnnot."""
    return root / "annotations" / split / f"InterHand2.6M_{split}_{kind}.json"


# ---------------------------------------------------------------------------------------------- discovery


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    """One unit per (capture, sequence). The data file is streamed twice (annotations, then images) into compact
    columns; camera, joint_3d and MANO files once each, one capture in memory at a time. Each file's part of every
    unit this run converts goes to ctx.scratch; workers read only their unit's extracts."""
    split = options.split.value
    grouped = _read_data(annotation_path(root, split, "data"), ctx)
    ids = {key: unit_id(f"Capture{key[0]}", key[1]) for key in grouped}
    wanted = ctx.wanted(ids.values())
    needed = {key: data for key, data in grouped.items() if ids[key] in wanted}
    for key, data in needed.items():
        np.savez(_extract(ctx, key, "data"), **data)
    _read_cameras(annotation_path(root, split, "camera"), needed, ctx)
    _read_per_frame(annotation_path(root, split, "joint_3d"), needed, ctx, "joints", _joints_of)
    mano = annotation_path(root, split, "MANO_NeuralAnnot")
    if mano.is_file():
        _read_per_frame(mano, needed, ctx, "mano", _mano_of)
    else:
        ctx.observe("mano_file_absent")
    return [Unit(ids[key], InterHandUnit(root, split, key[0], key[1], ctx.scratch / ids[key]),
                 frames=len(grouped[key]["frame_idx"])) for key in sorted(grouped)]


def _extract(ctx: Context, key: tuple[int, str], kind: str) -> Path:
    return _kind(ctx.scratch / unit_id(f"Capture{key[0]}", key[1]), kind)


def _kind(extracts: Path, kind: str) -> Path:
    return extracts.parent / f"{extracts.name}.{kind}.npz"


class _Annotations:
    """ANNOTATIONs in compact columns (about 60 bytes each): image id, joint_valid (42 bytes), box, hand type and
    its validity. A malformed one keeps only why, to be reported with its image."""

    def __init__(self, path: Path):
        self.path = path
        self.ids, self.boxes = array("q"), array("d")
        self.joint_valid, self.hand_type, self.type_valid = bytearray(), bytearray(), bytearray()
        self.malformed: dict[int, str] = {}

    def add(self, index: int, ann, ctx: Context) -> None:
        try:
            image_id = Int()(ann.get("image_id") if isinstance(ann, dict) else ann, "image_id")
        except Invalid as exc:
            ctx.error(HanddataError(self.path, f"annotation {index}", str(exc)))
            return
        try:
            value = ANNOTATION(ann)
        except Invalid as exc:
            self.malformed[image_id] = str(exc)
            value = None
        self.ids.append(image_id)
        self.boxes.extend([np.nan] * 4 if value is None else value["bbox"].tolist())
        flags = np.zeros(NUM_JOINTS) if value is None else value["joint_valid"].reshape(-1)
        self.joint_valid += flags.astype(np.uint8).tobytes()
        self.hand_type.append(0 if value is None else HAND_TYPES.index(value["hand_type"]))
        self.type_valid.append(0 if value is None else int(bool(value["hand_type_valid"])))

    def index(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sorted image ids, their rows, whether the id has more than one annotation)."""
        ids = np.frombuffer(self.ids, np.int64)
        order = np.argsort(ids, kind="stable")
        ids = ids[order]
        repeated = np.zeros(len(ids), bool)
        repeated[1:] = ids[1:] == ids[:-1]
        repeated[:-1] |= repeated[1:]
        return ids, order, repeated

    def columns(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        n = len(self.ids)
        return {"joint_valid": np.frombuffer(bytes(self.joint_valid), np.uint8).reshape(n, NUM_JOINTS)[rows],
                "box_xywh": np.frombuffer(self.boxes, np.float64).reshape(n, 4)[rows],
                "hand_type": np.frombuffer(bytes(self.hand_type), np.uint8)[rows],
                "hand_type_valid": np.frombuffer(bytes(self.type_valid), np.uint8)[rows]}


def _read_data(path: Path, ctx: Context) -> dict[tuple[int, str], dict[str, np.ndarray]]:
    """Every annotated image grouped by (capture, sequence), sorted by (camera, frame_idx): its image fields
    and its annotation's columns."""
    annotations = _Annotations(path)
    with streaming(path, "annotation file") as f:
        for index, ann in enumerate(ijson.items(f, "annotations.item", use_float=True)):
            annotations.add(index, ann, ctx)
    ids, rows_of, repeated = annotations.index()
    groups: dict[tuple[int, str], dict] = {}
    seen = used = 0
    with streaming(path, "annotation file") as f:
        for index, raw in enumerate(ijson.items(f, "images.item", use_float=True)):
            seen += 1
            try:
                image = check(IMAGE, raw, path, f"image {raw.get('id', index) if isinstance(raw, dict) else index}")
                k = int(np.searchsorted(ids, image["id"]))
                if k == len(ids) or ids[k] != image["id"]:
                    ctx.skip("no_annotation")
                    continue
                item = f"image {image['id']} ({image['file_name']})"
                if repeated[k]:
                    raise HanddataError(path, item, "several annotations for one image, expected 1")
                if image["id"] in annotations.malformed:
                    raise HanddataError(path, item, f"its annotation: {annotations.malformed[image['id']]}")
            except HanddataError as exc:
                ctx.error(exc)
                continue
            used += 1
            group = groups.setdefault((image["capture"], image["seq_name"]), {
                "frame_idx": array("q"), "image_id": array("q"), "json_size": array("q"), "row": array("q"),
                "camera": [], "file_name": []})
            group["frame_idx"].append(image["frame_idx"])
            group["image_id"].append(image["id"])
            group["json_size"].extend((image["width"] or -1, image["height"] or -1))
            group["row"].append(int(rows_of[k]))
            group["camera"].append(image["camera"])
            group["file_name"].append(image["file_name"])
    if not seen:
        raise HanddataError(path, None, "no images (missing key 'images' or an empty list)")
    if len(ids) > used + len(annotations.malformed):
        ctx.skip("annotation_without_image", len(ids) - used - len(annotations.malformed))
    out = {}
    for key in sorted(groups):
        group = groups.pop(key)
        camera = np.array(group["camera"], dtype=str)
        frame_idx = np.frombuffer(group["frame_idx"], np.int64)
        order = np.lexsort((frame_idx, camera))
        if ((camera[order][1:] == camera[order][:-1]) & (frame_idx[order][1:] == frame_idx[order][:-1])).any():
            raise HanddataError(path, f"Capture{key[0]} {key[1]}", "two images of one camera share a frame_idx")
        out[key] = {"frame_idx": frame_idx[order], "camera": camera[order],
                    "image_id": np.frombuffer(group["image_id"], np.int64)[order],
                    "json_size": np.frombuffer(group["json_size"], np.int64).reshape(-1, 2)[order],
                    "file_name": np.array(group["file_name"], dtype=str)[order],
                    **annotations.columns(np.frombuffer(group["row"], np.int64)[order])}
    return out


def _by_capture(needed: dict) -> dict[str, list[tuple[int, str]]]:
    out: dict[str, list] = {}
    for capture, seq in needed:
        out.setdefault(str(capture), []).append((capture, seq))
    return out


def _read_cameras(path: Path, needed: dict, ctx: Context) -> None:
    """Stream {capture: {...}}; write <unit>.camera.npz: the unit's camera ids and, per camera, campos (3) mm,
    camrot (3, 3), focal (2), princpt (2) px; NaN where the file has none (an error, at conversion)."""
    by_capture = _by_capture(needed)
    found: set = set()
    with streaming(path, "annotation file") as f:
        for capture, params in ijson.kvitems(f, "", use_float=True):
            for key in by_capture.get(capture, []):
                cameras = np.unique(needed[key]["camera"])
                values = {name: np.full((len(cameras), *spec.shapes[0]), np.nan)
                          for name, spec in CAMERA_FIELDS.items()}
                for name, spec in CAMERA_FIELDS.items():
                    table = params.get(name) if isinstance(params, dict) else None
                    for c, camera in enumerate(cameras):
                        value = table.get(camera) if isinstance(table, dict) else None
                        if value is None:
                            continue
                        try:
                            values[name][c] = check(spec, value, path, f"capture {capture} {name} {camera}")
                        except HanddataError as exc:
                            ctx.error(exc, unit=unit_id(f"Capture{key[0]}", key[1]))
                np.savez(_extract(ctx, key, "camera"), cameras=cameras, **values)
                found.add(key)
    for key in set(needed) - found:  # a capture the camera file does not list
        cameras = np.unique(needed[key]["camera"])
        np.savez(_extract(ctx, key, "camera"), cameras=cameras,
                 **{name: np.full((len(cameras), *spec.shapes[0]), np.nan) for name, spec in CAMERA_FIELDS.items()})


def _joints_of(entries: list, path: Path, where: str, ctx: Context, unit: str) -> dict[str, np.ndarray]:
    """joint_3d entries (None: absent) -> world (M, 42, 3) mm (NaN: absent), valid_3d (M, 42) int8 (-1: not given)."""
    world = np.full((len(entries), NUM_JOINTS, 3), np.nan)
    valid_3d = np.full((len(entries), NUM_JOINTS), -1, np.int8)
    for i, (frame, entry) in enumerate(entries):
        if entry is None:
            continue
        try:
            value = check(JOINTS_3D, entry, path, f"{where} frame {frame}")
        except HanddataError as exc:
            ctx.error(exc, unit=unit)
            continue
        world[i] = value["world_coord"]
        if value["joint_valid"] is not None:
            valid_3d[i] = value["joint_valid"].reshape(-1)
    return {"world": world, "valid_3d": valid_3d}


def _mano_of(entries: list, path: Path, where: str, ctx: Context, unit: str) -> dict[str, np.ndarray]:
    """MANO entries -> pose (M, 2, 48), shape (M, 2, 10), trans (M, 2, 3) per side (right, left); NaN: none."""
    out = {"pose": np.full((len(entries), 2, 48), np.nan), "shape": np.full((len(entries), 2, 10), np.nan),
           "trans": np.full((len(entries), 2, 3), np.nan)}
    for i, (frame, entry) in enumerate(entries):
        if entry is None:
            continue
        for s, side in enumerate(SIDES):
            try:
                if not isinstance(entry, dict):
                    raise HanddataError(path, f"{where} frame {frame}", f"expected an object, got {entry!r:.40}")
                hand = check(MANO_HAND, entry.get(side), path, f"{where} frame {frame} {side}")
            except HanddataError as exc:
                ctx.error(exc, unit=unit)
                continue
            if hand is not None:
                for name in out:
                    out[name][i, s] = hand[name]
    return out


def _read_per_frame(path: Path, needed: dict, ctx: Context, kind: str, read) -> None:
    """Stream {capture: {frame_idx: entry}} (one capture in memory at a time); write <unit>.<kind>.npz with the
    unit's frames (frame_idx, sorted) and what `read` makes of their entries."""
    by_capture = _by_capture(needed)
    found: set = set()
    with streaming(path, "annotation file") as f:
        for capture, frames in ijson.kvitems(f, "", use_float=True):
            frames = frames if isinstance(frames, dict) else {}
            for key in by_capture.get(capture, []):
                frame_idx = np.unique(needed[key]["frame_idx"])
                entries = [(int(k), frames.get(str(k))) for k in frame_idx]
                uid = unit_id(f"Capture{key[0]}", key[1])
                np.savez(_extract(ctx, key, kind), frame_idx=frame_idx,
                         **read(entries, path, f"capture {capture}", ctx, uid))
                found.add(key)
    for key in set(needed) - found:
        frame_idx = np.unique(needed[key]["frame_idx"])
        np.savez(_extract(ctx, key, kind), frame_idx=frame_idx,
                 **read([(int(k), None) for k in frame_idx], path, "", ctx, ""))


# ------------------------------------------------------------------------------------------------ convert


def _load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def _per_row(table: dict[str, np.ndarray], keys: np.ndarray, wanted: np.ndarray, name: str) -> dict:
    """The rows of a per-frame (or per-camera) table for each of `wanted` (every one of them is in `keys`)."""
    rows = np.searchsorted(keys, wanted)
    return {k: v[rows] for k, v in table.items() if k != name}


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    """The unit's rows: joints moved into each image's camera, projected, the loader's validity, MANO."""
    job: InterHandUnit = unit.payload
    data = _load(_kind(job.extracts, "data"))
    if not len(data["frame_idx"]):
        return
    cams = _load(_kind(job.extracts, "camera"))
    cam = _per_row(cams, cams["cameras"], data["camera"], "cameras")
    joints = _load(_kind(job.extracts, "joints"))
    joints = _per_row(joints, joints["frame_idx"], data["frame_idx"], "frame_idx")
    mano_path = _kind(job.extracts, "mano")
    mano = None
    if mano_path.exists():
        table = _load(mano_path)
        mano = _per_row(table, table["frame_idx"], data["frame_idx"], "frame_idx")
    camera_file = annotation_path(job.root, job.split, "camera")
    given = np.concatenate([cam[k].reshape(len(data["camera"]), -1) for k in CAMERA_FIELDS], 1)
    missing = ~np.isfinite(given).all(1)
    if missing.any():
        raise HanddataError(camera_file, f"capture {job.capture} camera {data['camera'][missing][0]}",
                            "no campos, camrot, focal and princpt for this camera")
    yield _frames(job, data, cam, joints, mano, ctx)


def world_to_camera_m(world_mm: np.ndarray, camrot: np.ndarray, campos_mm: np.ndarray) -> np.ndarray:
    """(N, J, 3) world mm -> camera metres. dataset.py:77 via common/utils/transforms.py:25-27 world2cam:
    X_cam = camrot (X_world - campos): campos is the camera centre in world mm, camrot the world -> camera
    rotation (tool/MANO_world_to_camera/convert.py:66-67 writes the same as t = -camrot campos)."""
    return linalg.transform(camrot, world_mm - campos_mm[:, None, :]) / MM_PER_M


def _frames(job: InterHandUnit, data: dict, cam: dict, joints: dict, mano: dict | None, ctx: Context) -> Frames:
    n = len(data["frame_idx"])
    has_3d = np.isfinite(joints["world"]).all((1, 2))
    ctx.skip("joints_no_joint_3d", int((~has_3d).sum()))  # rows kept, without joints
    cam_m = world_to_camera_m(np.nan_to_num(joints["world"]), cam["camrot"], cam["campos"])
    cam_m[~has_3d] = np.nan
    filler = (joints["world"] == PLACEHOLDER_MM).all(-1) & ~data["joint_valid"].astype(bool)
    cam_m[filler] = np.nan  # no value: the release's filler of a joint it does not annotate
    intrinsics = np.concatenate([cam["focal"], cam["princpt"]], 1)  # fx, fy, cx, cy (dataset.py:75)
    hand_type = np.array(HAND_TYPES)[data["hand_type"]]
    raw_valid = data["joint_valid"].astype(bool) & has_3d[:, None]
    valid_3d = joints["valid_3d"]
    disagree = (valid_3d >= 0) & (valid_3d.astype(bool) != data["joint_valid"].astype(bool))
    ctx.observe("joint_valid_3d_disagrees", int(disagree.sum()))
    ctx.observe("interacting_images", int((hand_type == "interacting").sum()))
    ctx.observe("single_hand_images", int((hand_type != "interacting").sum()))
    ctx.observe("hand_type_not_valid", int((data["hand_type_valid"] == 0).sum()))
    hands, mano_trans = {}, {}
    for s, side in enumerate(SIDES):
        part = SIDE_JOINTS[side]
        root_valid = raw_valid[:, ROOT_JOINT[side]]
        valid = (raw_valid[:, part] & root_valid[:, None])[:, INTERHAND21_TO_MANO21]  # dataset.py:80-83
        ctx.observe("hands_root_not_valid", int((raw_valid[:, part].any(1) & ~root_valid).sum()))
        named = (hand_type == side) | (hand_type == "interacting")
        ctx.observe("valid_joints_of_unnamed_side", int((valid.any(1) & ~named).sum()))
        kept = named | valid.any(1)  # the other side's world_coord holds the release's placeholders
        j3 = np.where(kept[:, None, None], cam_m[:, part][:, INTERHAND21_TO_MANO21], np.nan)
        j2, in_front = geometry.project_in_front(j3, intrinsics)  # cam2pixel, transforms.py:11-16
        ctx.observe("joints_behind_camera", int((valid & ~in_front).sum()))  # no image position: not valid
        box = data["box_xywh"].copy()
        box[:, 2:] += box[:, :2]  # x, y, w, h -> x0, y0, x1, y1
        box[hand_type != side] = np.nan  # an interacting image's box covers both hands: meta only
        pose, shape = _mano_columns(mano, s, cam["camrot"], named)
        mano_trans[side] = None if mano is None else mano["trans"][:, s]
        hands[side] = Hand(valid=named, joints_2d=j2, joints_valid=valid & in_front, joints_3d=j3, bbox=box,
                           mano_pose=pose, mano_shape=shape)
    images = [ImageRef.under(job.root / "images" / job.split, name, annotation_path(job.root, job.split, "data"),
                             f"image {image_id}") for name, image_id in zip(data["file_name"], data["image_id"])]
    images = [ImageRef(f"images/{job.split}/{ref.rel}", file=ref.file, problem=ref.problem) for ref in images]
    return Frames(dataset=DATASET, split=job.split, sequence=f"{job.split}/Capture{job.capture}/{job.seq}",
                  camera=[str(c) for c in data["camera"]], frame=data["frame_idx"], images=images, hands=hands,
                  intrinsics=intrinsics, meta=_meta(data, valid_3d, hand_type, mano_trans, job.capture),
                  meta_channels=True, label_file=annotation_path(job.root, job.split, "data"))


def _mano_columns(mano: dict | None, s: int, camrot: np.ndarray, named: np.ndarray) -> tuple:
    """(pose (N, 48), shape (N, 10)) of side s in the schema's convention, NaN where there is no fit."""
    n = len(camrot)
    if mano is None:
        return np.full((n, 48), np.nan), np.full((n, 10), np.nan)
    pose = mano["pose"][:, s].copy()
    given = np.isfinite(pose).all(1) & named
    world_orient = geometry.axis_angle_to_matrix(np.nan_to_num(pose[:, :3]))
    pose[:, :3] = geometry.matrix_to_axis_angle(linalg.matmul(camrot, world_orient))  # convert.py:101-104
    pose[~given] = np.nan
    return pose, np.where(given[:, None], mano["shape"][:, s], np.nan)


def _meta(data: dict, valid_3d: np.ndarray, hand_type: np.ndarray, mano_trans: dict, capture: int) -> list[dict]:
    out = []
    for i in range(len(data["frame_idx"])):
        trans = {side: (None if v is None or not np.isfinite(v[i]).all() else v[i].tolist())
                 for side, v in mano_trans.items()}
        out.append({"image_id": int(data["image_id"][i]), "capture": capture, "hand_type": str(hand_type[i]),
                    "hand_type_valid": int(data["hand_type_valid"][i]),
                    "joint_valid": data["joint_valid"][i].astype(int).tolist(),  # data's, before the root rule
                    "joint_valid_3d": None if (valid_3d[i] < 0).all() else valid_3d[i].astype(int).tolist(),
                    "bbox_xywh": data["box_xywh"][i].tolist(), "json_size": data["json_size"][i].tolist(),
                    "mano_trans_world_m": trans})
    return out
