"""ARCTIC (Fan et al., CVPR 2023) into frame rows: one row per (image, view), both hands, 2D + 3D + MANO.

Reads, under ROOT = ARCTIC's `arctic_data/data` (formats/arctic_and_wildhands.md §1-7; zc-alexfan/arctic):
  meta/misc.json                                per subject: ioi_offset, intris_mat (8 x 3x3), image_size (9 x [w, h])
  splits/{protocol}_{split}.npy                 {"data_dict": {"s01/box_grab_01": {cam_coord, 2d, bbox, params}},
                                                 "imgnames": ["./.../images/s01/box_grab_01/0/00010.jpg", ...]}
  splits_json/protocol_{p1,p2}.json             {"train": [...], "val": [...], "test": [...]}, with --processed
  PROCESSED/<sid>/<seq>.npy                     one processed sequence (scripts_data/process_seqs.py), --processed
  cropped_images/<sid>/<seq>/<view>/NNNNN.jpg   view 0: full frame x0.3 (840x600); views 1-8: 1000x1000 crops
  images/<sid>/<seq>/<view>/NNNNN.jpg           full resolution (view 0: 2800x2000, lens-distorted pixels)
  {cropped_images,images}_zips/<sid>/<seq>.zip  the release's zips of those folders (members <view>/NNNNN.jpg,
                                                scripts_data/unzip_download.py:60-82), read as they are where a
                                                sequence is not extracted (under --image-zips, default ROOT)

Follows ARCTIC's own loader (src/datasets/arctic_dataset.py) and WildHands' (hands_light_dataset.py):
- GT row `vidx = image number - misc[sid].ioi_offset`; an image whose row is outside [0, T) is counted as
  skipped (`no_gt_row`), as crop_images.py does.
- p2 = egocentric view 0; p1 = allocentric views 1-8 (split.py::get_selected_views).
- Without a split file, a sequence's images are ARCTIC's split rule, numbers range(10, T - 10) (split.py).
- View 0 stores the undistorted projection `2d.joints.*[vidx, 0]` (what ARCTIC evaluates and WildHands trains
  on) with `params.dist` (OpenCV's 8 rational coefficients); views 1-8 have no distortion.
- valid = `{right,left}_valid[vidx, view] * is_valid[vidx, view]`; ARCTIC has no per-joint validity, so all 21
  joints share the hand's flag. 3D joints are kept for invalid hands too (mocap is real outside the view).
- meta carries ARCTIC's flags and its own box `bbox` (cx, cy, scale; side = 200 * scale px) carried into the
  stored image, as its p1 loader uses it (the ego box becomes (420, 300, 4.2) at x0.3).
- `--split test` is refused: the public release keeps the test ground truth hidden (leaderboard only).
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np

from handdata.core import geometry, linalg
from handdata.core.converter import Unit, unit_id
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.io.fields import MAX_FRAME, Array, Int, ListOf, Optional, Record, Str, check
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.io.jsonfiles import read_json
from handdata.io.lazynpy import LazyNpy
from handdata.io.media import ZipArchive
from handdata.core.options import SourceOptions, option

DATASET = "arctic"
ROOT_HELP = "ARCTIC's arctic_data/data folder (meta/, splits/, cropped_images/ or images/)."
ROOT_MARKER = "meta/misc.json"  # what ROOT holds (a wrong folder level is located from it)
LICENSE = "ARCTIC is distributed under its own licence for non-commercial scientific research (https://arctic.is.tue.mpg.de/license.html), MANO under the MANO licence; both bind these shards."
EGO_VIEW = 0
EGO_IMAGE_SCALE = 0.3  # scripts_data/crop_images.py EGO_IMAGE_SCALE
EGO_FULL_SIZE = (2800, 2000)  # (w, h); processing.py ego_cx = 2800/2, ego_cy = 2000/2
ALLO_CROP_SIZE = 1000  # crop_images.py cap_dim
ALLO_CROP_FACTOR = 1.5  # crop_images.py: 1.5x around the object box
BBOX_UNIT_PX = 200.0  # ARCTIC box side = scale * 200 px
SPLIT_MARGIN = 10  # split.py: "ignore first 10 and last 10 frames as images may be entirely black"
PROTOCOL_VIEWS = {"p1": tuple(range(1, 9)), "p2": (EGO_VIEW,)}
IMAGE_DIRS = {"cropped": "cropped_images", "full": "images"}
SUBJECT = re.compile(r"s\d+")  # s01 .. s10
SEQUENCE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")  # box_grab_01, microwave_use_01_retake: one plain component

# misc.json, per subject (the keys the converter reads; others are ignored)
MISC_SUBJECT = Record(
    ioi_offset=Int(-100_000, 100_000),  # image number = GT row + ioi_offset
    intris_mat=Array(((8, 3, 3),)),  # allocentric K of views 1-8, full-resolution px
    image_size=Optional(Array(((9, 2),), integer=True, min=1, max=100_000)),  # [w, h] of views 0-8
    world2cam=Optional(Array(((8, 4, 4),), min=-1e4, max=1e4)),  # views 1-8, world -> camera, metres
)
SPLITS_JSON = Record(train=ListOf(Str()), val=ListOf(Str()), test=ListOf(Str()))
# Arrays with a view axis, read from a sequence dict: extract name -> key path. Points have 10 view slots
# (slot 9 = distorted ego), rotations / validity / boxes 9 (formats §0.1); slots 0-8 are the same views.
VIEW_ARRAYS = {  # extract name -> (key path, shape of one frame and view)
    "joints_3d_right": (("cam_coord", "joints.right"), (21, 3)),  # (T, 10, 21, 3) metres, camera frame
    "joints_3d_left": (("cam_coord", "joints.left"), (21, 3)),
    "joints_2d_right": (("2d", "joints.right"), (21, 2)),  # (T, 10, 21, 2) full-resolution pixels
    "joints_2d_left": (("2d", "joints.left"), (21, 2)),
    "rot_cam_right": (("cam_coord", "rot_r_cam"), (3,)),  # (T, 9, 3) axis-angle, camera frame
    "rot_cam_left": (("cam_coord", "rot_l_cam"), (3,)),
    "valid_right": (("cam_coord", "right_valid"), ()),  # (T, 9) int64
    "valid_left": (("cam_coord", "left_valid"), ()),
    "is_valid": (("cam_coord", "is_valid"), ()),
    "bbox": (("bbox",), (3,)),  # (T, 9, 3) cx, cy, scale (side = scale * 200 px)
}
# Per-frame arrays: extract name -> (key path, shape of one frame). A constant may be stored once.
FRAME_ARRAYS = {
    "pose_right": (("params", "pose_r"), (45,)),
    "pose_left": (("params", "pose_l"), (45,)),
    "shape_right": (("params", "shape_r"), (10,)),  # (T, 10) tiled, or one (10,) per sequence
    "shape_left": (("params", "shape_l"), (10,)),
}
EGO_ARRAYS = {
    "K_ego": (("params", "K_ego"), (3, 3)),  # (T, 3, 3), the same matrix repeated; or (3, 3)
    "dist": (("params", "dist"), (8,)),  # (T, 8) k1, k2, p1, p2, k3, k4, k5, k6; or (8,)
}
# The object's pose (formats §3.3, §4.4), carried into each row's meta when the file has it (split files do):
OBJECT_ARRAYS = {
    "obj_arti": (("params", "obj_arti"), ()),  # (T,) rad, the top part about z = (0, 0, -1)
    "obj_trans": (("params", "obj_trans"), (3,)),  # (T, 3) world, MILLIMETRES
    "world2ego": (("params", "world2ego"), (4, 4)),  # (T, 4, 4) world -> ego camera, metres
}
OBJECT_VIEW_ARRAYS = {"obj_rot_cam": (("cam_coord", "obj_rot_cam"), (3,))}  # (T, 9, 3) axis-angle, camera frame


class Protocol(str, Enum):
    p1 = "p1"
    p2 = "p2"


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


class ImageSet(str, Enum):
    cropped = "cropped"
    full = "full"


@dataclass(frozen=True)
class Options(SourceOptions):
    protocol: Protocol = option(Protocol.p2, "p2: egocentric view 0; p1: allocentric views 1-8.")
    split: Split = option(Split.train, "Split to convert (train or val; test has no public ground truth).")
    image_set: ImageSet = option(ImageSet.cropped, "cropped (what WildHands trains on) or full resolution.")
    processed: Path | None = option(None, "Folder of processed sequences <sid>/<seq>.npy, read when there is no "
                                          "split file.")
    image_zips: Path | None = option(None, "ARCTIC's downloads/data folder: a sequence whose images ROOT does not "
                                     "hold extracted is read from its release zip there, "
                                     "{cropped_images,images}_zips/<sid>/<seq>.zip (default: ROOT).")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.split is Split.test:  # docs/data/processing.md: the test set ground truth is hidden
            raise HanddataError(None, None, "--split test: ARCTIC keeps its test ground truth hidden (evaluation "
                                "runs on its leaderboard); convert train or val")


@dataclass(frozen=True)
class Subject:
    """What misc.json says of one subject."""

    ioi_offset: int  # image number = GT row + ioi_offset
    intris_mat: tuple  # 8 allocentric 3x3 matrices, full-resolution px
    image_size: tuple | None  # 9 x (w, h): ego, then views 1-8
    world2cam: tuple | None = None  # 8 allocentric 4x4 world -> camera (m), views 1-8


@dataclass(frozen=True)
class ArcticUnit:
    """One sequence and the protocol's views: where its GT is (an extract, or a processed sequence file)."""

    root: Path
    seq: str  # "s01/box_grab_01"
    views: tuple[int, ...]
    subject: Subject
    image_set: str
    split: str
    source_file: Path  # the split file or processed sequence the GT comes from (named in errors)
    gt: Path | None = None  # extract written at discovery from the split file
    processed: Path | None = None  # a processed sequence, read by the worker
    images: tuple[tuple[int, int], ...] | None = None  # (view, image number); None: ARCTIC's split rule
    zip_path: Path | None = None  # the release zip of the sequence's images, when they are not extracted


# ---------------------------------------------------------------------------------------------- discovery


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    """One unit per sequence and the protocol's views (id `<sid>_<seq>_<protocol>`), from the split file or
    from processed sequences."""
    views = PROTOCOL_VIEWS[options.protocol.value]
    misc_path = root / "meta" / "misc.json"
    misc = read_json(misc_path)
    split_path = root / "splits" / f"{options.protocol.value}_{options.split.value}.npy"
    if split_path.is_file():
        with _open_split(split_path) as lazy:
            found = _units_from_split(root, split_path, lazy, misc, misc_path, views, options, ctx)
    elif options.processed is not None:
        found = _units_from_processed(root, misc, misc_path, views, options, ctx)
    else:
        raise HanddataError(split_path, None, "no split file (download ARCTIC's splits.zip), and no --processed "
                            "folder of processed sequences given")
    return [_with_zip(u, options) for u in found]


def _with_zip(unit: Unit, options: Options) -> Unit:
    """A sequence whose image folder is not extracted reads its release zip, when there is one."""
    from dataclasses import replace

    job: ArcticUnit = unit.payload
    folder = IMAGE_DIRS[job.image_set]
    if (job.root / folder / job.seq).is_dir():
        return unit
    archive = (options.image_zips or job.root) / f"{folder}_zips" / f"{job.seq}.zip"
    return replace(unit, payload=replace(job, zip_path=archive)) if archive.is_file() else unit


def _open_split(path: Path) -> LazyNpy:
    """A split file or processed sequence (np.save of a dict) with its arrays left on disk: a split is many GB,
    a processed sequence with --export_verts too; only the arrays a unit needs are read."""
    lazy = LazyNpy(path)
    if not isinstance(lazy.value, dict):
        lazy.close()
        raise HanddataError(path, None, f"expected a pickled dict, found {type(lazy.value).__name__}")
    return lazy


def _units_from_split(root: Path, split_path: Path, lazy: LazyNpy, misc: dict, misc_path: Path,
                      views: tuple[int, ...], options: Options, ctx: Context) -> list[Unit]:
    split = lazy.value
    for key, kind in (("data_dict", dict), ("imgnames", (list, tuple))):
        if key not in split:
            raise HanddataError(split_path, None, f"missing key {key!r} (has {sorted(map(str, split))[:8]})")
        if not isinstance(split[key], kind):
            raise HanddataError(split_path, key, f"expected a {'dict' if kind is dict else 'list'}, found "
                                f"{type(split[key]).__name__}")
    images: dict[str, list[tuple[int, int]]] = defaultdict(list)
    for name in split["imgnames"]:
        seq, view, number = _parse_imgname(name, split_path)
        if view in views:
            images[seq].append((view, number))
        else:
            ctx.skip("view_not_in_protocol")
    uids = {seq: unit_id(*seq.split("/"), options.protocol.value) for seq in images}
    wanted = ctx.wanted(uids.values())
    data_dict = split["data_dict"]
    units_out = []
    for seq in sorted(images):
        uid = uids[seq]
        try:
            if seq not in data_dict:
                raise HanddataError(split_path, seq, "listed in imgnames but missing from data_dict")
            subject = _subject(misc, misc_path, seq)
            gt_path = ctx.scratch / f"{uid}.npz"
            if uid in wanted:  # the arrays of the others stay unread in the split file
                np.savez(gt_path, **extract_sequence(data_dict[seq], views, f"{split_path}: {seq}", lazy.materialize))
        except HanddataError as exc:
            ctx.error(exc, unit=uid)
            continue
        payload = ArcticUnit(root, seq, views, subject, options.image_set.value, options.split.value, split_path,
                             gt=gt_path, images=tuple(sorted(images[seq])))
        units_out.append(Unit(uid, payload, frames=len(images[seq])))
    return units_out


def _units_from_processed(root: Path, misc: dict, misc_path: Path, views: tuple[int, ...], options: Options,
                          ctx: Context) -> list[Unit]:
    json_path = root / "splits_json" / f"protocol_{options.protocol.value}.json"
    seqs = _sequences_of_split(read_json(json_path), options.split.value, json_path)
    units_out = []
    for seq in sorted(seqs):
        sid, name = seq.split("/")
        uid = unit_id(sid, name, options.protocol.value)
        path = options.processed / sid / f"{name}.npy"
        try:
            if not path.is_file():
                raise HanddataError(path, seq, "missing processed sequence (run ARCTIC's process_seqs.py)")
            subject = _subject(misc, misc_path, seq)
        except HanddataError as exc:
            ctx.error(exc, unit=uid)
            continue
        payload = ArcticUnit(root, seq, views, subject, options.image_set.value, options.split.value, path,
                             processed=path)
        units_out.append(Unit(uid, payload))
    return units_out


def _sequences_of_split(splits: dict, split: str, where: Path) -> list[str]:
    """ARCTIC's split.py::get_selected_seqs: train is every listed sequence not in val or test."""
    splits = check(SPLITS_JSON, splits, where)
    for seq in splits[split]:
        _parse_imgname(f"{seq}/0/00000.jpg", where)  # a sequence name must be sXX/<name>
    held_out = set(splits["val"]) | set(splits["test"])
    if split == "train":
        return [s for s in splits["train"] if s not in held_out]
    return list(splits[split])


def _parse_imgname(name: str, where: Path) -> tuple[str, int, int]:
    """'./arctic_data/data/images/s01/box_grab_01/0/00010.jpg' -> ('s01/box_grab_01', 0, 10). Only the last
    four parts are read, as ARCTIC's loaders do, so any release prefix works."""
    try:
        if not isinstance(name, str):
            raise ValueError
        sid, seq, view, fname = name.replace("\\", "/").split("/")[-4:]
        view, number = int(view), int(Path(fname).stem)
        if not (SUBJECT.fullmatch(sid) and SEQUENCE.fullmatch(seq)) or not 0 <= view <= 9 \
                or not 0 <= number < MAX_FRAME:
            raise ValueError
        return f"{sid}/{seq}", view, number
    except ValueError:
        raise HanddataError(where, name, "imgname is not <sid>/<seq>/<view>/<number>.jpg") from None


def _subject(misc: dict, misc_path: Path, seq: str) -> Subject:
    sid = seq.split("/")[0]
    if not isinstance(misc, dict):
        raise HanddataError(misc_path, None, "expected an object keyed by subject (s01, ...)")
    if sid not in misc:
        raise HanddataError(misc_path, f"subject {sid}", f"missing (misc.json has {', '.join(sorted(misc)[:10])})")
    entry = check(MISC_SUBJECT, misc[sid], misc_path, f"subject {sid}")
    sizes, world2cam = entry["image_size"], entry["world2cam"]
    return Subject(entry["ioi_offset"], tuple(tuple(map(tuple, m)) for m in entry["intris_mat"].tolist()),
                   None if sizes is None else tuple(tuple(s) for s in sizes.tolist()),
                   None if world2cam is None else tuple(tuple(map(tuple, m)) for m in world2cam.tolist()))


# ----------------------------------------------------------------------------------------- GT extraction


def extract_sequence(data: dict, views: tuple[int, ...], where: str, materialize=np.asarray) -> dict[str, np.ndarray]:
    """The arrays one unit needs from a sequence dict, sliced to `views` (axis 1), per frame (T, ...).
    `materialize` reads an array left on disk (LazyNpy); the others are never read."""

    def get(path: tuple[str, ...]) -> np.ndarray:
        value = data
        for i, key in enumerate(path):
            if not isinstance(value, dict) or key not in value:
                raise HanddataError(where, None, f"missing key {'.'.join(path[: i + 1])}")
            value = value[key]
        array = np.asarray(materialize(value))
        if array.dtype.kind not in "biuf":
            raise HanddataError(where, None, f"{'.'.join(path)} holds {array.dtype} values, expected numbers")
        return array

    first = get(FRAME_ARRAYS["pose_right"][0])
    num_frames = first.shape[0] if first.ndim == 2 else 0
    if num_frames == 0:
        raise HanddataError(where, None, f"params.pose_r has shape {first.shape}, expected (T, 45)")
    out: dict[str, np.ndarray] = {}
    for name, (path, shape) in VIEW_ARRAYS.items():
        array = get(path)
        if array.ndim != 2 + len(shape) or array.shape[0] != num_frames or array.shape[1] <= max(views) \
                or array.shape[2:] != shape:
            raise HanddataError(where, None, f"{'.'.join(path)} has shape {array.shape}, expected (T={num_frames}, "
                                f"views > {max(views)}{''.join(f', {d}' for d in shape)})")
        out[name] = array[:, list(views)]
    per_frame = dict(FRAME_ARRAYS, **(EGO_ARRAYS if EGO_VIEW in views else {}))
    for name, (path, shape) in per_frame.items():
        array = get(path)
        if array.shape == shape:  # one value for the whole sequence
            array = np.broadcast_to(array, (num_frames, *shape))
        if array.shape != (num_frames, *shape):
            raise HanddataError(where, None, f"{'.'.join(path)} has shape {array.shape}, expected "
                                f"{(num_frames, *shape)} or {shape}")
        out[name] = np.ascontiguousarray(array)
    for name in ("K_ego", "dist"):
        if name in out and not np.isfinite(out[name]).all():
            raise HanddataError(where, None, f"params.{name} holds NaN or infinite values")
    if all(_has(data, path) for path, _ in [*OBJECT_ARRAYS.values(), *OBJECT_VIEW_ARRAYS.values()]):
        for name, (path, shape) in OBJECT_ARRAYS.items():
            array = get(path)
            if array.shape != (num_frames, *shape):
                raise HanddataError(where, None, f"{'.'.join(path)} has shape {array.shape}, expected "
                                    f"{(num_frames, *shape)}")
            out[name] = np.ascontiguousarray(array)
        for name, (path, shape) in OBJECT_VIEW_ARRAYS.items():
            array = get(path)
            if array.shape[:1] != (num_frames,) or array.shape[1] <= max(views) or array.shape[2:] != shape:
                raise HanddataError(where, None, f"{'.'.join(path)} has shape {array.shape}, expected (T={num_frames}"
                                    f", views > {max(views)}, {', '.join(map(str, shape))})")
            out[name] = array[:, list(views)]
    return out


def _has(data: dict, path: tuple[str, ...]) -> bool:
    for key in path:
        if not isinstance(data, dict) or key not in data:
            return False
        data = data[key]
    return True


def _load_unit_gt(unit: ArcticUnit) -> dict[str, np.ndarray]:
    if unit.gt is not None:
        with np.load(unit.gt) as npz:
            return {k: npz[k] for k in npz.files}
    with _open_split(unit.processed) as lazy:  # a processed sequence is the same kind of file, one sequence
        return extract_sequence(lazy.value, unit.views, f"{unit.processed}", lazy.materialize)


# ------------------------------------------------------------------------------------------------ convert


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    """The unit's images (those with a GT row), with both hands from the GT arrays, in stored-image pixels."""
    job: ArcticUnit = unit.payload
    gt = _load_unit_gt(job)
    num_frames = gt["pose_right"].shape[0]
    images = job.images
    if images is None:  # processed sequences: ARCTIC's own split rule
        images = [(view, n) for n in range(SPLIT_MARGIN, num_frames - SPLIT_MARGIN) for view in job.views]
    rows = []  # (view, GT row, image number)
    for view, number in sorted(images):
        vidx = number - job.subject.ioi_offset  # arctic_dataset.py: vidx = image number - ioi_offset
        if not 0 <= vidx < num_frames:
            ctx.skip("no_gt_row")
            continue
        box = gt["bbox"][vidx, job.views.index(view)]
        if view != EGO_VIEW and job.image_set == ImageSet.cropped.value and not (np.isfinite(box).all() and box[2] > 0):
            ctx.error(HanddataError(job.source_file, f"{job.seq} view {view} image {number}",
                                    f"bbox (cx, cy, scale) {box.tolist()} cannot place the crop"))
            continue
        rows.append((view, vidx, number))
    if not rows:
        return
    archive = ZipArchive(job.zip_path, by_path=True) if job.zip_path is not None else None
    try:
        yield _frames(np.array(rows, dtype=np.int64), gt, job, archive)
    finally:
        if archive is not None:
            archive.close()


def _stored_size(view: int, job: ArcticUnit) -> tuple[int, int]:
    """(w, h) the stored image must have, so that the intrinsics carried into it are right."""
    full = _full_size(view, job)
    if job.image_set == ImageSet.full.value:
        return full
    if view == EGO_VIEW:  # crop_images.py: int(width * 0.3), int(height * 0.3)
        return int(full[0] * EGO_IMAGE_SCALE), int(full[1] * EGO_IMAGE_SCALE)
    return ALLO_CROP_SIZE, ALLO_CROP_SIZE


def _full_size(view: int, job: ArcticUnit) -> tuple[int, int]:
    sizes = job.subject.image_size
    if sizes is not None and len(sizes) > view:
        return int(sizes[view][0]), int(sizes[view][1])  # misc.json image_size: [width, height]
    if view == EGO_VIEW:
        return EGO_FULL_SIZE
    raise HanddataError(None, f"view {view}", "misc.json has no image_size for this view")


def _to_stored(view: int, slot_boxes: np.ndarray, image_set: str) -> geometry.ImageTransform:
    """The full-resolution -> stored-image transform for rows of one view (boxes: (N, 3) cx, cy, scale)."""
    if image_set == ImageSet.full.value:
        return geometry.ImageTransform()
    if view == EGO_VIEW:
        return geometry.resize(EGO_IMAGE_SCALE)  # dataset_utils.transform_2d_for_speedup: 2D *= 0.3
    # common/data_utils.py::transform_kp2d: s = 200 * scale; u' = (u - (cx - 0.75 s)) * 1000 / (1.5 s)
    side = ALLO_CROP_FACTOR * BBOX_UNIT_PX * slot_boxes[:, 2]
    scale = ALLO_CROP_SIZE / side
    return geometry.ImageTransform(slot_boxes[:, 0] - side / 2, slot_boxes[:, 1] - side / 2, scale, scale)


def _object_poses(gt: dict, views: np.ndarray, vidx: np.ndarray, slots: np.ndarray, job: ArcticUnit) -> list:
    """Per row, the object's pose in that row's camera frame, or None: {name, articulation_rad, rot_cam (axis-angle),
    trans_cam_m}: X_cam = R(rot_cam) @ (the articulated template in metres) + trans_cam_m, as common/object_tensors.py
    poses it; trans_cam_m = R_w2c @ obj_trans / 1000 + t_w2c (world2ego for view 0, misc.json world2cam else)."""
    if "obj_arti" not in gt:
        return [None] * len(views)
    name = job.seq.split("/")[1].split("_")[0]  # ARCTIC: the object is the sequence name's first word
    out = []
    for view, v, slot in zip(views, vidx, slots):
        if view == EGO_VIEW:
            world2cam = gt["world2ego"][v]
        elif job.subject.world2cam is not None:
            world2cam = np.asarray(job.subject.world2cam[int(view) - 1])
        else:
            out.append(None)
            continue
        # written out in a fixed order (core/linalg.py): a BLAS product's last bits would depend on the CPU
        trans = linalg.transform(world2cam, (gt["obj_trans"][v] / 1000.0)[None])[0]
        out.append({"name": name, "articulation_rad": float(gt["obj_arti"][v]),
                    "rot_cam": [float(x) for x in gt["obj_rot_cam"][v, slot]], "trans_cam_m": [float(x) for x in trans]})
    return out


def _frames(rows: np.ndarray, gt: dict[str, np.ndarray], job: ArcticUnit, archive: ZipArchive | None = None) -> Frames:
    """rows: (N, 3) view, GT row, image number."""
    views, vidx, numbers = rows.T
    slots = np.array([job.views.index(v) for v in views])
    n = len(rows)
    joints_2d = {side: np.zeros((n, 21, 2)) for side in ("right", "left")}
    intrinsics = np.zeros((n, 4))
    boxes = np.zeros((n, 3))  # ARCTIC's own box (cx, cy, scale; side = 200 scale px) in stored-image pixels
    for view in np.unique(views):
        sel = views == view
        raw_boxes = gt["bbox"][vidx[sel], slots[sel]]
        to_stored = _to_stored(int(view), raw_boxes, job.image_set)
        boxes[sel, :2] = to_stored.points(raw_boxes[:, None, :2])[:, 0]
        boxes[sel, 2] = raw_boxes[:, 2] * np.broadcast_to(np.asarray(to_stored.scale_x, float), (int(sel.sum()),))
        for side in ("right", "left"):
            joints_2d[side][sel] = to_stored.points(gt[f"joints_2d_{side}"][vidx[sel], slots[sel]])
        if view == EGO_VIEW:
            k_full = geometry.intrinsics_from_matrix(gt["K_ego"][vidx[sel]])
        else:  # misc.json intris_mat[i] is view i + 1
            k_full = geometry.intrinsics_from_matrix(np.asarray(job.subject.intris_mat[int(view) - 1]))
        intrinsics[sel] = to_stored.intrinsics(k_full)
    is_valid = gt["is_valid"][vidx, slots].astype(bool)
    hands = {}
    for side in ("right", "left"):
        # ARCTIC and WildHands: joints_valid = ones(21) * side_valid * is_valid (no per-joint validity)
        valid = gt[f"valid_{side}"][vidx, slots].astype(bool) & is_valid
        rot = gt[f"rot_cam_{side}"][vidx, slots]
        hands[side] = Hand(valid=valid, joints_2d=joints_2d[side], joints_valid=np.repeat(valid[:, None], 21, axis=1),
                           joints_3d=gt[f"joints_3d_{side}"][vidx, slots],
                           mano_pose=np.concatenate([rot, gt[f"pose_{side}"][vidx]], axis=1),
                           mano_shape=gt[f"shape_{side}"][vidx])
    ego = views == EGO_VIEW
    image_dir = IMAGE_DIRS[job.image_set]
    rels = [f"{image_dir}/{job.seq}/{v}/{k:05d}.jpg" for v, k in zip(views, numbers)]
    images = [ImageRef.under(job.root, rel, job.source_file) for rel in rels] if archive is None else [
        ImageRef(rel, archive=archive, member=f"{v}/{k:05d}.jpg") for rel, v, k in zip(rels, views, numbers)]
    return Frames(
        dataset=DATASET, split=job.split, sequence=job.seq, camera=[str(v) for v in views], frame=numbers,
        images=images, hands=hands,
        intrinsics=intrinsics,
        distortion=[gt["dist"][v] if e else None for v, e in zip(vidx, ego)],
        distortion_model=["opencv" if e else None for e in ego],
        meta=[{"vidx": int(v), "is_valid": int(gt["is_valid"][v, s]), "right_valid": int(gt["valid_right"][v, s]),
               "left_valid": int(gt["valid_left"][v, s]), "bbox": [round(float(b), 4) for b in box],
               **({"joints_2d": "undistorted"} if e else {}), **({"object": o} if o else {})}
              for v, s, e, box, o in zip(vidx, slots, ego, boxes, _object_poses(gt, views, vidx, slots, job))],
        expected_size=np.array([_stored_size(int(v), job) for v in views]),
        expected_size_note=f"for --image-set {job.image_set}", label_file=job.source_file)
