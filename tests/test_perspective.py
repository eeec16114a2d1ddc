"""Perspective crops: a synthetic fisheye image of known 3D points lands them where the crop camera's K says; KPE
is the angles of the crop's rays; pinhole crops looking down the axis agree with WildHands' box KPE; HOT3D's
fisheye rows are cut so by the loaders, with their drawn skeleton under the crop's joints."""

from __future__ import annotations

import numpy as np
import pytest

from handdata.core import fisheye, geometry
from handdata.loaders import perspective

PARAMS = [241.5, 318.4, 237.4, -0.028, 0.105, -0.076, 0.016, -0.0004, -0.0001, 3e-4, -1.8e-3, 1.4e-3, -1.6e-4,
          1.8e-3, -6e-5]  # a SLAM-like Fisheye624 (15 parameters), 640 x 480
SIZE = (640, 480)


def _render(points: np.ndarray, sigma_rad: float = 0.004) -> np.ndarray:
    """A fisheye image of bright dots at `points` (camera frame): each pixel's brightness is a Gaussian of the
    angle between its ray and each point's direction (rays by the Newton unprojection, tested elsewhere)."""
    grid = np.stack(np.meshgrid(np.arange(SIZE[0], dtype=float), np.arange(SIZE[1], dtype=float)), -1)
    rays = fisheye.unproject(grid, PARAMS)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    image = np.zeros(SIZE[::-1])
    for p in points:
        d = p / np.linalg.norm(p)
        angle = np.arccos(np.clip(np.nan_to_num(rays @ d), -1, 1))
        image += np.exp(-0.5 * (angle / sigma_rad) ** 2)
    return (np.clip(image, 0, 1) * 255).astype(np.uint8)


def _centroid(image: np.ndarray, near: np.ndarray, radius: int = 6) -> np.ndarray:
    x0, y0 = (int(round(v)) for v in near)
    patch = image[y0 - radius : y0 + radius + 1, x0 - radius : x0 + radius + 1].astype(float)
    ys, xs = np.mgrid[y0 - radius : y0 + radius + 1, x0 - radius : x0 + radius + 1]
    return np.array([(patch * xs).sum() / patch.sum(), (patch * ys).sum() / patch.sum()])


def test_a_perspective_crop_of_a_fisheye_image_lands_points_where_its_k_says():
    rng = np.random.default_rng(3)
    centre = np.array([0.35, 0.1, 0.3])  # far off the fisheye's axis (~50 degrees), where distortion is strong
    points = centre + rng.uniform(-0.06, 0.06, (9, 3))
    source = perspective.SourceCamera("fisheye624", lambda p: fisheye.project(p, PARAMS),
                                      lambda uv: fisheye.unproject(uv, PARAMS))
    camera = perspective.look_at(points, 224)
    crop = perspective.warp(_render(points), camera, source)
    k = camera.intrinsics()
    local = points @ camera.rotation  # the crop camera's frame, by its axes
    want = np.stack([k[0] * local[:, 0] / local[:, 2] + k[2], k[1] * local[:, 1] / local[:, 2] + k[3]], 1)
    found = np.array([_centroid(crop, w) for w in want])
    assert np.abs(found - want).max() < 0.3, np.abs(found - want).max()  # sub-pixel
    assert np.allclose(camera.rotation.T @ camera.rotation, np.eye(3), atol=1e-12)  # a rotation, no mirror
    assert np.linalg.det(camera.rotation) == pytest.approx(1.0)


def test_kpe_is_the_angles_of_the_crops_rays():
    camera = perspective.look_at(np.array([[0.3, -0.2, 0.5], [0.35, -0.1, 0.45]]), 224)
    c, f = (224 - 1) / 2, camera.focal
    angles = camera.kpe_angles().reshape(5, 2)
    for k, (u, v) in enumerate([(c, c), (-0.5, -0.5), (-0.5, 223.5), (223.5, -0.5), (223.5, 223.5)]):
        ray = camera.rotation @ np.array([(u - c) / f, (v - c) / f, 1.0])  # the crop pixel's ray, source frame
        assert angles[k] == pytest.approx([np.arctan2(ray[0], ray[2]), np.arctan2(ray[1], ray[2])], abs=1e-12)
    # the centre ray is the look direction: the mean of the hand's rays
    look = np.array([[0.3, -0.2, 0.5], [0.35, -0.1, 0.45]])
    look = (look / np.linalg.norm(look, axis=1, keepdims=True)).sum(0)
    assert angles[0] == pytest.approx([np.arctan(look[0] / look[2]), np.arctan(look[1] / look[2])], abs=1e-12)


def test_a_pinhole_crop_looking_down_the_axis_has_wildhands_box_kpe():
    k = np.array([600.0, 600.0, 320.0, 240.0])
    row = {"camera_model": "pinhole", "intrinsics": k}
    source = perspective.source_camera(row)
    hand = np.array([[-0.02, -0.03, 0.5], [0.02, 0.03, 0.5], [0.02, -0.03, 0.5], [-0.02, 0.03, 0.5]])
    camera = perspective.look_at(hand, 224)
    assert np.allclose(camera.rotation, np.eye(3), atol=1e-12)
    # the crop is then an axis-aligned crop: crop px u <-> image px (u - c) / f_crop * fx + cx
    c = camera.centre
    to_image = lambda u, axis: (u - c) / camera.focal * k[axis] + k[2 + axis]  # noqa: E731
    box = np.array([to_image(-0.5, 0), to_image(-0.5, 1), to_image(223.5, 0), to_image(223.5, 1)])
    assert camera.kpe_angles() == pytest.approx(geometry.kpe_angles(box, k), abs=1e-12)
    assert source.project(hand)[0] == pytest.approx([320 - 600 * 0.04, 240 - 600 * 0.06])


def test_hot3d_rows_are_cut_with_a_perspective_camera(tmp_path):
    from handdata.converters import convert
    from handdata.loaders.crops import HandCrops
    from handdata.samples.hot3d import write_hot3d_sample

    sample = write_hot3d_sample(tmp_path / "clips", frames=3)
    convert("hot3d", sample.root, tmp_path / "ds", workers=1)
    crops = HandCrops(tmp_path / "ds")
    assert len(crops) > 10
    bright = []
    for i in range(len(crops)):
        s = crops[i]
        assert s["image"].shape == (224, 224, 3) and s["has_intrinsics"]
        rotation = s["crop_rotation"].astype(np.float64)
        assert np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-5)
        k = s["intrinsics"]
        local = s["joints_3d"].astype(np.float64) @ rotation  # the joints in the crop camera, by its K
        local[~s["joints_valid"], 2] = 1.0  # (thumb1: none)
        v = s["joints_valid"]
        uv = np.stack([k[0] * local[:, 0] / local[:, 2] + k[2], k[1] * local[:, 1] / local[:, 2] + k[3]], 1)
        assert np.abs(uv[v] - s["joints_2d"][v]).max() < 1e-2
        inside = v & (uv >= 2).all(1) & (uv < 222).all(1)
        pixels = np.round(uv[inside]).astype(int)
        bright.append(s["image"][pixels[:, 1], pixels[:, 0]].max(1).mean())  # the sample draws its landmarks' bones
    assert np.mean(bright) > 150  # background 70: the skeleton lies under the crop's joints
