"""The camera models' projection (numba): camera.py's project and distort_normalized, and the
MSCKF's measurement Jacobians, call these; the equations are camera.py's module docstring.
Per point they are a few dozen flops, which numpy spent ~80 us of call overhead on for every
batch (a quarter of the hybrid MSCKF's measurement time). One implementation of each model."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

NONE, RADTAN, EQUIDISTANT = 0, 1, 2
MODEL_CODES = {"none": NONE, "radtan": RADTAN, "equidistant": EQUIDISTANT}


@njit(cache=True, error_model="numpy")
def project_one(kind, k, fx, fy, cx, cy, X, Y, Z, J):
    """Raw pixel (u, v) of the camera-frame point (X, Y, Z), and d(u, v)/d(X, Y, Z) into J
    (2, 3). ``kind``: NONE / RADTAN (k = k1 k2 p1 p2 k3) / EQUIDISTANT (k = k1..k4); pinhole
    models give NaN for Z <= 0, the equidistant one works for rays up to 180 degrees."""
    if kind == EQUIDISTANT:
        rho2 = X * X + Y * Y
        rho = math.sqrt(rho2)
        theta = math.atan2(rho, Z)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        small = rho < 1e-9 * max(abs(Z), 1e-300)
        Zs = (1.0 if Z == 0 else Z) if small else Z
        s = 1.0 / Zs if small else theta_d / rho       # theta_d / rho; its limit 1/Z on the axis
        dtd = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        r2 = rho2 + Z * Z
        # ds/dX = X g with g = dtd Z / (rho^2 r^2) - theta_d / rho^3; series 2 (k1 - 1/3) / Z^3 at 0
        g = 2 * (k[0] - 1.0 / 3.0) / Zs ** 3 if small else dtd * Z / (rho * rho * r2) - theta_d / rho ** 3
        dsdZ = -dtd / r2
        J[0, 0], J[0, 1], J[0, 2] = fx * (s + X * X * g), fx * X * Y * g, fx * X * dsdZ
        J[1, 0], J[1, 1], J[1, 2] = fy * X * Y * g, fy * (s + Y * Y * g), fy * Y * dsdZ
        return fx * s * X + cx, fy * s * Y + cy
    iz = 1.0 / Z if Z > 0 else np.nan
    x, y = X * iz, Y * iz
    if kind == RADTAN:
        k1, k2, p1, p2, k3 = k[0], k[1], k[2], k[3], k[4]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        dr = k1 + r2 * (2 * k2 + 3 * k3 * r2)            # d radial / d r2
        a = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        d = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
    else:
        xd, yd, a, b, d = x, y, 1.0, 0.0, 1.0
    # d(xd, yd)/d(x, y) = [[a, b], [b, d]] times d(x, y)/d(X, Y, Z) = [[1, 0, -x], [0, 1, -y]] / Z
    J[0, 0], J[0, 1], J[0, 2] = fx * a * iz, fx * b * iz, -fx * (a * x + b * y) * iz
    J[1, 0], J[1, 1], J[1, 2] = fy * b * iz, fy * d * iz, -fy * (b * x + d * y) * iz
    return fx * xd + cx, fy * yd + cy


@njit(cache=True, error_model="numpy")
def project_points(kind, k, fx, fy, cx, cy, P):
    """project_one over points P (N, 3): (uv (N, 2), d uv / d P (N, 2, 3))."""
    N = P.shape[0]
    uv = np.empty((N, 2))
    J = np.empty((N, 2, 3))
    for i in range(N):
        uv[i, 0], uv[i, 1] = project_one(kind, k, fx, fy, cx, cy, P[i, 0], P[i, 1], P[i, 2], J[i])
    return uv, J
