"""The IMU layer (numpy; the rotation chain compiled by numba in inertial_kernels.py): reading interpolation, exact-on-SO(3) rotation steps and
strapdown integration, shared by the initialisation, the filters, the smoother's
preintegration, the KLT's gyro prediction and the simulator's checks.

Readings between samples (interval midpoints, camera times off the IMU grid) come from the
cubic Lagrange polynomial through the four nearest samples (:func:`interp_readings`, error
O(h^4)). Rotations R' = R [w]x are stepped per interval of length h with the 4th-order Magnus
expansion (inertial_kernels.py)

    R_(k+1) = R_k Exp(h/6 (w_0 + 4 w_m + w_1) + h^2/12 w_0 x w_1),

and to the interval's midpoint with the same formula over h/2, the rate at h/4 taken from the
quadratic through (w_0, w_m, w_1) (:func:`integrate_rotations`). Martinelli (RR-7530 eq. 18)
asks for exactly this: the rotation integrated on SO(3), not I + [w]x dt.

The full strapdown model, body = IMU, world W with gravity g_W,

    R_dot = R [omega_B - b_g]x,   v_dot = R (f_B - b_a) + g_W,   p_dot = v

is integrated by :func:`integrate` with classical 4th-order Runge-Kutta (an independent check
of the simulator). RK4 needs the readings at the interval's midpoint: the cubic through the
four nearest samples, y_mid = (-y_(k-1) + 9 y_k + 9 y_(k+1) - y_(k+2)) / 16, and the one-sided
cubics (5 y_0 + 15 y_1 - 5 y_2 + y_3) / 16 in the first and last intervals
(:func:`midpoint_readings`; uniform sampling assumed), or the mean of the two samples with
``midpoint="linear"``. The rotation is carried as a unit quaternion and re-normalised after
every step.

Times are int64 nanoseconds, rates rad/s, specific force m/s^2 (docs/architecture.md).
"""

from __future__ import annotations

import numpy as np

from .errors import ImuError
from .geometry import quat_multiply_wxyz, quat_wxyz_to_rot, rot_to_quat_wxyz
from .types import ImuSamples, NavState


def interp_readings(t_ns: np.ndarray, y: np.ndarray, tq_ns: np.ndarray) -> np.ndarray:
    """Readings y (N, d) sampled at t_ns (N,) [ns], interpolated at tq_ns (Q,) [ns] by the cubic
    Lagrange polynomial through the 4 nearest samples (2 each side where possible): (Q, d).
    Exact at sample times. Raises ImuError with fewer than 4 samples."""
    t_ns = np.asarray(t_ns, np.int64)
    tq_ns = np.asarray(tq_ns, np.int64)
    n = len(t_ns)
    if n < 4:
        raise ImuError(f"need at least 4 IMU samples to interpolate, got {n}")
    j = np.searchsorted(t_ns, tq_ns, side="right") - 1  # t[j] <= tq < t[j+1]
    start = np.minimum(np.maximum(j - 1, 0), n - 4)  # (np.clip's overhead is large here)
    idx = start[:, None] + np.arange(4)
    # times relative to the query, in seconds (exact int64 differences first)
    x = (t_ns[idx] - tq_ns[:, None]).astype(float) * 1e-9
    L = np.ones((len(tq_ns), 4))
    for a in range(4):
        for b in range(4):
            if a != b:
                L[:, a] *= (0.0 - x[:, b]) / (x[:, a] - x[:, b])
    return np.einsum("qa,qad->qd", L, y[idx])


def readings_at(imu: ImuSamples, tq_ns: np.ndarray) -> np.ndarray:
    """[gyro, accel] (Q, 6) of ``imu`` interpolated at the times tq_ns (Q,) [ns] by
    :func:`interp_readings`, from the samples around them only (three either side, at least six:
    the same stencils as over the whole stream)."""
    tq_ns = np.asarray(tq_ns, np.int64)
    t, n = imu.t_ns, len(imu)
    lo = max(0, min(int(np.searchsorted(t, int(tq_ns.min()))) - 3, n - 6))
    hi = min(n, max(int(np.searchsorted(t, int(tq_ns.max()))) + 3, lo + 6))
    return interp_readings(t[lo:hi], np.hstack([imu.gyro[lo:hi], imu.accel[lo:hi]]), tq_ns)


def integrate_rotations(R0: np.ndarray, w_grid: np.ndarray, w_mid: np.ndarray,
                        h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations on a grid of G times from R0 (3, 3), given the (bias-corrected) body rates
    [rad/s] on the grid w_grid (G, 3) and at the interval midpoints w_mid (G-1, 3), interval
    lengths h (G-1,) [s]. Returns (R_grid (G, 3, 3) with R_grid[0] = R0, R_mid (G-1, 3, 3) at
    the midpoints): Magnus steps over each interval and over its first half (the rate at h/4
    from the quadratic through the three readings), compiled (inertial_kernels.rotations_on_grid)."""
    from .inertial_kernels import rotations_on_grid  # numba: loaded when first integrated
    from .arrays import kernel_array as c
    return rotations_on_grid(c(R0), c(w_grid), c(w_mid), c(h))


def sample_grid(t_ns: np.ndarray, t0: int, t1: int) -> np.ndarray:
    """The integration grid from t0 to t1 [ns]: t0, the sample times strictly inside, t1."""
    t_ns = np.asarray(t_ns, np.int64)
    a = int(np.searchsorted(t_ns, t0, side="right"))
    b = int(np.searchsorted(t_ns, t1, side="left"))
    return np.concatenate([[t0], t_ns[a:b], [t1]]).astype(np.int64)


def gyro_rotation(imu: ImuSamples, t0: int, t1: int, b_g=None) -> np.ndarray:
    """R_B0_B1 (3, 3): the body rotation from t0 to t1 [ns] integrated from the gyro (bias b_g
    [rad/s] removed, default 0) with the Magnus steps of :func:`integrate_rotations`. Raises
    ImuError when the IMU does not cover [t0, t1]."""
    if t1 <= t0:
        return np.eye(3)
    if imu.t_ns[0] > t0 or imu.t_ns[-1] < t1:
        raise ImuError(f"the IMU data does not cover {t0} to {t1} ns "
                       f"(IMU {imu.t_ns[0]} to {imu.t_ns[-1]} ns)")
    grid = sample_grid(imu.t_ns, t0, t1)
    lo = max(0, int(np.searchsorted(imu.t_ns, t0)) - 3)
    hi = min(len(imu), int(np.searchsorted(imu.t_ns, t1, side="right")) + 3)
    b = np.zeros(3) if b_g is None else np.asarray(b_g, float)
    w = interp_readings(imu.t_ns[lo:hi], imu.gyro[lo:hi],
                        np.concatenate([grid, grid[:-1] + np.diff(grid) // 2])) - b
    G = len(grid)
    R, _ = integrate_rotations(np.eye(3), w[:G], w[G:], np.diff(grid) * 1e-9)
    return R[-1]


def _deriv(q, v, w, f, g):
    """(q_dot, v_dot, p_dot) of the strapdown model for quaternion q (w,x,y,z)."""
    R = quat_wxyz_to_rot(q)
    dq = 0.5 * quat_multiply_wxyz(q, np.r_[0.0, w])
    return dq, R @ f + g, v


def midpoint_readings(y: np.ndarray, cubic: bool = True) -> np.ndarray:
    """(N-1, ...) readings at the midpoints of the (uniform) sample intervals of y (N, ...):
    the cubic stencils of the module docstring, or the two samples' mean (``cubic=False``)."""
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
        raise ImuError(f"the start state ({start.t_ns} ns) must be at the first IMU sample "
                       f"({imu.t_ns[0]} ns)")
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
