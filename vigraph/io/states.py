"""states.csv of a run directory (docs/architecture.md)::

    #t_ns,px,py,pz,qw,qx,qy,qz,vx,vy,vz,bgx,bgy,bgz,bax,bay,baz,
     sig_rx,sig_ry,sig_rz,sig_px,sig_py,sig_pz,sig_vx,sig_vy,sig_vz

world-from-body pose (quaternion w,x,y,z), velocity in W, biases, and the 1-sigma diagonal of
the covariance of [rotation (body-frame perturbation, rad), position (m), velocity (m/s)];
'nan' where the back-end has no covariance. Written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import quat_wxyz_to_rot, rot_to_quat_wxyz
from ..types import Trajectory
from .atomic import atomic_write

STATES_HEADER = ("#t_ns,px,py,pz,qw,qx,qy,qz,vx,vy,vz,bgx,bgy,bgz,bax,bay,baz,"
                 "sig_rx,sig_ry,sig_rz,sig_px,sig_py,sig_pz,sig_vx,sig_vy,sig_vz")


def write_states(path: str | Path, traj: Trajectory) -> None:
    """states.csv of a trajectory (module docstring), written atomically; rows without covariance
    get 'nan' sigmas."""
    n = len(traj)
    nan3 = np.full((n, 3), np.nan)
    q = rot_to_quat_wxyz(traj.R_W_B)
    sig = np.full((n, 9), np.nan)
    if traj.cov is not None:
        d = np.sqrt(np.clip(np.diagonal(traj.cov, axis1=1, axis2=2), 0, None))
        sig[:, :d.shape[1]] = d
    cols = np.hstack([traj.p_W, q, traj.v_W if traj.v_W is not None else nan3,
                      traj.b_g if traj.b_g is not None else nan3,
                      traj.b_a if traj.b_a is not None else nan3, sig])
    with atomic_write(path) as fh:
        fh.write(STATES_HEADER + "\n")
        for t, row in zip(traj.t_ns, cols):
            fh.write(f"{int(t)}," + ",".join("nan" if not np.isfinite(x) else f"{x:.12g}" for x in row) + "\n")


def read_states(path: str | Path) -> Trajectory:
    """Trajectory with v/biases where present and a diagonal covariance from the sigmas."""
    path = Path(path)
    t, f = _read_rows(path)
    def opt(a):
        return None if np.isnan(a).any() else a
    sig = f[:, 16:25]
    cov = None
    rows = np.isfinite(sig[:, :6]).all(axis=1)  # (a row of 'nan': that pose has no covariance)
    k = 0 if not rows.any() else (9 if np.isfinite(sig[rows]).all() else 6)
    if k:
        cov = np.full((len(t), k, k), np.nan)
        cov[rows] = 0.0
        for i in range(k):
            cov[rows, i, i] = sig[rows, i] ** 2
    return Trajectory(t, f[:, 0:3], quat_wxyz_to_rot(f[:, 3:7]), opt(f[:, 7:10]),
                      opt(f[:, 10:13]), opt(f[:, 13:16]), cov)


def _read_rows(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns (N,) int64, values (N, 25)); 'nan' is allowed except in the pose."""
    from ..errors import DatasetError
    from .table import parse_ns, read_text
    ts, rows = [], []
    for i, raw in enumerate(read_text(path, "states file").splitlines(), 1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        parts = [x.strip() for x in s.split(",")]
        if len(parts) != 26:
            raise DatasetError(f"expected 26 columns, got {len(parts)}", path, i)
        t = parse_ns(parts[0], path, i)
        try:
            vals = [float(x) for x in parts[1:]]
        except ValueError:
            raise DatasetError("non-numeric value", path, i) from None
        if not np.all(np.isfinite(vals[:7])):
            raise DatasetError("the pose must be finite", path, i)
        if ts and t <= ts[-1]:
            raise DatasetError(f"timestamp {t} does not increase", path, i)
        ts.append(t)
        rows.append(vals)
    if not rows:
        raise DatasetError("states file has no rows", path)
    return np.array(ts, dtype=np.int64), np.array(rows, dtype=float)
