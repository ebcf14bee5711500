"""TUM and tracks.csv round trips, atomic writes, and property-based tests that throw random
rows at every CSV reader: the only outcomes allowed are valid data or a DatasetError."""

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vigraph.errors import DatasetError
from vigraph.geometry import so3_exp
from vigraph.io.atomic import atomic_directory, atomic_write
from vigraph.io.outputs import MARKER
from vigraph.io.dataset import read_ground_truth
from vigraph.io.euroc import read_frames_csv, read_imu_csv, read_pose_csv, read_position_csv, read_state_csv
from vigraph.io.tracks import read_tracks, write_tracks
from vigraph.io.tum import read_tum, write_tum
from vigraph.types import FeatureTracks, Trajectory


def test_tum_round_trip_keeps_nanoseconds(tmp_path, rng):
    n = 50
    t = 1_403_715_273_262_142_976 + np.cumsum(rng.integers(1, 10**8, n))
    R = so3_exp(rng.normal(size=(n, 3)))
    traj = Trajectory(t, rng.normal(size=(n, 3)), R)
    path = tmp_path / "a.tum"
    write_tum(path, traj)
    back = read_tum(path)
    np.testing.assert_array_equal(back.t_ns, t)
    np.testing.assert_allclose(back.p_W, traj.p_W, atol=1e-9)
    np.testing.assert_allclose(back.R_W_B, R, atol=1e-11)
    assert not list(tmp_path.glob(".*tmp"))  # no temporary left behind


def test_tum_errors(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 2\n")
    with pytest.raises(DatasetError, match="norm") as e:
        read_tum(p)
    assert e.value.line == 3
    p.write_text("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="duplicate") as e:
        read_tum(p)
    assert e.value.line == 2


def test_tracks_round_trip_and_errors(tmp_path):
    frames = np.array([100, 200, 300], dtype=np.int64)
    tr = FeatureTracks(frames, [0, 0, 1, 2], [3, 4, 3, 4], [[1.5, 2.5], [3, 4], [5, 6], [7, 8.125]])
    path = tmp_path / "tracks.csv"
    write_tracks(path, tr)
    assert path.read_text().splitlines()[0] == "#timestamp [ns],track_id,u [px],v [px]"
    back = read_tracks(path, frames)
    np.testing.assert_array_equal(back.track_id, tr.track_id)
    np.testing.assert_allclose(back.uv, tr.uv)
    path.write_text("#h\n100,1,1,1\n150,1,1,1\n")
    with pytest.raises(DatasetError, match="not a cam0 frame time") as e:
        read_tracks(path, frames)
    assert e.value.line == 3
    path.write_text("#h\n100,1,1,1\n100,1,2,2\n")
    with pytest.raises(DatasetError, match="twice") as e:
        read_tracks(path, frames)
    assert e.value.line == 3
    path.write_text("#h\n200,1,1,1\n100,2,2,2\n")
    with pytest.raises(DatasetError, match="earlier") as e:
        read_tracks(path, frames)
    assert e.value.line == 3


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    p = tmp_path / "out.txt"
    p.write_text("precious")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as fh:
            fh.write("half")
            raise RuntimeError("crash mid-write")
    assert p.read_text() == "precious"
    assert os.listdir(tmp_path) == ["out.txt"]
    with atomic_write(p) as fh:
        fh.write("new")
    assert p.read_text() == "new"


def test_atomic_directory_refuses_to_clobber(tmp_path):
    """A folder the command did not write is never replaced, --overwrite or not; its own
    previous output is, as a whole, and only once the new one is complete."""
    target = tmp_path / "ds"
    target.mkdir()
    (target / "mine.txt").write_text("user data")
    from vigraph.errors import VigraphError
    with pytest.raises(VigraphError, match="already exists"):
        with atomic_directory(target, "run"):
            pass
    with pytest.raises(VigraphError, match="was not written by `vigraph run`"):
        with atomic_directory(target, "run", overwrite=True):
            pass
    assert (target / "mine.txt").read_text() == "user data"
    own = tmp_path / "own"
    with atomic_directory(own, "run") as tmp:
        (tmp / "x").write_text("first")
    with pytest.raises(RuntimeError):
        with atomic_directory(own, "run", overwrite=True) as tmp:
            (tmp / "x").write_text("partial")
            raise RuntimeError
    assert (own / "x").read_text() == "first"
    with atomic_directory(own, "run", overwrite=True) as tmp:
        (tmp / "y").write_text("complete")
    assert sorted(os.listdir(own)) == [MARKER, "y"]
    with pytest.raises(VigraphError, match="is the output of `vigraph run`, not of `vigraph eval`"):
        with atomic_directory(own, "eval", overwrite=True):
            pass
    (own / "notes.txt").write_text("the user's")
    with pytest.raises(VigraphError, match="holds notes.txt, which `vigraph run` did not write"):
        with atomic_directory(own, "run", overwrite=True):
            pass
    assert sorted(os.listdir(tmp_path)) == ["ds", "own"]


# --- property-based: random rows -------------------------------------------------------

_token = st.one_of(
    st.integers(min_value=-10**20, max_value=10**20).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(min_value=1e17, max_value=2e18).map(lambda x: f"{x:.14E}"),
    st.sampled_from(["", " ", "nan", "abc", "1e5", "0x1F", "1,5", "#", "-0", "+3", "1_000", "\t"]),
    st.text(alphabet="0123456789.-eE+ ", max_size=12),
)
_row = st.lists(_token, min_size=0, max_size=18).map(lambda toks: ",".join(toks))
_file = st.lists(st.one_of(_row, st.just("#comment"), st.just("")), min_size=0, max_size=8)

READERS = {
    "imu": lambda p: read_imu_csv(p, 200.0),
    "frames": read_frames_csv,
    "tracks": read_tracks,
    "state": read_state_csv,
    "pose": read_pose_csv,
    "position": read_position_csv,
    "tum": read_tum,
    "ground_truth": read_ground_truth,
}


@pytest.mark.parametrize("reader", sorted(READERS))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=_file, valid_prefix=st.integers(0, 3))
def test_random_rows_give_dataset_error_or_data(tmp_path, reader, lines, valid_prefix):
    valid = {
        "imu": "{t},0.1,0.2,0.3,0.4,0.5,9.8", "frames": "{t},{t}.png", "tracks": "{t},1,10.5,20.5",
        "state": "{t},1,2,3,1,0,0,0,0,0,0,0,0,0,0,0,0", "pose": "{t},1,2,3,1,0,0,0",
        "position": "{t},1,2,3", "tum": "{s} 1 2 3 0 0 0 1", "ground_truth": "{t},1,2,3,1,0,0,0",
    }[reader]
    rows = [valid.format(t=1000 + i, s=f"{1 + i}.5") for i in range(valid_prefix)]
    if reader == "tum":
        lines = [ln.replace(",", " ") for ln in lines]
    path = Path(tmp_path) / f"{reader}.csv"
    path.write_text("\n".join(rows + lines) + "\n")
    try:
        out = READERS[reader](path)
    except DatasetError as e:
        assert str(path) in str(e)
        return
    assert out is not None  # valid data: it parsed into a validated type


def test_a_killed_runs_temporary_folder_goes_with_the_next_run(tmp_path):
    """A run killed outright (the out-of-memory killer's SIGKILL) leaves its temporary sibling;
    the next run at the same target removes it - only that: a live process's and anything not
    named by atomic_directory stay."""
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(p.stdout)
    stale = tmp_path / f".run.{dead}.abc123.tmp"
    live = tmp_path / f".run.{os.getpid()}.def456.tmp"
    users = tmp_path / ".run.notes.tmp"
    for d in (stale, live, users):
        d.mkdir()
        (d / "x").write_text("x")
    with atomic_directory(tmp_path / "run", "run") as tmp:
        (tmp / "summary.json").write_text("{}")
    assert not stale.exists() and live.exists() and users.exists()
    assert (tmp_path / "run" / "summary.json").exists()


def test_a_killed_writes_temporary_file_and_a_finished_swaps_old_output_go_later(tmp_path):
    """The same for a file written by atomic_write (tracks.csv, init.csv: ``.<name>.<pid>.<x>.tmp``)
    and for a replaced output's ``.<name>.old-<pid>`` (killed between its two renames): removed by
    the next command that claims that target (check_output, once - not on every write: a render
    writes thousands of files to one folder) once the process is gone - the old output only
    when the new one is in place (else it is all there is), another target's never."""
    import subprocess
    import sys
    from vigraph.io.atomic import remove_stale, write_text_atomic
    from vigraph.io.outputs import check_output
    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(p.stdout)
    stale = tmp_path / f".tracks.csv.{dead}.abc123.tmp"
    live = tmp_path / f".tracks.csv.{os.getpid()}.def456.tmp"
    other = tmp_path / f".tracks.csv.5.{dead}.ghi789.tmp"  # the target "tracks.csv.5"'s
    for f in (stale, live, other):
        f.write_text("x")
    write_text_atomic(tmp_path / "x.csv", "a,b\n")  # another file's write leaves them
    assert stale.exists()
    check_output(tmp_path / "tracks.csv", "track", kind="file")
    write_text_atomic(tmp_path / "tracks.csv", "a,b\n")
    assert not stale.exists() and live.exists() and other.exists()
    assert (tmp_path / "tracks.csv").read_text() == "a,b\n"
    old = tmp_path / f".run.old-{dead}"
    old.mkdir()
    assert remove_stale(tmp_path / "run") == [] and old.exists()  # the new output never arrived
    (tmp_path / "run").mkdir()
    assert remove_stale(tmp_path / "run") == [old] and not old.exists()
