"""Nothing a user has is ever lost (vigraph.io.outputs): --out / --overwrite never remove an
input, a folder holding one, or anything that is not a previous output of the same command."""

from __future__ import annotations

import shutil

import pytest

from vigraph.cli import main
from vigraph.io.outputs import MARKER


def _tree(root):
    return sorted((p.relative_to(root).as_posix(), p.read_bytes() if p.is_file() else None)
                  for p in root.rglob("*"))


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A simulated dataset and an imu-only run of it (cheap: no camera back-end)."""
    base = tmp_path_factory.mktemp("outputs")
    ds = base / "DS"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "3", "--out", str(ds)]) == 0
    run_dir = base / "runs" / "r1"
    assert main(["run", str(ds), "--backend", "imu-only", "--out", str(run_dir)]) == 0
    return base, ds, run_dir


def _refused(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vigraph: error: "), err
    for n in needles:
        assert n in err, err
    return err


def test_run_out_is_the_dataset(workspace, tmp_path, capsys):
    _, ds, _ = workspace
    victim = tmp_path / "victim"
    shutil.copytree(ds, victim)
    before = _tree(victim)
    _refused(capsys, ["run", str(victim), "--backend", "imu-only", "--out", str(victim), "--overwrite"],
             "is an input of this command")
    assert _tree(victim) == before


def test_run_out_holds_the_dataset(workspace, tmp_path, capsys):
    _, ds, _ = workspace
    shutil.copytree(ds, tmp_path / "victim")
    (tmp_path / "unrelated.txt").write_text("the user's")
    before = _tree(tmp_path)
    _refused(capsys, ["run", str(tmp_path / "victim"), "--backend", "imu-only", "--out", str(tmp_path),
                      "--overwrite"], "contains an input of this command")
    assert _tree(tmp_path) == before


def test_eval_out_is_the_runs_parent(workspace, capsys):
    base, ds, run_dir = workspace
    before = _tree(run_dir.parent)
    _refused(capsys, ["eval", str(run_dir), "--gt", str(ds), "--out", str(run_dir.parent), "--overwrite"],
             "contains an input")
    assert _tree(run_dir.parent) == before


def test_compare_out_is_one_of_its_runs(workspace, tmp_path, capsys):
    base, ds, run_dir = workspace
    r2 = tmp_path / "r2"
    shutil.copytree(run_dir, r2)
    before = _tree(r2)
    _refused(capsys, ["compare", str(run_dir), str(r2), "--gt", str(ds), "--out", str(r2), "--overwrite"],
             "is an input of this command")
    assert _tree(r2) == before


def test_to_bag_out_is_its_source(workspace, tmp_path, capsys):
    _, ds, _ = workspace
    victim = tmp_path / "victim"
    shutil.copytree(ds, victim)
    before = _tree(victim)
    _refused(capsys, ["to-bag", str(victim), "--out", str(victim), "--overwrite"], "is an input")
    assert _tree(victim) == before


def test_overwrite_replaces_only_the_same_commands_output(workspace, tmp_path, capsys):
    base, ds, run_dir = workspace
    # a folder of the user's: refused with and without --overwrite
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    for extra in ([], ["--overwrite"]):
        _refused(capsys, ["run", str(ds), "--backend", "imu-only", "--out", str(mine), *extra], str(mine))
    assert (mine / "thesis.tex").read_text() == "years of work"
    # a run folder: replaced by run --overwrite, never by another command
    own = tmp_path / "own"
    shutil.copytree(run_dir, own)
    assert (own / MARKER).exists()
    _refused(capsys, ["simulate", "--scenario", "msckf-circle", "--duration", "1", "--out", str(own),
                      "--overwrite"], "is the output of `vigraph run`, not of `vigraph simulate`")
    _refused(capsys, ["eval", str(run_dir), "--gt", str(ds), "--out", str(own), "--overwrite"],
             "not of `vigraph eval`")
    assert main(["run", str(ds), "--backend", "imu-only", "--out", str(own), "--overwrite"]) == 0
    # a file the user put into a run folder stops its replacement
    (own / "notes.txt").write_text("what I saw")
    _refused(capsys, ["run", str(ds), "--backend", "imu-only", "--out", str(own), "--overwrite"],
             "holds notes.txt, which `vigraph run` did not write")
    assert (own / "notes.txt").read_text() == "what I saw"


def test_file_outputs(workspace, tmp_path, capsys):
    """init.csv / tracks.csv: an existing file only with --overwrite, and only the command's own
    (the register of file outputs); never a dataset's file."""
    _, ds, _ = workspace
    out = tmp_path / "init.csv"
    argv = ["init", str(ds), "--out", str(out), "--frames", "6", "--stride", "20"]
    out.write_text("the user's spreadsheet")
    _refused(capsys, argv, "already exists")
    _refused(capsys, argv + ["--overwrite"], "was not written by `vigraph init`")
    assert out.read_text() == "the user's spreadsheet"
    out.unlink()
    assert main(argv) == 0
    assert main(argv + ["--overwrite"]) == 0
    out.write_text(out.read_text() + "# edited\n")  # changed since: no longer the command's own
    _refused(capsys, argv + ["--overwrite"], "has changed since `vigraph init` wrote it")
    imu = ds / "mav0" / "imu0" / "data.csv"
    before = imu.read_bytes()
    _refused(capsys, ["init", str(ds), "--out", str(imu), "--overwrite"], "was not written by")
    assert imu.read_bytes() == before


def test_an_out_inside_the_dataset_is_refused_without_advice_to_remove_it(workspace, tmp_path, capsys):
    """run/track/init with --out a folder or file of the dataset (--overwrite given): refused as
    inside an input, the dataset untouched, no message telling the user to remove their data
    (issue 44)."""
    _, ds, _ = workspace
    victim = tmp_path / "victim"
    shutil.copytree(ds, victim)
    before = _tree(victim)
    for argv in (["run", str(victim), "--backend", "imu-only", "--out", str(victim / "mav0"), "--overwrite"],
                 ["track", str(victim), "--out", str(victim / "mav0" / "imu0" / "data.csv"), "--overwrite"],
                 ["init", str(victim), "--out", str(victim / "mav0" / "imu0" / "data.csv"), "--overwrite"]):
        err = _refused(capsys, argv, "is inside an input of this command", "choose another --out")
        assert "remove" not in err
    assert _tree(victim) == before


def test_batch_out_must_be_a_batch(workspace, tmp_path, capsys):
    _, ds, _ = workspace
    (tmp_path / "m.yaml").write_text(f"datasets: [{{name: d, path: {ds}}}]\nbackends: [{{name: i, backend: imu-only}}]\n")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("x")
    err = _refused(capsys, ["batch", str(tmp_path / "m.yaml"), "--out", str(mine)], "was not written by `vigraph batch`")
    assert "--overwrite" not in err and "remove" not in err  # batch has no --overwrite (issue 44)
    assert sorted(p.name for p in mine.iterdir()) == ["keep.txt"]
    _refused(capsys, ["batch", str(tmp_path / "m.yaml"), "--out", str(tmp_path)], "contains an input")


def test_compare_labels_one_run_given_twice_apart(workspace, tmp_path):
    """`compare run run`: two columns, not one label for both (issue 44)."""
    import json
    _, ds, run_dir = workspace
    assert main(["compare", str(run_dir), str(run_dir), "--gt", str(ds), "--out", str(tmp_path / "c")]) == 0
    m = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert {"runs/r1", "runs/r1 (2)"} <= set(m), set(m)


def test_an_rpe_length_beyond_the_path_is_said(workspace, tmp_path, capsys):
    """--rpe-lengths longer than the path: one warning line, the entry's pairs 0 (it was a silent
    null and an empty plot; issue 44)."""
    import json
    _, ds, run_dir = workspace
    assert main(["eval", str(run_dir), "--gt", str(ds), "--rpe-lengths", "1,1000", "--out", str(tmp_path / "e")]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "rpe-lengths" in line]
    assert len(err) == 1 and err[0].startswith("vigraph: warning: ") and "1000 m apart" in err[0]
    rpe = json.loads((tmp_path / "e" / "metrics.json").read_text())["rpe"]
    assert [r["pairs"] > 0 for r in rpe] == [True, False]
