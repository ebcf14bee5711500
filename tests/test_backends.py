"""The back-end interface: the registry, imu-only through the pipeline, eval and compare, config
precedence of the CLI, covariances between keyframes, the typed IMU error."""

import json

import numpy as np
import pytest

from vigraph.backends import (BackendInput, BackendOutput, BackendStats, backend_names, get_backend,
                              register_backend)
from vigraph.cli import main
from vigraph.config import RunConfig, SimConfig, dump_yaml, with_values
from vigraph.errors import ConfigError, ImuError
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.io.states import read_states
from vigraph.pipeline import backend_input, run

# Dead reckoning from a noise-free closed-form seed: the seed's error (~1e-7 relative) grows
# with t^2 over the few seconds of the test; 1 cm is far above that and far below any bug.
IMU_ONLY_NOISE_FREE_M = 0.01


@pytest.fixture
def circle(circle_dataset_dir):
    return circle_dataset_dir


def px(cfg: RunConfig, value=0.5, **more) -> RunConfig:
    return with_values(cfg, {"init.pixel_noise": value, "smoother.pixel_noise": value,
                             "msckf.pixel_noise": value, **more})


def test_registry_names_and_unknown_name():
    assert backend_names()[:4] == ("smoother", "msckf", "graph-msckf", "imu-only")
    assert get_backend("smoother").settings(RunConfig().smoother) == {"mode": "isam2"}
    with pytest.raises(ConfigError, match="unknown backend 'kalman' \\(one of smoother, msckf"):
        get_backend("kalman")


def test_a_registered_backend_runs_through_the_pipeline(circle):
    """A back-end is one function registered under a name: the pipeline finds it."""
    seen = {}

    @register_backend("test-constant", help="the seed, held (a test)")
    def constant(inp: BackendInput) -> BackendOutput:
        seen["inp"] = inp
        frames = np.arange(inp.first_frame, inp.last_frame + 1)
        s = inp.seed.state
        from vigraph.types import Trajectory
        n = len(frames)
        traj = Trajectory(inp.tracks.frame_t_ns[frames], np.repeat(s.p_W[None], n, 0),
                          np.repeat(s.R_W_B[None], n, 0))
        return BackendOutput(traj, frames, BackendStats(update_ms=(1.0, 3.0)))
    try:
        r = run(circle[0], px(RunConfig(backend="test-constant")))
        assert seen["inp"].config is None and seen["inp"].seed.state.t_ns == r.init.t0_ns
        assert r.summary["backend"] == "test-constant" and r.summary["backend_stats"]["update_ms_median"] == 2.0
        assert len(r.trajectory) == seen["inp"].last_frame - seen["inp"].first_frame + 1
    finally:
        from vigraph.backends import base
        base._REGISTRY.pop("test-constant")


def test_backend_input_is_checked(circle):
    ds = read_dataset(circle[0])
    inp, search = backend_input(ds, px(RunConfig()))
    with pytest.raises(Exception, match="frame range"):
        BackendInput(inp.imu, inp.noise, inp.camera, inp.tracks, inp.seed, inp.first_frame, 10 ** 6, 9.81)
    with pytest.raises(Exception, match="seed's time"):
        BackendInput(inp.imu, inp.noise, inp.camera, inp.tracks, inp.seed, inp.first_frame + 1,
                     inp.last_frame, 9.81)
    with pytest.raises(TypeError):
        inp.sections["x"] = 1  # read-only


def test_imu_only_noise_free_follows_the_truth(tmp_path):
    sim = simulate("msckf-circle", SimConfig(duration=4.0, noise=False), seed=2)
    write_dataset(sim, tmp_path / "ds")
    r = run(tmp_path / "ds", px(RunConfig(backend="imu-only")))
    ev = evaluate(r.trajectory, sim.ground_truth, "posyaw", n_first=1)
    assert ev.metrics["ate"]["translation"]["max"] < IMU_ONLY_NOISE_FREE_M
    assert r.summary["frames_processed"] == len(r.keyframes)


def test_imu_only_covariance_grows_and_covers_its_drift(circle):
    r = run(circle[0], px(RunConfig(backend="imu-only")))
    pos_var = np.trace(r.trajectory.cov[:, 3:6, 3:6], axis1=1, axis2=2)
    assert np.all(np.diff(pos_var) > 0)  # no measurement: the uncertainty only grows
    ev = evaluate(r.trajectory, circle[1].ground_truth, "posyaw", n_first=1)
    from vigraph.eval import metrics as M
    nees = M.nees(ev.est, ev.gt)["position"]
    assert np.median(nees) < 30  # consistent-ish, not overconfident by orders of magnitude


def test_imu_only_through_the_cli_eval_and_compare(circle, tmp_path):
    ds = str(circle[0])
    sets = ["--set", "init.pixel_noise=0.5", "--set", "msckf.pixel_noise=0.5"]
    assert main(["run", ds, "--backend", "imu-only", "--out", str(tmp_path / "imu"), *sets]) == 0
    assert main(["run", ds, "--backend", "msckf", "--out", str(tmp_path / "msckf"), *sets]) == 0
    s = json.loads((tmp_path / "imu" / "summary.json").read_text())
    assert s["backend"] == "imu-only" and s["config"]["backend"] == "imu-only"
    assert main(["eval", str(tmp_path / "imu"), "--gt", ds, "--out", str(tmp_path / "ev")]) == 0
    assert main(["compare", str(tmp_path / "imu"), str(tmp_path / "msckf"), "--gt", ds,
                 "--out", str(tmp_path / "cmp")]) == 0
    m = json.loads((tmp_path / "cmp" / "metrics.json").read_text())
    assert m["imu"]["ate"]["translation"]["rmse"] > m["msckf"]["ate"]["translation"]["rmse"]
    # the report: NEES in the filter's gauge as median and share inside the bounds (not a mean
    # that the first poses blow up), explained; the initialisation errors; each stage's time;
    # captions in words; no literal backticks on the page
    nees = m["msckf"]["nees"]["position"]
    assert nees["gauge"].startswith("first pose") and 0.5 < nees["median"] < 30 and nees["fraction_inside"] > 0.5
    md = (tmp_path / "cmp" / "report.md").read_text()
    assert "NEES pos (median)" in md and "NEES: each estimate aligned on its first pose" in md
    assert "## Initialisation against the ground truth" in md and "| msckf | ok (" in md
    assert "## Run time of each stage [s]" in md and "![Trajectories seen from above" in md
    # the stage table's total is the run's own time, as its success line says (issue 44)
    total = json.loads((tmp_path / "msckf" / "summary.json").read_text())["pipeline_s"]
    lines = md.splitlines()
    stage_rows = lines[lines.index("## Run time of each stage [s]"):]
    row = next(r for r in stage_rows if r.startswith("| msckf |"))
    assert float(row.rstrip(" |").split("|")[-1]) == pytest.approx(total, rel=1e-3)
    page = (tmp_path / "cmp" / "report.html").read_text()
    assert "`" not in page and "<code>" in page and "<figcaption>NEES over time" in page


def test_config_file_backend_is_kept_unless_the_flag_is_given(circle, tmp_path):
    """--config run.yaml with backend: msckf runs the MSCKF; a given --backend overrides it."""
    cfg_file = tmp_path / "run.yaml"
    cfg_file.write_text(dump_yaml(px(RunConfig(backend="msckf"), **{"duration": 3.0})))
    assert main(["run", str(circle[0]), "--config", str(cfg_file), "--out", str(tmp_path / "a")]) == 0
    a = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert a["backend"] == "msckf" and a["config"]["duration"] == 3.0
    assert main(["run", str(circle[0]), "--config", str(cfg_file), "--backend", "imu-only",
                 "--duration", "2", "--out", str(tmp_path / "b")]) == 0
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert b["backend"] == "imu-only" and b["config"]["duration"] == 2.0


def test_klt_section_is_settable_on_the_run(tmp_path):
    cfg = with_values(RunConfig(), {"klt.max_features": 200, "klt.fb_threshold_px": 1.0})
    assert cfg.klt.max_features == 200
    assert main(["run", str(tmp_path), "--out", str(tmp_path / "r"), "--set", "klt.max_feature=3"]) == 2


def test_smoother_rows_between_keyframes_get_their_own_covariance(circle):
    r = run(circle[0], px(RunConfig()))
    kf = set(r.keyframes.tolist())
    cov = r.trajectory.cov
    first = r.keyframes[0]
    rows = [i for i in range(len(cov)) if first + i not in kf]
    assert rows
    for i in rows[:20]:  # a predicted frame: more position uncertainty than its keyframe
        assert np.trace(cov[i, 3:6, 3:6]) > np.trace(cov[i - 1, 3:6, 3:6])
        assert np.all(np.linalg.eigvalsh(cov[i]) > 0)
    assert r.summary["backend_stats"]["covariance_failures"] == 0


def test_predicted_covariance_jacobian_numeric():
    """The Jacobian of pim.predict (body-frame rotation error, world position and velocity),
    against central differences."""
    gtsam = pytest.importorskip("gtsam")
    from vigraph.backends.smoother.factors import _predicted_covariance, bias, imu_params, pose
    from vigraph.geometry import so3_exp
    from vigraph.types import ImuNoise
    params = imu_params(ImuNoise(1e-3, 1e-2, 1e-4, 1e-3, 200.0), 9.81, 1e-4)
    b = bias([0.05, -0.02, 0.01], [0.001, 0.002, -0.003])
    pim = gtsam.PreintegratedCombinedMeasurements(params, b)
    for k in range(20):
        pim.integrateMeasurement(np.array([0.3, -0.2 + 0.01 * k, 9.9]), np.array([0.1, -0.3, 0.5]), 0.005)
    R0, p0, v0 = so3_exp([0.1, -0.2, 0.3]), np.array([1.0, 2.0, 0.5]), np.array([0.4, -0.3, 0.2])

    def out(d):
        nav = gtsam.NavState(pose(R0 @ so3_exp(d[0:3]), p0 + d[3:6]), v0 + d[6:9])
        n = pim.predict(nav, b)
        R1 = n.pose().rotation().matrix()
        return R1, n.pose().translation(), n.velocity()
    R1, p1, v1 = out(np.zeros(9))
    J = np.zeros((9, 9))
    h = 1e-6
    for k in range(9):
        d = np.zeros(9)
        d[k] = h
        Ra, pa, va = out(d)
        Rb, pb, vb = out(-d)
        from vigraph.geometry import so3_log
        J[:, k] = np.concatenate([(so3_log(R1.T @ Ra) - so3_log(R1.T @ Rb)), pa - pb, va - vb]) / (2 * h)
    C = np.diag(np.arange(1, 10) * 1e-4)
    nav0 = gtsam.NavState(pose(R0, p0), v0)
    G = np.eye(9)
    G[3:, 3:] = np.kron(np.eye(2), R0)
    expected = J @ C @ J.T + G @ pim.preintMeasCov()[:9, :9] @ G.T
    np.testing.assert_allclose(_predicted_covariance(C, nav0, pim), expected, rtol=1e-6, atol=1e-12)


def test_propagation_beyond_the_imu_is_an_imu_error():
    from vigraph.backends.msckf.propagation import ImuPropagator
    from vigraph.types import ImuNoise, ImuSamples
    t = np.arange(10, dtype=np.int64) * 5_000_000
    imu = ImuSamples(t, np.zeros((10, 3)), np.tile([0, 0, 9.81], (10, 1)))
    prop = ImuPropagator(imu, ImuNoise(1e-3, 1e-2, 1e-4, 1e-3, 200.0), 9.81)
    with pytest.raises(ImuError, match="does not cover"):
        prop.step(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0, int(t[-1]) + 1)


def test_smoother_supports_radtan_with_k3():
    pytest.importorskip("gtsam")
    from vigraph.backends.smoother.factors import Projection
    from vigraph.camera import project, undistort_points
    from vigraph.config import SmootherConfig
    from vigraph.types import CameraModel
    cam = CameraModel(752, 480, 458.0, 457.0, 367.0, 248.0, "radtan", np.array([-0.28, 0.07, 2e-4, 1.8e-5, 0.01]))
    proj = Projection(cam, SmootherConfig())
    assert not proj.raw  # Cal3DS2 has no k3: undistorted pixels on a pinhole
    uv = project(cam, np.array([[0.3, -0.2, 1.0], [-0.1, 0.15, 2.0]]))
    np.testing.assert_allclose(proj.pixels(uv), undistort_points(cam, uv) * [458.0, 457.0] + [367.0, 248.0])


def test_states_csv_rows_between_keyframes_are_not_copies(circle, tmp_path):
    assert main(["run", str(circle[0]), "--out", str(tmp_path / "r"), "--set", "init.pixel_noise=0.5",
                 "--set", "smoother.pixel_noise=0.5"]) == 0
    st = read_states(tmp_path / "r" / "states.csv")
    sig = np.sqrt(np.diagonal(st.cov, axis1=1, axis2=2))
    assert not np.all(sig[1::2] == sig[0::2][:len(sig[1::2])])
