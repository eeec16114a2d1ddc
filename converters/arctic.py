"""ARCTIC (Fan et al., CVPR 2023) into frame rows: one row per (image, view), both hands, 2D + 3D + MANO.

Reads, under ROOT = ARCTIC's `arctic_data/data` (formats/arctic_and_wildhands.md §1-7; zc-alexfan/arctic):
  meta/misc.json                                per subject: ioi_offset, intris_mat (8 x 3x3), image_size (9 x [w, h])
  splits/{protocol}_{split}.npy                 {"data_dict": {"s01/box_grab_01": {cam_coord, 2d, bbox, params}},
                                                 "imgnames": ["./.../images/s01/box_grab_01/0/00010.jpg", ...]}
  splits_json/protocol_{p1,p2}.json             {"train": [...], "val": [...], "test": [...]}, with --processed
  PROCESSED/<sid>/<seq>.npy                     one processed sequence (scripts_data/process_seqs.py), --processed
  cropped_images/<sid>/<seq>/<view>/NNNNN.jpg   view 0: full frame x0.3 (840x600); views 1-8: 1000x1000 crops
  images/<sid>/<seq>/<view>/NNNNN.jpg           full resolution (view 0: 2800x2000, lens-distorted pixels)

Follows ARCTIC's own loader (src/datasets/arctic_dataset.py) and WildHands' (hands_light_dataset.py):
- GT row `vidx = image number - misc[sid].ioi_offset`; an image whose row is outside [0, T) is counted as
  skipped (`no_gt_row`), as crop_images.py does.
- p2 = egocentric view 0; p1 = allocentric views 1-8 (split.py::get_selected_views).
- Without a split file, a sequence's images are ARCTIC's split rule, numbers range(10, T - 10) (split.py).
- View 0 stores the undistorted projection `2d.joints.*[vidx, 0]` (what ARCTIC evaluates and WildHands trains
  on) with `params.dist` (OpenCV's 8 rational coefficients); views 1-8 have no distortion.
- valid = `{right,left}_valid[vidx, view] * is_valid[vidx, view]`; ARCTIC has no per-joint validity, so all 21
  joints share the hand's flag. 3D joints are kept for invalid hands too (mocap is real outside the view).
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
import pyarrow as pa

from handdata import geometry
from handdata.converter import Unit, unit_id
from handdata.errors import Context, HanddataError
from handdata.jsonfiles import read_json
from handdata.lazynpy import LazyNpy
from handdata.media import load_images
from handdata.schema import frame_schema

DATASET = "arctic"
EGO_VIEW = 0
EGO_IMAGE_SCALE = 0.3  # scripts_data/crop_images.py EGO_IMAGE_SCALE
EGO_FULL_SIZE = (2800, 2000)  # (w, h); processing.py ego_cx = 2800/2, ego_cy = 2000/2
ALLO_CROP_SIZE = 1000  # crop_images.py cap_dim
ALLO_CROP_FACTOR = 1.5  # crop_images.py: 1.5x around the object box
BBOX_UNIT_PX = 200.0  # ARCTIC box side = scale * 200 px
SPLIT_MARGIN = 10  # split.py: "ignore first 10 and last 10 frames as images may be entirely black"
PROTOCOL_VIEWS = {"p1": tuple(range(1, 9)), "p2": (EGO_VIEW,)}
IMAGE_DIRS = {"cropped": "cropped_images", "full": "images"}
BATCH_ROWS = 256

# Arrays with a view axis, read from a sequence dict: extract name -> key path. Points have 10 view slots
# (slot 9 = distorted ego), rotations / validity / boxes 9 (formats §0.1); slots 0-8 are the same views.
VIEW_ARRAYS = {
    "joints_3d_right": ("cam_coord", "joints.right"),  # (T, 10, 21, 3) metres, camera frame
    "joints_3d_left": ("cam_coord", "joints.left"),
    "joints_2d_right": ("2d", "joints.right"),  # (T, 10, 21, 2) full-resolution pixels
    "joints_2d_left": ("2d", "joints.left"),
    "rot_cam_right": ("cam_coord", "rot_r_cam"),  # (T, 9, 3) axis-angle, camera frame
    "rot_cam_left": ("cam_coord", "rot_l_cam"),
    "valid_right": ("cam_coord", "right_valid"),  # (T, 9) int64
    "valid_left": ("cam_coord", "left_valid"),
    "is_valid": ("cam_coord", "is_valid"),
    "bbox": ("bbox",),  # (T, 9, 3) cx, cy, scale (side = scale * 200 px)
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
class Options:
    protocol: Protocol = Protocol.p2
    split: Split = Split.train
    image_set: ImageSet = ImageSet.cropped
    processed: Path | None = None  # folder of processed sequences <sid>/<seq>.npy, used without a split file


# ---------------------------------------------------------------------------------------------- discovery


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    """One unit per sequence and the protocol's views (id `<sid>_<seq>_<protocol>`), from the split file or
    from processed sequences."""
    protocol, split = Protocol(options.protocol), Split(options.split)
    views = PROTOCOL_VIEWS[protocol.value]
    misc_path = root / "meta" / "misc.json"
    misc = read_json(misc_path)
    split_path = root / "splits" / f"{protocol.value}_{split.value}.npy"
    if split_path.is_file():
        return _units_from_split(root, split_path, misc, misc_path, views, options, ctx)
    if options.processed is not None:
        return _units_from_processed(root, misc, misc_path, views, options, ctx)
    raise HanddataError(split_path, None, "no split file (download ARCTIC's splits.zip), and no --processed "
                        "folder of processed sequences given")


def _units_from_split(root: Path, split_path: Path, misc: dict, misc_path: Path, views: tuple[int, ...],
                      options: Options, ctx: Context) -> list[Unit]:
    with _open_split(split_path) as lazy:
        return _units_from_lazy_split(root, split_path, lazy, misc, misc_path, views, options, ctx)


def _open_split(path: Path) -> LazyNpy:
    """A split file or processed sequence (np.save of a dict) with its arrays left on disk: a split is many GB,
    a processed sequence with --export_verts too; only the arrays a unit needs are read."""
    try:
        lazy = LazyNpy(path)
    except Exception as exc:  # a bad file raises pickle, EOF or value errors
        raise HanddataError(path, None, f"not a readable ARCTIC .npy file ({type(exc).__name__}: {exc})") from None
    if not isinstance(lazy.value, dict):
        lazy.close()
        raise HanddataError(path, None, f"expected a pickled dict, found {type(lazy.value).__name__}")
    return lazy


def _units_from_lazy_split(root: Path, split_path: Path, lazy: LazyNpy, misc: dict, misc_path: Path,
                           views: tuple[int, ...], options: Options, ctx: Context) -> list[Unit]:
    split = lazy.value
    for key in ("data_dict", "imgnames"):
        if key not in split:
            raise HanddataError(split_path, None, f"missing key {key!r} (has {sorted(split)})")
    images: dict[str, list[tuple[int, int]]] = defaultdict(list)
    for name in split["imgnames"]:
        seq, view, number = _parse_imgname(name, split_path)
        if view in views:
            images[seq].append((view, number))
        else:
            ctx.skip("view_not_in_protocol")
    data_dict = split["data_dict"]
    units_out = []
    for seq in sorted(images):
        uid = unit_id(*seq.split("/"), Protocol(options.protocol).value)
        try:
            if seq not in data_dict:
                raise HanddataError(split_path, seq, "listed in imgnames but missing from data_dict")
            subject = _subject(misc, misc_path, seq)
            arrays = extract_sequence(data_dict[seq], views, f"{split_path}: {seq}", lazy.materialize)
        except HanddataError as exc:
            ctx.error(exc, unit=uid)
            continue
        gt_path = ctx.scratch / f"{uid}.npz"
        np.savez(gt_path, **arrays)
        source = {"root": str(root), "seq": seq, "views": views, "gt": str(gt_path), "subject": subject,
                  "images": sorted(images[seq]), "image_set": ImageSet(options.image_set).value,
                  "split": Split(options.split).value}
        units_out.append(Unit(uid, source, frames=len(images[seq])))
    return units_out


def _units_from_processed(root: Path, misc: dict, misc_path: Path, views: tuple[int, ...], options: Options,
                          ctx: Context) -> list[Unit]:
    json_path = root / "splits_json" / f"protocol_{Protocol(options.protocol).value}.json"
    seqs = _sequences_of_split(read_json(json_path), Split(options.split).value, json_path)
    units_out = []
    for seq in sorted(seqs):
        sid, name = seq.split("/")
        uid = unit_id(sid, name, Protocol(options.protocol).value)
        path = Path(options.processed) / sid / f"{name}.npy"
        try:
            if not path.is_file():
                raise HanddataError(path, seq, "missing processed sequence (run ARCTIC's process_seqs.py)")
            subject = _subject(misc, misc_path, seq)
        except HanddataError as exc:
            ctx.error(exc, unit=uid)
            continue
        source = {"root": str(root), "seq": seq, "views": views, "processed": str(path), "subject": subject,
                  "images": None, "image_set": ImageSet(options.image_set).value,
                  "split": Split(options.split).value}
        units_out.append(Unit(uid, source))
    return units_out


def _sequences_of_split(splits: dict, split: str, where: Path) -> list[str]:
    """ARCTIC's split.py::get_selected_seqs: train is every listed sequence not in val or test."""
    for key in ("train", "val", "test"):
        if key not in splits:
            raise HanddataError(where, None, f"missing key {key!r}")
    held_out = set(splits["val"]) | set(splits["test"])
    if split == "train":
        return [s for s in splits["train"] if s not in held_out]
    return list(splits[split])


def _parse_imgname(name: str, where: Path) -> tuple[str, int, int]:
    """'./arctic_data/data/images/s01/box_grab_01/0/00010.jpg' -> ('s01/box_grab_01', 0, 10). Only the last
    four parts are read, as ARCTIC's loaders do, so either release prefix works."""
    parts = str(name).replace("\\", "/").split("/")
    try:
        sid, seq, view, fname = parts[-4:]
        return f"{sid}/{seq}", int(view), int(Path(fname).stem)
    except ValueError:
        raise HanddataError(where, name, "imgname is not <sid>/<seq>/<view>/<number>.jpg") from None


def _subject(misc: dict, misc_path: Path, seq: str) -> dict:
    sid = seq.split("/")[0]
    if sid not in misc:
        raise HanddataError(misc_path, f"subject {sid}", f"missing (misc.json has {', '.join(sorted(misc))})")
    entry = misc[sid]
    for key in ("ioi_offset", "intris_mat"):
        if key not in entry:
            raise HanddataError(misc_path, f"subject {sid}", f"missing key {key!r}")
    return {"ioi_offset": int(entry["ioi_offset"]), "intris_mat": entry["intris_mat"],
            "image_size": entry.get("image_size")}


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
        return np.asarray(materialize(value))

    first = get(FRAME_ARRAYS["pose_right"][0])
    num_frames = first.shape[0] if first.ndim == 2 else 0
    if num_frames == 0:
        raise HanddataError(where, None, f"params.pose_r has shape {first.shape}, expected (T, 45)")
    out: dict[str, np.ndarray] = {}
    for name, path in VIEW_ARRAYS.items():
        array = get(path)
        if array.ndim < 2 or array.shape[0] != num_frames or array.shape[1] <= max(views):
            raise HanddataError(where, None, f"{'.'.join(path)} has shape {array.shape}, expected (T={num_frames}, "
                                f"views > {max(views)}, ...)")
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
    return out


def _load_unit_gt(unit: Unit) -> dict[str, np.ndarray]:
    source = unit.source
    if source.get("gt"):
        with np.load(source["gt"]) as npz:
            return {k: npz[k] for k in npz.files}
    path = Path(source["processed"])
    with _open_split(path) as lazy:  # a processed sequence is the same kind of file, one sequence
        return extract_sequence(lazy.value, tuple(source["views"]), f"{path}", lazy.materialize)


# ------------------------------------------------------------------------------------------------ convert


class _Row(NamedTuple):
    slot: int  # index into the unit's views
    vidx: int  # GT row
    number: int  # image number
    rel: str  # image path relative to ROOT


def convert(unit: Unit, options: Options, ctx: Context) -> Iterator[pa.RecordBatch]:
    source = unit.source
    views = tuple(source["views"])
    gt = _load_unit_gt(unit)
    num_frames = gt["pose_right"].shape[0]
    images = source["images"]
    if images is None:  # processed sequences: ARCTIC's own split rule
        images = [(view, n) for n in range(SPLIT_MARGIN, num_frames - SPLIT_MARGIN) for view in views]
    ioi_offset = source["subject"]["ioi_offset"]
    image_dir = IMAGE_DIRS[source["image_set"]]
    pending: list[_Row] = []
    for view, number in sorted(images):
        vidx = number - ioi_offset
        if not 0 <= vidx < num_frames:
            ctx.skip("no_gt_row")
            continue
        pending.append(_Row(views.index(view), vidx, number, f"{image_dir}/{source['seq']}/{view}/{number:05d}.jpg"))
        if len(pending) == BATCH_ROWS:
            yield from _rows_to_batch(pending, gt, source, ctx)
            pending = []
    if pending:
        yield from _rows_to_batch(pending, gt, source, ctx)


def _stored_size(view: int, source: dict) -> tuple[int, int]:
    """(w, h) the stored image must have, so that the intrinsics carried into it are right."""
    full = _full_size(view, source)
    if source["image_set"] == ImageSet.full.value:
        return full
    if view == EGO_VIEW:  # crop_images.py: int(width * 0.3), int(height * 0.3)
        return int(full[0] * EGO_IMAGE_SCALE), int(full[1] * EGO_IMAGE_SCALE)
    return ALLO_CROP_SIZE, ALLO_CROP_SIZE


def _full_size(view: int, source: dict) -> tuple[int, int]:
    sizes = source["subject"]["image_size"]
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


def _rows_to_batch(requested: list[_Row], gt: dict[str, np.ndarray], source: dict,
                   ctx: Context) -> Iterator[pa.RecordBatch]:
    root = Path(source["root"])
    loaded = load_images([(root / r.rel, r.rel) for r in requested], ctx.images)
    for exc in loaded.errors:
        ctx.error(exc)
    rows = [r for r, ok in zip(requested, loaded.ok) if ok]
    if not rows:
        return
    keep = np.ones(len(rows), dtype=bool)
    for i, (row, info) in enumerate(zip(rows, loaded.infos)):
        expected = _stored_size(source["views"][row.slot], source)
        if (info.width, info.height) != expected:
            keep[i] = False
            ctx.error(HanddataError(root / row.rel, None, f"image is {info.width}x{info.height}, expected "
                                    f"{expected[0]}x{expected[1]} for --image-set {source['image_set']}"))
    slots = np.array([r.slot for r in rows])
    vidx = np.array([r.vidx for r in rows])
    views = np.array(source["views"])[slots]
    n = len(rows)
    columns: dict[str, object] = {}
    joints_2d, intrinsics = {}, np.zeros((n, 4))
    for view in np.unique(views):
        sel = views == view
        to_stored = _to_stored(int(view), gt["bbox"][vidx[sel], slots[sel]], source["image_set"])
        for side in ("right", "left"):
            joints_2d.setdefault(side, np.zeros((n, 21, 2)))[sel] = to_stored.points(
                gt[f"joints_2d_{side}"][vidx[sel], slots[sel]])
        if view == EGO_VIEW:
            k_full = geometry.intrinsics_from_matrix(gt["K_ego"][vidx[sel]])
        else:
            k_full = geometry.intrinsics_from_matrix(np.asarray(source["subject"]["intris_mat"][int(view) - 1]))
        intrinsics[sel] = to_stored.intrinsics(k_full)
    is_valid = gt["is_valid"][vidx, slots].astype(bool)
    for side in ("right", "left"):
        valid = gt[f"valid_{side}"][vidx, slots].astype(bool) & is_valid
        joints_3d = gt[f"joints_3d_{side}"][vidx, slots]
        bad = valid & ~(np.isfinite(joints_3d).all((1, 2)) & np.isfinite(joints_2d[side]).all((1, 2)))
        for i in np.flatnonzero(bad & keep):
            ctx.error(HanddataError(source.get("gt") or source.get("processed"), f"{source['seq']} row {vidx[i]}",
                                    f"{side} hand is valid but its joints are not finite"))
        keep &= ~bad
        bbox, has_bbox = geometry.bbox_from_points(joints_2d[side], np.repeat(valid[:, None], 21, axis=1))
        columns[f"{side}_valid"] = valid
        columns[f"{side}_joints_2d"] = joints_2d[side].astype(np.float32)
        columns[f"{side}_joints_3d"] = joints_3d.astype(np.float32)
        columns[f"{side}_joints_valid"] = np.repeat(valid[:, None], 21, axis=1)
        columns[f"{side}_bbox"] = [b if h else None for b, h in zip(bbox, has_bbox)]
        rot = gt[f"rot_cam_{side}"][vidx, slots]
        columns[f"{side}_mano_pose"] = np.concatenate([rot, gt[f"pose_{side}"][vidx]], axis=1).astype(np.float32)
        columns[f"{side}_mano_shape"] = gt[f"shape_{side}"][vidx].astype(np.float32)
    ego = views == EGO_VIEW
    columns["intrinsics"] = intrinsics.astype(np.float32)
    columns["distortion"] = [gt["dist"][v].astype(np.float32) if e else None for v, e in zip(vidx, ego)]
    columns["distortion_model"] = ["opencv" if e else None for e in ego]
    numbers = [r.number for r in rows]
    columns.update({
        "sample_id": [f"{DATASET}/{source['seq']}/{v}/{k}" for v, k in zip(views, numbers)],
        "dataset": [DATASET] * n,
        "split": [source["split"]] * n,
        "sequence": [source["seq"]] * n,
        "camera": [str(v) for v in views],
        "frame": np.array(numbers, dtype=np.int64),
        "image": loaded.column,
        "image_width": np.array([info.width for info in loaded.infos], dtype=np.int32),
        "image_height": np.array([info.height for info in loaded.infos], dtype=np.int32),
        "meta": [json.dumps({"vidx": int(v), "is_valid": int(gt["is_valid"][v, s]),
                             "right_valid": int(gt["valid_right"][v, s]), "left_valid": int(gt["valid_left"][v, s]),
                             **({"joints_2d": "undistorted"} if e else {})}, sort_keys=True)
                 for v, s, e in zip(vidx, slots, ego)],
    })
    batch = frame_schema().batch(columns, n)
    yield batch if keep.all() else batch.filter(pa.array(keep))
