"""The closed form's compiled kernels (vigraph/init/kernels.py) against the numpy code they
replaced (kept here as the reference, as it was at 64559f1), on a noisy window with outliers
and a gyro bias.

Tolerances: the kernels sum in another order than numpy's batched products, so they agree to
a few ulps of each quantity's magnitude; RTOL = 1e-12 x the largest entry is ~5000 ulps,
far below any effect on the solution, and far above what a reordering leaves for sums of a
few hundred terms of one sign (the rows are sums of 3-9 products, the grams of at most one
feature's rows)."""

import numpy as np
import pytest

from tests.test_init import sim, window
from vigraph.config import InitConfig
from vigraph.geometry import cross, skew, tangent_basis
from vigraph.init import initializer as I
from vigraph.init import refine, robust
from vigraph.init.linear_system import RIDGE, build_rows, camera_points, feature_grams, reduce, row_starts
from vigraph.init.preintegration import gyro_bias_jacobians, preintegrate
from vigraph.init.refine import State

RTOL = 1e-12


def close(a, b, rtol=RTOL):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    scale = max(np.abs(b[np.isfinite(b)]).max(initial=0.0), 1e-300)
    both = np.isfinite(b)
    assert np.array_equal(np.isfinite(a), both)
    assert np.abs(a[both] - b[both]).max(initial=0.0) <= rtol * scale


@pytest.fixture(scope="module")
def case():
    res = sim("msckf-circle", ["camera.outlier_rate=0.05", "imu.gyro_bias=[0.01, 0.02, -0.03]"],
              noise=True, seed=4)
    cfg = InitConfig(pixel_noise=res.pixel_noise)
    win = window(res, 20 + 4 * np.arange(10), cfg)
    b_g = np.array([0.004, -0.002, 0.007])
    pre = preintegrate(res.imu, win.frame_t_ns, b_g)
    rng = np.random.default_rng(0)
    theta = np.r_[rng.normal(size=3), 9.81 * np.array([0.1, -0.2, -0.97]), 0.05 * rng.normal(size=3)]
    F0 = rng.normal(size=(win.n_features, 3)) + np.array([0, 0, 4.0])
    return res, win, pre, theta, F0


# --- the numpy reference (64559f1) ---------------------------------------------------------

def ref_ridged(A):
    return A + (RIDGE * np.trace(A, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(3)


def ref_build_rows(win, pre, U=None):
    R_CB = win.T_B_C[:3, :3].T
    Q = R_CB @ np.swapaxes(pre.R, 1, 2)
    U = tangent_basis(win.bearing) if U is None else U
    k = win.obs_frame
    a = U @ Q[k]
    dt = pre.dt[k][:, None, None]
    H = np.concatenate([-dt * a, -0.5 * dt * dt * a, a @ pre.M[k]], axis=2)
    rhs = (a @ pre.S[k][:, :, None])[:, :, 0] + U @ (R_CB @ win.T_B_C[:3, 3])
    return a.reshape(-1, 3), H.reshape(-1, 9), rhs.reshape(-1)


def ref_reduce(J, H, r, w, starts):
    Jw, Hw, rw = J * w[:, None], H * w[:, None], r * w
    Gr = feature_grams(np.concatenate([Jw, Hw, rw[:, None]], axis=1), starts)
    A, B, c = Gr[:, :3, :3], Gr[:, :3, 3:-1], Gr[:, :3, -1]
    HH = Gr[:, 3:, 3:].sum(axis=0)
    Ainv = np.linalg.inv(ref_ridged(A))
    AinvB = Ainv @ B
    N = HH[:-1, :-1] - np.einsum("fip,fiq->pq", B, AinvB)
    n = HH[:-1, -1] - np.einsum("fip,fi->p", AinvB, c)
    return 0.5 * (N + N.T), n, Ainv, B, c


def ref_integrals(pre, a_g):
    h, R, Rm = pre.h, pre.grid_R, pre.mid_R

    def integrate(f0, fm, f1):
        hh = h.reshape((-1,) + (1,) * (f0.ndim - 1))
        v = np.concatenate([np.zeros((1,) + f0.shape[1:]), np.cumsum(hh / 6.0 * (f0 + 4 * fm + f1), axis=0)])
        dp = hh * v[:-1] + hh * hh / 6.0 * (f0 + 2 * fm)
        return v, np.concatenate([np.zeros((1,) + f0.shape[1:]), np.cumsum(dp, axis=0)])
    f_grid = np.einsum("nij,nj->ni", R, a_g)
    f_mid = np.einsum("nij,nj->ni", Rm, pre.mid_a)
    V, S = integrate(f_grid[:-1], f_mid, f_grid[1:])
    VM, M = integrate(R[:-1], Rm, R[1:])
    fi = pre.frame_grid_index
    return f_grid, V[fi], S[fi], VM[fi], M[fi], integrate, VM


def ref_gyro_jacobians(pre, a_g):
    h, R, Rm = pre.h, pre.grid_R, pre.mid_R
    *_, integrate, VM = ref_integrals(pre, a_g)
    VM_mid = VM[:-1] + h[:, None, None] / 4.0 * (R[:-1] + Rm)
    f_mid = np.einsum("nij,nj->ni", Rm, pre.mid_a)
    x_grid = np.concatenate([pre.grid_f[:, None, :], np.swapaxes(R, 1, 2)], axis=1)
    x_mid = np.concatenate([f_mid[:, None, :], np.swapaxes(Rm, 1, 2)], axis=1)
    g_grid = skew(x_grid) @ VM[:, None]
    g_mid = skew(x_mid) @ VM_mid[:, None]
    fi = pre.frame_grid_index
    D = integrate(g_grid[:-1], g_mid, g_grid[1:])[1][fi]
    return -np.swapaxes(R[fi], 1, 2) @ VM[fi], D[:, 0], D[:, 1:]


def ref_angular_residuals(win, rows3, F0, theta):
    m = len(win.obs_frame)
    s3 = ((rows3.J.reshape(m, 3, 3) @ F0[win.obs_feature][:, :, None])[:, :, 0]
          + rows3.H.reshape(m, 3, 9) @ theta - rows3.rhs.reshape(m, 3))
    d = np.maximum(np.linalg.norm(s3, axis=1), 1e-12)
    D = np.maximum(d + s3[:, 2], 1e-12 * d)
    k = 2.0 / (win.pixel_sigma_rad * D)
    s = s3[:, :2]
    gamma = s / D[:, None]
    L = np.zeros((m, 2, 3))
    L[:, :, :2] = np.eye(2) - gamma[:, :, None] * (s / d[:, None])[:, None, :]
    L[:, :, 2] = -gamma * (1 + s3[:, 2] / d)[:, None]
    return s * k[:, None], L * k[:, None, None]


def ref_gyro_columns(win, pre, st, rows3, L, jac):
    k = win.obs_frame
    R_BC, p_BC = win.T_B_C[:3, :3], win.T_B_C[:3, 3]
    y = camera_points(win, pre, st.F0, st.theta()) @ R_BC.T + p_BC
    dP = (jac.JS - jac.JMb(st.b_a))[k]
    d_body = skew(y) @ jac.JR[k] - np.swapaxes(pre.R[k], 1, 2) @ dP
    return (L @ (rows3.U @ (R_BC.T @ d_body))).reshape(2 * len(L), -1)


def ref_angular_errors(win, pre, theta, F0):
    p_C = camera_points(win, pre, F0, theta)
    d = np.linalg.norm(p_C, axis=1)
    e = np.linalg.norm(cross(win.bearing, p_C), axis=1) / np.maximum(d, 1e-12) / win.pixel_sigma_rad
    return np.where(np.sum(win.bearing * p_C, axis=1) > 0, e, np.inf)


def ref_features_given(J, H, r, w, starts, theta):
    G = feature_grams(np.concatenate([J * w[:, None], ((r - H @ theta) * w)[:, None]], axis=1), starts)
    return np.linalg.solve(ref_ridged(G[:, :3, :3]), G[:, :3, 3:4])[:, :, 0]


def ref_test(win, pre, J, H, rhs, starts, w, theta, thr):
    """(inliers, errors, each observation's feature has >= 3 inliers after the re-weighting)."""
    wr = w
    for _ in range(robust.IRLS_STEPS):
        F0 = ref_features_given(J, H, rhs, wr, starts, theta)
        e = ref_angular_errors(win, pre, theta, F0)
        wr = w * np.repeat(1.0 / (1.0 + (np.minimum(e, 1e6) / robust.CAUCHY_SIGMA) ** 2) + 1e-6, 2)
    inl = e < thr
    posed = np.bincount(win.obs_feature, weights=inl, minlength=win.n_features)[win.obs_feature] >= 3
    F0 = ref_features_given(J, H, rhs, w * (np.repeat(inl, 2) + 1e-6), starts, theta)
    e = ref_angular_errors(win, pre, theta, F0)
    return e < thr, e, posed


# --- the kernels against it ---------------------------------------------------------------

def test_bearing_rows_equal_numpy(case):
    _, win, pre, *_ = case
    for U in (None, win.directions):
        rows = build_rows(win, pre, U)
        for got, want in zip((rows.J, rows.H, rows.rhs), ref_build_rows(win, pre, U)):
            close(got, want)


def test_reduction_equals_numpy(case):
    _, win, pre, *_ = case
    rows = build_rows(win, pre)
    w = np.random.default_rng(1).uniform(0.5, 2.0, len(rows.rhs))
    red = reduce(rows.J, rows.H, rows.rhs, w, row_starts(win))
    N, n, Ainv, B, c = ref_reduce(rows.J, rows.H, rows.rhs, w, row_starts(win))
    # N is a difference of large terms (the Schur complement): its scale is that of H^T W H
    close(red.N, N, RTOL * np.abs(rows.H * w[:, None]).max() ** 2 * len(w) / np.abs(N).max())
    for got, want in ((red.n, n), (red.Ainv, Ainv), (red.B, B), (red.c, c)):
        close(got, want, 1e-10)  # through A^-1, ill-conditioned for far features


def test_preintegration_integrals_equal_numpy(case):
    res, win, pre, *_ = case
    from vigraph.init.preintegration import _grid_readings
    _, y_grid, _, _ = _grid_readings(res.imu, np.asarray(win.frame_t_ns, np.int64).tobytes())
    a_g = y_grid[:, 3:]
    f_grid, V, S, VM, M, *_ = ref_integrals(pre, a_g)
    for got, want in ((pre.grid_f, f_grid), (pre.V, V), (pre.S, S), (pre.VM, VM), (pre.M, M)):
        close(got, want)


def test_gyro_bias_jacobians_equal_numpy(case):
    res, win, pre, *_ = case
    from vigraph.init.preintegration import _grid_readings
    _, y_grid, _, _ = _grid_readings(res.imu, np.asarray(win.frame_t_ns, np.int64).tobytes())
    jac = gyro_bias_jacobians(pre)
    for got, want in zip((jac.JR, jac.JS, jac.K), ref_gyro_jacobians(pre, y_grid[:, 3:])):
        close(got, want)


def test_angular_residuals_and_gyro_columns_equal_numpy(case):
    _, win, pre, theta, F0 = case
    st = State(theta[0:3], theta[3:6], theta[6:9], pre.b_g, F0)
    rows3, e, L = refine.angular_residuals(win, pre, st)
    e_ref, L_ref = ref_angular_residuals(win, rows3, F0, theta)
    close(e, e_ref)
    close(L, L_ref)
    jac = gyro_bias_jacobians(pre)
    close(refine.gyro_columns(win, pre, st, rows3, L, jac), ref_gyro_columns(win, pre, st, rows3, L, jac))


def test_hypothesis_test_equals_numpy(case):
    """The same inliers as numpy's test wherever a feature keeps >= 3 inliers after the
    re-weighting (its last fit well posed; with one or two inliers the 1e-6 weights of the rest
    decide it, and ulps move it: RANSAC drops such a feature, clean_window), and the same cost
    up to those features' inliers (each e < thr)."""
    res, win, pre, *_ = case
    cfg = InitConfig(pixel_noise=res.pixel_noise)
    thr = cfg.outlier_sigma
    rows = build_rows(win, pre)
    starts = row_starts(win)
    w = np.full(len(rows.rhs), 1.0 / win.pixel_sigma_rad)
    # a hypothesis near the truth (the full closed form) and a poor one
    model = I._Model(True, 9.81, False, np.zeros(3), 0.0, cfg.rank_tol)
    (_, theta, _), *_ = I._linear(win, pre, rows, w, model)[0]
    for th in (theta, theta + np.r_[0.01, -0.01, 0.005, 0, 0, 0, 0, 0, 0]):
        inl, cost = robust._test(win, pre, rows, starts, w, th, thr)
        inl_ref, e_ref, posed = ref_test(win, pre, rows.J, rows.H, rows.rhs, starts, w, th, thr)
        assert posed.mean() > 0.5  # most features compared
        assert not np.any(np.abs(e_ref[posed & np.isfinite(e_ref)] - thr) < 1e-9)
        assert np.array_equal(inl[posed], inl_ref[posed])
        assert 0 < inl.sum() < len(inl)  # outliers are found: the test discriminates
        ref_cost = float(np.sum(e_ref[inl_ref] ** 2))
        slack = thr ** 2 * (inl[~posed].sum() + inl_ref[~posed].sum())
        assert abs(cost - ref_cost) <= slack + 1e-10 * ref_cost
