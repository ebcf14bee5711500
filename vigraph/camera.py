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


def _radtan_coeffs(cam: CameraModel) -> tuple[float, float, float, float, float]:
    c = cam.coeffs
    k3 = c[4] if len(c) > 4 else 0.0
    return c[0], c[1], c[2], c[3], k3


def distort_normalized(cam: CameraModel, xy: np.ndarray, jacobian: bool = False):
    """Distort normalised points (N, 2) -> (N, 2) [and d xy_d / d xy (N, 2, 2)].

    For 'equidistant' this is the model restricted to Z > 0 (x = X/Z).
    """
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    if cam.distortion == "none":
        J = np.broadcast_to(np.eye(2), (len(xy), 2, 2)).copy()
        return (xy.copy(), J) if jacobian else xy.copy()
    if cam.distortion == "radtan":
        k1, k2, p1, p2, k3 = _radtan_coeffs(cam)
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        out = np.stack([xd, yd], axis=1)
        if not jacobian:
            return out
        dr = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        J = np.empty((len(xy), 2, 2))
        J[:, 0, 0] = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
        J[:, 0, 1] = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        J[:, 1, 0] = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        J[:, 1, 1] = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
        return out, J
    # equidistant on the normalised plane: the 3-D point (x, y, 1)
    p = np.column_stack([xy, np.ones(len(xy))])
    if not jacobian:
        return _equidistant_3d(cam, p)
    out, J3 = _equidistant_3d(cam, p, jacobian=True)
    return out, J3[:, :, :2]  # Z = 1 fixed: d/dx = d/dX


def _equidistant_3d(cam: CameraModel, P: np.ndarray, jacobian: bool = False):
    """Equidistant distorted normalised coordinates of 3-D points (N, 3) [+ (N, 2, 3)]."""
    k1, k2, k3, k4 = cam.coeffs
    X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
    rho2 = X * X + Y * Y
    rho = np.sqrt(rho2)
    theta = np.arctan2(rho, Z)
    t2 = theta * theta
    poly = 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    theta_d = theta * poly
    small = rho < 1e-9 * np.maximum(np.abs(Z), 1e-300)
    rho_safe = np.where(small, 1.0, rho)
    Zs = np.where(small, np.where(Z == 0, 1.0, Z), Z)
    s = np.where(small, 1.0 / Zs, theta_d / rho_safe)  # theta_d / rho; limit 1/Z at the axis
    out = np.stack([s * X, s * Y], axis=1)
    if not jacobian:
        return out
    dtd = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))  # d theta_d/d theta
    r2 = rho2 + Z * Z
    # ds/dX = X g with g = dtd Z / (rho^2 r^2) - theta_d / rho^3; series 2 (k1 - 1/3) / Z^3 at 0.
    g = np.where(small, 2 * (k1 - 1.0 / 3.0) / Zs**3,
                 dtd * Z / (rho_safe**2 * r2) - theta_d / rho_safe**3)
    dsdZ = -dtd / r2
    J = np.empty((len(P), 2, 3))
    J[:, 0, 0] = s + X * X * g
    J[:, 0, 1] = X * Y * g
    J[:, 0, 2] = X * dsdZ
    J[:, 1, 0] = X * Y * g
    J[:, 1, 1] = s + Y * Y * g
    J[:, 1, 2] = Y * dsdZ
    return out, J


def project(cam: CameraModel, p_C: np.ndarray, jacobian: bool = False):
    """Project camera-frame points (N, 3) [m] to raw pixels (N, 2) [px].

    Returns uv, and with ``jacobian=True`` also d uv / d p_C (N, 2, 3). Points with Z <= 0
    give NaN for pinhole models (equidistant handles rays up to 180 degrees).
    """
    P = np.asarray(p_C, dtype=float).reshape(-1, 3)
    F = np.array([cam.fx, cam.fy])
    if cam.distortion == "equidistant":
        res = _equidistant_3d(cam, P, jacobian)
        xd, Jd = res if jacobian else (res, None)
        uv = xd * F + [cam.cx, cam.cy]
        return (uv, Jd * F[None, :, None]) if jacobian else uv
    Z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        invZ = np.where(Z > 0, 1.0 / Z, np.nan)
    xy = P[:, :2] * invZ[:, None]
    if not jacobian:
        return distort_normalized(cam, xy) * F + [cam.cx, cam.cy]
    xd, Jd = distort_normalized(cam, xy, jacobian=True)
    Jp = np.zeros((len(P), 2, 3))  # d xy / d P
    Jp[:, 0, 0] = invZ
    Jp[:, 1, 1] = invZ
    Jp[:, 0, 2] = -xy[:, 0] * invZ
    Jp[:, 1, 2] = -xy[:, 1] * invZ
    return xd * F + [cam.cx, cam.cy], (Jd @ Jp) * F[None, :, None]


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
