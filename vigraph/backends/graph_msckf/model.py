"""``graph_msckf.factors: msckf`` - the EKF's own models on a factor-graph window (numpy only).

The MSCKF's loop (vigraph.backends.msckf.Msckf: propagation, augmentation, triggers, gate,
ZUPT) runs unchanged; its uncertainty is :class:`InformationState`, the square-root
information of the linear factors instead of the covariance matrix: the propagation factor
||dx_k+1 - Phi dx_k||^2_(Q_d^-1), the seed as a prior, and per feature the stacked observations
||H_X dx + H_f dp_f - r||^2 / s^2 with the landmark eliminated (QR: the square root of the Schur
complement). Started from the same InitResult and linearised at the same points as the EKF, it
gives the EKF's estimates and covariances (tests/test_graph_msckf.py; docs/graph_msckf.md).
"""

from __future__ import annotations

import numpy as np

from ...config import MsckfConfig
from ..base import BackendInput, BackendOutput
from ..msckf.filter import run_filter
from ..msckf.propagation import N_IMU, POS, TH
from .info_window import InfoWindow

POSE_ROWS = np.r_[TH, POS]        # [dtheta, dp] in the IMU error state
REST_ROWS = np.r_[3:12]           # [db_g, dv, db_a]


# A process noise with a zero block (a random walk stated as 0: that bias constant) has no
# information form; its eigenvalues are floored at this share of its largest, a walk a million
# times slower than the other noises' sigmas: constant for any recording, and invertible.
PROCESS_NOISE_FLOOR = 1e-12


def process_noise_root(Qd: np.ndarray) -> np.ndarray:
    """A square root L of the process noise, L L^T = Qd: its Cholesky factor, or when Qd is
    singular V sqrt(max(lambda, PROCESS_NOISE_FLOOR lambda_max)) from its eigendecomposition."""
    Q = 0.5 * (Qd + Qd.T)
    try:
        return np.linalg.cholesky(Q)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(Q)
        return V * np.sqrt(np.maximum(lam, PROCESS_NOISE_FLOOR * max(lam[-1], 1e-300)))


class InformationState:
    """The filter's uncertainty as a factor-graph window (the state interface of
    vigraph.backends.msckf.state).

    Variables: ("x", k) the IMU error state at the newest frame (15), ("c", cid) each older
    camera clone (6). The newest clone is the EKF's deterministic copy c = J x_pose of the IMU
    pose: it is no variable of its own until the next propagation, when the change of variables
    dx_pose = J^-1 dc turns the IMU pose into it; until then a factor on it acts on the IMU state
    through J. The covariance the gate and the outputs read is the window's R^-1 R^-T mapped to
    the EKF's layout (IMU 15, then 6 per clone)."""

    def __init__(self):
        self.win = InfoWindow()
        self.cids: list[int] = []   # the clones' window ids, oldest first (the EKF's order)
        self._next = 0
        self._k = 0
        self._tied = None       # id of the clone that is still a function of the IMU pose
        self._J = None          # its d(clone)/d(IMU error) (6, 15)
        self.fids: list[int] = []  # the SLAM features' window ids (the EKF's order)

    @property
    def core(self) -> int:
        """Where the clones start in the EKF layout: the IMU's 15, then 3 per SLAM feature."""
        return N_IMU + 3 * len(self.fids)

    @property
    def dim(self) -> int:
        """Size of the EKF-layout error state: 15 + 3 per SLAM feature + 6 per clone."""
        return self.core + 6 * len(self.cids)

    def start(self, P0: np.ndarray) -> None:
        """The seed as a prior ||Lp^-1 dx||^2 on the first IMU error state (Lp Lp^T = P0)."""
        self.win, self.cids, self._next, self._k, self._tied, self._J = InfoWindow(), [], 0, 0, None, None
        self.fids = []
        self.win.add_variable(("x", 0), N_IMU)
        Lp = np.linalg.cholesky(0.5 * (P0 + P0.T))
        self.win.add_jacobian([("x", 0)], np.linalg.inv(Lp), np.zeros(N_IMU))

    # -- the EKF-layout covariance ------------------------------------------------------------
    def _map(self) -> np.ndarray:
        """M with dx_EKF = M dx_window."""
        n_w = self.win.n
        M = np.zeros((self.dim, n_w))
        M[:N_IMU] = self._rows(("x", self._k), n_w)
        for k, fid in enumerate(self.fids):
            M[N_IMU + 3 * k:N_IMU + 3 * k + 3] = self._rows(("f", fid), n_w)
        for k, cid in enumerate(self.cids):
            o = self.core + 6 * k
            if cid == self._tied:
                M[o:o + 6] = self._J @ M[:N_IMU]
            else:
                M[o:o + 6] = self._rows(("c", cid), n_w)
        return M

    def _rows(self, key, n_w) -> np.ndarray:
        idx = self.win.index([key])
        E = np.zeros((len(idx), n_w))
        E[np.arange(len(idx)), idx] = 1.0
        return E

    def covariance(self, idx=None) -> np.ndarray:
        """The covariance in the EKF layout (or its block on ``idx``, a slice or index array)."""
        M = self._map()
        P = M @ self.win.covariance() @ M.T
        if idx is None:
            return P
        if isinstance(idx, slice):
            return P[idx, idx]
        return P[np.ix_(idx, idx)]

    # -- propagation and augmentation ----------------------------------------------------------
    def propagate(self, Phi: np.ndarray, Qd: np.ndarray) -> None:
        """The propagation factor ||dx_k+1 - Phi dx_k||^2 over Q_d (whitened by Q_d's Cholesky
        factor); the previous IMU state (or, after an augmentation, its velocity and biases:
        its pose became the clone) marginalised."""
        k, w = self._k, self.win
        xk, xn = ("x", k), ("x", k + 1)
        T = np.eye(N_IMU)
        prev = [xk]
        if self._tied is not None:
            # the tied clone becomes a variable: dx_k = T [dc; d(b_g, v, b_a)]
            Jp = self._J[:, POSE_ROWS]
            T = np.zeros((N_IMU, N_IMU))
            T[np.ix_(POSE_ROWS, np.arange(6))] = np.linalg.inv(Jp)
            T[np.ix_(REST_ROWS, np.arange(6, 15))] = np.eye(9)
            w.substitute(xk, T, [("c", self._tied), ("r", k)], [6, 9])
            prev = [("c", self._tied), ("r", k)]
            self._tied = None
        w.add_variable(xn, N_IMU)
        Lq = process_noise_root(Qd)
        w.add_jacobian(prev + [xn], np.linalg.solve(Lq, np.hstack([-Phi @ T, np.eye(N_IMU)])),
                       np.zeros(N_IMU))
        w.marginalize([key for key in prev if key[0] != "c"])
        self._k = k + 1

    def augment(self, J_imu: np.ndarray) -> None:
        """A new clone c = J_imu x_IMU, tied to the IMU state until the next propagation."""
        if self._tied is not None:
            raise RuntimeError("two clones tied to one IMU state")
        self._tied, self._J = self._next, J_imu[:, :N_IMU]  # the landmarks' columns are zero
        self.cids.append(self._next)
        self._next += 1

    def marginalize_clones(self, positions: list[int]) -> None:
        """Marginalise the clones at ``positions`` (a tied one is a function of the IMU state:
        nothing to marginalise)."""
        gone = [self.cids[k] for k in positions]
        if self._tied in gone:
            self._tied = None
        self.win.marginalize([("c", cid) for cid in gone])
        self.cids = [c for k, c in enumerate(self.cids) if k not in set(positions)]

    # -- updates: add the linear factor, solve, move the estimate -------------------------------
    def linear_update(self, H: np.ndarray, r: np.ndarray, cols: np.ndarray | None, sigma: float) -> np.ndarray:
        """H dx_EKF = r (noise ``sigma``; ``cols`` the columns H covers) as a factor on the
        window, solved: returns the window's solution in the EKF layout (the correction)."""
        He = np.zeros((len(r), self.dim))
        if cols is None:
            He[:] = H
        else:
            He[:, cols] = H
        M = self._map()
        self.win.add_jacobian(list(self.win.keys), He @ M, r, sigma)
        return self._solution(M)

    def add_landmark(self, H1: np.ndarray, cols: np.ndarray, R1: np.ndarray, r1: np.ndarray,
                     sigma: float) -> np.ndarray:
        """A SLAM feature as a new window variable ("f", id) with the delayed initialisation's
        factor ||H1 dx + R1 df - r1||^2 / s^2 (``cols``: H1's EKF-layout columns), solved:
        returns the correction in the EKF layout with the feature (the covariance form's
        Cov(f), Cov(f, x) are this factor's marginals)."""
        He = np.zeros((3, self.dim))
        He[:, cols] = H1
        A = He @ self._map()
        fid = self._next
        self._next += 1
        self.win.add_variable(("f", fid), 3)
        self.fids.append(fid)
        self.win.add_jacobian(list(self.win.keys), np.hstack([A, R1]), r1, sigma)
        return self._solution(self._map())

    def remove_landmarks(self, starts: list[int]) -> None:
        """Marginalise the SLAM features whose EKF-layout states start at ``starts``."""
        gone = [self.fids[(i - N_IMU) // 3] for i in starts]
        self.win.marginalize([("f", fid) for fid in gone])
        self.fids = [f for f in self.fids if f not in set(gone)]

    def drift_landmarks(self, starts: list[int], sigmas: np.ndarray) -> None:
        """The SLAM features at ``starts`` random-walk by ``sigmas`` [m]: each becomes a new
        variable f' with the factor ||f' - f||^2 / sigma^2 and the old one is marginalised
        (the covariance form's P_ff += sigma^2 I)."""
        factors, gone = [], []
        for i, s in zip(starts, sigmas):
            k = (i - N_IMU) // 3
            old, new = ("f", self.fids[k]), ("f", self._next)
            self._next += 1
            self.win.add_variable(new, 3)
            factors.append(([old, new], np.hstack([-np.eye(3), np.eye(3)]) / float(s), np.zeros(3)))
            gone.append(old)
            self.fids[k] = new[1]
        self.win.add_jacobians(factors)  # one re-triangularisation and one marginalisation
        self.win.marginalize(gone)

    def vision_update(self, r, Hc, Hf, r0, W, cl, mask, sigma: float, extra=None, intr=None) -> np.ndarray:
        """Each gated feature's observations ||H_X dx + H_f dp_f - r||^2 / s^2 with its landmark
        eliminated: QR with the landmark's 3 columns first (GTSAM's elimination of a landmark;
        the rows left are the Schur complement's square root - and the MSCKF's A^T [H_X r],
        eq. 25-26, since A spans the left null space of H_f), and the ``extra`` rows (H, r,
        EKF-layout columns) as one more factor; the window solved once. The cameras' intrinsics
        (``intr``) are not variables of this window: the calibration passes that estimate them
        are MSCKFs in covariance form (pipeline.calibrate_intrinsics)."""
        if intr is not None:
            raise ValueError("the information form holds no intrinsics: estimate them in the covariance form")
        M = self._map()
        rows, rhs = [], []
        for t_i in range(len(cl)):
            obs = np.flatnonzero(mask[t_i])
            Hx = np.zeros((2 * len(obs), self.dim))
            for j, m in enumerate(obs):
                o = self.core + 6 * cl[t_i, m]
                Hx[2 * j:2 * j + 2, o:o + 6] = Hc[t_i, m]
            Rq = np.linalg.qr(np.column_stack([Hf[t_i, obs].reshape(-1, 3), Hx @ M,
                                               r[t_i, obs].reshape(-1)]) / sigma, mode="r")
            rows.append(Rq[3:, 3:-1])
            rhs.append(Rq[3:, -1])
        if extra is not None:
            He, re, ce = extra
            Hx = np.zeros((len(re), self.dim))
            Hx[:, ce] = He
            rows.append(Hx @ M / sigma)
            rhs.append(re / sigma)
        self.win.add_jacobian(list(self.win.keys), np.vstack(rows), np.concatenate(rhs))
        return self._solution(M)

    def _solution(self, M: np.ndarray) -> np.ndarray:
        delta = self.win.solve()
        return M @ np.concatenate([delta[k] for k in self.win.keys])


def run_model(inp: BackendInput, cfg: MsckfConfig) -> BackendOutput:
    """The MSCKF's loop with the information-form state (settings ``cfg``: the msckf section)."""
    return run_filter(inp, cfg, InformationState())
