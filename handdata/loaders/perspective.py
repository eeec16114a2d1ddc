"""Perspective hand crops for any camera model: a virtual pinhole camera at the real camera's centre, rotated to look
at the hand, and the crop resampled from the source image through the real camera model in one `cv2.remap`.

The construction is UmeTrack's (facebookresearch/UmeTrack lib/common/crop.py:31-82 gen_crop_parameters_from_points,
formats/hot3d_hint.md §1.4.3), on rays so that 2D-only rows work too: the crop camera's +z is the mean direction of
the rays through the hand's valid 2D joints (or its box corners), its +x is perpendicular to +z and to the source
camera's +y (so the crop keeps the source's roll), +y = z x x; principal point (size - 1) / 2 (pixel centres on
integers, as everywhere in handdata), and focal length so that the rays' largest tangent off the axis times `scale`
(1.5: the box loaders' margin) fills half the crop. No mirroring (HOT3D's crop cameras mirror nothing either).
Points in the source camera frame map to the crop by K (R^T X); the crop's intrinsics are exact, whatever the
source's model. KPE: the angles atan(x / z), atan(y / z) in the source camera frame of the rays through the crop's
centre and its four corners (pixel edges), what the box loaders' KPE measures for a pinhole crop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from handdata.core import fisheye, geometry
from handdata.io.errors import HanddataError


@dataclass(frozen=True)
class SourceCamera:
    """How the stored image's pixels relate to camera-frame points: project (..., 3) -> (..., 2) and unproject
    (..., 2) -> (..., 3) rays (NaN where undefined)."""

    model: str
    project: Callable[[np.ndarray], np.ndarray]
    unproject: Callable[[np.ndarray], np.ndarray]


def source_camera(row: dict, where: str = "row") -> SourceCamera:
    """The camera of a row: `camera_model` fisheye624 with `camera_params`, or pinhole with `intrinsics`."""
    model = row.get("camera_model") or "pinhole"
    if model == "fisheye624":
        params = row.get("camera_params")
        if params is None:
            raise HanddataError(where, None, "camera_model fisheye624 without camera_params")
        params = np.asarray(params, np.float64)
        return SourceCamera(model, lambda p: fisheye.project(p, params), lambda uv: fisheye.unproject(uv, params))
    if model != "pinhole":
        raise HanddataError(where, None, f"camera_model {model!r}: perspective crops know pinhole and fisheye624")
    k = row.get("intrinsics")
    if k is None:
        raise HanddataError(where, None, "a perspective crop needs the camera: this row has no intrinsics")
    intrinsics = np.asarray(k, np.float64)
    fx, fy, cx, cy = intrinsics

    def project(points: np.ndarray) -> np.ndarray:
        return geometry.project_in_front(points, intrinsics)[0]

    def unproject(uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, np.float64)
        return np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy, np.ones(uv.shape[:-1])], -1)

    return SourceCamera("pinhole", project, unproject)


@dataclass(frozen=True)
class CropCamera:
    """A virtual pinhole camera at the source camera's centre: `rotation` is camera_from_crop (its columns are the
    crop's x, y, z axes in the source camera frame)."""

    rotation: np.ndarray
    focal: float
    size: int

    @property
    def centre(self) -> float:
        return (self.size - 1) / 2

    def intrinsics(self) -> np.ndarray:
        """fx, fy, cx, cy in crop pixels."""
        return np.array([self.focal, self.focal, self.centre, self.centre])

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Crop pixels (..., 2) -> rays (..., 3) in the source camera frame."""
        pixels = np.asarray(pixels, np.float64)
        local = np.stack([(pixels[..., 0] - self.centre) / self.focal, (pixels[..., 1] - self.centre) / self.focal,
                          np.ones(pixels.shape[:-1])], -1)
        return local @ self.rotation.T

    def project(self, points: np.ndarray) -> np.ndarray:
        """Source-camera-frame points (..., 3) -> crop pixels (..., 2); NaN behind the crop camera."""
        local = np.asarray(points, np.float64) @ self.rotation
        with np.errstate(invalid="ignore", divide="ignore"):
            uv = local[..., :2] / local[..., 2:] * self.focal + self.centre
        return np.where((local[..., 2] > 0)[..., None], uv, np.nan)

    def kpe_angles(self) -> np.ndarray:
        """(10,) radians: atan(x / z), atan(y / z) of the rays through the centre, then corners (x0, y0), (x0, y1),
        (x1, y0), (x1, y1) of the crop (its pixel edges), in the source camera frame."""
        lo, hi, c = -0.5, self.size - 0.5, self.centre
        rays = self.rays(np.array([[c, c], [lo, lo], [lo, hi], [hi, lo], [hi, hi]]))
        return np.stack([np.arctan(rays[:, 0] / rays[:, 2]), np.arctan(rays[:, 1] / rays[:, 2])], -1).reshape(10)


def look_at(rays: np.ndarray, size: int, scale: float = 1.5) -> CropCamera:
    """The crop camera looking at the mean direction of `rays` (n, 3), framing them with `scale` margin."""
    rays = np.asarray(rays, np.float64)
    rays = rays[np.isfinite(rays).all(1)]
    if not len(rays):
        raise ValueError("no finite ray to look at")
    unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    z = unit.sum(0)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-9:  # looking straight along the source's y axis: any perpendicular will do
        x = np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(z, x), z], 1)
    local = unit @ rotation
    spread = np.abs(local[:, :2] / local[:, 2:]).max()
    centre = (size - 1) / 2
    focal = centre / (scale * max(spread, 1e-3))
    return CropCamera(rotation, float(focal), size)


def remap_maps(crop: CropCamera, source: SourceCamera, reduce: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap's maps: for each crop pixel, the source pixel its ray lands on (in an image decoded at 1/reduce:
    original pixel p is at (p + 0.5) / reduce - 0.5 there); -1 where the ray does not reach the image."""
    grid = np.stack(np.meshgrid(np.arange(crop.size, dtype=np.float64), np.arange(crop.size, dtype=np.float64)), -1)
    uv = source.project(crop.rays(grid))
    uv = (uv + 0.5) / reduce - 0.5
    uv = np.where(np.isfinite(uv), uv, -1.0)
    return uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)


def warp(pixels: np.ndarray, crop: CropCamera, source: SourceCamera, reduce: int = 1,
         interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """The crop of `pixels` (the stored image decoded at 1/reduce) seen by `crop`."""
    map_x, map_y = remap_maps(crop, source, reduce)
    return cv2.remap(pixels, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT)
