"""Small float64 products whose bits do not depend on the CPU: what lands in rows, `meta` and sample files.

numpy hands `@`, `np.dot`, `np.matmul`, `einsum(optimize=True)`, a 1-D `np.linalg.norm` and `np.linalg.inv/solve`
to BLAS or LAPACK, and OpenBLAS picks its kernel by the CPU (Haswell, SkylakeX, Zen): the same product differs
in its last bits from one machine to the next, so the same unit converted on two nodes would give different
bytes. Here every product is written out as elementwise multiplications and additions in a fixed order (index
0 first), which IEEE arithmetic rounds the same way everywhere. Use these wherever a converted value or a
written sample value comes out of a product; a product only used at run time (loaders, metrics) may use `@`.
"""

from __future__ import annotations

import numpy as np


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`a @ b` (the same broadcasting over leading axes; a 1-D operand is a vector), summed over k in order."""
    a, b = np.asarray(a), np.asarray(b)
    vector_a, vector_b = a.ndim == 1, b.ndim == 1
    if vector_a:
        a = a[None, :]
    if vector_b:
        b = b[:, None]
    if a.shape[-1] != b.shape[-2]:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape} do not match")
    out = a[..., :, 0, None] * b[..., None, 0, :]
    for k in range(1, a.shape[-1]):
        out = out + a[..., :, k, None] * b[..., None, k, :]
    if vector_b:
        out = out[..., 0]
    if vector_a:
        out = out[..., 0, :] if not vector_b else out[..., 0]
    return out


def transform(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (..., N, 3) through rigid transforms (..., 3 or 4, 4) or rotations (..., 3, 3): R x (+ t)."""
    matrix, points = np.asarray(matrix), np.asarray(points)
    out = matmul(points, np.swapaxes(matrix[..., :3, :3], -1, -2))
    return out + matrix[..., None, :3, 3] if matrix.shape[-1] == 4 else out


def rigid_inverse(matrix: np.ndarray) -> np.ndarray:
    """The inverse of rigid transforms (..., 4, 4) [R t; 0 1]: [R^T, -R^T t] (exact up to R's orthonormality, as
    np.linalg.inv of a rigid transform is, without LAPACK)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    rotation_t = np.swapaxes(matrix[..., :3, :3], -1, -2)
    out = np.zeros(matrix.shape)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -matmul(rotation_t, matrix[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def norm(vectors: np.ndarray) -> np.ndarray:
    """The Euclidean length over the last axis (a 1-D np.linalg.norm is a BLAS dot)."""
    vectors = np.asarray(vectors)
    total = vectors[..., 0] * vectors[..., 0]
    for k in range(1, vectors.shape[-1]):
        total = total + vectors[..., k] * vectors[..., k]
    return np.sqrt(total)
