"""Ego-Exo4D hand pose (Grauman et al., CVPR 2024), the Aria (egocentric) view: one row per annotated frame.

Reads (formats/assemblyhands_egoexo4d_h2o.md §2; EGO4D/ego-exo4d-egopose handpose/data_preparation):
  ROOT/takes.json                                           take_uid -> take_name, the Aria camera (capture.cameras)
  ROOT/annotations/splits.json                              optional: split_to_take_uids (raw route filter)
  ROOT/annotations/ego_pose/{split}/camera_pose/<uid>.json  K (3x3, the undistorted 512x512 camera) and per-frame
                                                            3x4 world -> camera extrinsics (m): {aria: {camera_intrinsics,
                                                            camera_extrinsics: {frame: E}}}, or the pre-2024
                                                            {frame: {aria: {camera_intrinsics, camera_extrinsics}}}
  DIR/annotation/{manual,auto}/ego_pose_gt_anno_{split}_public.json
                                                            the official baseline's processed ground truth (DIR =
                                                            --processed, default ROOT): {uid: {frame: {<side>_hand_3d
                                                            (21, 3) camera frame, m, <side>_hand_2d (21, 2) px,
                                                            <side>_hand_bbox, <side>_hand_valid_3d} | [] per field}}
  DIR/image/undistorted/{split}/<take_name>/<frame:06d>.jpg the baseline's undistorted 512x512 Aria frames (landscape)
  ROOT/annotations/ego_pose/{split}/hand/{annotation,automatic}/<uid>.json
                                                            raw annotations (world frame, m), read when the processed
                                                            file is absent

Two routes, named in the manifest (counts.observed: takes_from_processed_gt or takes_from_raw_annotations):
- processed: the baseline's own output, as it is. Invalid joints are NaN (`NaN` tokens); the wrist's 3D is always
  there (the baseline restores it for its wrist offset) while its valid flag may be false.
- raw: the baseline's rules applied to the raw files (dataloader.py, written here independently): a manual 3D joint
  needs num_views_for_3d >= 3; a hand without its wrist has nothing; joints failing the bone-length and angle check
  are dropped; world -> camera with the frame's extrinsics; a joint is valid when it projects inside the 512x512
  image (as the baseline tests it: a joint behind the camera can, counted as joints_behind_camera_kept; the option
  in_front_only drops them, skipped joint_behind_camera), within 30 px of its 2D annotation (the wrist is exempt
  from that test); a hand needs 10 valid joints; its box is the valid projections padded by 20 px. One rule is not applied: the Aria
  valid-pixel mask, which needs the device calibration and projectaria's distortion model.
Joints are in the OpenPose order (wrist, then each finger _1 proximal to _4 tip) and remapped to mano21. 2D joints
are the annotation's in the 512x512 image; a valid joint whose 2D annotation is missing (the wrist can be) gets its
projection, counted as `joints_2d_projected`; `{side}_joints_2d_valid` says which joints have a 2D annotation (a
joint can be annotated in 2D and invalid in 3D). Frames whose image is missing are counted (`image_missing`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Iterator

import ijson
import numpy as np

from handdata.core import geometry, linalg
from handdata.core.converter import Unit, unit_id
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.core.options import ImageMode
from handdata.io.fields import MAX_FRAME, Array, Int, Invalid, ListOf, Num, Optional, Record, Str, check
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import OPENPOSE21_TO_MANO21
from handdata.io.jsonfiles import read_json, streaming
from handdata.core.options import SourceOptions, option
from handdata.core.schema import SIDES

DATASET = "egoexo4d"
ROOT_HELP = "The Ego-Exo4D download (takes.json, annotations/ego_pose/...)."
ROOT_MARKER = "takes.json"  # what ROOT holds (a wrong folder level is located from it)
LICENSE = ("Ego-Exo4D is distributed under the Ego-Exo4D license agreement (https://ego-exo4d-data.org); "
           "it binds these shards.")
IMAGE_SIZE = (512, 512)  # the undistorted Aria frame (W, H), f = 150
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
JOINT_NAMES = ("wrist", *(f"{finger}_{k}" for finger in FINGERS for k in (1, 2, 3, 4)))  # OpenPose order
NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]*"  # a take name or camera id: one plain path component
MIN_VIEWS = 3  # manual 3D joints triangulated from fewer views are dropped (dataloader.py)
MIN_VALID_JOINTS = 10  # config.py valid_kpts_num_thresh
REPROJECTION_PX = 30.0  # config.py reproj_error_threshold
BOX_PADDING_PX = 20.0  # config.py bbox_padding
PARENT = np.array([0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19])  # OpenPose tree
BONE_LIMITS_M = np.array([(0.06, 0.12) if j in (5, 9, 13, 17) else (0.005, 0.08) for j in range(1, 21)])
ANGLE_JOINTS = np.array([1, 2, 3, 5, 6, 7, 9, 10, 11, 13, 14, 15, 17, 18, 19])
ANGLE_MIN_DEG = np.array([100, 90, 90, 60, 70, 80, 60, 70, 80, 60, 70, 80, 60, 70, 80])

MATRIX3 = Array(((3, 3),), min=-1e6, max=1e6)
EXTRINSICS = Array(((3, 4),), min=-1e6, max=1e6)  # world -> camera, metres
POINT3 = Record(x=Num(-1e6, 1e6), y=Num(-1e6, 1e6), z=Num(-1e6, 1e6), num_views_for_3d=Optional(Int(0, 1000)))
POINT2 = Record(x=Num(-1e6, 1e6), y=Num(-1e6, 1e6))
TAKE = Record(take_uid=Str(), take_name=Str(NAME), capture=Record(cameras=ListOf(Record(cam_id=Str()))),
              frame_aligned_videos=Optional(Record()))


class Split(str, Enum):
    train = "train"
    val = "val"


class Annotations(str, Enum):
    manual = "manual"
    auto = "auto"


log = logging.getLogger(__name__)
RAW_FOLDER = {Annotations.manual: "annotation", Annotations.auto: "automatic"}


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.val, "Split to convert.")
    annotations: Annotations = option(Annotations.manual, "Manual annotations, or the automatic (pseudo) ones.")
    processed: Path | None = option(None, "The hand-pose baseline's output folder DIR (annotation/, image/); "
                                          "default ROOT.")
    in_front_only: bool = option(False, "Raw route: a joint must also be in front of the camera (the baseline keeps "
                                        "a joint behind it whose projection lands in the image).")


@dataclass(frozen=True)
class EgoExoUnit:
    root: Path
    processed: Path  # DIR: where image/undistorted/ is
    split: str
    uid: str
    take: str
    camera: str  # the Aria camera id, e.g. aria01
    route: str  # "processed" or "raw"
    source: Path  # the processed file (its extract is `extract`) or the take's raw annotation file
    extract: Path | None
    auto: bool
    in_front_only: bool = False


def _paths(root: Path, options: Options) -> tuple[Path, Path, Path]:
    processed = Path(options.processed) if options.processed else root
    gt = processed / "annotation" / options.annotations.value / f"ego_pose_gt_anno_{options.split.value}_public.json"
    raw = root / "annotations" / "ego_pose" / options.split.value / "hand" / RAW_FOLDER[options.annotations]
    return processed, gt, raw


def _image_base(root: Path, processed: Path) -> tuple[Path, str]:
    """(the folder image paths are stored relative to, the processed folder's path in it): ROOT when the processed
    folder is inside it (reference mode resolves paths against ROOT), else the processed folder itself."""
    try:
        return root, processed.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return processed, ""


def camera_pose_path(root: Path, split: str, uid: str) -> Path:
    return root / "annotations" / "ego_pose" / split / "camera_pose" / f"{uid}.json"


# ---------------------------------------------------------------------------------------------- discovery


def explain_empty(root: Path, options: Options) -> str | None:
    """The splits that have hand annotations here (processed GT files or raw annotation folders)."""
    processed = options.processed or root
    found = {p.name.split("_")[-2] for p in (processed / "annotation").glob("*/ego_pose_gt_anno_*_public.json")}
    found |= {p.name for p in (root / "annotations" / "ego_pose").glob("*") if (p / "hand").is_dir()}
    return f"the splits with hand annotations here: {', '.join(sorted(found))} (--split)" if found else None


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    processed, gt, raw = _paths(root, options)
    if ctx.images is ImageMode.reference and not _image_base(root, processed)[0] == root:
        raise HanddataError(processed, None, f"is outside ROOT ({root}): --images reference stores paths under ROOT; "
                                             "embed the images, or place the baseline's output inside ROOT")
    if not gt.is_file() and not raw.is_dir():
        raise HanddataError(gt, None, f"missing, and so is {raw} (run the hand-pose baseline's data preparation, or "
                                      "download the annotations with --benchmarks hand_pose)")
    takes = _Takes(root / "takes.json")
    split = options.split.value
    auto = options.annotations is Annotations.auto

    def unit(uid: str, route: str, source: Path, extract: Path | None = None, frames: int = 0) -> Unit:
        name, camera = takes[uid]
        return Unit(unit_id(name), EgoExoUnit(root, processed, split, uid, name, camera, route, source, extract, auto,
                                                options.in_front_only),
                    frames=frames)

    if gt.is_file():
        found = _extract_processed(gt, takes, ctx)
        out = [unit(uid, "processed", gt, extract, n) for uid, (extract, n) in found.items()]
        ctx.observe("takes_from_processed_gt", len(out))
    else:
        listed = _split_takes(root / "annotations" / "splits.json", split)
        out = []
        for path in sorted(raw.glob("*.json")):
            if listed is not None and path.stem not in listed:
                ctx.skip("take_not_in_split")
            elif takes.usable(path.stem, path, ctx):
                out.append(unit(path.stem, "raw", path))
        ctx.observe("takes_from_raw_annotations", len(out))
    return sorted(out, key=lambda u: u.id)


class _Takes(dict):
    """take_uid -> (take_name, the Aria camera id), streamed from takes.json (every take of the release). A
    malformed take record is an error only when this run uses that take (`usable`)."""

    def __init__(self, path: Path):
        super().__init__()
        self.path, self.bad = path, {}
        with streaming(path, "takes.json") as f:
            for raw in ijson.items(f, "item", use_float=True):
                uid = raw.get("take_uid") if isinstance(raw, dict) else None
                if not isinstance(uid, str):
                    continue
                try:
                    take = check(TAKE, raw, path, f"take {uid}")
                    self[uid] = (take["take_name"], _aria_camera(raw, path, uid))
                except HanddataError as exc:
                    self.bad[uid] = exc
        if not self and not self.bad:
            raise HanddataError(path, None, "no takes (expected a list of take records with take_uid)")

    def usable(self, uid: str, named_by: Path, ctx: Context) -> bool:
        """Whether the take can be converted; when not, says why (an error under the run's policy)."""
        if uid in self:
            return True
        ctx.error(self.bad.get(uid) or HanddataError(self.path, f"take {uid}", f"not listed (named by {named_by})"))
        return False


def _aria_camera(take: dict, path: Path, uid: str) -> str:
    """The take's egocentric camera: the one camera marked is_ego; among several, those with a frame-aligned video,
    then the one named aria* (as the baseline's get_ego_aria_cam_name picks it)."""
    ego = [c["cam_id"] for c in take["capture"]["cameras"] if str(c.get("is_ego")).lower() == "true"]
    if len(ego) > 1:
        ego = [c for c in ego if c in (take.get("frame_aligned_videos") or {})] or ego
    if len(ego) > 1:
        ego = [c for c in ego if "aria" in c.lower()] if sum("aria" in c.lower() for c in ego) == 1 else ego
    if len(ego) != 1:
        raise HanddataError(path, f"take {uid}", f"expected one egocentric camera, found {ego or 'none'}")
    return check(Str(NAME), ego[0], path, f"take {uid} camera")


def _split_takes(path: Path, split: str) -> set[str] | None:
    if not path.is_file():
        return None
    splits = check(Record(split_to_take_uids=Record(**{split: ListOf(Str())})), read_json(path, "splits file"), path)
    return set(splits["split_to_take_uids"][split])


HAND_FIELDS = ("3d", "2d", "bbox", "valid_3d")
PROCESSED_HAND = {"3d": Array(((21, 3),), nulls=True, min=-1e4, max=1e4),
                  "2d": Array(((21, 2),), nulls=True, min=-1e6, max=1e6),
                  "bbox": Array(((4,),), min=-1e6, max=1e6),
                  "valid_3d": Array(((21,),), integer=True, min=0, max=1)}


def _extract_processed(path: Path, takes: _Takes, ctx: Context) -> dict[str, tuple[Path, int]]:
    """Two streaming passes over the processed file (one take in memory at a time): the takes and their frame
    counts, then each wanted take's arrays, written to ctx.scratch/<unit>.npz. Returns uid -> (extract, frames)."""
    counts: dict[str, int] = {}
    with streaming(path, "processed ground truth") as f:
        for uid, frames in ijson.kvitems(f, "", use_float=True):
            if not takes.usable(uid, path, ctx):
                continue
            if not isinstance(frames, dict):
                ctx.error(HanddataError(path, f"take {uid}", f"expected an object of frames, got {type(frames).__name__}"),
                          unit=unit_id(takes[uid][0]))
                continue
            counts[uid] = len(frames)
    if not counts and not ctx.errors:
        raise HanddataError(path, None, "no takes (expected {take_uid: {frame_number: ...}})")
    names = {uid: unit_id(takes[uid][0]) for uid in counts}
    wanted = ctx.wanted(names.values())
    with streaming(path, "processed ground truth") as f:
        for uid, frames in ijson.kvitems(f, "", use_float=True):
            if uid in counts and names[uid] in wanted:
                arrays = _processed_arrays(frames, path, uid, ctx, names[uid])
                np.savez(ctx.scratch / f"{names[uid]}.npz", **arrays)
                counts[uid] = len(arrays["frame"])
    return {uid: (ctx.scratch / f"{names[uid]}.npz", n) for uid, n in sorted(counts.items()) if n}


def _processed_arrays(frames: dict, path: Path, uid: str, ctx: Context, unit: str) -> dict[str, np.ndarray]:
    rows = []
    for key, entry in frames.items():
        item = f"take {uid} frame {key}"
        try:
            frame = check(Int(0, MAX_FRAME), int(key) if key.isdigit() else key, path, item)
            if not isinstance(entry, dict):
                raise HanddataError(path, item, f"expected an object, got {type(entry).__name__}")
            rows.append((frame, [_processed_hand(entry, side, path, item) for side in SIDES]))
        except HanddataError as exc:
            ctx.error(exc, unit=unit)
    rows.sort(key=lambda r: r[0])
    n = len(rows)
    out = {"frame": np.array([r[0] for r in rows], np.int64).reshape(n),
           "present": np.zeros((n, 2), bool), "j3": np.full((n, 2, 21, 3), np.nan), "j2": np.full((n, 2, 21, 2), np.nan),
           "bbox": np.full((n, 2, 4), np.nan), "valid": np.zeros((n, 2, 21), bool)}
    for i, (_, hands) in enumerate(rows):
        for s, hand in enumerate(hands):
            if hand is not None:
                out["present"][i, s] = True
                out["j3"][i, s], out["j2"][i, s], out["bbox"][i, s], out["valid"][i, s] = hand
    return out


def _processed_hand(entry: dict, side: str, path: Path, item: str):
    """(3D, 2D, box, valid) of one side, or None for an absent hand (`[]`, as the baseline writes it)."""
    values = {name: entry.get(f"{side}_hand_{name}") for name in HAND_FIELDS}
    if values["3d"] is None or values["3d"] == []:
        return None
    try:
        j3 = PROCESSED_HAND["3d"](values["3d"], f"{side}_hand_3d")
        j2 = (np.full((21, 2), np.nan) if values["2d"] in (None, [])
              else PROCESSED_HAND["2d"](values["2d"], f"{side}_hand_2d"))
        bbox = np.full(4, np.nan) if values["bbox"] in (None, []) else PROCESSED_HAND["bbox"](values["bbox"], f"{side}_hand_bbox")
        valid = (np.isfinite(j3).all(1) if values["valid_3d"] in (None, [])
                 else PROCESSED_HAND["valid_3d"](values["valid_3d"], f"{side}_hand_valid_3d").astype(bool))
    except Invalid as exc:
        raise HanddataError(path, item, str(exc)) from None
    return j3, j2, bbox, valid & np.isfinite(j3).all(1)


# ------------------------------------------------------------------------------------------------ convert


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    job: EgoExoUnit = unit.payload
    cameras = _CameraPose(camera_pose_path(job.root, job.split, job.uid), job.camera)
    if job.route == "processed":
        with np.load(job.extract) as extract:
            data = {k: extract[k] for k in extract.files}
        data["K"] = np.stack([cameras.intrinsics(int(f)) for f in data["frame"]]).reshape(-1, 4)
        _refuse_portrait(data, job)
    else:
        data = _raw_arrays(job, cameras, ctx)
    if not len(data["frame"]):
        return
    yield from _frames(data, job, ctx)


class _CameraPose:
    """A take's camera_pose file, either layout: K (fx, fy, cx, cy) and the 3x4 world -> camera of a frame."""

    def __init__(self, path: Path, camera: str):
        self.path, self.camera = path, camera
        data = read_json(path, "camera pose file")
        if not isinstance(data, dict):
            raise HanddataError(path, None, "expected an object")
        current = data.get(_camera_key(data, camera))
        if isinstance(current, dict) and "camera_intrinsics" in current:
            self.layout = "current"
            self.K = self._k(current.get("camera_intrinsics"), camera)
            per_frame = current.get("camera_extrinsics")
            self.extrinsics = per_frame if isinstance(per_frame, dict) else {}
        else:  # before March 2024: {frame: {camera: {camera_intrinsics, camera_extrinsics}}}
            self.layout = "per_frame"
            self.frames = {k: v[_camera_key(v, camera)] for k, v in data.items()
                           if isinstance(v, dict) and isinstance(v.get(_camera_key(v, camera)), dict)}
            if not self.frames:
                raise HanddataError(path, None, f"no {camera!r} camera (neither {{{camera}: {{camera_intrinsics, "
                                                "camera_extrinsics}}} nor {frame: {" + camera + ": ...}})")
            self.K = None

    def _k(self, value, where: str) -> np.ndarray:
        K = check(MATRIX3, value, self.path, f"{where} camera_intrinsics")
        k4 = geometry.intrinsics_from_matrix(K)
        if not (k4[:2] > 0).all():
            raise HanddataError(self.path, f"{where} camera_intrinsics", f"focal lengths must be positive: {k4[:2]}")
        return k4

    def intrinsics(self, frame: int) -> np.ndarray:
        if self.K is not None:
            return self.K
        entry = self.frames.get(str(frame)) or next(iter(self.frames.values()))
        return self._k(entry.get("camera_intrinsics"), f"frame {frame} {self.camera}")

    def extrinsics_of(self, frame: int) -> np.ndarray | None:
        """3x4 world -> camera (m), or None when the file has none for the frame."""
        value = (self.extrinsics.get(str(frame)) if self.layout == "current"
                 else (self.frames.get(str(frame)) or {}).get("camera_extrinsics"))
        return None if value is None else check(EXTRINSICS, value, self.path, f"frame {frame} {self.camera} extrinsics")


def _camera_key(entries: dict, camera: str) -> str:
    """`camera` (e.g. aria01) if the object has it, else its one aria* key (the docs write "aria")."""
    if camera in entries:
        return camera
    arias = [k for k in entries if isinstance(k, str) and k.lower().startswith("aria")]
    return arias[0] if len(arias) == 1 else camera


def _refuse_portrait(data: dict, job: EgoExoUnit) -> None:
    """The baseline's --portrait_view rotates the 2D joints (not the 3D) and writes other images: 2D that fit the
    projection of the 3D only after that rotation come from such a run, which handdata does not read."""
    valid = data["valid"] & np.isfinite(data["j2"]).all(-1)
    if valid.sum() < 10:
        return
    with np.errstate(invalid="ignore", divide="ignore"):
        projected = geometry.project(data["j3"], data["K"][:, None, :])
    landscape = np.linalg.norm(projected - data["j2"], axis=-1)[valid]
    h = IMAGE_SIZE[1]
    portrait_2d = np.stack([h - 1 - projected[..., 1], projected[..., 0]], -1)
    portrait = np.linalg.norm(portrait_2d - data["j2"], axis=-1)[valid]
    if np.median(landscape) > REPROJECTION_PX and np.median(portrait) < np.median(landscape) / 4:
        raise HanddataError(job.source, f"take {job.uid}", "the 2D joints are in the portrait view (the baseline's "
                                                           "--portrait_view); prepare the data without it")


# ------------------------------------------------------------------------------------------- the raw route


def _raw_arrays(job: EgoExoUnit, cameras: _CameraPose, ctx: Context) -> dict[str, np.ndarray]:
    """The baseline's rules applied to a take's raw annotation file (module docstring), as processed-route arrays."""
    annotation = read_json(job.source, "hand annotation file")
    if not isinstance(annotation, dict):
        raise HanddataError(job.source, None, "expected an object of frames")
    frames, world, anno_2d, extrinsics = [], [], [], []
    for key in sorted(annotation, key=lambda k: (len(k), k)):
        item = f"frame {key}"
        try:
            frame = check(Int(0, MAX_FRAME), int(key) if key.isdigit() else key, job.source, item)
            points = _raw_frame(annotation[key], job, item)
            if points is None:
                ctx.skip("frame_no_3d")
                continue
            E = cameras.extrinsics_of(frame)
            if E is None:
                ctx.skip("frame_no_camera_pose")
                continue
        except HanddataError as exc:
            ctx.error(exc)
            continue
        frames.append(frame)
        world.append(points[0])
        anno_2d.append(points[1])
        extrinsics.append(E)
    n = len(frames)
    if not n:
        return {"frame": np.zeros(0, np.int64)}
    K = np.stack([cameras.intrinsics(f) for f in frames]).reshape(n, 4)
    world = np.array(world).reshape(n, 2, 21, 3)
    anno_2d = np.array(anno_2d).reshape(n, 2, 21, 2)
    extrinsics = np.array(extrinsics).reshape(n, 3, 4)
    world[~np.isfinite(world[:, :, :1]).all(-1).repeat(21, 2)] = np.nan  # no wrist: nothing of that hand
    world[implausible_joints(world)] = np.nan
    cam = linalg.transform(extrinsics[:, None], world)  # (n, 2, 21, 3) camera frame; fixed-order products
    with np.errstate(invalid="ignore", divide="ignore"):
        projected = geometry.project(cam, K[:, None, :])
    in_image = _in_image(projected)  # the baseline's test: a joint behind the camera can pass it (z < 0 flips x, y)
    behind = in_image & (cam[..., 2] <= 0)
    if job.in_front_only:
        ctx.skip("joint_behind_camera", int(behind.sum()))
        in_image &= ~behind
    else:
        ctx.observe("joints_behind_camera_kept", int(behind.sum()))
    anno_2d = np.where(_in_image(anno_2d)[..., None], anno_2d, np.nan)
    error = np.linalg.norm(projected - anno_2d, axis=-1)
    close = error <= REPROJECTION_PX  # NaN (no 2D annotation) is not close
    close[..., 0] = True  # the wrist is exempt (its region is ambiguous, dataloader.py)
    valid = in_image & close
    present = valid.sum(-1) >= MIN_VALID_JOINTS
    ctx.skip("hand_under_10_valid_joints", int(((valid.sum(-1) > 0) & ~present).sum()))
    j3 = np.where(valid[..., None], cam, np.nan)
    j3[..., 0, :] = cam[..., 0, :]  # the wrist stays, valid or not (as the baseline keeps it)
    j3[~present] = np.nan
    bbox = np.full((n, 2, 4), np.nan)
    for i, s in zip(*np.nonzero(present)):
        uv = projected[i, s][valid[i, s]]
        bbox[i, s] = np.clip([*(uv.min(0) - BOX_PADDING_PX), *(uv.max(0) + BOX_PADDING_PX)], 0,
                             [IMAGE_SIZE[0] - 1, IMAGE_SIZE[1] - 1] * 2)
    keep = present.any(1)
    ctx.skip("frame_no_valid_hand", int((~keep).sum()))
    return {"frame": np.array(frames, np.int64)[keep], "present": present[keep], "j3": j3[keep],
            "j2": np.where(present[..., None, None], anno_2d, np.nan)[keep], "bbox": bbox[keep],
            "valid": (valid & present[..., None])[keep], "K": K[keep]}


def _raw_frame(value: Any, job: EgoExoUnit, item: str) -> tuple[np.ndarray, np.ndarray] | None:
    """World 3D (2, 21, 3) and Aria 2D (2, 21, 2) of a frame (NaN where missing), right hand first; None without 3D."""
    if not isinstance(value, list) or not value or not isinstance(value[0], dict):
        raise HanddataError(job.source, item, "expected a list holding one annotation object")
    entry = value[0]
    points_3d = entry.get("annotation3D") or {}
    views = entry.get("annotation2D") or {}
    points_2d = (views.get(_camera_key(views, job.camera)) or {}) if isinstance(views, dict) else {}
    if not isinstance(points_3d, dict) or not isinstance(points_2d, dict):
        raise HanddataError(job.source, item, "annotation3D and annotation2D must be objects")
    if not points_3d:
        return None
    world, image = np.full((2, 21, 3), np.nan), np.full((2, 21, 2), np.nan)
    for s, side in enumerate(SIDES):
        for j, joint in enumerate(JOINT_NAMES):
            name = f"{side}_{joint}"
            if name in points_3d:
                point = check(POINT3, points_3d[name], job.source, f"{item} annotation3D {name}")
                if job.auto or (point["num_views_for_3d"] or 0) >= MIN_VIEWS:
                    world[s, j] = point["x"], point["y"], point["z"]
            if name in points_2d:
                point = check(POINT2, points_2d[name], job.source, f"{item} annotation2D {job.camera} {name}")
                image[s, j] = point["x"], point["y"]
    return world, image


def _in_image(uv: np.ndarray) -> np.ndarray:
    w, h = IMAGE_SIZE
    with np.errstate(invalid="ignore"):
        return (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)


def implausible_joints(hands: np.ndarray) -> np.ndarray:
    """(..., 21, 3) OpenPose-order hands in metres -> (..., 21) joints whose bone to the parent is too short or too
    long, or whose angle (parent, joint, child) is too sharp (the baseline's joint_dist_angle_check thresholds).
    A NaN comparison is False: missing joints flag nothing."""
    bones = np.linalg.norm(hands[..., 1:, :] - hands[..., PARENT[1:], :], axis=-1)
    bad = np.zeros(hands.shape[:-1], bool)
    with np.errstate(invalid="ignore"):
        bad[..., 1:] = (bones < BONE_LIMITS_M[:, 0]) | (bones > BONE_LIMITS_M[:, 1])
        to_parent = hands[..., PARENT[ANGLE_JOINTS], :] - hands[..., ANGLE_JOINTS, :]
        to_child = hands[..., ANGLE_JOINTS + 1, :] - hands[..., ANGLE_JOINTS, :]
        cos = (to_parent * to_child).sum(-1) / ((np.linalg.norm(to_parent, axis=-1) + 1e-8)
                                                * (np.linalg.norm(to_child, axis=-1) + 1e-8))
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        bad[..., ANGLE_JOINTS] |= angle < ANGLE_MIN_DEG
    return bad


# ------------------------------------------------------------------------------------------------- frames


def _frames(data: dict, job: EgoExoUnit, ctx: Context) -> Iterator[Frames]:
    folder = Path("image") / "undistorted" / job.split / job.take
    names = [f"{f:06d}.jpg" for f in data["frame"]]
    exists = np.array([(job.processed / folder / name).is_file() for name in names], bool)
    ctx.skip("image_missing", int((~exists).sum()))
    if not exists.any():
        log.warning("take %s: none of its %d images is under %s (the baseline's image step not run, or another "
                    "--processed folder?)", job.take, len(names), job.processed / folder)
        return
    data = {k: v[exists] for k, v in data.items()}
    n = len(data["frame"])
    hands = {}
    for s, side in enumerate(SIDES):
        j3 = data["j3"][:, s][:, OPENPOSE21_TO_MANO21]
        j2 = data["j2"][:, s][:, OPENPOSE21_TO_MANO21].copy()
        valid = data["valid"][:, s][:, OPENPOSE21_TO_MANO21] & np.isfinite(j3).all(-1)
        # 2D validity of its own: a joint annotated in 2D whose 3D is invalid is still a 2D target (WildHands'
        # ego_exo_dataset.py:96-120 reads j2d by name, apart from j3d)
        annotated_2d = np.isfinite(j2).all(-1) & data["present"][:, s][:, None]
        missing_2d = valid & ~np.isfinite(j2).all(-1)
        if missing_2d.any():  # a valid joint without its 2D annotation (the wrist is exempt from the 2D test)
            with np.errstate(invalid="ignore", divide="ignore"):
                projected = geometry.project(j3, data["K"])
            j2[missing_2d] = projected[missing_2d]
            ctx.observe("joints_2d_projected", int(missing_2d.sum()))
        valid &= np.isfinite(j2).all(-1)
        hands[side] = Hand(valid=data["present"][:, s], joints_2d=j2, joints_valid=valid, joints_3d=j3,
                           bbox=data["bbox"][:, s], joints_2d_valid=annotated_2d)
    base, prefix = _image_base(job.root, job.processed)
    images = [ImageRef.under(base, str(Path(prefix) / folder / name), job.source) for name, ok in zip(names, exists) if ok]
    yield Frames(
        dataset=DATASET, split=job.split, sequence=job.take, camera=job.camera, frame=data["frame"], images=images,
        hands=hands, intrinsics=data["K"], meta=[{"take_uid": job.uid, "route": job.route} for _ in range(n)],
        expected_size=np.tile(IMAGE_SIZE, (n, 1)), expected_size_note="(the baseline's undistorted Aria frame)",
        label_file=job.source)
