"""WildHands' training samples from handdata datasets: what the official dataset classes return, key for key.

`WildHandsFrames(datasets, task=...)` is a map-style dataset of `(inputs, targets, meta_info)` as the official
classes of ap229997/hands@83032775 return them (src/datasets/*_dataset.py; which class stands in for which dataset
and task, with its constants: `classes.CLASSES`), so that `HandsLight`, `process_data_light` and
`compute_loss_light` train on a `default_collate` batch unchanged. Keys (pos_enc "center+corner_latent", the
official default; "dense" and "dense_latent" give r_dense_angle / r_dense_mask instead of the center and corner
angles and targets, as the classes do):
- inputs: img, r_img, l_img (3, 224, 224) float32, ImageNet-normalised; r_bbox, l_bbox (the crop boxes in the 224 px
  letterbox, int16); r_bbox_og, l_bbox_og; r_center_angle (2), r_corner_angle (8) and the left ones (the KPE angles);
- targets: mano.pose.{r,l} (48), mano.beta.{r,l} (10), mano.j2d.norm.{r,l} (21, 2) in [-1, 1] of the letterbox,
  mano.j3d.full.{r,l} (21, 3) m camera frame, center.*, corner.*, grasp.* (8 = none), grasp_valid_*, is_valid,
  right_valid, left_valid, joints_valid_{r,l} (21), render.{r,l} (1, 224, 224) and render_valid_* (the mask in the
  letterbox frame the renderer draws in); H2O adds mano.trans.*, Ego-Exo4D joints3d_valid_*;
- meta_info: imgname (the sample_id), intrinsics (3, 3) of the letterbox, dist, center, rot_angle, dataset,
  is_flipped and the loss switches of the class (EpicHands' class has no dist, center, rot_angle).
Each value has the official class's Python type, dtype and shape (tests/data/wildhands_official.json holds them,
recorded by running the official classes on the demo's files).

`fidelity="official"` (default) reproduces the official pixels and numbers (`official.py`): the letterbox of the
whole image after a 5x5 sigma-8 blur, crops upsampled from it, integer boxes clipped to [0, 223], 2D targets
int(x) + 1. `fidelity="sharp"` cuts the letterbox and the crops from the native pixels (the smallest JPEG decode
that covers them) and keeps every coordinate continuous: the better input for training a new model (a 224 px crop
of a hand that covers 40 px of the letterbox holds real detail instead of an upsampled blur); keys, types and
switches are the same.

`augment=True` (training) draws WildHands' augm_params per (seed, epoch, sample): rotation, colour noise, flip
(`flip_prob`, 0 by default as officially), and the box jitter of the ARCTIC and AssemblyHands classes; off for
evaluation. Masks (task "mask"): `mask_source="predicted"` (the label layer's masks, the official default) or "gt"
(VISOR's own), kept only for unoccluded hands (`unoccluded_filter`, WildHands' modal_amodal_annot.pkl read by
`handdata label wildhands --modal`; Ego4D counts every hand unoccluded, as ego_seg_dataset.py:81).

Where the official code has a bug that changes supervision, the evident intent is followed instead:
1. render_valid_r is computed from left_valid and render_valid_l from right_valid (epic_seg_dataset.py:500-501,
   ego_seg_dataset.py:500-501): each side's own box validity is used.
2. A rotation augmentation turns the 2D targets and the global orientation (pose_processing) but not the 3D joints
   (every class): the 3D joints are turned too, by the same R_z(-rot) about the optical axis (exact when the
   principal point is at the image centre; the 2D rotation is about the letterbox centre).
3. The first sample's camera is cached and reused for every later sample of a dataset object (self.egocam_k:
   hands_light_dataset.py:240-245, ego_exo_dataset.py:236-243): each sample's own intrinsics are used.
4. With a flip, r_img is the flipped right crop while r_bbox is the mirrored left box (hands_light_dataset.py:190-
   197), and the grasp and mask classes flip nothing while marking is_flipped: every class mirrors its inputs, the
   right inputs being the mirrored left hand's (box, crop, KPE angles), targets unflipped, as the model's flip
   branch (model.py:341-368) expects.
5. A mask box that starts left of or above the image empties the mask (negative slice starts wrap,
   epic_seg_dataset.py:139): the box is clipped to the image.
6. H2O's absent hand projects (0, 0, 0) into NaN, cast to a huge negative integer (h2o_dataset.py:111-119): it
   is the (0, 0) pixel here, as the other classes' dummy hands; its joints are invalid either way.
Rows: "pose" every row (AssemblyHands: the rows with 3D joints, the frames its class can load: it reads every
frame's extrinsics and joint_3d, assembly_dataset.py:219-231, and raises without them); "grasp" and "mask" the rows
with a hand box (the official grasp and mask files list the images that have one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from handdata.core import geometry
from handdata.dataset.open import Dataset
from handdata.io.errors import HanddataError
from handdata.loaders.crops import check_size, decode_scale
from handdata.loaders.wildhands import official
from handdata.loaders.wildhands.classes import (MEAN_BETA, NO_GRASP, SWITCHES, OfficialClass, hand_source,
                                                official_class)
from handdata.io.media import decode, probe
from handdata.core.schema import SIDES, given
from handdata.dataset.rows import meta as row_meta

SHORT = {"right": "r", "left": "l"}
FIDELITIES = ("official", "sharp")
POS_ENCODINGS = ("center+corner_latent", "center+corner", "dense", "dense_latent")
LAYER_FIELDS = ("det_bbox", "det_mask", "grasp", "unoccluded")


@dataclass(frozen=True)
class AdapterOptions:
    task: str = "pose"
    fidelity: str = "official"
    augment: bool = False
    seed: int = 0
    flip_prob: float = 0.0
    rot_factor: float = 30.0
    noise_factor: float = 0.4
    pos_enc: str = "center+corner_latent"
    mask_source: str = "predicted"
    unoccluded_filter: bool = True


class WildHandsTransform:
    """A frame row -> WildHands' (inputs, targets, meta_info), for a dataset opened with its label layers (the
    first of `dataset.layers` gives the grasp and mask tasks' boxes). FrameStream(items="frames") uses it; pass
    `rng` (FrameStream does, per seed, epoch and sample) for the training augmentation."""

    def __init__(self, task: str = "pose", fidelity: str = "official", augment: bool = False, seed: int = 0,
                 mask_source: str = "predicted", unoccluded_filter: bool = True, pos_enc: str = "center+corner_latent",
                 flip_prob: float = 0.0, rot_factor: float = 30.0, noise_factor: float = 0.4):
        if fidelity not in FIDELITIES:
            raise ValueError(f"fidelity must be one of {', '.join(FIDELITIES)}, got {fidelity!r}")
        if pos_enc not in POS_ENCODINGS:
            raise ValueError(f"pos_enc must be one of {', '.join(POS_ENCODINGS)}, got {pos_enc!r}")
        if mask_source not in ("predicted", "gt"):
            raise ValueError(f"mask_source must be predicted or gt, got {mask_source!r}")
        if task not in ("pose", "grasp", "mask"):
            raise ValueError(f"task must be pose, grasp or mask, got {task!r}")
        self.options = AdapterOptions(task, fidelity, augment, seed, flip_prob, rot_factor, noise_factor, pos_enc,
                                      mask_source, unoccluded_filter)
        self.wants_rng = augment

    def __call__(self, row: dict, dataset: Dataset, rng: np.random.Generator | None = None):
        spec = official_class(dataset.manifest.source.dataset, self.options.task)
        from_layer = bool(dataset.layers) and self.options.task != "pose"
        return wildhands_sample(row, dataset, spec, self.options, from_layer, rng if self.options.augment else None)


class WildHandsFrames:
    """Map-style WildHands samples over one or more handdata datasets (see the module docstring).

    Args:
        datasets: dataset folders or `handdata.open` datasets.
        task: "pose", "grasp" or "mask": which official class family each dataset stands in for.
        layers: label layers to read (grasp and mask tasks: the first one a dataset has gives boxes, grasps, masks).
        fidelity: "official" or "sharp".
        augment: WildHands' training augmentation, seeded per (seed, epoch, sample).
        mask_source: "predicted" or "gt" (default: predicted when a layer has masks).
    """

    def __init__(self, datasets, task: str = "pose", layers: Sequence[str] = (), fidelity: str = "official",
                 augment: bool = False, seed: int = 0, mask_source: str | None = None, unoccluded_filter: bool = True,
                 pos_enc: str = "center+corner_latent", flip_prob: float = 0.0, rot_factor: float = 30.0,
                 noise_factor: float = 0.4):
        sources = datasets if isinstance(datasets, (list, tuple)) else [datasets]
        opened = [d if isinstance(d, Dataset) else Dataset(d, decode=False) for d in sources]
        everywhere = {name for ds in opened for name in ds.manifest.layer_names}
        unknown = [name for name in layers if name not in everywhere]
        if unknown:  # a layer no dataset has is a typo, not a layer some datasets lack
            raise HanddataError(None, None, f"no dataset has a label layer {unknown[0]!r} (layers: "
                                f"{', '.join(sorted(everywhere)) or 'none'})")
        self.datasets = []
        for base in opened:
            have = [name for name in layers if name in base.manifest.layer_names] if task != "pose" else []
            official_class(base.manifest.source.dataset, task)  # refused here when no class reads it
            self.datasets.append(base.raw(have[:1]))
        if mask_source is None:
            mask_source = "predicted" if any(_layer_has(ds, "det_mask") for ds in self.datasets) else "gt"
        self.transform = WildHandsTransform(task, fidelity, augment, seed, mask_source, unoccluded_filter, pos_enc,
                                            flip_prob, rot_factor, noise_factor)
        self.options = self.transform.options
        if task == "mask" and unoccluded_filter:
            for ds in self.datasets:
                if ds.manifest.source.dataset == "visor" and not _layer_has(ds, "unoccluded"):
                    raise HanddataError(ds.path, None, "WildHands trains masks on unoccluded hands only "
                                        "(modal_amodal_annot.pkl): add it with `handdata label wildhands ... --modal "
                                        "FILE`, or pass unoccluded_filter=False")
        self.epoch = 0
        self.index = self._index()

    def _index(self) -> np.ndarray:
        """(n, 2) dataset, row of every sample."""
        parts = []
        for d, ds in enumerate(self.datasets):
            if self.options.task == "pose" and official_class(ds.metadata.source.dataset, "pose").needs_3d:
                table = ds.to_table(columns=[f"{s}_joints_3d" for s in SIDES])  # the frames the class can load
                rows = np.flatnonzero(np.logical_or.reduce([given(table.column(c)) for c in table.column_names]))
            elif self.options.task == "pose":
                rows = np.arange(len(ds))
            else:
                box = "det_bbox" if ds.layers else "bbox"
                table = ds.to_table(columns=[f"{s}_{c}" for s in SIDES for c in (box, "valid")])
                has = np.zeros(table.num_rows, bool)
                for side in SIDES:
                    present = given(table.column(f"{side}_{box}"))
                    if box == "bbox":
                        present &= table.column(f"{side}_valid").to_numpy(zero_copy_only=False)
                    has |= present
                rows = np.flatnonzero(has)
            parts.append(np.stack([np.full(len(rows), d), rows], 1))
        return np.concatenate(parts).astype(np.int64) if parts else np.zeros((0, 2), np.int64)

    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        """The augmentation draws from (seed, epoch, sample): the same epoch gives the same samples."""
        self.epoch = epoch

    def __getitem__(self, i: int):
        d, row = (int(v) for v in self.index[i])
        rng = np.random.default_rng([self.options.seed, self.epoch, i]) if self.options.augment else None
        return self.transform(self.datasets[d][row], self.datasets[d], rng)


def _layer_has(dataset: Dataset, field: str) -> bool:
    """Whether the dataset's (first) layer holds any value of {side}_{field}."""
    if not dataset.layers:
        return False
    table = dataset.to_table(columns=[f"{s}_{field}" for s in SIDES])
    return any(table.column(c).null_count < table.num_rows for c in table.column_names)


def wildhands_sample(row: dict, dataset: Dataset, spec: OfficialClass, options: AdapterOptions,
                     from_layer: bool = False, rng: np.random.Generator | None = None):
    """One row as `spec`'s official class returns it (see the module docstring)."""
    size = (int(row["image_width"]), int(row["image_height"]))
    aug = official.augmentation_draw(rng, options.flip_prob, options.noise_factor, options.rot_factor) \
        if rng is not None else official.Augmentation()
    centre = (size[0] // 2, size[1] // 2) if spec.integer_centre else (size[0] / 2, size[1] / 2)
    matrix = official.letterbox_matrix(size, aug.rot, centre)
    sharp = options.fidelity == "sharp"
    has_k = spec.intrinsics == "row" and row.get("intrinsics") is not None
    k224 = official.intrinsics_224(np.asarray(row["intrinsics"]) if has_k else None, size)
    inputs: dict = {}
    targets: dict = {}
    meta: dict = {"imgname": row["sample_id"], "intrinsics": k224}
    boxes, valid = {}, {}
    is_valid = float(row_meta(row).get("is_valid", 1)) if spec.name == "hands" else 1.0  # ARCTIC's flag
    for side, s in SHORT.items():
        layer = {f: row.get(f"{side}_{f}") for f in LAYER_FIELDS} if from_layer else {}
        hand = hand_source(spec, row, side, layer, options.mask_source)
        if row["dataset"] == "ego4d":
            hand.unoccluded = True  # "assume everything is unoccluded" (ego_seg_dataset.py:81)
        valid[s] = hand.valid * is_valid
        j2d_px = official.points(matrix, hand.joints_2d) if sharp else official.quantise(matrix, hand.joints_2d)
        j2d_norm = official.normalised(j2d_px)
        box, bbox_og = _hand_box(spec, hand, j2d_norm, matrix, sharp)
        if options.augment and spec.jitter and box is not None:
            box = official.jitter_box(box, rng)
            corners = np.array([box[0], box[1], box[0] + box[2], box[1] + box[3]]).astype(np.int16).clip(0, 223)
            if corners[2] == corners[0] or corners[3] == corners[1]:
                box = None
        boxes[side] = box
        targets.update(_hand_targets(spec, hand, s, valid[s], j2d_norm, aug, options, size, centre))
        inputs[f"{s}_bbox_og"] = bbox_og
    data = dataset.image_bytes(row["image"])
    check_size(probe(data, row["sample_id"], check_end=False), size, row["sample_id"])
    if sharp:  # one decode, at the detail the finest of the letterbox and the two crops needs
        native = _Native(data, row["sample_id"])
        native.need([max(size)] + [spec.crop_scale * max(b[2], b[3]) * max(size) / official.RES  # image px across
                                   for b in boxes.values() if b is not None])
        image224 = native.warp(np.vstack([matrix, [0, 0, 1]]), float(max(size)))  # BGR uint8
    else:
        native = None
        image224 = official.letterbox_image(_decoded(data, row["sample_id"]), size, aug.rot, aug.pn, centre)
    normalise = (lambda image: _normalise_bgr8(image, aug.pn)) if sharp else official.normalise_image
    inputs["img"] = normalise(image224)
    crops = {side: _crop(image224, native, size, matrix, box, spec.crop_scale) for side, box in boxes.items()}
    if aug.flip:
        crops = {"right": _mirrored(crops["left"]), "left": _mirrored(crops["right"])}
        inputs["img"] = inputs["img"][:, :, ::-1].copy()
    k_kpe = k224 if not aug.flip else _mirrored_camera(k224)
    for side, s in SHORT.items():
        crop_image, crop_box, kpe_box = crops[side]
        inputs[f"{s}_img"] = normalise(crop_image)
        inputs[f"{s}_bbox"] = crop_box
        centre_angle, corner_angle = official.kpe_angles(kpe_box, k_kpe)
        if "center" in options.pos_enc:  # the classes' `if 'center' in args.pos_enc` (assembly_dataset.py:474-494)
            inputs[f"{s}_center_angle"], targets[f"center.{s}"] = centre_angle, centre_angle
        if "corner" in options.pos_enc:
            inputs[f"{s}_corner_angle"], targets[f"corner.{s}"] = corner_angle, corner_angle
        if "dense" in options.pos_enc:  # (assembly_dataset.py:496-515)
            k4 = (k_kpe[0, 0], k_kpe[1, 1], k_kpe[0, 2], k_kpe[1, 2])
            inputs[f"{s}_dense_angle"], inputs[f"{s}_dense_mask"] = geometry.kpe_dense(crop_box, k4)
    inputs = {k: inputs[k] for k in ("img", "r_img", "l_img", "r_bbox", "l_bbox", "r_bbox_og", "l_bbox_og",
                                     *(k for k in inputs if "angle" in k or "dense" in k))}
    targets["is_valid"] = int(is_valid) if spec.valid_type is int else is_valid
    for side, s in SHORT.items():
        targets[f"{side}_valid"] = spec.valid_type(valid[s])
    if "dist" in spec.meta_keys:
        dist = row.get("distortion") if spec.dist == "row" else None
        meta["dist"] = (np.asarray(dist, np.float32) if dist is not None and len(dist) == 8
                        else np.zeros(8, np.float32))
    if "center" in spec.meta_keys:
        box = row_meta(row).get("bbox") if spec.name == "hands" else None  # ARCTIC's own box centre
        meta["center"] = np.array(box[:2] if box else centre, np.float32)
    if "rot_angle" in spec.meta_keys:
        meta["rot_angle"] = np.float32(aug.rot)
    meta["dataset"] = spec.name
    meta["is_flipped"] = int(aug.flip)
    meta.update(zip(SWITCHES, spec.switches))
    return inputs, targets, meta


def _hand_targets(spec: OfficialClass, hand, s: str, valid: float, j2d_norm: np.ndarray, aug, options: AdapterOptions,
                  size, centre) -> dict:
    out: dict = {}
    pose = np.zeros(48, np.float32) if hand.pose is None else hand.pose.astype(np.float64).copy()
    if hand.pose is not None and aug.rot:
        pose[:3] = official.rotate_axis_angle(pose[:3], aug.rot)  # pose_processing
    out[f"mano.pose.{s}"] = pose.astype(np.float32)
    out[f"mano.beta.{s}"] = hand.beta if hand.beta is not None else (
        MEAN_BETA[s].copy() if spec.beta == "mean" else np.zeros(10, np.float32))
    if "mano.trans" in spec.extra_targets:
        out[f"mano.trans.{s}"] = hand.trans if hand.trans is not None else np.zeros(3, np.float32)
    out[f"mano.j2d.norm.{s}"] = (j2d_norm if spec.j2d == "letterbox" else np.zeros((21, 2))).astype(np.float32)
    j3d = hand.joints_3d.astype(np.float64)
    if aug.rot:  # the evident intent of rotating the pose: the joints turn with it (module docstring, 2)
        j3d = j3d @ official.rotation_z(aug.rot).T
    out[f"mano.j3d.full.{s}"] = j3d.astype(np.float32)
    grasp = hand.grasp if spec.grasp and hand.grasp is not None else NO_GRASP
    out[f"grasp.{s}"] = int(grasp)
    out[f"grasp_valid_{s}"] = float(valid) if spec.grasp_valid_float else 0
    hand_valid = float(spec.valid_type(valid))
    if spec.joints_valid == "ones":
        joints_valid = np.ones(21) * hand_valid
    elif spec.joints_valid == "annotation":
        joints_valid = hand.joints_valid
    elif spec.joints_valid == "visible":
        joints_valid = hand.joints_valid * hand_valid
    else:
        joints_valid = np.zeros(21)
    out[f"joints_valid_{s}"] = joints_valid.astype(spec.joints_valid_dtype)
    if "joints3d_valid" in spec.extra_targets:
        out[f"joints3d_valid_{s}"] = (hand.joints_3d_valid * hand_valid).astype(np.float64)
    if spec.render:
        unoccluded = bool(hand.unoccluded) or not options.unoccluded_filter
        mask = None
        if hand.mask is not None and hand.box is not None:
            from handdata.core import masks

            box_int = np.asarray(hand.box).astype(np.int16)  # the box in image pixels, int16 (r_bbox_og)
            mask = official.mask_224(masks.decode(hand.mask).astype(np.float32), box_int, size, aug.rot, centre)
        out[f"render.{s}"] = mask if mask is not None else np.zeros((1, 224, 224), np.float32)
        out[f"render_valid_{s}"] = float(unoccluded and mask is not None) * float(valid)
    else:
        out[f"render.{s}"] = np.zeros((1, 224, 224), np.float32)
        out[f"render_valid_{s}"] = 0
    return out


def _hand_box(spec: OfficialClass, hand, j2d_norm: np.ndarray, matrix: np.ndarray, sharp: bool):
    """(the hand box [x0, y0, w, h] in 224 px or None, inputs' bbox_og) as `spec`'s class builds them."""
    none_og = np.array([0, 0, official.RES - 1, official.RES - 1])
    if spec.box == "joints":  # ((norm + 1) / 2) x 223, min/max, clipped, int16 (hands_light_dataset.py:137-152)
        pix = ((j2d_norm + 1) / 2) * (official.RES - 1)
        if spec.joints_for_box == "valid":
            pix = pix[hand.joints_valid > 0]
        if not len(pix):
            return None, none_og
        box = np.array([*pix.min(0), *pix.max(0)]).clip(0, official.RES - 1)
        xywh = np.array([box[0], box[1], box[2] - box[0], box[3] - box[1]])
        og = xywh.astype(np.int16)
        if og[2] == 0 or og[3] == 0:
            return None, none_og
        return (xywh if sharp else og), og
    if hand.box is None:
        return None, none_og
    ends = hand.box.reshape(2, 2)  # the source box through the letterbox (assembly_dataset.py:373-379)
    ends224 = official.points(matrix, ends) if sharp else official.quantise(matrix, ends)
    pix = ((official.normalised(ends224) + 1) / 2) * official.RES
    if spec.clip_source_box:
        pix = pix.clip(0, official.RES - 1)
    xywh = np.array([pix[0, 0], pix[0, 1], pix[1, 0] - pix[0, 0], pix[1, 1] - pix[0, 1]])
    if spec.bbox_og == "image":
        return xywh, hand.box.astype(np.int16)
    og = xywh.astype(np.int16)
    return (xywh if sharp else og), og


def _crop(image224: np.ndarray, native: "_Native | None", size, matrix: np.ndarray, box, scale: float):
    """(crop (224, 224, 3) in [0, 1], r_bbox int16, the box its KPE angles are of); `native` for the sharp
    fidelity (cut from the native pixels), None for the official one (cut from the 224 px letterbox)."""
    if native is None or box is None:
        crop, crop_box = official.crop_and_pad(image224, box, scale)
        return crop, crop_box, crop_box.astype(np.float64)
    square = official.crop_square(box, scale)  # 224 px, continuous
    side = square[2] - square[0]
    to_crop = np.array([[official.RES / side, 0, -square[0] * official.RES / side],
                        [0, official.RES / side, -square[1] * official.RES / side], [0, 0, 1]])
    image_to_crop = to_crop @ np.vstack([matrix, [0, 0, 1]])  # image px -> crop px
    crop = native.warp(image_to_crop, side * max(size) / official.RES)
    r_bbox = np.round(square).clip(0, official.RES - 1).astype(np.int16)
    return crop, r_bbox, square


def _normalise_bgr8(bgr: np.ndarray, pn) -> np.ndarray:
    """A BGR uint8 (224, 224, 3) image with WildHands' colour gains -> (3, 224, 224) float32, RGB, ImageNet-normalised
    (the sharp fidelity's images): one 256-entry table per channel, looked up."""
    values = np.arange(256, dtype=np.float32)
    table = (np.minimum(values[None, :] * np.asarray(pn, np.float32)[:, None], 255.0) / 255.0
             - official.IMAGENET_MEAN[:, None]) / official.IMAGENET_STD[:, None]  # (3 RGB, 256)
    out = np.empty((3, *bgr.shape[:2]), np.float32)
    for c in range(3):  # uint8 indices are always in the table: "clip" takes them unbuffered, straight into `out`
        np.take(table[c], bgr[:, :, 2 - c], out=out[c], mode="clip")
    return out


class _Native:
    """A frame's encoded bytes, decoded once, at the JPEG reduction the most detailed output needs (`need`); an output
    that needs less detail (the letterbox) is sampled from an area-averaged copy at its own reduction (entropy
    decoding, the bulk of a JPEG decode, is paid once per frame)."""

    def __init__(self, data: bytes, where: str):
        self.data, self.where = data, where
        self.jpeg = probe(data, where, check_end=False).format == "jpeg"
        self.reduced: dict[int, np.ndarray] = {}
        self.finest: int | None = None

    def need(self, extents_px) -> None:
        """Decode for outputs covering these image-pixel extents (call before warp)."""
        r = min(decode_scale(e) for e in extents_px) if self.jpeg else 1
        self.finest, self.reduced = r, {r: _decoded(self.data, self.where, r)}

    def _pixels(self, r: int) -> np.ndarray:
        if r not in self.reduced:
            finest = self.reduced[self.finest]
            k = r // self.finest  # whole blocks of k x k: pixel j covers k j .. k j + k - 1, as a JPEG reduction
            h, w = finest.shape[0] // k, finest.shape[1] // k
            self.reduced[r] = cv2.resize(finest[: h * k, : w * k], (w, h), interpolation=cv2.INTER_AREA)
        return self.reduced[r]

    def warp(self, image_to_out: np.ndarray, extent_px: float) -> np.ndarray:
        """The 224 px output of an image-px -> output-px affine, sampled at the coarsest reduction that still covers
        it (`extent_px` image pixels across the output), BGR uint8."""
        if self.finest is None:
            self.need([extent_px])
        r = max(decode_scale(extent_px) if self.jpeg else 1, self.finest)
        # original = (reduced + 0.5) r - 0.5 (pixel centres on integers)
        from_reduced = np.array([[r, 0, 0.5 * r - 0.5], [0, r, 0.5 * r - 0.5], [0, 0, 1]])
        m = (image_to_out @ from_reduced)[:2]
        out = cv2.warpAffine(self._pixels(r), m, (official.RES, official.RES), flags=cv2.INTER_LINEAR)
        return out


def _decoded(data: bytes, where: str, reduce: int = 1) -> np.ndarray:
    """The image, BGR uint8, at 1/reduce of its size (read_img's is the full one)."""
    pixels = decode(data, reduce=reduce)
    if pixels is None:
        raise HanddataError(where, None, "image does not decode")
    return pixels


def _mirrored(crop):
    image, box, kpe_box = crop
    res = official.RES - 1
    mirrored = np.array([res - box[2], box[1], res - box[0], box[3]]).astype(box.dtype)
    kpe = np.array([res - kpe_box[2], kpe_box[1], res - kpe_box[0], kpe_box[3]])
    return image[:, ::-1].copy(), mirrored, kpe


def _mirrored_camera(k224: np.ndarray) -> np.ndarray:
    k = k224.copy()
    k[0, 2] = official.RES - 1 - k[0, 2]
    return k
