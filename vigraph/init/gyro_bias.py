"""A first gyro-bias estimate from the camera's own rotations (as VINS-Mono calibrates it).

The closed-form residual as a function of b_g has a narrow valley: from a zero start a local
search can slide into a spurious basin. The rotations seen by the camera give a linear
problem instead. For frames 0 and k with common features (bearings b0_f, bk_f), the relative
rotation R = R_C0_Ck satisfies the epipolar constraints b0^T [t]x R bk = 0 for an unknown
translation t; with n_f = b0_f x R bk_f, t is orthogonal to every n_f, so

    R_hat = argmin_R  lambda_min( sum_f n_f n_f^T )        (Kneip & Lynen's eigen-solver),

solved locally from the gyro's rotation (a few degrees away). In the body frame
R_B0_Bk = R_B_C R_hat R_C_B, and with the preintegrated R_k(b) = R_k(b_bar) Exp(J_k db)
(J_k analytic, preintegration.gyro_bias_jacobians) the bias follows from the stacked linear least squares

    log(R_k(b_bar)^T R_B0_Bk,vision) = J_k db,   k = 1 .. n-1.
"""

from __future__ import annotations

import numpy as np
from ..geometry import cross, so3_exp, so3_log
from ..types import ImuSamples
from .preintegration import gyro_bias_jacobians, preintegrate
from .window import Window

# Fewer common features than this make the eigen-solver's minimum unreliable.
MIN_COMMON = 8
# A rotation step below this [rad] ends the alternation (a pixel is ~1e-3 rad).
PHI_TOL = 1e-9


def relative_rotation(b0: np.ndarray, bk: np.ndarray, R_init: np.ndarray,
                      iterations: int = 10) -> np.ndarray:
    """R_C0_Ck minimising sum_f (t^T n_f)^2 = lambda_min, from R_init.

    Alternation: t = the eigenvector of the smallest eigenvalue of sum n n^T for the current
    R; then a Gauss-Newton step in R = R Exp(phi), using
    n_f(phi) = n_f - [b0_f]x R [bk_f]x phi to first order."""
    R = R_init.copy()
    for _ in range(iterations):
        n = cross(b0, bk @ R.T)
        _, V = np.linalg.eigh(n.T @ n)
        t = V[:, 0]
        r = n @ t
        # row f of d r / d phi: -t^T [b0_f]x R [bk_f]x = -((t x b0_f)^T R) x bk_f
        A = -cross(cross(t, b0) @ R, bk)
        phi = -np.linalg.lstsq(A, r, rcond=None)[0]
        R = R @ so3_exp(phi)
        if np.linalg.norm(phi) < PHI_TOL:
            break
    return R


def gyro_bias_from_rotations(imu: ImuSamples, win: Window, b_g0: np.ndarray) -> np.ndarray | None:
    """Gyro bias from the vision rotations of frames 1..n-1 relative to frame 0, or None when
    too few frames share enough features with frame 0."""
    R_BC = win.T_B_C[:3, :3]
    pre = preintegrate(imu, win.frame_t_ns, b_g0)
    JR = gyro_bias_jacobians(pre).JR
    in0 = win.obs_frame == 0
    feat0 = {int(f): i for f, i in zip(win.obs_feature[in0], np.flatnonzero(in0))}
    rows, rhs = [], []
    for k in range(1, win.n_frames):
        ik = np.flatnonzero(win.obs_frame == k)
        pairs = [(feat0[int(win.obs_feature[i])], i) for i in ik if int(win.obs_feature[i]) in feat0]
        if len(pairs) < MIN_COMMON:
            continue
        i0, i1 = np.array(pairs).T
        R_gyro_C = R_BC.T @ pre.R[k] @ R_BC
        R_vis_C = relative_rotation(win.bearing[i0], win.bearing[i1], R_gyro_C)
        R_vis_B = R_BC @ R_vis_C @ R_BC.T
        rows.append(JR[k])
        rhs.append(so3_log(pre.R[k].T @ R_vis_B))
    if len(rows) < 2:
        return None
    A = np.vstack(rows)
    y = np.concatenate(rhs)
    return b_g0 + np.linalg.lstsq(A, y, rcond=None)[0]
