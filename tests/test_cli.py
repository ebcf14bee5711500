"""The console script: subcommands, one-line errors with exit code 2, atomic outputs."""

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import shared_path
from vigraph import __version__
from vigraph.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "vigraph.cli", *args], capture_output=True, text=True)


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"vigraph {__version__}"


def test_simulate_writes_loadable_dataset(tmp_path):
    out = tmp_path / "sim"
    r = run("simulate", "--scenario", "msckf-circle", "--duration", "2", "--seed", "3",
            "--out", str(out), "--set", "camera.pixel_noise=1.0")
    assert r.returncode == 0, r.stderr
    from vigraph.io.dataset import read_dataset
    ds = read_dataset(out)
    assert len(ds.imu) == 401 and ds.tracks is not None
    assert "pixel_noise: 1.0" in (out / "mav0" / "sim.yaml").read_text()


def test_simulate_refuses_to_overwrite(tmp_path):
    out = tmp_path / "sim"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = run("simulate", "--scenario", "msckf-circle", "--duration", "1", "--out", str(out))
    assert r.returncode == 2 and "already exists" in r.stderr
    assert (out / "keep.txt").read_text() == "mine"


def test_run_overwrite_replaces_the_whole_folder(tmp_path):
    """`run --overwrite` leaves nothing of the folder it replaces (a failed batch run's error.txt)."""
    ds = tmp_path / "ds"
    assert run("simulate", "--scenario", "msckf-circle", "--duration", "4", "--out", str(ds)).returncode == 0
    out = tmp_path / "run"
    from vigraph.io.atomic import atomic_directory
    with atomic_directory(out, "run") as tmp:  # as vigraph batch leaves a failed run
        (tmp / "error.txt").write_text("an earlier failure")
    r = run("run", str(ds), "--backend", "imu-only", "--out", str(out), "--overwrite")
    assert r.returncode == 0, r.stderr
    assert (out / "summary.json").exists() and not (out / "error.txt").exists()


@pytest.mark.parametrize("args, message", [
    (["simulate", "--scenario", "nope", "--out", "x"], "unknown scenario 'nope'"),
    (["simulate", "--scenario", "msckf-circle", "--out", "x", "--set", "camera.fov=3"], "unknown key"),
    (["simulate", "--scenario", "replay:/no/such/file.txt", "--out", "x"], "not found"),
    (["simulate", "--scenario", "msckf-circle", "--out", "x", "--duration", "-1"], "duration"),
    (["simulate", "--out", "x"], "required"),
    (["frobnicate"], "invalid choice"),
])
def test_user_errors_are_one_line_exit_2(tmp_path, args, message):
    r = subprocess.run([sys.executable, "-m", "vigraph.cli", *args], capture_output=True, text=True,
                       cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vigraph: error: ") and message in lines[0]
    assert "Traceback" not in r.stderr


def test_an_invalid_yaml_config_is_one_line_naming_file_and_line(tmp_path, capsys):
    """PyYAML's message spans several lines (context, a caret); the user's is one (issue 44)."""
    bad = tmp_path / "bad.yaml"
    bad.write_text("smoother:\n  mode: batch\n   oops: [1, 2\n")
    code = main(["run", str(tmp_path / "no-dataset"), "--config", str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"vigraph: error: {bad}:3: invalid YAML: ")


def test_bad_dataset_file_error_names_file_and_line(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    gt.write_text("1.0 0 0 0 0 0 0 1\n1.40363657975856E+018 0 0 0 0 0 0\n")
    code = main(["simulate", "--scenario", f"replay:{gt}", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and f"{gt}:2:" in err and "expected 8 columns" in err


def test_replay_v2_01_done_criterion(tmp_path):
    """The issue's 'done when': a 30 s replay of V2_01 loads back with its true states."""
    gt_file = shared_path("euroc", "groundtruth", "V2_01_easy.txt")
    out = tmp_path / "v201"
    assert main(["simulate", "--scenario", f"replay:{gt_file}", "--duration", "30",
                 "--out", str(out)]) == 0
    from vigraph.io.dataset import read_dataset
    ds = read_dataset(out)
    gt = ds.ground_truth
    assert (gt.t_ns[-1] - gt.t_ns[0]) == 30_000_000_000
    assert gt.v_W is not None and gt.b_g is not None and gt.b_a is not None
    assert len(ds.frame_t_ns) == 601 and ds.tracks.features_per_frame().mean() > 100


def test_demo_runs(tmp_path):
    r = run("demo", "--duration", "3", "--out", str(tmp_path / "demo"))
    assert r.returncode == 0, r.stderr
    assert "msckf-circle" in r.stdout and "features_per_frame_mean" in r.stdout


def test_init_writes_csv_and_plots(circle_dataset_dir, tmp_path):
    root, _ = circle_dataset_dir
    out = tmp_path / "init.csv"
    code = main(["init", str(root), "--out", str(out), "--frames", "6", "--frame-step", "3",
                 "--stride", "20", "--plot", str(tmp_path / "plots"), "--set", "pixel_noise=0.5"])
    assert code == 0
    lines = out.read_text().splitlines()
    assert lines[0] == ("t0_ns,status,vx,vy,vz,gx,gy,gz,roll,pitch,bax,bay,baz,bgx,bgy,bgz,"
                        "g_norm,n_frames,n_features,window_s,solve_ms")
    rows = [ln.split(",") for ln in lines[1:]]
    assert len(rows) >= 3 and all(len(r) == 21 for r in rows)
    from vigraph.errors import INIT_REASONS
    assert all(r[1] == "ok" or r[1] in INIT_REASONS for r in rows)
    assert all(r[17] == "6" for r in rows)
    assert sorted(p.name for p in (tmp_path / "plots").glob("[!.]*")) == ["pitch.png", "residual.png", "roll.png", "speed.png"]


def test_init_without_tracks_or_images_is_a_clear_error(circle_dataset_dir, tmp_path, capsys):
    import shutil
    root, _ = circle_dataset_dir
    shutil.copytree(root, tmp_path / "ds")
    (tmp_path / "ds" / "mav0" / "cam0" / "tracks.csv").unlink()
    code = main(["init", str(tmp_path / "ds"), "--out", str(tmp_path / "i.csv")])
    err = capsys.readouterr().err
    assert code == 2 and "tracks.csv" in err and not (tmp_path / "i.csv").exists()


def test_init_bad_option_values(circle_dataset_dir, tmp_path):
    root, _ = circle_dataset_dir
    r = run("init", str(root), "--out", str(tmp_path / "i.csv"), "--frames", "1")
    assert r.returncode == 2 and "frames: 1 is not >= 3" in r.stderr
    r = run("init", str(root), "--out", str(tmp_path / "i.csv"), "--set", "pixel_nosie=1")
    assert r.returncode == 2 and "unknown key" in r.stderr


def test_new_user_error_wording(tmp_path, capsys):
    """The messages a new user met (issue 16): a missing estimate is called an estimate; a
    ground truth of another sequence names both files; --first 0 is refused; timestamps in
    seconds are recognised as such; `track` on a pre-tracked dataset says what it holds."""
    from vigraph.io.table import parse_ns
    from vigraph.errors import DatasetError
    gt = tmp_path / "gt.tum"
    gt.write_text("".join(f"{t:.1f} {t} 0 0 0 0 0 1\n" for t in range(1, 20)))
    assert main(["eval", str(tmp_path / "nope.tum"), "--gt", str(gt), "--out", str(tmp_path / "e")]) == 2
    assert "nope.tum: estimate file not found" in capsys.readouterr().err
    other = tmp_path / "other.tum"
    other.write_text("".join(f"{t + 1000:.1f} {t} 0 0 0 0 0 1\n" for t in range(1, 20)))
    assert main(["eval", str(other), "--gt", str(gt), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "other.tum against the ground truth" in err and "gt.tum" in err
    r = run("eval", str(gt), "--gt", str(gt), "--out", str(tmp_path / "e"), "--first", "0")
    assert r.returncode == 2 and "align on at least the first pose" in r.stderr
    with pytest.raises(DatasetError, match="this looks like seconds"):
        parse_ns("1403636579.758555", tmp_path / "imu.csv", 3)
    ds = tmp_path / "ds"
    assert run("simulate", "--scenario", "msckf-circle", "--duration", "2", "--out", str(ds)).returncode == 0
    r = run("track", str(ds), "--out", str(tmp_path / "t.csv"))
    assert r.returncode == 2 and "pre-tracked features" in r.stderr and "neither images" not in r.stderr


def test_small_camera_coverage_is_said():
    import numpy as np
    from pathlib import Path
    from vigraph.io.dataset import coverage_notes
    imu = np.arange(0, 145 * 10**9, 5 * 10**6)
    assert coverage_notes(Path("m"), np.arange(0, 5 * 10**9, 5 * 10**7), imu)[0].count("only that part") == 1
    assert coverage_notes(Path("m"), np.arange(0, 140 * 10**9, 5 * 10**7), imu) == []


def test_init_plots_without_a_passing_window_have_no_empty_legend(tmp_path, monkeypatch):
    """With no window ok, the plots say so instead of a legend entry without points."""
    import numpy as np
    import matplotlib.axes
    from vigraph.errors import INIT_REASONS
    from vigraph.init.plots import plot_windows
    from vigraph.types import InitResult
    labels = []
    real = matplotlib.axes.Axes.legend
    monkeypatch.setattr(matplotlib.axes.Axes, "legend",
                        lambda self, *a, **k: labels.append(self.get_legend_handles_labels()[1]) or real(self, *a, **k))
    failed = [InitResult(next(iter(INIT_REASONS)), np.array([i * 10**9, i * 10**9 + 5 * 10**8])) for i in range(3)]
    texts = []
    monkeypatch.setattr(matplotlib.axes.Axes, "text", lambda self, x, y, s, **k: texts.append(s))
    assert len(plot_windows(failed, None, tmp_path)) == 4
    assert labels == [] and texts == ["no window passed (3 tried)"] * 3 + ["no window reached a solution (3 tried)"]


def test_nonsense_is_refused_before_any_work_and_a_run_without_the_camera_says_so(circle_dataset_dir, tmp_path, capsys):
    """Range checks at load (exit 2, nothing written); a run whose every feature was rejected
    succeeds but says it is dead reckoning, in its line and in summary.json."""
    from vigraph.cli import main
    ds, _ = circle_dataset_dir
    for extra in (["--duration", "-3"], ["--t0", "-5"], ["--set", "klt.max_features=-5"], ["--set", "gravity=0"],
                  ["--set", "msckf.pixel_noise=-1"]):
        assert main(["run", str(ds), "--backend", "msckf", "--out", str(tmp_path / "x"), *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("vigraph: error: ") and err.count("\n") == 1
    assert not (tmp_path / "x").exists()
    out = tmp_path / "blind"
    assert main(["run", str(ds), "--backend", "msckf", "--out", str(out), "--set", "msckf.pixel_noise=1e-5"]) == 0
    assert "NO camera measurement was used" in capsys.readouterr().out
    assert json.loads((out / "summary.json").read_text())["camera_updates"] == 0
    assert main(["run", str(ds), "--backend", "msckf", "--out", str(tmp_path / "seeing")]) == 0
    line = capsys.readouterr().out
    assert "NO camera" not in line and "initialised 0.0 s into the data" in line
    assert json.loads((tmp_path / "seeing" / "summary.json").read_text())["camera_updates"] > 100


def test_each_command_offers_its_own_options(capsys):
    """track does not offer the run's ground-truth topic, to-bag's topics are the ones it
    writes, eval says its alignment's default; no 'a InitConfig'."""
    from vigraph.cli import main
    helps = {}
    for cmd in ("track", "to-bag", "eval", "init", "run"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        helps[cmd] = capsys.readouterr().out
    assert "--gt-topic" not in helps["track"] and "--image-topic" in helps["track"]
    assert "the topic to write the images on" in helps["to-bag"] and "--imu-calib" not in helps["to-bag"]
    assert "yaw, the gauge of a visual-inertial estimate; default)" in " ".join(helps["eval"].split())
    assert "a InitConfig" not in helps["init"] and "one InitConfig key" in helps["init"]
    assert "residual" in helps["init"]



def test_a_run_says_which_seconds_it_did_not_estimate(circle_dataset_dir, tmp_path, capsys):
    """A start after the data's first frame (no window passed there) is said in seconds."""
    from vigraph.cli import main
    ds, _ = circle_dataset_dir
    assert main(["run", str(ds), "--backend", "imu-only", "--out", str(tmp_path / "r"), "--set", "init.standstill=false",
                 "--set", "init.min_accel_excitation=1e3"]) == 2  # nothing initialises
    assert "no window passed in the" in capsys.readouterr().err
    import shutil
    shutil.copytree(ds, tmp_path / "late")
    # the first 2 s of tracks gone: the first window that can pass starts at 2 s
    p = tmp_path / "late" / "mav0" / "cam0" / "tracks.csv"
    lines = p.read_text().splitlines()
    t0 = int(lines[1].split(",")[0])
    p.write_text("\n".join([lines[0]] + [ln for ln in lines[1:] if int(ln.split(",")[0]) >= t0 + 2 * 10**9]) + "\n")
    assert main(["run", str(tmp_path / "late"), "--backend", "msckf", "--out", str(tmp_path / "r2"),
                 "--set", "init.standstill=false"]) == 0
    line = capsys.readouterr().out
    import re
    at = float(re.search(r"initialised ([0-9.]+) s into the data", line).group(1))
    assert at >= 0.5 and f"the first {at:.1f} s are not estimated" in line


def test_eval_gives_no_share_of_a_path_too_short(tmp_path, capsys):
    from vigraph.cli import main
    gt = tmp_path / "gt.tum"
    gt.write_text("".join(f"{t:.1f} {0.001 * t} 0 0 0 0 0 1\n" for t in range(1, 40)))
    est = tmp_path / "est.tum"
    est.write_text("".join(f"{t:.1f} {0.001 * t + 0.01} 0 0 0 0 0 1\n" for t in range(1, 40)))
    assert main(["eval", str(est), "--gt", str(gt), "--out", str(tmp_path / "e")]) == 0
    out = capsys.readouterr().out
    assert "too little for a % of the distance" in out and "% of 0.0 m" not in out


def test_readme_links_every_document_and_shows_every_command():
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    missing = [p.name for p in (root / "docs").glob("*.md") if p.name not in readme]
    assert missing == []
    from vigraph.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert [c for c in sub.choices if f"vigraph {c}" not in readme] == []


def test_out_of_memory_is_one_line_and_leaves_no_folder(tmp_path, monkeypatch, capsys):
    """A memory limit hit mid-run (MemoryError): one line, exit 1, no run folder, no temporary one."""
    ds = tmp_path / "ds"
    assert run("simulate", "--scenario", "msckf-circle", "--duration", "4", "--out", str(ds)).returncode == 0
    import vigraph.pipeline

    def no_memory(*a, **k):
        raise MemoryError()
    monkeypatch.setattr(vigraph.pipeline, "write_run", no_memory)
    from vigraph.cli import main
    out = tmp_path / "run"
    assert main(["run", str(ds), "--backend", "imu-only", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vigraph: error: out of memory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_a_ctrl_c_dropped_inside_a_c_callback_still_stops_the_command(monkeypatch, capsys):
    """A Ctrl-C that lands in a ctypes callback (numba's compile cache) is dropped by the
    interpreter as "Exception ignored": the command must still stop, exit 130, one line."""
    import ctypes
    import time
    from vigraph import cli

    @ctypes.CFUNCTYPE(None)
    def callback():
        raise KeyboardInterrupt

    def command(args):
        callback()  # the interrupt is swallowed here ...
        deadline = time.time() + 5
        while time.time() < deadline:  # ... and must reach the command once the callback is over
            time.sleep(0.01)
        return 0

    import signal
    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    monkeypatch.setattr(cli, "cmd_demo", command)
    parser._subparsers._group_actions[0].choices["demo"].set_defaults(func=command)
    # as from a terminal: a test run started in the background has SIGINT ignored, and then
    # there is no Ctrl-C to raise again (interrupt_main does nothing)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        assert cli.main(["demo"]) == cli.EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGINT, before)
    assert capsys.readouterr().err == "vigraph: interrupted\n"


def test_a_ctrl_c_another_thread_takes_waits_until_the_workers_are_recorded():
    """SIGINT blocked in the main thread is taken by another (BLAS's, open3d's): Python would
    still raise KeyboardInterrupt inside the block - between a worker's start and the pool's
    record of it, an orphan waiting for ever. It is raised when the block is over."""
    import os
    import signal
    import threading
    import time
    from vigraph.process_pool import sigint_blocked
    go = threading.Event()
    other = threading.Thread(target=lambda: (go.wait(), os.kill(os.getpid(), signal.SIGINT)))
    other.start()  # before the block: this thread does not block SIGINT
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # CI may run with it ignored
    reached = []
    try:
        with pytest.raises(KeyboardInterrupt):
            with sigint_blocked():
                go.set()
                other.join()
                time.sleep(0.2)  # Python-level handlers run here, were they not held
                reached.append(True)
    finally:
        signal.signal(signal.SIGINT, before)
    assert reached == [True]


def test_the_success_line_gives_the_whole_runs_time_and_no_negative_zero():
    """The headline is the run's time (summary.json pipeline_s), the back-end's beside it, and a
    start a few ms before the first frame reads 0.0 s, not -0.0 s (issue 44)."""
    from vigraph.cli import run_line
    s = {"frames_processed": 400, "sequence_s": 20.0, "estimated_from_s": -0.02, "init_at_s": -0.04,
         "failures_recovered": 0, "pipeline_s": 4.0, "wall_time_s": {"backend_s": 1.5}, "realtime_factor": 13.3}
    line = run_line(s, "b+d")
    assert "in 4.0 s (5.0x real time; the back-end 1.5 s)" in line
    assert "-0.0" not in line and "from 0.0 s" in line and "initialised 0.0 s" in line


@pytest.mark.parametrize("flags, message", [
    (["--backend", "msckf", "--mode", "batch"], "--mode batch is the smoother back-end's"),
    (["--mode", "isam2", "--workers", "2"], "--workers is the batch's"),
    (["--backend", "msckf", "--dask", "tcp://127.0.0.1:1"], "--dask is the batch's"),
])
def test_a_run_flag_without_effect_is_refused(tmp_path, capsys, flags, message):
    """Options the chosen back-end or mode does not use: exit 2 in one line, nothing written
    (they were silently ignored with exit 0; issue 44)."""
    out = tmp_path / "o"
    assert main(["run", str(tmp_path / "ds"), *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vigraph: error: ") and message in err[0]
    assert not out.exists()


def test_a_klt_key_on_a_tracks_dataset_is_said_to_do_nothing(tmp_path, capsys):
    """--set klt.max_features=200 where cam0/tracks.csv is used: one warning line, the run goes
    on (it was silently ignored; issue 44)."""
    ds = tmp_path / "ds"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "2", "--out", str(ds)]) == 0
    capsys.readouterr()
    assert main(["run", str(ds), "--backend", "imu-only", "--set", "klt.max_features=200",
                 "--out", str(tmp_path / "r")]) == 0
    err = [x for x in capsys.readouterr().err.splitlines() if "klt." in x]
    assert err == ["vigraph: warning: klt.max_features has no effect: the dataset's cam0/tracks.csv is used, "
                   "the images are not tracked"]


def test_the_success_line_counts_the_images_it_skipped():
    """Corrupt or missing images: the line says how many went by without vision (it said
    '399 frames' alone; issue 44)."""
    from vigraph.cli import run_line
    s = {"frames_processed": 399, "sequence_s": 20.0, "estimated_from_s": 0.0, "init_at_s": 0.0,
         "failures_recovered": 0, "pipeline_s": 4.0, "wall_time_s": {"backend_s": 1.5},
         "features": {"source": "KLT tracker", "bad_images": 3, "missing_images": 0}}
    assert "(3 unreadable image(s) skipped: IMU only there)" in run_line(s, "b+d")


def _handles(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler for ``signum`` (Linux /proc SigCgt)."""
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    except OSError:
        pass
    return False


def test_a_dropped_termination_comes_back_as_itself():
    """A SIGTERM's Terminated that lands in a C callback is dropped by the interpreter; the
    unraisable hook brings it back in the main thread as itself, with its signal (it came back
    as a plain KeyboardInterrupt: exit 130, "interrupted", on 2 of 25 SIGTERMs of a loaded run)."""
    import signal
    import time
    import types
    from vigraph.cli import Terminated, _interrupt_not_lost
    hook = _interrupt_not_lost(lambda unraisable: None)
    before = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(Terminated) as e:
            hook(types.SimpleNamespace(exc_value=Terminated(signal.SIGTERM)))
            for _ in range(500):  # the interrupt comes within ~10 ms
                time.sleep(0.01)
        assert e.value.signum == signal.SIGTERM
        assert signal.getsignal(signal.SIGINT) is before
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the signal handler")
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_kill_is_taken_as_ctrl_c(tmp_path, signame):
    """`kill PID` (SIGTERM) or a closed terminal (SIGHUP) mid-run: the clean-up Ctrl-C has, one
    line, exit 128 + the signal, no output folder, no temporary left, no child process (issue
    44: the process died at once, leaving its tracker and temporaries)."""
    import signal
    import time
    ds = tmp_path / "ds"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "60", "--out", str(ds)]) == 0
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "vigraph.cli", "run", str(ds), "--backend", "msckf", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sig = getattr(signal, signame)
    deadline = time.time() + 60
    while not _handles(p.pid, sig) and p.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # into the run
    if p.poll() is not None:
        pytest.skip("the run ended before the signal")
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, err
    assert err.strip().splitlines()[-1] == f"vigraph: terminated ({signame})"
    assert not out.exists() and not [q for q in tmp_path.iterdir() if q.name not in ("ds",)]


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads processes from /proc (Linux)")
def test_workers_end_with_a_parent_killed_outright(tmp_path):
    """SIGKILL of a command (nothing of its own can clean up): its pool's workers and a child of
    start_process (the tracker's way) see the parent gone and end within a few checks
    (process_pool.PARENT_CHECK_S), instead of working on for nobody (issue 44: a killed render
    left its workers)."""
    import os
    import signal
    import time
    from vigraph import process_pool
    # the child is killed the moment it exists - its parent gone while it still starts (it
    # must not take init, its new parent, for the one to watch)
    script = (
        "import os, sys, time\n"
        "from vigraph.process_pool import WorkerPool, start_process\n"
        "if __name__ == '__main__':\n"
        "    pool = WorkerPool(1).__enter__()\n"
        "    fut = pool.submit(os.getpid)\n"
        "    worker = fut.result()\n"
        "    pool.submit(time.sleep, 600)\n"
        "    child = start_process(time.sleep, (600,))\n"
        "    print(worker, child.pid, flush=True)\n"
        "    time.sleep(600)\n")
    (tmp_path / "parent.py").write_text(script)
    p = subprocess.Popen([sys.executable, str(tmp_path / "parent.py")], stdout=subprocess.PIPE, text=True)
    pids = [int(x) for x in p.stdout.readline().split()]
    p.send_signal(signal.SIGKILL)
    assert len(pids) == 2
    p.wait(30)
    deadline = time.time() + 10 * process_pool.PARENT_CHECK_S + 5
    while any(_alive(q) for q in pids) and time.time() < deadline:
        time.sleep(0.1)
    left = [q for q in pids if _alive(q)]
    for q in left:
        os.kill(q, signal.SIGKILL)
    assert not left


def _alive(pid: int) -> bool:
    """A live process (a zombie, waiting for its reaper, is not)."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
