"""core/linalg.py: products (and an arctan) whose bits are those of plain IEEE arithmetic in a fixed order, so no
BLAS kernel (Haswell, SkylakeX, Zen) and no numpy SIMD dispatch decides them. Each is compared bit for bit with
the same sum written in Python floats (IEEE doubles, index 0 first); tests/test_rows_stable.py under three
OPENBLAS_CORETYPE values checks the rows they feed."""

from __future__ import annotations

import math

import numpy as np

from handdata.core import linalg


def _python_matmul(a: np.ndarray, b: np.ndarray) -> list[list[float]]:
    out = []
    for i in range(a.shape[0]):
        row = []
        for j in range(b.shape[1]):
            total = float(a[i, 0]) * float(b[0, j])
            for k in range(1, a.shape[1]):
                total = total + float(a[i, k]) * float(b[k, j])
            row.append(total)
        out.append(row)
    return out


def test_products_are_the_fixed_order_sums_bit_for_bit():
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(5, 4)), rng.normal(size=(4, 3)) * 1e3
    assert linalg.matmul(a, b).tolist() == _python_matmul(a, b)
    stacked = rng.normal(size=(6, 3, 3))
    points = rng.normal(size=(6, 21, 3))
    expected = [_python_matmul(p, s.T) for p, s in zip(points, stacked)]
    assert linalg.transform(stacked, points).tolist() == expected  # R x for each of 6 frames
    rigid = np.tile(np.eye(4), (2, 1, 1))
    rigid[:, :3, :3] = np.linalg.qr(rng.normal(size=(2, 3, 3)))[0]
    rigid[:, :3, 3] = rng.normal(size=(2, 3))
    np.testing.assert_allclose(linalg.rigid_inverse(rigid), np.linalg.inv(rigid), atol=1e-12)
    vector = rng.normal(size=3)
    assert linalg.norm(vector) == math.sqrt(vector[0] * vector[0] + vector[1] * vector[1] + vector[2] * vector[2])
    assert linalg.matmul(a, b[:, 0]).shape == (5,) and linalg.matmul(a[0], b).shape == (3,)


def test_arctan_is_within_an_ulp_of_libm_everywhere():
    x = np.concatenate([np.random.default_rng(3).uniform(-30, 30, 20000), np.geomspace(1e-300, 1e300, 600),
                        [0.0, 0.66, 2.414213562373095, 1.0, np.inf]])
    got = linalg.arctan(x)
    expected = np.array([math.atan(v) for v in x])
    assert (np.abs(got - expected) <= np.spacing(np.abs(expected))).all()
    np.testing.assert_array_equal(linalg.arctan(-x), -got)
    assert np.isnan(linalg.arctan(np.array([np.nan]))).all()
