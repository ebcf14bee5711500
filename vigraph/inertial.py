"""Strapdown integration of IMU samples (numpy only).

Continuous model, body = IMU, world W with gravity g_W:

    R_dot = R [omega_B - b_g]x,   v_dot = R (f_B - b_a) + g_W,   p_dot = v

integrated with classical 4th-order Runge-Kutta over each sample interval. RK4 needs the
readings at the interval's midpoint: by default the cubic through the four nearest samples,
y_mid = (-y_(k-1) + 9 y_k + 9 y_(k+1) - y_(k+2)) / 16, and the one-sided cubics
(5 y_0 + 15 y_1 - 5 y_2 + y_3) / 16 in the first and last intervals (error O(dt^4); uniform
sampling assumed), or the mean of the two samples with ``midpoint="linear"``. The
rotation is carried as a unit quaternion and re-normalised after every step.
"""

from __future__ import annotations

import numpy as np

from .geometry import quat_multiply_wxyz, quat_wxyz_to_rot, rot_to_quat_wxyz
from .types import ImuSamples, NavState


def _deriv(q, v, w, f, g):
    R = quat_wxyz_to_rot(q)
    dq = 0.5 * quat_multiply_wxyz(q, np.r_[0.0, w])
    return dq, R @ f + g, v


def midpoint_readings(y: np.ndarray, cubic: bool = True) -> np.ndarray:
    """(N-1, ...) readings at the midpoints of the sample intervals of y (N, ...)."""
    mid = 0.5 * (y[:-1] + y[1:])
    if cubic and len(y) >= 4:
        mid[1:-1] = (-y[:-3] + 9 * y[1:-2] + 9 * y[2:-1] - y[3:]) / 16
        mid[0] = (5 * y[0] + 15 * y[1] - 5 * y[2] + y[3]) / 16
        mid[-1] = (5 * y[-1] + 15 * y[-2] - 5 * y[-3] + y[-4]) / 16
    return mid


def rk4_step(q: np.ndarray, v: np.ndarray, p: np.ndarray, w0, wm, w1, f0, fm, f1, dt: float,
             g_W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One RK4 step over dt with (bias-corrected) readings at the start (w0, f0), midpoint
    (wm, fm) and end (w1, f1). q is w,x,y,z body-to-world."""
    k1 = _deriv(q, v, w0, f0, g_W)
    k2 = _deriv(q + 0.5 * dt * k1[0], v + 0.5 * dt * k1[1], wm, fm, g_W)
    k3 = _deriv(q + 0.5 * dt * k2[0], v + 0.5 * dt * k2[1], wm, fm, g_W)
    k4 = _deriv(q + dt * k3[0], v + dt * k3[1], w1, f1, g_W)
    q1 = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    v1 = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    p1 = p + dt / 6 * (v + 2 * (v + 0.5 * dt * k1[1]) + 2 * (v + 0.5 * dt * k2[1]) + (v + dt * k3[1]))
    return q1 / np.linalg.norm(q1), v1, p1


def integrate(imu: ImuSamples, start: NavState, g_W: np.ndarray, midpoint: str = "cubic"
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dead-reckon from ``start`` (at imu.t_ns[0]) through all samples.

    Returns (R_W_B (N, 3, 3), v_W (N, 3), p_W (N, 3)) at imu.t_ns, with the biases of
    ``start`` held constant.
    """
    if start.t_ns != imu.t_ns[0]:
        raise ValueError("start state must be at the first IMU sample")
    n = len(imu)
    w = imu.gyro - start.b_g
    f = imu.accel - start.b_a
    dt = np.diff(imu.t_ns).astype(float) * 1e-9
    wm = midpoint_readings(w, midpoint == "cubic")
    fm = midpoint_readings(f, midpoint == "cubic")
    q = rot_to_quat_wxyz(start.R_W_B)
    v = np.array(start.v_W, float)
    p = np.array(start.p_W, float)
    Q = np.empty((n, 4))
    V = np.empty((n, 3))
    P = np.empty((n, 3))
    Q[0], V[0], P[0] = q, v, p
    g_W = np.asarray(g_W, float)
    for k in range(n - 1):
        q, v, p = rk4_step(q, v, p, w[k], wm[k], w[k + 1], f[k], fm[k], f[k + 1], dt[k], g_W)
        Q[k + 1], V[k + 1], P[k + 1] = q, v, p
    return quat_wxyz_to_rot(Q), V, P
