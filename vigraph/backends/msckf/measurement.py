"""MSCKF measurement model (section 3.3, eq. 18-30; appendix eq. 34-40), numpy only.

A feature j seen from camera clones i (R_W_Ci, p_W_Ci) at raw pixels uv_i: with
p_Ci = R_W_Ci^T (p_f - p_W_Ci), uv_i = project(p_Ci) + n, n ~ N(0, s^2 I) [px] (the paper's
normalised pinhole coordinates generalised to the distorted camera models).

Triangulation (appendix): inverse depth in the first clone's frame, p_f = R_W_C1 [a, b, 1]/r +
p_W_C1; in clone i, p_Ci / r = R_i1 [a, b, 1] + r t_i1 (R_i1 = R_W_Ci^T R_W_C1,
t_i1 = R_W_Ci^T (p_W_C1 - p_W_Ci)); Gauss-Newton on (a, b, r) over all its observations,
batched over features (padded to the longest track).

Residual and Jacobians (eq. 20-23), the clone error being [dtheta_Ci (world frame: R_W_Ci =
Exp(dtheta) R_hat), dp_Ci]: with J_h = d uv / d p_C (for a plain pinhole
f/Z [[1, 0, -X/Z], [0, 1, -Y/Z]]),
    H_theta = J_h R_W_Ci^T [p_f - p_W_Ci]x,  H_p = -J_h R_W_Ci^T,  H_f = J_h R_W_Ci^T.
Left null space (eq. 25-26): the feature's stacked r = H_X dx + H_f dp_f + n is multiplied
by A^T, the 2M-3 columns of the complete QR of H_f beyond the first three (Householder, never
forming A itself otherwise), giving r0 = H0 dx + n0 with Cov(n0) = s^2 I.
"""

from __future__ import annotations

import numpy as np

from ...geometry import skew


def triangulate(R_WC: np.ndarray, p_WC: np.ndarray, z: np.ndarray, mask: np.ndarray,
                sigma: float, iterations: int = 8, max_rho_rel: float = 0.5):
    """Batched inverse-depth Gauss-Newton.

    R_WC (T, M, 3, 3), p_WC (T, M, 3): the clones of each feature's observations (padded);
    z (T, M, 2) normalised coordinates; mask (T, M) valid observations, the first valid one
    being the anchor (index 0); sigma the measurement noise. A feature is ``ok`` when it is in
    front of every camera and its inverse depth is known to better than max_rho_rel (relative
    1-sigma). Returns (p_W (T, 3), ok (T,), rms (T,) normalised residual).
    """
    T, M = mask.shape
    R1 = R_WC[:, 0]
    p1 = p_WC[:, 0]
    Ri1 = np.einsum("tmji,tjk->tmik", R_WC, R1)                     # R_W_Ci^T R_W_C1
    ti1 = np.einsum("tmji,tmj->tmi", R_WC, p1[:, None, :] - p_WC)   # R_W_Ci^T (p1 - p_i)
    # initial guess: anchor bearing, depth from the observation with the widest angle to it
    ab = z[:, 0].copy()
    rho = np.full(T, 0.2)
    m = mask.astype(float)
    for _ in range(iterations):
        f = np.concatenate([ab, np.ones((T, 1))], axis=1)               # (T, 3)
        h = np.einsum("tmij,tj->tmi", Ri1, f) + rho[:, None, None] * ti1  # (T, M, 3)
        hz = np.where(np.abs(h[..., 2:3]) > 1e-9, h[..., 2:3], 1e-9)
        res = (z - h[..., :2] / hz) * m[..., None]                     # (T, M, 2)
        # d(h_xy / h_z) / d(a, b, rho)
        dh = np.concatenate([Ri1[..., :, 0:1], Ri1[..., :, 1:2], ti1[..., None]], axis=-1)  # (T, M, 3, 3)
        Jp = np.zeros((T, M, 2, 3))
        Jp[..., 0, 0] = 1 / hz[..., 0]
        Jp[..., 1, 1] = 1 / hz[..., 0]
        Jp[..., 0, 2] = -h[..., 0] / hz[..., 0] ** 2
        Jp[..., 1, 2] = -h[..., 1] / hz[..., 0] ** 2
        J = (Jp @ dh) * m[..., None, None]                             # (T, M, 2, 3)
        JtJ = np.einsum("tmci,tmcj->tij", J, J) + 1e-9 * np.eye(3)
        Jtr = np.einsum("tmci,tmc->ti", J, res)
        d = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        ab = ab + d[:, :2]
        rho = rho + d[:, 2]
    f = np.concatenate([ab, np.ones((T, 1))], axis=1)
    h = np.einsum("tmij,tj->tmi", Ri1, f) + rho[:, None, None] * ti1
    depth_ok = np.all((h[..., 2] > 0) | (m == 0), axis=1)
    hz = np.where(np.abs(h[..., 2:3]) > 1e-9, h[..., 2:3], 1e-9)
    res = (z - h[..., :2] / hz) * m[..., None]
    rms = np.sqrt(np.sum(res ** 2, axis=(1, 2)) / np.maximum(m.sum(1), 1))
    # conditioning: the information on rho relative to its value
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = np.linalg.inv(JtJ)
    rho_rel = sigma * np.sqrt(np.abs(cov[:, 2, 2])) / np.maximum(np.abs(rho), 1e-12)
    ok = depth_ok & (rho > 1e-3) & np.isfinite(rho) & (rho_rel < max_rho_rel) & (m.sum(1) >= 2)
    safe = np.where(np.abs(rho) > 1e-9, rho, 1e-9)
    p_W = np.einsum("tij,tj->ti", R1, f / safe[:, None]) + p1
    return p_W, ok, rms


def feature_jacobians(R_WC, p_WC, uv, mask, p_f, camera):
    """Residuals in raw pixels (T, M, 2), H_clone (T, M, 2, 6) [dtheta, dp] of each
    observation's own clone, H_f (T, M, 2, 3); zero for padded observations.

    The measurement is the raw (distorted) pixel, uv = project(p_C): the projection Jacobian
    J_h = d uv / d p_C includes the distortion, so the pixel noise is modelled where it occurs
    (undistorting first would stretch it towards the image border)."""
    from ...camera import project
    m = mask.astype(float)[..., None]
    pC = np.einsum("tmji,tmj->tmi", R_WC, p_f[:, None, :] - p_WC)
    flat = pC.reshape(-1, 3).copy()
    flat[:, 2] = np.where(flat[:, 2] > 1e-6, flat[:, 2], 1e-6)
    pred, Jh = project(camera, flat, jacobian=True)
    Jh = Jh.reshape(pC.shape[:2] + (2, 3))
    r = (uv - pred.reshape(pC.shape[:2] + (2,))) * m
    RT = np.swapaxes(R_WC, -1, -2)
    Hth = Jh @ RT @ skew(p_f[:, None, :] - p_WC)  # world-frame attitude error
    Hp = -Jh @ RT
    Hf = Jh @ RT
    Hc = np.concatenate([Hth, Hp], axis=-1) * m[..., None]
    return r, Hc, Hf * m[..., None]


def nullspace_project(r: np.ndarray, Hc: np.ndarray, Hf: np.ndarray):
    """Project each feature's stacked residual on the left null space of its H_f (eq. 25-26).

    r (T, 2M), Hc (T, 2M, K), Hf (T, 2M, 3) -> r0 (T, 2M - 3), H0 (T, 2M - 3, K). Padded rows
    are zero, so they stay zero and are harmless."""
    Q, _ = np.linalg.qr(Hf, mode="complete")        # Householder; Q (T, 2M, 2M)
    A = Q[:, :, 3:]                                  # the left null space
    return np.einsum("tmn,tm->tn", A, r), np.einsum("tmn,tmk->tnk", A, Hc)


def compress(H: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """QR compression of a tall stacked H_X (eq. 28-30): H = [Q1 Q2] [T_H; 0] -> (T_H, Q1^T r).

    T_H is the triangular factor of H, which is also the Cholesky factor of H^T H
    (T_H^T T_H = H^T H), and Q1^T r = T_H^-T H^T r: computed that way (a symmetric rank-k
    product and a <= 180 x 180 Cholesky of the clone columns instead of Householder on
    thousands of rows), with the Householder QR of [H | r] as the fallback."""
    d = H.shape[1]
    if H.shape[0] <= d:
        return H, r
    used = np.flatnonzero(np.any(H != 0, axis=0))  # the IMU columns are zero: camera rows only
    Hu = H[:, used]
    k = len(used)
    HtH = Hu.T @ Hu
    # vision alone leaves the clones' common rigid motion unobservable (H^T H is singular);
    # a relative jitter of 1e-12 (fake information 1e-12 of the real) makes the factor exist
    HtH[np.diag_indices(k)] += 1e-12 * np.trace(HtH) / k
    try:
        L = np.linalg.cholesky(HtH)  # lower: L L^T = Hu^T Hu, so T_H = L^T
        from scipy.linalg import solve_triangular
        T, rc = L.T, solve_triangular(L, Hu.T @ r, lower=True)
    except np.linalg.LinAlgError:
        Ra = np.linalg.qr(np.column_stack([Hu, r]), mode="r")
        k = min(k, Ra.shape[0])
        T, rc = Ra[:k, :len(used)], Ra[:k, len(used)]
    TH = np.zeros((len(T), d))
    TH[:, used] = T
    return TH, rc


def project_to_state(r: np.ndarray, Hc: np.ndarray, Hf: np.ndarray, clone_pos: np.ndarray,
                     dim: int, n_imu: int = 15):
    """Projection of each feature's stacked residual onto the left null space of its H_f.

    With Q1 (2M, 3) an orthonormal basis of range(H_f) (modified Gram-Schmidt, batched), the
    projector I - Q1 Q1^T = A A^T. Its rows span the same space as A^T (eq. 25-26) and, being
    idempotent and symmetric, give exactly A^T's information (H^T A A^T H), residual term and
    chi-square statistic under noise s^2 I; the QR compression that follows removes the 3
    redundant rows. So neither A nor a complete QR of every H_f is formed.

    r (T, M, 2), Hc (T, M, 2, 6) per-observation clone blocks, Hf (T, M, 2, 3), clone_pos
    (T, M) the clone of each observation (padded observations all zero).
    Returns r0 (T, 2M), H0 (T, 2M, dim)."""
    T, M = clone_pos.shape
    F = Hf.reshape(T, 2 * M, 3)
    Q = np.zeros_like(F)
    for k in range(3):  # modified Gram-Schmidt on the 3 columns
        q = F[:, :, k].copy()
        for j in range(k):
            q -= np.sum(Q[:, :, j] * q, axis=1, keepdims=True) * Q[:, :, j]
        n = np.linalg.norm(q, axis=1, keepdims=True)
        Q[:, :, k] = q / np.where(n > 1e-300, n, 1.0)
    Hx = np.zeros((T, M, 2, dim))
    cols = n_imu + 6 * clone_pos[:, :, None] + np.arange(6)          # (T, M, 6)
    t_idx = np.arange(T)[:, None, None]
    m_idx = np.arange(M)[None, :, None]
    Hx[t_idx, m_idx, :, cols] = np.swapaxes(Hc, 2, 3)               # (T, M, 6, 2) -> rows 2
    Hx = Hx.reshape(T, 2 * M, dim)
    rr = r.reshape(T, 2 * M)
    r0 = rr - np.einsum("tmk,tk->tm", Q, np.einsum("tmk,tm->tk", Q, rr))
    H0 = Hx - Q @ (np.swapaxes(Q, 1, 2) @ Hx)
    return r0, H0
