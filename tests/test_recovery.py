"""The smoothers' recovery from a failed update (docs/smoother.md "Recovering from a failed
update"): a rebuild keeps everything; a restart keeps what the solver knew (the marginal of the
last good keyframe), a bare start only where that cannot be had; nothing escapes as an
exception; every recovery is named in the summary with what it cost."""

import numpy as np
import pytest

from tests.test_smoother import dataset, run_cfg
from vigraph.eval import evaluate
from vigraph.pipeline import run

INJECTED = "Indeterminate linear system detected (injected)"


def ate(r, res) -> float:
    return evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]


@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    """A 12 s circle and its undisturbed fixed-lag and iSAM2 runs."""
    ds, res = dataset(tmp_path_factory.mktemp("rec"), "msckf-circle", duration=12.0, seed=3)
    clean = {m: run(ds, run_cfg(pixel=res.pixel_noise, mode=m)) for m in ("fixed-lag", "isam2")}
    return ds, res, clean


def _fail_update_at(monkeypatch, cls, j_fail: int, rebuild: bool):
    """``cls._update`` raising once at keyframe ``j_fail`` after the factors went in (as GTSAM
    fails); with ``rebuild`` False the rebuild fails too (the restart path)."""
    original = cls._update

    def failing(self, graph, values, j, n_before):
        original(self, graph, values, j, n_before)
        if j == j_fail and not getattr(self, "_injected", False):
            self._injected = True
            raise RuntimeError(INJECTED)
    monkeypatch.setattr(cls, "_update", failing)
    if not rebuild:
        def refusing(self, graph, theta, j):
            raise RuntimeError(INJECTED)
        monkeypatch.setattr(cls, "_rebuilt", refusing)


def test_a_failed_fixed_lag_update_is_rebuilt_without_loss(circle, monkeypatch):
    """fixed-lag rebuilds its solver with everything it held (the marginal of the keyframes it
    dropped among it) and its timestamps: no restart, a covariance on every row, and the same
    estimate up to the rebuild's relinearisation (ATE within 1.2x)."""
    from vigraph.backends.smoother import runner
    ds, res, clean = circle
    _fail_update_at(monkeypatch, runner.FixedLagSmoother, 60, rebuild=True)
    hit = run(ds, run_cfg(pixel=res.pixel_noise, mode="fixed-lag"))
    s = hit.summary["backend_stats"]
    assert s["failures_recovered"] == 1 and s["solver_rebuilds"] == 1 and s["solver_restarts"] == 0
    assert s["recoveries"][0]["how"].startswith("rebuilt") and s["recoveries"][0]["lost"] == "nothing"
    assert s["covariance_failures"] == 0 and np.all(np.isfinite(hit.trajectory.cov))
    assert ate(hit, res) < 1.2 * ate(clean["fixed-lag"], res)


@pytest.mark.parametrize("mode", ["fixed-lag", "isam2"])
def test_a_restart_keeps_what_the_solver_knew(circle, monkeypatch, mode):
    """With the rebuild failing too, the solver restarts from keyframe 60's joint marginal in
    everything it held: named so in the summary; right after it the velocity is known to the
    undisturbed run's sigma (within 2x: the restart loses the open tracks), where a restart from
    loose priors (RESTART_SIGMAS, the previous recovery) knew it to 0.1 m/s; the keyframes before
    keep their smoothed estimates and covariances (a row on every frame), and the ATE stays within
    2x of the undisturbed run's (the restart cuts the tracks and the final relinearisation)."""
    from vigraph.backends.smoother import factors, runner
    ds, res, clean = circle
    cls = runner.FixedLagSmoother if mode == "fixed-lag" else runner.Isam2Smoother
    _fail_update_at(monkeypatch, cls, 60, rebuild=False)
    hit = run(ds, run_cfg(pixel=res.pixel_noise, mode=mode))
    s = hit.summary["backend_stats"]
    assert s["failures_recovered"] == 1 and s["solver_restarts"] == 1
    rec = s["recoveries"][0]
    assert rec["how"].startswith("restarted from the marginal of x60") and rec["keyframe"] == 60
    assert rec["cost_s"] >= 0 and 0 < rec["t_s"] < 12
    assert np.all(np.isfinite(hit.trajectory.cov))
    row = int(np.searchsorted(hit.trajectory.t_ns, res.frame_t_ns[0] + 6_100_000_000))  # just after
    sig = {k: np.sqrt(np.diag(r.trajectory.cov[row])[6:]).max() for k, r in (("hit", hit), ("clean", clean[mode]))}
    assert sig["hit"] < 2 * sig["clean"] and sig["hit"] < 0.5 * factors.RESTART_SIGMAS["vel"]
    assert ate(hit, res) < 2 * ate(clean[mode], res)


def test_a_restart_that_fails_again_does_not_escape(circle, monkeypatch):
    """The restart's own update failing (the real recording's traceback in fixed-lag's restart):
    the marginal's start, then the bare one, then the keyframe is kept at its prediction and the
    next starts bare; the run finishes, each failure counted."""
    from vigraph.backends.smoother import runner
    ds, res, _ = circle
    _fail_update_at(monkeypatch, runner.FixedLagSmoother, 60, rebuild=False)
    original = runner.FixedLagSmoother._solver_update
    calls = {"n": 0}

    def failing_twice(self, graph, values, j):
        if getattr(self, "_injected", False) and calls["n"] < 2:  # the two restarts at keyframe 60
            calls["n"] += 1
            raise RuntimeError(INJECTED)
        return original(self, graph, values, j)
    monkeypatch.setattr(runner.FixedLagSmoother, "_solver_update", failing_twice)
    hit = run(ds, run_cfg(pixel=res.pixel_noise, mode="fixed-lag", covariances=False))
    s = hit.summary["backend_stats"]
    assert calls["n"] == 2 and s["failures_recovered"] == 3
    assert s["recoveries"][0]["how"].startswith("no solver took")
    assert len(hit.trajectory) == hit.summary["frames_processed"] and np.all(np.isfinite(hit.trajectory.p_W))


@pytest.mark.parametrize("mode", ["isam2", "batch"])
def test_one_refused_marginal_loses_only_its_own_rows(circle, monkeypatch, mode, tmp_path):
    """A keyframe whose marginal every query refuses (the solver's and the retry's, or the
    batch's joint query and then its own): its rows go without a covariance ('nan' in
    states.csv) and summary.json covariance_gaps says when and why; every other row keeps its
    own, as the undisturbed run has it."""
    from vigraph.backends.smoother import batch_smoother, factors, incremental
    from vigraph.io.states import read_states
    ds, res, _ = circle
    cfg = run_cfg(pixel=res.pixel_noise, mode=mode)
    clean = run(ds, cfg)
    bad = 40 if mode == "isam2" else 81  # (the batch's keyframes are every frame)
    key = incremental.X(bad)
    real = (incremental.keyframe_covariance, factors.joint_covariances)

    class Refusing:
        """A marginals object refusing ``key``."""
        def __init__(self, m):
            self.m = m

        def marginalCovariance(self, k):
            if k == key:
                raise RuntimeError(INJECTED)
            return self.m.marginalCovariance(k)

        def jointMarginalCovariance(self, keys):
            if key in keys:
                raise RuntimeError(INJECTED)
            return self.m.jointMarginalCovariance(keys)
    monkeypatch.setattr(incremental, "keyframe_covariance", lambda s, j, nav: real[0](Refusing(s), j, nav))
    for module in (incremental, batch_smoother):
        monkeypatch.setattr(module, "joint_covariances", lambda m, js, missing=None: real[1](Refusing(m), js, missing))
    hit = run(ds, cfg, tmp_path / "run")
    gaps = hit.summary["covariance_gaps"]
    assert len(gaps) == 1 and INJECTED in gaps[0]["why"]
    has = hit.trajectory.has_cov
    assert 1 <= (~has).sum() <= 3 and has.sum() == len(has) - gaps[0]["rows"]  # its own rows only
    np.testing.assert_allclose(hit.trajectory.cov[has], clean.trajectory.cov[has], rtol=1e-6, atol=1e-12)
    states = read_states(tmp_path / "run" / "states.csv")
    assert np.array_equal(states.has_cov, has)
    assert hit.summary["backend_stats"]["covariance_failures"] == 1
