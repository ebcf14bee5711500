"""The linear system Gamma x = beta of Martinelli's closed form (RR-7530 section 7, IROS 2011
eq. 12-17), extended to a camera offset from the IMU, and its per-feature elimination.

Unknowns: the feature positions F0^i in B0 and theta = [V0, g_B0, b_A] (b_A optional). A
feature seen from frame k at unit bearing b (camera frame) satisfies

    p_C = R_C_B (R_k^T (F0 - P_k) - p_B_C),   P_k = dt_k V0 + dt_k^2/2 g + S_k - M_k b_A,

and p_C parallel to b. With u1, u2 two unit vectors orthogonal to b, the two equations
u^T p_C = 0 are LINEAR in the unknowns (the form F_x = y1 F_z, F_y = y2 F_z of the paper,
written so that it also holds for fisheye rays beyond 90 degrees). With Q_k = R_C_B R_k^T and
a = Q_k^T u:

    a^T F0 - dt a^T V0 - dt^2/2 a^T g + (M_k^T a)^T b_A = a^T S_k + u^T R_C_B p_B_C.

The raw residual u^T p_C is a distance (it grows with depth); each row is weighted by
1 / (sigma_angle |p_C|), which makes it the angular error over its sigma, so near and far
features count by their information.

Elimination (the efficiency item): each feature's unknowns F0^i appear only in its own rows,
J_i F0^i + H_i theta = r_i. With A_i = J_i^T W J_i, B_i = J_i^T W H_i, c_i = J_i^T W r_i the
reduced normal equations are the Schur complement

    (sum_rows H^T W H - sum_i B_i^T A_i^-1 B_i) theta = sum_rows H^T W r - sum_i B_i^T A_i^-1 c_i

and F0^i = A_i^-1 (c_i - B_i theta). Everything is batched over features (3x3 blocks), so a
solve costs O(N_f n_obs) and the dense Gamma is never formed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..arrays import kernel_array
from ..geometry import skew, tangent_basis
from .preintegration import Preintegrated, at_rows
from .window import Window

# A feature whose normal block has (min / max eigenvalue) below this has (nearly) parallel
# rays: its depth is not determined, it is dropped.
FEATURE_BLOCK_TOL = 1e-10
# Relative ridge on the 3x3 feature blocks (RIDGE x their trace + 1e-300 on the diagonal, in
# kernels.py): only keeps an exactly singular block, a feature that lost its parallax
# mid-iteration, invertible.
RIDGE = 1e-15


@dataclass(frozen=True, eq=False)
class Rows:
    """Two equations per observation: J (2m, 3) on F0 of the row's feature, H (2m, 9) on
    [V0, g, b_A], rhs (2m,); U (m, 2, 3) the tangent vectors; Q (n, 3, 3) = R_C_B R_k^T."""

    J: np.ndarray
    H: np.ndarray
    rhs: np.ndarray
    U: np.ndarray
    Q: np.ndarray


def build_rows(win: Window, pre: Preintegrated, U: np.ndarray | None = None) -> Rows:
    """The bearing equations of the window for the preintegration ``pre``: u^T p_C = 0 for
    each direction u in U (m, c, 3) (default: the two tangents of each bearing); row r of
    observation i is row c * i + j."""
    from .kernels import bearing_rows  # numba: compiled (or loaded) at the first window
    R_CB = win.T_B_C[:3, :3].T
    U = tangent_basis(win.bearing) if U is None else U  # (m, c, 3)
    rs = at_rows(win, pre)
    if rs is None:
        Q, at, dt, S, M = R_CB @ np.swapaxes(pre.R, 1, 2), win.obs_frame, pre.dt, pre.S, pre.M  # Q (n, 3, 3)
    else:  # a rolling shutter: each observation at its row's time
        Q, at, dt, S, M = R_CB @ np.swapaxes(rs.R, 1, 2), np.arange(len(U)), rs.dt, rs.S, rs.M
    c = kernel_array
    J, H, rhs = bearing_rows(c(U), c(Q), c(at, np.int64), c(dt), c(S), c(M), c(R_CB @ win.T_B_C[:3, 3]))
    if win.obs_center is not None:  # a rig's camera: u'^T (p_C0 - c_k) = 0 (window.py)
        rhs = rhs + np.einsum("mcj,mj->mc", U, win.obs_center).reshape(-1)
    return Rows(J, H, rhs, U, Q)


def ratio_rows(win: Window, pre: Preintegrated, p: int, b_a_held: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """The dense rows of the ratio solve (docs/closed_form.md, "Bias of the algebraic
    residual") over x~ = [F0 (3 N_f), theta[:p], 1]: T (m, 2, 3 N_f + p + 1) the two tangent
    rows u^T p_C of each observation, D (m, 3 N_f + p + 1) its bearing row b^T p_C (the depth
    along the measured ray). With p = 6, b_A is held at ``b_a_held`` (moved to the constant)."""
    U = np.concatenate([tangent_basis(win.bearing), win.bearing[:, None, :]], axis=1)
    rows = build_rows(win, pre, U)
    m, nf = len(win.bearing), win.n_features
    rhs = rows.rhs if p == 9 or b_a_held is None else rows.rhs - rows.H[:, 6:9] @ b_a_held
    A = np.zeros((3 * m, 3 * nf + p + 1))
    f = np.repeat(win.obs_feature, 3)
    A[np.arange(3 * m)[:, None], 3 * f[:, None] + np.arange(3)] = rows.J
    A[:, 3 * nf:3 * nf + p] = rows.H[:, :p]
    A[:, -1] = -rhs
    A = A.reshape(m, 3, -1)
    return A[:, :2], A[:, 2]


def frame_positions(pre: Preintegrated, theta: np.ndarray) -> np.ndarray:
    """P_k (n, 3) = dt_k V0 + dt_k^2/2 g + S_k - M_k b_A: the frames' positions in B0 for
    theta = [V0, g, b_A]."""
    return (pre.dt[:, None] * theta[0:3] + 0.5 * pre.dt[:, None] ** 2 * theta[3:6] + pre.S
            - pre.M @ theta[6:9])


def observation_poses(win: Window, pre: Preintegrated, theta: np.ndarray):
    """(P (q, 3), R (q, 3, 3), index (m,)): the body's positions and rotations in B0 the
    observations are seen from, for theta = [V0, g, b_A], and each observation's row in them:
    the frames' (q = n, index the observation's frame) or, with a rolling shutter, each
    observation's own at its row's time (q = m, preintegration.at_rows)."""
    rs = at_rows(win, pre)
    if rs is None:
        return frame_positions(pre, theta), pre.R, win.obs_frame
    P = rs.dt[:, None] * theta[0:3] + 0.5 * rs.dt[:, None] ** 2 * theta[3:6] + rs.S - rs.M @ theta[6:9]
    return P, rs.R, np.arange(len(rs.dt))


def camera_points(win: Window, pre: Preintegrated, F0: np.ndarray, theta: np.ndarray,
                  centred: bool = True) -> np.ndarray:
    """p_C (m, 3) of every observation for the given unknowns (theta = [V0, g, b_A]): on a rig
    the point from its own camera's centre, p_C0 - c_k, in the first camera's axes (window.py);
    ``centred`` False: p_C0 itself."""
    P, R, k = observation_poses(win, pre, theta)
    R_CB = win.T_B_C[:3, :3].T
    d = F0[win.obs_feature] - P[k]
    p = (d[:, None, :] @ R[k])[:, 0] @ R_CB.T - R_CB @ win.T_B_C[:3, 3]
    return p - win.obs_center if centred and win.obs_center is not None else p


@dataclass(frozen=True, eq=False)
class Reduced:
    """Reduced normal equations N theta = n (over the chosen columns) and what back-substitution
    needs: Ainv (N_f, 3, 3), B (N_f, 3, p), c (N_f, 3); the rows J, H and their weights w (the
    weighted rows Jw, Hw made when asked: only the covariance does, once a solve)."""

    N: np.ndarray
    n: np.ndarray
    Ainv: np.ndarray
    B: np.ndarray
    c: np.ndarray
    J: np.ndarray
    H: np.ndarray
    w: np.ndarray

    @property
    def Jw(self) -> np.ndarray:
        """J with each row weighted."""
        return self.J * self.w[:, None]

    @property
    def Hw(self) -> np.ndarray:
        """H with each row weighted."""
        return self.H * self.w[:, None]

    def features(self, theta: np.ndarray) -> np.ndarray:
        """F0 (N_f, 3) = A^-1 (c - B theta)."""
        return (self.Ainv @ (self.c - self.B @ theta)[:, :, None])[:, :, 0]


def row_starts(win: Window) -> np.ndarray:
    """First row of each feature's equations (two rows per observation)."""
    return 2 * win.feature_starts


def feature_blocks(J: np.ndarray, w: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Each feature's 3x3 block J_f^T W J_f of the weighted normal equations (rows of J weighted by
    w, features starting at ``starts``)."""
    Jw = J * w[:, None]
    return feature_grams(Jw, starts)


def feature_grams(X: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(N_f, q, q): X_f^T X_f for the rows of each feature (X (R, q), feature f's rows from
    starts[f] to the next start), as one batched product over the features' rows zero-padded
    to the longest (zero rows add nothing; ~5x faster than summing per-row outer products)."""
    R = len(X)
    counts = np.diff(np.append(starts, R))
    feat = np.repeat(np.arange(len(starts)), counts)
    P = np.zeros((len(starts), int(counts.max(initial=0)), X.shape[1]))
    P[feat, np.arange(R) - starts[feat]] = X
    return np.swapaxes(P, 1, 2) @ P


def degenerate_features(J: np.ndarray, w: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Boolean (N_f,): features whose depth is not determined (parallel rays)."""
    ev = np.linalg.eigvalsh(feature_blocks(J, w, starts))
    return ev[:, 0] <= FEATURE_BLOCK_TOL * np.maximum(ev[:, -1], 1e-300)


def reduce(J: np.ndarray, H: np.ndarray, r: np.ndarray, w: np.ndarray, starts: np.ndarray) -> Reduced:
    """Eliminate the per-feature unknowns from the weighted rows (see module docstring; compiled:
    kernels.reduce_features)."""
    from .kernels import reduce_features  # numba: compiled (or loaded) at the first solve
    c = kernel_array
    H, w = c(H), c(w)
    N, n, Ainv, B, cf = reduce_features(c(J), H, c(r), w, c(starts, np.int64), RIDGE)
    return Reduced(N, n, Ainv, B, cf, J, H, w)


def nuisance_rows(win: Window, pre: Preintegrated, rows: Rows, F0: np.ndarray,
                  theta: np.ndarray) -> np.ndarray:
    """d(row)/d(nu) (m, c, 6 (n-1)): the rows' sensitivity to preintegration errors
    nu_k = [dtheta_k, dp_k] (left perturbation in B0) of frame k >= 1.

    p_C = Q_k ([F0 - P_k]x dtheta - dp) to first order, so the row u^T p_C gets
    [u^T Q_k [F0 - P_k]x, -u^T Q_k]."""
    k = win.obs_frame
    n = win.n_frames
    P = frame_positions(pre, theta)
    X = skew(F0[win.obs_feature] - P[k])  # (m, 3, 3)
    a = rows.J.reshape(len(k), -1, 3)  # u^T Q_k, (m, c, 3)
    c = a.shape[1]
    d_theta = np.einsum("mci,mij->mcj", a, X)
    Bn = np.zeros((len(k), c, max(n - 1, 0), 6))
    m_idx = np.flatnonzero(k > 0)
    Bn[m_idx, :, k[m_idx] - 1, 0:3] = d_theta[m_idx]
    Bn[m_idx, :, k[m_idx] - 1, 3:6] = -a[m_idx]
    return Bn.reshape(len(k), c, -1)
