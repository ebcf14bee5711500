"""TUM trajectory files: ``t[s] x y z qx qy qz qw`` per line, world-from-body.

Seconds are parsed exactly as written (decimal -> int64 ns), so a file written by
:func:`write_tum` reads back to the same nanoseconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..geometry import quat_xyzw_to_rot, rot_to_quat_xyzw
from ..types import Trajectory
from .atomic import atomic_write
from .table import read_table

TUM_HEADER = "# timestamp[s] tx ty tz qx qy qz qw"


def ns_to_seconds_str(t_ns: int) -> str:
    """Exact decimal seconds of an int64 ns timestamp ('1403715273.262142976')."""
    t = int(t_ns)
    return f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}"


def read_tum(path: str | Path, what: str = "TUM trajectory") -> Trajectory:
    """Read a TUM trajectory (whitespace or comma separated, '#' comments)."""
    path = Path(path)
    from .table import read_text
    text = read_text(path, what)
    first = next((ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
    delim = "," if "," in first else None
    table = read_table(path, 8, int_cols=(), what=what, delimiter=delim, seconds_col=0, ts_col=0)
    f = table.floats
    q = f[:, 3:7]
    norms = np.linalg.norm(q, axis=1)
    bad = np.abs(norms - 1.0) > 1e-2
    if np.any(bad):
        row = int(np.argmax(bad))
        raise table.error(row, f"quaternion has norm {norms[row]:.4f}, not 1 "
                               f"(expected columns t x y z qx qy qz qw)")
    return Trajectory(table.ints[:, 0], f[:, :3], quat_xyzw_to_rot(q))


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write ``t[s] x y z qx qy qz qw`` atomically (needs orientation)."""
    if traj.R_W_B is None:
        raise DatasetError("cannot write a TUM file without orientations", path)
    q = rot_to_quat_xyzw(traj.R_W_B)
    with atomic_write(path) as fh:
        fh.write(TUM_HEADER + "\n")
        for t, p, qq in zip(traj.t_ns, traj.p_W, q):
            fh.write(f"{ns_to_seconds_str(t)} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                     f"{qq[0]:.12f} {qq[1]:.12f} {qq[2]:.12f} {qq[3]:.12f}\n")
