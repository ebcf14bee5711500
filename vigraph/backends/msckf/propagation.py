"""MSCKF propagation (Mourikis & Roumeliotis 2007, section 3.2, eq. 7-13), numpy only.

IMU state (eq. 1): rotation R = R_W_B, gyro bias b_g, velocity v_W, accel bias b_a, position
p_W. Error state (eq. 3, 15 dof) [dtheta, db_g, dv, db_a, dp] with the rotation error a
WORLD-frame (left) perturbation R = Exp(dtheta) R_hat (the paper's quaternion error, expressed in
the global frame as in MSCKF 2.0: the unobservable yaw is then the constant direction e_z,
which first-estimates Jacobians keep unobservable). Earth rotation (omega_G of eq. 7-9) is
neglected (off; EuRoC-scale runs).

Nominal state: the exact-on-SO(3) preintegration of vigraph.init between camera frames
(4th-order Magnus rotation steps, Simpson's rule for the integrals, midpoint readings from the
cubic through the neighbouring samples: 4th-order like RK4), biases constant.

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

from ...geometry import skew
from ...init.preintegration import preintegrate
from ...types import ImuNoise, ImuSamples

TH, BG, VEL, BA, POS = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15))
N_IMU = 15


def noise_matrix(noise: ImuNoise) -> np.ndarray:
    """Q_c (12, 12) for n = [n_g, n_wg, n_a, n_wa]."""
    return np.diag(np.repeat([noise.gyro_noise_density ** 2, noise.gyro_random_walk ** 2,
                              noise.accel_noise_density ** 2, noise.accel_random_walk ** 2], 3))


def error_jacobians(R: np.ndarray, w: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F (15, 15) and G (15, 12) of the error state."""
    F = np.zeros((15, 15))
    F[TH, BG] = -R
    F[VEL, TH] = -skew(R @ a)
    F[VEL, BA] = -R
    F[POS, VEL] = np.eye(3)
    G = np.zeros((15, 12))
    G[TH, 0:3] = -R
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
    """Propagates the nominal IMU state between camera frames with the window preintegration
    of vigraph.init (4th-order Magnus rotation steps, Simpson integrals), and the error
    covariance through the product of the per-sample transitions."""

    def __init__(self, imu: ImuSamples, noise: ImuNoise, gravity: float):
        self.imu = imu
        self.Qc = noise_matrix(noise)
        self.g = np.array([0.0, 0.0, -gravity])

    def step(self, R, v, p, b_g, b_a, t0: int, t1: int, fe=None):
        """Propagate from t0 to t1: returns (R, v, p, Phi (15, 15), Q_d (15, 15)).

        With b_a removed: R1 = R0 dR, v1 = v0 + g dt + R0 (V - VM b_a),
        p1 = p0 + v0 dt + g dt^2 / 2 + R0 (S - M b_a); Phi and Q_d per sample interval at its
        midpoint attitude. First-estimates Jacobians (``fe`` = (v, p) propagated, before any
        update, at t0; Li & Mourikis 2012): the attitude couplings become
        Phi[v, th] = -[v1 - v_fe - g dt]x, Phi[p, th] = -[p1 - p_fe - v_fe dt - g dt^2 / 2]x,
        so that Phi maps the unobservable directions at the first estimates onto the next."""
        pre = preintegrate(self.imu, np.array([t0, t1], dtype=np.int64), b_g)
        dt = pre.dt[1]
        R1 = R @ pre.R[1]
        v1 = v + self.g * dt + R @ (pre.V[1] - pre.VM[1] @ b_a)
        p1 = p + v * dt + 0.5 * self.g * dt * dt + R @ (pre.S[1] - pre.M[1] @ b_a)
        Phi_tot = np.eye(15)
        Q_tot = np.zeros((15, 15))
        for k in range(len(pre.h)):
            Phi, Qd = transition(R @ pre.mid_R[k], pre.mid_w[k], pre.mid_a[k] - b_a, pre.h[k], self.Qc)
            Phi_tot = Phi @ Phi_tot
            Q_tot = Phi @ Q_tot @ Phi.T + Qd
        if fe is not None:
            v_fe, p_fe = fe
            Phi_tot[VEL, TH] = -skew(v1 - v_fe - self.g * dt)
            Phi_tot[POS, TH] = -skew(p1 - p_fe - v_fe * dt - 0.5 * self.g * dt * dt)
        return R1, v1, p1, Phi_tot, 0.5 * (Q_tot + Q_tot.T)
