"""The MSCKF's compiled kernels (numba), each the one implementation of a step the profile
showed dominated by numpy's per-call overhead on small arrays (docs/hybrid_msckf.md "Speed";
the hybrid filter spent 6-7 s on the OpenVINS peer set, now 3.7 s):

- triangulate_features: measurement.triangulate's inverse-depth Gauss-Newton, feature by
  feature (each stops when its own step is negligible), where numpy ran a dozen batched array
  operations per iteration on 3-parameter problems (1.2 s);
- measurement_jacobians: measurement.feature_jacobians (with camera_kernels.project_one);
- null_space_projection: measurement.project_features (Gram-Schmidt basis of each feature's
  range(H_f), the projected residual and W = Q^T H_X), ~25 numpy calls a feature batch before;
- scatter_w and projected_rows: measurement.dense_w and projected_jacobian's scatters;
- interval_transition and chain_transitions: propagation's per-sample Phi, Q_d and their product.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ...camera_kernels import project_one


@njit(cache=True, error_model="numpy")
def _rays(R_WC, p_WC, t, M, Ri1, ti1):
    """R_i1 = R_W_Ci^T R_W_C1 and t_i1 = R_W_Ci^T (p_W_C1 - p_W_Ci) of feature t's observations."""
    for i in range(M):
        for r in range(3):
            s = 0.0
            for k in range(3):
                s += R_WC[t, i, k, r] * (p_WC[t, 0, k] - p_WC[t, i, k])
                Ri1[i, r, k] = (R_WC[t, i, 0, r] * R_WC[t, 0, 0, k] + R_WC[t, i, 1, r] * R_WC[t, 0, 1, k]
                                + R_WC[t, i, 2, r] * R_WC[t, 0, 2, k])
            ti1[i, r] = s


@njit(cache=True, error_model="numpy")
def _normal_equations(z, mask, t, M, Ri1, ti1, a, b, rho, JtJ, rhs):
    """J^T J and J^T res of feature t at (a, b, rho); returns (sum of squared residuals, all in
    front: h_z > 0 at every valid observation)."""
    JtJ[:, :] = 0.0
    rhs[:] = 0.0
    sse = 0.0
    front = True
    for i in range(M):
        if not mask[t, i]:
            continue
        hx = Ri1[i, 0, 0] * a + Ri1[i, 0, 1] * b + Ri1[i, 0, 2] + rho * ti1[i, 0]
        hy = Ri1[i, 1, 0] * a + Ri1[i, 1, 1] * b + Ri1[i, 1, 2] + rho * ti1[i, 1]
        h2 = Ri1[i, 2, 0] * a + Ri1[i, 2, 1] * b + Ri1[i, 2, 2] + rho * ti1[i, 2]
        front = front and h2 > 0
        hz = h2 if abs(h2) > 1e-9 else 1e-9
        uw = (hx / hz, hy / hz)
        for q in range(2):
            res = z[t, i, q] - uw[q]
            sse += res * res
            # d(h_q / h_z) / d(a, b, rho) = (D_q - uw_q D_z) / h_z, D = [R_i1 e_x, R_i1 e_y, t_i1]
            j0 = (Ri1[i, q, 0] - uw[q] * Ri1[i, 2, 0]) / hz
            j1 = (Ri1[i, q, 1] - uw[q] * Ri1[i, 2, 1]) / hz
            j2 = (ti1[i, q] - uw[q] * ti1[i, 2]) / hz
            jr = (j0, j1, j2)
            for u in range(3):
                rhs[u] += jr[u] * res
                for v in range(3):
                    JtJ[u, v] += jr[u] * jr[v]
    return sse, front


@njit(cache=True, error_model="numpy")
def _solve3(A, y, det, x):
    """x = A^-1 y for a 3 x 3 A of determinant det (its adjugate: Cramer's rule)."""
    for u in range(3):
        s = 0.0
        for v in range(3):
            # adj(A)[u, v] = the cofactor of A[v, u]
            r0, r1 = (v + 1) % 3, (v + 2) % 3
            c0, c1 = (u + 1) % 3, (u + 2) % 3
            s += (A[r0, c0] * A[r1, c1] - A[r0, c1] * A[r1, c0]) * y[v]
        x[u] = s / det


@njit(cache=True, error_model="numpy")
def triangulate_features(R_WC, p_WC, z, mask, sigma, iterations, max_rho_rel):
    """measurement.triangulate's arrays in, (p_W (T, 3), ok (T,), rms (T,)) out."""
    T, M = mask.shape
    p_W = np.zeros((T, 3))
    ok = np.zeros(T, np.bool_)
    rms = np.zeros(T)
    Ri1 = np.empty((M, 3, 3))
    ti1 = np.empty((M, 3))
    JtJ = np.empty((3, 3))
    rhs = np.empty(3)
    d = np.empty(3)
    for t in range(T):
        _rays(R_WC, p_WC, t, M, Ri1, ti1)
        a, b = z[t, 0, 0], z[t, 0, 1]     # the anchor's bearing
        # initial inverse depth along it: (z_i c_z - c_xy) + rho (z_i t_z - t_xy) = 0, c = R_i1 [a, b, 1]
        num, den, n = 0.0, 0.0, 0
        for i in range(M):
            if not mask[t, i]:
                continue
            n += 1
            cz = Ri1[i, 2, 0] * a + Ri1[i, 2, 1] * b + Ri1[i, 2, 2]
            for q in range(2):
                A = z[t, i, q] * cz - (Ri1[i, q, 0] * a + Ri1[i, q, 1] * b + Ri1[i, q, 2])
                B = z[t, i, q] * ti1[i, 2] - ti1[i, q]
                num += A * B
                den += B * B
        rho = -num / den
        if not (np.isfinite(rho) and 1e-3 < rho < 10.0):
            rho = 0.2  # 5 m
        failed = False   # the normal equations broke down (rays near 90 deg)
        for it in range(iterations):
            _normal_equations(z, mask, t, M, Ri1, ti1, a, b, rho, JtJ, rhs)
            for u in range(3):
                JtJ[u, u] += 1e-9
            scale = (JtJ[0, 0] + JtJ[1, 1] + JtJ[2, 2]) / 3
            det = (JtJ[0, 0] * (JtJ[1, 1] * JtJ[2, 2] - JtJ[1, 2] * JtJ[2, 1])
                   - JtJ[0, 1] * (JtJ[1, 0] * JtJ[2, 2] - JtJ[1, 2] * JtJ[2, 0])
                   + JtJ[0, 2] * (JtJ[1, 0] * JtJ[2, 1] - JtJ[1, 1] * JtJ[2, 0]))
            finite = np.isfinite(det) and np.isfinite(rhs[0]) and np.isfinite(rhs[1]) and np.isfinite(rhs[2])
            if not (finite and det > 1e-12 * scale ** 3):
                failed = True
                break
            _solve3(JtJ, rhs, det, d)
            a, b, rho = a + d[0], b + d[1], rho + d[2]
            if max(abs(d[0]) + abs(d[1]), abs(d[2]) / max(abs(rho), 1e-9)) < 1e-9:
                break  # far below the noise (GN is quadratic: typically 3-4 steps)
        cov_rr = (JtJ[0, 0] * JtJ[1, 1] - JtJ[0, 1] * JtJ[1, 0]) / det   # (J^T J)^-1 [rho, rho]
        sse, front = _normal_equations(z, mask, t, M, Ri1, ti1, a, b, rho, JtJ, rhs)
        rms[t] = np.sqrt(sse / max(n, 1))
        rho_rel = sigma * np.sqrt(abs(cov_rr)) / max(abs(rho), 1e-12)
        ok[t] = (front and rho > 1e-3 and np.isfinite(rho) and rho_rel < max_rho_rel and n >= 2
                 and not failed)
        safe = rho if abs(rho) > 1e-9 else 1e-9
        f = (a / safe, b / safe, 1.0 / safe)
        for r in range(3):
            p_W[t, r] = (R_WC[t, 0, r, 0] * f[0] + R_WC[t, 0, r, 1] * f[1] + R_WC[t, 0, r, 2] * f[2]
                         + p_WC[t, 0, r])
    return p_W, ok, rms


@njit(cache=True)
def interval_transition(R, a, h, gqg, Phi, Qd):
    """propagation.transitions for one interval: Phi (15, 15) = I + F h + (F h)^2 / 2 written
    out (F at the midpoint attitude R (3, 3) with the bias-corrected accelerometer a (3,)),
    Q_d = h / 2 (Phi diag(gqg) Phi^T + diag(gqg)) (gqg the diagonal of G Q_c G^T, 15), into
    the given arrays."""
    # scalar loops, no array expressions or products: those compile numba's broadcasting and
    # BLAS bindings, seconds on a first run (issue 44 item 2)
    Ra = np.empty(3)
    for i in range(3):
        Ra[i] = R[i, 0] * a[0] + R[i, 1] * a[1] + R[i, 2] * a[2]
    S = np.zeros((3, 3))   # [R a]x
    S[0, 1], S[0, 2], S[1, 0], S[1, 2], S[2, 0], S[2, 1] = -Ra[2], Ra[1], Ra[2], -Ra[0], -Ra[1], Ra[0]
    SR = np.empty((3, 3))
    _times_into(S, R, SR)
    Phi[:, :] = 0.0
    for i in range(15):
        Phi[i, i] = 1.0
    hh = 0.5 * h * h
    for i in range(3):
        Phi[12 + i, 6 + i] = h                          # [p, v]
        for j in range(3):
            Phi[i, 3 + j] = -h * R[i, j]                 # [th, bg]
            Phi[6 + i, j] = -h * S[i, j]                 # [v, th]
            Phi[6 + i, 9 + j] = -h * R[i, j]             # [v, ba]
            Phi[6 + i, 3 + j] = hh * SR[i, j]            # [v, bg]
            Phi[12 + i, j] = -hh * S[i, j]               # [p, th]
            Phi[12 + i, 9 + j] = -hh * R[i, j]           # [p, ba]
    for i in range(15):
        for j in range(15):
            s = 0.0
            for k in range(15):
                s += Phi[i, k] * gqg[k] * Phi[j, k]
            Qd[i, j] = 0.5 * h * s
        Qd[i, i] += 0.5 * h * gqg[i]


@njit(cache=True)
def chain_transitions(R_mid, a, h, gqg):
    """The transition and noise of consecutive intervals (interval_transition each),
    multiplied up: Phi = Phi_K ... Phi_1, Q <- Phi_k Q Phi_k^T + Q_d,k. Returns (Phi, Q) (15, 15)."""
    Phi_k = np.empty((15, 15))
    Qd_k = np.empty((15, 15))
    Phi = np.zeros((15, 15))
    Q = np.zeros((15, 15))
    T = np.empty((15, 15))
    for i in range(15):
        Phi[i, i] = 1.0
    for k in range(len(h)):
        interval_transition(R_mid[k], a[k], h[k], gqg, Phi_k, Qd_k)
        _times_into(Phi_k, Phi, T)
        for i in range(15):  # element-wise: an array assignment compiles numba's shape-mismatch
            for j in range(15):  # error message, ~4 s on a first run
                Phi[i, j] = T[i, j]
        _times_into(Phi_k, Q, T)
        for i in range(15):
            for j in range(15):
                s = 0.0
                for l in range(15):
                    s += T[i, l] * Phi_k[j, l]
                Q[i, j] = s + Qd_k[i, j]
    for i in range(15):
        for j in range(i + 1, 15):
            s = 0.5 * (Q[i, j] + Q[j, i])
            Q[i, j] = s
            Q[j, i] = s
    return Phi, Q


@njit(cache=True)
def _times_into(A, B, out):
    """out = A B (square, same size)."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for l in range(n):
                s += A[i, l] * B[l, j]
            out[i, j] = s


@njit(cache=True, error_model="numpy")
def measurement_jacobians(kind, k, fx, fy, cx, cy, R_WC, p_WC, uv, mask, p_f):
    """measurement.feature_jacobians per observation: p_C = R_W_C^T (p_f - p_W_C) (depth kept
    >= 1e-6 m), uv_hat and J_h = d uv / d p_C from camera_kernels.project_one, r = uv - uv_hat,
    H_f = J_h R^T, H_p = -J_h R^T, H_theta = J_h R^T [p_f - p_W_C]x; zero where ``mask`` is
    False. Returns r (T, M, 2), H_clone (T, M, 2, 6) [theta, p], H_f (T, M, 2, 3)."""
    T, M = mask.shape
    r = np.zeros((T, M, 2))
    Hc = np.zeros((T, M, 2, 6))
    Hf = np.zeros((T, M, 2, 3))
    J = np.empty((2, 3))
    JR = np.empty((2, 3))
    d = np.empty(3)
    pc = np.empty(3)
    for t in range(T):
        for i in range(M):
            if not mask[t, i]:
                continue
            for b in range(3):
                d[b] = p_f[t, b] - p_WC[t, i, b]
            for b in range(3):
                pc[b] = R_WC[t, i, 0, b] * d[0] + R_WC[t, i, 1, b] * d[1] + R_WC[t, i, 2, b] * d[2]
            u, v = project_one(kind, k, fx, fy, cx, cy, pc[0], pc[1], max(pc[2], 1e-6), J)
            r[t, i, 0], r[t, i, 1] = uv[t, i, 0] - u, uv[t, i, 1] - v
            for a in range(2):
                for c in range(3):
                    JR[a, c] = J[a, 0] * R_WC[t, i, c, 0] + J[a, 1] * R_WC[t, i, c, 1] + J[a, 2] * R_WC[t, i, c, 2]
                    Hf[t, i, a, c] = JR[a, c]
                    Hc[t, i, a, 3 + c] = -JR[a, c]
                # (J_h R^T [d]x)[a] = JR[a] x d
                Hc[t, i, a, 0] = JR[a, 1] * d[2] - JR[a, 2] * d[1]
                Hc[t, i, a, 1] = JR[a, 2] * d[0] - JR[a, 0] * d[2]
                Hc[t, i, a, 2] = JR[a, 0] * d[1] - JR[a, 1] * d[0]
    return r, Hc, Hf


@njit(cache=True)
def null_space_projection(r, Hc, Hf):
    """measurement.project_features per feature: Q (2M, 3) the orthonormal basis of range(H_f)
    by modified Gram-Schmidt (a column of norm <= 1e-300 left unscaled), r0 = r - Q (Q^T r) and
    W[k, m, j] = sum_a Q[2m + a, k] Hc[m, a, j]. r (T, M, 2), Hc (T, M, 2, 6), Hf (T, M, 2, 3)
    -> (r0 (T, 2M), Q (T, 2M, 3), W (T, 3, M, 6))."""
    T, M = r.shape[0], r.shape[1]
    R = 2 * M
    Q = np.zeros((T, R, 3))
    r0 = np.empty((T, R))
    W = np.zeros((T, 3, M, 6))
    for t in range(T):
        for k in range(3):
            for i in range(R):
                Q[t, i, k] = Hf[t, i // 2, i % 2, k]
            for j in range(k):
                c = 0.0
                for i in range(R):
                    c += Q[t, i, j] * Q[t, i, k]
                for i in range(R):
                    Q[t, i, k] -= c * Q[t, i, j]
            n = 0.0
            for i in range(R):
                n += Q[t, i, k] * Q[t, i, k]
            n = np.sqrt(n)
            if n > 1e-300:
                for i in range(R):
                    Q[t, i, k] /= n
        c0, c1, c2 = 0.0, 0.0, 0.0
        for i in range(R):
            ri = r[t, i // 2, i % 2]
            c0 += Q[t, i, 0] * ri
            c1 += Q[t, i, 1] * ri
            c2 += Q[t, i, 2] * ri
        for i in range(R):
            r0[t, i] = r[t, i // 2, i % 2] - (Q[t, i, 0] * c0 + Q[t, i, 1] * c1 + Q[t, i, 2] * c2)
        for m in range(M):
            for k in range(3):
                for j in range(6):
                    W[t, k, m, j] = Q[t, 2 * m, k] * Hc[t, m, 0, j] + Q[t, 2 * m + 1, k] * Hc[t, m, 1, j]
    return r0, Q, W


@njit(cache=True)
def scatter_w(W, clone_pos, mask, n_clones):
    """measurement.dense_w: W (T, 3, M, 6) onto the clone columns (T, 3, 6 n); padded
    observations (``mask`` False) left out."""
    T, _, M, _ = W.shape
    Wd = np.zeros((T, 3, 6 * n_clones))
    for t in range(T):
        for i in range(M):
            if mask[t, i]:
                o = 6 * clone_pos[t, i]
                for k in range(3):
                    for j in range(6):
                        Wd[t, k, o + j] += W[t, k, i, j]  # a rig: several per clone
    return Wd


@njit(cache=True)
def projected_rows(Hc, Q, Wd, clone_pos, mask):
    """measurement.projected_jacobian: H0 = H_X - Q W_d (T, 2M, 6 n), H_X from the
    per-observation blocks Hc (T, M, 2, 6) on their clones' columns, W_d from scatter_w."""
    T, M = clone_pos.shape
    d = Wd.shape[2]
    H0 = np.empty((T, 2 * M, d))
    for t in range(T):
        for r in range(2 * M):
            q0, q1, q2 = Q[t, r, 0], Q[t, r, 1], Q[t, r, 2]
            for j in range(d):
                H0[t, r, j] = -(q0 * Wd[t, 0, j] + q1 * Wd[t, 1, j] + q2 * Wd[t, 2, j])
        for i in range(M):
            if mask[t, i]:
                o = 6 * clone_pos[t, i]
                for a in range(2):
                    for j in range(6):
                        H0[t, 2 * i + a, o + j] += Hc[t, i, a, j]
    return H0
