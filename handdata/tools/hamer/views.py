"""Fisheye rows (HOT3D's fisheye624) as pinhole views: HaMeR's crop and its weak-perspective camera assume one.

Each hand of such a row gets its own view (handdata.loaders.perspective): a virtual pinhole camera at the source
camera's centre, turned to the mean ray through the hand's valid 2D joints (else its box corners), framing them
with VIEW_SCALE margin in VIEW_SIZE pixels, the image resampled through the fisheye model (the loaders' crop,
handdata.loaders.crops.perspective_image) and encoded once as JPEG q95. In the view:
- 3D joints are rotated into the virtual camera's frame, X_view = R^T X_source (R = camera_from_view, its columns
  the view's axes in the source camera frame), and so is the global orientation (R^T R_orient);
- 2D joints are K X_view projected (K the view's exact intrinsics), from the 3D where the joint is valid in 3D,
  else from the ray through the row's 2D;
- `extra_info` holds `virtual_K` (3, 3) and `virtual_R` (3, 3, R above), float32, and the view's `view_size`.
VIEW_SCALE 3.0 leaves HaMeR's own crop (2.0 x the joints' box, x1.3 at most by its scale augmentation) inside the
view; VIEW_SIZE 512 keeps that crop at or above HaMeR's 256 px input.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from handdata.core.linalg import matmul
from handdata.io.media import encode_jpeg
from handdata.loaders import perspective
from handdata.loaders.crops import perspective_image
from handdata.tools.hamer.hands import SideArrays

VIEW_SIZE = 512
VIEW_SCALE = 3.0
NO_VIEW = "no_view"  # no finite ray through the hand's joints or box: no camera can be turned to it


@dataclass
class HandView:
    hands: SideArrays  # one row: the hand in the view's pixels and frame
    jpeg: bytes
    extra_info: dict


def rotate_points(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(..., 3) points in the source frame -> R^T X (the view's frame): X R for row vectors (core.linalg: no BLAS)."""
    return matmul(points, rotation)


def rotate_orientation(axis_angle: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(3,) axis-angle of an orientation in the source frame -> the same orientation in the view's frame."""
    matrix = cv2.Rodrigues(np.asarray(axis_angle, np.float64).reshape(3, 1))[0]
    in_view = matmul(rotation.T, matrix)
    return cv2.Rodrigues(in_view)[0].reshape(3)


def hand_view(hands: SideArrays, i: int, camera_row: dict, image: bytes, where: str,
              size: int = VIEW_SIZE, scale: float = VIEW_SCALE) -> HandView | None:
    """Hand i of `hands` (a batch's side) seen by a virtual camera turned to it; None when none can be."""
    source = perspective.source_camera(camera_row, where)
    joints_2d, valid_2d = hands.joints_2d[i], hands.valid_2d[i]
    box = hands.bbox[i]
    points = joints_2d[valid_2d] if valid_2d.sum() >= 2 else box[[0, 1, 0, 3, 2, 1, 2, 3]].reshape(4, 2)
    rays = source.unproject(points)
    if not np.isfinite(rays).all(1).any():
        return None
    camera = perspective.look_at(rays, size, scale)
    view = perspective_image(image, camera, source, True, where,
                             (int(camera_row["image_width"]), int(camera_row["image_height"])))
    valid_3d = hands.valid_3d[i]
    through = np.where(valid_3d[:, None], hands.joints_3d[i], source.unproject(joints_2d))
    uv = camera.project(through)
    in_view_2d = valid_2d & np.isfinite(uv).all(1)
    box_corners = camera.project(source.unproject(box[[0, 1, 0, 3, 2, 1, 2, 3]].reshape(4, 2)))
    view_box = (np.concatenate([np.nanmin(box_corners, 0), np.nanmax(box_corners, 0)])
                if np.isfinite(box_corners).all() else np.full(4, np.nan))
    pose = hands.pose[i].copy()
    if hands.has_pose[i]:
        pose[:3] = rotate_orientation(pose[:3], camera.rotation)
    one = hands.take(np.array([i]))
    one.joints_2d, one.valid_2d = np.where(in_view_2d[:, None], uv, np.nan)[None], in_view_2d[None]
    one.joints_3d = rotate_points(hands.joints_3d[i], camera.rotation)[None]
    one.bbox, one.pose = view_box[None], pose[None]
    k = camera.intrinsics()
    extra = {"virtual_K": np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]], np.float32),
             "virtual_R": camera.rotation.astype(np.float32), "view_size": int(size)}
    return HandView(one, encode_jpeg(cv2.cvtColor(view.image, cv2.COLOR_RGB2BGR)), extra)
