"""The MSCKF's error-state uncertainty in covariance form (the EKF of the paper).

The filter loop (filter.Msckf) hands every operation on the uncertainty to a state object
with this interface, so the same loop runs the EKF (:class:`CovarianceState`) and its
information form on a factor-graph window (vigraph.backends.graph_msckf.InformationState):

- ``start(P0)``: the IMU error state's prior (15 x 15);
- ``propagate(Phi, Qd)``: eq. 12, P_II <- Phi P_II Phi^T + Q_d, P_IC <- Phi P_IC;
- ``augment(J)``: eq. 14-16, a new clone c = J x_IMU (J (6, 15));
- ``marginalize_clones(positions)``: clones dropped (rows and columns of P);
- ``add_landmark(H1, cols, R1, r1, sigma)`` / ``remove_landmarks(starts)``: a SLAM feature's 3
  error states in the core, after the IMU (and time offset), before the clones (the hybrid
  filter); add_landmark returns the correction like the updates;
- ``covariance(idx)``: P (or its block) in the EKF layout [IMU 15, 6 per clone];
- ``linear_update(H, r, cols, sigma)`` and ``vision_update(..., extra)``: the update (the
  MSCKF features with, optionally, extra linear rows: the SLAM features' of the same frame),
  returning the correction dx (EKF layout) for the filter to apply to its nominal state.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.blas import dtrsm
from scipy.linalg.lapack import dtrtrs

from .measurement import compress_information, information, intrinsics_information
from .propagation import N_IMU


class CovarianceState:
    """The EKF's covariance P over [IMU error (15), calibration states (core - 15: the
    camera-IMU time offset when estimated), clone errors (6 each)]."""

    def __init__(self, core: int = N_IMU):
        self.core = int(core)
        self.P = np.zeros((self.core, self.core))
        # states the updates consider but never correct (a Schmidt-Kalman filter; None = all
        # corrected): a slice of the core, e.g. extrinsics a first pass estimated (filter.py)
        self.consider: slice | None = None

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
        B = Phi @ P[:N_IMU, :N_IMU] @ Phi.T + Qd
        P[:N_IMU, :N_IMU] = 0.5 * (B + B.T)
        P[:N_IMU, N_IMU:] = Phi @ P[:N_IMU, N_IMU:]
        P[N_IMU:, :N_IMU] = P[:N_IMU, N_IMU:].T  # the rest is untouched: P stays exactly symmetric

    def augment(self, J_imu: np.ndarray) -> None:
        """Eq. 14-16: append a clone c = J_imu x_core (J_imu (6, core): the IMU error and, when
        estimated, the time offset)."""
        n, k = self.dim, J_imu.shape[1]
        PJ = self.P[:, :k] @ J_imu.T                       # P J^T (J is zero past the core's first k)
        P = np.empty((n + 6, n + 6))
        P[:n, :n], P[:n, n:], P[n:, :n] = self.P, PJ, PJ.T
        C = J_imu @ PJ[:k]
        P[n:, n:] = 0.5 * (C + C.T)
        self.P = P

    def marginalize_clones(self, positions: list[int]) -> None:
        """Drop the clones at ``positions`` (their rows and columns)."""
        keep = np.ones(self.dim, bool)
        for k in positions:
            keep[self.core + 6 * k:self.core + 6 * k + 6] = False
        self.P = self.P[np.ix_(keep, keep)]

    def add_landmark(self, H1: np.ndarray, cols: np.ndarray, R1: np.ndarray, r1: np.ndarray,
                     sigma: float) -> np.ndarray:
        """A SLAM feature's 3 error states inserted after the core (before the clones) from its
        delayed initialisation H1 dx + R1 df = r1 + n1 (filter._promote: H1 = Q1^T H_X (3, k) on
        the state columns ``cols``, R1 (3, 3) from the QR of H_f, noise ``sigma`` per row): the
        feature moves by R1^-1 r1, Cov(f) = R1^-1 (H1 P H1^T + s^2 I) R1^-T,
        Cov(f, x) = -R1^-1 H1 P; the core grows by 3. Returns the correction (EKF layout, the
        new dimension: only the feature's part is non-zero)."""
        R1inv = np.linalg.inv(R1)
        H1P = H1 @ self.P[cols, :]  # (3, dim)
        P_ff = R1inv @ (H1P[:, cols] @ H1.T + sigma ** 2 * np.eye(3)) @ R1inv.T
        P_fx = -R1inv @ H1P
        n, c = self.dim, self.core
        P = np.empty((n + 3, n + 3))
        P[:c, :c], P[:c, c + 3:] = self.P[:c, :c], self.P[:c, c:]
        P[c + 3:, :c], P[c + 3:, c + 3:] = self.P[c:, :c], self.P[c:, c:]
        P[c:c + 3, :c], P[c:c + 3, c + 3:] = P_fx[:, :c], P_fx[:, c:]
        P[:c, c:c + 3], P[c + 3:, c:c + 3] = P_fx[:, :c].T, P_fx[:, c:].T
        P[c:c + 3, c:c + 3] = 0.5 * (P_ff + P_ff.T)
        self.P = P
        self.core = c + 3
        dx = np.zeros(n + 3)
        dx[c:c + 3] = R1inv @ r1
        return dx

    def remove_landmarks(self, starts: list[int]) -> None:
        """Marginalise the SLAM features whose error states start at ``starts`` (indices into
        the state, inside the core): their rows and columns dropped, the core shrinks."""
        keep = np.ones(self.dim, bool)
        for i in starts:
            keep[i:i + 3] = False
        self.P = self.P[np.ix_(keep, keep)]
        self.core -= 3 * len(starts)

    def drift_landmarks(self, starts: list[int], sigmas: np.ndarray) -> None:
        """The SLAM features at ``starts`` random-walk by ``sigmas`` [m] (1 sigma, each axis)
        since the last frame: P_ff += sigma^2 I for each (docs/hybrid_msckf.md, "The tracks'
        drift")."""
        d = (np.asarray(starts, int)[:, None] + np.arange(3)).ravel()
        self.P[d, d] += np.repeat(np.asarray(sigmas, float) ** 2, 3)

    def covariance(self, idx=None) -> np.ndarray:
        """P, or its block on ``idx`` (a slice or an index array)."""
        if idx is None:
            return self.P
        if isinstance(idx, slice):
            return self.P[idx, idx]
        return self.P[np.ix_(idx, idx)]

    def linear_update(self, H: np.ndarray, r: np.ndarray, cols: np.ndarray | None, sigma: float) -> np.ndarray:
        """The EKF update for H dx = r with noise ``sigma``: K = P H^T S^-1, P <- P - K H P (as
        OpenVINS; with the optimal gain it equals the Joseph form of eq. 31-33,
        (I - K H) P (I - K H)^T + K R K^T, at a third of its products - it was measured: 9.8 s
        against 8.3 s on the peer set with 50 SLAM features). Computed through S = L L^T:
        X = L^-1 (P H^T)^T, K H P = X^T X (a symmetric rank-m product: exactly symmetric, half a
        general product) and dx = K r = X^T L^-1 r. ``cols``: the state columns H covers (the
        rest of H is zero; None = all). Returns the correction dx.

        With ``consider`` states c, their gain is 0 (Schmidt): K_s = D K, D zero on c. The
        Joseph form with that gain, (I - K_s H) P (I - K_s H)^T + K_s R K_s^T =
        P - D M - M D + D M D (M = K H P = X^T X), is P - M except on the block (c, c), which
        keeps P_cc; and dx_c = 0. The other states' update is the optimal one, with the
        considered states' uncertainty in S."""
        P = self.P
        PHt = P @ H.T if cols is None else P[:, cols] @ H.T
        S = (H @ PHt if cols is None else H @ PHt[cols]) + sigma ** 2 * np.eye(len(r))
        # L^T is L in BLAS's column-major layout: the solves below copy nothing (scipy's
        # solve_triangular copied L each call, 30 us of a 3 x 3 one's 33)
        Lt = np.linalg.cholesky(S).T  # S is SPD
        X = dtrsm(1.0, Lt, PHt.T, side=0, lower=0, trans_a=1)
        dx = X.T @ dtrtrs(Lt, r, lower=0, trans=1)[0]
        if self.consider is None:
            P -= X.T @ X
            return dx
        M = X.T @ X
        c = self.consider
        M[c, c] = 0.0
        P -= M
        dx[c] = 0.0
        return dx

    def vision_update(self, r, Hc, Hf, r0, W, cl, mask, sigma: float, extra=None, intr=None) -> np.ndarray:
        """The update with the gated features (measurement.py's arrays): their projected
        information (eq. 25-30), compressed, and the EKF update (linear_update) on the clones
        seen; ``extra`` rows (H, r, state columns; noise ``sigma``) stacked onto the compressed
        ones (the SLAM features' of the same frame); ``intr``: (H_I (T, M, 2, d), Q, the d state
        columns) the cameras' intrinsics in the measurement (measurement.intrinsics_information)."""
        n_clones = (self.dim - self.core) // 6
        Lam, eta = information(Hc, W, r0, cl, mask, n_clones)
        state_cols = self.core + np.arange(6 * n_clones)
        if intr is not None:
            HI, Q, icols = intr
            Lam, eta = intrinsics_information(Lam, eta, Hc, W, r0, cl, mask, n_clones, HI, Q)
            state_cols = np.r_[state_cols, icols]
        Hs, rr = compress_information(Lam, eta)
        used = np.flatnonzero(np.any(Hs != 0, axis=0))  # the clones seen (IMU columns are zero)
        H, rr, cols = Hs[:, used], rr, state_cols[used]
        if extra is not None:
            He, re, ce = extra
            allc = np.union1d(cols, ce)
            Hj = np.zeros((len(rr) + len(re), len(allc)))
            Hj[:len(rr), np.searchsorted(allc, cols)] = H
            Hj[len(rr):, np.searchsorted(allc, ce)] = He
            H, rr, cols = Hj, np.r_[rr, re], allc
        return self.linear_update(H, rr, cols, sigma)
