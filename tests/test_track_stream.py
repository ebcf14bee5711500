"""Tracking while estimating (vigraph.frontends.track_stream): the streamed tracks are the
tracker's, a run on them is the run that tracks first (to the last bit), and the tracker's
errors, warnings and the whole-track checks reach the run as they do when it tracks first."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml

from vigraph.cli import main
from vigraph.config import RunConfig, with_values
from vigraph.errors import VigraphError
from vigraph.frontends.klt import KltTracker, track_dataset
from vigraph.frontends.track_stream import can_stream, stream_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

pytestmark = pytest.mark.skipif(not can_stream(), reason="tracking beside the estimate needs fork and two cores")


def _config(stream: bool, backend: str = "msckf") -> RunConfig:
    return with_values(RunConfig(), {"backend": backend, "klt.stream": stream})


def test_streamed_tracks_are_the_tracked_ones(rendered_circle):
    ds = read_dataset(rendered_circle, warn=False)
    whole, stats = track_dataset(ds)
    with stream_dataset(ds) as st:
        assert np.array_equal(st.frame_t_ns, whole.frame_t_ns) and st.n_frames == whole.n_frames
        for f in (0, 7, 60, whole.n_frames - 1, 3):  # (in any order: a frame already tracked waits for nothing)
            for a, b in zip(st.at_frame(f), whole.at_frame(f)):
                assert np.array_equal(a, b)
        frames = np.array([40, 3, 20, 21])
        for a, b in zip(st.in_frames(frames), whole.in_frames(frames)):
            assert np.array_equal(a, b)
        moved = st.shifted(0.01)
        assert np.array_equal(moved.frame_t_ns, whole.frame_t_ns + 10_000_000)
        assert np.array_equal(moved.at_frame(5)[1], whole.at_frame(5)[1])
        assert np.array_equal(moved.complete().frame_t_ns, whole.shifted(0.01).frame_t_ns)
        for name in ("frame_idx", "track_id", "uv"):
            assert np.array_equal(getattr(st, name), getattr(whole, name))
        assert np.array_equal(st.track_lengths(), whole.track_lengths())
        assert st.stats.features_per_frame == stats.features_per_frame
        assert st.tracking_s > 0 and st.waited_s >= 0
    assert not st._r.process.is_alive()


def test_a_streamed_run_is_the_run_that_tracks_first(rendered_circle, tmp_path, monkeypatch):
    """The same run, and one that overlaps: neither the initialisation nor the MSCKF reads the
    whole arrays (which wait for the last frame)."""
    from vigraph.frontends.track_stream import StreamedTracks
    whole_reads = []
    for name in ("frame_idx", "track_id", "uv"):
        prop = getattr(StreamedTracks, name)
        monkeypatch.setattr(StreamedTracks, name, property(
            lambda self, prop=prop, name=name: whole_reads.append(name) or prop.fget(self)))
    runs = {s: run(rendered_circle, _config(s), tmp_path / str(s)) for s in (True, False)}
    assert whole_reads == []
    a, b = runs[True], runs[False]
    for name in ("t_ns", "p_W", "R_W_B", "v_W", "b_g", "b_a", "cov"):
        assert np.array_equal(getattr(a.trajectory, name), getattr(b.trajectory, name)), name
    fa, fb = dict(a.summary["features"]), dict(b.summary["features"])
    streamed, rss = fa.pop("streamed"), (fa.pop("rss_mb_by_frame"), fb.pop("rss_mb_by_frame"))
    assert fb.pop("streamed") is None and fa == fb and len(rss[0]) == len(rss[1])
    assert streamed["tracking_s"] > 0 and set(streamed["waited_s"]) == {"init", "backend"}
    for key in ("camera_updates", "init_windows_tried", "frames_processed", "init_failures", "time_offset_s"):
        assert a.summary[key] == b.summary[key], key
    timed = ("filter_s", "update_ms_median", "update_ms_p95")  # (wall clocks)
    assert ({k: v for k, v in a.summary["backend_stats"].items() if k not in timed}
            == {k: v for k, v in b.summary["backend_stats"].items() if k not in timed})
    on_disk = json.loads((tmp_path / "True" / "summary.json").read_text())
    assert on_disk["pipeline_s"] > 0 and on_disk["features"]["streamed"]["tracking_s"] > 0


def test_the_trackers_errors_are_the_runs(rendered_circle, monkeypatch):
    """Raised in the tracking process (which inherits the patch when forked), at the run's
    first read of a frame the tracker did not reach: a VigraphError as it is, a bug with its
    traceback."""
    ds = read_dataset(rendered_circle, warn=False)
    stop_at = int(ds.frame_t_ns[30])
    step = KltTracker.step

    def failing(error):
        def fail(self, t_ns, img):
            if t_ns >= stop_at:
                raise error
            return step(self, t_ns, img)
        return fail

    monkeypatch.setattr(KltTracker, "step", failing(VigraphError("the camera fell off")))
    with pytest.raises(VigraphError, match="^the camera fell off$"):
        run(ds, _config(True))
    monkeypatch.setattr(KltTracker, "step", failing(ZeroDivisionError("a bug")))
    with pytest.raises(RuntimeError, match=r"(?s)the tracking process failed:.*ZeroDivisionError: a bug"):
        run(ds, _config(True))


def test_closing_stops_the_tracker(rendered_circle):
    ds = read_dataset(rendered_circle, warn=False)
    st = stream_dataset(ds)
    assert st.at_frame(2)[0].size > 0
    st.close()
    assert not st._r.process.is_alive()


def test_inverted_extrinsics_are_refused_when_streamed(rendered_circle, tmp_path, capsys):
    """The extrinsics check reads the whole recording: a streamed run makes it once the tracks
    are complete, and its error comes first (whatever the estimate did with them)."""
    ds = tmp_path / "ds"
    shutil.copytree(rendered_circle, ds)
    yml = ds / "mav0" / "cam0" / "sensor.yaml"
    header, body = yml.read_text().split("\n", 1)  # (OpenCV's "%YAML:1.0" line first)
    doc = yaml.safe_load(body)
    T = np.array(doc["T_BS"]["data"], float).reshape(4, 4)
    doc["T_BS"]["data"] = np.linalg.inv(T).ravel().tolist()
    yml.write_text(header + "\n" + yaml.safe_dump(doc))
    assert main(["run", str(ds), "--backend", "msckf", "--out", str(tmp_path / "r")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("vigraph: error:")]
    assert len(err) == 1 and "extrinsics are inverted" in err[0] and str(yml) in err[0]
    assert not (tmp_path / "r").exists()


def test_ctrl_c_while_streaming_stops_the_tracker(rendered_circle, tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) while the tracker runs
    beside the estimate: one line, exit 130, no process left, no run folder."""
    import os
    import signal
    import subprocess
    import sys
    import time
    p = subprocess.Popen([sys.executable, "-m", "vigraph.cli", "run", str(rendered_circle), "--backend", "msckf",
                          "--out", str(tmp_path / "r")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # (as from a terminal)

    def group() -> list[str]:
        out = subprocess.run(["ps", "-o", "stat=", "-g", str(p.pid)], capture_output=True, text=True).stdout
        return [s for s in out.split() if not s.startswith("Z")]  # (zombies awaiting their reaper are not alive)

    deadline = time.time() + 120
    while len(group()) < 2 and p.poll() is None and time.time() < deadline:  # the tracker is forked
        time.sleep(0.02)
    assert p.poll() is None, p.communicate()
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    for _ in range(100):
        if not group():
            break
        time.sleep(0.05)
    assert (p.returncode, err, group()) == (130, "vigraph: interrupted\n", [])
    assert not (tmp_path / "r").exists()
