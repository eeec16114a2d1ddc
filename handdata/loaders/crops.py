"""Hand-crop samples (numpy): one per valid hand, its crop at 224 px, joints and camera carried into the crop, KPE.

The crop follows WildHands (formats/arctic_and_wildhands.md §8.2, §8.10): a square of side scale x max(w, h) of
the hand box (`{side}_bbox`; scale 1.5, 1.75 for AssemblyHands), resized to `size`. The image is decoded at the
smallest libjpeg scale (1/2, 1/4, 1/8) that still gives at least `size` pixels across the crop, and the crop is
cut from those pixels in one affine warp (WildHands cuts it from its 224 px full-image patch: the same region,
here with the original detail). Coordinates use pixel centres on integers throughout; a pixel j of an image
decoded at 1/r covers original pixels j*r .. j*r + r - 1, its centre at (j + 0.5) r - 0.5.
Every array of a sample has one shape whatever the hand has (absent values are zeros with a `has_*` flag), so
that batches collate without special cases.

`crop="perspective"` cuts every crop with a virtual pinhole camera turned to the hand instead
(handdata.loaders.perspective: exact intrinsics and KPE for any camera model); rows whose camera is not a pinhole
(HOT3D's fisheye624) are always cut so, since no axis-aligned crop of a fisheye image has pinhole intrinsics.
`crop_rotation` is the crop camera's rotation in the source camera frame (the identity for box crops).

Options on every sample: `flip="left_to_right"` mirrors each left hand into a right one (as HaMeR trains): the
crop's pixels (j -> size - 1 - j), its 2D joints the same way, the 3D joints and the crop camera's frame by
x -> -x, the intrinsics' cx -> size - 1 - cx (so the flipped joints still project through the flipped K), the KPE
angles (horizontal ones negated, left and right corners swapped: the mirrored crop box's), MANO's axis-angles
(x, -y, -z per joint, HaMeR's fliplr_params), the mask, and the side; `flip_sample` is that mirror, its own
inverse. `joint_order=` gives the joints in another order (handdata.core.joints). `transform=` is called on the
finished sample (torchvision v2 style: the whole sample in, a sample out). `offsets=(-2, -1, 0)` gives temporal
windows: the same hand in the rows at those offsets of its sequence and camera, each value stacked along a first
axis, with `is_pad` where a neighbour is missing (past the sequence, or the hand absent there) and the nearest
frame of the window that has the hand stands in (LeRobot's padding).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from handdata.core import geometry, joints

from handdata.core import masks
from handdata.dataset.open import Dataset
from handdata.dataset.rows import check_joint_order
from handdata.loaders import perspective
from handdata.io.errors import HanddataError
from handdata.io.media import decode, probe
from handdata.core.schema import SIDES, given

SIZE = 224
CROP_SCALE = {"assemblyhands": 1.75}  # assembly_dataset.py: 1.75; every other WildHands dataset: 1.5
DEFAULT_CROP_SCALE = 1.5
NO_GRASP = 8  # WildHands' class for "no grasp label"
HAND_COLUMNS = ("valid", "joints_2d", "joints_valid", "joints_3d", "bbox", "mano_pose", "mano_shape", "mask")
LAYER_COLUMNS = ("grasp", "det_mask")


def decode_scale(crop_side: float, size: int = SIZE) -> int:
    """The largest libjpeg reduction r in (1, 2, 4, 8) with crop_side / r >= size."""
    for r in (8, 4, 2):
        if crop_side / r >= size:
            return r
    return 1


def crop_image(data: bytes, box: np.ndarray, size: int = SIZE, reduced: bool = True, where: str = "image",
               interpolation: int = cv2.INTER_LINEAR, expected: tuple[int, int] | None = None) -> tuple[np.ndarray, int]:
    """The size x size RGB crop of `box` (x0, y0, x1, y1 original px, square) and the decode reduction used;
    `expected` (width, height): the row's size, which the stored image must have (its boxes are in its pixels)."""
    info = probe(data, where, check_end=False)
    check_size(info, expected, where)
    r = decode_scale(box[2] - box[0], size) if reduced and info.format == "jpeg" else 1
    pixels = decode(data, reduce=r)
    if pixels is None:
        raise HanddataError(where, None, "image does not decode")
    s = size / (box[2] - box[0])
    # crop px = (original - box origin) * s, original = (reduced + 0.5) r - 0.5
    matrix = np.array([[r * s, 0, (0.5 * r - 0.5 - box[0]) * s], [0, r * s, (0.5 * r - 0.5 - box[1]) * s]])
    crop = cv2.warpAffine(pixels, matrix, (size, size), flags=interpolation, borderMode=cv2.BORDER_CONSTANT)
    return cv2.cvtColor(crop, cv2.COLOR_BGR2RGB), r


def check_size(info, expected: tuple[int, int] | None, where: str) -> None:
    """HanddataError when an image's header size is not the row's image_width x image_height."""
    if expected is not None and (info.width, info.height) != tuple(int(v) for v in expected):
        raise HanddataError(where, None, f"the stored image is {info.width}x{info.height}, the row's image_width x "
                            f"image_height {expected[0]}x{expected[1]}: its joints and boxes would be cut wrong")


@dataclass(frozen=True)
class PerspectiveView:
    """What a crop camera sees of a stored image: `image` RGB (size, size, 3); `reduce` the JPEG decode reduction
    used; `footprint` x0, y0, x1, y1 of the source pixels its rays reach (NaN when none); `maps` cv2.remap's
    full-resolution maps (-1 where a ray misses the image)."""

    image: np.ndarray
    reduce: int
    footprint: np.ndarray
    maps: tuple[np.ndarray, np.ndarray]


def perspective_image(data: bytes, camera: perspective.CropCamera, source: perspective.SourceCamera,
                      reduced: bool = True, where: str = "image", expected: tuple[int, int] | None = None
                      ) -> PerspectiveView:
    """The crop camera's view of the encoded image `data` (bilinear, through the source camera model), decoded at
    the smallest JPEG scale that still gives the crop its resolution when `reduced`."""
    info = probe(data, where, check_end=False)
    check_size(info, expected, where)
    map_x, map_y = perspective.remap_maps(camera, source)  # source pixels of the crop's pixels
    reached = (map_x >= 0) & (map_y >= 0)
    footprint = np.array([map_x[reached].min(), map_y[reached].min(), map_x[reached].max(), map_y[reached].max()]) \
        if reached.any() else np.full(4, np.nan)
    side_px = np.nanmax(footprint[2:] - footprint[:2]) if reached.any() else 0.0
    reduce = decode_scale(side_px, camera.size) if reduced and info.format == "jpeg" else 1
    pixels = decode(data, reduce=reduce)
    if pixels is None:
        raise HanddataError(where, None, "image does not decode")
    if pixels.ndim == 2:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_GRAY2BGR)
    scaled = [np.where(reached, (m + 0.5) / reduce - 0.5, -1).astype(np.float32) for m in (map_x, map_y)]
    image = cv2.cvtColor(cv2.remap(pixels, *scaled, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                         cv2.COLOR_BGR2RGB)
    return PerspectiveView(image, reduce, footprint, (map_x, map_y))


def crop_mask(rle: dict, box: np.ndarray, size: int = SIZE) -> np.ndarray:
    """The size x size crop of a mask (nearest neighbour), uint8 0/1."""
    s = size / (box[2] - box[0])
    matrix = np.array([[s, 0, -box[0] * s], [0, s, -box[1] * s]])
    return cv2.warpAffine(masks.decode(rle), matrix, (size, size), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT)


def _mask(row: dict, side: str) -> dict | None:
    """The hand's ground-truth mask, else a detected one (a label layer's), else None."""
    mask = row.get(f"{side}_mask")
    return mask if mask is not None else row.get(f"{side}_det_mask")


class HandCrops:
    """One sample per valid hand (with a box) of one or more datasets, in dataset then row order.

    `layers` are read with each dataset that has them (grasp classes; a detected mask where there is no
    ground-truth one). `kpe_fallback` for rows without intrinsics: "normalized" (the points' coordinates in
    [-1, 1], WildHands' sinusoidal_cc) or "weak_perspective" (angles with f = 1000 px, what WildHands' EPIC and
    Ego4D loaders assume). `jitter` moves the box centre by up to that fraction of its size (training)."""

    def __init__(self, datasets: Dataset | str | Path | Sequence, layers: Sequence[str] = (), size: int = SIZE,
                 scale: float | None = None, reduced_decode: bool = True, jitter: float = 0.0,
                 kpe_fallback: str = "normalized", seed: int = 0, crop: str = "box",
                 exclude_flags: Sequence[str] = (), flip: str | None = None, joint_order: str | None = None,
                 transform: Callable[[dict], dict] | None = None, offsets: Sequence[int] | None = None):
        if flip not in (None, "left_to_right"):
            raise ValueError(f"flip must be None or left_to_right, got {flip!r}")
        self.flip, self.transform = flip, transform
        self.joint_order = check_joint_order(joint_order)
        self.offsets = tuple(int(o) for o in offsets) if offsets is not None else None
        if self.offsets is not None and 0 not in self.offsets:
            raise ValueError("offsets must hold 0 (the hand's own row)")
        if kpe_fallback not in ("normalized", "weak_perspective"):
            raise ValueError(f"kpe_fallback must be normalized or weak_perspective, got {kpe_fallback!r}")
        if crop not in ("box", "perspective"):
            raise ValueError(f"crop must be box or perspective, got {crop!r}")
        self.crop = crop
        self.exclude_flags = set(exclude_flags)
        if self.exclude_flags:
            from handdata.core.audit_flags import check_reasons

            check_reasons(sorted(self.exclude_flags))
            if "audit" not in layers:
                raise HanddataError(None, None, "exclude_flags reads the audit layer: give layers=[..., 'audit'] "
                                    "(handdata audit DATASET writes it)")
        sources = datasets if isinstance(datasets, (list, tuple)) else [datasets]
        self.datasets = [self._open(d, layers) for d in sources]
        known = {name for ds in self.datasets for name in ds.manifest.layer_names}
        unknown = [layer for layer in layers if layer not in known]
        if unknown:  # read where present, but a name no dataset has is a typo, not an absent layer
            raise HanddataError(None, None, f"no dataset of these has a label layer {unknown[0]!r} (layers: "
                                f"{', '.join(sorted(known)) or 'none'})")
        self.size, self.scale, self.reduced, self.jitter = size, scale, reduced_decode, jitter
        self.kpe_fallback, self.seed, self.epoch = kpe_fallback, seed, 0
        self.index = self._index()

    @staticmethod
    def _open(dataset, layers: Sequence[str]) -> Dataset:
        base = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
        have = [layer for layer in layers if layer in base.manifest.layer_names]
        columns = ["sample_id", "dataset", "image", "image_width", "image_height", "intrinsics"] + [
            c for c in ("camera_model", "camera_params") if c in base.column_names] + [
            f"{s}_{c}" for s in SIDES for c in HAND_COLUMNS]
        opened = base.raw(have)  # a view's rows kept
        layer_columns = [f"{s}_{c}" for s in SIDES for c in LAYER_COLUMNS] if have else []
        if "audit" in have:
            layer_columns += [f"{s}_audit_flags" for s in SIDES]
        return opened.select_columns(columns + layer_columns)

    def _index(self) -> np.ndarray:
        """(n, 3) int64: dataset, row, side (0 right, 1 left) of every valid hand with a box."""
        parts = []
        for d, ds in enumerate(self.datasets):
            audited = self.exclude_flags and f"{SIDES[0]}_audit_flags" in ds.column_names
            table = ds.to_table(columns=[f"{s}_{c}" for s in SIDES for c in ("valid", "bbox")] + (
                [f"{s}_audit_flags" for s in SIDES] if audited else []))
            for side_index, side in enumerate(SIDES):
                valid = table.column(f"{side}_valid").to_numpy(zero_copy_only=False)
                has_box = given(table.column(f"{side}_bbox"))
                keep = valid & has_box
                if audited:  # hands the audit flagged for one of exclude_flags are left out
                    keep &= np.array([not (set(f or ()) & self.exclude_flags)
                                      for f in table.column(f"{side}_audit_flags").to_pylist()])
                rows = np.flatnonzero(keep)
                parts.append(np.stack([np.full(len(rows), d), rows, np.full(len(rows), side_index)], 1))
        index = np.concatenate(parts) if parts else np.zeros((0, 3), np.int64)
        return index[np.lexsort((index[:, 2], index[:, 1], index[:, 0]))].astype(np.int64)

    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        """The jitter draws from (seed, epoch, item): the same epoch gives the same crops."""
        self.epoch = epoch

    def __getitem__(self, i: int) -> dict:
        d, row, side = (int(v) for v in self.index[i])
        rng = np.random.default_rng([self.seed, self.epoch, i]) if self.jitter else None
        if self.offsets is not None:
            return self.window(self.datasets[d], row, SIDES[side], rng)
        return self.sample(self.datasets[d][row], SIDES[side], rng, self.datasets[d])

    def window(self, dataset: Dataset, row: int, side: str, rng: np.random.Generator | None = None) -> dict:
        """The samples of one hand at `offsets` in its sequence and camera (view row `row` of `dataset`), stacked
        along a first axis, with `is_pad` (module docstring); one rng draw serves the whole window."""
        rows, pad = dataset.window_rows(row, self.offsets)
        raw = [dataset.folder_row(int(r)) for r in rows]
        has = np.array([bool(r[f"{side}_valid"]) and r[f"{side}_bbox"] is not None for r in raw])
        centre = self.offsets.index(0)
        pad = pad | ~has
        for t in range(len(rows)):  # a missing frame: the nearest frame toward the centre that has the hand
            if not has[t]:
                step = 1 if t < centre else -1
                k = t
                while not has[k]:
                    k += step
                raw[t] = raw[k]
        state = rng.bit_generator.state if rng is not None else None
        samples = []
        for r in raw:
            if rng is not None:
                rng.bit_generator.state = state  # the same jitter in every frame: one box motion per window
            samples.append(self.sample(r, side, rng, dataset))
        out = stack_samples(samples)
        out["is_pad"] = pad
        return out

    def crop_box(self, row: dict, side: str, rng: np.random.Generator | None = None) -> np.ndarray:
        box = np.asarray(row[f"{side}_bbox"], dtype=np.float64)
        if rng is not None:
            extent = box[2:] - box[:2]
            box = box + np.tile(rng.uniform(-self.jitter, self.jitter, 2) * extent, 2)
        return geometry.crop_box(box, self.scale or CROP_SCALE.get(row["dataset"], DEFAULT_CROP_SCALE))

    def sample(self, row: dict, side: str, rng: np.random.Generator | None = None, dataset: Dataset | None = None
               ) -> dict:
        """The sample of one hand of a row (a dict as a Dataset gives it, images not decoded)."""
        if self.crop == "perspective" or (row.get("camera_model") or "pinhole") != "pinhole":
            return self.perspective_sample(row, side, rng, dataset)
        box = self.crop_box(row, side, rng)
        size = (row["image_width"], row["image_height"])
        data = (dataset or self.datasets[0]).image_bytes(row["image"])
        image, reduce = crop_image(data, box, self.size, self.reduced, row["sample_id"], expected=size)
        to_crop = geometry.crop_transform(box, self.size)
        joints_2d = to_crop.points(row[f"{side}_joints_2d"].astype(np.float64))
        valid = row[f"{side}_joints_valid"].astype(bool)
        has_k = row["intrinsics"] is not None
        k = np.asarray(row["intrinsics"], np.float64) if has_k else geometry.weak_perspective_intrinsics(size)
        if has_k or self.kpe_fallback == "weak_perspective":
            angles = geometry.kpe_angles(box, k)
        else:
            angles = geometry.kpe_normalized(box, size)
        mask = _mask(row, side)
        has_mask = mask is not None
        crop = crop_mask(mask, box, self.size) if has_mask else np.zeros((self.size, self.size), np.uint8)
        return self._assemble(row, side, image, reduce, box, joints_2d, valid, to_crop.intrinsics(k), has_k, angles,
                              crop, has_mask, np.eye(3))

    def perspective_sample(self, row: dict, side: str, rng: np.random.Generator | None = None,
                           dataset: Dataset | None = None) -> dict:
        """The sample of one hand cut by a virtual pinhole camera turned to it (handdata.loaders.perspective)."""
        source = perspective.source_camera(row, row["sample_id"])
        joints_2d = np.asarray(row[f"{side}_joints_2d"], np.float64)
        valid = row[f"{side}_joints_valid"].astype(bool)
        box = np.asarray(row[f"{side}_bbox"], np.float64)
        points = joints_2d[valid] if valid.sum() >= 2 else box[[0, 1, 0, 3, 2, 1, 2, 3]].reshape(4, 2)
        if rng is not None:
            points = points + rng.uniform(-self.jitter, self.jitter, 2) * (box[2:] - box[:2])
        camera = perspective.look_at(source.unproject(points), self.size,
                                     self.scale or CROP_SCALE.get(row["dataset"], DEFAULT_CROP_SCALE))
        size = (row["image_width"], row["image_height"])
        data = (dataset or self.datasets[0]).image_bytes(row["image"])
        view = perspective_image(data, camera, source, self.reduced, row["sample_id"], size)
        image, reduce, footprint, (map_x, map_y) = view.image, view.reduce, view.footprint, view.maps
        joints_3d = row[f"{side}_joints_3d"]
        rays = np.asarray(joints_3d, np.float64) if joints_3d is not None else source.unproject(joints_2d)
        crop_2d = camera.project(rays)
        valid = valid & np.isfinite(crop_2d).all(1)
        mask = _mask(row, side)
        has_mask = mask is not None
        crop_mask_pixels = cv2.remap(masks.decode(mask), map_x, map_y, cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_CONSTANT) if has_mask else np.zeros((self.size, self.size), np.uint8)
        return self._assemble(row, side, image, reduce, footprint, crop_2d, valid, camera.intrinsics(), True,
                              camera.kpe_angles(), crop_mask_pixels, has_mask, camera.rotation)

    def _assemble(self, row: dict, side: str, image, reduce: int, box, joints_2d, valid, intrinsics, has_k: bool,
                  angles, mask, has_mask: bool, rotation) -> dict:
        sample = self._fields(row, side, image, reduce, box, joints_2d, valid, intrinsics, has_k, angles, mask,
                              has_mask, rotation)
        if self.flip == "left_to_right" and side == "left":
            sample = flip_sample(sample, self.size)
        if self.joint_order is not None:
            for key, axis in (("joints_2d", -2), ("joints_2d_norm", -2), ("joints_3d", -2), ("joints_valid", -1)):
                sample[key] = joints.reorder(sample[key], "mano21", self.joint_order, axis=axis)
            sample["joints_valid"] = sample["joints_valid"].astype(bool)
        return self.transform(sample) if self.transform is not None else sample

    def _fields(self, row: dict, side: str, image, reduce: int, box, joints_2d, valid, intrinsics, has_k: bool,
                angles, mask, has_mask: bool, rotation) -> dict:
        grasp = row.get(f"{side}_grasp")
        joints_3d, mano_pose, mano_shape = row[f"{side}_joints_3d"], row[f"{side}_mano_pose"], row[f"{side}_mano_shape"]
        joints_2d = np.nan_to_num(joints_2d)
        return {
            "sample_id": row["sample_id"], "dataset": row["dataset"], "side": side, "is_right": side == "right",
            "image": image, "decode_reduce": reduce, "box": np.asarray(box, np.float32),
            "joints_2d": np.where(valid[:, None], joints_2d, 0).astype(np.float32),
            "joints_2d_norm": np.where(valid[:, None], 2 * joints_2d / self.size - 1, 0).astype(np.float32),
            "joints_valid": valid,
            "joints_3d": np.zeros((21, 3), np.float32) if joints_3d is None else np.nan_to_num(joints_3d),
            "has_3d": joints_3d is not None,
            "mano_pose": np.zeros(48, np.float32) if mano_pose is None else np.array(mano_pose, np.float32),
            "mano_shape": np.zeros(10, np.float32) if mano_shape is None else np.array(mano_shape, np.float32),
            "has_mano": mano_pose is not None,
            "intrinsics": np.asarray(intrinsics, np.float32), "has_intrinsics": has_k,
            "kpe_angles": np.asarray(angles, np.float32), "kpe": geometry.kpe_encoding(angles).astype(np.float32),
            "crop_rotation": np.asarray(rotation, np.float32),
            "mask": mask, "has_mask": has_mask,
            "grasp": np.int64(NO_GRASP if grasp is None else grasp), "has_grasp": grasp is not None,
            "flipped": False,
        }


MIRROR_SIGNS = np.outer([-1, 1, 1], [-1, 1, 1]).astype(np.float32)  # M R M element by element, M: x -> -x
KPE_MIRRORED_POINTS = [0, 3, 4, 1, 2]  # centre, (x0, y0), (x0, y1), (x1, y0), (x1, y1) with x0 and x1 exchanged


def flip_sample(sample: dict, size: int = SIZE) -> dict:
    """The sample mirrored left to right (module docstring): a left hand's crop as a right hand's, and back."""
    out = dict(sample)
    valid = np.asarray(sample["joints_valid"], bool)
    j2d = np.array(sample["joints_2d"], np.float32)
    j2d[:, 0] = np.where(valid, (size - 1) - j2d[:, 0], j2d[:, 0])  # pixel centres on integers: j -> size-1-j
    out["joints_2d"] = j2d
    out["joints_2d_norm"] = np.where(valid[:, None], 2 * j2d / size - 1, 0).astype(np.float32)
    out["joints_3d"] = (np.asarray(sample["joints_3d"], np.float32) * np.array([-1, 1, 1], np.float32)) + 0.0
    k = np.array(sample["intrinsics"], np.float32)
    k[2] = (size - 1) - k[2]  # u' = fx (-X) / Z + (size - 1 - cx) = size - 1 - u
    out["intrinsics"] = k
    angles = np.asarray(sample["kpe_angles"], np.float64).reshape(5, 2)[KPE_MIRRORED_POINTS] * [-1, 1]
    out["kpe_angles"] = angles.reshape(10).astype(np.float32)
    out["kpe"] = geometry.kpe_encoding(angles.reshape(10)).astype(np.float32)
    out["crop_rotation"] = np.asarray(sample["crop_rotation"], np.float32) * MIRROR_SIGNS  # M R M, M = diag(-1, 1, 1)
    pose = np.array(sample["mano_pose"], np.float32).reshape(16, 3) * np.array([1, -1, -1], np.float32)
    out["mano_pose"] = pose.reshape(48) + 0.0  # HaMeR's fliplr_params: y and z of every axis-angle negated
    out["image"] = np.ascontiguousarray(np.asarray(sample["image"])[:, ::-1])
    out["mask"] = np.ascontiguousarray(np.asarray(sample["mask"])[:, ::-1])
    out["side"] = "right" if sample["side"] == "left" else "left"
    out["is_right"] = out["side"] == "right"
    out["flipped"] = not sample.get("flipped", False)
    return out


def stack_samples(samples: list[dict]) -> dict:
    """Samples of one window as one: arrays and numbers stacked along a first axis, strings as lists."""
    out = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if all(isinstance(v, (np.ndarray, np.generic, bool, int, float)) for v in values):
            out[key] = np.stack([np.asarray(v) for v in values])
        else:
            out[key] = values
    return out
