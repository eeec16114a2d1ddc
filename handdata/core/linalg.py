"""Small float64 products (and an arctan) whose bits do not depend on the CPU: what lands in rows, `meta` and
sample files.

numpy hands `@`, `np.dot`, `np.matmul`, `einsum(optimize=True)`, a 1-D `np.linalg.norm` and `np.linalg.inv/solve`
to BLAS or LAPACK, and OpenBLAS picks its kernel by the CPU (Haswell, SkylakeX, Zen): the same product differs
in its last bits from one machine to the next, so the same unit converted on two nodes would give different
bytes. Here every product is written out as elementwise multiplications and additions in a fixed order (index
0 first), which IEEE arithmetic rounds the same way everywhere. Use these wherever a converted value or a
written sample value comes out of a product; a product only used at run time (loaders, metrics) may use `@`.

numpy's own float64 arctan, tan, arccos, exp... differ in their last bits between CPUs with and without AVX-512
and between numpy 1.x and 2.x (SIMD kernels picked at run time; measured: numpy 1.26 and 2.4 on AVX-512 and with
it disabled, NPY_DISABLE_CPU_FEATURES, give three different arctan results); sin, cos and sqrt agree everywhere.
`arctan` here is Cephes' (a rational approximation, within 2.5e-16 relative) in the same plain arithmetic.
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


_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)
_TAN_3PI_8 = 2.41421356237309504880  # tan(3 pi / 8)
_MOREBITS = 6.123233995736765886130e-17  # pi / 2 - float64(pi / 2)


def arctan(x: np.ndarray) -> np.ndarray:
    """np.arctan in a fixed arithmetic (Cephes atan.c: reduce to |x| <= 0.66, then x + x z P(z) / Q(z), z = x^2)."""
    x = np.asarray(x, dtype=np.float64)
    sign, a = np.sign(x), np.abs(x)
    big, mid = a > _TAN_3PI_8, (a > 0.66) & (a <= _TAN_3PI_8)
    with np.errstate(divide="ignore", invalid="ignore"):
        reduced = np.where(big, -1.0 / a, np.where(mid, (a - 1.0) / (a + 1.0), a))
    offset = np.where(big, np.pi / 2, np.where(mid, np.pi / 4, 0.0))
    more = np.where(big, _MOREBITS, np.where(mid, 0.5 * _MOREBITS, 0.0))
    z = reduced * reduced
    p = _ATAN_P[0]
    for c in _ATAN_P[1:]:
        p = p * z + c
    q = z + _ATAN_Q[0]
    for c in _ATAN_Q[1:]:
        q = q * z + c
    out = offset + ((reduced * (z * p / q) + reduced) + more)  # Cephes' order of operations
    return np.where(np.isinf(a), np.pi / 2, out) * sign
