"""Fisheye624 (Project Aria's FisheyeRadTanThinPrism<6, true, true, true>): projection and Newton unprojection,
vectorised over points.

Conventions (projectaria_tools core/calibration/camera_projections/FisheyeRadTanThinPrism.h; formats/hot3d_hint.md
§1.4.2, which checks hand_tracking_toolkit's OVR624 against it): camera frame in metres, OpenCV axes (+X right,
+Y down, +Z forward); pixel (0, 0) is the centre of the top-left pixel. Parameters, in the order the calibration
files give them:
  16: fx, fy, cx, cy, k0..k5, p0, p1, s0..s3   (HOT3D's Quest 3 `camera_models.json`, cameras.json "FISHEYE624")
  15: f, cx, cy, k0..k5, p0, p1, s0..s3        (Aria's online_calibration.jsonl "FisheyeRadTanThinPrism")
Projection of (x, y, z), z > 0: a = (x/z, y/z), r = |a|, theta = atan(r);
  radial     theta_d = theta (1 + k0 theta^2 + k1 theta^4 + ... + k5 theta^12);  u_r = a theta_d / r
  tangential t = [(2 u^2 + rd^2) p0 + 2 u v p1, (2 v^2 + rd^2) p1 + 2 u v p0]      (rd^2 = |u_r|^2)
  thin prism s = [s0 rd^2 + s1 rd^4, s2 rd^2 + s3 rd^4]
  pixel      (fx (u_r + t + s)_x + cx, fy (u_r + t + s)_y + cy)
Unprojection inverts the distortion by Newton's method on the 2D map u_r -> u_r + t + s (its Jacobian written out),
then theta from theta_d by Newton on the radial polynomial, and returns the ray (tan(theta) u_r / |u_r|, 1).
Points at z <= 0 do not project (NaN): Aria's model is defined for the forward hemisphere.
"""

from __future__ import annotations

import numpy as np

from handdata.core import linalg

NEWTON_STEPS = 20


def split_params(params) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(f (2,), c (2,), k (6,), p (2,), s (4,)) of a 15- or 16-parameter Fisheye624 vector."""
    params = np.asarray(params, dtype=np.float64).reshape(-1)
    if params.size == 15:
        f, rest = np.array([params[0], params[0]]), params[1:]
    elif params.size == 16:
        f, rest = params[:2], params[2:]
    else:
        raise ValueError(f"Fisheye624 takes 15 or 16 parameters, got {params.size}")
    return f, rest[:2], rest[2:8], rest[8:10], rest[10:14]


def _distort(ur: np.ndarray, p: np.ndarray, s: np.ndarray) -> np.ndarray:
    u, v = ur[..., 0], ur[..., 1]
    rd2 = u * u + v * v
    du = (2 * u * u + rd2) * p[0] + 2 * u * v * p[1] + s[0] * rd2 + s[1] * rd2 * rd2
    dv = (2 * v * v + rd2) * p[1] + 2 * u * v * p[0] + s[2] * rd2 + s[3] * rd2 * rd2
    return np.stack([u + du, v + dv], -1)


def _distort_jacobian(ur: np.ndarray, p: np.ndarray, s: np.ndarray) -> np.ndarray:
    """d(_distort)/d(u, v), (..., 2, 2)."""
    u, v = ur[..., 0], ur[..., 1]
    rd2 = u * u + v * v
    # d rd2 / du = 2u, d rd2 / dv = 2v
    radial_u = s[0] + 2 * s[1] * rd2  # d(s0 rd2 + s1 rd2^2)/d rd2
    radial_v = s[2] + 2 * s[3] * rd2
    j00 = 1 + 6 * u * p[0] + 2 * v * p[1] + radial_u * 2 * u
    j01 = 2 * v * p[0] + 2 * u * p[1] + radial_u * 2 * v
    j10 = 2 * v * p[0] + 2 * u * p[1] + radial_v * 2 * u
    j11 = 1 + 6 * v * p[1] + 2 * u * p[0] + radial_v * 2 * v
    return np.stack([np.stack([j00, j01], -1), np.stack([j10, j11], -1)], -2)


def _radial(theta: np.ndarray, k: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    poly = 1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * (k[3] + t2 * (k[4] + t2 * k[5])))))
    return theta * poly


def _radial_derivative(theta: np.ndarray, k: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * (9 * k[3] + t2 * (11 * k[4] + t2 * 13 * k[5])))))


def project(points: np.ndarray, params) -> np.ndarray:
    """(..., 3) camera-frame points (m) -> (..., 2) pixels; NaN where z <= 0 or the point is not finite."""
    f, c, k, p, s = split_params(params)
    points = np.asarray(points, dtype=np.float64)
    z = points[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        a = points[..., :2] / z[..., None]
        r = np.linalg.norm(a, axis=-1)
        theta = linalg.arctan(r)  # not np.arctan: its last bits depend on the CPU and numpy (core/linalg.py)
        scale = np.where(r > 1e-12, _radial(theta, k) / np.where(r > 1e-12, r, 1), 1.0)  # theta_d / r -> 1 at r = 0
        pixels = _distort(a * scale[..., None], p, s) * f + c
    return np.where((z > 0)[..., None], pixels, np.nan)


def unproject(pixels: np.ndarray, params, steps: int = NEWTON_STEPS) -> np.ndarray:
    """(..., 2) pixels -> (..., 3) rays (x, y, 1) in the camera frame (m per m of depth) that project to them; NaN
    for a pixel no forward ray reaches (beyond 90 degrees from the axis, where the lens image ends: a fisheye
    sensor's corners) or where Newton's method does not converge to 1e-9 of a pixel."""
    f, c, k, p, s = split_params(params)
    target = (np.asarray(pixels, dtype=np.float64) - c) / f
    ur = target.copy()
    for _ in range(steps):  # u_r + t(u_r) + s(u_r) = target
        residual = _distort(ur, p, s) - target
        if not (np.abs(residual) > 1e-15).any():
            break
        j = _distort_jacobian(ur, p, s)  # 2 x 2, inverted in closed form
        det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            du = (j[..., 1, 1] * residual[..., 0] - j[..., 0, 1] * residual[..., 1]) / det
            dv = (j[..., 0, 0] * residual[..., 1] - j[..., 1, 0] * residual[..., 0]) / det
        ur = ur - np.stack([du, dv], -1)
    theta_d = np.linalg.norm(ur, axis=-1)
    theta = theta_d.copy()
    for _ in range(steps):  # theta (1 + k0 theta^2 + ...) = theta_d
        residual = _radial(theta, k) - theta_d
        if not (np.abs(residual) > 1e-15).any():
            break
        theta = theta - residual / _radial_derivative(theta, k)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(theta_d > 1e-12, np.tan(theta) / np.where(theta_d > 1e-12, theta_d, 1), 1.0)
        converged = (np.abs(_distort(ur, p, s) - target).max(-1) < 1e-9 / f.max()) & \
            (np.abs(_radial(theta, k) - theta_d) < 1e-12) & (theta >= 0) & (theta < np.pi / 2)
    rays = np.concatenate([ur * scale[..., None], np.ones_like(theta)[..., None]], -1)
    return np.where(converged[..., None], rays, np.nan)
