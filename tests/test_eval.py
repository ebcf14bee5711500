"""Evaluation: alignment round trips, evo cross-checks on real estimates, position+yaw against
an independent computation, rpg's RPE segment selection, NEES, association errors, CLI."""


import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from tests.conftest import shared_path
from vigraph.cli import main
from vigraph.eval import EvalError, align, associate
from vigraph.eval import metrics as M
from vigraph.geometry import so3_exp
from vigraph.types import Trajectory

# evo and vigraph compute the same quantities in double precision (the 1e-6).
EVO_TOL = 1e-6

REFERENCE = [
    ("rpg_laptop_vio_mono_MH_01/stamped_traj_estimate.txt", "MH_01_easy.txt"),
    ("rpg_laptop_vio_stereo_MH_03/stamped_traj_estimate.txt", "MH_03_medium.txt"),
    ("rpg_laptop_vio_mono_MH_05/stamped_traj_estimate.txt", "MH_05_difficult.txt"),
    ("rpg_laptop_vio_stereo_V2_01/stamped_traj_estimate.txt", "V2_01_easy.txt"),
    ("rpg_laptop_vio_mono_V2_02/stamped_traj_estimate.txt", "V2_02_medium.txt"),
    ("rpg_laptop_vio_stereo_V2_03/stamped_traj_estimate.txt", "V2_03_difficult.txt"),
    ("openvins_V1_01_easy.txt", "V1_01_easy.txt"),
]


def random_traj(rng, n=200):
    t = 1_000_000_000 + np.arange(n, dtype=np.int64) * 50_000_000
    p = np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0)
    R = so3_exp(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0))
    return Trajectory(t, p, R)


def transformed(traj, R, t, s):
    return Trajectory(traj.t_ns, s * traj.p_W @ R.T + t, R @ traj.R_W_B)


@pytest.mark.parametrize("method", ["se3", "sim3", "posyaw"])
def test_alignment_round_trip(rng, method):
    gt = random_traj(rng)
    R = so3_exp(rng.normal(size=3)) if method != "posyaw" else so3_exp([0, 0, rng.uniform(-3, 3)])
    t = rng.normal(size=3) * 5
    s = rng.uniform(0.5, 2.0) if method == "sim3" else 1.0
    # est = inverse transform of gt: aligning it must give back (R, t, s) and zero error
    Rinv, sinv = R.T, 1 / s
    est = transformed(gt, Rinv, -sinv * Rinv @ t, sinv)
    al = align(est, gt, method)
    np.testing.assert_allclose(al.R, R, atol=1e-10)
    np.testing.assert_allclose(al.s, s, rtol=1e-10)
    np.testing.assert_allclose(al.apply(est).p_W, gt.p_W, atol=1e-9)
    assert M.ate(al.apply(est), gt)["translation"]["rmse"] < 1e-9


def test_first_frame_alignment(rng):
    gt = random_traj(rng)
    R, t = so3_exp(rng.normal(size=3)), rng.normal(size=3)
    est = transformed(gt, R, t, 1.0)
    al = align(est, gt, "se3", n_first=1)
    np.testing.assert_allclose(al.apply(est).p_W, gt.p_W, atol=1e-9)
    with pytest.raises(EvalError, match="Sim3"):
        align(est, gt, "sim3", n_first=1)


def test_posyaw_against_independent_computation(rng):
    gt = random_traj(rng)
    est = transformed(gt, so3_exp([0.02, -0.03, 1.1]), np.array([1.0, -2.0, 0.5]), 1.0)
    est = Trajectory(est.t_ns, est.p_W + rng.normal(0, 0.05, est.p_W.shape), est.R_W_B)
    al = align(est, gt, "posyaw")

    def cost(yaw):  # brute force: best translation for a yaw is the centroid difference
        Rz = so3_exp([0, 0, yaw])
        q = est.p_W @ Rz.T
        return np.sum((q - q.mean(0) - (gt.p_W - gt.p_W.mean(0))) ** 2)
    best = minimize_scalar(cost, bounds=(-np.pi, np.pi), method="bounded", options={"xatol": 1e-12})
    Rz = so3_exp([0, 0, best.x])
    np.testing.assert_allclose(al.R, Rz, atol=1e-7)
    np.testing.assert_allclose(al.t, gt.p_W.mean(0) - Rz @ est.p_W.mean(0), atol=1e-6)
    assert np.allclose(al.R[2], [0, 0, 1])  # rotation about gravity only


def _evo_pair(est_file, gt_file):
    from evo.core import sync
    from evo.tools import file_interface
    ref = file_interface.read_tum_trajectory_file(str(gt_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    return ref, est


def _to_traj(evo_traj):
    from vigraph.geometry import quat_wxyz_to_rot
    t = np.round(evo_traj.timestamps * 1e9).astype(np.int64)
    t = t + np.arange(len(t))  # keep strictly increasing after rounding
    return Trajectory(t, evo_traj.positions_xyz, quat_wxyz_to_rot(evo_traj.orientations_quat_wxyz))


@pytest.mark.parametrize("est_rel, gt_name", REFERENCE)
@pytest.mark.parametrize("method", ["se3", "sim3"])
def test_ate_and_rpe_equal_evo_on_real_estimates(est_rel, gt_name, method):
    pytest.importorskip("evo")
    import copy

    from evo.core import metrics
    est_file = shared_path("reference_estimates", "euroc", *est_rel.split("/"))
    gt_file = shared_path("euroc", "groundtruth", gt_name)
    ref, est = _evo_pair(est_file, gt_file)
    e_al = copy.deepcopy(est)
    e_al.align(ref, correct_scale=(method == "sim3"))
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e_al))
    evo_ate = ape.get_all_statistics()
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames,
                      all_pairs=False)
    rpe.process_data((ref, e_al))
    evo_rpe = rpe.get_all_statistics()
    # vigraph on the same associated poses
    g, e = _to_traj(ref), _to_traj(est)
    al = align(e, g, method)
    ea = al.apply(e)
    ours = M.ate(ea, g)["translation"]
    for k in ("rmse", "mean", "median", "max", "std"):
        assert ours[k] == pytest.approx(evo_ate[k], abs=EVO_TOL)
    ours_rpe = M.rpe_frames(ea, g, 1)["translation"]
    for k in ("rmse", "mean", "median", "max"):
        assert ours_rpe[k] == pytest.approx(evo_rpe[k], abs=EVO_TOL)


def _rpg_pairs_literal(distances, dist, max_dist_diff):
    """rpg_trajectory_evaluation's compute_comparison_indices_length, as written there."""
    max_idx = len(distances)
    comparisons = []
    for idx, d in enumerate(distances):
        best_idx, error = -1, max_dist_diff
        for i in range(idx, max_idx):
            if np.abs(distances[i] - (d + dist)) < error:
                best_idx, error = i, np.abs(distances[i] - (d + dist))
        if best_idx != -1:
            comparisons.append((idx, best_idx))
    return comparisons


def test_rpe_segments_follow_rpg_definition(rng):
    steps = np.array([0, 1.0, 1.5, 0.5, 1.2, 1.8, 0.3, 0.4, 2.0, 1.0, 0.7])
    p = np.column_stack([np.cumsum(steps), np.zeros(len(steps)), np.zeros(len(steps))])
    d = M.path_distances(p)
    for L in (1.0, 2.0, 3.3, 5.0):
        ours = [tuple(x) for x in M.rpe_pairs_length(p, L)]
        assert ours == _rpg_pairs_literal(d, L, 0.2 * L)
    # and on a random 3-D path
    p = np.cumsum(rng.uniform(0, 0.3, (300, 3)), axis=0)
    d = M.path_distances(p)
    for L in (2.0, 7.5):
        assert [tuple(x) for x in M.rpe_pairs_length(p, L)] == _rpg_pairs_literal(d, L, 0.2 * L)


def test_rpe_known_drift(rng):
    """A 1% scale error on a straight line: relative translation error 1% of every length."""
    n = 201
    t = np.arange(n, dtype=np.int64) * 100_000_000
    p = np.column_stack([np.linspace(0, 20, n), np.zeros(n), np.zeros(n)])
    R = np.broadcast_to(np.eye(3), (n, 3, 3))
    gt = Trajectory(t, p, R)
    est = Trajectory(t, p * 1.01, R)
    for r in M.rpe_lengths(est, gt, [2.0, 5.0]):
        L = r["length_m"]
        pairs = M.rpe_pairs_length(gt.p_W, L)
        actual = np.linalg.norm(gt.p_W[pairs[:, 1]] - gt.p_W[pairs[:, 0]], axis=1)
        # 1% of each segment's true length, expressed in % of the nominal length (as rpg does)
        assert r["translation_pct"]["mean"] == pytest.approx(np.mean(actual) / L, abs=1e-9)


def test_nees_of_consistent_estimate(rng):
    gt = random_traj(rng, 4000)
    sig = np.array([0.01, 0.02, 0.03, 0.1, 0.2, 0.05])
    cov = np.broadcast_to(np.diag(sig ** 2), (len(gt), 6, 6)).copy()
    dth = rng.normal(size=(len(gt), 3)) * sig[:3]
    dp = rng.normal(size=(len(gt), 3)) * sig[3:]
    # estimate errors drawn from the covariance: R_gt = R_est Exp(dth)
    est = Trajectory(gt.t_ns, gt.p_W + dp, gt.R_W_B @ so3_exp(-dth), cov=cov)
    n = M.nees(est, gt)
    assert np.mean(n["position"]) == pytest.approx(3, abs=0.15)
    assert np.mean(n["orientation"]) == pytest.approx(3, abs=0.15)
    lo, hi = M.nees_bounds(3, 20)
    assert lo < 3 < hi


def test_association_errors_are_clear(rng):
    gt = random_traj(rng)
    secs = Trajectory(gt.t_ns // 1_000_000_000 + np.arange(len(gt)), gt.p_W, gt.R_W_B)
    with pytest.raises(EvalError, match="seconds"):
        associate(secs, gt)
    later = Trajectory(gt.t_ns + 10**12, gt.p_W, gt.R_W_B)
    with pytest.raises(EvalError, match="fall inside the ground truth"):
        associate(later, gt)


def test_association_interpolates_ground_truth(rng):
    gt = random_traj(rng)
    est = Trajectory(gt.t_ns[:-1] + 25_000_000, 0.5 * (gt.p_W[:-1] + gt.p_W[1:]), gt.R_W_B[:-1])
    e, g = associate(est, gt)
    np.testing.assert_allclose(g.p_W, est.p_W, atol=1e-9)


def test_eval_and_compare_cli(tmp_path):
    gt = shared_path("euroc", "groundtruth", "MH_01_easy.txt")
    mono = shared_path("reference_estimates", "euroc", "rpg_laptop_vio_mono_MH_01", "stamped_traj_estimate.txt")
    stereo = shared_path("reference_estimates", "euroc", "rpg_laptop_vio_stereo_MH_01", "stamped_traj_estimate.txt")
    assert main(["eval", str(mono), "--gt", str(gt), "--align", "posyaw", "--out", str(tmp_path / "e")]) == 0
    import json
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert 0 < m["ate"]["translation"]["rmse"] < 1.0 and len(m["rpe"]) == 5
    assert {p.name for p in (tmp_path / "e").glob("*.png")} >= {"trajectory_top.png", "errors.png", "rpe.png"}
    assert main(["compare", str(mono), str(stereo), "--gt", str(gt), "--out", str(tmp_path / "c"),
                 "--rpe-lengths", "euroc"]) == 0
    html = (tmp_path / "c" / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and "src=\"http" not in html
    md = (tmp_path / "c" / "report.md").read_text()
    assert "rpg_laptop_vio_mono_MH_01/stamped_traj_estimate" in md and "7.0" in md


def test_eval_and_compare_refuse_a_non_empty_out_unless_overwrite(tmp_path, capsys):
    """As `run`: an --out folder that holds something is refused before any work; --overwrite
    replaces it as a whole (a stale file of the earlier contents does not stay)."""
    gt = tmp_path / "gt.tum"
    gt.write_text("".join(f"{t:.1f} {t} 0 0 0 0 0 1\n" for t in range(1, 40)))
    est = tmp_path / "est.tum"
    est.write_text("".join(f"{t:.1f} {t + 0.01} 0 0 0 0 0 1\n" for t in range(1, 40)))
    for cmd, extra in (("eval", []), ("compare", [str(est)])):
        out = tmp_path / f"out_{cmd}"
        out.mkdir()
        (out / "error.txt").write_text("from an earlier attempt")
        assert main([cmd, str(est), *extra, "--gt", str(gt), "--out", str(out)]) == 2
        assert "already exists and is not empty" in capsys.readouterr().err
        assert (out / "error.txt").exists()
        # --overwrite does not replace what the command did not write ...
        assert main([cmd, str(est), *extra, "--gt", str(gt), "--out", str(out), "--overwrite"]) == 2
        assert "was not written by" in capsys.readouterr().err and (out / "error.txt").exists()
        # ... but its own previous output, as a whole
        (out / "error.txt").unlink()
        out.rmdir()
        assert main([cmd, str(est), *extra, "--gt", str(gt), "--out", str(out)]) == 0
        (out / "metrics.json").write_text("stale")
        assert main([cmd, str(est), *extra, "--gt", str(gt), "--out", str(out), "--overwrite"]) == 0
        assert (out / "metrics.json").read_text() != "stale"


def test_eval_bad_inputs_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.tum"
    bad.write_text("1 2 3\n")
    gt = tmp_path / "gt.tum"
    gt.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    assert main(["eval", str(bad), "--gt", str(gt), "--out", str(tmp_path / "o")]) == 2
    assert "expected 8 columns" in capsys.readouterr().err
    far = tmp_path / "far.tum"
    far.write_text("100.0 0 0 0 0 0 0 1\n101.0 1 0 0 0 0 0 1\n")
    assert main(["eval", str(far), "--gt", str(gt), "--out", str(tmp_path / "o")]) == 2
    assert "inside the ground truth" in capsys.readouterr().err


def test_init_metrics_over_init_csv(circle_dataset_dir, tmp_path):
    root, _ = circle_dataset_dir
    csv = tmp_path / "init.csv"
    assert main(["init", str(root), "--out", str(csv), "--frames", "6", "--frame-step", "3",
                 "--stride", "20", "--set", "pixel_noise=0.5"]) == 0
    assert main(["eval", str(csv), "--gt", str(root), "--out", str(tmp_path / "m")]) == 0
    import json
    m = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert m["windows"] >= 3 and "gravity_direction_error_deg" in m


def _evals(rng, names_scales):
    """Evaluations of noisy copies of one ground truth (name -> position noise [m])."""
    from vigraph.eval import evaluate
    gt = random_traj(rng)
    out = []
    for name, s in names_scales:
        est = Trajectory(gt.t_ns, gt.p_W + s * rng.standard_normal(gt.p_W.shape), gt.R_W_B)
        out.append(evaluate(est, gt, "posyaw", name=name))
    return out


def test_report_marks_the_best_of_each_column_and_puts_the_seed_summary_first(rng, tmp_path):
    from vigraph.eval.report import best_rows, write_report
    evs = _evals(rng, [("isam2_seed0", 0.01), ("isam2_seed1", 0.012), ("imu_seed0", 0.5), ("imu_seed1", 0.6)])
    md, html = write_report(evs, tmp_path / "r")
    text = md.read_text()
    assert text.index("## Over Monte Carlo seeds") < text.index("| isam2_seed0 |")
    row = next(ln for ln in text.splitlines() if ln.startswith("| isam2_seed0 |"))
    assert row.split(" | ")[3].startswith("**")  # ATE rmse: the best run
    assert not next(ln for ln in text.splitlines() if ln.startswith("| imu_seed1 |")).split(" | ")[3].startswith("**")
    assert "<td class='best'><b>" in html.read_text()
    # NEES: the closest to a consistent estimator's median (2.37) is best, not the smallest
    assert best_rows([0.1, 2.0, 40.0], ("log", 2.366)) == {1}
    assert best_rows([-3.0, 0.5, 2.0], "abs") == {1} and best_rows([1.0], "min") == set()


def test_plot_colours_are_one_hue_per_back_end(rng):
    from matplotlib.colors import to_rgb

    from vigraph.eval.plots import colours
    evs = _evals(rng, [("isam2_seed0", 0.01), ("msckf_seed0", 0.02), ("isam2_seed1", 0.01), ("msckf_seed1", 0.02)])
    c = [np.array(to_rgb(x)) for x in colours(evs)]
    hue = lambda x: int(np.argmax(x))  # the dominant channel: Blues vs Oranges
    assert hue(c[0]) == hue(c[2]) != hue(c[1]) == hue(c[3])
    assert not np.allclose(c[0], c[2])  # shades per seed


def test_init_velocity_error_at_rest_is_not_a_share_of_the_speed():
    from vigraph.eval.init_metrics import init_metrics
    gt = Trajectory(np.array([0, 10**9]), np.zeros((2, 3)), np.stack([np.eye(3)] * 2), np.zeros((2, 3)))
    row = {"status": "ok", "t0_ns": 0, **{f"g{c}": v for c, v in zip("xyz", (0, 0, -9.81))},
           **{f"v{c}": v for c, v in zip("xyz", (0.01, 0, 0))}, **{f"ba{c}": 0.0 for c in "xyz"},
           **{f"bg{c}": 0.0 for c in "xyz"}}
    m = init_metrics([row], gt)
    assert m["velocity_error_mps"]["median"] == pytest.approx(0.01) and m["velocity_error_pct_of_speed"]["n"] == 0


def test_a_baseline_far_worse_than_the_rest_gets_log_axes(rng, tmp_path, monkeypatch):
    """A dead-reckoning baseline 100x worse than the filters: the error plots' axes are
    logarithmic (the others are not flattened), and the RPE medians are drawn in black."""
    import matplotlib.axes

    from vigraph.eval import plots
    scales, medians = [], []
    real_scale, real_box = matplotlib.axes.Axes.set_yscale, matplotlib.axes.Axes.boxplot
    monkeypatch.setattr(matplotlib.axes.Axes, "set_yscale", lambda self, v, **k: scales.append(v) or real_scale(self, v, **k))
    monkeypatch.setattr(matplotlib.axes.Axes, "boxplot",
                        lambda self, *a, **k: medians.append(k.get("medianprops")) or real_box(self, *a, **k))
    evs = _evals(rng, [("msckf", 0.01), ("imu-only", 2.0)])
    plots.errors_over_time(evs, tmp_path / "e.png")
    plots.rpe_boxplots(evs, tmp_path / "r.png")
    assert scales.count("log") >= 2 and all(m["color"] == "black" for m in medians)
    scales.clear()
    plots.errors_over_time(_evals(rng, [("a", 0.01), ("b", 0.02)]), tmp_path / "e2.png")
    assert "log" not in scales
