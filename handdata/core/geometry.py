"""Camera geometry: pinhole projection, intrinsics under resizing and cropping, boxes from joints.

Conventions (formats/joints.md): OpenCV camera axes (x right, y down, z forward); 3D in metres;
`u = fx * X / Z + cx`, pixel centres on integers (as `K @ X` gives); intrinsics as (fx, fy, cx, cy) in pixels
of the image they belong to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def intrinsics_from_matrix(K: np.ndarray) -> np.ndarray:
    """(..., 3, 3) camera matrices -> (..., 4) fx, fy, cx, cy. Skew must be zero (all sources here)."""
    K = np.asarray(K, dtype=np.float64)
    return np.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]], axis=-1)


def project_in_front(points: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (..., N, 2), in_front (..., N)): the projection of the points in front of the camera (z > 0); the
    others (and NaN points) come out NaN and False: they have no image position."""
    points = np.asarray(points, dtype=np.float64)
    in_front = points[..., 2] > 0
    uv = project(np.where(in_front[..., None], points, 1.0), intrinsics)
    return np.where(in_front[..., None], uv, np.nan), in_front


def project(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points (..., N, 3) with intrinsics (..., 4) -> pixels (..., N, 2)."""
    points = np.asarray(points, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)[..., None, :]
    z = points[..., 2]
    return np.stack([k[..., 0] * points[..., 0] / z + k[..., 2], k[..., 1] * points[..., 1] / z + k[..., 3]], -1)


@dataclass(frozen=True)
class ImageTransform:
    """An axis-aligned crop then resize: stored = (source - origin) * scale, per axis, in pixels.

    A plain resize by s is origin (0, 0), scale (s, s); ARCTIC's allocentric crop is origin at the crop's
    top-left corner in full-resolution pixels and scale = 1000 / crop side. Each field is a scalar or an array
    over rows (N,), one transform per row.
    """

    origin_x: float = 0.0
    origin_y: float = 0.0
    scale_x: float = 1.0
    scale_y: float = 1.0

    def points(self, uv: np.ndarray) -> np.ndarray:
        """Map pixel coordinates (N, J, 2) (or (J, 2) for scalar fields) into the stored image."""
        uv = np.asarray(uv, dtype=np.float64)
        ox, oy, sx, sy = (np.asarray(v, dtype=np.float64)[..., None] for v in
                          (self.origin_x, self.origin_y, self.scale_x, self.scale_y))
        return np.stack([(uv[..., 0] - ox) * sx, (uv[..., 1] - oy) * sy], -1)

    def intrinsics(self, k: np.ndarray) -> np.ndarray:
        """Map (..., 4) fx, fy, cx, cy of the source image to the stored image (the projection commutes)."""
        k = np.asarray(k, dtype=np.float64)
        # float64 throughout: numpy 1.x computes a 0-d float64 times a float32 array in float32, numpy 2 in float64
        ox, oy, sx, sy = (np.asarray(v, dtype=np.float64) for v in (self.origin_x, self.origin_y, self.scale_x,
                                                                     self.scale_y))
        return np.stack([k[..., 0] * sx, k[..., 1] * sy, (k[..., 2] - ox) * sx, (k[..., 3] - oy) * sy], -1)


def resize(scale: float) -> ImageTransform:
    return ImageTransform(0.0, 0.0, scale, scale)


def bbox_from_points(uv: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tight x0, y0, x1, y1 boxes around the valid points of each row.

    uv (N, J, 2) pixels, valid (N, J) bool -> boxes (N, 4) float32 (NaN where none) and has_box (N,) bool.
    Points are not clipped to the image: a hand partly outside the frame keeps its true extent.
    """
    uv = np.asarray(uv, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(uv).all(-1)
    has_box = valid.any(-1)
    masked = np.where(valid[..., None], uv, np.nan)
    boxes = np.full((len(uv), 4), np.nan)
    if has_box.any():
        boxes[has_box, :2] = np.nanmin(masked[has_box], axis=1)
        boxes[has_box, 2:] = np.nanmax(masked[has_box], axis=1)
    return boxes.astype(np.float32), has_box


def crop_box(bbox: np.ndarray, scale: float = 1.5) -> np.ndarray:
    """The square crop around a hand box, as WildHands takes it (common/data_utils.py crop_and_pad): side
    scale x max(w, h) of the box, centred on the box's centre. bbox (..., 4) x0, y0, x1, y1 px -> (..., 4)."""
    bbox = np.asarray(bbox, dtype=np.float64)
    centre = (bbox[..., :2] + bbox[..., 2:]) / 2
    half = scale * np.maximum(bbox[..., 2] - bbox[..., 0], bbox[..., 3] - bbox[..., 1]) / 2
    return np.concatenate([centre - half[..., None], centre + half[..., None]], axis=-1)


def crop_transform(box: np.ndarray, size: int = 224) -> ImageTransform:
    """The transform from image pixels into a size x size crop of the square `box` (x0, y0, x1, y1):
    u' = (u - x0) * size / (x1 - x0). Joints go through `.points`, intrinsics through `.intrinsics`."""
    box = np.asarray(box, dtype=np.float64)
    scale = size / (box[..., 2] - box[..., 0])
    return ImageTransform(box[..., 0], box[..., 1], scale, scale)


def invert(transform: ImageTransform) -> ImageTransform:
    """The inverse of an axis-aligned transform: stored = (source - origin) * scale  ->  source."""
    sx, sy = np.asarray(transform.scale_x, float), np.asarray(transform.scale_y, float)
    ox, oy = np.asarray(transform.origin_x, float), np.asarray(transform.origin_y, float)
    return ImageTransform(-ox * sx, -oy * sy, 1.0 / sx, 1.0 / sy)


def kpe_angles(box: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """WildHands' KPE angles of a crop box (hands_light_dataset.py `pos_enc`): atan((x - cx) / fx) and
    atan((y - cy) / fy) of the box centre, then of its corners (x0, y0), (x0, y1), (x1, y0), (x1, y1).
    box (..., 4) and intrinsics (..., 4) in the pixels of one image -> (..., 10) radians. Resizing or cropping
    the image and its intrinsics together leaves them unchanged."""
    box = np.asarray(box, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)
    x0, y0, x1, y1 = (box[..., i] for i in range(4))
    xs = np.stack([(x0 + x1) / 2, x0, x0, x1, x1], -1)
    ys = np.stack([(y0 + y1) / 2, y0, y1, y0, y1], -1)
    ax = np.arctan((xs - k[..., None, 2]) / k[..., None, 0])
    ay = np.arctan((ys - k[..., None, 3]) / k[..., None, 1])
    return np.stack([ax, ay], -1).reshape(*box.shape[:-1], 10)


def kpe_encoding(angles: np.ndarray, n_freq: int = 4) -> np.ndarray:
    """The sinusoidal encoding WildHands' model applies (model.py compute_center_pos_enc / compute_corner_pos_enc):
    for the centre's 2 angles, then the corners' 8, sin and cos of 2^l * angle for l < n_freq, laid out as
    (l, angle, sin|cos). (..., 10) -> (..., 5 * 4 * n_freq): 80 values for n_freq = 4."""
    angles = np.asarray(angles, dtype=np.float64)
    freq = 2.0 ** np.arange(n_freq)

    def encode(part: np.ndarray) -> np.ndarray:
        product = freq[:, None] * part[..., None, :]  # (..., L, C)
        return np.stack([np.sin(product), np.cos(product)], -1).reshape(*part.shape[:-1], -1)

    return np.concatenate([encode(angles[..., :2]), encode(angles[..., 2:])], -1)


def kpe_dense(box: np.ndarray, intrinsics: np.ndarray, size: int = 224) -> tuple[np.ndarray, np.ndarray]:
    """WildHands' dense KPE (hands_light_dataset.py:281-299, `pos_enc="dense"`): the two angles
    atan((x - cx) / fx), atan((y - cy) / fy) of every integer pixel x0..x1, y0..y1 of an integer box, x first
    (angles[:, i, j] is pixel (x0 + i, y0 + j)), zero-padded to (2, size, size), and the (size, size) mask of the
    filled part. box: x0, y0, x1, y1 and intrinsics (fx, fy, cx, cy) in the pixels of one image (WildHands': the
    224 px letterbox)."""
    x0, y0, x1, y1 = (int(v) for v in box)
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1), indexing="ij")
    angles = np.stack([np.arctan2(xs - cx, fx), np.arctan2(ys - cy, fy)])[:, :size, :size]
    out = np.zeros((2, size, size), np.float32)
    out[:, : angles.shape[1], : angles.shape[2]] = angles
    mask = np.zeros((size, size), np.float32)
    mask[: angles.shape[1], : angles.shape[2]] = 1
    return out, mask


def kpe_normalized(box: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """The fallback without intrinsics (WildHands' `sinusoidal_cc`): the same 10 points as kpe_angles, as
    coordinates in [-1, 1] of the image letterboxed into a square of side max(w, h), centred:
    2 (x - w/2) / max(w, h)."""
    box = np.asarray(box, dtype=np.float64)
    w, h = image_size
    side = max(w, h)
    x0, y0, x1, y1 = (box[..., i] for i in range(4))
    xs = np.stack([(x0 + x1) / 2, x0, x0, x1, x1], -1)
    ys = np.stack([(y0 + y1) / 2, y0, y1, y0, y1], -1)
    return np.stack([2 * (xs - w / 2) / side, 2 * (ys - h / 2) / side], -1).reshape(*box.shape[:-1], 10)


def weak_perspective_intrinsics(image_size: tuple[int, int], focal: float = 1000.0) -> np.ndarray:
    """What WildHands assumes for images without intrinsics (get_wp_intrix: f = 1000 px at full resolution,
    the principal point at the centre): (fx, fy, cx, cy)."""
    w, h = image_size
    return np.array([focal, focal, w / 2, h / 2])
