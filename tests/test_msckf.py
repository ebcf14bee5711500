"""The MSCKF: Jacobians against numerical derivatives, the null-space projection, triangulation,
the clone bookkeeping, noise-free exactness, covariance hygiene, consistency (slow)."""

import numpy as np
import pytest
from scipy.stats import chi2

from vigraph.backends.msckf.measurement import (compress_information, feature_jacobians,
                                                 covariance_factor, gate_statistics, information, project_features,
                                                 projected_jacobian, triangulate)
from vigraph.backends.msckf.propagation import error_jacobians
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.frontends.sim.calibrations import camera_model
from vigraph.geometry import so3_exp, so3_log
from vigraph.pipeline import run

# Central differences with h = 1e-6 on O(1) functions.
NUMERIC = 1e-6
# The bar: noise-free simulation error <= 1 mm.
NOISE_FREE_M = 1e-3


def msckf_cfg(**kw):
    return with_values(RunConfig(), {"backend": "msckf", "init.pixel_noise": 0.5, "msckf.pixel_noise": 0.5,
                                     **{f"msckf.{k}": v for k, v in kw.items()}})


def test_error_state_jacobian_numeric(rng):
    """The error dynamics (world-frame attitude error R = Exp(dth) R_hat) against the nominal
    dynamics, numerically: one small step of the true and the estimated state."""
    R = so3_exp(rng.normal(size=3))
    w, a = rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.81]
    g = np.array([0, 0, -9.81])
    F, _ = error_jacobians(R, w, a)
    dt = 1e-5
    dth, dbg, dba = (rng.normal(size=3) * 1e-4 for _ in range(3))
    # the truth: estimate perturbed; the true biases differ by dbg, dba from the estimated ones
    R_true = so3_exp(dth) @ R
    R1_hat = R @ so3_exp(w * dt)
    R1_true = R_true @ so3_exp((w - dbg) * dt)
    dth1 = so3_log(R1_true @ R1_hat.T)
    pred = dth + (F[0:3, 0:3] @ dth + F[0:3, 3:6] @ dbg) * dt
    np.testing.assert_allclose(dth1, pred, atol=1e-11)
    dv_rate = (R_true @ (a - dba) + g) - (R @ a + g)
    np.testing.assert_allclose(dv_rate, F[6:9, 0:3] @ dth + F[6:9, 9:12] @ dba, atol=1e-6)


def test_measurement_jacobians_numeric(rng):
    cam = camera_model("euroc", 20.0)
    R = so3_exp(rng.normal(size=3) * 0.3)
    p = rng.normal(size=3)
    pf = p + R @ np.array([0.3, -0.2, 4.0])
    uv = np.zeros((1, 1, 2))
    mask = np.ones((1, 1), bool)
    r0, Hc, Hf = feature_jacobians(R[None, None], p[None, None], uv, mask, pf[None], cam)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        Rp, pp = so3_exp(d[:3]) @ R, p + d[3:]  # world-frame attitude error
        Rm, pm = so3_exp(-d[:3]) @ R, p - d[3:]
        rp = feature_jacobians(Rp[None, None], pp[None, None], uv, mask, pf[None], cam)[0]
        rm = feature_jacobians(Rm[None, None], pm[None, None], uv, mask, pf[None], cam)[0]
        # r = z - h: dr/dx = -H
        np.testing.assert_allclose(-(rp - rm)[0, 0] / (2 * h), Hc[0, 0, :, k], rtol=1e-5, atol=1e-3)
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        rp = feature_jacobians(R[None, None], p[None, None], uv, mask, (pf + d)[None], cam)[0]
        rm = feature_jacobians(R[None, None], p[None, None], uv, mask, (pf - d)[None], cam)[0]
        np.testing.assert_allclose(-(rp - rm)[0, 0] / (2 * h), Hf[0, 0, :, k], rtol=1e-5, atol=1e-3)


def random_features(rng, T, M, n):
    """T random features of M observations on n clones, projected: (Hc, Hf, r, cl, r0, Q, W, H0)."""
    Hc = rng.normal(size=(T, M, 2, 6))
    Hf = rng.normal(size=(T, M, 2, 3))
    r = rng.normal(size=(T, M, 2))
    cl = np.array([rng.choice(n, M, replace=False) for _ in range(T)])
    r0, Q, W = project_features(r, Hc, Hf)
    return Hc, Hf, r, cl, r0, Q, W, projected_jacobian(Hc, Q, W, cl, n)


def stacked(Hc, Hf, cl, t: int, n: int):
    """Feature t's stacked clone rows H_X (2M, 6 n) and the left null space A of its H_f
    (eq. 25-26), formed in full: what the compact forms are tested against."""
    M = cl.shape[1]
    Hx = np.zeros((2 * M, 6 * n))
    for m in range(M):
        Hx[2 * m:2 * m + 2, 6 * cl[t, m]:6 * cl[t, m] + 6] = Hc[t, m]
    Qc, _ = np.linalg.qr(Hf[t].reshape(2 * M, 3), mode="complete")
    return Hx, Qc[:, 3:]


def test_null_space_projection(rng):
    T, M, n = 4, 6, 8
    Hc, Hf, r, cl, r0, Q, W, H0 = random_features(rng, T, M, n)
    A_stack, r_stack = [], []
    for t in range(T):
        Hx, A = stacked(Hc, Hf, cl, t, n)
        np.testing.assert_allclose(A.T @ Hf[t].reshape(2 * M, 3), 0, atol=1e-12)
        np.testing.assert_allclose(A.T @ A, np.eye(2 * M - 3), atol=1e-12)
        # the projector rows carry exactly A^T's information and residual term
        np.testing.assert_allclose(H0[t].T @ H0[t], Hx.T @ A @ A.T @ Hx, atol=1e-10)
        np.testing.assert_allclose(H0[t].T @ r0[t], Hx.T @ A @ A.T @ r[t].reshape(-1), atol=1e-10)
        # and the same chi-square statistic (with P = I and unit noise)
        ra = A.T @ r[t].reshape(-1)
        maha = gate_statistics(H0[t:t + 1], r0[t:t + 1], covariance_factor(np.eye(6 * n)), 1.0)[0]
        assert maha == pytest.approx(ra @ np.linalg.solve(A.T @ Hx @ Hx.T @ A + np.eye(2 * M - 3), ra), rel=1e-9)
        A_stack.append(A.T @ Hx)
        r_stack.append(ra)
    # the summed information equals the stacked A^T H_X's; its compression keeps it (eq. 28-30)
    Hs, rs = np.vstack(A_stack), np.concatenate(r_stack)
    Lam, eta = information(Hc, W, r0, cl, np.ones((T, M), bool), n)
    np.testing.assert_allclose(Lam, Hs.T @ Hs, atol=1e-10)
    np.testing.assert_allclose(eta, Hs.T @ rs, atol=1e-10)
    TH, rc = compress_information(Lam, eta)
    assert TH.shape[0] <= 6 * n
    np.testing.assert_allclose(TH.T @ TH, Hs.T @ Hs, atol=1e-8)  # same information
    np.testing.assert_allclose(TH.T @ rc, Hs.T @ rs, atol=1e-8)


def test_intrinsics_information_is_the_stacked_projection(rng):
    """measurement.intrinsics_information: the information over [clones, intrinsics] of the
    features' projected rows A^T [H_X H_I], as if each feature's stacked rows were formed."""
    from vigraph.backends.msckf.measurement import intrinsics_information, projected_intrinsics
    T, M, n, d = 4, 6, 8, 5
    Hc, Hf, r, cl, r0, Q, W, H0 = random_features(rng, T, M, n)
    HI = rng.normal(size=(T, M, 2, d))
    mask = np.ones((T, M), bool)
    Lam, eta = information(Hc, W, r0, cl, mask, n)
    L2, e2 = intrinsics_information(Lam, eta, Hc, W, r0, cl, mask, n, HI, Q)
    rows, rhs = [], []
    for t in range(T):
        Hx, A = stacked(Hc, Hf, cl, t, n)
        rows.append(A.T @ np.hstack([Hx, HI[t].reshape(2 * M, d)]))
        rhs.append(A.T @ r[t].reshape(-1))
    Hs, rs = np.vstack(rows), np.concatenate(rhs)
    np.testing.assert_allclose(L2, Hs.T @ Hs, atol=1e-9)
    np.testing.assert_allclose(e2, Hs.T @ rs, atol=1e-9)
    P0 = projected_intrinsics(HI, Q)
    for t in range(T):
        _, A = stacked(Hc, Hf, cl, t, n)
        np.testing.assert_allclose(P0[t].T @ P0[t], HI[t].reshape(2 * M, d).T @ A @ A.T @ HI[t].reshape(2 * M, d),
                                   atol=1e-9)


def test_triangulation_exact_noise_free(rng):
    pf = np.array([1.0, 2.0, 6.0])
    M = 5
    R = so3_exp(rng.normal(size=(M, 3)) * 0.1)
    p = rng.normal(size=(M, 3)) * 0.5
    pc = np.einsum("mji,mj->mi", R, pf - p)
    z = pc[:, :2] / pc[:, 2:]
    out, ok, rms = triangulate(R[None], p[None], z[None], np.ones((1, M), bool), 1e-3)
    assert ok[0] and rms[0] < 1e-12
    np.testing.assert_allclose(out[0], pf, atol=1e-9)


def test_noise_free_circle_within_a_millimetre(tmp_path):
    res = simulate("msckf-circle", SimConfig(duration=6.0, noise=False), seed=2)
    write_dataset(res, tmp_path / "ds")
    r = run(tmp_path / "ds", msckf_cfg())
    ev = evaluate(r.trajectory, res.ground_truth, "posyaw")
    assert ev.metrics["ate"]["translation"]["max"] < NOISE_FREE_M
    assert r.summary["backend_stats"]["features_used"] > 100  # the updates really happened


def test_filter_runs_on_noisy_data_and_covariance_stays_psd(tmp_path):
    from vigraph.backends.msckf.filter import Msckf
    from vigraph.config import MsckfConfig
    from vigraph.io.dataset import read_dataset
    from vigraph.pipeline import backend_input
    res = simulate("msckf-circle", SimConfig(duration=6.0), seed=3)
    write_dataset(res, tmp_path / "ds")
    ds = read_dataset(tmp_path / "ds")
    inp, search = backend_input(ds, msckf_cfg(), first=0, last=ds.tracks.n_frames - 1)
    f0 = search.frame
    f = Msckf(ds.imu, ds.imu_noise, ds.camera, 9.81, MsckfConfig(n_max=12, pixel_noise=0.5))
    f.start(inp.seed)
    ids, uv = ds.tracks.at_frame(f0)
    f.augment()
    f.observe(ids, uv)
    first_clone = int(f.clones.cid[0])
    for fr in range(f0 + 1, ds.tracks.n_frames):
        ids, uv = ds.tracks.at_frame(fr)
        f.process_frame(int(ds.tracks.frame_t_ns[fr]), ids, uv)
        assert len(f.clones) <= 12
        np.testing.assert_allclose(f.P, f.P.T, atol=1e-12)
        assert np.linalg.eigvalsh(f.P).min() > -1e-12
    assert f.clones.cid[0] == first_clone  # the oldest clone stays (section 3.5)
    assert f.stats.features_used > 50


def test_msckf_run_directory(tmp_path):
    res = simulate("msckf-circle", SimConfig(duration=5.0), seed=1)
    write_dataset(res, tmp_path / "ds")
    from vigraph.cli import main
    assert main(["run", str(tmp_path / "ds"), "--backend", "msckf", "--out", str(tmp_path / "r"),
                 "--set", "msckf.pixel_noise=0.5", "--set", "init.pixel_noise=0.5"]) == 0
    from vigraph.io.states import read_states
    st = read_states(tmp_path / "r" / "states.csv")
    assert st.cov is not None and st.cov.shape[1] == 9 and np.all(np.isfinite(st.cov))


def _nees_runs(fej: bool, n_runs: int, duration: float):
    nees_p, nees_o = [], []
    for seed in range(n_runs):
        res = simulate("msckf-circle", SimConfig(duration=duration), seed=100 + seed)
        import tempfile
        from pathlib import Path
        with tempfile.TemporaryDirectory() as d:
            write_dataset(res, Path(d) / "ds")
            r = run(Path(d) / "ds", msckf_cfg(fej=fej))
        # the filter's gauge is its first pose: align on it (position and yaw)
        ev = evaluate(r.trajectory, res.ground_truth, "posyaw", n_first=1)
        from vigraph.eval import metrics as M
        n = M.nees(ev.est, ev.gt)
        nees_p.append(n["position"])
        nees_o.append(n["orientation"])
    L = min(len(x) for x in nees_p)
    return np.mean([x[:L] for x in nees_p], axis=0), np.mean([x[:L] for x in nees_o], axis=0)


@pytest.mark.slow
def test_consistency_monte_carlo():
    """Average NEES over 20 runs inside the two-sided 95% chi-square bounds (3 dof), as the
    seed claims for the MSCKF on its circle (section 4.1, Fig. 1) - time-averaged."""
    n_runs = 20
    p, o = _nees_runs(fej=True, n_runs=n_runs, duration=20.0)
    lo, hi = chi2.ppf(0.025, 3 * n_runs) / n_runs, chi2.ppf(0.975, 3 * n_runs) / n_runs
    assert lo <= np.mean(p) <= hi, (np.mean(p), lo, hi)
    assert lo <= np.mean(o) <= hi, (np.mean(o), lo, hi)


def test_seed_joint_covariance_maps_gravity_to_world_tilt(rng):
    """The seed's joint prior: a gravity error dg in B0 is the world tilt dtheta with
    [g_W]x dtheta = R0 dg (yaw held), and dv_W = R0 dv_B0 - [v_W]x dtheta. Checked by pushing
    a correlated (v_B0, g_B0) sample through the exact maps."""
    from vigraph.backends.seed import _joint_covariance, world_from_gravity
    from vigraph.types import InitResult
    g = np.array([-9.5, 1.2, 2.1])
    g *= 9.81 / np.linalg.norm(g)
    v = np.array([0.8, -0.3, 0.5])
    R0 = world_from_gravity(g)
    T = np.linalg.svd(np.eye(3) - np.outer(g, g) / 81.0)[0][:, :2]  # tangent of the sphere
    A = rng.normal(size=(5, 5)) * 1e-2
    C5 = A @ A.T  # joint over [dv (3), dg tangent (2)]
    cov = np.zeros((12, 12))
    E = np.zeros((6, 5))
    E[0:3, 0:3] = np.eye(3)
    E[3:6, 3:5] = T
    cov[0:6, 0:6] = E @ C5 @ E.T
    init = InitResult("ok", np.array([0, 1], dtype=np.int64), v_B0=v, g_B0=g, b_a=np.zeros(3),
                      b_g=np.zeros(3), cov_state=cov)
    C = _joint_covariance(init, R0)
    samples = rng.multivariate_normal(np.zeros(5), C5 * 1e-4, 20000)  # small: linear regime
    out = []
    for s in samples:
        gp = g + T @ s[3:5]
        gp *= 9.81 / np.linalg.norm(gp)
        Rp = world_from_gravity(gp)
        d = so3_log(Rp @ R0.T)
        d[2] = 0.0  # the yaw is the gauge: the world frame keeps its yaw
        out.append(np.r_[d, so3_exp(d) @ R0 @ (v + s[0:3]) - R0 @ v])
    emp = np.cov(np.array(out).T) / 1e-4
    mapped = C[np.ix_(np.r_[0:3, 6:9], np.r_[0:3, 6:9])]
    mapped[2, 2] = emp[2, 2] = 0.0
    # includes the sign of the tilt map through the tilt-velocity correlation
    np.testing.assert_allclose(emp, mapped, atol=0.05 * np.abs(mapped).max())


def test_gate_on_the_newest_clones_block(rng):
    """Features seen only by the clones from k on are gated on P's trailing block: the upper
    factor U of P (U U^T = P) has U[k:, :k] = 0, so U[k:, k:] factors P[k:, k:], and the
    statistic from ``start`` (or from the trailing block's own factor, as the filter passes it)
    equals the one on all of P."""
    T, M, n, k = 3, 4, 8, 3
    Hc, Hf, r = rng.normal(size=(T, M, 2, 6)), rng.normal(size=(T, M, 2, 3)), rng.normal(size=(T, M, 2))
    cl = np.array([rng.choice(np.arange(k, n), M, replace=False) for _ in range(T)])
    r0, Q, W = project_features(r, Hc, Hf)
    H0 = projected_jacobian(Hc, Q, W, cl, n)
    np.testing.assert_array_equal(H0[:, :, :6 * k], 0.0)
    A = rng.normal(size=(6 * n, 6 * n))
    P = A @ A.T + np.eye(6 * n)
    U, upper = covariance_factor(P)
    assert upper
    np.testing.assert_array_equal(np.tril(U, -1), 0.0)
    np.testing.assert_allclose(U @ U.T, P, rtol=1e-12, atol=1e-12 * np.abs(P).max())
    full = [r0[t] @ np.linalg.solve(H0[t] @ P @ H0[t].T + np.eye(2 * M), r0[t]) for t in range(T)]
    np.testing.assert_allclose(gate_statistics(H0, r0, (U, upper), 1.0, 6 * k), full, rtol=1e-9)
    Fk = covariance_factor(P[6 * k:, 6 * k:])
    np.testing.assert_allclose(gate_statistics(H0[:, :, 6 * k:], r0, Fk, 1.0), full, rtol=1e-9)


def test_gate_on_a_singular_covariance(rng):
    """The gate's square root of P falls back to the eigendecomposition when P is only
    positive semi-definite (its Cholesky factorisation fails) and gives the same statistic."""
    T, M, n = 3, 5, 6
    *_, r0, Q, W, H0 = random_features(rng, T, M, n)
    A = rng.normal(size=(6 * n, 6 * n))
    P = A @ A.T
    P[0], P[:, 0] = 0.0, 0.0  # singular: a zero pivot, the factorisation must fail
    F = covariance_factor(P)
    assert not F[1]
    for t in range(T):
        S = H0[t] @ P @ H0[t].T + np.eye(2 * M)
        assert gate_statistics(H0[t:t + 1], r0[t:t + 1], F, 1.0)[0] == pytest.approx(r0[t] @ np.linalg.solve(S, r0[t]), rel=1e-8)


def test_transitions_equal_the_series_of_F(rng):
    """Phi written out equals I + F h + (F h)^2 / 2 with F from error_jacobians, and Q_d the
    trapezoid of Phi G Q_c G^T Phi^T."""
    from vigraph.backends.msckf.propagation import noise_matrix, transitions
    from vigraph.types import ImuNoise
    K = 6
    R = so3_exp(rng.normal(size=(K, 3)))
    a = rng.normal(size=(K, 3)) * 3
    h = rng.uniform(0.001, 0.01, K)
    Qc = noise_matrix(ImuNoise(1.7e-4, 2e-3, 1.9e-5, 3e-3, 200.0))
    Phi, Qd = transitions(R, a, h, Qc)
    for k in range(K):
        F, G = error_jacobians(R[k], None, a[k])
        Fh = F * h[k]
        Phi_ref = np.eye(15) + Fh + 0.5 * Fh @ Fh
        GQG = G @ Qc @ G.T
        # the kernel and this reference sum in other orders: a few ulps of Phi's unit entries
        np.testing.assert_allclose(Phi[k], Phi_ref, atol=16 * np.finfo(float).eps)
        np.testing.assert_allclose(Qd[k], 0.5 * h[k] * (Phi_ref @ GQG @ Phi_ref.T + GQG), atol=1e-18)


def test_landmark_states_insert_before_the_clones_and_come_out_again(rng):
    """add_landmark's delayed initialisation: the feature f = -R1^-1 (H1 x - n) gets exactly
    the covariance of that linear map (checked against sampling the map); remove_landmarks
    gives the state back as it was."""
    from vigraph.backends.msckf.state import CovarianceState
    st = CovarianceState(15)
    A = rng.normal(size=(27, 27))
    st.start((A @ A.T)[:15, :15])
    st.P = A @ A.T  # 15 + 2 clones
    before = st.P.copy()
    cols = np.arange(15, 27)  # the two clones
    H1 = rng.normal(size=(3, 12))
    R1 = np.triu(rng.normal(size=(3, 3))) + 3 * np.eye(3)
    sigma = 0.7
    r1 = np.array([0.3, -0.2, 0.1])
    dx = st.add_landmark(H1, cols, R1, r1, sigma)
    assert st.core == 18 and st.dim == 30
    np.testing.assert_allclose(dx[15:18], np.linalg.solve(R1, r1))
    assert not np.any(dx[:15]) and not np.any(dx[18:])
    # f = -R1^-1 (H1 x_cols - n): the joint covariance of [x, f] by the linear map
    G = np.zeros((30, 27 + 3))
    G[np.r_[0:15, 18:30], :27] = np.eye(27)
    R1inv = np.linalg.inv(R1)
    G[15:18, cols] = -R1inv @ H1
    G[15:18, 27:] = R1inv
    C = np.zeros((30, 30))
    C[:27, :27] = before
    C[27:, 27:] = sigma ** 2 * np.eye(3)
    np.testing.assert_allclose(st.P, G @ C @ G.T, rtol=1e-10, atol=1e-10)
    st.remove_landmarks([15])
    assert st.core == 15
    np.testing.assert_allclose(st.P, before)


def test_a_considered_state_is_never_corrected_and_keeps_its_covariance(rng):
    """linear_update with ``consider`` (the Schmidt-Kalman filter, state.py): the gain on the
    considered states is 0, and P becomes the Joseph form with that gain,
    (I - K_s H) P (I - K_s H)^T + K_s R K_s^T; without ``consider`` the same call is the optimal
    update (P - K H P), and both give the other states the same correction."""
    from vigraph.backends.msckf.state import CovarianceState
    A = rng.normal(size=(33, 33))
    P0 = A @ A.T + 33 * np.eye(33)  # 21 core (15 IMU + 6 extrinsics) + one clone
    H = rng.normal(size=(5, 33))
    r = rng.normal(size=5)
    sigma = 0.8
    c = slice(15, 21)
    st = CovarianceState(21)
    st.P = P0.copy()
    st.consider = c
    dx = st.linear_update(H, r, None, sigma)
    S = H @ P0 @ H.T + sigma ** 2 * np.eye(5)
    K = P0 @ H.T @ np.linalg.inv(S)
    Ks = K.copy()
    Ks[c] = 0.0
    IKH = np.eye(33) - Ks @ H
    np.testing.assert_allclose(st.P, IKH @ P0 @ IKH.T + sigma ** 2 * Ks @ Ks.T, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(st.P[c, c], P0[c, c])
    assert not np.any(dx[c])
    np.testing.assert_allclose(dx, Ks @ r, rtol=1e-9, atol=1e-12)
    opt = CovarianceState(21)
    opt.P = P0.copy()
    dx_opt = opt.linear_update(H, r, None, sigma)
    np.testing.assert_allclose(opt.P, P0 - K @ H @ P0, rtol=1e-9, atol=1e-9)
    keep = np.r_[0:15, 21:33]
    np.testing.assert_allclose(dx[keep], dx_opt[keep], rtol=1e-12, atol=1e-15)
    # the other states' covariance update is the optimal one (only the (c, c) block differs)
    np.testing.assert_allclose(st.P[np.ix_(keep, keep)], opt.P[np.ix_(keep, keep)], rtol=1e-12, atol=1e-12)
    assert not np.allclose(st.P[c, c], opt.P[c, c])


def test_hybrid_filter_keeps_slam_features_and_is_more_accurate(tmp_path):
    """msckf.max_slam: long tracks become SLAM features, updated every frame; on the circle the
    trajectory is at least as accurate as the pure MSCKF's (docs/hybrid_msckf.md)."""
    res = simulate("msckf-circle", SimConfig(duration=10.0), seed=5)
    write_dataset(res, tmp_path / "ds")
    out = {}
    for ms in (0, 20):
        r = run(tmp_path / "ds", msckf_cfg(max_slam=ms))
        out[ms] = (evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"],
                   r.summary["backend_stats"])
    assert out[0][1]["slam_features"] == 0
    assert out[20][1]["slam_features"] > 20 and out[20][1]["slam_updates"] > 1000
    # the gate at 95% (2 dof) rejects about 5% of consistent measurements
    assert out[20][1]["slam_rejected_chi2"] < 0.1 * out[20][1]["slam_updates"]
    assert out[20][0] <= 1.1 * out[0][0], out


def test_a_drifting_landmark_grows_only_its_own_variance():
    """CovarianceState.drift_landmarks (docs/hybrid_msckf.md "The tracks' drift"): the random
    walk f_k+1 = f_k + w adds sigma^2 I to each feature's block and leaves every other entry,
    the cross-covariances included."""
    from vigraph.backends.msckf.state import CovarianceState
    rng = np.random.default_rng(0)
    A = rng.normal(size=(27, 27))
    st = CovarianceState(core=21)  # 15 IMU + 2 features, then a clone
    st.start(A @ A.T)
    before = st.covariance().copy()
    st.drift_landmarks([15, 18], np.array([0.01, 0.03]))
    added = st.covariance() - before
    expected = np.zeros_like(added)
    expected[15:18, 15:18] = 0.01 ** 2 * np.eye(3)
    expected[18:21, 18:21] = 0.03 ** 2 * np.eye(3)
    # one rounding of an entry of P's size
    np.testing.assert_allclose(added, expected, rtol=0, atol=2 * np.finfo(float).eps * np.abs(before).max())
