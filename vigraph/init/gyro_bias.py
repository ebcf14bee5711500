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

    log(R_k(b_bar)^T R_B0_Bk,vision) = J_k db,   k = n-1, n-2, ... (ROTATION_PAIRS of them).
"""

from __future__ import annotations

import numpy as np
from ..geometry import cross, skew, so3_exp, so3_log
from ..types import ImuSamples
from .preintegration import gyro_bias_jacobians, preintegrate
from .refine import sphere_tangent
from .window import Window

# Fewer common features than this make the eigen-solver's minimum unreliable.
MIN_COMMON = 8
# A step below this [rad] ends the Gauss-Newton of relative_rotation (a pixel is ~1e-3 rad).
PHI_TOL = 1e-9
# Its iterations: 4 leave 1e-7 rad (median over simulated EuRoC windows) of the converged
# rotation, far below what the refinement's start needs (a pixel).
ROTATION_ITERATIONS = 4
# Frame pairs (with frame 0) the bias is solved from.
ROTATION_PAIRS = 4


def relative_rotation(b0: np.ndarray, bk: np.ndarray, R_init: np.ndarray,
                      iterations: int = ROTATION_ITERATIONS) -> np.ndarray:
    """R_C0_Ck minimising sum_f (t^T n_f)^2 = lambda_min, from R_init.

    Gauss-Newton on the rotation and the unit translation direction together: from
    R = R Exp(phi), t = (t + T dt) / |.| (T the tangent plane of the unit sphere at t),

        r_f = t^T n_f,   d r_f / d phi = -((t x b0_f)^T R) x bk_f,   d r_f / d dt = n_f^T T,

    using n_f(phi) = n_f - [b0_f]x R [bk_f]x phi to first order; t starts as the eigenvector of
    the smallest eigenvalue of sum n n^T. (Alternating the two - t from the eigenvector, then a
    step in R alone - is linear in its convergence: 3e-4 rad left after 10 alternations.)
    A pair whose translation is short against its depths (the rotation-translation ambiguity)
    has a flat valley here that no few steps cross; the refinement takes b_g from there."""
    R = R_init.copy()
    n = cross(b0, bk @ R.T)
    t = np.linalg.eigh(n.T @ n)[1][:, 0]
    for _ in range(iterations):
        r = n @ t
        T = sphere_tangent(t)
        A = np.column_stack([-cross(b0 @ (skew(t).T @ R), bk), n @ T])
        try:
            x = -np.linalg.solve(A.T @ A, A.T @ r)
        except np.linalg.LinAlgError:
            x = -np.linalg.lstsq(A, r, rcond=None)[0]
        R = R @ so3_exp(x[:3])
        t = t + T @ x[3:]
        t /= np.linalg.norm(t)
        n = cross(b0, bk @ R.T)
        if np.linalg.norm(x) < PHI_TOL:
            break
    return R


def gyro_bias_from_rotations(imu: ImuSamples, win: Window, b_g0: np.ndarray) -> np.ndarray | None:
    """Gyro bias from the vision rotations of up to ROTATION_PAIRS frames relative to frame 0,
    the last frames first (a bias turns frame k by J_k db with |J_k| ~ t_k: the last four of ten
    frames hold 81% of the information of all nine), or None when fewer than two frames share
    MIN_COMMON features with frame 0."""
    R_BC = win.T_B_C[:3, :3]
    pre = preintegrate(imu, win.frame_t_ns, b_g0)
    JR = gyro_bias_jacobians(pre).JR
    first = win.first_camera  # the rotation between two views of one camera (a rig's others left out)
    in0 = np.flatnonzero((win.obs_frame == 0) & first)
    at0 = np.full(win.n_features, -1)
    at0[win.obs_feature[in0]] = in0  # each feature's observation in frame 0
    rows, rhs = [], []
    for k in range(win.n_frames - 1, 0, -1):
        ik = np.flatnonzero((win.obs_frame == k) & first)
        i0 = at0[win.obs_feature[ik]]
        i1 = ik[i0 >= 0]
        i0 = i0[i0 >= 0]
        if len(i0) < MIN_COMMON:
            continue
        R_gyro_C = R_BC.T @ pre.R[k] @ R_BC
        R_vis_C = relative_rotation(win.bearing[i0], win.bearing[i1], R_gyro_C)
        R_vis_B = R_BC @ R_vis_C @ R_BC.T
        rows.append(JR[k])
        rhs.append(so3_log(pre.R[k].T @ R_vis_B))
        if len(rows) == ROTATION_PAIRS:
            break
    if len(rows) < 2:
        return None
    A = np.vstack(rows)
    y = np.concatenate(rhs)
    return b_g0 + np.linalg.lstsq(A, y, rcond=None)[0]
