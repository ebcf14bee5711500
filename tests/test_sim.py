"""Simulator checks: determinism, IMU consistency with the trajectory (integration and
gtsam.ScenarioRunner), re-projection of tracks, occlusion, outliers, noise statistics."""

import numpy as np
import pytest

from tests.conftest import shared_path
from vigraph.camera import project
from vigraph.config import SimConfig, apply_overrides
from vigraph.frontends.sim import simulate
from vigraph.frontends.sim.camera import camera_poses
from vigraph.frontends.sim.motion import SplineMotion, rotations_to_quats
from vigraph.geometry import so3_log
from vigraph.inertial import integrate
from vigraph.types import NavState

# The bar: noise-free IMU integrated back onto the trajectory within 1 mm over 10 s.
INTEGRATION_TOL_M = 1e-3
# Noise-free tracks are exact projections (file rounding is 1e-9 px; here in memory).
REPROJ_EXACT_PX = 1e-9


def start_state(gt):
    return NavState(gt.t_ns[0], gt.R_W_B[0], gt.p_W[0], gt.v_W[0], gt.b_g[0], gt.b_a[0])


def test_same_seed_same_output_different_seed_differs():
    cfg = SimConfig(duration=2.0)
    a, b = simulate("msckf-circle", cfg, seed=4), simulate("msckf-circle", cfg, seed=4)
    np.testing.assert_array_equal(a.imu.accel, b.imu.accel)
    np.testing.assert_array_equal(a.tracks.uv, b.tracks.uv)
    np.testing.assert_array_equal(a.world.landmarks, b.world.landmarks)
    c = simulate("msckf-circle", cfg, seed=5)
    assert not np.array_equal(a.imu.accel, c.imu.accel)


def integration_error(res):
    gt = res.ground_truth
    R, V, P = integrate(res.imu, start_state(gt), [0, 0, -res.gravity])
    return np.abs(P - gt.p_W).max(), np.abs(so3_log(np.swapaxes(R, 1, 2) @ gt.R_W_B)).max()


def test_noise_free_imu_integrates_onto_trajectory_circle(circle_noise_free):
    pos, rot = integration_error(circle_noise_free)
    assert pos < INTEGRATION_TOL_M and rot < 1e-6


@pytest.mark.parametrize("gt_file", [("euroc", "groundtruth", "V2_01_easy.txt"),
                                     ("euroc", "groundtruth", "MH_04_difficult.csv"),
                                     ("tumvi", "groundtruth", "dataset-room1_512_16.txt")])
def test_noise_free_imu_integrates_onto_replayed_trajectory(gt_file):
    res = simulate(f"replay:{shared_path(*gt_file)}", SimConfig(duration=10.0, noise=False), seed=0)
    pos, _ = integration_error(res)
    assert pos < INTEGRATION_TOL_M, pos
    # the check discriminates: linear midpoint readings are clearly worse on the same data
    gt = res.ground_truth
    _, _, P_lin = integrate(res.imu, start_state(gt), [0, 0, -res.gravity], midpoint="linear")
    assert np.abs(P_lin - gt.p_W).max() > 2 * pos


def test_bias_offsets_are_in_the_readings():
    cfg = apply_overrides(SimConfig(duration=3.0, noise=False),
                          ["imu.gyro_bias=[0.01, -0.02, 0.03]", "imu.accel_bias=[0.1, 0.2, -0.1]"])
    res = simulate("msckf-circle", cfg, seed=0)
    np.testing.assert_allclose(res.ground_truth.b_g, np.tile([0.01, -0.02, 0.03], (len(res.imu), 1)))
    pos, _ = integration_error(res)  # integrate() subtracts the start state's biases
    assert pos < INTEGRATION_TOL_M


def test_matches_gtsam_scenario_runner_on_constant_twist():
    gtsam = pytest.importorskip("gtsam")
    w, v = np.array([0.1, -0.3, 0.4]), np.array([1.0, 0.2, -0.1])
    scenario = gtsam.ConstantTwistScenario(w, v)
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    runner = gtsam.ScenarioRunner(scenario, params, 0.005, gtsam.imuBias.ConstantBias())
    t = np.arange(-1.0, 11.0, 0.01)
    poses = [scenario.pose(float(x)) for x in t]
    R = np.array([p.rotation().matrix() for p in poses])
    p = np.array([p.translation() for p in poses])
    motion = SplineMotion.interpolate(0, t, p, rotations_to_quats(R), degree=5)
    tq = np.linspace(0, 10, 37)
    ours_w = motion.angular_velocity_body(tq)
    ours_f = motion.specific_force_body(tq, [0, 0, -9.81])
    ref_w = np.array([runner.actualAngularVelocity(float(x)) for x in tq])
    ref_f = np.array([runner.actualSpecificForce(float(x)) for x in tq])
    np.testing.assert_allclose(ours_w, ref_w, atol=1e-8)
    np.testing.assert_allclose(ours_f, ref_f, atol=1e-7)


def reprojection_residuals(res, inliers_only=True):
    R_W_C, p_W_C = camera_poses(res.motion, res.camera, res.frame_t_ns)
    tr = res.tracks
    lm = res.track_landmark[tr.track_id]
    keep = ~res.track_outlier[tr.track_id] if inliers_only else np.ones(len(lm), bool)
    f = tr.frame_idx[keep]
    p_C = np.einsum("nji,nj->ni", R_W_C[f], res.world.landmarks[lm[keep]] - p_W_C[f])
    return tr.uv[keep] - project(res.camera, p_C)


def test_noise_free_tracks_reproject_exactly(circle_noise_free):
    r = reprojection_residuals(circle_noise_free)
    assert len(r) > 1000 and np.abs(r).max() < REPROJ_EXACT_PX


def test_noisy_tracks_reproject_within_pixel_noise():
    res = simulate("msckf-circle", SimConfig(duration=5.0), seed=2)
    r = reprojection_residuals(res)
    sigma = res.pixel_noise
    # std of ~50k Gaussian samples is within 2% of sigma with overwhelming probability
    assert abs(r.std() / sigma - 1) < 0.02
    assert np.abs(r).max() < 6 * sigma


def test_outlier_tracks_are_flagged_and_inconsistent():
    cfg = apply_overrides(SimConfig(duration=5.0), ["camera.outlier_rate=0.05"])
    res = simulate("msckf-circle", cfg, seed=2)
    frac = res.track_outlier.mean()
    assert 0.02 < frac < 0.09
    r_all = reprojection_residuals(res, inliers_only=False)
    out = res.track_outlier[res.tracks.track_id]
    assert np.median(np.linalg.norm(r_all[out], axis=1)) > 5 * res.pixel_noise


def test_track_ids_never_reused_and_tracks_contiguous():
    cfg = apply_overrides(SimConfig(duration=5.0), ["camera.track_max_length=20",
                                                    "camera.dropout_prob=0.05"])
    res = simulate("msckf-circle", cfg, seed=1)
    tr = res.tracks
    assert tr.track_lengths().max() <= 20
    seen = {}
    for tid in tr.track_ids:
        frames, _ = tr.track(tid)
        assert np.all(np.diff(frames) == 1)  # a simulated KLT track has no holes
        seen.setdefault(int(res.track_landmark[tid]), []).append((frames[0], frames[-1]))
    # a landmark's successive tracks never overlap in time
    for spans in seen.values():
        spans.sort()
        for (a0, a1), (b0, b1) in zip(spans, spans[1:]):
            assert b0 > a1
    assert max(len(s) for s in seen.values()) > 1  # re-detection happens


def _segment_hits_box(o, p, lo, hi):
    """Independent slab test: does the open segment o->p (shortened by 1 cm) cross the box?"""
    d = p - o
    L = np.linalg.norm(d)
    d = d / L
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2))
    tmax = np.nanmin(np.maximum(t1, t2))
    return tmax >= max(tmin, 0) and tmin < L - 0.01


def test_occlusion_by_pillar():
    cfg = apply_overrides(SimConfig(duration=6.0, noise=False),
                          ["circle.pillar_size=1.0", "camera.max_features=100000"])
    res = simulate("msckf-circle", cfg, seed=0)
    lo, hi = res.world.boxes[1]
    R_W_C, p_W_C = camera_poses(res.motion, res.camera, res.frame_t_ns)
    tr = res.tracks
    for f in range(0, len(res.frame_t_ns), 10):
        ids, _ = tr.at_frame(f)
        lms = res.track_landmark[ids]
        for lm in lms:
            pt = res.world.landmarks[lm]
            on_pillar = np.all((pt >= lo - 1e-9) & (pt <= hi + 1e-9))
            if not on_pillar:
                assert not _segment_hits_box(p_W_C[f], pt, lo, hi)
    cfg2 = apply_overrides(cfg, ["camera.occlusion=false"])
    res2 = simulate("msckf-circle", cfg2, seed=0)
    # without occlusion the camera "sees through" the pillar: more observations
    assert res2.tracks.n_observations > res.tracks.n_observations


def test_imu_noise_statistics():
    cfg = apply_overrides(SimConfig(duration=20.0), ["camera.max_features=1"])
    res = simulate("msckf-circle", cfg, seed=9)
    m, gt = res.motion, res.ground_truth
    t = m.t_rel(res.imu.t_ns)
    ng = res.imu.gyro - m.angular_velocity_body(t) - gt.b_g
    na = res.imu.accel - m.specific_force_body(t, [0, 0, -res.gravity]) - gt.b_a
    # 4001 samples x 3 axes: the sample std is within ~3% of the truth
    assert ng.std() / res.imu_noise.gyro_sigma_discrete == pytest.approx(1, abs=0.04)
    assert na.std() / res.imu_noise.accel_sigma_discrete == pytest.approx(1, abs=0.04)
    db = np.diff(gt.b_a, axis=0)
    assert db.std() / (res.imu_noise.accel_random_walk * np.sqrt(0.005)) == pytest.approx(1, abs=0.04)


def test_seed_random_follows_martinelli_settings():
    res = simulate("seed-random", SimConfig(duration=30.0), seed=1)
    gt = res.ground_truth
    np.testing.assert_allclose(gt.v_W[0], [0.3, 0.3, 0.3], atol=0.02)
    a = np.diff(gt.v_W, axis=0) / 0.005
    assert np.allclose(a.mean(0), 0.3, atol=0.15)
    # same spectral density as N(mu_a, 1) drawn at 100 Hz: 1 s velocity increments have
    # std sigma_a sqrt(0.01 s * 1 s) = 0.1 m/s (90 samples x 3 axes: within ~25%)
    dv = gt.v_W[200::200] - gt.v_W[:-200:200]
    assert 0.075 < (dv - 0.3).std() < 0.125
    assert res.camera.rate_hz == pytest.approx(1 / 0.3)
    assert res.pixel_noise == pytest.approx(res.camera.fx * np.tan(np.deg2rad(1.0)))
    # every observed feature is within 5 m
    R_W_C, p_W_C = camera_poses(res.motion, res.camera, res.frame_t_ns)
    lm = res.track_landmark[res.tracks.track_id]
    d = np.linalg.norm(res.world.landmarks[lm] - p_W_C[res.tracks.frame_idx], axis=1)
    assert d.max() <= 5.0


def test_replay_follows_the_real_trajectory():
    path = shared_path("euroc", "groundtruth", "V2_01_easy.txt")
    res = simulate(f"replay:{path}", SimConfig(duration=20.0, noise=False), seed=0)
    from vigraph.io.dataset import read_ground_truth
    real = read_ground_truth(path)
    i = np.searchsorted(real.t_ns, res.ground_truth.t_ns)
    # the smoothing spline stays within a few mm of the motion capture
    assert np.abs(real.p_W[i] - res.ground_truth.p_W).max() < 0.01
    assert res.tracks.features_per_frame().mean() > 100


def test_a_looped_replay_goes_forth_and_back_smoothly():
    """replay.loop: a duration longer than the ground truth (from replay.t0) plays it forth and
    back, from rest, stopping at each end; its positions are the real trajectory's, and its IMU
    still integrates onto it (the turns are as smooth as the rest)."""
    from scipy.spatial import cKDTree
    from vigraph.io.dataset import read_ground_truth
    path = shared_path("euroc", "groundtruth", "V1_01_easy.txt")
    real = read_ground_truth(path)
    span = (real.t_ns[-1] - real.t_ns[0]) * 1e-9
    cfg = apply_overrides(SimConfig(duration=20.0, noise=False), ["replay.loop=true", f"replay.t0={span - 8.0}"])
    res = simulate(f"replay:{path}", cfg, seed=0)
    gt = res.ground_truth
    assert (gt.t_ns[-1] - gt.t_ns[0]) * 1e-9 > 19.9
    assert np.linalg.norm(gt.v_W[0]) < 1e-3  # from rest
    # every position is one of the real trajectory's (within the smoothing spline's few mm)
    d, _ = cKDTree(real.p_W).query(gt.p_W[::20])
    assert d.max() < 0.02
    # legs of ~8 s: the speed goes to zero at each turn, and not between
    t = (gt.t_ns - gt.t_ns[0]) * 1e-9
    speed = np.linalg.norm(gt.v_W, axis=1)
    for lo, hi in ((6.0, 11.0), (14.0, 19.0)):
        assert speed[(t > lo) & (t < hi)].min() < 1e-3
    assert speed[(t > 2.0) & (t < 6.0)].min() > 1e-2
    pos, rot = integration_error(res)
    assert pos < 2 * INTEGRATION_TOL_M and rot < 1e-5


def test_tumvi_camera_model_replay():
    path = shared_path("tumvi", "groundtruth", "dataset-room2_512_16.txt")
    cfg = apply_overrides(SimConfig(duration=5.0, noise=False), ["camera.model=tumvi"])
    res = simulate(f"replay:{path}", cfg, seed=0)
    assert res.camera.distortion == "equidistant"
    assert np.abs(reprojection_residuals(res)).max() < REPROJ_EXACT_PX


def test_noise_free_imu_integrates_onto_trajectory_seed_random():
    for seed in range(3):
        res = simulate("seed-random", SimConfig(duration=10.0, noise=False), seed=seed)
        pos, rot = integration_error(res)
        assert pos < INTEGRATION_TOL_M and rot < 1e-6
