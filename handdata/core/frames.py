"""The frame contract, written once: typed records of what a source knows, and `assemble` that makes rows of them.

A converter yields `Frames` (one sequence, N rows: frame numbers, image references, per-side `Hand`s, camera,
meta) and never builds a column. `assemble(frames, ctx)` owns everything else of DESIGN.md §5:
- images: read (embed) or probed (reference) through `handdata.io.media`, in batches of about `BATCH_BYTES`;
  a missing, truncated or foreign file is an error for that row, routed through `ctx` (--on-error);
- the expected-size check (a row whose image has another size than its labels assume is an error);
- masks given as polygons are rasterised at the stored image's size (polygons under 3 points are counted);
- a joint marked valid must be finite: a row breaking that is an error naming the label file;
- identity columns: `sample_id = {dataset}/{sequence}/{camera}/{frame}`, dataset, split, sequence, camera, frame;
- defaults for what a source does not give: an absent side is `valid = false`, NaN 2D joints, all joints
  invalid, no value elsewhere: NaN in float arrays (3D joints, box, intrinsics, MANO), -1 occlusion labels,
  `joints_2d_valid` a copy of `joints_valid`, null strings and masks (a fixed-size list never holds a null:
  core/schema.py says why); a row of NaN in an optional array is "no value";
- the box rule: the source's box, else the mask's box, else the box of the valid 2D joints.
Units are those of the schema (schemas/frame.json): pixels of the stored image, metres, camera frame.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pyarrow as pa

from handdata.core import geometry

from handdata.core import masks
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.core.options import ImageMode
from handdata.core.joints import NUM_JOINTS
from handdata.io.media import IMAGE_TYPE, ImageInfo, LoadedImages, ZipArchive, images_from_bytes, load_images
from handdata.io.paths import inside
from handdata.core.schema import SIDES, frame_schema

BATCH_BYTES = 32 << 20  # image bytes per assembled batch (the shard writer regroups rows by its own target)


@dataclass(frozen=True)
class ImageRef:
    """Where a row's image comes from: a file under the dataset root, a member of a zip, or bytes in memory
    (a video frame encoded once). `rel` is its path relative to ROOT, stored in `image.path`."""

    rel: str
    file: Path | None = None
    archive: ZipArchive | None = None
    data: bytes | None = None
    problem: HanddataError | None = None  # the reference itself is bad (a path leaving ROOT): an error for the row
    member: str | None = None  # the archive member's key (default: the base name of `rel`)

    @property
    def member_key(self) -> str:
        return self.member or Path(self.rel).name

    @classmethod
    def under(cls, root: Path, rel: str, named_in: str | Path, item: object = None) -> "ImageRef":
        """A file named by a label file (`named_in`): it must stay inside `root` (no `..`, not absolute)."""
        try:
            return cls(rel, file=inside(root, rel, named_in, item))
        except HanddataError as exc:
            return cls(str(rel), problem=exc)

    def size_hint(self) -> int:
        if self.problem is not None:
            return 0
        if self.data is not None:
            return len(self.data)
        if self.archive is not None:
            return self.archive.size(self.member_key)
        try:
            return os.stat(self.file).st_size
        except (OSError, TypeError):
            return 0


@dataclass
class Polygons:
    """A mask as polygons, each [[x, y], ...] in the pixel space of an image of `size` (w, h) (None: the stored
    image's own pixels); rasterised at the stored image's size."""

    polygons: list
    size: tuple[int, int] | None = None


@dataclass
class Hand:
    """One side over the N rows of a `Frames`. Arrays are (N, ...); None means the source does not give it."""

    valid: np.ndarray  # (N,) bool: the source annotates this hand in this image
    joints_2d: np.ndarray | None = None  # (N, 21, 2) stored-image pixels, mano21
    joints_valid: np.ndarray | None = None  # (N, 21) bool
    joints_3d: np.ndarray | None = None  # (N, 21, 3) metres, camera frame; a NaN row: no 3D for that row
    bbox: np.ndarray | None = None  # (N, 4) x0, y0, x1, y1 px, the source's own box; a NaN row: none
    mask: list | None = None  # N of: an RLE dict, Polygons, or None
    mano_pose: np.ndarray | None = None  # (N, 48) camera-frame global orient + 45 articulation
    mano_shape: np.ndarray | None = None  # (N, 10)
    contact: list | None = None  # N of: "object", "none", "inconclusive", None
    eval_box: np.ndarray | None = None  # (N, 4) EpicHands' square evaluation crop, px; a NaN row: none
    joints_2d_valid: np.ndarray | None = None  # (N, 21) bool: 2D annotated, where it differs from joints_valid
    occluded: np.ndarray | None = None  # (N, 21) bool: the source's per-joint occlusion label (HInt)


@dataclass
class Frames:
    """N rows of one sequence, as the source knows them (see the module docstring for what assemble adds)."""

    dataset: str
    split: str
    sequence: str
    camera: str | Sequence[str]  # one camera, or one per row
    frame: np.ndarray  # (N,) the source's own frame numbers
    images: list[ImageRef]
    hands: dict[str, Hand] = field(default_factory=dict)  # absent side: not annotated
    intrinsics: np.ndarray | None = None  # (N, 4) fx, fy, cx, cy in stored-image px; a NaN row: unknown
    distortion: list | None = None  # N of: coefficients (OpenCV order) or None
    distortion_model: str | Sequence[str | None] | None = None
    camera_model: str | Sequence[str] = "pinhole"  # or "fisheye624" (with camera_params)
    camera_params: list | None = None  # N of: the camera model's parameters (fisheye624: 15 or 16) or None
    meta: list[dict] | None = None  # N JSON objects of source extras
    expected_size: np.ndarray | None = None  # (N, 2) (w, h) the labels assume; -1: unknown
    expected_size_note: str = ""  # why, for the error message
    label_file: str | Path | None = None  # named in errors about label values
    meta_channels: bool = False  # add the image's channel count to meta as "channels"

    def __len__(self) -> int:
        return len(self.frame)


def assemble(frames: Frames, ctx: Context, batch_bytes: int = BATCH_BYTES) -> Iterator[pa.RecordBatch]:
    """Frame-schema record batches for `frames`, in order, without the rows that had an error."""
    _check_shapes(frames)
    start, budget, n = 0, 0, len(frames)
    sizes = np.zeros(n, np.int64)  # each image's size, from the one stat made of it (load_images reuses it)
    for i, ref in enumerate(frames.images):
        sizes[i] = ref.size_hint()
        budget += sizes[i]
        if budget >= batch_bytes or i == n - 1:
            batch = _assemble_rows(frames, np.arange(start, i + 1), ctx, sizes)
            if batch is not None:
                yield batch
            start, budget = i + 1, 0


def _check_shapes(frames: Frames) -> None:
    """A converter's own mistake (a bug, not bad input): fail loudly with what was wrong."""
    n = len(frames)
    if len(frames.images) != n:
        raise ValueError(f"{n} frames but {len(frames.images)} images")
    for side, hand in frames.hands.items():
        if side not in SIDES:
            raise ValueError(f"unknown side {side!r}")
        for name, shape in (("valid", ()), ("joints_2d", (NUM_JOINTS, 2)), ("joints_valid", (NUM_JOINTS,)),
                            ("joints_3d", (NUM_JOINTS, 3)), ("bbox", (4,)), ("mano_pose", (48,)), ("mano_shape", (10,)),
                            ("eval_box", (4,)), ("joints_2d_valid", (NUM_JOINTS,)), ("occluded", (NUM_JOINTS,))):
            value = getattr(hand, name)
            if value is not None and np.shape(value) != (n, *shape):
                raise ValueError(f"{side}.{name}: shape {np.shape(value)}, expected {(n, *shape)}")
        for name in ("mask", "contact"):
            value = getattr(hand, name)
            if value is not None and len(value) != n:
                raise ValueError(f"{side}.{name}: {len(value)} values for {n} frames")


def _load(frames: Frames, rows: np.ndarray, ctx: Context, sizes: np.ndarray | None = None) -> LoadedImages:
    """The image column for `rows`; `ok` says which rows got one (the others' errors are in `errors`)."""
    refs = [frames.images[i] for i in rows]
    bad = np.array([r.problem is not None for r in refs])
    if bad.any():
        good = _load(frames, rows[~bad], ctx, sizes) if (~bad).any() else LoadedImages(
            pa.array([], type=IMAGE_TYPE), [], np.zeros(0, bool), [])
        ok = np.zeros(len(refs), bool)
        ok[~bad] = good.ok
        return LoadedImages(good.column, good.infos, ok, [r.problem for r in refs if r.problem] + good.errors)
    if all(r.file is not None for r in refs):
        return load_images([(r.file, r.rel) for r in refs], ctx.images,
                           None if sizes is None else sizes[rows].tolist())
    if ctx.images is ImageMode.reference:
        container = next((r.archive.path for r in refs if r.archive is not None), None)
        raise HanddataError(container, None, "--images reference needs image files of their own; these images "
                            "are inside a zip or a video: use --images embed")
    items = []
    for ref in refs:
        if ref.archive is not None:
            name = ref.member_key
            try:
                items.append((ref.archive.read(name), ref.rel, f"{ref.archive.path}: {name}"))
            except HanddataError as exc:
                ctx.error(exc)
                items.append((None, ref.rel, None))
        else:
            items.append((ref.data, ref.rel, ref.rel))
    loaded = images_from_bytes([it for it in items if it[2] is not None])
    if len(loaded.ok) == len(items):
        return loaded
    ok = np.array([it[2] is not None for it in items])  # rows whose zip member could not be read at all
    ok[ok] = loaded.ok
    return LoadedImages(loaded.column, loaded.infos, ok, loaded.errors)


def _item(frames: Frames, row: int) -> str:
    camera = frames.camera if isinstance(frames.camera, str) else frames.camera[row]
    return f"{frames.sequence} camera {camera} frame {frames.frame[row]}"


def _assemble_rows(frames: Frames, rows: np.ndarray, ctx: Context,
                   sizes: np.ndarray | None = None) -> pa.RecordBatch | None:
    loaded = _load(frames, rows, ctx, sizes)
    for exc in loaded.errors:
        ctx.error(exc)
    rows = rows[loaded.ok]
    if not len(rows):
        return None
    infos: list[ImageInfo] = loaded.infos
    keep = np.ones(len(rows), dtype=bool)
    if frames.expected_size is not None:
        for k, (row, info) in enumerate(zip(rows, infos)):
            w, h = frames.expected_size[row]
            if w > 0 and (info.width, info.height) != (w, h):
                keep[k] = False
                ref = frames.images[row]
                ctx.error(HanddataError(ref.file or ref.rel, None, f"image is {info.width}x{info.height}, expected "
                                        f"{w}x{h}{' ' + frames.expected_size_note if frames.expected_size_note else ''}"))
    n = len(rows)
    columns: dict[str, object] = {}
    for side in SIDES:
        hand = frames.hands.get(side)
        side_columns, problems = _side_columns(hand, rows, infos, ctx)
        for k, reason in sorted(problems.items()):
            if keep[k]:
                ctx.error(HanddataError(frames.label_file, _item(frames, rows[k]), f"{side} hand: {reason}"))
            keep[k] = False
        columns.update({f"{side}_{name}": value for name, value in side_columns.items()})
    camera = [frames.camera] * n if isinstance(frames.camera, str) else [str(frames.camera[i]) for i in rows]
    numbers = np.asarray(frames.frame, dtype=np.int64)[rows]
    columns.update({
        "sample_id": [f"{frames.dataset}/{frames.sequence}/{c}/{f}" for c, f in zip(camera, numbers)],
        "dataset": [frames.dataset] * n,
        "split": [frames.split] * n,
        "sequence": [frames.sequence] * n,
        "camera": camera,
        "frame": numbers,
        "image": loaded.column,
        "image_width": np.array([info.width for info in infos], dtype=np.int32),
        "image_height": np.array([info.height for info in infos], dtype=np.int32),
        "meta": _meta(frames, rows, infos),
    })
    if frames.intrinsics is not None:
        columns["intrinsics"] = _float_rows(frames.intrinsics, rows)
    if frames.distortion is not None:
        columns["distortion"] = [None if frames.distortion[i] is None else np.asarray(frames.distortion[i], np.float32)
                                 for i in rows]
    if frames.distortion_model is not None:
        model = frames.distortion_model
        columns["distortion_model"] = [model] * n if isinstance(model, str) else [model[i] for i in rows]
    model = frames.camera_model
    columns["camera_model"] = [model] * n if isinstance(model, str) else [str(model[i]) for i in rows]
    if frames.camera_params is not None:
        columns["camera_params"] = [None if frames.camera_params[i] is None
                                    else np.asarray(frames.camera_params[i], np.float32) for i in rows]
    batch = frame_schema().batch(columns, n)
    if keep.all():
        return batch
    return batch.filter(pa.array(keep)) if keep.any() else None


def _meta(frames: Frames, rows: np.ndarray, infos: list[ImageInfo]) -> list[str]:
    out = []
    for row, info in zip(rows, infos):
        meta = dict(frames.meta[row]) if frames.meta is not None else {}
        if frames.meta_channels:
            meta["channels"] = info.channels
        out.append(json.dumps(meta, sort_keys=True))
    return out


def _float32(values) -> np.ndarray:
    """As stored: float32, where a value past its range becomes infinite (and so fails the finite checks)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.asarray(values, dtype=np.float64).astype(np.float32)


def _float_rows(values: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Rows of an (N, ...) float array as float32 (a row that is all NaN: "no value", stored as it is)."""
    return _float32(np.asarray(values)[rows])


def _side_columns(hand: Hand | None, rows: np.ndarray, infos: list[ImageInfo], ctx: Context
                  ) -> tuple[dict[str, object], dict[int, str]]:
    """The columns of one side for `rows`, and the rows (positions in `rows`) that are errors, with why."""
    n = len(rows)
    if hand is None:  # not annotated: the schema's defaults
        return {"valid": np.zeros(n, bool), "joints_2d": np.full((n, NUM_JOINTS, 2), np.nan, np.float32),
                "joints_valid": np.zeros((n, NUM_JOINTS), bool), "joints_2d_valid": np.zeros((n, NUM_JOINTS), bool)}, {}
    valid = np.asarray(hand.valid, dtype=bool)[rows]
    joints_2d = (np.full((n, NUM_JOINTS, 2), np.nan) if hand.joints_2d is None
                 else np.asarray(hand.joints_2d, dtype=np.float64)[rows])
    stored_2d = _float32(joints_2d)
    joints_valid = (np.zeros((n, NUM_JOINTS), bool) if hand.joints_valid is None
                    else np.asarray(hand.joints_valid, dtype=bool)[rows])
    bad = (joints_valid & ~np.isfinite(stored_2d).all(-1)).any(-1)
    columns: dict[str, object] = {"valid": valid, "joints_2d": stored_2d, "joints_valid": joints_valid,
                                  "joints_2d_valid": joints_valid}  # the 2D validity, unless the source has its own
    if hand.joints_3d is not None:
        joints_3d = np.asarray(hand.joints_3d, dtype=np.float64)[rows]
        has_3d = ~np.isnan(joints_3d).all((1, 2))
        bad |= has_3d & (joints_valid & ~np.isfinite(_float32(joints_3d)).all(-1)).any(-1)
        columns["joints_3d"] = _float_rows(joints_3d, np.arange(n))
    if hand.joints_2d_valid is not None:
        valid_2d = np.asarray(hand.joints_2d_valid, dtype=bool)[rows]
        bad |= (valid_2d & ~np.isfinite(stored_2d).all(-1)).any(-1)
        columns["joints_2d_valid"] = valid_2d
    if hand.occluded is not None:  # 1 occluded, 0 not, -1 no label (absent hands; the schema's default)
        columns["joints_occluded"] = np.where(valid[:, None], np.asarray(hand.occluded, dtype=bool)[rows], -1
                                              ).astype(np.int8)
    problems = {int(k): "joints marked valid are not finite" for k in np.flatnonzero(bad)}
    rles = _masks(hand.mask, rows, infos, ctx, problems) if hand.mask is not None else None
    if rles is not None:
        columns["mask"] = rles
    columns["bbox"] = _boxes(hand.bbox, rles, joints_2d, joints_valid, rows)
    for name in ("mano_pose", "mano_shape"):
        if getattr(hand, name) is not None:
            columns[name] = _float_rows(getattr(hand, name), rows)
    if hand.contact is not None:
        columns["contact"] = [hand.contact[i] for i in rows]
    if hand.eval_box is not None:
        columns["eval_box"] = _float_rows(hand.eval_box, rows)
    return columns, problems


def _masks(given: list, rows: np.ndarray, infos: list[ImageInfo], ctx: Context, problems: dict[int, str]
           ) -> list[dict | None]:
    """RLE masks for `rows`; a row with a malformed polygon goes into `problems` (an error for that row)."""
    out = []
    for k, (row, info) in enumerate(zip(rows, infos)):
        mask = given[row]
        if isinstance(mask, Polygons):
            scale = (1.0, 1.0) if mask.size is None else (info.width / mask.size[0], info.height / mask.size[1])
            try:
                mask, dropped = masks.polygons_to_rle(mask.polygons, info.height, info.width, scale)
            except masks.BadPolygon as exc:
                problems.setdefault(k, str(exc))
                mask = None
            else:
                ctx.skip("polygon_under_3_points", dropped)
        out.append(mask)
    return out


def _boxes(source: np.ndarray | None, rles: list | None, joints_2d: np.ndarray, joints_valid: np.ndarray,
           rows: np.ndarray) -> list:
    """The box rule: the source's box, else the mask's, else the valid joints' (None when there is none)."""
    n = len(rows)
    boxes: list = [None] * n
    if source is not None:
        src = _float32(np.asarray(source, dtype=np.float64)[rows])
        for k in range(n):
            if np.isfinite(src[k]).all():
                boxes[k] = src[k]
    if rles is not None:
        for k in range(n):
            if boxes[k] is None and rles[k] is not None:
                box = masks.bbox(rles[k])
                boxes[k] = None if box is None else box.astype(np.float32)
    missing = [k for k in range(n) if boxes[k] is None]
    if missing:
        joint_boxes, has_box = geometry.bbox_from_points(joints_2d[missing], joints_valid[missing])
        for k, box, has in zip(missing, joint_boxes, has_box):
            if has:
                boxes[k] = box
    return boxes
