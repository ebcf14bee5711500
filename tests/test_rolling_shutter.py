"""The rolling shutter (vigraph.rolling_shutter, docs/camera_model.md): the simulator's row times,
the camera's motion over a row's delay from the IMU, the calibration's line delay, and every
back-end measuring each observation at its row's time."""

import numpy as np
import pytest

from vigraph.camera import project
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.errors import DatasetError
from vigraph.eval.evaluate import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.frontends.sim.calibrations import extrinsics_error, miscalibrated
from vigraph.frontends.sim.camera import camera_poses
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run
from vigraph.rolling_shutter import body_motion, camera_motion, row_poses, row_times_s

LINE_DELAY_US = 30.0


def _sim(duration=12.0, delay=LINE_DELAY_US, seed=5, **extra):
    return simulate("msckf-circle", with_values(SimConfig(duration=duration),
                                                {"camera.line_delay_us": delay, **extra}), seed=seed)


@pytest.fixture(scope="module")
def shutter_datasets(tmp_path_factory):
    """The same circle with a rolling shutter (30 us per row) and with a global one."""
    out = {}
    for name, delay in (("rolling", LINE_DELAY_US), ("global", 0.0)):
        sim = _sim(delay=delay)
        d = tmp_path_factory.mktemp(name) / "ds"
        write_dataset(sim, d)
        out[name] = (sim, d)
    return out


def test_simulated_pixels_are_seen_at_their_rows_time():
    sim = _sim(duration=3.0, **{"camera.pixel_noise": 0.0})
    cam, tr = sim.camera, sim.tracks
    assert cam.readout_s == pytest.approx(LINE_DELAY_US * 1e-6 * (cam.height - 1))
    t = tr.frame_t_ns[tr.frame_idx] + np.round(row_times_s(cam, tr.uv) * 1e9).astype(np.int64)
    R, p = camera_poses(sim.motion, cam, t)
    X = sim.world.landmarks[sim.track_landmark[tr.track_id]]
    uv = project(cam, np.einsum("kji,kj->ki", R, X - p))
    # the fixed point's residual: image speed x line delay per step (~1e-2 each), 4 steps;
    # the row time is rounded to the ns (1e-9 s x ~1e3 px/s)
    assert np.max(np.abs(uv - tr.uv)) < 1e-4
    R0, p0 = camera_poses(sim.motion, cam, tr.frame_t_ns[tr.frame_idx])
    uv0 = project(cam, np.einsum("kji,kj->ki", R0, X - p0))
    assert np.median(np.linalg.norm(uv0 - tr.uv, axis=1)) > 0.5  # the shutter moved them (not a no-op)


def test_the_camera_motion_over_a_row_delay_is_the_trajectorys():
    """From the true state at a frame and the noise-free IMU, the pose at t + dt (dt up to the
    readout) is the trajectory's to second order: rotation error ~ |dw/dt| dt^2 / 2, position
    ~ |da/dt| dt^3 / 6 (the acceleration's change over the readout)."""
    sim = simulate("msckf-circle", SimConfig(duration=4.0, noise=False), seed=2)
    cam = simulate("msckf-circle", with_values(SimConfig(duration=1.0), {"camera.line_delay_us": 30.0}),
                   seed=2).camera
    gt, g_W = sim.ground_truth, np.array([0.0, 0.0, -sim.gravity])
    dt = np.linspace(0.0, cam.readout_s, 7)
    worst_r = worst_p = 0.0
    for k in range(50, len(gt.t_ns) - 50, 97):
        t = int(gt.t_ns[k])
        dR_B, dp_B = body_motion(sim.imu, t, dt, gt.R_W_B[k], gt.v_W[k], gt.b_g[k], gt.b_a[k], g_W)
        dR_C, dp_C = camera_motion(cam, dR_B, dp_B)
        R0, p0 = camera_poses(sim.motion, cam, np.array([t]))
        R, p = row_poses(R0[0], p0[0], dR_C, dp_C)
        Rt, pt = camera_poses(sim.motion, cam, t + np.round(dt * 1e9).astype(np.int64))
        ang = np.arccos(np.clip((np.trace(np.swapaxes(R, 1, 2) @ Rt, axis1=1, axis2=2) - 1) / 2, -1, 1))
        worst_r, worst_p = max(worst_r, ang.max()), max(worst_p, np.linalg.norm(p - pt, axis=1).max())
    assert worst_r < 1e-5   # [rad]: 7 px of rotation over the readout reproduced to < 0.005 px
    assert worst_p < 1e-5   # [m]


def test_the_calibrations_line_delay_sets_the_readout(shutter_datasets, tmp_path):
    sim, d = shutter_datasets["rolling"]
    ds = read_dataset(d, warn=False)
    assert ds.camera.readout_s == pytest.approx(sim.camera.readout_s, rel=1e-9)
    assert any(line.startswith("readout_s: ") and "sensor.yaml" in line for line in ds.calibration)
    y = d / "mav0" / "cam0" / "sensor.yaml"
    bad = tmp_path / "cam0.yaml"
    bad.write_text(y.read_text().replace(f"line_delay: {sim.camera.line_delay_s!r}", "line_delay: 30"))
    with pytest.raises(DatasetError, match="line_delay"):
        read_dataset(d, calib=bad, warn=False)


def _ate(d, backend, readout=None, **extra):
    values = {"camera.estimate_time_offset": False, **extra}
    if readout is not None:
        values["camera.readout_s"] = readout
    r = run(d, with_values(RunConfig(backend=backend), values))
    ds = read_dataset(d, warn=False)
    return evaluate(r.trajectory, ds.ground_truth, method="se3").metrics["ate"]["translation"]["rmse"]


@pytest.mark.parametrize("backend,extra", [("msckf", {}), ("smoother", {"smoother.mode": "isam2"})])
def test_every_backend_measures_at_the_rows_time(shutter_datasets, backend, extra):
    """On the circle (~2 m/s, 1 rad/s) a 14 ms readout modelled gives the error of the same scene
    seen by a global shutter (the bar: 1.5x; the two runs' noise differs, hence 2x here), and
    left unmodelled it costs more than either: the smoother's 7-9x, the MSCKF's (whose error
    on this 12 s circle is larger and varies more by seed: 0.04-0.085 m for the global shutter)
    1.75-3.5x on seeds 5-7 (measured with the closed form modelling the rows too)."""
    rolling, glob = shutter_datasets["rolling"][1], shutter_datasets["global"][1]
    on = _ate(rolling, backend, **extra)
    off = _ate(rolling, backend, readout=0.0, **extra)
    gs = _ate(glob, backend, **extra)
    assert on < 2.0 * gs + 0.002
    if backend == "smoother":
        assert off > 5 * on
    else:
        assert off > 1.5 * max(on, gs)


def test_isam2_under_a_rolling_shutter_relinearises_its_new_rigs(tmp_path):
    """The circle whose iSAM2 diverged when a grown track's new rig factor was linearised at a
    point up to 10 updates old (seed 8: 0.35 m, exit 3; docs/camera_model.md "Rolling shutter
    in iSAM2"): relinearised every update it keeps the global shutter's error (0.60x here). (Not
    asserted: that skip 10 still fails; a divergence's onset is chaotic in the last digits.)"""
    d = tmp_path / "rolling8"
    write_dataset(_sim(seed=8), d)
    gs = tmp_path / "global8"
    write_dataset(_sim(delay=0.0, seed=8), gs)
    on = _ate(d, "smoother", **{"smoother.mode": "isam2"})
    assert on < 2.0 * _ate(gs, "smoother", **{"smoother.mode": "isam2"}) + 0.002


def _perturbed(ds, deg: float, m: float):
    """The dataset with its camera's T_B_C ``deg`` / ``m`` off (sim.calibrations.miscalibrated)."""
    import dataclasses
    return dataclasses.replace(ds, camera=miscalibrated(ds.camera, deg, m))


def _extrinsics_replay(tmp_path, sequence: str):
    """(a 25 s replay of EuRoC's ``sequence`` motion, the same with its calibration 1 deg / 1 cm
    off, go(dataset, estimate) -> (the MSCKF's SE3 ATE on it, its extrinsics report))."""
    from conftest import shared_path
    gt = shared_path("euroc", "groundtruth", f"{sequence}.txt")
    d = tmp_path / sequence
    write_dataset(simulate(f"replay:{gt}", SimConfig(duration=25.0), seed=3), d)
    ds = read_dataset(d, warn=False)

    def go(dataset, estimate):
        r = run(dataset, with_values(RunConfig(backend="msckf"), {"camera.estimate_time_offset": False,
                                                                 "camera.estimate_extrinsics": estimate}))
        ate = evaluate(r.trajectory, ds.ground_truth, method="se3").metrics["ate"]["translation"]["rmse"]
        return ate, r.summary["backend_stats"].get("extrinsics")
    return ds, _perturbed(ds, 1.0, 0.01), go


def test_the_msckf_estimates_the_extrinsics_online(tmp_path):
    """A calibration 1 deg / 1 cm off, on a replay of EuRoC's V2_02 motion (rotation about every
    axis): estimated to well inside its prior, with a covariance that covers the error, and the
    ATE back to the true calibration's."""
    ds, bad, go = _extrinsics_replay(tmp_path, "V2_02_medium")
    ate_true, _ = go(ds, False)
    ate_bad, _ = go(bad, False)
    ate_est, ext = go(bad, True)
    T = np.array(ext["T_B_C"])
    ang = extrinsics_error(T, ds.camera.T_B_C)[0]
    dp = np.abs(T[:3, 3] - ds.camera.T_B_C[:3, 3])
    # the issue's bar 0.1 deg / 3 mm, and within 4 sigma of the filter's own covariance
    assert ang < 0.1 and ang < 4 * np.linalg.norm(ext["sigma_rot_deg"])
    assert np.linalg.norm(dp) < 0.003 and np.all(dp < 4 * np.array(ext["sigma_pos_m"]) + 1e-4)
    assert ext["change_deg"] > 0.9  # it moved (the 1 deg)
    assert ate_bad > 3 * ate_true and ate_est < 1.2 * ate_true + 0.001


def test_the_msckf_estimates_the_extrinsics_in_two_passes(tmp_path):
    """V1_01's slow motion leaves the extrinsics uncertain for seconds, and a filter keeps the
    drift its uncertain extrinsics left (one pass: 1.9x the true calibration's ATE on this
    replay, 2.7x on another seed). The first pass's extrinsics held as a considered state in a
    second pass bring the ATE back to the true calibration's (docs/camera_model.md "Extrinsics
    in two passes"), with the first pass's estimate and covariance reported."""
    ds, bad, go = _extrinsics_replay(tmp_path, "V1_01_easy")

    ate_true, _ = go(ds, False)
    ate_est, ext = go(bad, True)
    assert ext["passes"] == 2 and ext["change_deg"] > 0.9
    T = np.array(ext["T_B_C"])
    C = np.array(ext["covariance"])
    np.testing.assert_allclose(np.sqrt(np.diag(C)[3:]), ext["sigma_pos_m"])
    assert extrinsics_error(T, ds.camera.T_B_C)[0] < 4 * np.linalg.norm(ext["sigma_rot_deg"])
    assert np.all(np.abs(T[:3, 3] - ds.camera.T_B_C[:3, 3]) < 4 * np.array(ext["sigma_pos_m"]) + 1e-4)
    assert ate_est < 1.3 * ate_true + 0.001


def test_graph_msckf_is_the_ekf_with_a_rolling_shutter(shutter_datasets):
    """The MSCKF's factor-graph form runs the same loop (the row poses included): the same
    trajectory to rounding."""
    d = shutter_datasets["rolling"][1]
    v = {"camera.estimate_time_offset": False, "msckf.max_slam": 0}
    a = run(d, with_values(RunConfig(backend="msckf"), v)).trajectory
    b = run(d, with_values(RunConfig(backend="graph-msckf"), {**v, "graph_msckf.factors": "msckf"})).trajectory
    n = min(len(a.t_ns), len(b.t_ns))
    assert n > 100
    np.testing.assert_allclose(b.p_W[:n], a.p_W[:n], atol=1e-6)


def test_the_smoother_estimates_the_extrinsics_in_its_graph(tmp_path):
    """iSAM2 with T_B_C a variable of its graph (smoother/calibration.py), 1 deg / 1 cm off on a
    V2_02 replay: recovered to the issue's 0.1 deg / 3 mm, with marginal sigmas that cover it."""
    from conftest import shared_path
    gt = shared_path("euroc", "groundtruth", "V2_02_medium.txt")
    d = tmp_path / "v202"
    write_dataset(simulate(f"replay:{gt}", SimConfig(duration=25.0), seed=3), d)
    ds = read_dataset(d, warn=False)
    cfg = with_values(RunConfig(backend="smoother"), {"camera.estimate_time_offset": False,
                                                      "camera.estimate_extrinsics": True})
    r = run(_perturbed(ds, 1.0, 0.01), cfg)
    ext = r.summary["backend_stats"]["calibration"]["extrinsics"]
    T = np.array(ext["T_B_C"])
    ang = extrinsics_error(T, ds.camera.T_B_C)[0]
    dp = np.abs(T[:3, 3] - ds.camera.T_B_C[:3, 3])
    assert ang < 0.1 and ang < 4 * np.linalg.norm(ext["sigma_rot_deg"])
    # within 4 of its own sigmas (~1.5 mm per axis over these 25 s; the issue's 3 mm bar is the
    # benchmark's, over 40 s: benchmarks/camera_model.py)
    assert np.all(dp < 4 * np.array(ext["sigma_pos_m"]) + 1e-4) and np.linalg.norm(dp) < 0.006
    ate = evaluate(r.trajectory, ds.ground_truth, method="se3").metrics["ate"]["translation"]["rmse"]
    assert ate < 0.03  # (1 deg left in: 0.14 m on this replay)


def test_the_seed_follows_the_extrinsics_it_was_solved_with(tmp_path):
    """The closed form takes T_B_C as given: solved with a calibration 1 deg off, its velocity is
    several of its own sigmas off. The sensitivity (pipeline.extrinsics_sensitivity) predicts that
    change, and the warm-up pass's seed (pipeline.calibrate_seed) is back within its sigmas of
    the seed solved with the true calibration (docs/camera_model.md)."""
    from vigraph.backends.seed import error_state, without_yaw
    from vigraph.geometry import so3_log
    from vigraph.pipeline import backend_input, calibrate_seed, extrinsics_sensitivity
    res = simulate("msckf-circle", SimConfig(duration=8.0), seed=100)
    d = tmp_path / "circle"
    write_dataset(res, d)
    ds = read_dataset(d, warn=False)
    cfg = with_values(RunConfig(backend="msckf"), {"camera.estimate_time_offset": False,
                                                   "camera.estimate_extrinsics": True,
                                                   "init.pixel_noise": res.pixel_noise, "msckf.pixel_noise": res.pixel_noise})
    true_inp, true_search = backend_input(ds, cfg)
    bad = _perturbed(ds, 1.0, 0.0)
    inp, search = backend_input(bad, cfg)
    assert search.frame == true_search.frame

    def off(seed):  # the seed's error against the true calibration's, in its own sigmas (yaw: the gauge)
        e = without_yaw(error_state(seed.state, true_inp.seed.state)[:, None], seed.state.v_W)[:, 0]
        return e, e / np.sqrt(np.diag(seed.error_covariance()))

    e0, z0 = off(inp.seed)
    assert np.max(np.abs(z0[6:9])) > 3  # the velocity: several sigmas off
    cal, info, _ = calibrate_seed(inp, cfg, search.result)
    assert info["seed"] == "the closed form solved again at these extrinsics"
    # the sensitivity at the given calibration predicts the change
    Jg = extrinsics_sensitivity(inp, cfg, search.result).ext_jacobian
    d_ext = so3_log(ds.camera.T_B_C[:3, :3] @ bad.camera.T_B_C[:3, :3].T)
    pred = Jg[:, :3] @ d_ext
    sig = np.sqrt(np.diag(inp.seed.error_covariance()))
    # predicted to within ~1.5 own sigmas where the change is 3 or more (a secant over 1 deg)
    assert np.all(np.abs((e0 - pred) / sig)[6:9] < 0.5 * np.abs(z0[6:9]) + 1.5)
    _, z1 = off(cal.seed)
    assert np.all(np.abs(z1[np.r_[0:2, 3:12]]) < 3)


def test_the_closed_form_sees_each_row_at_its_time():
    """Noise-free IMU and pixels, a 14 ms readout on the circle (1 rad/s, 2 m/s): the closed form
    with each observation at its row's time (preintegration.at_rows) recovers velocity and
    gravity to the second-order expansion's truncation (d^3 of the motion: ~1e-6 of the speed),
    without it it is 6% off - and a global shutter's window holds no row times at all."""
    from vigraph.config import InitConfig
    from vigraph.init import initialize, make_window
    exact = ["camera.pixel_noise=0", "imu.gyro_noise_density=0", "imu.accel_noise_density=0",
             "imu.gyro_random_walk=0", "imu.accel_random_walk=0"]
    from vigraph.config import apply_overrides
    sim = simulate("msckf-circle", apply_overrides(SimConfig(duration=8.0), [f"camera.line_delay_us={LINE_DELAY_US}"] + exact),
                   seed=1)
    cfg = InitConfig(pixel_noise=0.1, estimate_accel_bias=False, estimate_gyro_bias=False, use_bias_priors=False,
                     min_accel_excitation=0.0, accel_bias_prior_sigma=1e-9, gyro_bias_prior_sigma=1e-9)
    frames = 20 + 4 * np.arange(10)
    gt = sim.ground_truth
    errors = []
    for imu in (sim.imu, None):
        win = make_window(sim.tracks, sim.camera, frames, cfg.pixel_noise, 2, 100, imu)
        assert (win.obs_dt is not None) == (imu is not None)
        r = initialize(sim.imu, win, sim.imu_noise, cfg)
        i = np.searchsorted(gt.t_ns, win.frame_t_ns[0])
        v = gt.R_W_B[i].T @ gt.v_W[i]
        errors.append(np.linalg.norm(r.v_B0 - v) / np.linalg.norm(v))
    assert errors[0] < 1e-5 and errors[1] > 0.01
    glob = simulate("msckf-circle", apply_overrides(SimConfig(duration=8.0), exact), seed=1)
    assert make_window(glob.tracks, glob.camera, frames, cfg.pixel_noise, 2, 100, glob.imu).obs_dt is None


def test_the_clock_test_does_not_read_the_readout_as_an_offset(tmp_path):
    """A synchronised rolling-shutter camera (14 ms readout) on a replay of V1_03's motion: the
    automatic clock's test (the closed form's offset search on the initialisation window) finds
    no offset - it read the readout as ~9 ms before the closed form modelled the rows (9.01 +-
    0.24 ms on this replay; the issue's V1_02 rendering: 5.99 ms)."""
    from conftest import shared_path
    gt = shared_path("euroc", "groundtruth", "V1_03_difficult.txt")
    d = tmp_path / "v103"
    write_dataset(simulate(f"replay:{gt}", with_values(SimConfig(duration=10.0), {"camera.line_delay_us": LINE_DELAY_US}),
                           seed=2), d)
    r = run(d, RunConfig(backend="msckf"))
    clock = r.summary["time_offset_s"]
    assert clock["tested"] is not None and np.isfinite(clock["tested"])
    assert abs(clock["tested"]) < max(3 * clock["tested_sigma"], 1e-3)
    assert "synchronised" in clock["mode"]


@pytest.fixture(scope="module")
def readout_circle(tmp_path_factory):
    """The circle (30 s, seed 3) with a 14.4 ms readout, and the same dataset with it given 30%
    long (18.7 ms)."""
    import dataclasses

    from vigraph.config import SimConfig, with_values
    from vigraph.frontends.sim import simulate, write_dataset
    from vigraph.io.dataset import read_dataset
    res = simulate("msckf-circle", with_values(SimConfig(duration=30.0), {"camera.line_delay_us": 30.0}), seed=3)
    d = tmp_path_factory.mktemp("readout") / "ds"
    write_dataset(res, d)
    ds = read_dataset(d, warn=False)
    return res, ds, dataclasses.replace(ds, camera=dataclasses.replace(ds.camera, readout_s=1.3 * ds.camera.readout_s))


def _readout_run(data, res, estimate, **keys):
    from vigraph.config import RunConfig, with_values
    from vigraph.eval import evaluate
    from vigraph.pipeline import run
    r = run(data, with_values(RunConfig(), {"backend": "msckf", "camera.estimate_readout": estimate, **keys}))
    return evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"], r


@pytest.mark.parametrize("keys", [pytest.param({}, marks=pytest.mark.slow), {"camera.estimate_time_offset": True}])
def test_a_readout_given_30_percent_wrong_is_recovered_online(readout_circle, keys):
    """camera.estimate_readout: a 14.4 ms readout given as 18.7 ms (30% long) is recovered by the
    MSCKF passes (measured on this circle: -0.38%, sigma 1.4%; the issue asks 5%). With the clock
    estimated too the passes estimate both (a readout 30% long reads, on one window, as an offset
    of half its excess: on the V1_03 replay the window's search took -2.5 ms and the readout
    alone came out 23% off); the clock then ends near 0."""
    res, ds, bad = readout_circle
    true = ds.camera.readout_s
    _, r = _readout_run(bad, res, True, **keys)
    found = r.summary["estimated_calibration"]["cam0"]["readout_s"]
    assert abs(found["value"] - true) < 0.05 * true, (found, true)
    assert found["sigma"] < 0.05 * true
    assert abs(r.summary["time_offset_s"]["total"]) < 1e-3, r.summary["time_offset_s"]


@pytest.mark.slow
def test_the_run_from_a_recovered_readout_is_the_true_readouts(readout_circle):
    """The run from the readout the passes found is the true readout's (0.0292 against 0.0291 m
    measured; 0.045 m with the wrong one as given)."""
    res, ds, bad = readout_circle
    given, _ = _readout_run(ds, res, False)
    wrong, _ = _readout_run(bad, res, False)
    fixed, _ = _readout_run(bad, res, True)
    assert wrong > 1.3 * given and fixed < 1.15 * given, (given, wrong, fixed)
