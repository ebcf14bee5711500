"""A diverged estimate named: the trajectory a back-end returned held against what the IMU's own
readings allow, and against its own covariance (no ground truth needed).

From each row k to the next the IMU is integrated from the row's state (its attitude turned to
the step's midpoint by the gyro, at the row's biases: :func:`predicted_departures`); the next row
departs from that prediction by dv_k (velocity) and dp_k (position). A back-end's correction of its prediction
is small - the IMU's noise and bias error over a step, what vision adds. An estimate is taken
as diverged where:

- its velocity changes, over any DV_WINDOW_S of data, by more than DV_MAX_M_S beyond what the
  readings integrate to (|sum of dv_k| over the window): a velocity no acceleration the IMU
  measured produces - the 37 m/s of a hand-held walk;
- one step jumps by more than JUMP_MAX_M from its prediction (a restart, a solver that lost
  its tracks);
  either only beyond OWN_SIGMAS of the estimate's own sigma there, where it has a covariance (a
  correction it allowed for is not a divergence);
- its covariance explodes (a position sigma beyond SIGMA_POS_MAX_M or a velocity sigma beyond
  SIGMA_VEL_MAX_M_S, or not finite) or collapses (a velocity sigma below SIGMA_VEL_MIN_M_S: no
  real sensor knows a velocity to that).

Steps across readings that were filled in (ImuSamples.gaps: the IMU measured nothing there, and
AFTER_GAP_S after them) and
steps over frames missing (longer than LONG_STEP_MEDIANS median steps: their end corrects what
the IMU alone carried) are not held to the readings. The bounds are 4-6x outside a working
estimate's corrections - on the real hand-held slice every back-end's steps depart by at most
0.05 m from the prediction, and 0.11 m/s over a second; EuRoC replays and rendered rooms 0.02 m
and 0.03 m/s - and below a diverged one's (the slice's fixed-lag at a stale linearisation: 1.0 m
in a step, a 14 m path for a 3 m walk; docs/faults.md).
"""

from __future__ import annotations

import numpy as np

from .geometry import so3_exp
from .types import ImuSamples, Trajectory

DV_WINDOW_S = 1.0
DV_MAX_M_S = 0.5
JUMP_MAX_M = 0.25
# A step this many times the median step spans frames missing: the correction at its end is what
# vision says after the IMU alone, not held to the readings.
LONG_STEP_MEDIANS = 3.0
# Steps starting this soon [s] after filled-in readings end are not held to the readings either:
# the keyframe after a clipped stretch corrects the velocity the clipped readings carried (a 4 g
# clip of a 5 g peak: 0.6 m/s), a smoother's keyframes being 0.1 s apart.
AFTER_GAP_S = 0.25
# A departure within this many of the estimate's own sigmas (where it has a covariance) is a
# correction it allowed for, not a divergence: the MSCKF's first update after a second of dead
# reckoning moves it 0.29 m with a 0.5 m position sigma.
OWN_SIGMAS = 5.0
SIGMA_POS_MAX_M = 100.0
SIGMA_VEL_MAX_M_S = 10.0
SIGMA_VEL_MIN_M_S = 1e-5


def divergence(traj: Trajectory, imu: ImuSamples, gravity: float, t_first_ns: int) -> dict | None:
    """{'at_s', 'why'} of the first sign of divergence (module docstring; ``at_s`` [s] from
    ``t_first_ns``, the data's first frame), or None for an estimate that holds."""
    n = len(traj)
    found = []
    if n >= 2 and traj.R_W_B is not None and traj.v_W is not None:
        dv, dp, held = predicted_departures(traj, imu, gravity)
        sig_p, sig_v = _own_sigmas(traj)
        jump = np.linalg.norm(dp, axis=1)
        jumps = np.flatnonzero(held & (jump > np.maximum(JUMP_MAX_M, OWN_SIGMAS * sig_p[:-1])))
        if len(jumps):
            k = int(jumps[0])
            found.append((int(traj.t_ns[k + 1]), f"the position jumps {jump[k]:.2f} m from the IMU's prediction in one "
                                                 f"step ({(traj.t_ns[k + 1] - traj.t_ns[k]) * 1e-6:.0f} ms)"))
        found += _velocity_beyond_readings(traj.t_ns, dv, held, sig_v)
    if traj.cov is not None:
        found += _covariance(traj)
    if not found:
        return None
    t, why = min(found, key=lambda x: x[0])
    return {"at_s": round((int(t) - int(t_first_ns)) * 1e-9, 3), "why": why}


def predicted_departures(traj: Trajectory, imu: ImuSamples, gravity: float) -> tuple:
    """(dv (n-1, 3), dp (n-1, 3), held (n-1,)): how far each row's velocity and position depart
    from the IMU's prediction from the row before (its state and accelerometer bias, the
    readings integrated sample by sample), and whether the step is held to the readings
    (covered, measured, not over frames missing).

    One pass over the stream serves every row: the gyro's rotations R_g on the sample grid from
    the identity (inertial.integrate_rotations), and the cumulative trapezoids A = int R_g f,
    M = int R_g and their integrals A2, M2. A step from row k turns them into the world by
    Q_k = R_k R_g(t_k)^T: dv_pred = Q_k (dA - dM b_a) + g h, and the position's double integral
    p_pred = p_k + v_k h + Q_k ((dA2 - A(t_k) h) - (dM2 - M(t_k) h) b_a) + g h^2 / 2 (the gyro
    bias over one step, ~1e-3 rad, left out). A frame-step midpoint rule instead was off by
    0.6 m/s a step on a hand-held walk played 3.5x faster (7 rad/s)."""
    from .inertial import integrate_rotations
    t = np.asarray(traj.t_ns, np.int64)
    b_a = traj.b_a if traj.b_a is not None else np.zeros((len(t), 3))
    ti = imu.t_ns
    s = (ti - ti[0]).astype(float) * 1e-9
    dt = np.diff(s)
    w_mid = 0.5 * (imu.gyro[1:] + imu.gyro[:-1])
    Rg, _ = integrate_rotations(np.eye(3), imu.gyro, w_mid, dt)
    F = np.einsum("nij,nj->ni", Rg, imu.accel)

    def cum(x):  # cumulative trapezoid over the samples
        return np.concatenate([np.zeros((1,) + x.shape[1:]),
                               np.cumsum(0.5 * (x[1:] + x[:-1]) * dt.reshape((-1,) + (1,) * (x.ndim - 1)), axis=0)])
    A, M = cum(F), cum(Rg)
    A2, M2 = cum(A), cum(M)
    q = (np.clip(t, ti[0], ti[-1]) - ti[0]).astype(float) * 1e-9
    i = np.clip(np.searchsorted(s, q, side="right") - 1, 0, len(s) - 2)
    u = ((q - s[i]) / dt[i]).reshape(-1, *([1] * 1))

    def at(x):  # x at the rows' times (linear between samples)
        uu = u.reshape((-1,) + (1,) * (x.ndim - 1))
        return x[i] + uu * (x[i + 1] - x[i])
    At, Mt, A2t, M2t = at(A), at(M), at(A2), at(M2)
    R_at = Rg[i] @ so3_exp(imu.gyro[i] * (q - s[i])[:, None])  # R_g at the rows' times
    h = np.diff(t).astype(float) * 1e-9
    Q = traj.R_W_B[:-1] @ np.swapaxes(R_at[:-1], 1, 2)
    g = np.array([0.0, 0.0, -gravity])
    ba = b_a[:-1]
    dA, dM = At[1:] - At[:-1], Mt[1:] - Mt[:-1]
    dv_pred = np.einsum("kij,kj->ki", Q, dA - np.einsum("kij,kj->ki", dM, ba)) + g * h[:, None]
    ddA = A2t[1:] - A2t[:-1] - At[:-1] * h[:, None]
    ddM = M2t[1:] - M2t[:-1] - Mt[:-1] * h[:, None, None]
    dp_pred = np.einsum("kij,kj->ki", Q, ddA - np.einsum("kij,kj->ki", ddM, ba)) + 0.5 * g * h[:, None] ** 2
    dv = traj.v_W[1:] - (traj.v_W[:-1] + dv_pred)
    dp = traj.p_W[1:] - (traj.p_W[:-1] + traj.v_W[:-1] * h[:, None] + dp_pred)
    held = (t[:-1] >= ti[0]) & (t[1:] <= ti[-1]) & (h <= LONG_STEP_MEDIANS * np.median(h))
    if imu.gaps:  # (and the steps just after one: a smoother's next keyframe corrects what it carried)
        after = int(AFTER_GAP_S * 1e9)
        held &= np.array([not imu.gap_overlap(int(a) - after, int(b)) for a, b in zip(t[:-1], t[1:])], bool)
    return dv, dp, held


def _own_sigmas(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Each row's largest position and velocity sigma [m, m/s] (0 where it has no covariance)."""
    if traj.cov is None:
        return np.zeros(len(traj)), np.zeros(len(traj))
    s = np.sqrt(np.abs(np.diagonal(traj.cov, axis1=1, axis2=2)))
    s = np.where(np.isfinite(s), s, 0.0)
    return s[:, 3:6].max(axis=1), s[:, 6:9].max(axis=1)


def _velocity_beyond_readings(t_ns: np.ndarray, dv: np.ndarray, held: np.ndarray, sig_v: np.ndarray) -> list:
    """[(t, why)] of the first window of DV_WINDOW_S whose velocity departs from the readings'
    integral by more than DV_MAX_M_S and OWN_SIGMAS of the velocity sigma at its start (steps not
    held to the readings left out)."""
    c = np.vstack([np.zeros(3), np.cumsum(np.where(held[:, None], dv, 0.0), axis=0)])
    t = np.asarray(t_ns, np.int64)
    lo = np.searchsorted(t, t - int(DV_WINDOW_S * 1e9))
    d = np.linalg.norm(c - c[lo], axis=1)
    bad = np.flatnonzero(d > np.maximum(DV_MAX_M_S, OWN_SIGMAS * sig_v[lo]))
    if not len(bad):
        return []
    k = int(bad[0])
    return [(int(t[k]), f"its velocity changes by {d[k]:.1f} m/s more than the IMU's readings allow over "
                        f"{(t[k] - t[lo[k]]) * 1e-9:.1f} s (the estimate has left the measurements)")]


def _covariance(traj: Trajectory) -> list:
    """[(t, why)] of the first row whose covariance explodes or collapses (module docstring)."""
    s = np.sqrt(np.abs(np.diagonal(traj.cov, axis1=1, axis2=2)))
    has = np.all(np.isfinite(traj.cov.reshape(len(traj), -1)), axis=1)
    if not has.any():
        return []  # no covariance at all: nothing to judge
    pos, vel = s[:, 3:6].max(axis=1), s[:, 6:9]
    out = []
    big = np.flatnonzero(has & ((pos > SIGMA_POS_MAX_M) | (vel.max(axis=1) > SIGMA_VEL_MAX_M_S)))
    if len(big):
        k = int(big[0])
        out.append((int(traj.t_ns[k]), f"its covariance explodes (position sigma {pos[k]:.3g} m, velocity sigma "
                                       f"{vel[k].max():.3g} m/s)"))
    small = np.flatnonzero(has & (vel.min(axis=1) < SIGMA_VEL_MIN_M_S))
    if len(small):
        k = int(small[0])
        out.append((int(traj.t_ns[k]), f"its covariance collapses (velocity sigma {vel[k].min():.2g} m/s: no "
                                       "sensor knows a velocity that well)"))
    return out
