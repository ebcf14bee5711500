"""MSCKF propagation (Mourikis & Roumeliotis 2007, section 3.2, eq. 7-13), numpy (the
covariance's per-sample chain compiled by numba, kernels.py).

IMU state (eq. 1): rotation R = R_W_B, gyro bias b_g, velocity v_W, accel bias b_a, position
p_W. Error state (eq. 3, 15 dof) [dtheta, db_g, dv, db_a, dp] with the rotation error a
WORLD-frame (left) perturbation R = Exp(dtheta) R_hat (the paper's quaternion error, expressed in
the global frame as in MSCKF 2.0: the unobservable yaw is then the constant direction e_z,
which first-estimates Jacobians keep unobservable). Earth rotation (omega_G of eq. 7-9) is
neglected (off; EuRoC-scale runs).

Nominal state: integrated between camera frames with vigraph.inertial's steps (4th-order
Magnus rotation steps, midpoint readings from the cubic through the neighbouring samples) and
Simpson's rule for velocity and position, as the closed form's preintegration: 4th-order like
RK4, biases constant.

Error state (eq. 10): dx' = F dx + G n, n = [n_g, n_wg, n_a, n_wa] with
    F[th, bg] = -R, F[v, th] = -[R a]x, F[v, ba] = -R, F[p, v] = I,
    G[th, ng] = -R, G[bg, nwg] = I, G[v, na] = -R, G[ba, nwa] = I,
w = w_m - b_g, a = a_m - b_a. Discretisation over dt (eq. 11-13): Phi = exp(F dt) to second
order (I + F dt + F^2 dt^2 / 2, F at the interval's midpoint) and
Q_d = Phi G Q_c G^T Phi^T dt (trapezoid of the integral), Q_c = diag(s_g^2, s_wg^2, s_a^2,
s_wa^2) from the continuous-time densities. The covariance of the IMU block becomes
Phi P_II Phi^T + Q_d and the IMU-clone cross terms Phi P_IC (eq. 12).
"""

from __future__ import annotations

import numpy as np

from ...errors import ImuError
from ...geometry import skew
from ...inertial import integrate_rotations, interp_readings, readings_at, sample_grid
from ...types import ImuNoise, ImuSamples
from .kernels import chain_transitions

TH, BG, VEL, BA, POS = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15))
N_IMU = 15
# The outputs' covariance rows: [rotation, position, velocity] of the error state.
OUTPUT_ROWS = np.r_[0:3, 12:15, 6:9]


def output_covariance(C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The error state's [dtheta_W, dp, dv] covariance C (9, 9, rows OUTPUT_ROWS) as the
    outputs' [rotation (body-frame perturbation: dtheta_B = R^T dtheta_W), position, velocity]
    for the attitude R = R_W_B."""
    T = np.eye(9)
    T[0:3, 0:3] = R.T
    return T @ C @ T.T


def noise_matrix(noise: ImuNoise) -> np.ndarray:
    """Q_c (12, 12) for n = [n_g, n_wg, n_a, n_wa]."""
    return np.diag(np.repeat([noise.gyro_noise_density ** 2, noise.gyro_random_walk ** 2,
                              noise.accel_noise_density ** 2, noise.accel_random_walk ** 2], 3))


def error_jacobians(R: np.ndarray, w: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F (..., 15, 15) and G (..., 15, 12) of the error state; R (..., 3, 3), a (..., 3)
    batched over leading axes."""
    lead = np.shape(R)[:-2]
    I3 = np.eye(3)
    F = np.zeros(lead + (15, 15))
    F[..., TH, BG] = -R
    F[..., VEL, TH] = -skew(np.einsum("...ij,...j->...i", R, a))
    F[..., VEL, BA] = -R
    F[..., POS, VEL] = I3
    G = np.zeros(lead + (15, 12))
    G[..., TH, 0:3] = -R
    G[..., BG, 3:6] = I3
    G[..., VEL, 6:9] = -R
    G[..., BA, 9:12] = I3
    return F, G


def transitions(R_mid: np.ndarray, a: np.ndarray, h: np.ndarray,
                Qc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Q_d) of each interval (module docstring): R_mid (K, 3, 3), a (K, 3)
    bias-corrected accelerometer, h (K,) -> (K, 15, 15) each. The noise enters through
    G Q_c G^T = diag(s_g^2, s_wg^2, s_a^2, s_wa^2, 0) (R s^2 I R^T = s^2 I: isotropic).
    Phi = I + F h + (F h)^2 / 2 written out: F^2 has [v, bg] = [R a]x R, [p, th] = -[R a]x,
    [p, ba] = -R (the same as through error_jacobians, a test checks it); computed by the
    compiled kernels.interval_transition, which the propagation chains (chain_transitions)."""
    from .kernels import interval_transition
    K = len(h)
    Phi, Qd = np.empty((K, 15, 15)), np.empty((K, 15, 15))
    for k in range(K):
        interval_transition(np.ascontiguousarray(R_mid[k], float), np.ascontiguousarray(a[k], float), float(h[k]),
                            _gqg(Qc), Phi[k], Qd[k])
    return Phi, Qd


def _gqg(Qc: np.ndarray) -> np.ndarray:
    """The diagonal of G Q_c G^T (15,)."""
    return np.concatenate([np.diag(Qc), np.zeros(3)])


class ImuPropagator:
    """Propagates the nominal IMU state between camera frames (vigraph.inertial's Magnus
    rotation steps, Simpson integrals), and the error covariance through the product of the
    per-sample transitions. ``imu``: the readings; ``noise``: their continuous-time densities;
    ``gravity`` [m/s^2]: |g|, along -z of the world."""

    def __init__(self, imu: ImuSamples, noise: ImuNoise, gravity: float):
        self.imu = imu
        self._readings = np.hstack([imu.gyro, imu.accel])
        # the cubic's readings at every sample interval's midpoint (the same 4-sample stencils
        # as a window's interpolation)
        t = imu.t_ns
        self._mid = interp_readings(t, self._readings, t[:-1] + np.diff(t) // 2) if len(t) >= 4 else None
        self.Qc = noise_matrix(noise)
        self._gqg = _gqg(self.Qc)
        self.g = np.array([0.0, 0.0, -gravity])

    def _chain(self, Rm: np.ndarray, a_m: np.ndarray, h: np.ndarray, grid: np.ndarray) -> tuple:
        """(Phi, Q_d) over the sample intervals of ``grid``: kernels.chain_transitions with the
        densities, and for the intervals inside a stretch of filled-in readings (ImuSamples.gaps)
        the densities raised by what nobody measured (vigraph.imu_gaps: n^2 + sigma^2 T), the runs
        of equal noise chained one after the other (Phi = Phi_b Phi_a, Q = Phi_b Q_a Phi_b^T + Q_b)."""
        gaps = self.imu.gap_overlap(int(grid[0]), int(grid[-1])) if self.imu.gaps else []
        if not gaps:
            return chain_transitions(Rm, a_m, h, self._gqg)
        mid = grid[:-1] + np.diff(grid) // 2
        noise = np.zeros((len(h), 2))  # the sigma^2 T added to the gyro's and the accelerometer's density^2
        for g, _ in gaps:
            inside = (mid > g.t0_ns) & (mid < g.t1_ns)
            noise[inside] += [g.gyro_sigma ** 2 * g.length_s, g.accel_sigma ** 2 * g.length_s]
        Phi, Q = np.eye(15), np.zeros((15, 15))
        cut = np.flatnonzero(np.any(np.diff(noise, axis=0) != 0, axis=1)) + 1
        for lo, hi in zip(np.r_[0, cut], np.r_[cut, len(h)]):
            gqg = self._gqg.copy()
            gqg[0:3] += noise[lo, 0]
            gqg[6:9] += noise[lo, 1]
            P, Qr = chain_transitions(Rm[lo:hi], a_m[lo:hi], h[lo:hi], gqg)
            Phi, Q = P @ Phi, P @ Q @ P.T + Qr
        return Phi, 0.5 * (Q + Q.T)

    def gyro_at(self, t_ns: int) -> np.ndarray:
        """The gyro reading [rad/s] at t_ns (the cubic through the nearby samples)."""
        return readings_at(self.imu, np.array([t_ns]))[0, :3]

    def step(self, R, v, p, b_g, b_a, t0: int, t1: int, fe=None):
        """Propagate from t0 to t1: returns (R, v, p, Phi (15, 15), Q_d (15, 15)).

        On the grid of the IMU samples between t0 and t1 (readings at t0, t1 and the interval
        midpoints from the cubic through the neighbouring samples), with f = R (a_m - b_a):
        R_(k+1) = R_k Exp(Magnus_4), v_(k+1) = v_k + g h + h/6 (f_0 + 4 f_m + f_1),
        p_(k+1) = p_k + h v_k + g h^2 / 2 + h^2/6 (f_0 + 2 f_m) (the window preintegration of
        vigraph.init, in the world frame with the biases removed); Phi and Q_d per sample
        interval at its midpoint attitude, multiplied up. First-estimates Jacobians (``fe`` =
        (v, p) propagated, before any update, at t0; Li & Mourikis 2012): the attitude couplings
        become Phi[v, th] = -[v1 - v_fe - g dt]x, Phi[p, th] = -[p1 - p_fe - v_fe dt - g dt^2 / 2]x,
        so that Phi maps the unobservable directions at the first estimates onto the next."""
        t_imu = self.imu.t_ns
        if t1 <= t0:
            return R, v, p, np.eye(15), np.zeros((15, 15))
        if t_imu[0] > t0 or t_imu[-1] < t1:
            raise ImuError(f"the IMU data does not cover {t0} to {t1} ns "
                           f"(IMU {t_imu[0]} to {t_imu[-1]} ns)")
        i0 = int(np.searchsorted(t_imu, t0, side="right"))
        i1 = int(np.searchsorted(t_imu, t1, side="left"))
        if t_imu[i0 - 1] == t0 and i1 < len(t_imu) and t_imu[i1] == t1:
            # frame times on IMU samples (the usual case): readings and midpoints precomputed
            grid = t_imu[i0 - 1:i1 + 1]
            y = np.concatenate([self._readings[i0 - 1:i1 + 1], self._mid[i0 - 1:i1]])
        else:
            grid = sample_grid(t_imu, t0, t1)
            lo, hi = max(0, i0 - 3), min(len(t_imu), i1 + 3)
            y = interp_readings(t_imu[lo:hi], self._readings[lo:hi],
                                np.concatenate([grid, grid[:-1] + np.diff(grid) // 2]))
        G = len(grid)
        h = np.diff(grid).astype(float) * 1e-9
        w_g, a_g = y[:G, :3] - b_g, y[:G, 3:] - b_a
        w_m, a_m = y[G:, :3] - b_g, y[G:, 3:] - b_a
        Rg, Rm = integrate_rotations(R, w_g, w_m, h)
        f_g = np.einsum("kij,kj->ki", Rg, a_g)
        f_m = np.einsum("kij,kj->ki", Rm, a_m)
        hc = h[:, None]
        dv = self.g * hc + hc / 6.0 * (f_g[:-1] + 4 * f_m + f_g[1:])
        v_k = v + np.concatenate([np.zeros((1, 3)), np.cumsum(dv, axis=0)])
        p1 = p + np.sum(hc * v_k[:-1] + 0.5 * self.g * hc * hc + hc * hc / 6.0 * (f_g[:-1] + 2 * f_m), axis=0)
        v1 = v_k[-1]
        Phi_tot, Q_tot = self._chain(np.ascontiguousarray(Rm), np.ascontiguousarray(a_m), h, grid)
        if fe is not None:
            v_fe, p_fe = fe
            dt = (t1 - t0) * 1e-9
            Phi_tot[VEL, TH] = -skew(v1 - v_fe - self.g * dt)
            Phi_tot[POS, TH] = -skew(p1 - p_fe - v_fe * dt - 0.5 * self.g * dt * dt)
        return Rg[-1], v1, p1, Phi_tot, Q_tot
