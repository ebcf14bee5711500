"""The MSCKF's error-state uncertainty in covariance form (the EKF of the paper).

The filter loop (filter.Msckf) hands every operation on the uncertainty to a state object
with this interface, so the same loop runs the EKF (:class:`CovarianceState`) and its
information form on a factor-graph window (vigraph.backends.graph_msckf.InformationState):

- ``start(P0)``: the IMU error state's prior (15 x 15);
- ``propagate(Phi, Qd)``: eq. 12, P_II <- Phi P_II Phi^T + Q_d, P_IC <- Phi P_IC;
- ``augment(J)``: eq. 14-16, a new clone c = J x_IMU (J (6, 15));
- ``marginalize_clones(positions)``: clones dropped (rows and columns of P);
- ``covariance(idx)``: P (or its block) in the EKF layout [IMU 15, 6 per clone];
- ``linear_update(H, r, cols, sigma)`` and ``vision_update(...)``: the update, returning the
  correction dx (EKF layout) for the filter to apply to its nominal state.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from .measurement import compress_information, information
from .propagation import N_IMU


class CovarianceState:
    """The EKF's covariance P over [IMU error (15), calibration states (core - 15: the
    camera-IMU time offset when estimated), clone errors (6 each)]."""

    def __init__(self, core: int = N_IMU):
        self.core = int(core)
        self.P = np.zeros((self.core, self.core))

    @property
    def dim(self) -> int:
        """Size of the error state: 15 + 6 per clone."""
        return len(self.P)

    def start(self, P0: np.ndarray) -> None:
        """Start from the core state's covariance P0 (core, core) and no clones."""
        self.P = np.array(P0, float)

    def propagate(self, Phi: np.ndarray, Qd: np.ndarray) -> None:
        """Eq. 12: the IMU block through Phi (15, 15) with the discrete noise Q_d, the
        IMU-clone cross terms through Phi."""
        P = self.P
        P[:N_IMU, :N_IMU] = Phi @ P[:N_IMU, :N_IMU] @ Phi.T + Qd
        P[:N_IMU, N_IMU:] = Phi @ P[:N_IMU, N_IMU:]
        P[N_IMU:, :N_IMU] = P[:N_IMU, N_IMU:].T
        self.P = 0.5 * (P + P.T)

    def augment(self, J_imu: np.ndarray) -> None:
        """Eq. 14-16: append a clone c = J_imu x_core (J_imu (6, core): the IMU error and, when
        estimated, the time offset)."""
        J = np.zeros((6, self.dim))
        J[:, :J_imu.shape[1]] = J_imu
        P = self.P
        PJ = P @ J.T
        self.P = np.block([[P, PJ], [PJ.T, J @ PJ]])

    def marginalize_clones(self, positions: list[int]) -> None:
        """Drop the clones at ``positions`` (their rows and columns)."""
        keep = np.ones(self.dim, bool)
        for k in positions:
            keep[self.core + 6 * k:self.core + 6 * k + 6] = False
        self.P = self.P[np.ix_(keep, keep)]

    def covariance(self, idx=None) -> np.ndarray:
        """P, or its block on ``idx`` (a slice or an index array)."""
        if idx is None:
            return self.P
        if isinstance(idx, slice):
            return self.P[idx, idx]
        return self.P[np.ix_(idx, idx)]

    def linear_update(self, H: np.ndarray, r: np.ndarray, cols: np.ndarray | None, sigma: float) -> np.ndarray:
        """Joseph form (eq. 31-33), P <- (I - K H) P (I - K H)^T + K R K^T, expanded as
        P - K H P - (K H P)^T + K S K^T (the same expression, without the d x d products with
        I - K H), for H dx = r with noise ``sigma``. ``cols``: the state columns H covers (the
        rest of H is zero; None = all). Returns the correction dx = K r."""
        P = self.P
        PHt = P @ H.T if cols is None else P[:, cols] @ H.T
        S = (H @ PHt if cols is None else H @ PHt[cols]) + sigma ** 2 * np.eye(len(r))
        K = cho_solve(cho_factor(S, check_finite=False), PHt.T, check_finite=False).T  # S is SPD
        KHP = K @ PHt.T
        P = P - KHP - KHP.T + (K @ S) @ K.T
        self.P = 0.5 * (P + P.T)
        return K @ r

    def vision_update(self, r, Hc, Hf, r0, W, cl, mask, sigma: float) -> np.ndarray:
        """The update with the gated features (measurement.py's arrays): their projected
        information (eq. 25-30), compressed, and the Joseph-form update on the clones seen."""
        n_clones = (self.dim - self.core) // 6
        Lam, eta = information(Hc, W, r0, cl, mask, n_clones)
        Hs, rr = compress_information(Lam, eta)
        used = np.flatnonzero(np.any(Hs != 0, axis=0))  # the clones seen (IMU columns are zero)
        return self.linear_update(Hs[:, used], rr, self.core + used, sigma)
