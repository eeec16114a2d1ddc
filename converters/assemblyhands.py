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
- A side whose box is null is absent. A joint is valid when both the annotation's and the 3D joint_valid say so
  (both raw arrays are kept in meta) and it lies in front of the camera.
- An image whose frame has no extrinsics for its camera, or no 3D joints, keeps its boxes but has no joints;
  it is counted (`joints_no_extrinsics`, `joints_no_joint_3d`). The toolkit's own filter (>= 10 valid joints per crop) is a
  training choice and is not applied.
"""

from __future__ import annotations

import gc
import json
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa

from handdata import geometry
from handdata.converter import Unit, unit_id
from handdata.errors import Context, HanddataError
from handdata.joints import ASSEMBLYHANDS_TO_MANO21
from handdata.media import load_images
from handdata.schema import SIDES, frame_schema

DATASET = "assemblyhands"
ANNOTATION_VERSION = "v1-1"
CALIB_SUFFIX = "_mono10bit"
NUM_JOINTS = 42
SIDE_JOINTS = {"right": slice(0, 21), "left": slice(21, 42)}
MM_PER_M = 1000.0
BATCH_ROWS = 256


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"
    demo = "demo"


@dataclass(frozen=True)
class Options:
    split: Split = Split.train


def annotation_path(root: Path, split: str, kind: str) -> Path:
    """kind: ego_data, joint_3d or ego_calib."""
    return root / "annotations" / split / f"assemblyhands_{split}_{kind}_{ANNOTATION_VERSION}.json"


# ---------------------------------------------------------------------------------------------- discovery


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    """One unit per (sequence, camera). The three annotation files are read once, one at a time, into compact
    per-unit arrays in ctx.scratch; workers read only their unit's extract."""
    split = Split(options.split).value
    frames = _read_ego_data(annotation_path(root, split, "ego_data"), ctx)
    _add_calibration(annotation_path(root, split, "ego_calib"), frames, ctx)
    _add_joints(annotation_path(root, split, "joint_3d"), frames, ctx)
    out = []
    for (seq, camera), unit_frames in sorted(frames.items()):
        uid = unit_id(seq, camera)
        path = ctx.scratch / f"{uid}.npz"
        np.savez(path, **unit_frames.arrays())
        out.append(Unit(uid, {"root": str(root), "split": split, "seq": seq, "camera": camera,
                              "extract": str(path)}, frames=len(unit_frames.image_ids)))
    return out


class _UnitFrames:
    """What one (sequence, camera) needs, gathered from the three files in turn."""

    def __init__(self):
        self.image_ids: list[int] = []
        self.frame_idx: list[int] = []
        self.file_names: list[str] = []
        self.sizes: list[tuple[int, int]] = []
        self.boxes: list[np.ndarray] = []  # (2, 4) right, left; NaN = null
        self.joint_valid: list[np.ndarray] = []  # (42,) annotation's joint_valid
        self.intrinsics = np.full((3, 3), np.nan)
        self.extrinsics: np.ndarray | None = None  # (N, 3, 4) mm; NaN = missing
        self.world: np.ndarray | None = None  # (N, 42, 3) mm; NaN = missing
        self.valid_3d: np.ndarray | None = None  # (N, 42)

    def arrays(self) -> dict[str, np.ndarray]:
        n = len(self.image_ids)
        return {
            "image_id": np.array(self.image_ids, np.int64), "frame_idx": np.array(self.frame_idx, np.int64),
            "file_name": np.array(self.file_names, dtype=str), "size": np.array(self.sizes, np.int64).reshape(n, 2),
            "box": np.array(self.boxes, np.float64).reshape(n, 2, 4),
            "joint_valid": np.array(self.joint_valid, np.int8).reshape(n, NUM_JOINTS),
            "intrinsics": self.intrinsics, "extrinsics": self.extrinsics, "world": self.world,
            "valid_3d": self.valid_3d,
        }


def _load_json(path: Path, top_key: str) -> dict:
    try:
        with open(path, "rb") as f:
            value = json.load(f)
    except FileNotFoundError:
        raise HanddataError(path, None, "missing annotation file") from None
    except json.JSONDecodeError as exc:
        raise HanddataError(path, None, f"malformed JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(value, dict) or top_key not in value:
        raise HanddataError(path, None, f"missing key {top_key!r}")
    return value


def _box(value, where: Path, item: str) -> np.ndarray:
    if value is None or value == "None":
        return np.full(4, np.nan)
    box = np.asarray(value, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not np.isfinite(box).all():
        raise HanddataError(where, item, f"bbox is not [x0, y0, x1, y1]: {value!r}")
    return box


def _read_ego_data(path: Path, ctx: Context) -> dict[tuple[str, str], _UnitFrames]:
    data = _load_json(path, "images")
    annotations: dict[int, list[dict]] = defaultdict(list)
    for ann in data.get("annotations", []):
        annotations[ann.get("image_id")].append(ann)
    frames: dict[tuple[str, str], _UnitFrames] = defaultdict(_UnitFrames)
    for image in sorted(data["images"], key=lambda im: (im.get("seq_name", ""), im.get("camera", ""),
                                                        im.get("frame_idx", 0))):
        try:
            for key in ("id", "file_name", "seq_name", "camera", "frame_idx"):
                if key not in image:
                    raise HanddataError(path, f"image {image.get('id')}", f"missing key {key!r}")
            item = f"image {image['id']} ({image['file_name']})"
            anns = annotations.get(image["id"], [])
            if not anns:
                ctx.skip("no_annotation")
                continue
            if len(anns) > 1:
                raise HanddataError(path, item, f"{len(anns)} annotations for one image, expected 1")
            ann = anns[0]
            joint_valid = np.asarray(ann.get("joint_valid", []), dtype=np.float64).reshape(-1)
            if joint_valid.shape != (NUM_JOINTS,):
                raise HanddataError(path, item, f"joint_valid has {joint_valid.size} values, expected 42")
            bbox = ann.get("bbox") or {}
            boxes = np.stack([_box(bbox.get(side), path, item) for side in SIDES])
        except HanddataError as exc:
            ctx.error(exc, unit=unit_id(image.get("seq_name", "?"), image.get("camera", "?")))
            continue
        unit = frames[(image["seq_name"], _camera_name(image["camera"]))]
        unit.image_ids.append(int(image["id"]))
        unit.frame_idx.append(int(image["frame_idx"]))
        unit.file_names.append(image["file_name"])
        unit.sizes.append((int(image.get("width", -1)), int(image.get("height", -1))))
        unit.boxes.append(boxes)
        unit.joint_valid.append(joint_valid > 0)
    del data, annotations
    gc.collect()
    return frames


def _camera_name(camera: str) -> str:
    """images[].camera is 'HMC_21176875'; calib keys are 'HMC_21176875_mono10bit'. Rows use the short form."""
    return camera[: -len(CALIB_SUFFIX)] if camera.endswith(CALIB_SUFFIX) else camera


def _calib_entry(table: dict, camera: str) -> tuple[str, object]:
    """(key, value) of a camera in a calibration dict, under its `_mono10bit` key or, failing that, the short one."""
    key = camera + CALIB_SUFFIX if camera + CALIB_SUFFIX in table else camera
    return key, table.get(key)


def _matrix(value, shape: tuple[int, int], path: Path, item: str) -> np.ndarray:
    try:
        matrix = np.asarray(value, dtype=np.float64).reshape(shape)
    except (TypeError, ValueError):
        raise HanddataError(path, item, f"expected a {shape[0]}x{shape[1]} matrix, got {str(value)[:60]}") from None
    if not np.isfinite(matrix).all():
        raise HanddataError(path, item, f"{shape[0]}x{shape[1]} matrix is not finite")
    return matrix


def _add_calibration(path: Path, frames: dict[tuple[str, str], _UnitFrames], ctx: Context) -> None:
    calibration = _load_json(path, "calibration")["calibration"]
    for (seq, camera), unit in frames.items():
        n = len(unit.image_ids)
        unit.extrinsics = np.full((n, 3, 4), np.nan)
        seq_calib = calibration.get(seq, {})
        try:
            key, K = _calib_entry(seq_calib.get("intrinsics", {}), camera)
            if K is not None:
                unit.intrinsics = _matrix(K, (3, 3), path, f"{seq} intrinsics {key}")
        except HanddataError as exc:
            ctx.error(exc, unit=unit_id(seq, camera))
        per_frame = seq_calib.get("extrinsics", {})
        for i, frame in enumerate(unit.frame_idx):
            key, Rt = _calib_entry(per_frame.get(f"{frame:06d}", {}), camera)
            if Rt is None:
                continue
            try:
                unit.extrinsics[i] = _matrix(Rt, (3, 4), path, f"{seq} extrinsics {frame:06d} {key}")
            except HanddataError as exc:  # under skip the frame keeps its boxes, without joints
                ctx.error(exc, unit=unit_id(seq, camera))
    del calibration
    gc.collect()


def _add_joints(path: Path, frames: dict[tuple[str, str], _UnitFrames], ctx: Context) -> None:
    joints = _load_json(path, "annotations")["annotations"]
    for (seq, camera), unit in frames.items():
        n = len(unit.image_ids)
        unit.world = np.full((n, NUM_JOINTS, 3), np.nan)
        unit.valid_3d = np.zeros((n, NUM_JOINTS), dtype=bool)
        seq_joints = joints.get(seq, {})
        for i, frame in enumerate(unit.frame_idx):
            entry = seq_joints.get(f"{frame:06d}")
            if entry is None:
                continue
            try:
                unit.world[i] = _matrix(entry.get("world_coord"), (NUM_JOINTS, 3), path, f"{seq} frame {frame:06d}")
                # joint_valid is stored as (42,) or (42, 1) (UNVERIFIED): reshape(-1) reads both.
                valid = np.asarray(entry.get("joint_valid", np.ones(NUM_JOINTS)), dtype=np.float64).reshape(-1)
                if valid.size != NUM_JOINTS:
                    raise HanddataError(path, f"{seq} frame {frame:06d}", f"joint_valid has {valid.size} values")
                unit.valid_3d[i] = valid > 0
            except HanddataError as exc:
                unit.world[i] = np.nan
                ctx.error(exc, unit=unit_id(seq, camera))
    del joints
    gc.collect()


# ------------------------------------------------------------------------------------------------ convert


def convert(unit: Unit, options: Options, ctx: Context) -> Iterator[pa.RecordBatch]:
    with np.load(unit.source["extract"]) as npz:
        per_frame = {k: npz[k] for k in npz.files}
    K = per_frame.pop("intrinsics")
    if not np.isfinite(K).all():
        raise HanddataError(annotation_path(Path(unit.source["root"]), unit.source["split"], "ego_calib"),
                            f"{unit.source['seq']} {unit.source['camera']}", "no intrinsics for this camera")
    for start in range(0, len(per_frame["image_id"]), BATCH_ROWS):
        yield from _batch({k: v[start : start + BATCH_ROWS] for k, v in per_frame.items()}, K, unit, ctx)


def camera_frame_joints(world_mm: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """World joints (N, J, 3) in mm -> camera frame (N, J, 3) in metres: X_cam = R X + t, then / 1000."""
    R, t = extrinsics[:, :, :3], extrinsics[:, :, 3]
    return (np.einsum("nij,nkj->nki", R, world_mm) + t[:, None, :]) / MM_PER_M


def _batch(data: dict[str, np.ndarray], K: np.ndarray, unit: Unit, ctx: Context) -> Iterator[pa.RecordBatch]:
    """Rows for a slice of the unit's frames (`data`: per-frame arrays; K: the camera's 3x3 intrinsics)."""
    root = Path(unit.source["root"])
    rels = [f"images/{name}" for name in data["file_name"]]
    loaded = load_images([(root / rel, rel) for rel in rels], ctx.images)
    for exc in loaded.errors:
        ctx.error(exc)
    ok = loaded.ok
    if not ok.any():
        return
    rels = [rel for rel, loaded_ok in zip(rels, ok) if loaded_ok]
    data = {k: v[ok] for k, v in data.items()}
    n = int(ok.sum())
    keep = np.ones(n, dtype=bool)
    for i, (info, size) in enumerate(zip(loaded.infos, data["size"])):
        if size[0] > 0 and (info.width, info.height) != tuple(size):
            keep[i] = False
            ctx.error(HanddataError(root / rels[i], None, f"image is {info.width}x{info.height}, "
                                    f"ego_data says {size[0]}x{size[1]} (the intrinsics are for the latter)"))
    k4 = geometry.intrinsics_from_matrix(K)
    has_pose = np.isfinite(data["extrinsics"]).all((1, 2))
    has_3d = np.isfinite(data["world"]).all((1, 2))
    ctx.skip("joints_no_extrinsics", int((~has_pose & has_3d).sum()))  # rows kept, with boxes but no joints
    ctx.skip("joints_no_joint_3d", int((~has_3d).sum()))
    joints_cam = camera_frame_joints(np.nan_to_num(data["world"]), np.nan_to_num(data["extrinsics"]))
    joints_cam[~(has_pose & has_3d)] = np.nan
    columns: dict[str, object] = {}
    for side in SIDES:
        part = SIDE_JOINTS[side]
        j3 = joints_cam[:, part][:, ASSEMBLYHANDS_TO_MANO21]  # 42 -> this side's 21 -> mano21
        in_front = j3[..., 2] > 0
        j2 = np.where(in_front[..., None], geometry.project(np.where(in_front[..., None], j3, 1.0), k4), np.nan)
        box = data["box"][:, SIDES.index(side)]
        present = np.isfinite(box).all(1)
        valid = (data["joint_valid"][:, part][:, ASSEMBLYHANDS_TO_MANO21] > 0) \
            & data["valid_3d"][:, part][:, ASSEMBLYHANDS_TO_MANO21] & in_front & present[:, None]
        columns[f"{side}_valid"] = present
        columns[f"{side}_joints_2d"] = j2.astype(np.float32)
        columns[f"{side}_joints_3d"] = [j.astype(np.float32) if p else None for j, p in zip(j3, has_pose & has_3d)]
        columns[f"{side}_joints_valid"] = valid
        columns[f"{side}_bbox"] = [b.astype(np.float32) if p else None for b, p in zip(box, present)]
    seq, camera = unit.source["seq"], unit.source["camera"]
    frames = data["frame_idx"]
    columns.update({
        "sample_id": [f"{DATASET}/{seq}/{camera}/{f}" for f in frames],
        "dataset": [DATASET] * n, "split": [unit.source["split"]] * n, "sequence": [seq] * n,
        "camera": [camera] * n, "frame": frames.astype(np.int64), "image": loaded.column,
        "image_width": np.array([i.width for i in loaded.infos], np.int32),
        "image_height": np.array([i.height for i in loaded.infos], np.int32),
        "intrinsics": np.repeat(k4[None].astype(np.float32), n, axis=0),
        "meta": [json.dumps({"image_id": int(image_id), "channels": info.channels,
                             "joint_valid": jv.astype(int).tolist(), "joint_valid_3d": v3.astype(int).tolist()})
                 for image_id, info, jv, v3 in zip(data["image_id"], loaded.infos, data["joint_valid"],
                                                   data["valid_3d"])],
    })
    batch = frame_schema().batch(columns, n)
    yield batch if keep.all() else batch.filter(pa.array(keep))
