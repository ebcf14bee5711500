"""`vigraph run --viz out.rrd` (vigraph.viz.rerun_log): the recording read back with Rerun's own
reader holds what the run estimated - trajectory, keyframe ellipsoids, the filter's window, the
initialisation window, features coloured by the back-end's verdict, images, velocity, biases
and NEES against the ground truth - and bad targets are refused before any work."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="rerun-sdk is the optional extra 'viz'")

from vigraph.cli import main  # noqa: E402
from vigraph.config import RunConfig, with_values  # noqa: E402
from vigraph.pipeline import run  # noqa: E402
from vigraph.viz.rerun_log import ELLIPSOID_SIGMAS, STATUS_COLORS  # noqa: E402


def read_rrd(path) -> dict:
    """entity path -> {column: list of values over the rows (static and timed chunks)}"""
    out = collections.defaultdict(lambda: collections.defaultdict(list))
    for chunk in rr.chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            out[chunk.entity_path][name] += batch.column(name).to_pylist()
    return out


def _rgb(packed: int) -> tuple:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def test_msckf_run_recording_holds_the_estimate(circle_dataset_dir, tmp_path):
    ds_dir, sim = circle_dataset_dir
    res = run(ds_dir, with_values(RunConfig(), {"backend": "msckf"}), viz=str(tmp_path / "run.rrd"))
    rec = read_rrd(tmp_path / "run.rrd")
    traj = res.trajectory
    body = rec["/world/estimate/body"]
    np.testing.assert_allclose(np.array(body["Transform3D:translation"]).reshape(-1, 3), traj.p_W, atol=1e-5)
    assert len(body["time"]) == len(traj)
    # 95% ellipsoids: the largest half-axis is 2.80 sigma of the position covariance's largest eigenvalue
    half = np.array(rec["/world/estimate/uncertainty"]["Ellipsoids3D:half_sizes"]).reshape(-1, 3)
    lam = np.linalg.eigvalsh(traj.cov[:, 3:6, 3:6])[:, -1]
    np.testing.assert_allclose(half.max(axis=1), ELLIPSOID_SIGMAS * np.sqrt(lam), rtol=1e-5)
    assert len(np.array(rec["/world/keyframes"]["Ellipsoids3D:centers"]).reshape(-1, 3)) == len(res.keyframes)
    # the filter's window: the clones it keeps after a frame, at most n_max
    window = [len(p) for p in rec["/world/estimate/window"]["Points3D:positions"]]
    n_max = RunConfig().msckf.n_max
    assert len(window) == len(traj) and max(window) == n_max and min(window) >= 1
    assert len(rec["/world/init_window"]["Points3D:positions"][0]) == len(res.init.frame_t_ns)
    # features: green used, red rejected (the summary's counts are of rejected features)
    colors = collections.Counter(_rgb(c) for frame in rec["/world/estimate/body/camera/image/features"]["Points2D:colors"]
                                 for c in frame)
    assert colors[STATUS_COLORS["used"]] > 1000 and colors[STATUS_COLORS["used"]] > 10 * colors[STATUS_COLORS["rejected"]]
    assert set(colors) <= set(STATUS_COLORS.values())
    # the time series; NEES is the report's (first-pose gauge)
    for name in ("velocity/x", "velocity/z", "gyro_bias/y", "accel_bias/z", "speed/estimate", "speed/ground_truth",
                 "nees/position", "nees/orientation", "nees/bound_low", "nees/bound_high"):
        assert rec[f"/plots/{name}"]["Scalars:scalars"], name
    np.testing.assert_allclose(np.ravel(rec["/plots/velocity/y"]["Scalars:scalars"]), traj.v_W[:, 1])
    from vigraph.eval import evaluate
    ev = evaluate(traj, sim.ground_truth, "posyaw")
    np.testing.assert_allclose(np.ravel(rec["/plots/nees/position"]["Scalars:scalars"]), ev.nees["position"], rtol=1e-9)
    assert "closed-form initialisation: ok" in rec["/init"]["TextDocument:text"][0][0]
    assert rec["/world/ground_truth/path"]["LineStrips3D:strips"]
    assert not list(tmp_path.glob(".run.rrd.partial-*"))
    assert "/world/estimate/live" not in rec  # a file logs the live states only when asked
    assert rr.chunk.RrdReader(tmp_path / "run.rrd").blueprints()  # the layout travels with the file


def test_smoother_recording_and_images(tmp_path):
    """A rendered sequence: every frame's image is in the recording (JPEG, decoding to the
    frame), and a smoother's keyframes carry its ellipsoids (no window: it keeps every state)."""
    import cv2
    sim = tmp_path / "sim"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "4", "--render", "--out", str(sim)]) == 0
    assert main(["run", str(sim), "--out", str(tmp_path / "r"), "--viz", str(tmp_path / "r.rrd"),
                 "--set", "viz.image_every=2", "--set", "viz.live=true"]) == 0
    rec = read_rrd(tmp_path / "r.rrd")
    blobs = rec["/world/estimate/body/camera/image"]["EncodedImage:blob"]
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert len(blobs) == (s["frames_processed"] + 1) // 2
    from vigraph.io.dataset import read_dataset
    ds = read_dataset(sim, warn=False)
    first = int(np.searchsorted(ds.frame_t_ns, s["first_frame_t_ns"]))
    img = cv2.imdecode(np.array(blobs[0][0], np.uint8), cv2.IMREAD_GRAYSCALE)
    assert np.abs(img.astype(int) - ds.image(first)).mean() < 3.0  # JPEG at 75
    assert "/world/estimate/window" not in rec
    colors = collections.Counter(_rgb(c) for frame in rec["/world/estimate/body/camera/image/features"]["Points2D:colors"]
                                 for c in frame)
    assert colors[STATUS_COLORS["used"]] > 0.5 * sum(colors.values())  # iSAM2's smart factors at the solution
    axes = np.array(rec["/world/keyframes/axes"]["Arrows3D:vectors"]).reshape(-1, 3, 3)
    gram = axes @ np.swapaxes(axes, 1, 2)  # three orthogonal arrows of one length per keyframe
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3) * gram[0, 0, 0], gram.shape), atol=1e-5 * gram[0, 0, 0])
    kf = json.loads((tmp_path / "r" / "summary.json").read_text())["backend_stats"]
    assert len(np.array(rec["/world/keyframes"]["Ellipsoids3D:centers"]).reshape(-1, 3)) == kf["keyframes"]
    # live: each keyframe's estimate as iSAM2 made it, before later keyframes moved it
    live = np.array(rec["/world/estimate/live"]["Transform3D:translation"]).reshape(-1, 3)
    assert len(live) == kf["keyframes"] and rec["/world/estimate/live_path"]["LineStrips3D:strips"]
    # the recording's time is the run's own stage in summary.json and the comparison report
    assert s["wall_time_s"]["viz_s"] > 0
    assert main(["compare", str(tmp_path / "r"), "--gt", str(sim), "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| back-end | loop closure | Rerun recording | total |" in md


def test_viz_targets_refused_before_any_work(circle_dataset_dir, tmp_path, capsys, monkeypatch):
    ds_dir, _ = circle_dataset_dir
    base = ["run", str(ds_dir), "--backend", "imu-only"]
    assert main(base + ["--out", str(tmp_path / "a"), "--viz", str(tmp_path / "x.txt")]) == 2
    assert "'rerun' (spawn the viewer) or a file name ending .rrd" in capsys.readouterr().err
    old = tmp_path / "old.rrd"
    old.write_bytes(b"what the user had")
    assert main(base + ["--out", str(tmp_path / "b"), "--viz", str(old)]) == 2
    assert "already exists (--overwrite replaces a previous output of `vigraph run`)" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()
    # a run that fails leaves the old recording as it was and no partial file
    assert main(["run", str(tmp_path / "missing"), "--out", str(tmp_path / "c"), "--viz", str(old), "--overwrite"]) == 2
    assert old.read_bytes() == b"what the user had" and not list(tmp_path.glob(".old.rrd.partial-*"))
    assert "was not written by `vigraph run`" in capsys.readouterr().err
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(base + ["--out", str(tmp_path / "d"), "--viz", "rerun"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no display to open a viewer on" in err and "--viz out.rrd" in err


def test_viewer_that_cannot_start_or_goes_away(circle_dataset_dir, tmp_path, capsys, monkeypatch):
    """--viz rerun: a viewer that cannot be spawned is one line and exit 2; one that is not
    reached at the end (no X server behind DISPLAY) is a warning, the run's outputs complete."""
    ds_dir, _ = circle_dataset_dir
    monkeypatch.setenv("DISPLAY", ":99")
    base = ["run", str(ds_dir), "--backend", "imu-only", "--viz", "rerun"]

    def no_viewer(self, **kw):
        raise RuntimeError("Failed to find Rerun Viewer executable in PATH.\n\n    You can install ...")
    monkeypatch.setattr(rr.RecordingStream, "spawn", no_viewer)
    assert main(base + ["--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the viewer cannot be started (Failed to find Rerun Viewer executable" in err
    monkeypatch.setattr(rr.RecordingStream, "spawn", lambda self, **kw: None)

    def unreachable(self, *a, **kw):
        raise RuntimeError("gRPC has been unable to connect for 8s")
    monkeypatch.setattr(rr.RecordingStream, "flush", unreachable)
    assert main(base + ["--out", str(tmp_path / "b")]) == 0
    assert "warning: --viz rerun: the viewer was not reached (gRPC has been unable" in capsys.readouterr().err
    assert (tmp_path / "b" / "trajectory.tum").exists()


def test_viz_without_rerun_sdk_says_how_to_install(circle_dataset_dir, tmp_path, capsys, monkeypatch):
    import sys
    ds_dir, _ = circle_dataset_dir
    monkeypatch.setitem(sys.modules, "rerun", None)  # as on an install without the extra
    assert main(["run", str(ds_dir), "--backend", "imu-only", "--out", str(tmp_path / "a"),
                 "--viz", str(tmp_path / "a.rrd")]) == 2
    assert "--viz needs rerun-sdk: the viz extra, pip install -e '.[viz]'" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
