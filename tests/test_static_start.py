"""Starts at rest (vigraph.init.static, docs/closed_form.md "Starts at rest"): detection, the
state from the IMU at rest against the simulator's truth, and every back-end covering the
sequence from its first frame."""

import numpy as np
import pytest

from vigraph.config import InitConfig, RunConfig, SimConfig, apply_overrides, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.init import static_initialization
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run
from vigraph.standstill import imu_still, mean_variation

from tests.conftest import shared_path


@pytest.fixture(scope="module")
def rest_start(tmp_path_factory):
    """14 s of MH_01 preceded by 3 s at rest (2 s ramp), EuRoC noise and biases walking."""
    cfg = apply_overrides(SimConfig(duration=14.0), ["replay.rest_s=3"])
    sim = simulate(f"replay:{shared_path('euroc', 'groundtruth', 'MH_01_easy.txt')}", cfg, seed=3)
    d = tmp_path_factory.mktemp("rest") / "ds"
    write_dataset(sim, d)
    return sim, read_dataset(d)


def test_mean_variation_sees_motion_not_noise():
    rng = np.random.default_rng(0)
    t = np.arange(0, 2_000_000_000, 5_000_000, dtype=np.int64)
    noise = rng.normal(0, 0.5, (len(t), 3))  # vibration-like white noise, 0.5 m/s^2 per sample
    # 0.1 s means of 20 samples: 0.5 / sqrt(20) per axis, sqrt(3) times that over three axes
    assert abs(mean_variation(t, noise) - np.sqrt(3) * 0.5 / np.sqrt(20)) < 0.03
    ramp = noise + np.outer(t * 1e-9, [1.0, 0, 0])  # 1 m/s^2 per second of drift
    assert mean_variation(t, ramp) > 0.4


def test_static_state_matches_the_truth_within_its_covariance(rest_start):
    sim, ds = rest_start
    cfg = InitConfig()
    s = static_initialization(ds.imu, ds.tracks, ds.camera, cfg, 0, ds.tracks.n_frames - 1)
    assert s is not None and s.frame == 0 and s.result.branch == "standstill"
    r = s.result
    rest = (r.frame_t_ns[-1] - r.frame_t_ns[0]) * 1e-9
    assert 2.0 < rest <= 3.5  # the rest is found, and ends where the motion starts
    gt = sim.ground_truth
    g_true = gt.R_W_B[0].T @ np.array([0, 0, -sim.gravity])
    # the tilt error is the accelerometer bias over |g| (unobservable at rest): within the
    # prior's 3 sigma, and the covariance says so
    ang = np.arccos(np.clip(r.g_B0 @ g_true / sim.gravity ** 2, -1, 1))
    sig = np.sqrt(np.trace(r.cov_g) / 2) / sim.gravity
    assert ang < 3 * sig
    b_g_sigma = np.sqrt(np.diag(r.cov_state[9:12, 9:12]))
    assert np.all(np.abs(r.b_g - gt.b_g[0]) < 4 * b_g_sigma)
    assert np.all(r.v_B0 == 0)
    assert np.all(np.linalg.eigvalsh(r.cov_state) > -1e-12)


def test_a_moving_start_is_not_at_rest(circle_dataset_dir):
    ds = read_dataset(circle_dataset_dir[0])
    assert static_initialization(ds.imu, ds.tracks, ds.camera, InitConfig(), 0, ds.tracks.n_frames - 1) is None
    t = ds.imu.t_ns
    assert not imu_still(ds.imu, int(t[0]), int(t[0]) + 1_000_000_000, 0.3, 0.02)


@pytest.mark.parametrize("backend,more", [("msckf", {}), ("smoother", {}), ("smoother", {"smoother.mode": "batch"}), ("graph-msckf", {}),
                                          ("imu-only", {})])
def test_every_backend_covers_a_rest_start_from_its_first_frame(rest_start, backend, more):
    sim, ds = rest_start
    cfg = with_values(RunConfig(backend=backend), {"init.pixel_noise": sim.pixel_noise, **more})
    r = run(ds, cfg)
    assert r.init.branch == "standstill"
    assert r.summary["frames_processed"] == ds.tracks.n_frames  # from the first frame to the last
    assert r.trajectory.t_ns[0] == ds.tracks.frame_t_ns[0]
    ev = evaluate(r.trajectory, sim.ground_truth, "posyaw")
    if backend != "imu-only":
        assert ev.metrics["ate_pct_of_distance"] < 0.3  # the rendered-image targets' scale
