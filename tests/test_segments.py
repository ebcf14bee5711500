"""The batch solved by segments (backends/smoother/segments.py, docs/long_recording.md "Split
batch"): the boundary chain's messages are the whole Gaussian's marginals, and the split batch
equals the monolithic one - its states, covariances and iterations - here, on local worker
processes and on Dask."""

import numpy as np
import pytest

import gtsam

from tests.test_smoother import dataset, run_cfg
from vigraph.backends.smoother import warm_start
from vigraph.backends.smoother.segments import Info, Structure, chain, shared_steps
from vigraph.geometry import so3_exp
from vigraph.pipeline import run

# Conditioning-derived bound for comparing two exact eliminations of the same linear system in
# a different order: the relative rounding error is ~ cond * eps (cond <= 1e4 below).
LINEAR_RTOL = 1e-9


def _chain_gaussian(rng, K=4, per=3):
    """A random positive-definite Gaussian on K*per Point3 keys in a chain of overlapping
    blocks: segment s's factor on keys [s*per - 1, (s+1)*per] (one key shared with each
    neighbour), as an Info per segment and the dense whole."""
    keys = [gtsam.symbol("l", i) for i in range(K * per)]
    n = 3 * len(keys)
    G, g = np.zeros((n, n)), np.zeros(n)
    parts = []
    for s in range(K):
        ks = keys[max(0, s * per - 1):(s + 1) * per]
        A = rng.normal(size=(3 * len(ks) + 6, 3 * len(ks)))
        Gs, gs = A.T @ A + 0.5 * np.eye(3 * len(ks)), rng.normal(size=3 * len(ks))
        parts.append((ks, Info(ks, Gs, gs)))
        idx = np.concatenate([np.arange(3 * keys.index(k), 3 * keys.index(k) + 3) for k in ks])
        G[np.ix_(idx, idx)] += Gs
        g[idx] += gs
    return keys, parts, G, g


def _reduced(info: Info, shared) -> Info:
    return info.marginal(set(shared)) if shared else Info.empty()


def test_chain_messages_give_the_whole_solution_and_marginals():
    rng = np.random.default_rng(0)
    keys, parts, G, g = _chain_gaussian(rng)
    assert np.linalg.cond(G) < 1e4
    st = Structure.of([ks for ks, _ in parts])
    reduced = [_reduced(info, st.shared[s]) for s, (_, info) in enumerate(parts)]
    M, N = chain(reduced, st.boundary)
    x = np.linalg.solve(G, g)
    cov = np.linalg.inv(G)
    steps = shared_steps(M, N)
    for k, d in steps.items():  # the shared keys' step is the whole system's
        i = 3 * keys.index(k)
        np.testing.assert_allclose(d, x[i:i + 3], rtol=LINEAR_RTOL, atol=LINEAR_RTOL * np.abs(x).max())
    for s, (ks, info) in enumerate(parts):  # a segment with its messages: the whole's marginal
        local = info.plus(M[s]).plus(N[s + 1])
        C = np.linalg.inv(local.G)
        off = local.offsets()
        for k in ks:
            a, b = off[k]
            i = 3 * keys.index(k)
            np.testing.assert_allclose(C[a:b, a:b], cov[i:i + 3, i:i + 3], rtol=LINEAR_RTOL,
                                       atol=LINEAR_RTOL * np.abs(cov).max())


def test_a_message_as_pairwise_factors_sums_to_itself():
    rng = np.random.default_rng(1)
    _, parts, _, _ = _chain_gaussian(rng, K=1, per=4)
    info = parts[0][1]
    gfg = gtsam.GaussianFactorGraph()
    for f in info.factors():
        gfg.push_back(f)
    back = Info.of(gfg)
    order = [back.keys.index(k) for k in info.keys]
    idx = np.concatenate([np.arange(3 * i, 3 * i + 3) for i in order])
    np.testing.assert_allclose(back.G[np.ix_(idx, idx)], info.G, rtol=1e-12, atol=1e-12 * np.abs(info.G).max())
    np.testing.assert_allclose(back.g[idx], info.g, rtol=1e-12, atol=1e-12 * np.abs(info.g).max())


def _compare(a, b, n_rows):
    """Two batch runs' trajectories: the same solution (positions to 1 um) and covariances (0.01%)."""
    assert len(a.t_ns) == len(b.t_ns) == n_rows
    np.testing.assert_allclose(a.p_W, b.p_W, rtol=0, atol=1e-6)
    da, db = np.diagonal(a.cov, axis1=1, axis2=2), np.diagonal(b.cov, axis1=1, axis2=2)
    np.testing.assert_allclose(db, da, rtol=1e-4)


@pytest.fixture(scope="module")
def short_circle(tmp_path_factory):
    ds, res = dataset(tmp_path_factory.mktemp("seg"), "msckf-circle", duration=12.0, seed=3)
    mono = run(ds, run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=0.0))
    return ds, res, mono


@pytest.mark.parametrize("where", ["here", "processes"])
def test_split_batch_equals_the_monolithic_one(short_circle, where):
    ds, res, mono = short_circle
    split = run(ds, run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=3.0,
                            batch_workers=1 if where == "here" else 2))
    s, m = split.summary["backend_stats"], mono.summary["backend_stats"]
    assert s["batch_segments"] == 4 and m["batch_segments"] == 1
    assert s["batch_workers"] == (1 if where == "here" else 2)
    assert s["batch_iterations"] == m["batch_iterations"] > 1
    assert s["batch_error_after"] == pytest.approx(m["batch_error_after"], rel=1e-6)
    _compare(mono.trajectory, split.trajectory, len(res.frame_t_ns))


def test_a_chunk_in_its_own_gauge_is_joined_into_the_one_before():
    """join: a chunk's estimates rotated about gravity and moved (its own yaw and position
    gauge) are mapped back exactly onto the chunk before's frame, and taken from the boundary on."""
    rng = np.random.default_rng(4)
    t_ns = np.arange(40, dtype=np.int64) * 100_000_000
    truth = {f: (so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 2, 3), rng.normal(0, 1, 3), rng.normal(0, .1, 3),
                 rng.normal(0, .01, 3)) for f in range(40)}
    Rg, tg = so3_exp(np.array([0, 0, 2.5])), np.array([3.0, -1.0, 0.5])  # the chunk's gauge
    prev = {f: x for f, x in truth.items() if f < 30}
    cur = {f: (Rg.T @ R, Rg.T @ (p - tg), Rg.T @ v, ba, bg) for f, (R, p, v, ba, bg) in truth.items() if f >= 10}
    assert warm_start.alignable(np.arange(40), 10, 25, t_ns)
    assert not warm_start.alignable(np.arange(40), 20, 25, t_ns)  # 2 keyframes in the second half
    joined = warm_start.join(prev, cur, 25, t_ns)
    assert sorted(joined) == list(range(40))
    for f in range(25, 40):
        for got, want in zip(joined[f], truth[f]):
            np.testing.assert_allclose(got, want, atol=1e-12)
    assert all(joined[f][0] is prev[f][0] for f in range(25))


def test_split_batch_warm_started_in_chunks_reaches_the_same_optimum(short_circle, monkeypatch):
    """The warm start in chunks from their own closed-form seeds (warm_start.py) changes only
    Levenberg-Marquardt's starting point: the solution is the one-graph batch's."""
    ds, res, mono = short_circle
    monkeypatch.setattr(warm_start, "WARM_CHUNK_MIN_S", 5.0)  # the 12 s sequence in 2 chunks
    monkeypatch.setattr(warm_start, "WARM_OVERLAP_S", 4.0)
    split = run(ds, run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=3.0, batch_workers=2))
    s, m = split.summary["backend_stats"], mono.summary["backend_stats"]
    assert s["batch_warm_chunks"] == 2 and m["batch_warm_chunks"] == 1
    # LM stops when an iteration lowers the error by less than its relative tolerance (1e-5):
    # from another start it stops at another point that close to the optimum
    assert s["batch_error_after"] == pytest.approx(m["batch_error_after"], rel=1e-3)
    a, b = mono.trajectory, split.trajectory
    sigma = np.sqrt(np.diagonal(a.cov, axis1=1, axis2=2)[:, 3:6])
    assert np.max(np.abs(a.p_W - b.p_W) / sigma) < 0.1


def test_split_batch_with_the_calibration_estimated(tmp_path):
    """The extrinsics and the time offset are variables of every segment (on each boundary)."""
    ds, res = dataset(tmp_path, "msckf-circle", duration=8.0, seed=4)
    cfg = dict(pixel=res.pixel_noise, mode="batch")
    calib = {"camera.estimate_extrinsics": True, "camera.estimate_time_offset": True}
    from vigraph.config import with_values
    mono = run(ds, with_values(run_cfg(**cfg, batch_segment_s=0.0), calib))
    split = run(ds, with_values(run_cfg(**cfg, batch_segment_s=2.0, batch_workers=1), calib))
    assert split.summary["backend_stats"]["batch_segments"] >= 4
    _compare(mono.trajectory, split.trajectory, len(mono.trajectory.t_ns))
    cm, cs = (r.summary["backend_stats"]["calibration"] for r in (mono, split))
    for key in ("sigma_rot_deg", "sigma_pos_m"):
        assert cs["extrinsics"][key] == pytest.approx(cm["extrinsics"][key], rel=1e-4)


def test_split_batch_on_dask(short_circle):
    distributed = pytest.importorskip("dask.distributed")
    ds, res, mono = short_circle
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        split = run(ds, run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=3.0,
                                batch_dask=c.scheduler_address))
    assert split.summary["backend_stats"]["batch_workers"] == 2
    _compare(mono.trajectory, split.trajectory, len(res.frame_t_ns))
    # the segments were kept on the workers (segments.WorkerSegments) and given back at the end
    from vigraph.backends.smoother import segments
    assert segments._HELD == {}


def test_segments_kept_on_workers_solve_as_those_sent_with_each_task(short_circle, monkeypatch):
    """WorkerSegments (a segment's values kept where it is solved; only steps, errors and R_s
    travel) and MasterSegments (the values sent with every task) are the same iterations: the
    same solution to rounding, on the same in-process executor."""
    from vigraph.backends.smoother import segments
    ds, res, mono = short_circle
    cfg = run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=3.0, batch_workers=1)
    sent = run(ds, cfg)

    class Pinned(segments.LocalExecutor):
        holds = True
        addresses = ["here", "there"]

        def map_on(self, fn, homes, *iterables):
            return self.map(fn, *iterables)

    monkeypatch.setattr(segments, "LocalExecutor", Pinned)
    kept = run(ds, cfg)
    assert segments._HELD == {}
    assert kept.summary["backend_stats"]["batch_iterations"] == sent.summary["backend_stats"]["batch_iterations"]
    np.testing.assert_allclose(kept.trajectory.p_W, sent.trajectory.p_W, atol=1e-9)
    np.testing.assert_allclose(kept.trajectory.cov, sent.trajectory.cov, rtol=1e-6, atol=1e-12)


def test_the_warm_start_runs_its_chunks_on_dask_too(short_circle, monkeypatch):
    """On Dask the warm start is cut into chunks as on local processes (one per Dask worker; it
    ran in one piece there: issue 44, 12 s against 7 s on a 5-minute circle), and the solution
    is the one the local pool's chunks reach."""
    distributed = pytest.importorskip("dask.distributed")
    ds, res, mono = short_circle
    monkeypatch.setattr(warm_start, "WARM_CHUNK_MIN_S", 5.0)  # the 12 s sequence in 2 chunks
    monkeypatch.setattr(warm_start, "WARM_OVERLAP_S", 4.0)
    local = run(ds, run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=3.0, batch_workers=2))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        on_dask = run(ds, run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=3.0,
                                  batch_dask=c.scheduler_address))
    s = on_dask.summary["backend_stats"]
    assert s["batch_warm_chunks"] == 2 and s["batch_workers"] == 2
    _compare(local.trajectory, on_dask.trajectory, len(res.frame_t_ns))


def test_summed_smart_factors_are_the_same_gaussian_in_fewer_wider_factors():
    """factors.linearize: runs of smart factors summed into one HessianFactor each give the
    graph's own linearisation (the same G and g), no factor spans more keyframes than allowed,
    and the non-smart factors are kept as they are."""
    from gtsam.symbol_shorthand import X
    from vigraph.backends.smoother.factors import keyframe_of, linearize
    rng = np.random.default_rng(3)
    K = gtsam.Cal3_S2(400.0, 400.0, 0.0, 320.0, 240.0)
    n, span = 30, 8
    poses = [gtsam.Pose3(gtsam.Rot3.Ypr(0.02 * j, 0.0, 0.0), np.array([0.1 * j, 0.0, 0.0])) for j in range(n)]
    values = gtsam.Values()
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    for j, P in enumerate(poses):
        values.insert(X(j), P.retract(1e-3 * rng.normal(size=6)))
        if j:
            graph.add(gtsam.BetweenFactorPose3(X(j - 1), X(j), poses[j - 1].between(P),
                                               gtsam.noiseModel.Isotropic.Sigma(6, 1e-2)))
    params = gtsam.SmartProjectionParams()
    params.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
    smart = 0
    for t in range(40):  # tracks of 2-8 keyframes, started in keyframe order
        a = int(t * (n - 8) / 40)
        length = int(rng.integers(2, 9))
        point = np.array([0.1 * a + rng.uniform(-1, 2), rng.uniform(-1, 1), rng.uniform(4, 8)])
        f = gtsam.SmartProjectionPoseFactorCal3_S2(gtsam.noiseModel.Isotropic.Sigma(2, 1.0), K, params)
        for j in range(a, a + length):
            uv = gtsam.PinholeCameraCal3_S2(poses[j], K).project(point)
            f.add(uv + rng.normal(scale=0.5, size=2), X(j))
        graph.add(f)
        smart += 1
    plain, summed = graph.linearize(values), linearize(graph, values, span=span)
    assert summed.size() < plain.size() - smart // 2  # the runs merged most tracks
    for i in range(summed.size()):
        js = [keyframe_of(k) for k in summed.at(i).keys()]
        assert max(js) - min(js) <= max(span, 7)  # a run, or one track wider than the span
    a, b = Info.of(plain), Info.of(summed)
    order = [b.keys.index(k) for k in a.keys]
    idx = np.concatenate([np.arange(6 * i, 6 * i + 6) for i in order])
    np.testing.assert_allclose(b.G[np.ix_(idx, idx)], a.G, rtol=0, atol=1e-12 * np.abs(a.G).max())
    np.testing.assert_allclose(b.g[idx], a.g, rtol=0, atol=1e-12 * np.abs(a.g).max() + 1e-300)


def test_a_segment_refused_in_every_ordering_is_anchored(short_circle, monkeypatch):
    """A segment of the split batch whose covariance system GTSAM refuses in every ordering (the
    30-minute circle from 750 s on: its absolute position uncertainty beyond the pivot test's
    bound) is solved again anchored at the gauge cap: every row keeps a covariance, the anchored
    segment is named, and the other segments' covariances are those of the unanchored run."""
    from vigraph.backends.smoother import segments
    ds, res, _ = short_circle
    cfg = run_cfg(pixel=res.pixel_noise, mode="batch", batch_segment_s=3.0, batch_workers=1)
    clean = run(ds, cfg)
    real = segments.marginals
    seen = {"n": 0}

    def refusing(gfg, values):
        seen["n"] += 1
        if seen["n"] == 3:  # the third segment's first attempt (its anchored one passes)
            raise RuntimeError("Indeterminate linear system detected (injected)")
        return real(gfg, values)
    monkeypatch.setattr(segments, "marginals", refusing)
    hit = run(ds, cfg)
    s = hit.summary["backend_stats"]
    assert len(s["batch_covariances_anchored_at_s"]) == 1 and not hit.summary["covariance_gaps"]
    assert np.all(hit.trajectory.has_cov)
    t0 = s["batch_covariances_anchored_at_s"][0]
    rows = (hit.trajectory.t_ns - hit.trajectory.t_ns[0]) * 1e-9 < t0 - 1e-6  # the segments before it
    np.testing.assert_allclose(hit.trajectory.cov[rows], clean.trajectory.cov[rows], rtol=1e-6, atol=1e-15)
