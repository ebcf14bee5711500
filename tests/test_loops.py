"""Loop closure (vigraph/loops, docs/loop_closure.md): the pieces against exact answers, then
the whole on a rendered circle whose every lap sees the same walls."""

from __future__ import annotations

import numpy as np
import pytest

from vigraph.geometry import adjoint, se3, se3_inverse, so3_exp
from vigraph.loops.merge import merged
from vigraph.loops.places import Vocabulary, candidates, place_frames
from vigraph.loops.verify import Loop, Poses, drift_gate, pose_covariance, triangulate
from vigraph.types import CameraModel, FeatureTracks, Trajectory


def _camera():
    return CameraModel(width=752, height=480, fx=450.0, fy=450.0, cx=376.0, cy=240.0, T_B_C=np.eye(4))


def test_tracks_of_two_visits_merge_unless_they_share_a_frame():
    # track 1 in frames 0-2, track 7 in frames 5-6 (a revisit), track 8 in frames 2-3
    fi = np.array([0, 1, 2, 5, 6, 2, 3])
    tid = np.array([1, 1, 1, 7, 7, 8, 8])
    tr = FeatureTracks(np.arange(7) * 50_000_000, fi, tid, np.zeros((7, 2)))
    out, st = merged(tr, np.array([[7, 1], [8, 1]]))
    assert st == {"pairs": 2, "joined": 1, "refused_shared_frame": 1}
    f, _ = out.track(1)
    assert f.tolist() == [0, 1, 2, 5, 6]  # the oldest id survives, across the gap
    assert out.track(8)[0].tolist() == [2, 3]
    assert 7 not in out.track_ids
    same, st = merged(tr, np.zeros((0, 2)))
    assert same is tr and st["joined"] == 0


def test_a_point_seen_from_the_estimate_is_triangulated_exactly():
    cam = _camera()
    rng = np.random.default_rng(1)
    P = np.array([0.3, -0.2, 4.0])
    t_ns = np.arange(6) * 100_000_000
    R = np.array([so3_exp(rng.normal(0, 0.05, 3)) for _ in t_ns])
    p = np.c_[np.linspace(0, 1.0, 6), np.zeros(6), np.zeros(6)]
    uv = []
    for Ri, pi in zip(R, p):
        q = Ri.T @ (P - pi)
        uv.append([cam.fx * q[0] / q[2] + cam.cx, cam.fy * q[1] / q[2] + cam.cy])
    tracks = FeatureTracks(t_ns, np.arange(6), np.zeros(6, int), np.array(uv))
    poses = Poses(t_ns, Trajectory(t_ns, p, R), cam.T_B_C)
    got = triangulate(tracks, poses, cam, 0, tol=1e-6)
    assert got is not None and np.linalg.norm(got - P) < 1e-9 * np.linalg.norm(P) * 1e3
    # too little parallax: two rays from one spot
    poses0 = Poses(t_ns, Trajectory(t_ns, np.zeros((6, 3)) + p[:1], R), cam.T_B_C)
    assert triangulate(tracks, poses0, cam, 0, tol=1e-2) is None


def test_the_adjoint_moves_a_perturbation_across_a_pose():
    rng = np.random.default_rng(2)
    T = se3(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    xi = rng.normal(0, 1e-3, 6)
    right = T @ se3(so3_exp(xi[:3]), xi[3:])
    a = adjoint(T) @ xi
    left = se3(so3_exp(a[:3]), a[3:]) @ T
    assert np.abs(right - left).max() < 1e-5  # second order in |xi|


def test_a_pose_covariance_matches_the_spread_of_noisy_solves():
    """sigma^2 (J^T J)^-1 against the Gauss-Newton solutions of many noisy views: the sample
    covariance's trace within 20% (200 samples: the trace's relative sigma is ~ 0.1/sqrt(6)x)."""
    from scipy.optimize import least_squares
    from vigraph.loops.verify import _residuals
    rng = np.random.default_rng(3)
    P_W = np.c_[rng.uniform(-2, 2, 60), rng.uniform(-1.5, 1.5, 60), rng.uniform(3, 6, 60)]
    T_W_C = np.eye(4)
    xy = P_W[:, :2] / P_W[:, 2:3]
    sigma = 1.0 / 450.0
    C = pose_covariance(T_W_C, P_W, xy, sigma)
    sols = []
    for _ in range(200):
        z = xy + rng.normal(0, sigma, xy.shape)
        f = lambda x: _residuals(se3_inverse(T_W_C @ se3(so3_exp(x[:3]), x[3:])), P_W, z)  # noqa: E731
        sols.append(least_squares(f, np.zeros(6), xtol=1e-12, ftol=1e-12).x)
    S = np.cov(np.array(sols).T)
    assert abs(np.trace(S) / np.trace(C) - 1) < 0.2


def test_loops_move_onto_keyframes_with_the_estimates_relative_poses():
    """A loop between two frames that are not keyframes, on a noise-free trajectory: moved to
    the nearest keyframes its relative pose is exactly theirs; between keyframes it is kept as
    it is, covariance included; a loop whose two ends meet at one keyframe is left out."""
    from vigraph.pipeline import keyframe_loops
    n = 100
    t_ns = np.arange(n, dtype=np.int64) * 50_000_000
    a = np.linspace(0, 3, n)
    R = np.array([so3_exp([0.1 * np.sin(x), 0.2, x]) for x in a])
    p = np.c_[np.cos(a), np.sin(a), 0.1 * a]
    traj = Trajectory(t_ns, p, R, np.zeros((n, 3)))
    T = lambda f: se3(R[f], p[f])
    cov = np.diag([1e-6, 2e-6, 3e-6, 1e-4, 2e-4, 3e-4])
    kfs = np.arange(0, n, 2)
    loops = [Loop(query=81, match=11, score=1.0, T_match_query=se3_inverse(T(11)) @ T(81), cov=cov),
             Loop(query=80, match=10, score=1.0, T_match_query=se3_inverse(T(10)) @ T(80), cov=cov),
             Loop(query=41, match=40, score=1.0, T_match_query=se3_inverse(T(40)) @ T(41), cov=cov)]
    out = keyframe_loops(loops, kfs, t_ns, traj)
    assert len(out) == 2
    (q, m, T_mq, C), (q2, m2, T2, C2) = out
    assert q % 2 == 0 and m % 2 == 0 and abs(q - 81) == 1 and abs(m - 11) == 1
    assert np.abs(T_mq - se3_inverse(T(m)) @ T(q)).max() < 1e-12
    assert (q2, m2) == (80, 10) and np.array_equal(C2, cov)
    A = adjoint(se3_inverse(se3_inverse(T(81)) @ T(q)))
    assert np.allclose(C, A @ cov @ A.T, rtol=1e-12, atol=0)


def test_places_every_interval_and_candidates_need_a_neighbour_that_agrees():
    t_ns = np.arange(100) * 100_000_000
    counts = np.full(100, 50)
    counts[10:20] = 3
    f = place_frames(t_ns, counts, 0.5, 25)
    assert f[0] == 0 and 10 not in f and np.all(np.diff(t_ns[f]) >= 500_000_000)
    # 6 places: 3 and 4 revisit 0 and 1; place 5 alike with 2 alone (no neighbour agrees)
    bags = np.eye(6)
    bags[3] = bags[0] * 0.9 + bags[3] * 0.436
    bags[4] = bags[1] * 0.9 + bags[4] * 0.436
    bags[5] = bags[2] * 0.9 + bags[5] * 0.436
    bags[3:] /= np.linalg.norm(bags[3:], axis=1, keepdims=True)
    # neighbours' scores: give each place a little of the one before it
    bags = bags + 0.05 * np.roll(bags, 1, axis=0)
    bags /= np.linalg.norm(bags, axis=1, keepdims=True)
    t_s = np.array([0.0, 0.5, 30.0, 60.0, 60.5, 90.0])
    got = candidates(bags, t_s, 10.0, 0.3, 1, 2.0)
    assert {(q, m) for q, m, _ in got} == {(3, 0), (4, 1)}


def test_a_vocabulary_puts_a_descriptor_in_its_nearest_word():
    rng = np.random.default_rng(4)
    words = rng.integers(0, 256, (8, 32), dtype=np.uint8)
    noisy = []
    for w in words:  # 50 copies of each word, 10 of 256 bits flipped
        bits = np.unpackbits(np.repeat(w[None], 50, 0), axis=1)
        for row in bits:
            row[rng.choice(256, 10, replace=False)] ^= 1
        noisy.append(np.packbits(bits, axis=1))
    voc = Vocabulary.learn(noisy, 8)
    got = [voc.words_of(d) for d in noisy]
    assert all(len(set(g.tolist())) == 1 for g in got)  # each word's copies together
    assert len({int(g[0]) for g in got}) == 8  # and apart from the others'


@pytest.fixture(scope="module")
def two_laps(tmp_path_factory):
    """A rendered msckf-circle of 12 s (a lap every 9.4 s: the first 2.6 s seen again)."""
    from vigraph.cli import main
    out = tmp_path_factory.mktemp("loops") / "circle"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "12", "--render", "--out", str(out),
                 "--set", "camera.jpeg_quality=90"]) == 0
    return out


def _relative_truth(gt, t_q: int, t_m: int) -> np.ndarray:
    from vigraph.geometry import interpolate_poses
    R, p = interpolate_poses(np.array([t_m, t_q]), gt.t_ns, gt.R_W_B, gt.p_W)
    return se3_inverse(se3(R[0], p[0])) @ se3(R[1], p[1])


def test_a_revisit_is_found_verified_and_merged_into_the_batch(two_laps, tmp_path):
    """The second lap's places are matched to the first's; every accepted loop's relative pose
    within the issue's 5 cm / 0.5 deg of the truth; the batch (and iSAM2) solved again on the
    merged tracks is no worse than its odometry, which is the run without loops bit for bit."""
    import json
    from vigraph.cli import main
    from vigraph.eval import evaluate
    from vigraph.geometry import so3_log
    from vigraph.io.dataset import read_dataset
    from vigraph.io.loops_csv import read_loops
    from vigraph.io.tum import read_tum
    common = ["run", str(two_laps), "--mode", "batch"]
    assert main(common + ["--set", "loops.enabled=false", "--out", str(tmp_path / "plain")]) == 0
    assert not (tmp_path / "plain" / "loops.csv").exists() and not (tmp_path / "plain" / "trajectory_odometry.tum").exists()
    assert main(common + ["--set", "loops.enabled=true", "--set", "loops.exclude_recent_s=5",
                          "--out", str(tmp_path / "loops")]) == 0
    run = tmp_path / "loops"
    s = json.loads((run / "summary.json").read_text())["loops"]
    assert s["accepted"] >= 1 and s["landmarks_merged"] > 0 and s["applied"] == "merged landmarks, solved again"
    gt = read_dataset(two_laps).ground_truth
    loops = read_loops(run / "loops.csv")
    accepted = [lp for lp in loops if lp["accepted"]]
    assert len(accepted) == s["accepted"] and len(loops) == s["verified"]
    for lp in accepted:
        assert lp["t_query_ns"] - lp["t_match_ns"] >= 5e9
        D = se3_inverse(_relative_truth(gt, lp["t_query_ns"], lp["t_match_ns"])) @ lp["T_match_query"]
        assert np.linalg.norm(D[:3, 3]) < 0.05 and np.degrees(np.linalg.norm(so3_log(D[:3, :3]))) < 0.5
    assert (run / "trajectory_odometry.tum").read_bytes() == (tmp_path / "plain" / "trajectory.tum").read_bytes()
    ate = {name: evaluate(read_tum(run / name), gt, "posyaw").metrics["ate"]["translation"]["rmse"]
           for name in ("trajectory.tum", "trajectory_odometry.tum")}
    assert ate["trajectory.tum"] <= 1.05 * ate["trajectory_odometry.tum"]
    # eval scores both: the loop-closed estimate and, beside it, the odometry
    assert main(["eval", str(run), "--gt", str(two_laps), "--out", str(tmp_path / "ev")]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert m["ate"]["translation"]["rmse"] == pytest.approx(ate["trajectory.tum"], rel=1e-6)
    assert m["odometry"]["ate"]["translation"]["rmse"] == pytest.approx(ate["trajectory_odometry.tum"], rel=1e-6)
    # iSAM2 takes each loop's relative pose when it reaches the query, and relinearises what
    # it moves
    assert main(["run", str(two_laps), "--mode", "isam2", "--set", "loops.enabled=true", "--set",
                 "loops.exclude_recent_s=5", "--out", str(tmp_path / "isam2")]) == 0
    summary = json.loads((tmp_path / "isam2" / "summary.json").read_text())
    s = summary["loops"]
    assert s["accepted"] >= 1 and s["applied"] == "relative-pose factors, solved again"
    assert 1 <= summary["backend_stats"]["loop_factors"] <= s["accepted"]
    ate = {name: evaluate(read_tum(tmp_path / "isam2" / name), gt, "posyaw").metrics["ate"]["translation"]["rmse"]
           for name in ("trajectory.tum", "trajectory_odometry.tum")}
    assert ate["trajectory.tum"] <= 1.05 * ate["trajectory_odometry.tum"]


def test_a_pose_graph_takes_a_drifted_circle_back_to_its_loop():
    """A circle whose estimate drifted (a yaw rate error and a scale error, 3 cm over its 6.3 m:
    about 3 sigmas of the odometry edges' random walk per metre); one loop edge with the true
    relative pose of its last row to its first (sigma 1 mm, 0.01 deg): the last row comes back
    within a tenth of its drift (the Huber loss leaves a loop that starts over ten of its scaled sigmas
    off some residual against the odometry edges), and the rows between move smoothly (the
    random-walk edges share the correction)."""
    from vigraph.backends.smoother.pose_graph import corrected
    n = 201
    t_ns = np.arange(n) * 50_000_000
    a = np.linspace(0, 2 * np.pi, n)
    R_true = np.array([so3_exp([0, 0, x]) for x in a])
    p_true = np.c_[np.cos(a), np.sin(a), np.zeros(n)]
    a_est = a * 1.005
    R_est = np.array([so3_exp([0, 0, x]) for x in a_est])
    p_est = 1.0075 * np.c_[np.cos(a_est), np.sin(a_est), np.zeros(n)]
    p_est -= p_est[0] - p_true[0]
    est = Trajectory(t_ns, p_est, R_est, np.zeros((n, 3)))
    T_rel = se3_inverse(se3(R_true[0], p_true[0])) @ se3(R_true[-1], p_true[-1])
    cov = np.diag(np.r_[np.full(3, np.radians(0.01) ** 2), np.full(3, 1e-6)])
    fixed, st = corrected(est, [(n - 1, 0, T_rel, cov)])
    before = np.linalg.norm(est.p_W[-1] - p_true[-1])
    after = np.linalg.norm(fixed.p_W[-1] - p_true[-1])
    assert before > 0.03 and after < 0.1 * before
    assert st["error_after"] < st["error_before"]
    step = np.linalg.norm(np.diff(fixed.p_W, axis=0), axis=1)
    assert step.max() < 2 * step.mean()  # no jump at the loop
    assert fixed.cov is None


def test_the_filter_gets_its_loops_through_a_pose_graph_and_one_lap_finds_none(two_laps, tmp_path):
    """The MSCKF's loops are found on its estimate, which it keeps with loops.pose_graph off
    and through the pose graph (the default) moves; the first lap alone (no place seen twice)
    accepts no loop and leaves the estimate as it was."""
    import json
    from vigraph.cli import main
    from vigraph.eval import evaluate
    from vigraph.io.dataset import read_dataset
    from vigraph.io.tum import read_tum
    gt = read_dataset(two_laps).ground_truth
    loops = ["--set", "loops.enabled=true", "--set", "loops.exclude_recent_s=5"]
    assert main(["run", str(two_laps), "--backend", "msckf", *loops, "--set", "loops.pose_graph=false",
                 "--out", str(tmp_path / "m")]) == 0
    m = tmp_path / "m"
    s = json.loads((m / "summary.json").read_text())["loops"]
    assert s["accepted"] >= 1 and s["applied"].startswith("not applied")
    assert (m / "trajectory.tum").read_bytes() == (m / "trajectory_odometry.tum").read_bytes()
    try:
        import rerun  # noqa: F401  (the optional extra 'viz': the loops drawn in the recording)
        viz = ["--viz", str(tmp_path / "pg.rrd")]
    except ImportError:
        viz = []
    assert main(["run", str(two_laps), "--backend", "msckf", *loops, "--out", str(tmp_path / "pg"), *viz]) == 0
    s = json.loads((tmp_path / "pg" / "summary.json").read_text())["loops"]
    assert s["applied"] == "pose graph after the back-end" and s["pose_graph"]["error_after"] < s["pose_graph"]["error_before"]
    if viz:
        from test_viz import read_rrd
        rec = read_rrd(tmp_path / "pg.rrd")
        assert len(rec["/world/loops"]["LineStrips3D:strips"][0]) == s["accepted"]
        assert rec["/world/odometry/path"]["LineStrips3D:strips"]
    ate = {name: evaluate(read_tum(tmp_path / "pg" / name), gt, "posyaw").metrics["ate"]["translation"]["rmse"]
           for name in ("trajectory.tum", "trajectory_odometry.tum")}
    assert ate["trajectory.tum"] <= 2 * ate["trajectory_odometry.tum"]  # moved, not lost
    assert main(["run", str(two_laps), "--backend", "msckf", "--duration", "9", *loops,
                 "--out", str(tmp_path / "one")]) == 0
    s = json.loads((tmp_path / "one" / "summary.json").read_text())["loops"]
    assert s["accepted"] == 0 and s["applied"] == "no loop accepted"
    one = tmp_path / "one"
    assert (one / "trajectory.tum").read_bytes() == (one / "trajectory_odometry.tum").read_bytes()


def test_wrong_candidates_are_injected_among_the_true_ones_for_robustness_runs():
    from vigraph.config import LoopsConfig
    from vigraph.loops import injected
    t_s = np.arange(100) * 0.5
    cands = [(q, q - 30, 1.0) for q in range(40, 100)]
    assert injected(cands, t_s, LoopsConfig()) == []
    wrong = injected(cands, t_s, LoopsConfig(inject_wrong=0.1, exclude_recent_s=10.0))
    assert len(wrong) == 6
    assert all(t_s[m] <= t_s[q] - 10.0 for q, m, _ in wrong)


def test_track_frames_find_their_images_on_a_moved_clock():
    from vigraph.pipeline import image_rows
    t = np.arange(5) * 50_000_000
    assert image_rows(t, t - 44_600_000).tolist() == [0, 1, 2, 3, 4]  # the clock the run found
    assert image_rows(t, t[[1, 3]]).tolist() == [1, 3]  # tracks.csv of some frames
    assert image_rows(t, np.array([75_000_000])).tolist() == [-1]
    assert image_rows(np.zeros(0, np.int64), t[:2]).tolist() == [-1, -1]


def test_each_back_end_applies_its_loops_its_own_way():
    """The batch merges landmarks up to loops.batch_whole_max_s (its whole-graph solve's memory
    grows with the run) and takes the pose graph beyond; iSAM2 takes relative-pose factors; the
    filters and fixed-lag the pose graph, or keep their estimate without it, saying why."""
    from vigraph.config import RunConfig, with_values
    from vigraph.pipeline import _loops_how
    def cfg(backend="smoother", **kv):
        return with_values(RunConfig(), {"backend": backend, **kv})
    assert _loops_how(cfg(**{"smoother.mode": "batch"}), 600.0) == "merged"
    longer = _loops_how(cfg(**{"smoother.mode": "batch"}), 601.0)
    assert longer.startswith("pose graph (601 s") and "loops.batch_whole_max_s = 600 s" in longer
    assert _loops_how(cfg(**{"smoother.mode": "batch", "loops.batch_whole_max_s": 900}), 601.0) == "merged"
    assert _loops_how(cfg(**{"smoother.mode": "isam2"}), 1e4) == "factors"
    assert _loops_how(cfg(**{"smoother.mode": "fixed-lag"}), 10.0) == "pose graph"
    assert _loops_how(cfg(backend="msckf"), 10.0) == "pose graph"
    assert _loops_how(cfg(backend="msckf", **{"loops.pose_graph": False}), 10.0).startswith(
        "not applied: the msckf back-end")


def test_the_drift_gate_refuses_a_loop_that_implies_more_than_odometry_drifts():
    """A symmetric room's other wall looks the same: a loop onto it implies a turn of 90 deg and
    metres (the aliased render's wrong loops: 90 deg, 4.2 m after 90 m of path, within 5% of it);
    the gate allows 5% of the path in position and 0.1 deg per metre in rotation, plus floors."""
    from vigraph.config import LoopsConfig
    cfg = LoopsConfig()
    odo = se3(so3_exp([0.0, 0.0, 0.3]), np.array([1.0, 2.0, 0.5]))
    turned = odo @ se3(so3_exp([0.0, 0.0, np.pi / 2]), np.array([3.0, 3.0, 0.0]))
    dp, dr, why = drift_gate(turned, odo, 90.0, cfg)
    assert dp == pytest.approx(np.hypot(3, 3)) and dr == pytest.approx(90.0) and why.startswith("drift: implies a turn of 90.0 deg")
    small = odo @ se3(so3_exp([0.0, 0.0, np.radians(0.5)]), np.array([0.05, 0.0, 0.0]))
    assert drift_gate(small, odo, 10.0, cfg)[2] == ""
    assert drift_gate(small, odo, 0.0, cfg)[2] == ""  # within the floors: 0.1 m, 1 deg
    far = odo @ se3(np.eye(3), np.array([0.0, 0.7, 0.0]))
    assert drift_gate(far, odo, 10.0, cfg)[2] == "drift: implies 0.70 m, more than 0.60 m"


def test_pairwise_consistency_refuses_the_loop_its_neighbours_disagree_with():
    """Five loops of neighbouring queries onto the true places, exact, and one onto a symmetric
    wall (a turn of 90 deg, metres off) among them: the cycles through the odometry close for
    the true ones and not with the wrong one, which alone is refused; a wrong loop with no
    neighbour is left (nothing to disagree with)."""
    from vigraph.config import LoopsConfig
    from vigraph.loops.consistency import inconsistent
    n = 400
    t_ns = np.arange(n, dtype=np.int64) * 50_000_000
    a = np.linspace(0, 4 * np.pi, n)  # two laps of a circle, 20 s
    R = np.array([so3_exp([0, 0, x + np.pi / 2]) for x in a])
    p = np.c_[3 * np.cos(a), 3 * np.sin(a), np.zeros(n)]
    poses = Poses(t_ns, Trajectory(t_ns, p, R, np.zeros((n, 3))), np.eye(4))
    T = lambda f: se3(R[f], p[f])
    wrong = se3(so3_exp([0, 0, np.pi / 2]), np.array([3.0, 1.0, 0.0]))
    loops = [Loop(query=q, match=q - 200, score=1.0, accepted=True, T_match_query=se3_inverse(T(q - 200)) @ T(q))
             for q in (300, 305, 310, 315, 320)]
    loops.insert(2, Loop(query=308, match=108, score=1.0, accepted=True,
                         T_match_query=se3_inverse(T(108)) @ T(308) @ wrong))
    loops.append(Loop(query=390, match=190, score=1.0, accepted=True, T_match_query=se3_inverse(T(190)) @ T(390) @ wrong))
    out = inconsistent(loops, poses, t_ns, LoopsConfig())
    assert list(out) == [2] and out[2].startswith("inconsistent: with 5 of 5")


@pytest.mark.parametrize("image", ["blank", "none"])
def test_blank_or_missing_images_find_nothing_and_the_search_runs_on(image):
    """Two laps of tracked features over blank images (every descriptor the same) or no images
    at all: no loop is accepted, nothing raises, the tracks come back as they were."""
    from vigraph.config import LoopsConfig
    from vigraph.loops import find_loops
    rng = np.random.default_rng(5)
    n, k = 400, 60
    t_ns = np.arange(n, dtype=np.int64) * 50_000_000
    fi = np.repeat(np.arange(n), k)
    tid = (np.arange(n)[:, None] // 10 * k + np.arange(k)[None, :]).ravel()
    uv = np.tile(rng.uniform(60, 400, (k, 2)), (n, 1))
    tracks = FeatureTracks(t_ns, fi, tid, uv)
    a = np.linspace(0, 4 * np.pi, n)
    traj = Trajectory(t_ns, np.c_[3 * np.cos(a), 3 * np.sin(a), np.zeros(n)],
                      np.array([so3_exp([0, 0, x]) for x in a]), np.zeros((n, 3)))
    blank = np.full((480, 752), 128, np.uint8)
    out = find_loops(lambda f: blank if image == "blank" else None, tracks, _camera(), traj, LoopsConfig())
    assert not out.accepted and out.tracks is tracks
    if image == "none":
        assert out.why_none == "no images"
    else:
        assert out.places > 0


def test_a_loops_value_out_of_range_is_refused_at_load(circle_dataset_dir, tmp_path, capsys):
    from vigraph.cli import main
    ds, _ = circle_dataset_dir
    assert main(["run", str(ds), "--set", "loops.min_score=1.5", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "loops.min_score" in err[0] and not (tmp_path / "r").exists()


def test_frames_find_the_rows_an_online_clock_offset_moved():
    """A back-end estimating the clock offset writes each row at its frame's capture time
    (frame time + td, td drifting to -23 ms as on the real hand-held slice): every frame finds
    its own row; rows at the frames' times map one to one; a frame with no row within half the
    frame spacing (before the estimate starts, or in a gap) has none."""
    from vigraph.loops.verify import frame_rows
    t_f = np.arange(50, dtype=np.int64) * 60_000_000
    td = np.linspace(-1.5e6, -23e6, 50).astype(np.int64)
    assert np.array_equal(frame_rows(t_f, t_f + td), np.arange(50))
    assert np.array_equal(frame_rows(t_f, t_f), np.arange(50))
    rows_t = np.r_[t_f[5:20], t_f[30:]]  # the estimate from frame 5, a gap at 20-29
    got = frame_rows(t_f, rows_t)
    assert np.array_equal(got[:5], np.full(5, -1)) and np.array_equal(got[20:30], np.full(10, -1))
    assert np.array_equal(got[5:20], np.arange(15)) and np.array_equal(got[30:], np.arange(15, 35))
