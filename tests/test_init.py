"""Closed-form initialisation: exact recovery on noise-free simulation in every branch, the
guards, the elimination against a dense solve, and the consistency of the covariance."""

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from tests.conftest import shared_path
from vigraph.config import InitConfig, SimConfig, apply_overrides
from vigraph.errors import InitError
from vigraph.frontends.sim import simulate
from vigraph.frontends.sim.camera import camera_poses
from vigraph.geometry import skew, so3_log
from vigraph.init import initialize, make_window, roll_pitch, try_initialize
from vigraph.init.linear_system import build_rows, reduce, row_starts
from vigraph.init.preintegration import interp_readings, preintegrate
from vigraph.init.window import Window

# Noise-free data is exact up to the IMU integration (~1e-8 relative over a window).
EXACT = 1e-6
# Noise-free tests: the biases are known exactly, and weights as for a 0.1 px tracker.
KNOWN = dict(pixel_noise=0.1, estimate_accel_bias=False, estimate_gyro_bias=False,
             use_bias_priors=False, min_accel_excitation=0.0, accel_bias_prior_sigma=1e-9,
             gyro_bias_prior_sigma=1e-9)
BIASES = ["imu.accel_bias=[0.1, -0.2, 0.05]", "imu.gyro_bias=[0.01, 0.02, -0.03]"]


def sim(scenario, sets=(), noise=False, seed=1, duration=8.0):
    return simulate(scenario, apply_overrides(SimConfig(duration=duration, noise=noise), list(sets)),
                    seed=seed)


def truth(res, t0):
    gt = res.ground_truth
    i = np.searchsorted(gt.t_ns, t0)
    R0 = gt.R_W_B[i]
    return R0.T @ gt.v_W[i], R0.T @ np.array([0, 0, -res.gravity]), gt.b_a[i], gt.b_g[i], i


def assert_exact(res, r, win):
    v, g, ba, bg, i = truth(res, win.frame_t_ns[0])
    assert np.linalg.norm(r.v_B0 - v) <= EXACT * np.linalg.norm(v)
    assert np.linalg.norm(r.g_B0 - g) <= EXACT * res.gravity
    gt = res.ground_truth
    lm = res.world.landmarks[res.track_landmark[r.feature_ids]]
    F0 = (lm - gt.p_W[i]) @ gt.R_W_B[i]
    assert np.abs(r.F0 - F0).max() <= EXACT * np.abs(F0).max()
    # depth along the first camera's axis, where seen
    R_W_C, p_W_C = camera_poses(res.motion, res.camera, win.frame_t_ns[:1])
    z = ((lm - p_W_C[0]) @ R_W_C[0])[:, 2]
    seen = np.isfinite(r.depth)
    np.testing.assert_allclose(r.depth[seen], z[seen], rtol=EXACT)


def window(res, frames, cfg, n_features=100, min_track=2):
    return make_window(res.tracks, res.camera, np.asarray(frames), cfg.pixel_noise, min_track,
                       n_features)


# --- preintegration ---------------------------------------------------------------------

def test_interp_readings_is_exact_for_cubics():
    t = np.array([0, 5, 10, 15, 20, 27], dtype=np.int64) * 1_000_000
    x = t * 1e-9
    y = np.column_stack([1 + 2 * x - 3 * x ** 2 + 4 * x ** 3, np.cos(0 * x)])
    tq = np.array([0, 2_500_000, 12_000_000, 26_000_000, 27_000_000], dtype=np.int64)
    xq = tq * 1e-9
    np.testing.assert_allclose(interp_readings(t, y, tq)[:, 0], 1 + 2 * xq - 3 * xq ** 2 + 4 * xq ** 3,
                               atol=1e-12)


@pytest.mark.parametrize("scenario", ["msckf-circle", "seed-random"])
def test_preintegration_matches_the_trajectory(scenario):
    res = sim(scenario, BIASES, duration=4.0)
    frames = res.frame_t_ns[: min(10, len(res.frame_t_ns))]
    pre = preintegrate(res.imu, frames, b_g=[0.01, 0.02, -0.03])
    v, g, ba, _, i0 = truth(res, frames[0])
    gt = res.ground_truth
    i = np.searchsorted(gt.t_ns, frames)
    R0 = gt.R_W_B[i0]
    np.testing.assert_allclose(np.abs(so3_log(np.swapaxes(pre.R, 1, 2) @ (R0.T @ gt.R_W_B[i]))).max(),
                               0, atol=1e-8)
    # eq. 42-43: P(t) = V0 dt + g dt^2 / 2 + S(t) - M(t) b_A
    P = (gt.p_W[i] - gt.p_W[i0]) @ R0
    S = P - np.outer(pre.dt, v) - 0.5 * np.outer(pre.dt ** 2, g) + pre.M @ ba
    np.testing.assert_allclose(pre.S, S, atol=1e-6)


# --- exact recovery in every branch -------------------------------------------------------

def test_branch_c_known_gravity_exact():
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN)
    win = window(res, np.arange(10), cfg)
    r = initialize(res.imu, win, res.imu_noise, cfg)
    assert r.ok and r.branch == "c+d" and r.rank == 6
    assert_exact(res, r, win)
    assert abs(r.g_norm - 9.81) < 1e-12
    rr, pp = roll_pitch(truth(res, win.frame_t_ns[0])[1])
    assert abs(r.roll - rr) < 1e-6 and abs(r.pitch - pp) < 1e-6


def test_branch_a_unknown_gravity_exact_and_reports_norm():
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN, gravity_known=False)
    win = window(res, np.arange(10), cfg)
    r = initialize(res.imu, win, res.imu_noise, cfg)
    assert r.branch == "a+d"
    assert_exact(res, r, win)
    assert abs(r.g_norm - 9.81) < EXACT * 9.81


def test_branch_a_single_feature_five_frames():
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN, gravity_known=False)
    win = window(res, np.arange(0, 9, 2), cfg, n_features=1)
    r = initialize(res.imu, win, res.imu_noise, cfg)
    assert r.branch == "a+d" and win.n_features == 1
    assert_exact(res, r, win)


def test_branch_b_single_feature_four_frames():
    """n_obs = 4, N_f = 1, g known: rank deficient by one; the null-space quadratic."""
    res = sim("seed-random", seed=5)
    cfg = InitConfig(**KNOWN)
    win = window(res, np.arange(0, 10, 3), cfg, n_features=1)
    r = initialize(res.imu, win, res.imu_noise, cfg)
    assert r.branch == "b+d" and r.rank == 5
    assert_exact(res, r, win)


def test_branch_b_three_frames_reports_both_roots():
    """n_obs = 3, N_f >= 2: when cheirality cannot decide, the window is 'ambiguous' and the
    truth is one of the two solutions."""
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN)
    win = window(res, np.arange(0, 9, 4), cfg, n_features=2)
    r = try_initialize(res.imu, win, res.imu_noise, cfg)
    assert r.status == "ambiguous" and r.branch == "b+d" and len(r.alternatives) == 1
    v, g, *_ = truth(res, win.frame_t_ns[0])
    sols = [(r.v_B0, r.g_B0)] + list(r.alternatives)
    errs = [max(np.linalg.norm(a - v) / np.linalg.norm(v), np.linalg.norm(b - g) / 9.81) for a, b in sols]
    assert min(errs) <= EXACT and max(errs) > 1e-3


def test_branch_b_cheirality_picks_the_root():
    """n_obs = 3 on the circle (camera offset from the IMU): the second root of the quadratic
    puts features behind the camera, so the window is decided."""
    res = sim("msckf-circle", ["circle.speed=2", "circle.wobble_deg=12"], duration=3.0)
    cfg = InitConfig(**KNOWN)
    win = window(res, [0, 8, 16], cfg)
    r = initialize(res.imu, win, res.imu_noise, cfg)
    assert r.ok and r.branch == "b+d" and not r.alternatives
    assert_exact(res, r, win)


def test_gyro_bias_jacobians_match_reintegration():
    """The analytic gyro-bias Jacobians (preintegration.gyro_bias_jacobians, refine.gyro_columns)
    against re-integrating at b_g + eps e_j. Their approximations (each step's right Jacobian
    taken as I: |w h|^2 / 6 ~ 1e-5 at 1.5 rad/s and 5 ms; VM's midpoint by a trapezoid) and the
    difference's own truncation (eps |d^2 / db^2| / |d / db| ~ eps T ~ 1e-6) are all far below
    the 1e-3 relative tolerance."""
    from vigraph.init.preintegration import gyro_bias_jacobians
    from vigraph.init.refine import State, angular_residuals, gyro_columns
    res = sim("msckf-circle", BIASES)
    cfg = InitConfig(pixel_noise=0.5)
    win = window(res, np.arange(40, 80, 4), cfg, min_track=3)
    bg, b = np.array([0.01, -0.02, 0.03]), np.array([0.1, -0.2, 0.05])
    pre = preintegrate(res.imu, win.frame_t_ns, bg)
    jac = gyro_bias_jacobians(pre)
    rng = np.random.default_rng(0)
    st = State(rng.normal(size=3), np.array([0, 0.3, -9.8]), b, bg,
               rng.normal(size=(win.n_features, 3)) + np.array([0, 0, 6.0]))
    rows3, e, L = angular_residuals(win, pre, st)
    cols = gyro_columns(win, pre, st, rows3, L)
    eps = 1e-6
    for j in range(3):
        p2 = preintegrate(res.imu, win.frame_t_ns, bg + eps * np.eye(3)[j])
        fd = {"R": np.array([so3_log(a.T @ c) for a, c in zip(pre.R, p2.R)]) / eps, "S": (p2.S - pre.S) / eps,
              "Mb": (p2.M @ b - pre.M @ b) / eps, "e": (angular_residuals(win, p2, st)[1] - e).reshape(-1) / eps}
        got = {"R": jac.JR[:, :, j], "S": jac.JS[:, :, j], "Mb": jac.JMb(b)[:, :, j], "e": cols[:, j]}
        for name in fd:
            assert np.abs(got[name] - fd[name]).max() <= 1e-3 * np.abs(fd[name]).max(), (name, j)


def _error_covariance_by_recursion(pre, noise):
    """The reference: P = F P F^T + Q per grid interval, Cov(e_k, e_j) = Phi(k<-j) P_j."""
    grid_t = pre.grid_t_ns
    h = np.diff(grid_t).astype(float) * 1e-9
    qg = noise.gyro_noise_density ** 2
    qa = noise.accel_noise_density ** 2
    n = len(pre.dt)
    P = np.zeros((9, 9))
    Phi_acc = np.eye(9)  # transition from the start
    frames = {int(i): k for k, i in enumerate(pre.frame_grid_index)}
    P_f = [np.zeros((9, 9))] * n
    Phi_f = [np.eye(9)] * n
    I3 = np.eye(3)
    F = np.eye(9)
    Q = np.zeros((9, 9))
    for k in range(len(h)):
        dt = h[k]
        fx = skew(pre.grid_f[k])
        F[3:6, 0:3] = -fx * dt
        F[6:9, 0:3] = -0.5 * fx * dt * dt
        F[6:9, 3:6] = I3 * dt
        # continuous white noise integrated over dt (first-order in dt for each block)
        Q[0:3, 0:3] = qg * dt * I3
        Q[3:6, 3:6] = qa * dt * I3
        Q[6:9, 6:9] = qa * dt ** 3 / 3.0 * I3
        Q[3:6, 6:9] = Q[6:9, 3:6] = qa * dt ** 2 / 2.0 * I3
        P = F @ P @ F.T + Q
        Phi_acc = F @ Phi_acc
        if k + 1 in frames:
            P_f[frames[k + 1]] = P.copy()
            Phi_f[frames[k + 1]] = Phi_acc.copy()
    sel = np.r_[0:3, 6:9]  # dtheta and dp
    m = n - 1
    C = np.zeros((6 * m, 6 * m))
    for a in range(1, n):
        for b in range(a, n):
            # Cov(e_b, e_a) = Phi(b <- a) P_a, Phi(b <- a) = Phi_b Phi_a^-1
            Phi_ba = Phi_f[b] @ np.linalg.inv(Phi_f[a])
            block = (Phi_ba @ P_f[a])[np.ix_(sel, sel)]
            C[6 * (b - 1):6 * b, 6 * (a - 1):6 * a] = block
            C[6 * (a - 1):6 * a, 6 * (b - 1):6 * b] = block.T
    return C

def test_error_covariance_equals_the_recursion():
    """The vectorised preintegration error covariance is the per-interval recursion's, to
    round-off (both sum the same products; 1e-12 relative leaves 1e3 ulps per term)."""
    from vigraph.init.preintegration import error_covariance
    res = sim("msckf-circle", BIASES, noise=True)
    pre = preintegrate(res.imu, res.tracks.frame_t_ns[20:50:3], np.zeros(3))
    a, b = error_covariance(pre, res.imu_noise), _error_covariance_by_recursion(pre, res.imu_noise)
    assert a.shape == b.shape == (54, 54)
    assert np.abs(a - b).max() <= 1e-12 * np.abs(b).max()


def test_refinement_recovers_both_biases_exactly():
    """(d) with the gyro bias: real-size biases, estimated from a replayed EuRoC window."""
    path = shared_path("euroc", "groundtruth", "V2_01_easy.txt")
    res = sim(f"replay:{path}", BIASES, duration=25.0)
    cfg = InitConfig(pixel_noise=0.1, use_bias_priors=False, max_iterations=60)
    win = window(res, np.arange(400, 440, 4), cfg, min_track=3)
    r = initialize(res.imu, win, res.imu_noise, cfg)
    assert r.ok
    assert_exact(res, r, win)
    _, _, ba, bg, _ = truth(res, win.frame_t_ns[0])
    np.testing.assert_allclose(r.b_g, bg, atol=1e-6)
    np.testing.assert_allclose(r.b_a, ba, atol=1e-5)


def test_gyro_bias_breaks_the_plain_closed_form():
    """What the gyro-bias estimation buys: holding b_g = 0 with a real-size bias is wrong."""
    res = sim("seed-random", ["imu.gyro_bias=[0.02, -0.03, 0.01]"])
    base = InitConfig(**{**KNOWN, "gyro_bias_prior_sigma": 1e-9})
    win = window(res, np.arange(10), base)
    v, g, *_ = truth(res, win.frame_t_ns[0])
    held = try_initialize(res.imu, win, res.imu_noise, base)
    est = initialize(res.imu, win, res.imu_noise, dataclasses.replace(base, estimate_gyro_bias=True))
    err_est = np.linalg.norm(est.g_B0 - g) / 9.81
    assert err_est <= EXACT
    np.testing.assert_allclose(est.b_g, [0.02, -0.03, 0.01], atol=1e-7)
    if held.ok:
        assert np.linalg.norm(held.g_B0 - g) / 9.81 > 1000 * err_est


# --- the elimination -------------------------------------------------------------------

def test_schur_elimination_equals_dense_least_squares(rng):
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN)
    win = window(res, np.arange(10), cfg, n_features=8)
    pre = preintegrate(res.imu, win.frame_t_ns)
    rows = build_rows(win, pre)
    w = rng.uniform(0.5, 2.0, len(rows.rhs))
    H = rows.H[:, :6]  # V0, g (this window barely rotates: b_A would be ill-conditioned)
    red = reduce(rows.J, H, rows.rhs, w, row_starts(win))
    theta = np.linalg.solve(red.N, red.n)
    F0 = red.features(theta)
    # the dense Gamma x = beta
    nf = win.n_features
    feat = np.repeat(win.obs_feature, 2)
    G = np.zeros((len(rows.rhs), 3 * nf + 6))
    for r in range(len(rows.rhs)):
        G[r, 3 * feat[r]:3 * feat[r] + 3] = rows.J[r]
    G[:, 3 * nf:] = H
    x = np.linalg.lstsq(G * w[:, None], rows.rhs * w, rcond=None)[0]
    np.testing.assert_allclose(theta, x[3 * nf:], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(F0.reshape(-1), x[:3 * nf], rtol=1e-8, atol=1e-10)


# --- guards -------------------------------------------------------------------------------

def test_too_few_frames_and_features():
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN)
    with pytest.raises(InitError) as e:
        initialize(res.imu, window(res, [0, 4], cfg), res.imu_noise, cfg)
    assert e.value.reason == "too_few_frames"
    empty = Window(res.frame_t_ns[:5], np.zeros(0, np.int64), np.zeros(0, np.int64),
                   np.zeros(0, np.int64), np.zeros((0, 3)), res.camera.T_B_C, 1e-3)
    r = try_initialize(res.imu, empty, res.imu_noise, cfg)
    assert r.status == "too_few_features" and not r.ok and np.isnan(r.v_B0).all()


def test_constant_velocity_has_no_excitation():
    res = sim("seed-random", ["seed_random.mu_a=0", "seed_random.sigma_a=0"])
    cfg = InitConfig(pixel_noise=1.0)
    r = try_initialize(res.imu, window(res, np.arange(10), cfg), res.imu_noise, cfg)
    assert r.status == "no_excitation" and "scale is unobservable" in r.message


def test_no_rotation_holds_accel_bias_and_says_so():
    res = sim("seed-random", ["seed_random.sigma_w_deg=0"])
    cfg = InitConfig(**{**KNOWN, "estimate_accel_bias": True})
    r = initialize(res.imu, window(res, np.arange(10), cfg), res.imu_noise, cfg)
    assert any("b_a is unobservable" in n for n in r.notes)
    np.testing.assert_array_equal(r.b_a, [0, 0, 0])


def test_coplanar_geometry_is_degenerate():
    """A planar circle with every feature at the camera's height: all rays in one plane."""
    res = sim("msckf-circle", ["circle.vertical_amplitude=0", "circle.wobble_deg=0"], duration=4.0)
    frames = np.arange(0, 40, 4)
    R_W_C, p_W_C = camera_poses(res.motion, res.camera, res.frame_t_ns[frames])
    ang = np.linspace(-0.4, 0.4, 12)
    pts = np.stack([5 * np.cos(ang), 5 * np.sin(ang), np.full_like(ang, p_W_C[0, 2])], 1)
    obs_f, obs_k, bear = [], [], []
    for j, p in enumerate(pts):
        for k in range(len(frames)):
            d = (p - p_W_C[k]) @ R_W_C[k]
            if d[2] > 0.5:
                obs_f.append(j)
                obs_k.append(k)
                bear.append(d / np.linalg.norm(d))
    win = Window(res.frame_t_ns[frames], np.arange(len(pts)), np.array(obs_f), np.array(obs_k),
                 np.array(bear), res.camera.T_B_C, 1e-3)
    r = try_initialize(res.imu, win, res.imu_noise, InitConfig(**KNOWN))
    assert r.status == "degenerate_geometry"


def test_bearings_behind_the_camera_fail_cheirality():
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN)
    win = window(res, np.arange(10), cfg)
    flipped = dataclasses.replace(win, bearing=-win.bearing)
    r = try_initialize(res.imu, flipped, res.imu_noise, cfg)
    assert r.status in ("cheirality", "no_fit", "ill_conditioned")
    assert not r.ok


def test_weak_window_is_refused_not_returned():
    """Three frames 50 ms apart: far too little parallax for a 1-degree bearing noise."""
    res = sim("seed-random", noise=True)
    cfg = InitConfig(pixel_noise=res.pixel_noise)
    win = make_window(res.tracks, res.camera, [0, 1, 2], cfg.pixel_noise, 3, 100)
    r = try_initialize(res.imu, win, res.imu_noise, cfg)
    assert not r.ok


def test_corrupted_tracks_do_not_fit():
    res = sim("seed-random")
    cfg = InitConfig(**{**KNOWN, "pixel_noise": 0.5})
    win = window(res, np.arange(10), cfg)
    rng = np.random.default_rng(0)
    b = win.bearing + rng.normal(0, 0.05, win.bearing.shape)  # ~3 deg errors vs 0.06 assumed
    bad = dataclasses.replace(win, bearing=b / np.linalg.norm(b, axis=1, keepdims=True))
    r = try_initialize(res.imu, bad, res.imu_noise, cfg)
    assert not r.ok and r.status in ("no_fit", "cheirality", "ill_conditioned")


# --- consistency of the covariance (Monte Carlo) ----------------------------------------

def _nees_run(seed):
    rng = np.random.default_rng(1000 + seed)
    ba = rng.normal(0, 0.1, 3)
    bg = rng.normal(0, 0.01, 3)
    sets = ["circle.speed=2.0", "circle.wobble_deg=12",
            f"imu.accel_bias=[{ba[0]}, {ba[1]}, {ba[2]}]", f"imu.gyro_bias=[{bg[0]}, {bg[1]}, {bg[2]}]"]
    res = sim("msckf-circle", sets, noise=True, seed=seed, duration=3.0)
    cfg = InitConfig(pixel_noise=res.pixel_noise, accel_bias_prior_sigma=0.1)
    win = window(res, np.arange(0, 40, 4), cfg, min_track=3)
    r = try_initialize(res.imu, win, res.imu_noise, cfg)
    if not r.ok:
        return None
    v, g, _, _, _ = truth(res, win.frame_t_ns[0])
    dv = r.v_B0 - v
    nees_v = dv @ np.linalg.solve(r.cov[:3, :3], dv)
    # gravity direction: the error in the tangent plane (2 dof)
    P = np.eye(3) - np.outer(r.g_B0, r.g_B0) / np.linalg.norm(r.g_B0) ** 2
    U = np.linalg.svd(P)[0][:, :2]
    dg = U.T @ (g - r.g_B0)
    nees_g = dg @ np.linalg.solve(U.T @ r.cov_g @ U, dg)
    return nees_v, nees_g


@pytest.mark.slow
def test_covariance_is_consistent_monte_carlo():
    runs = [x for x in (_nees_run(s) for s in range(40)) if x is not None]
    assert len(runs) >= 30
    n = len(runs)
    nv, ng = np.array(runs).T
    for mean, dof in ((nv.mean(), 3), (ng.mean(), 2)):
        lo, hi = chi2.ppf(0.025, n * dof) / n, chi2.ppf(0.975, n * dof) / n
        assert lo <= mean <= hi, (mean, lo, hi)


def test_ratio_solver_exact_noise_free():
    """The ratio solve (init.linear_solver: ratio) is exact on noise-free data: the tangent
    residuals vanish at the truth, the smallest generalised eigenvalue is 0."""
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN, linear_solver="ratio", refine=False)
    win = window(res, np.arange(10), cfg)
    r = initialize(res.imu, win, res.imu_noise, cfg)
    assert r.branch.startswith("ratio")
    assert_exact(res, r, win)


# RR-7530's Monte Carlo setting (benchmarks/closed_form_montecarlo.py): 1 deg bearing noise,
# a frame every 0.3 s, 100 Hz IMU with small noise
MC_SETS = ["seed_random.mu_a=0", "imu.rate_hz=100", f"imu.gyro_sigma={np.deg2rad(0.3)}", "imu.accel_sigma=0.01",
           "imu.gyro_random_walk=0", "imu.accel_random_walk=0"]


def test_ratio_solver_removes_the_scale_collapse():
    """Under 1 deg bearing noise least squares shrinks the scene (features at a few % of their
    distance, docs/closed_form_montecarlo.md); the ratio solve's depths are unbiased to within
    the spread of ten runs."""
    ratios = {"lsq": [], "ratio": []}
    for seed in range(10):
        res = simulate("seed-random", apply_overrides(SimConfig(duration=3.2), MC_SETS), seed=seed)
        gt = res.ground_truth
        for solver in ratios:
            cfg = InitConfig(**{**KNOWN, "pixel_noise": res.pixel_noise}, linear_solver=solver, refine=False,
                             robust=False, max_gravity_sigma_deg=1e9, max_depth_rel_sigma=1e9, max_residual=1e9,
                             max_cheirality_violations=1.0)
            win = window(res, np.arange(10), cfg, min_track=10)
            r = try_initialize(res.imu, win, res.imu_noise, cfg)
            if r.status not in ("ok", "ambiguous"):
                continue
            lm = res.world.landmarks[res.track_landmark[r.feature_ids]]
            d_true = np.linalg.norm((lm - gt.p_W[0]) @ gt.R_W_B[0], axis=1)
            ratios[solver].append(np.median(np.linalg.norm(r.F0, axis=1) / d_true))
    assert len(ratios["lsq"]) >= 8 and len(ratios["ratio"]) >= 8
    assert np.median(ratios["lsq"]) < 0.3
    assert 0.7 < np.median(ratios["ratio"]) < 1.4


def test_ratio_solver_does_not_depend_on_the_blas_threads():
    """The ratio solve's noise-free result is the same with one BLAS thread and with two (its
    eigenproblem of the normal matrices amplified round-off ~1e9: the velocity moved by 1e-6
    relative between thread counts)."""
    from threadpoolctl import threadpool_limits
    res = sim("seed-random")
    cfg = InitConfig(**KNOWN, linear_solver="ratio", refine=False)
    win = window(res, np.arange(10), cfg)
    out = []
    for n in (1, 2):  # (more threads than cores spin: 25x slower)
        with threadpool_limits(limits=n, user_api="blas"):
            out.append(initialize(res.imu, win, res.imu_noise, cfg).v_B0)
    assert np.linalg.norm(out[0] - out[1]) <= 1e-9 * np.linalg.norm(out[0])


def test_an_ill_conditioned_window_grows_and_stays_exact():
    """driver.solve_start: a window refused as ill-conditioned at frame_step is solved again
    with its frames further apart (a longer span) and the first that passes is the result, with
    a note; on noise-free data it is as exact as any window (the closed form is exact for every
    span). The replay of V2_01 creeps for its first seconds: the early windows are too short."""
    from vigraph.init.driver import solve_start, window_starts
    gt = shared_path("euroc", "groundtruth", "V2_01_easy.txt")
    sim = simulate(f"replay:{gt}", SimConfig(duration=8.0, noise=False), seed=3)
    cfg = InitConfig(standstill=False, pixel_noise=0.5)
    plain = dataclasses.replace(cfg, grow_steps=0)
    for s in window_starts(sim.tracks.n_frames, cfg):
        r0 = solve_start(sim.imu, sim.tracks, sim.camera, sim.imu_noise, plain, s)
        if r0.status == "ill_conditioned":
            break
    else:
        pytest.fail("no ill-conditioned window to grow")
    r = solve_start(sim.imu, sim.tracks, sim.camera, sim.imu_noise, cfg, s)
    assert r.ok and "window grown" in r.notes[-1]
    assert len(r.frame_t_ns) == cfg.frames and r.frame_t_ns[0] == r0.frame_t_ns[0] and r.window_s > r0.window_s
    gt_traj = sim.ground_truth
    i = int(np.searchsorted(gt_traj.t_ns, r.t0_ns))
    v_true = gt_traj.R_W_B[i].T @ gt_traj.v_W[i]
    np.testing.assert_allclose(r.v_B0, v_true, atol=1e-5)  # integration round-off: ~1e-8 m/s
    # a window that passes as configured is not grown
    ok = next(x for x in window_starts(sim.tracks.n_frames, cfg)
              if solve_start(sim.imu, sim.tracks, sim.camera, sim.imu_noise, plain, x).ok)
    assert not any("grown" in n for n in solve_start(sim.imu, sim.tracks, sim.camera, sim.imu_noise, cfg, ok).notes)


def _outlier_window(seed=2):
    res = sim("msckf-circle", ["camera.outlier_rate=0.05"], noise=True, seed=seed)
    cfg = InitConfig(pixel_noise=res.pixel_noise)
    return res, cfg, window(res, 20 + 4 * np.arange(10), cfg)


def test_ransac_stops_drawing_at_its_time_bound(monkeypatch):
    # past ransac_min_iterations no hypothesis is drawn once ransac_max_s is spent
    import vigraph.init.robust as robust
    res, cfg, win = _outlier_window()
    from vigraph.init.initializer import _Model, _linear
    drawn = []

    def counting(sub, *a):  # a hypothesis is the closed form of ransac_features features
        drawn.append(sub.n_features == cfg.ransac_features)
        return _linear(sub, *a)

    model = _Model(True, res.gravity, False, np.zeros(3), 0.0, cfg.rank_tol)
    bounded = dataclasses.replace(cfg, ransac_max_s=1e-9, ransac_min_iterations=2)
    robust.inlier_observations(res.imu, win, bounded, model, counting, np.random.default_rng(0))
    assert sum(drawn) == 2
    drawn.clear()
    unbounded = dataclasses.replace(bounded, ransac_max_s=1e9)
    robust.inlier_observations(res.imu, win, unbounded, model, counting, np.random.default_rng(0))
    assert sum(drawn) > 2  # without the bound the adaptive count draws more on 5% outliers


def test_a_warm_resolve_reaches_the_cold_solution():
    # the robust path's re-solves start from the solution before: on the same observations the
    # refinement from it ends where a solve from nothing ends (within a small share of its sigma)
    from vigraph.init.initializer import _solve_window
    res, cfg, win = _outlier_window()
    r = initialize(res.imu, win, res.imu_noise, cfg, res.gravity)
    keep = np.isin(win.feature_ids, r.feature_ids)
    sub = win.subset(keep)
    plain = dataclasses.replace(cfg, robust=False)
    cold = _solve_window(res.imu, sub, res.imu_noise, plain, res.gravity)
    nudged = dataclasses.replace(cold, v_B0=cold.v_B0 + 3 * np.sqrt(np.diag(cold.cov[:3, :3])))
    warm = _solve_window(res.imu, sub, res.imu_noise, plain, res.gravity, warm=nudged)
    sig = np.sqrt(np.diag(cold.cov[:3, :3]))
    assert np.all(np.abs(warm.v_B0 - cold.v_B0) < 0.05 * sig)
    assert warm.residual == pytest.approx(cold.residual, rel=1e-3)


def test_only_an_ok_window_is_drawn_green():
    """residual.png's colours: ok green, every refusal another colour (issue 44: the third
    verdict took tab10's green)."""
    from vigraph.init.plots import verdict_colours
    c = verdict_colours(["ok", "few_features", "ill_conditioned", "no_excitation", "high_residual"])
    green = c["ok"]
    assert all(c[v] != green for v in c if v != "ok")
