"""MSCKF measurement model (section 3.3, eq. 18-30; appendix eq. 34-40), numpy, with the
per-feature loops compiled by numba (kernels.py: triangulation, Jacobians, the scatters).

A feature j seen from camera clones i (R_W_Ci, p_W_Ci) at raw pixels uv_i: with
p_Ci = R_W_Ci^T (p_f - p_W_Ci), uv_i = project(p_Ci) + n, n ~ N(0, s^2 I) [px] (the paper's
normalised pinhole coordinates generalised to the distorted camera models).

Triangulation (appendix): inverse depth in the first clone's frame, p_f = R_W_C1 [a, b, 1]/r +
p_W_C1; in clone i, p_Ci / r = R_i1 [a, b, 1] + r t_i1 (R_i1 = R_W_Ci^T R_W_C1,
t_i1 = R_W_Ci^T (p_W_C1 - p_W_Ci)); Gauss-Newton on (a, b, r) over all its observations,
feature by feature in a compiled kernel (kernels.py).

Residual and Jacobians (eq. 20-23), the clone error being [dtheta_Ci (world frame: R_W_Ci =
Exp(dtheta) R_hat), dp_Ci]: with J_h = d uv / d p_C (for a plain pinhole
f/Z [[1, 0, -X/Z], [0, 1, -Y/Z]]),
    H_theta = J_h R_W_Ci^T [p_f - p_W_Ci]x,  H_p = -J_h R_W_Ci^T,  H_f = J_h R_W_Ci^T.
Left null space (eq. 25-26): the feature's stacked r = H_X dx + H_f dp_f + n is multiplied
by the projector I - Q Q^T = A A^T (Q an orthonormal basis of range(H_f), Gram-Schmidt; A is
never formed), giving r0 = H0 dx + n0 with A^T's information and chi-square statistic.
Compression (eq. 28-30): T_H^T T_H = sum of H0^T H0 over the features, accumulated from the
per-observation blocks (H_X^T H_X is block diagonal, minus a rank-3 term per feature), so
the tall stacked H_X is never formed either; T_H from its Cholesky factor.
"""

from __future__ import annotations

import numpy as np



def triangulate(R_WC: np.ndarray, p_WC: np.ndarray, z: np.ndarray, mask: np.ndarray,
                sigma: float, iterations: int = 8, max_rho_rel: float = 0.5):
    """Inverse-depth Gauss-Newton per feature (compiled: kernels.triangulate_features).

    R_WC (T, M, 3, 3), p_WC (T, M, 3): the clones of each feature's observations (padded);
    z (T, M, 2) normalised coordinates; mask (T, M) valid observations, index 0 the anchor;
    sigma the measurement noise. With c = R_i1 [a, b, 1], h = c + rho t_i1, the start is the
    inverse depth along the anchor's bearing that solves (z_i c_z - c_xy) + rho (z_i t_z - t_xy)
    = 0 in least squares (5 m when that is not in (0.1, 1000) m); then at most ``iterations``
    Gauss-Newton steps on (a, b, rho) with d(h_xy / h_z)/d(a, b, rho) = (D_xy - [u, w] D_z) / h_z,
    D = [c0, c1, t_i1]. A feature is ``ok`` when it is in front of every camera, its normal
    equations stayed regular (rays near 90 deg break them) and its inverse depth is known to
    better than max_rho_rel (relative 1-sigma, sigma^2 (J^T J)^-1). Returns (p_W (T, 3), ok (T,),
    rms (T,) normalised residual per observation)."""
    from .kernels import triangulate_features  # numba: loaded at the first update
    from ...arrays import kernel_array as f64
    return triangulate_features(f64(R_WC, float), f64(p_WC, float), f64(z, float), f64(mask, bool),
                                float(sigma), int(iterations), float(max_rho_rel))


def feature_jacobians(R_WC, p_WC, uv, mask, p_f, camera):
    """Residuals in raw pixels (T, M, 2), H_clone (T, M, 2, 6) [dtheta, dp] of each
    observation's own clone, H_f (T, M, 2, 3); zero for padded observations (compiled:
    kernels.measurement_jacobians, the module docstring's equations).

    The measurement is the raw (distorted) pixel, uv = project(p_C): the projection Jacobian
    J_h = d uv / d p_C includes the distortion, so the pixel noise is modelled where it occurs
    (undistorting first would stretch it towards the image border)."""
    from ...camera import kernel_model
    from .kernels import measurement_jacobians
    from ...arrays import kernel_array as c
    kind, k = kernel_model(camera)
    return measurement_jacobians(kind, k, float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
                                 c(R_WC, float), c(p_WC, float), c(uv, float), c(mask, bool), c(p_f, float))


def project_features(r: np.ndarray, Hc: np.ndarray, Hf: np.ndarray):
    """Left-null-space projection of each feature (eq. 25-26) in its own clone columns.

    With Q (2M, 3) an orthonormal basis of range(H_f) (modified Gram-Schmidt), the projector
    I - Q Q^T = A A^T. Its rows span the same space as A^T and, being idempotent and symmetric,
    give exactly A^T's information (H^T A A^T H), residual term and chi-square statistic under
    noise s^2 I; the QR compression that follows removes the 3 redundant rows. So neither A nor
    a complete QR of every H_f is formed.

    r (T, M, 2), Hc (T, M, 2, 6) the per-observation clone blocks, Hf (T, M, 2, 3) (padded
    observations all zero). Returns r0 = (I - Q Q^T) r (T, 2M), Q (T, 2M, 3) and
    W = Q^T H_X (T, 3, M, 6) on the feature's clones (observation i -> columns 6i..6i+5):
    the projected Jacobian is H0 = H_X - Q W (compiled: kernels.null_space_projection)."""
    from .kernels import null_space_projection
    c = np.ascontiguousarray
    return null_space_projection(c(r, float), c(Hc, float), c(Hf, float))


def projected_jacobian(Hc: np.ndarray, Q: np.ndarray, W: np.ndarray, clone_pos: np.ndarray,
                       n_clones: int, mask: np.ndarray | None = None) -> np.ndarray:
    """H0 = H_X - Q W of each feature on the clone columns (T, 2M, 6 n): H_X from the
    per-observation blocks, W = Q^T H_X from its compact form (padded observations, ``mask``
    False, are zero; compiled: kernels.projected_rows)."""
    from .kernels import projected_rows
    mask = _mask(mask, clone_pos)
    c = np.ascontiguousarray
    return projected_rows(c(Hc, float), c(Q, float), dense_w(W, clone_pos, mask, n_clones), c(clone_pos, np.int64), mask)


def _mask(mask, clone_pos) -> np.ndarray:
    return np.ones(clone_pos.shape, bool) if mask is None else np.ascontiguousarray(mask, bool)


def dense_w(W: np.ndarray, clone_pos: np.ndarray, mask: np.ndarray | None, n_clones: int) -> np.ndarray:
    """W = Q^T H_X (T, 3, M, 6) of each feature scattered onto the clone columns (T, 3, 6 n)
    (compiled: kernels.scatter_w)."""
    from .kernels import scatter_w
    return scatter_w(np.ascontiguousarray(W, float), np.ascontiguousarray(clone_pos, np.int64),
                     _mask(mask, clone_pos), int(n_clones))


def covariance_factor(P: np.ndarray) -> tuple[np.ndarray, bool]:
    """A square root F of a covariance, F F^T = P: its upper-triangular Cholesky factor U
    (the flag True; the lower factor of P with its rows and columns reversed, turned back), or
    V sqrt(max(lambda, 0)) from its eigendecomposition when rounding has made P numerically
    indefinite (flag False). U's trailing blocks factor P's: with U[k:, :k] = 0,
    P[k:, k:] = U[k:, k:] U[k:, k:]^T, so a feature seen only by the newest clones is gated on
    their block alone (gate_statistics' ``start``)."""
    try:
        return np.ascontiguousarray(np.linalg.cholesky(P[::-1, ::-1])[::-1, ::-1]), True
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(0.5 * (P + P.T))
        return V * np.sqrt(np.maximum(lam, 0.0)), False


def gate_statistics(H0: np.ndarray, r0: np.ndarray, F: tuple[np.ndarray, bool], sigma: float,
                    start: int = 0) -> np.ndarray:
    """Mahalanobis distance r0^T (H0 P H0^T + s^2 I)^-1 r0 of each feature, H0 (T, 2M, 6 n) on
    the clone columns and F = covariance_factor(P_cc) of the clones' covariance (6 n, 6 n):
    H0 P H0^T = G G^T with G = H0 U, a triangular product (BLAS trmm, half a general one's
    work), on the columns from ``start`` only when H0 is zero before them (the features' oldest
    clone's first column): G = H0[:, :, start:] U[start:, start:], (6 n - start)^2 instead of
    (6 n)^2 per row (on the MH_03 peer set most gated features span 60-120 of 186 columns).
    (Gathering each feature's blocks of P and multiplying block-wise was measured slower
    than these dense products: 9.9 against 3.7 ms for 16 tracks of 30 clones.)"""
    from scipy.linalg.blas import dtrmm
    T, R, d = H0.shape
    U, upper = F
    k = start if upper else 0  # an eigen square root has no triangular blocks
    flat = H0[:, :, k:].reshape(-1, d - k)
    # G^T = U_k^T flat^T in BLAS's column-major view of these row-major arrays (no copies)
    G = (dtrmm(1.0, U[k:, k:].T, flat.T, side=0, lower=1).T if upper else flat @ U).reshape(T, R, d - k)
    S = G @ np.swapaxes(G, 1, 2)
    S[:, np.arange(R), np.arange(R)] += sigma ** 2
    return np.einsum("ti,ti->t", r0, np.linalg.solve(S, r0[..., None])[..., 0])


def information(Hc: np.ndarray, W: np.ndarray, r0: np.ndarray, clone_pos: np.ndarray,
                mask: np.ndarray, n_clones: int) -> tuple[np.ndarray, np.ndarray]:
    """Sum over features of H0^T H0 and H0^T r0 on the clone block (6 n, 6 n), (6 n,):
    H0^T H0 = H_X^T H_X - W^T W (block-diagonal part per observation plus a rank-3 term per
    feature) and H0^T r0 = H_X^T r0 (r0 is already projected); no tall stacked H is formed."""
    T, M = clone_pos.shape
    n6 = 6 * n_clones
    valid = mask.ravel()
    c = clone_pos.ravel()[valid]
    Hv = Hc.reshape(T * M, 2, 6)[valid]
    # the per-clone sums as one product with the observations' one-hot clone matrix
    onehot = np.zeros((n_clones, len(c)))
    onehot[c, np.arange(len(c))] = 1.0
    D = (onehot @ (np.swapaxes(Hv, 1, 2) @ Hv).reshape(-1, 36)).reshape(n_clones, 6, 6)
    eta = onehot @ np.einsum("oak,oa->ok", Hv, r0.reshape(T * M, 2)[valid])
    Wf = dense_w(W, clone_pos, mask, n_clones).reshape(3 * T, n6)
    Lam = -(Wf.T @ Wf)
    k = np.arange(n_clones)
    Lam.reshape(n_clones, 6, n_clones, 6)[k, :, k, :] += D
    return Lam, eta.ravel()


def compress_information(Lam: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The QR compression (eq. 28-30) from the information: T_H with T_H^T T_H = H^T H = Lam
    and Q1^T r with T_H^T (Q1^T r) = H^T r = eta, over the columns that carry information.

    Vision alone leaves the clones' common rigid motion unobservable, so Lam is singular: T_H is
    its rank-revealing (pivoted) Cholesky factor, P^T Lam P = U^T U with U (rank x k) upper
    trapezoidal (LAPACK dpstrf) - exact, without the fake information a jitter would add."""
    from scipy.linalg.lapack import dpstrf, dtrtrs
    d = len(eta)
    used = np.flatnonzero(np.diag(Lam) > 0)
    L_u = Lam[np.ix_(used, used)]
    c, piv, rank, info = dpstrf(L_u, lower=0, tol=-1.0)
    if info < 0:
        raise np.linalg.LinAlgError(f"dpstrf failed ({info})")
    piv = piv - 1
    U = np.triu(c)[:rank]                                   # U^T U = L_u[piv][:, piv]
    TH = np.zeros((rank, d))
    TH[:, used[piv]] = U
    rc = dtrtrs(U[:rank, :rank], eta[used][piv][:rank], lower=0, trans=1)[0]  # U_r^T rc = eta_r
    return TH, rc


def intrinsics_information(Lam: np.ndarray, eta: np.ndarray, Hc: np.ndarray, W: np.ndarray, r0: np.ndarray,
                           clone_pos: np.ndarray, mask: np.ndarray, n_clones: int, HI: np.ndarray,
                           Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`information` (Lam (6 n, 6 n), eta) extended by the cameras' intrinsics columns:
    H_I (T, M, 2, d) each observation's d uv / d intrinsics (zero where padded), projected as
    H_X is, H0_I = H_I - Q V with V = Q^T H_I (T, 3, d). With H0_X = H_X - Q W:

        H0_I^T H0_I = H_I^T H_I - V^T V,   H0_X^T H0_I = H_X^T H_I - W^T V,   H0_I^T r0 = H_I^T r0

    (Q^T Q = I); returns the (6 n + d) square information over [clones, intrinsics] and its
    vector."""
    T, M = clone_pos.shape
    d = HI.shape[3]
    n6 = 6 * n_clones
    HIs = HI.reshape(T, 2 * M, d)
    V = np.einsum("tri,trd->tid", Q, HIs)
    L_ii = np.einsum("trd,tre->de", HIs, HIs) - np.einsum("tid,tie->de", V, V)
    L_ci = np.zeros((n_clones, 6, d))
    np.add.at(L_ci, clone_pos[mask], np.einsum("tmak,tmad->tmkd", Hc, HI)[mask])
    L_ci = L_ci.reshape(n6, d) - np.einsum("tik,tid->kd", dense_w(W, clone_pos, mask, n_clones), V)
    out = np.zeros((n6 + d, n6 + d))
    out[:n6, :n6], out[:n6, n6:], out[n6:, :n6], out[n6:, n6:] = Lam, L_ci, L_ci.T, L_ii
    return out, np.r_[eta, np.einsum("trd,tr->d", HIs, r0)]


def projected_intrinsics(HI: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """H0_I = H_I - Q Q^T H_I (T, 2M, d) of each feature (intrinsics_information's)."""
    T, M, _, d = HI.shape
    HIs = HI.reshape(T, 2 * M, d)
    return HIs - Q @ (np.swapaxes(Q, 1, 2) @ HIs)
