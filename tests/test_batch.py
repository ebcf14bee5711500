"""vigraph batch: datasets x back-ends x seeds, resumable, local pool and a Dask LocalCluster."""

import json

import pytest

from vigraph.batch import jobs_of, load_matrix, run_batch
from vigraph.cli import main
from vigraph.errors import ConfigError

MATRIX = """
datasets:
  - name: circle
    simulate: {scenario: msckf-circle, duration: 4, set: [camera.pixel_noise=0.5]}
backends:
  - {name: isam2, backend: smoother, set: [smoother.mode=isam2, smoother.covariances=false]}
  - {name: msckf, backend: msckf}
seeds: [0, 1]
set: [init.pixel_noise=0.5, smoother.pixel_noise=0.5, msckf.pixel_noise=0.5]
"""


def test_batch_local_pool_resumes_and_reports(tmp_path, capsys):
    m = tmp_path / "matrix.yaml"
    m.write_text(MATRIX)
    out = tmp_path / "out"
    assert main(["batch", str(m), "--out", str(out), "--workers", "2"]) == 0
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == ["circle_isam2_seed0", "circle_isam2_seed1", "circle_msckf_seed0", "circle_msckf_seed1"]
    assert all((out / "runs" / r / "summary.json").exists() for r in runs)
    md = (out / "reports" / "circle" / "report.md").read_text()
    assert "Monte Carlo seeds" in md and "| isam2 | 2 |" in md and "| msckf | 2 |" in md
    # each seed simulated its own dataset: the report's ground truth names them all (issue 44)
    assert "circle_seed0, circle_seed1" in md and "each run's own: 2 datasets" in md
    stamp = (out / "runs" / "circle_msckf_seed0" / "summary.json").stat().st_mtime
    capsys.readouterr()
    res = run_batch(m, out, workers=1, progress=False)  # restarted: everything is skipped
    assert set(res["runs"].values()) == {"skipped (finished)"}
    assert (out / "runs" / "circle_msckf_seed0" / "summary.json").stat().st_mtime == stamp
    # through the CLI the resumed batch says what it skipped (issue 44)
    assert main(["batch", str(m), "--out", str(out)]) == 0
    assert "batch: 4/4 runs finished (4 finished by an earlier batch into" in capsys.readouterr().out


def test_batch_on_a_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    m = tmp_path / "matrix.yaml"
    m.write_text(MATRIX.replace("seeds: [0, 1]", "seeds: [3]").replace(
        "  - {name: msckf, backend: msckf}\n", ""))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        res = run_batch(m, tmp_path / "out", dask_address=cluster.scheduler_address, progress=False)
    assert res["runs"] == {"circle_isam2_seed3": "ok"}
    s = json.loads((tmp_path / "out" / "runs" / "circle_isam2_seed3" / "summary.json").read_text())
    assert s["backend"] == "smoother"


def test_the_example_matrix_is_valid_and_the_format_is_in_the_help(capsys):
    """examples/batch_matrix.yaml (the README's batch example) loads: 2 datasets x 3 back-ends x
    3 seeds; `vigraph batch --help` shows the format."""
    from pathlib import Path
    example = Path(__file__).resolve().parents[1] / "examples" / "batch_matrix.yaml"
    assert len(jobs_of(load_matrix(example), Path("/tmp/out"))) == 18
    with pytest.raises(SystemExit):
        main(["batch", "--help"])
    out = capsys.readouterr().out
    assert "datasets:" in out and "examples/batch_matrix.yaml" in out and "Layout of --out" in out


def test_matrix_errors(tmp_path):
    m = tmp_path / "m.yaml"
    m.write_text("datasets: []\nbackends: [{name: a}]\n")
    with pytest.raises(ConfigError, match="datasets"):
        load_matrix(m)
    m.write_text("datasets: [{name: x, path: a, simulate: {}}]\nbackends: [{name: a}]\n")
    with pytest.raises(ConfigError, match="exactly one"):
        load_matrix(m)
    m.write_text("datasets: [{name: x, path: a}]\nbackends: [{name: a}]\nseedz: [1]\n")
    with pytest.raises(ConfigError, match="unknown"):
        load_matrix(m)


@pytest.mark.parametrize("entry, message", [
    ("datasets: [{name: x, path: no/such/folder}]\nbackends: [{name: a}]", "dataset 'x': path"),
    ("datasets: [{name: x, simulate: {scenario: circle}}]\nbackends: [{name: a}]", "unknown scenario 'circle'"),
    ("datasets: [{name: x, simulate: {scenario: 'replay:gone.txt'}}]\nbackends: [{name: a}]", "gone.txt is not found"),
    ("datasets: [{name: x, simulate: {scenario: msckf-circle, set: [camera.fov=2]}}]\nbackends: [{name: a}]",
     "dataset 'x': unknown key 'camera.fov'"),
    ("datasets: [{name: x, simulate: {scenario: msckf-circle, duration: -4}}]\nbackends: [{name: a}]",
     "duration: -4.0 is not > 0"),
    ("datasets: [{name: x, simulate: {scenario: msckf-circle}}]\nbackends: [{name: a, backend: kalman}]",
     "backend 'a': unknown backend 'kalman'"),
    ("datasets: [{name: x, simulate: {scenario: msckf-circle}}]\nbackends: [{name: a, set: [smoother.mode=isam3]}]",
     "backend 'a': smoother.mode"),
    ("datasets: [{name: x, simulate: {scenario: msckf-circle}}]\nbackends: [{name: a}]\nset: [klt.max_features=-5]",
     "klt.max_features: -5 is not >= 1"),
    ("datasets: [{name: x, simulate: {scenario: msckf-circle}}]\nbackends: [{name: a}, {name: a}]", "used twice"),
])
def test_the_whole_matrix_is_checked_before_any_work(tmp_path, capsys, entry, message):
    """A bad entry anywhere: one line on stderr, exit 2, nothing simulated or run."""
    m = tmp_path / "m.yaml"
    m.write_text(entry + "\n")
    assert main(["batch", str(m), "--out", str(tmp_path / "out"), "--workers", "1"]) == 2
    cap = capsys.readouterr()
    assert message in cap.err and cap.err.count("\n") == 1 and cap.out == ""
    assert not (tmp_path / "out").exists()


def test_failed_run_is_recorded_not_fatal(tmp_path):
    m = tmp_path / "m.yaml"
    broken = tmp_path / "broken" / "mav0"
    (broken / "imu0").mkdir(parents=True)
    (broken / "cam0").mkdir()
    (broken / "imu0" / "data.csv").write_text("not,an,imu\n")
    m.write_text(f"datasets: [{{name: nope, path: {broken.parent}}}]\nbackends: [{{name: a, backend: smoother}}]\n")
    res = run_batch(m, tmp_path / "out", workers=1, progress=False)
    assert res["runs"]["nope_a_seed0"].startswith("failed")
    assert (tmp_path / "out" / "runs" / "nope_a_seed0" / "error.txt").exists()
    jobs = jobs_of(load_matrix(m), tmp_path / "out")
    assert len(jobs) == 1


def test_a_workers_input_warning_is_one_line(capfd):
    """A VigraphWarning raised in a worker (vigraph batch's runs) prints as the CLI's own:
    ``vigraph: warning: ...``, without Python's file, line and source (issue 44)."""
    import functools
    import warnings
    from vigraph.errors import VigraphWarning
    from vigraph.process_pool import WorkerPool
    with WorkerPool(1) as ex:
        ex.submit(functools.partial(warnings.warn, "irregular frame spacing", VigraphWarning)).result()
    err = capfd.readouterr().err
    assert "vigraph: warning: irregular frame spacing" in err
    assert "VigraphWarning" not in err and ".py:" not in err


def test_dask_missing_is_refused_before_the_output_folder(tmp_path, monkeypatch, capsys):
    """--dask without dask installed: one line, exit 2, no output folder left holding only its
    marker (issue 44)."""
    import vigraph.batch as batch
    from vigraph.errors import VigraphError

    def no_dask():
        raise VigraphError("--dask needs the dask[distributed] package (pip install 'dask[distributed]')")
    monkeypatch.setattr(batch, "_dask", no_dask)
    m = tmp_path / "matrix.yaml"
    m.write_text(MATRIX)
    assert main(["batch", str(m), "--out", str(tmp_path / "b9"), "--dask", "tcp://127.0.0.1:1"]) == 2
    assert "--dask needs the dask[distributed] package" in capsys.readouterr().err
    assert not (tmp_path / "b9").exists()
