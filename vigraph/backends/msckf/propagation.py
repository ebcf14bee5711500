"""MSCKF propagation (Mourikis & Roumeliotis 2007, section 3.2, eq. 7-13), numpy only.

IMU state (eq. 1): rotation R = R_W_B, gyro bias b_g, velocity v_W, accel bias b_a, position
p_W. Error state (eq. 3, 15 dof) [dtheta, db_g, dv, db_a, dp] with the rotation error a
body-frame (right) perturbation R = R_hat Exp(dtheta) - the paper's quaternion error expressed
as a rotation vector. Earth rotation (omega_G of eq. 7-9) is neglected (off; EuRoC-scale runs).

Nominal state: RK4 on (q, v, p) per IMU interval with the readings at the interval's start,
midpoint (cubic through the neighbours, vigraph.inertial) and end, biases constant.

Error state (eq. 10): dx' = F dx + G n, n = [n_g, n_wg, n_a, n_wa] with
    F[th, th] = -[w]x, F[th, bg] = -I, F[v, th] = -R [a]x, F[v, ba] = -R, F[p, v] = I,
    G[th, ng] = -I, G[bg, nwg] = I, G[v, na] = -R, G[ba, nwa] = I,
w = w_m - b_g, a = a_m - b_a. Discretisation over dt (eq. 11-13): Phi = exp(F dt) to second
order (I + F dt + F^2 dt^2 / 2, F at the interval's midpoint) and
Q_d = Phi G Q_c G^T Phi^T dt (trapezoid of the integral), Q_c = diag(s_g^2, s_wg^2, s_a^2,
s_wa^2) from the continuous-time densities. The covariance of the IMU block becomes
Phi P_II Phi^T + Q_d and the IMU-clone cross terms Phi P_IC (eq. 12).
"""

from __future__ import annotations

import numpy as np

from ...geometry import quat_wxyz_to_rot, rot_to_quat_wxyz, skew
from ...inertial import rk4_step
from ...types import ImuNoise

TH, BG, VEL, BA, POS = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15))
N_IMU = 15


def noise_matrix(noise: ImuNoise) -> np.ndarray:
    """Q_c (12, 12) for n = [n_g, n_wg, n_a, n_wa]."""
    return np.diag(np.repeat([noise.gyro_noise_density ** 2, noise.gyro_random_walk ** 2,
                              noise.accel_noise_density ** 2, noise.accel_random_walk ** 2], 3))


def error_jacobians(R: np.ndarray, w: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F (15, 15) and G (15, 12) of the error state."""
    F = np.zeros((15, 15))
    F[TH, TH] = -skew(w)
    F[TH, BG] = -np.eye(3)
    F[VEL, TH] = -R @ skew(a)
    F[VEL, BA] = -R
    F[POS, VEL] = np.eye(3)
    G = np.zeros((15, 12))
    G[TH, 0:3] = -np.eye(3)
    G[BG, 3:6] = np.eye(3)
    G[VEL, 6:9] = -R
    G[BA, 9:12] = np.eye(3)
    return F, G


def transition(R_mid: np.ndarray, w: np.ndarray, a: np.ndarray, dt: float,
               Qc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Q_d) over one interval (module docstring)."""
    F, G = error_jacobians(R_mid, w, a)
    Fdt = F * dt
    Phi = np.eye(15) + Fdt + 0.5 * Fdt @ Fdt
    GQG = G @ Qc @ G.T
    Qd = 0.5 * dt * (Phi @ GQG @ Phi.T + GQG)
    return Phi, 0.5 * (Qd + Qd.T)


class ImuPropagator:
    """Propagates the nominal IMU state sample by sample with precomputed midpoint readings."""

    def __init__(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, noise: ImuNoise,
                 gravity: float):
        from ...inertial import midpoint_readings
        self.t = np.asarray(t_ns, np.int64)
        self.gyro, self.accel = np.asarray(gyro, float), np.asarray(accel, float)
        self.gm = midpoint_readings(self.gyro)
        self.am = midpoint_readings(self.accel)
        self.Qc = noise_matrix(noise)
        self.g = np.array([0.0, 0.0, -gravity])

    def readings_at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Linearly interpolated gyro and accel at t_ns (for intervals that end off-grid)."""
        i = int(np.clip(np.searchsorted(self.t, t_ns) - 1, 0, len(self.t) - 2))
        s = (t_ns - self.t[i]) / (self.t[i + 1] - self.t[i])
        return (1 - s) * self.gyro[i] + s * self.gyro[i + 1], (1 - s) * self.accel[i] + s * self.accel[i + 1]

    def step(self, R, v, p, b_g, b_a, t0: int, t1: int, fej_R=None):
        """Propagate from t0 to t1 (within one sample interval or across several):
        returns (R, v, p, Phi (15, 15), Q_d (15, 15))."""
        Phi_tot = np.eye(15)
        Q_tot = np.zeros((15, 15))
        q = rot_to_quat_wxyz(R)
        cuts = np.concatenate([[t0], self.t[(self.t > t0) & (self.t < t1)], [t1]])
        for a_t, b_t in zip(cuts[:-1], cuts[1:]):
            dt = (b_t - a_t) * 1e-9
            if dt <= 0:
                continue
            i = int(np.searchsorted(self.t, a_t, side="right") - 1)
            on_grid = self.t[i] == a_t and i + 1 < len(self.t) and self.t[i + 1] == b_t
            if on_grid:
                w0, w1, wm = self.gyro[i], self.gyro[i + 1], self.gm[i]
                a0, a1, am = self.accel[i], self.accel[i + 1], self.am[i]
            else:
                w0, a0 = self.readings_at(a_t)
                w1, a1 = self.readings_at(b_t)
                wm, am = 0.5 * (w0 + w1), 0.5 * (a0 + a1)
            R_before = quat_wxyz_to_rot(q)
            q, v, p = rk4_step(q, v, p, w0 - b_g, wm - b_g, w1 - b_g, a0 - b_a, am - b_a, a1 - b_a, dt, self.g)
            R_after = quat_wxyz_to_rot(q)
            R_lin = 0.5 * (R_before + R_after) if fej_R is None else fej_R
            Phi, Qd = transition(R_lin, wm - b_g, am - b_a, dt, self.Qc)
            Phi_tot = Phi @ Phi_tot
            Q_tot = Phi @ Q_tot @ Phi.T + Qd
        return quat_wxyz_to_rot(q), v, p, Phi_tot, 0.5 * (Q_tot + Q_tot.T)
