"""Camera projection models: pinhole + radial-tangential (EuRoC) and pinhole + equidistant
(Kannala-Brandt as used by Kalibr / TUM-VI).

Pinhole: x = X/Z, y = Y/Z; pixel u = fx x_d + cx, v = fy y_d + cy with (x_d, y_d) the
distorted normalised point.

radtan (k1 k2 p1 p2 [k3]), r^2 = x^2 + y^2:
    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y

equidistant (k1..k4), computed from the 3-D point so rays beyond 90 degrees work:
    rho = sqrt(X^2 + Y^2), theta = atan2(rho, Z),
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
    (x_d, y_d) = theta_d / rho * (X, Y).

Undistortion inverts these by Newton's method to machine precision.
"""

from __future__ import annotations

import numpy as np

from .types import CameraModel

_NEWTON_ITERS = 30
_NEWTON_TOL = 1e-15

# The image width [px] the trackers' and rest tests' pixel thresholds are given for (EuRoC's
# 752): they scale with max(width, height) / REFERENCE_WIDTH_PX.
REFERENCE_WIDTH_PX = 752.0


def kernel_model(cam: CameraModel):
    """The compiled kernels' description of ``cam``: (model code, coefficients padded to 5)."""
    from .camera_kernels import MODEL_CODES
    k = np.zeros(5)
    k[:len(cam.coeffs)] = cam.coeffs
    return MODEL_CODES[cam.distortion], k


def distort_normalized(cam: CameraModel, xy: np.ndarray, jacobian: bool = False):
    """Distort normalised points (N, 2) -> (N, 2) [and d xy_d / d xy (N, 2, 2)]: the model at
    the 3-D point (x, y, 1) with unit intrinsics (so d/dx = d/dX).

    For 'equidistant' this is the model restricted to Z > 0 (x = X/Z).
    """
    from .camera_kernels import project_points
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    kind, k = kernel_model(cam)
    out, J = project_points(kind, k, 1.0, 1.0, 0.0, 0.0, np.column_stack([xy, np.ones(len(xy))]))
    return (out, J[:, :, :2]) if jacobian else out


def project(cam: CameraModel, p_C: np.ndarray, jacobian: bool = False):
    """Project camera-frame points (N, 3) [m] to raw pixels (N, 2) [px] (compiled:
    camera_kernels.project_one).

    Returns uv, and with ``jacobian=True`` also d uv / d p_C (N, 2, 3). Points with Z <= 0
    give NaN for pinhole models (equidistant handles rays up to 180 degrees).
    """
    from .camera_kernels import project_points
    P = np.ascontiguousarray(np.asarray(p_C, dtype=float).reshape(-1, 3))
    kind, k = kernel_model(cam)
    uv, J = project_points(kind, k, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), P)
    return (uv, J) if jacobian else uv


def _undistort_radtan(cam: CameraModel, xd: np.ndarray) -> np.ndarray:
    xy = xd.copy()
    for _ in range(_NEWTON_ITERS):
        f, J = distort_normalized(cam, xy, jacobian=True)
        r = f - xd
        if np.max(np.abs(r), initial=0.0) < _NEWTON_TOL:
            break
        xy = xy - np.linalg.solve(J, r[:, :, None])[:, :, 0]
    return xy


def _undistort_equidistant_theta(cam: CameraModel, theta_d: np.ndarray) -> np.ndarray:
    k1, k2, k3, k4 = cam.coeffs
    theta = theta_d.copy()
    for _ in range(_NEWTON_ITERS):
        t2 = theta * theta
        f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        if np.max(np.abs(f), initial=0.0) < _NEWTON_TOL:
            break
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        theta = theta - f / df
    return theta


def unproject(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Raw pixels (N, 2) -> unit bearing vectors in the camera frame (N, 3)."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    xd = (uv - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
    if cam.distortion == "equidistant":
        theta_d = np.linalg.norm(xd, axis=1)
        theta = _undistort_equidistant_theta(cam, theta_d)
        safe = np.where(theta_d > 0, theta_d, 1.0)
        dirs = xd / safe[:, None]
        b = np.column_stack([np.sin(theta)[:, None] * dirs, np.cos(theta)])
        return b / np.linalg.norm(b, axis=1, keepdims=True)
    xy = xd if cam.distortion == "none" else _undistort_radtan(cam, xd)
    b = np.column_stack([xy, np.ones(len(xy))])
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def undistort_points(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Raw pixels (N, 2) -> undistorted normalised coordinates (x, y) = (X/Z, Y/Z) (N, 2).

    Rays at or beyond 90 degrees (possible with a fisheye) give NaN.
    """
    b = unproject(cam, uv)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(b[:, 2] > 1e-12, b[:, 2], np.nan)
        return b[:, :2] / z[:, None]


def in_image(cam: CameraModel, uv: np.ndarray, border: float = 0.0) -> np.ndarray:
    """Boolean mask of pixels inside the image (with a border margin) [px]."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    ok = np.all(np.isfinite(uv), axis=1)
    with np.errstate(invalid="ignore"):
        ok &= (uv[:, 0] >= border) & (uv[:, 0] <= cam.width - 1 - border)
        ok &= (uv[:, 1] >= border) & (uv[:, 1] <= cam.height - 1 - border)
    return ok


def intrinsics_jacobian(cam: CameraModel, p_C: np.ndarray) -> np.ndarray:
    """d uv / d [fx, fy, cx, cy, coeffs...] (N, 2, 4 + len(coeffs)) at camera-frame points p_C
    (N, 3): u = fx x_d + cx, v = fy y_d + cy gives [x_d, 0, 1, 0] and [0, y_d, 0, 1]; every model
    here is linear in its coefficients (x_d in k1 k2 p1 p2 k3, theta_d in k1..k4), so a
    coefficient's column is the exact difference of two projections one step apart (no
    truncation error; the step's rounding ~1e-9 px relative)."""
    import dataclasses
    P = np.asarray(p_C, float).reshape(-1, 3)
    uv = project(cam, P)
    n_c = len(cam.coeffs)
    J = np.zeros((len(P), 2, 4 + n_c))
    J[:, 0, 0] = (uv[:, 0] - cam.cx) / cam.fx
    J[:, 1, 1] = (uv[:, 1] - cam.cy) / cam.fy
    J[:, 0, 2] = 1.0
    J[:, 1, 3] = 1.0
    step = 1e-4
    for j in range(n_c):
        k = np.array(cam.coeffs, float)
        k[j] += step
        J[:, :, 4 + j] = (project(dataclasses.replace(cam, coeffs=k), P) - uv) / step
    return J


def with_intrinsics(cam: CameraModel, delta: np.ndarray) -> CameraModel:
    """``cam`` with [fx, fy, cx, cy, coeffs...] moved by ``delta`` (intrinsics_jacobian's order)."""
    import dataclasses
    d = np.asarray(delta, float)
    return dataclasses.replace(cam, fx=cam.fx + d[0], fy=cam.fy + d[1], cx=cam.cx + d[2], cy=cam.cy + d[3],
                               coeffs=np.asarray(cam.coeffs, float) + d[4:])


def intrinsics_vector(cam: CameraModel) -> np.ndarray:
    """[fx, fy, cx, cy, coeffs...] of ``cam``."""
    return np.r_[cam.fx, cam.fy, cam.cx, cam.cy, np.asarray(cam.coeffs, float)]
