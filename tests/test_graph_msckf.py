"""graph-msckf: the MSCKF as a factor graph (linear factors, landmarks and old states
marginalised, nothing relinearised) - docs/graph_msckf.md."""

import numpy as np
import pytest

from vigraph.backends.graph_msckf.info_window import InfoWindow
from vigraph.backends.graph_msckf.model import InformationState
from vigraph.backends.msckf.filter import run_filter
from vigraph.backends.msckf.measurement import information, project_features
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.errors import ConfigError
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import backend_input, run


def schur_feature_information(Hx, Hf, r):
    """The landmark eliminated from ||Hx dx + Hf dp_f - r||^2 (docs/graph_msckf.md section 2):
    L = Hx^T Hx - Hx^T Hf (Hf^T Hf)^-1 Hf^T Hx, eta = Hx^T r - Hx^T Hf (Hf^T Hf)^-1 Hf^T r."""
    G = np.linalg.solve(Hf.T @ Hf, Hf.T @ np.column_stack([Hx, r]))
    return Hx.T @ Hx - Hx.T @ Hf @ G[:, :-1], Hx.T @ r - Hx.T @ Hf @ G[:, -1]


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_window_marginalisation_is_dropping_covariance_rows(rng):
    w = InfoWindow()
    dims = {"a": 3, "b": 6, "c": 2}
    for k, d in dims.items():
        w.add_variable(k, d)
    A = rng.normal(size=(20, 11))
    b = rng.normal(size=20)
    w.add_jacobian(["a", "b", "c"], A, b, 0.5)
    L = A.T @ A / 0.25
    mean = np.linalg.solve(L, A.T @ b / 0.25)
    np.testing.assert_allclose(w.covariance(), np.linalg.inv(L), rtol=1e-9, atol=1e-12)
    w.marginalize(["b"])
    C = np.linalg.inv(L)
    keep = np.r_[0:3, 9:11]
    np.testing.assert_allclose(w.covariance(), C[np.ix_(keep, keep)], rtol=1e-9, atol=1e-12)
    delta = w.solve()
    np.testing.assert_allclose(np.concatenate([delta["a"], delta["c"]]), mean[keep], atol=1e-10)
    assert not np.any(w.d)  # re-centred at the solution
    # a change of variables d_a = T d_new leaves the distribution the same
    T = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    before = w.covariance()
    w.substitute("a", T, ["a1", "a2"], [1, 2])
    Ti = np.eye(5)
    Ti[:3, :3] = np.linalg.inv(T)
    np.testing.assert_allclose(w.covariance(), Ti @ before @ Ti.T, rtol=1e-8, atol=1e-12)


def test_schur_complement_of_the_landmark_is_the_null_space_projection(rng):
    """Eliminating the landmark from ||H_X dx + H_f dp_f - r||^2 leaves H_X^T (I - Pi_f) H_X,
    the information of the MSCKF's A^T-projected residual (eq. 25-26)."""
    T, M, n = 1, 7, 9
    Hc = rng.normal(size=(T, M, 2, 6))
    Hf = rng.normal(size=(T, M, 2, 3))
    r = rng.normal(size=(T, M, 2))
    cl = rng.choice(n, (T, M), replace=False)
    Hx = np.zeros((2 * M, 6 * n))
    for m in range(M):
        Hx[2 * m:2 * m + 2, 6 * cl[0, m]:6 * cl[0, m] + 6] = Hc[0, m]
    L, eta = schur_feature_information(Hx, Hf[0].reshape(-1, 3), r[0].reshape(-1))
    r0, Q, W = project_features(r, Hc, Hf)
    Lp, ep = information(Hc, W, r0, cl, np.ones((T, M), bool), n)
    np.testing.assert_allclose(L, Lp, atol=1e-9)
    np.testing.assert_allclose(eta, ep, atol=1e-9)
    # and it is the minimum over the landmark: min_f ||Hx x + Hf f - r||^2 = x^T L x - 2 eta^T x + c
    F, rr = Hf[0].reshape(-1, 3), r[0].reshape(-1)
    c = rr @ (rr - F @ np.linalg.lstsq(F, rr, rcond=None)[0])
    for _ in range(3):
        x = rng.normal(size=6 * n)
        f = np.linalg.lstsq(F, rr - Hx @ x, rcond=None)[0]
        res = Hx @ x + F @ f - rr
        assert res @ res == pytest.approx(x @ L @ x - 2 * eta @ x + c, rel=1e-9)


@pytest.mark.parametrize("fej,fej_measurement,max_slam", [(False, False, 0), (True, False, 0), (True, True, 0),
                                                           (False, False, 10)])
def test_graph_msckf_equals_the_ekf(tmp_path, fej, fej_measurement, max_slam):
    """Same InitResult, same linearisation points: the graph (square-root information window,
    landmarks eliminated by QR, clones marginalised) and the EKF (covariance, null-space
    projection, Joseph update) give the same estimates and covariances."""
    sim = simulate("msckf-circle", SimConfig(duration=5.0), seed=3)
    write_dataset(sim, tmp_path / "ds")
    ds = read_dataset(tmp_path / "ds")
    cfg = with_values(RunConfig(), {"backend": "msckf", "init.pixel_noise": 0.5, "msckf.pixel_noise": 0.5,
                                    "msckf.n_max": 12, "msckf.fej": fej,
                                    "msckf.fej_measurement": fej_measurement, "msckf.max_slam": max_slam})
    inp, _ = backend_input(ds, cfg, first=0, last=ds.tracks.n_frames - 1)
    ekf = run_filter(inp, cfg.msckf)
    graph = run_filter(inp, cfg.msckf, InformationState())
    a, sa, b, sb = ekf.trajectory, ekf.stats, graph.trajectory, graph.stats
    assert sa.features_used == sb.features_used > 500
    assert sa.slam_features == sb.slam_features and (sa.slam_features > 5) == (max_slam > 0)
    assert sa.slam_updates == sb.slam_updates
    assert sa.features_rejected_chi2 == sb.features_rejected_chi2
    np.testing.assert_allclose(b.p_W, a.p_W, atol=1e-8)
    np.testing.assert_allclose(b.R_W_B, a.R_W_B, atol=1e-9)
    np.testing.assert_allclose(b.v_W, a.v_W, atol=1e-8)
    np.testing.assert_allclose(b.b_a, a.b_a, atol=1e-8)
    scale = np.abs(a.cov).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(a.cov - b.cov) / scale) < 1e-7


def test_graph_msckf_run_with_the_smoothers_factors(tmp_path):
    sim = simulate("msckf-circle", SimConfig(duration=8.0), seed=2)
    write_dataset(sim, tmp_path / "ds")
    from vigraph.cli import main
    assert main(["run", str(tmp_path / "ds"), "--backend", "graph-msckf", "--out", str(tmp_path / "r"),
                 "--set", "smoother.pixel_noise=0.5", "--set", "init.pixel_noise=0.5"]) == 0
    from vigraph.io.states import read_states
    st = read_states(tmp_path / "r" / "states.csv")
    ev = evaluate(st, sim.ground_truth, "posyaw")
    assert ev.metrics["ate"]["translation"]["rmse"] < 0.1
    assert st.cov is not None and np.all(np.linalg.eigvalsh(st.cov) > 0)


def test_graph_msckf_unknown_factor_source_is_a_clear_error(tmp_path):
    sim = simulate("msckf-circle", SimConfig(duration=4.0), seed=2)
    write_dataset(sim, tmp_path / "ds")
    with pytest.raises(ConfigError, match="graph_msckf.factors: 'ekf' is not one of smoother, msckf"):
        with_values(RunConfig(backend="graph-msckf"), {"graph_msckf.factors": "ekf"})
    from vigraph.cli import main
    assert main(["run", str(tmp_path / "ds"), "--backend", "graph-msckf", "--out", str(tmp_path / "r"),
                 "--set", "graph_msckf.factors=ekf"]) == 2
    assert not (tmp_path / "r").exists()  # refused before any work


def test_graph_msckf_msckf_factors_through_the_pipeline_equal_the_ekf(tmp_path):
    """`vigraph run --backend graph-msckf --set graph_msckf.factors=msckf` = `--backend msckf`."""
    sim = simulate("msckf-circle", SimConfig(duration=4.0), seed=5)
    write_dataset(sim, tmp_path / "ds")
    out = {}
    for backend in ("msckf", "graph-msckf"):
        cfg = with_values(RunConfig(), {"backend": backend, "init.pixel_noise": 0.5, "msckf.pixel_noise": 0.5,
                                        "graph_msckf.factors": "msckf"})
        out[backend] = run(tmp_path / "ds", cfg).trajectory
    np.testing.assert_allclose(out["graph-msckf"].p_W, out["msckf"].p_W, atol=1e-8)
    np.testing.assert_allclose(out["graph-msckf"].cov, out["msckf"].cov, rtol=1e-6, atol=1e-14)


def test_graph_msckf_window_too_small_is_a_clear_error(tmp_path):
    sim = simulate("msckf-circle", SimConfig(duration=4.0), seed=2)
    write_dataset(sim, tmp_path / "ds")
    from vigraph.cli import main
    assert main(["run", str(tmp_path / "ds"), "--backend", "graph-msckf", "--out", str(tmp_path / "r"),
                 "--set", "graph_msckf.window=1"]) == 2
    assert not (tmp_path / "r" / "states.csv").exists()
