"""The closed-form initialisation's compiled kernels (numba; issue 44 item 1). Each is the one
implementation of a step that numpy ran as dozens of calls on arrays of a few hundred rows,
where the per-call cost, not the arithmetic, set the time (docs/closed_form.md "Measured"):

- hypothesis_test: robust.py's test of one RANSAC hypothesis theta, feature by feature (each
  feature's F0 given theta by Cauchy-reweighted least squares, then its observations' angular
  errors): ~100 hypotheses a window on real hand-held data, 25 numpy calls each;
- reduce_features: linear_system.reduce's elimination of the features (the Schur complement),
  run by every closed-form solve and every refinement step;
- bearing_rows: linear_system.build_rows, the bearing equations of a window at a gyro bias;
- integrate_forces and gyro_jacobians: preintegration's Simpson integrals and their gyro-bias
  Jacobians, re-run at every gyro bias the refinement tries;
- angular_residuals, through_L and gyro_rows: refine.py's geometric residual, its Jacobian map
  and the gyro-bias columns.

Each matches the numpy code it replaced to a few ulps of its magnitude
(tests/test_init_kernels.py holds that code as the reference); the whole initialisation's
results agree with it to 1e-7 (benchmarks/init_windows.py, docs/closed_form.md "Measured").

Written in scalar loops, without array expressions, matrix products or numpy's linear algebra:
those compile numba's broadcasting and LAPACK bindings, seconds on a first run (issue 44
item 2), for 3 x 3 systems where the loops are as fast.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def solve3(A, b, x):
    """x (3,) = A^-1 b for a 3 x 3 A by Gaussian elimination with partial pivoting (LAPACK's
    getrf/getrs on 3 x 3, what numpy.linalg.solve runs); A and b are overwritten."""
    for c in range(3):
        p = c
        for r in range(c + 1, 3):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for j in range(3):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            b[c], b[p] = b[p], b[c]
        for r in range(c + 1, 3):
            f = A[r, c] / A[c, c]
            for j in range(c + 1, 3):
                A[r, j] -= f * A[c, j]
            b[r] -= f * b[c]
    for c in range(2, -1, -1):
        s = b[c]
        for j in range(c + 1, 3):
            s -= A[c, j] * x[j]
        x[c] = s / A[c, c]


@njit(cache=True, error_model="numpy")
def _feature_point(J, r, wr, lo, hi, ridge, F):
    """F (3,): one feature's weighted least squares J_f F = r_f over rows lo..hi (row weights
    wr), its 3 x 3 block with ``ridge`` x its trace + 1e-300 on the diagonal (linear_system.RIDGE)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for q in range(lo, hi):
        w = wr[q]
        j0, j1, j2 = w * J[q, 0], w * J[q, 1], w * J[q, 2]
        rq = w * r[q]
        A[0, 0] += j0 * j0
        A[0, 1] += j0 * j1
        A[0, 2] += j0 * j2
        A[1, 1] += j1 * j1
        A[1, 2] += j1 * j2
        A[2, 2] += j2 * j2
        b[0] += j0 * rq
        b[1] += j1 * rq
        b[2] += j2 * rq
    A[1, 0], A[2, 0], A[2, 1] = A[0, 1], A[0, 2], A[1, 2]
    t = ridge * (A[0, 0] + A[1, 1] + A[2, 2]) + 1e-300
    for i in range(3):
        A[i, i] += t
    solve3(A, b, F)


@njit(cache=True, error_model="numpy")
def _errors(F, lo, hi, bearing, obs_frame, P, R, R_CB, c_off, sigma, e):
    """e[lo:hi]: the angle between each measured bearing and the point F seen from its frame,
    over sigma (robust.angular_errors; behind the camera: inf). p_C = R_CB R_k^T (F - P_k) - c_off[i]
    (c_off (m, 3): robust.observation_offsets)."""
    d = np.empty(3)
    y = np.empty(3)
    for i in range(lo, hi):
        k = obs_frame[i]
        for a in range(3):
            d[a] = F[a] - P[k, a]
        for j in range(3):
            y[j] = R[k, 0, j] * d[0] + R[k, 1, j] * d[1] + R[k, 2, j] * d[2]
        px = R_CB[0, 0] * y[0] + R_CB[0, 1] * y[1] + R_CB[0, 2] * y[2] - c_off[i, 0]
        py = R_CB[1, 0] * y[0] + R_CB[1, 1] * y[1] + R_CB[1, 2] * y[2] - c_off[i, 1]
        pz = R_CB[2, 0] * y[0] + R_CB[2, 1] * y[1] + R_CB[2, 2] * y[2] - c_off[i, 2]
        bx, by, bz = bearing[i, 0], bearing[i, 1], bearing[i, 2]
        cx, cy, cz = by * pz - bz * py, bz * px - bx * pz, bx * py - by * px
        dist = math.sqrt(px * px + py * py + pz * pz)
        s = math.sqrt(cx * cx + cy * cy + cz * cz) / max(dist, 1e-12)
        e[i] = s / sigma if bx * px + by * py + bz * pz > 0 else np.inf


@njit(cache=True, error_model="numpy")
def hypothesis_test(J, H, rhs, w, obs_starts, bearing, obs_frame, theta, P, R, R_CB, c_off,
                    sigma, thr, irls_steps, cauchy, ridge):
    """robust._test of one hypothesis theta (9,) over the window's rows (J (2m, 3), H (2m, 9),
    rhs (2m,), unit weights w (2m,); observation i's rows 2i, 2i + 1; feature f's observations
    obs_starts[f] to obs_starts[f + 1]); P (q, 3) and R (q, 3, 3) the body positions under theta
    and rotations the observations are seen from, observation i's at obs_frame[i]
    (linear_system.observation_poses), R_CB and c_off (m, 3) = R_CB p_BC (plus a rig camera's
    centre: robust.observation_offsets) the camera. Per feature: ``irls_steps``
    Cauchy-reweighted fits of F0 (weights 1 / (1 + (e / cauchy)^2) + 1e-6), the observations
    within ``thr`` kept, F0 fitted once more to them, its errors tested again. Returns (inlier
    observations (m,), the sum of the inliers' e^2)."""
    m = bearing.shape[0]
    nf = obs_starts.shape[0]
    r = np.empty(2 * m)
    for q in range(2 * m):
        s = rhs[q]
        for j in range(9):
            s -= H[q, j] * theta[j]
        r[q] = s
    e = np.empty(m)
    wr = np.empty(2 * m)
    F = np.empty(3)
    inl = np.zeros(m, np.bool_)
    cost = 0.0
    for f in range(nf):
        lo = obs_starts[f]
        hi = obs_starts[f + 1] if f + 1 < nf else m
        for q in range(2 * lo, 2 * hi):
            wr[q] = w[q]
        for _ in range(irls_steps):
            _feature_point(J, r, wr, 2 * lo, 2 * hi, ridge, F)
            _errors(F, lo, hi, bearing, obs_frame, P, R, R_CB, c_off, sigma, e)
            for i in range(lo, hi):
                x = min(e[i], 1e6) / cauchy
                c = 1.0 / (1.0 + x * x) + 1e-6
                wr[2 * i] = w[2 * i] * c
                wr[2 * i + 1] = w[2 * i + 1] * c
        for i in range(lo, hi):
            c = (1.0 if e[i] < thr else 0.0) + 1e-6
            wr[2 * i] = w[2 * i] * c
            wr[2 * i + 1] = w[2 * i + 1] * c
        _feature_point(J, r, wr, 2 * lo, 2 * hi, ridge, F)
        _errors(F, lo, hi, bearing, obs_frame, P, R, R_CB, c_off, sigma, e)
        for i in range(lo, hi):
            if e[i] < thr:
                inl[i] = True
                cost += e[i] * e[i]
    return inl, cost


@njit(cache=True, error_model="numpy")
def inverse3(A, out):
    """out (3, 3) = A^-1 (solve3 on the identity's columns: getrf + getri); A is kept."""
    M = np.empty((3, 3))
    e = np.empty(3)
    x = np.empty(3)
    for c in range(3):
        for i in range(3):
            e[i] = 1.0 if i == c else 0.0
            for j in range(3):
                M[i, j] = A[i, j]
        solve3(M, e, x)
        for i in range(3):
            out[i, c] = x[i]


@njit(cache=True, error_model="numpy")
def reduce_features(J, H, r, w, starts, ridge):
    """linear_system.reduce: every feature's A = J_f^T W J_f, B = J_f^T W H_f, c = J_f^T W r_f
    (rows weighted by w, feature f's rows from starts[f] to the next start), A ridged as in
    _feature_point, and the Schur complement N = H^T W H - sum B^T A^-1 B,
    n = H^T W r - sum B^T A^-1 c. Returns (N (p, p) symmetrised, n (p,), A^-1 (N_f, 3, 3),
    B (N_f, 3, p), c (N_f, 3))."""
    R, p = H.shape
    nf = starts.shape[0]
    Ainv = np.empty((nf, 3, 3))
    B = np.zeros((nf, 3, p))
    c = np.zeros((nf, 3))
    N = np.zeros((p, p))
    n = np.zeros(p)
    A = np.empty((3, 3))
    jw = np.empty(3)
    hw = np.empty(p)
    AiB = np.empty((3, p))
    for f in range(nf):
        lo = starts[f]
        hi = starts[f + 1] if f + 1 < nf else R
        for i in range(3):
            for j in range(3):
                A[i, j] = 0.0
        for q in range(lo, hi):
            wq = w[q]
            for i in range(3):
                jw[i] = J[q, i] * wq
            for j in range(p):
                hw[j] = H[q, j] * wq
            rw = r[q] * wq
            for i in range(3):
                for j in range(3):
                    A[i, j] += jw[i] * jw[j]
                for j in range(p):
                    B[f, i, j] += jw[i] * hw[j]
                c[f, i] += jw[i] * rw
            for i in range(p):
                for j in range(p):
                    N[i, j] += hw[i] * hw[j]
                n[i] += hw[i] * rw
        t = ridge * (A[0, 0] + A[1, 1] + A[2, 2]) + 1e-300
        for i in range(3):
            A[i, i] += t
        inverse3(A, Ainv[f])
        for i in range(3):
            for j in range(p):
                AiB[i, j] = Ainv[f, i, 0] * B[f, 0, j] + Ainv[f, i, 1] * B[f, 1, j] + Ainv[f, i, 2] * B[f, 2, j]
        for i in range(p):
            for j in range(p):
                N[i, j] -= B[f, 0, i] * AiB[0, j] + B[f, 1, i] * AiB[1, j] + B[f, 2, i] * AiB[2, j]
            n[i] -= AiB[0, i] * c[f, 0] + AiB[1, i] * c[f, 1] + AiB[2, i] * c[f, 2]
    for i in range(p):
        for j in range(i + 1, p):
            s = 0.5 * (N[i, j] + N[j, i])
            N[i, j] = s
            N[j, i] = s
    return N, n, Ainv, B, c


@njit(cache=True, error_model="numpy")
def bearing_rows(U, Q, obs_frame, dt, S, M, off):
    """linear_system.build_rows: for every observation i and direction u = U[i, j] (m, c, 3),
    a = Q_k^T u (k its frame; Q (n, 3, 3) = R_C_B R_k^T), the row a^T F0 - dt a^T V0 -
    dt^2/2 a^T g + (M_k^T a)^T b_A = a^T S_k + u^T off (off = R_C_B p_B_C). Returns J (m c, 3),
    H (m c, 9), rhs (m c,)."""
    m, nc = U.shape[0], U.shape[1]
    J = np.empty((m * nc, 3))
    H = np.empty((m * nc, 9))
    rhs = np.empty(m * nc)
    for i in range(m):
        k = obs_frame[i]
        d = dt[k]
        for j in range(nc):
            q = i * nc + j
            u0, u1, u2 = U[i, j, 0], U[i, j, 1], U[i, j, 2]
            for l in range(3):
                J[q, l] = u0 * Q[k, 0, l] + u1 * Q[k, 1, l] + u2 * Q[k, 2, l]
            a0, a1, a2 = J[q, 0], J[q, 1], J[q, 2]
            for l in range(3):
                H[q, l] = -d * J[q, l]
                H[q, 3 + l] = -0.5 * d * d * J[q, l]
                H[q, 6 + l] = a0 * M[k, 0, l] + a1 * M[k, 1, l] + a2 * M[k, 2, l]
            rhs[q] = (a0 * S[k, 0] + a1 * S[k, 1] + a2 * S[k, 2]) + (u0 * off[0] + u1 * off[1] + u2 * off[2])
    return J, H, rhs


@njit(cache=True, error_model="numpy")
def _simpson_step(v, p, f0, fm, f1, h):
    """One interval of preintegration's Simpson rule on a value and its integral:
    p += h v + h^2/6 (f0 + 2 fm) (with v before the step), v += h/6 (f0 + 4 fm + f1)."""
    dp = h * v + h * h / 6.0 * (f0 + 2 * fm)
    return v + h / 6.0 * (f0 + 4 * fm + f1), p + dp


@njit(cache=True, error_model="numpy")
def integrate_forces(R, Rm, a_g, a_m, h, fi):
    """preintegration.preintegrate's integrals on the grid (G points, G-1 intervals of length
    h): f = R a_m on the grid (f_grid (G, 3), returned whole) and at the midpoints, then
    V = int f, S = int int f, VM = int R, M = int int R by the Simpson rule (_simpson_step).
    Returns (f_grid, V, S, VM, M), the last four at the grid indices ``fi`` of the frames."""
    G = R.shape[0]
    n = fi.shape[0]
    f_grid = np.empty((G, 3))
    for g in range(G):
        for i in range(3):
            f_grid[g, i] = R[g, i, 0] * a_g[g, 0] + R[g, i, 1] * a_g[g, 1] + R[g, i, 2] * a_g[g, 2]
    V = np.zeros((n, 3))
    S = np.zeros((n, 3))
    VM = np.zeros((n, 3, 3))
    M = np.zeros((n, 3, 3))
    v = np.zeros(3)
    p = np.zeros(3)
    vm = np.zeros((3, 3))
    pm = np.zeros((3, 3))
    fm = np.empty(3)
    j = 0
    for g in range(G):
        while j < n and fi[j] == g:
            for i in range(3):
                V[j, i], S[j, i] = v[i], p[i]
                for c in range(3):
                    VM[j, i, c], M[j, i, c] = vm[i, c], pm[i, c]
            j += 1
        if g == G - 1:
            break
        hg = h[g]
        for i in range(3):
            fm[i] = Rm[g, i, 0] * a_m[g, 0] + Rm[g, i, 1] * a_m[g, 1] + Rm[g, i, 2] * a_m[g, 2]
        for i in range(3):
            v[i], p[i] = _simpson_step(v[i], p[i], f_grid[g, i], fm[i], f_grid[g + 1, i], hg)
            for c in range(3):
                vm[i, c], pm[i, c] = _simpson_step(vm[i, c], pm[i, c], R[g, i, c], Rm[g, i, c], R[g + 1, i, c], hg)
    return f_grid, V, S, VM, M


@njit(cache=True, error_model="numpy")
def _cross_columns(x0, x1, x2, V, out, o):
    """out[o] (3, 3) = [x]x V (x = (x0, x1, x2)): each column of V crossed by x."""
    for c in range(3):
        out[o, 0, c] = x1 * V[2, c] - x2 * V[1, c]
        out[o, 1, c] = x2 * V[0, c] - x0 * V[2, c]
        out[o, 2, c] = x0 * V[1, c] - x1 * V[0, c]


@njit(cache=True, error_model="numpy")
def gyro_jacobians(R, Rm, f_grid, a_m, h, fi):
    """preintegration.gyro_bias_jacobians on the grid: VM = int R (and at the midpoints by the
    trapezoid over the interval's first half), the integrands [x]x VM for x = f = R a_m and the
    columns R e_i, their double integrals by the Simpson rule (_simpson_step). Returns
    (JR (n, 3, 3) = -R^T VM, D (n, 4, 3, 3): the double integrals of [f]x VM and [R e_i]x VM)
    at the frames' grid indices ``fi``."""
    G = R.shape[0]
    n = fi.shape[0]
    JR = np.empty((n, 3, 3))
    D = np.zeros((n, 4, 3, 3))
    vm = np.zeros((3, 3))
    vm_mid = np.empty((3, 3))
    g0 = np.empty((4, 3, 3))
    gm = np.empty((4, 3, 3))
    g1 = np.empty((4, 3, 3))
    v = np.zeros((4, 3, 3))
    p = np.zeros((4, 3, 3))
    _cross_columns(f_grid[0, 0], f_grid[0, 1], f_grid[0, 2], vm, g0, 0)
    for i in range(3):
        _cross_columns(R[0, 0, i], R[0, 1, i], R[0, 2, i], vm, g0, 1 + i)
    j = 0
    for g in range(G):
        while j < n and fi[j] == g:
            for a in range(3):
                for c in range(3):
                    JR[j, a, c] = -(R[g, 0, a] * vm[0, c] + R[g, 1, a] * vm[1, c] + R[g, 2, a] * vm[2, c])
            for x in range(4):
                for a in range(3):
                    for c in range(3):
                        D[j, x, a, c] = p[x, a, c]
            j += 1
        if g == G - 1:
            break
        hg = h[g]
        for a in range(3):
            for c in range(3):
                vm_mid[a, c] = vm[a, c] + hg / 4.0 * (R[g, a, c] + Rm[g, a, c])
                vm[a, c] = vm[a, c] + hg / 6.0 * (R[g, a, c] + 4 * Rm[g, a, c] + R[g + 1, a, c])
        f0 = Rm[g, 0, 0] * a_m[g, 0] + Rm[g, 0, 1] * a_m[g, 1] + Rm[g, 0, 2] * a_m[g, 2]
        f1 = Rm[g, 1, 0] * a_m[g, 0] + Rm[g, 1, 1] * a_m[g, 1] + Rm[g, 1, 2] * a_m[g, 2]
        f2 = Rm[g, 2, 0] * a_m[g, 0] + Rm[g, 2, 1] * a_m[g, 1] + Rm[g, 2, 2] * a_m[g, 2]
        _cross_columns(f0, f1, f2, vm_mid, gm, 0)
        _cross_columns(f_grid[g + 1, 0], f_grid[g + 1, 1], f_grid[g + 1, 2], vm, g1, 0)
        for i in range(3):
            _cross_columns(Rm[g, 0, i], Rm[g, 1, i], Rm[g, 2, i], vm_mid, gm, 1 + i)
            _cross_columns(R[g + 1, 0, i], R[g + 1, 1, i], R[g + 1, 2, i], vm, g1, 1 + i)
        for x in range(4):
            for a in range(3):
                for c in range(3):
                    v[x, a, c], p[x, a, c] = _simpson_step(v[x, a, c], p[x, a, c], g0[x, a, c],
                                                           gm[x, a, c], g1[x, a, c], hg)
                    g0[x, a, c] = g1[x, a, c]
    return JR, D


@njit(cache=True, error_model="numpy")
def angular_residuals(J3, H3, rhs3, F0, obs_feature, theta, sigma):
    """refine.angular_residuals: s3 = [u1, u2, b]^T p_C of every observation from its three
    rows (J3 (3m, 3), H3 (3m, 9), rhs3 (3m,)) at F0 (N_f, 3) and theta (9,); with d = |p_C|,
    D = d + s_b, e = 2 s / (sigma D) and L (m, 2, 3), the map from d s3 to d e. Returns
    (e (m, 2), L (m, 2, 3))."""
    m = obs_feature.shape[0]
    e = np.empty((m, 2))
    L = np.empty((m, 2, 3))
    s3 = np.empty(3)
    for i in range(m):
        f = obs_feature[i]
        for c in range(3):
            q = 3 * i + c
            a = J3[q, 0] * F0[f, 0] + J3[q, 1] * F0[f, 1] + J3[q, 2] * F0[f, 2]
            b = 0.0
            for j in range(9):
                b += H3[q, j] * theta[j]
            s3[c] = (a + b) - rhs3[q]
        d = max(math.sqrt(s3[0] * s3[0] + s3[1] * s3[1] + s3[2] * s3[2]), 1e-12)
        D = max(d + s3[2], 1e-12 * d)
        k = 2.0 / (sigma * D)
        for a in range(2):
            gamma = s3[a] / D
            for c in range(2):
                L[i, a, c] = ((1.0 if a == c else 0.0) - gamma * (s3[c] / d)) * k
            L[i, a, 2] = -gamma * (1 + s3[2] / d) * k
            e[i, a] = s3[a] * k
    return e, L


@njit(cache=True, error_model="numpy")
def through_L(L, X3):
    """refine.through_L: (L @ X3) (2m, q) for L (m, 2, 3) and X3 (m, 3, q)."""
    m, q = X3.shape[0], X3.shape[2]
    out = np.empty((2 * m, q))
    for i in range(m):
        for a in range(2):
            for j in range(q):
                out[2 * i + a, j] = L[i, a, 0] * X3[i, 0, j] + L[i, a, 1] * X3[i, 1, j] + L[i, a, 2] * X3[i, 2, j]
    return out


@njit(cache=True, error_model="numpy")
def gyro_rows(U3, L, p_C, R_BC, p_BC, JR, dP, R, obs_frame):
    """refine.gyro_columns per observation: y = R_B_C p_C + p_B_C (= R_k^T (F0 - P_k)),
    d p_C / d delta = R_B_C^T ([y]x JR_k - R_k^T dP_k), its three directions U3 and then L.
    Returns d e / d b_g (2m, 3)."""
    m = obs_frame.shape[0]
    out = np.empty((2 * m, 3))
    db = np.empty((3, 3))
    dc = np.empty((3, 3))
    x3 = np.empty((3, 3))
    y = np.empty(3)
    for i in range(m):
        k = obs_frame[i]
        for a in range(3):
            y[a] = (R_BC[a, 0] * p_C[i, 0] + R_BC[a, 1] * p_C[i, 1] + R_BC[a, 2] * p_C[i, 2]) + p_BC[a]
        for c in range(3):
            # [y]x JR_k column c, minus R_k^T dP_k column c
            db[0, c] = (y[1] * JR[k, 2, c] - y[2] * JR[k, 1, c]) - (R[k, 0, 0] * dP[k, 0, c] + R[k, 1, 0] * dP[k, 1, c] + R[k, 2, 0] * dP[k, 2, c])
            db[1, c] = (y[2] * JR[k, 0, c] - y[0] * JR[k, 2, c]) - (R[k, 0, 1] * dP[k, 0, c] + R[k, 1, 1] * dP[k, 1, c] + R[k, 2, 1] * dP[k, 2, c])
            db[2, c] = (y[0] * JR[k, 1, c] - y[1] * JR[k, 0, c]) - (R[k, 0, 2] * dP[k, 0, c] + R[k, 1, 2] * dP[k, 1, c] + R[k, 2, 2] * dP[k, 2, c])
        for a in range(3):
            for c in range(3):
                dc[a, c] = R_BC[0, a] * db[0, c] + R_BC[1, a] * db[1, c] + R_BC[2, a] * db[2, c]
        for t in range(3):
            for c in range(3):
                x3[t, c] = U3[i, t, 0] * dc[0, c] + U3[i, t, 1] * dc[1, c] + U3[i, t, 2] * dc[2, c]
        for a in range(2):
            for c in range(3):
                out[2 * i + a, c] = L[i, a, 0] * x3[0, c] + L[i, a, 1] * x3[1, c] + L[i, a, 2] * x3[2, c]
    return out
