"""``imu-only``: dead reckoning from the seed, the baseline of every filter-versus-smoother
table (what the camera adds is the difference to it).

From the seed's state at ``first_frame`` the IMU is integrated to every camera frame with the
MSCKF's propagation (vigraph.backends.msckf.propagation: Magnus rotation steps, Simpson
integrals), the biases held at the seed's, and the seed's covariance propagated with the same
transition, P <- Phi P Phi^T + Q_d (eq. 12 of Mourikis & Roumeliotis), so NEES is meaningful
and the covariance shows how fast an IMU alone loses the state. No tracks are used.

This module is also the worked example of adding a back-end (docs/architecture.md): one
function from a BackendInput to a BackendOutput, registered under its name.
"""

from __future__ import annotations

import time

import numpy as np

from ..types import Trajectory
from .base import BackendInput, BackendOutput, BackendStats, register_backend
from .msckf.propagation import OUTPUT_ROWS, ImuPropagator, output_covariance


@register_backend("imu-only", offset_pass=False, help="dead reckoning from the closed-form seed (no camera): the baseline")
def run_imu_only(inp: BackendInput) -> BackendOutput:
    """Integrate the IMU from the seed through frames first_frame..last_frame (module docstring)."""
    s = inp.seed.state
    prop = ImuPropagator(inp.imu, inp.noise, inp.gravity)
    R, v, p, t = s.R_W_B.copy(), s.v_W.copy(), s.p_W.copy(), s.t_ns
    P = inp.seed.error_covariance()
    frames = np.arange(inp.first_frame, inp.last_frame + 1)
    n = len(frames)
    Rs, ps, vs, covs, ms = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 9, 9)), []
    for k, f in enumerate(inp.each(frames)):
        started = time.perf_counter()
        t1 = int(inp.tracks.frame_t_ns[f])
        R, v, p, Phi, Qd = prop.step(R, v, p, s.b_g, s.b_a, t, t1)
        P = Phi @ P @ Phi.T + Qd
        P = 0.5 * (P + P.T)
        t = t1
        Rs[k], ps[k], vs[k] = R, p, v
        covs[k] = output_covariance(P[np.ix_(OUTPUT_ROWS, OUTPUT_ROWS)], R)
        ms.append((time.perf_counter() - started) * 1e3)
    traj = Trajectory(inp.tracks.frame_t_ns[frames], ps, Rs, vs, np.repeat(s.b_g[None], n, 0),
                      np.repeat(s.b_a[None], n, 0), covs)
    return BackendOutput(traj, frames, BackendStats(update_ms=tuple(ms)))
