"""core/geometry.py's axis-angle conversions against OpenCV's Rodrigues (an independent implementation), at the
angles where a conversion breaks: 0, tiny, pi (the quaternion's w = 0) and just below it, and many random ones."""

from __future__ import annotations

import cv2
import numpy as np

from handdata.core import geometry


def _cases() -> np.ndarray:
    rng = np.random.default_rng(11)
    axes = rng.normal(size=(400, 3))
    axes /= np.sqrt((axes * axes).sum(1))[:, None]
    angles = np.concatenate([rng.uniform(0, np.pi, 394), [0.0, 1e-9, 1e-4, np.pi - 1e-7, np.pi - 1e-12, np.pi]])
    return axes * angles[:, None]


def test_axis_angle_to_matrix_is_opencvs_rodrigues():
    aa = _cases()
    expected = np.stack([cv2.Rodrigues(v)[0] for v in aa])
    np.testing.assert_allclose(geometry.axis_angle_to_matrix(aa), expected, rtol=0, atol=1e-12)
    assert (geometry.axis_angle_to_matrix(np.array([[1e-7, 0, 0]]), identity_below=1e-6) == np.eye(3)).all()


def test_matrix_to_axis_angle_gives_the_rotation_back():
    aa = _cases()
    matrices = np.stack([cv2.Rodrigues(v)[0] for v in aa])
    got = geometry.matrix_to_axis_angle(matrices)
    angle = np.sqrt((got * got).sum(1))
    assert (angle <= np.pi + 1e-12).all()
    # the same rotation (at pi, v and -v are the same one: compare matrices), and the same vector below pi
    np.testing.assert_allclose(np.stack([cv2.Rodrigues(v)[0] for v in got]), matrices, rtol=0, atol=1e-9)
    below = np.sqrt((aa * aa).sum(1)) < np.pi - 1e-6
    np.testing.assert_allclose(got[below], aa[below], rtol=0, atol=1e-9)
    half_turn = geometry.matrix_to_axis_angle(np.diag([1.0, -1.0, -1.0]))  # w = 0 exactly: pi about x
    np.testing.assert_allclose(np.abs(half_turn), [np.pi, 0, 0], atol=1e-15)
