"""The IMU layer's sequential kernel (numba): the rotations of
vigraph.inertial.integrate_rotations on a grid, R_(k+1) = R_k Exp(Magnus_4) and the midpoints'
R_k Exp(Magnus_4 over h/2) (inertial.py's module docstring). In numpy the chain is a Python loop
of 3x3 products (about 1 ms for a 2 s window at 200 Hz, a fifth of the closed-form
initialisation's time on real hand-held data, docs/closed_form.md "Measured") and the Magnus
vectors and their exponentials cost ~0.15 ms of call overhead per MSCKF frame of 10 intervals;
compiled, the whole is a few microseconds. One implementation: integrate_rotations calls it,
nothing keeps a numpy copy."""

from __future__ import annotations

import numpy as np
from numba import njit

from .geometry import rodrigues_into


# Exp of one rotation vector into a 3 x 3 array: geometry's scalar Rodrigues, compiled
so3_exp_into = njit(cache=True)(rodrigues_into)


@njit(cache=True)
def _magnus_exp(w0, wm, w1, h, out):
    """out = Exp(h/6 (w0 + 4 wm + w1) + h^2/12 w0 x w1), the 4th-order Magnus step."""
    c = h * h / 12.0
    so3_exp_into(h / 6.0 * (w0[0] + 4 * wm[0] + w1[0]) + c * (w0[1] * w1[2] - w0[2] * w1[1]),
                 h / 6.0 * (w0[1] + 4 * wm[1] + w1[1]) + c * (w0[2] * w1[0] - w0[0] * w1[2]),
                 h / 6.0 * (w0[2] + 4 * wm[2] + w1[2]) + c * (w0[0] * w1[1] - w0[1] * w1[0]), out)


@njit(cache=True)
def times3(A, B, out):
    """out (3, 3) = A B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True)
def exp_times(dtheta, R):
    """Exp(dtheta[i]) R[i] for rotations R (n, 3, 3) and their world-frame corrections dtheta
    (n, 3) (the MSCKF's clones: a correction is a left perturbation)."""
    out = np.empty_like(R)
    E = np.empty((3, 3))
    for i in range(R.shape[0]):
        so3_exp_into(dtheta[i, 0], dtheta[i, 1], dtheta[i, 2], E)
        times3(E, R[i], out[i])
    return out


@njit(cache=True)
def rotations_on_grid(R0, w_grid, w_mid, h):
    """(R (G, 3, 3), R_mid (G-1, 3, 3)): R[0] = R0, R[k + 1] = R[k] Exp(Magnus over h[k] from
    w_grid[k], w_mid[k], w_grid[k + 1]) and R_mid[k] = R[k] Exp(Magnus over h[k] / 2 from
    w_grid[k], the rate at h/4 from the quadratic through the three, (3 w_0 + 6 w_m - w_1) / 8,
    and w_mid[k])."""
    G = w_grid.shape[0]
    R = np.empty((G, 3, 3))
    R_mid = np.empty((max(G - 1, 0), 3, 3))
    for i in range(3):  # element-wise: an array assignment compiles numba's shape-mismatch
        for j in range(3):  # error message, ~4 s on the first run
            R[0, i, j] = R0[i, j]
    step = np.empty((3, 3))
    w_q = np.empty(3)
    for k in range(G - 1):
        w0, wm, w1 = w_grid[k], w_mid[k], w_grid[k + 1]
        for i in range(3):
            w_q[i] = (3 * w0[i] + 6 * wm[i] - w1[i]) / 8.0
        _magnus_exp(w0, wm, w1, h[k], step)
        times3(R[k], step, R[k + 1])
        _magnus_exp(w0, w_q, wm, 0.5 * h[k], step)
        times3(R[k], step, R_mid[k])
    return R, R_mid
