"""The GTSAM smoother and the pipeline: noise-free exactness, every mode end to end with the run
directory, outliers, failure recovery, a clear error when initialisation never succeeds."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import shared_path
from vigraph.cli import main
from vigraph.config import RunConfig, SimConfig, apply_overrides, with_values
from vigraph.errors import VigraphError
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.states import read_states
from vigraph.io.tum import read_tum
from vigraph.pipeline import run

# The bar for noise-free replay: the trajectory equals the truth to 1 mm.
NOISE_FREE_ATE_M = 1e-3


def dataset(tmp_path, scenario, sets=(), duration=8.0, noise=True, seed=2, name="ds"):
    res = simulate(scenario, apply_overrides(SimConfig(duration=duration, noise=noise), list(sets)), seed=seed)
    out = tmp_path / name
    write_dataset(res, out)
    return out, res


def run_cfg(pixel=0.5, **smoother):
    return with_values(RunConfig(), {"init.pixel_noise": pixel, "smoother.pixel_noise": pixel,
                                     **{f"smoother.{k}": v for k, v in smoother.items()}})


def test_noise_free_replay_equals_truth(tmp_path):
    gt = shared_path("euroc", "groundtruth", "V2_01_easy.txt")
    ds, res = dataset(tmp_path, f"replay:{gt}", duration=25.0, noise=False)
    # from the (exact) closed form: the static start's zero velocity is an approximation, and the
    # replay's first seconds creep at a few mm/s (the zero-velocity factors' 0.01 m/s too: from a
    # window grown over the creep they cost 4 mm there)
    r = run(ds, with_values(run_cfg(covariances=False), {"init.standstill": False, "smoother.zupt": False}))
    ev = evaluate(r.trajectory, res.ground_truth, "posyaw")
    assert ev.metrics["ate"]["translation"]["rmse"] < NOISE_FREE_ATE_M
    assert ev.metrics["ate"]["translation"]["max"] < 3 * NOISE_FREE_ATE_M


def test_noise_free_circle_equals_truth(tmp_path):
    ds, res = dataset(tmp_path, "msckf-circle", duration=10.0, noise=False)
    r = run(ds, run_cfg(covariances=False))
    ev = evaluate(r.trajectory, res.ground_truth, "posyaw")
    assert ev.metrics["ate"]["translation"]["rmse"] < NOISE_FREE_ATE_M


@pytest.mark.parametrize("mode", ["isam2", "fixed-lag", "batch"])
def test_modes_write_the_run_directory(tmp_path, mode):
    ds, res = dataset(tmp_path, "msckf-circle", duration=8.0)
    out = tmp_path / "run"
    r = run(ds, run_cfg(mode=mode, lag_s=2.0), out)
    for name in ("trajectory.tum", "states.csv", "init.json", "summary.json", "config.yaml"):
        assert (out / name).exists(), name
    tum = read_tum(out / "trajectory.tum")
    states = read_states(out / "states.csv")
    assert len(tum) == len(states) == r.summary["frames_processed"]
    np.testing.assert_array_equal(tum.t_ns, res.frame_t_ns[-len(tum):])  # one row per camera frame
    assert states.cov is not None and np.all(np.isfinite(states.cov))  # marginal covariances
    s = json.loads((out / "summary.json").read_text())
    assert s["backend"] == "smoother" and s["mode"] == mode and "failures_recovered" in s
    init = json.loads((out / "init.json").read_text())
    assert init["status"] == "ok" and len(init["v_B0"]) == 3
    ev = evaluate(r.trajectory, res.ground_truth, "posyaw")
    # a sanity bound for 8 s (the accuracy targets are in benchmarks/smoother_replay.py)
    assert ev.metrics["ate_pct_of_distance"] < 0.5
    if mode == "batch":  # the frames before the initialisation window are kept
        assert r.trajectory.t_ns[0] == res.frame_t_ns[0]


def test_batch_bundle_adjustment_converges_below_isam2(tmp_path):
    """The batch's Levenberg-Marquardt converges (the smart factors' degeneracy switches made it
    give up after one step on OpenVINS's simulation: 0.0187 m against 0.0084 m now) and its
    optimum, on every frame with every track one landmark, is below iSAM2's error (the mean
    over two runs of 20 s: single short runs go either way, 3 of 5 at 10 s)."""
    ate = {"isam2": [], "batch": []}
    for seed in (1, 2):
        ds, res = dataset(tmp_path, "msckf-circle", duration=20.0, seed=seed, name=f"ds{seed}")
        for mode in ate:
            r = run(ds, run_cfg(pixel=res.pixel_noise, mode=mode, covariances=mode == "batch" and seed == 1))
            ate[mode].append(evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"])
            s = r.summary["backend_stats"]
        assert s["batch_iterations"] > 1 and s["batch_error_after"] < s["batch_error_before"]
        assert s["keyframes"] == r.summary["frames_processed"]  # every frame a keyframe
        if seed == 1:
            assert np.all(np.isfinite(r.trajectory.cov))
    assert np.mean(ate["batch"]) < np.mean(ate["isam2"])


def test_outlier_tracks_still_converge(tmp_path):
    ds, res = dataset(tmp_path, "msckf-circle", ["camera.outlier_rate=0.05"], duration=10.0)
    r = run(ds, run_cfg())
    ev = evaluate(r.trajectory, res.ground_truth, "posyaw")
    assert ev.metrics["ate_pct_of_distance"] < 0.2


def test_isam2_final_estimate_converges_and_gates_outlier_tracks(tmp_path):
    """iSAM2's final estimate (docs/smoother.md "iSAM2's final estimate"): Gauss-Newton steps with
    everything relinearised lower the graph's error, and the gate at the solution takes out the
    drifting tracks. With 5% of the tracks drifting off their landmark, the ATE is well below that
    of the estimate as iSAM2 leaves it (the mean of two 20 s runs: 0.0122 against 0.0230 m here,
    every one of 5 seeds better by 28-50%); on clean tracks the gate takes out about what the
    inlier bound lets through (0.1% of observations, ~1% of 15-keyframe segments)."""
    ate = {10: [], 0: []}
    for seed in (1, 2):
        ds, res = dataset(tmp_path, "msckf-circle", ["camera.outlier_rate=0.05"], duration=20.0, seed=seed,
                          name=f"ds{seed}")
        for n in ate:
            r = run(ds, run_cfg(pixel=res.pixel_noise, isam2_final_iterations=n, covariances=False))
            ate[n].append(evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"])
            s = r.summary["backend_stats"]
            if n:
                assert s["isam2_final_iterations"] >= 1 and s["isam2_gated_at_solution"] >= 1
                before, after = s["isam2_final_error"]
                assert after < before
            else:
                assert s["isam2_final_iterations"] == 0 and not s["isam2_final_error"]
    assert np.mean(ate[10]) < 0.8 * np.mean(ate[0])
    ds, res = dataset(tmp_path, "msckf-circle", duration=20.0, seed=1, name="clean")
    s = run(ds, run_cfg(pixel=res.pixel_noise, covariances=False)).summary["backend_stats"]
    assert s["isam2_gated_at_solution"] < 0.05 * s["camera_updates"]


def test_failure_is_recovered_and_counted(tmp_path, monkeypatch):
    """A GTSAM failure mid-run restarts from the last good state and is counted."""
    from vigraph.backends.smoother import runner
    ds, res = dataset(tmp_path, "msckf-circle", duration=6.0)
    real = runner.Isam2Smoother._estimate
    calls = {"n": 0}

    def flaky(self, j):
        calls["n"] += 1
        if calls["n"] == 20:
            raise RuntimeError("Indeterminant linear system detected while working near variable x20")
        return real(self, j)
    monkeypatch.setattr(runner.Isam2Smoother, "_estimate", flaky)
    r = run(ds, run_cfg(covariances=False))
    assert r.summary["failures_recovered"] == 1
    assert "Indeterminant" in r.summary["backend_stats"]["failure_messages"][0]
    ev = evaluate(r.trajectory, res.ground_truth, "posyaw")
    assert ev.metrics["ate_pct_of_distance"] < 3.0  # restarted from the last good state, not lost


def test_initialisation_that_never_succeeds_says_why(tmp_path, capsys):
    ds, _ = dataset(tmp_path, "seed-random", ["seed_random.mu_a=0", "seed_random.sigma_a=0"], duration=6.0)
    cfg = with_values(run_cfg(), {"init.frame_step": 1})
    with pytest.raises(VigraphError, match="no window with enough acceleration"):
        run(ds, cfg, None)
    with pytest.raises(VigraphError, match="no complete window"):
        run(ds, run_cfg(), None)  # 10 frames every 4th at 0.3 s do not fit in 6 s
    code = main(["run", str(ds), "--out", str(tmp_path / "r"), "--set", "init.frame_step=1"])
    err = capsys.readouterr().err
    assert code == 2 and "initialisation failed" in err and not (tmp_path / "r").exists()


def test_run_cli_and_refusing_to_overwrite(tmp_path):
    ds, _ = dataset(tmp_path, "msckf-circle", duration=5.0)
    out = tmp_path / "r"
    assert main(["run", str(ds), "--backend", "smoother", "--mode", "isam2", "--out", str(out),
                 "--set", "smoother.pixel_noise=0.5", "--set", "init.pixel_noise=0.5", "--duration", "4"]) == 0
    assert (out / "trajectory.tum").exists()
    r = subprocess.run([sys.executable, "-m", "vigraph.cli", "run", str(ds), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "already exists" in r.stderr


def test_keyframe_policies(tmp_path):
    from vigraph.backends.smoother.incremental import select_keyframes
    from vigraph.config import SmootherConfig
    _, res = dataset(tmp_path, "msckf-circle", duration=3.0)
    n = res.tracks.n_frames
    assert len(select_keyframes(res.tracks, 0, n - 1, SmootherConfig(keyframe="every"))) == n
    kt = select_keyframes(res.tracks, 0, n - 1, SmootherConfig(keyframe="time", keyframe_interval_s=0.2))
    assert np.all(np.diff(res.tracks.frame_t_ns[kt][:-1]) >= 0.2e9 - 1e6) and kt[-1] == n - 1
    kp = select_keyframes(res.tracks, 0, n - 1, SmootherConfig(keyframe="parallax", keyframe_parallax_px=40,
                                                               keyframe_interval_s=1.0))
    assert 2 < len(kp) < n


def test_init_msckf_eval_do_not_import_gtsam(tmp_path):
    """The registry, the MSCKF, graph-msckf's information form and imu-only run without gtsam."""
    out, _ = dataset(tmp_path, "msckf-circle", duration=3.0)
    code = ("import sys, vigraph.init, vigraph.eval, vigraph.pipeline, vigraph.backends.seed; "
            "from vigraph.backends import backend_names; backend_names(); "
            "from vigraph.config import RunConfig, with_values; from vigraph.pipeline import run; "
            "[run(sys.argv[1], with_values(RunConfig(), {'backend': b, 'graph_msckf.factors': 'msckf', "
            "'init.pixel_noise': 0.5})) for b in ('msckf', 'graph-msckf', 'imu-only')]; "
            "print('gtsam' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_isam2_horizon_marginalises_without_losing_accuracy(tmp_path):
    """iSAM2 with a horizon (isam2_horizon_s) marginalises the keyframes older than it: no
    failure, a covariance on every row, and the ATE of the unbounded solver (within 30%: the
    marginals' fixed linearisation; 0.0198 against 0.0199 m on 60 s with 20 s)."""
    from vigraph.backends.smoother.isam2 import ISAM2_HORIZON_STEP_S
    assert ISAM2_HORIZON_STEP_S < 40.0 - 8.0
    ds, res = dataset(tmp_path, "msckf-circle", duration=40.0, seed=5)  # one marginalisation every 30 s
    runs = {h: run(ds, run_cfg(pixel=res.pixel_noise, isam2_horizon_s=h)) for h in (0.0, 8.0)}
    ate = {h: evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]
           for h, r in runs.items()}
    s = runs[8.0].summary["backend_stats"]
    assert s["failures_recovered"] == 0 and s["covariance_failures"] == 0
    assert s["isam2_final_iterations"] == 0  # not after a marginalisation (docs/smoother.md)
    assert np.all(np.isfinite(runs[8.0].trajectory.cov))
    assert ate[8.0] < 1.3 * ate[0.0]
    # the estimates differ (the old keyframes were marginalised: not a horizon never applied)
    assert np.abs(runs[8.0].trajectory.p_W - runs[0.0].trajectory.p_W).max() > 1e-6


def test_isam2_gauge_anchor_caps_the_boundary(tmp_path, monkeypatch):
    """With a gauge cap below the boundary's position sigma, iSAM2's horizon step anchors the
    boundary keyframe's position at its estimate (factors.gauge_cap_m, docs/smoother.md "The
    gauge at the horizon"): the later keyframes' position sigmas shrink (the drift before the
    boundary counts only as the cap) and the estimate stays close (within 25% of the ATE here,
    where the cap is 10x below the sigma; at the real cap it engages only past 0.05 m)."""
    from vigraph.backends.smoother import factors
    ds, res = dataset(tmp_path, "msckf-circle", duration=40.0, seed=5)
    cfg = run_cfg(pixel=res.pixel_noise, isam2_horizon_s=8.0)
    free = run(ds, cfg)
    monkeypatch.setattr(factors, "GAUGE_MARGIN", 0.02)  # a cap of ~4 mm, below the boundary's ~3 cm
    anchored = run(ds, cfg)
    s0, s1 = free.summary["backend_stats"], anchored.summary["backend_stats"]
    assert s0["gauge_anchors"] == 0 and s1["gauge_anchors"] >= 1
    assert s1["failures_recovered"] == 0 and s1["covariance_failures"] == 0
    ate = {k: evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]
           for k, r in (("free", free), ("anchored", anchored))}
    assert ate["anchored"] < 1.25 * ate["free"]
    sig = lambda r: np.sqrt(np.trace(r.trajectory.cov[-1][3:6, 3:6]))  # the last row's position sigma
    assert sig(anchored) < 0.8 * sig(free)


@pytest.mark.parametrize("mode", ["isam2", "fixed-lag"])
def test_a_refused_marginal_is_retried_on_the_whole_graph(tmp_path, monkeypatch, mode):
    """A keyframe whose marginal the solver's query refuses (GTSAM's Cholesky test: seen at the
    replayed loop's stops) gets it from the Marginals of the solver's whole linear graph
    (``covariances_retried``), the sigmas those the solver gives when it does not refuse.
    fixed-lag: the same Gaussian eliminated in two orderings (rounding ~ cond * eps, cond < 1e8:
    1e-6; 4e-9 here). iSAM2: its Bayes tree keeps cached linear factors, which a fresh
    linearisation at its linearisation point reproduces only to a few % (4.6% here): 10%."""
    from vigraph.backends.smoother import incremental
    ds, res = dataset(tmp_path, "msckf-circle", duration=10.0, seed=4)
    cfg = run_cfg(pixel=res.pixel_noise, mode=mode)
    clean = run(ds, cfg)
    original = incremental.keyframe_covariance
    refused = set()

    def refusing(solver, j, nav):
        if j % 7 == 3 and type(solver).__name__ in ("ISAM2", "IncrementalFixedLagSmoother"):
            refused.add(j)
            raise RuntimeError("Indeterminate linear system detected (injected)")
        return original(solver, j, nav)

    monkeypatch.setattr(incremental, "keyframe_covariance", refusing)
    hit = run(ds, cfg)
    s = hit.summary["backend_stats"]
    assert refused and s["covariances_retried"] == len(refused) and s["covariance_failures"] == 0
    a, b = clean.trajectory.cov, hit.trajectory.cov
    assert np.all(np.isfinite(b))
    sa, sb = (np.sqrt(np.diagonal(c, axis1=1, axis2=2)) for c in (a, b))
    assert np.abs(sb / sa - 1).max() < (0.1 if mode == "isam2" else 1e-6)


def test_isam2_failed_update_is_rebuilt_without_loss(tmp_path, monkeypatch):
    """A failed iSAM2 update is recovered by rebuilding the solver with all it held
    (docs/smoother.md "Recovering from a failed update"): no restart, a covariance on every row,
    the tracks keep growing in their (moved) factor slots, and the ATE is no worse than the
    undisturbed run's (the rebuild relinearises every factor at once: better here, 0.0067
    against 0.0115 m)."""
    from vigraph.backends.smoother import runner
    ds, res = dataset(tmp_path, "msckf-circle", duration=12.0, seed=3)
    cfg = run_cfg(pixel=res.pixel_noise)
    clean = run(ds, cfg)
    original = runner.Isam2Smoother._update

    def failing_once(self, graph, values, j, n_before):
        original(self, graph, values, j, n_before)
        if j == 60 and not getattr(self, "_injected", False):
            self._injected = True  # as GTSAM fails: after the factors and values went in
            raise RuntimeError("Indeterminate linear system detected (injected)")

    monkeypatch.setattr(runner.Isam2Smoother, "_update", failing_once)
    hit = run(ds, cfg)
    s = hit.summary["backend_stats"]
    assert s["failures_recovered"] == 1 and s["solver_rebuilds"] == 1 and s["solver_restarts"] == 0
    assert s["covariance_failures"] == 0 and np.all(np.isfinite(hit.trajectory.cov))
    ate = {k: evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]
           for k, r in (("clean", clean), ("hit", hit))}
    assert ate["hit"] < 1.2 * ate["clean"]  # (here 0.0067 against 0.0115 m)
