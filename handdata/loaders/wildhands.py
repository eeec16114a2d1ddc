"""WildHands-compatible samples: a frame row as WildHands' datasets return it, (inputs, targets, meta_info).

Following WildHands' per-sample pipeline (formats/arctic_and_wildhands.md §8.2, ap229997/hands src/datasets):
- `inputs["img"]`: the whole image letterboxed into a 224 px square (side max(w, h), centred); `inputs["r_img"]`,
  `inputs["l_img"]`: each hand's crop, a square of 1.5 x (1.75 for AssemblyHands) the max side of its box, at
  224 px (cut here from the original pixels rather than from the 224 px patch: the same region), or the whole
  patch for an absent hand; images float32 (3, 224, 224) normalised with ImageNet's mean and std.
- `targets["mano.j2d.norm.r"]`: 2D joints in [-1, 1] of the 224 px patch (2 u / 224 - 1); `mano.j3d.full.r`
  (21, 3) m camera frame; `mano.pose.r` (48), `mano.beta.r` (10); `joints_valid_r` (21); `right_valid`,
  `left_valid`, `is_valid`; `grasp.r` (8 = none) and `grasp_valid_r` from a label layer; `render.r` (1, 224, 224)
  the hand's mask in its crop (ground truth, else a layer's detected mask), `render_valid_r`.
- `meta_info["intrinsics"]`: 3x3 in 224 px patch pixels (the row's K, or WildHands' f = 1000 px at full
  resolution without one); `r_bbox` the crop box in patch pixels; `r_center_angle` (2), `r_corner_angle` (8) the
  KPE angles; the loss switches `is_j2d_loss`, `is_j3d_loss`, `is_pose_loss`, `is_beta_loss`, `is_cam_loss`,
  `is_grasp_loss`, `is_mask_loss` (1.0 where the target is real); `imgname`, `dataset`.
Unlike WildHands, 2D joints are not rounded to integer pixels.
"""

from __future__ import annotations

import numpy as np

from handdata import geometry
from handdata.dataset import Dataset
from handdata.loaders.crops import CROP_SCALE, DEFAULT_CROP_SCALE, NO_GRASP, SIZE, crop_image, crop_mask

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
SHORT = {"right": "r", "left": "l"}


def normalise(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) RGB -> float32 (3, H, W), ImageNet-normalised."""
    return ((image.astype(np.float32) / 255 - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)


def letterbox(size: tuple[int, int]) -> np.ndarray:
    """The square box (side max(w, h), centred) in which WildHands sees the whole image."""
    w, h = size
    side = max(w, h)
    return np.array([w / 2 - side / 2, h / 2 - side / 2, w / 2 + side / 2, h / 2 + side / 2])


def wildhands_frame(row: dict, dataset: Dataset) -> tuple[dict, dict, dict]:
    """(inputs, targets, meta_info) of one frame row (a Dataset row, image not decoded; layer columns optional)."""
    size = (row["image_width"], row["image_height"])
    data = dataset.image_bytes(row["image"])
    full = letterbox(size)
    patch = geometry.crop_transform(full, SIZE)
    image, _ = crop_image(data, full, SIZE, where=row["sample_id"])
    has_k = row.get("intrinsics") is not None
    k = np.asarray(row["intrinsics"], np.float64) if has_k else geometry.weak_perspective_intrinsics(size)
    k_patch = patch.intrinsics(k)
    inputs = {"img": normalise(image)}
    targets = {"is_valid": np.float32(row["right_valid"] or row["left_valid"])}
    meta = {"imgname": row["sample_id"], "dataset": row["dataset"],
            "intrinsics": np.array([[k_patch[0], 0, k_patch[2]], [0, k_patch[1], k_patch[3]], [0, 0, 1]], np.float32)}
    switches = {"is_j2d_loss": 0.0, "is_j3d_loss": 0.0, "is_pose_loss": 0.0, "is_beta_loss": 0.0, "is_cam_loss": 0.0,
                "is_grasp_loss": 0.0, "is_mask_loss": 0.0}
    scale = CROP_SCALE.get(row["dataset"], DEFAULT_CROP_SCALE)
    for side, s in SHORT.items():
        valid = bool(row[f"{side}_valid"])
        box = row.get(f"{side}_bbox")
        crop = geometry.crop_box(np.asarray(box, np.float64), scale) if valid and box is not None else full
        hand_image, _ = crop_image(data, crop, SIZE, where=row["sample_id"]) if crop is not full else (image, 1)
        inputs[f"{s}_img"] = normalise(hand_image)
        joints_valid = np.asarray(row[f"{side}_joints_valid"], bool) & valid
        j2d = patch.points(np.asarray(row[f"{side}_joints_2d"], np.float64))
        targets[f"mano.j2d.norm.{s}"] = np.where(joints_valid[:, None], 2 * j2d / SIZE - 1, 0).astype(np.float32)
        j3d, pose, beta = row.get(f"{side}_joints_3d"), row.get(f"{side}_mano_pose"), row.get(f"{side}_mano_shape")
        targets[f"mano.j3d.full.{s}"] = np.zeros((21, 3), np.float32) if j3d is None else np.nan_to_num(j3d)
        targets[f"mano.pose.{s}"] = np.zeros(48, np.float32) if pose is None else np.array(pose, np.float32)
        targets[f"mano.beta.{s}"] = np.zeros(10, np.float32) if beta is None else np.array(beta, np.float32)
        targets[f"joints_valid_{s}"] = joints_valid.astype(np.float32)
        targets[f"{side}_valid"] = np.float32(valid)
        grasp = row.get(f"{side}_grasp")
        targets[f"grasp.{s}"] = np.int64(NO_GRASP if grasp is None or not valid else grasp)
        targets[f"grasp_valid_{s}"] = np.float32(grasp is not None and valid)
        mask = row.get(f"{side}_mask") or row.get(f"{side}_det_mask")
        render = crop_mask(mask, crop, SIZE) if mask is not None and valid else np.zeros((SIZE, SIZE), np.uint8)
        targets[f"render.{s}"] = render[None].astype(np.float32)
        targets[f"render_valid_{s}"] = np.float32(mask is not None and valid)
        crop_patch = np.concatenate([patch.points(crop[None, :2])[0], patch.points(crop[None, 2:])[0]])
        meta[f"{s}_bbox"] = crop_patch.astype(np.float32)
        angles = geometry.kpe_angles(crop, k)
        meta[f"{s}_center_angle"], meta[f"{s}_corner_angle"] = angles[:2].astype(np.float32), angles[2:].astype(np.float32)
        switches["is_j2d_loss"] = max(switches["is_j2d_loss"], float(joints_valid.any()))
        switches["is_j3d_loss"] = max(switches["is_j3d_loss"], float(j3d is not None and valid))
        switches["is_pose_loss"] = switches["is_beta_loss"] = max(switches["is_pose_loss"], float(pose is not None and valid))
        switches["is_cam_loss"] = max(switches["is_cam_loss"], float(has_k and j3d is not None and valid))
        switches["is_grasp_loss"] = max(switches["is_grasp_loss"], float(grasp is not None and valid))
        switches["is_mask_loss"] = max(switches["is_mask_loss"], float(mask is not None and valid))
    meta.update({k_: np.float32(v) for k_, v in switches.items()})
    return inputs, targets, meta


class WildHandsFrames:
    """Map-style frames of one or more datasets as WildHands samples (wrap in a torch Dataset, or use
    FrameStream(items="frames") to stream them)."""

    def __init__(self, datasets, layers=()):
        sources = datasets if isinstance(datasets, (list, tuple)) else [datasets]
        self.datasets = []
        for d in sources:
            base = d if isinstance(d, Dataset) else Dataset(d, decode=False)
            have = [layer for layer in layers if layer in base.manifest.get("layers", {})]
            self.datasets.append(Dataset(base.path, layers=have, decode=False))
        self.offsets = np.cumsum([0] + [len(d) for d in self.datasets])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, i: int):
        d = int(np.searchsorted(self.offsets, i, side="right") - 1)
        dataset = self.datasets[d]
        return wildhands_frame(dataset[i - int(self.offsets[d])], dataset)
