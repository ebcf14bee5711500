"""loops.csv: every verified loop candidate of a run (docs/architecture.md, data contracts).

Columns ``t_query_ns, t_match_ns, inliers, accepted, reason, x, y, z, qw, qx, qy, qz``: the
query and matched keyframes' times (the trajectory's clock, as trajectory.tum), the PnP
inliers, 1 if accepted else 0, why not (empty when accepted), and the query keyframe's body
pose in the matched keyframe's body frame, T_match_query (position [m], unit quaternion w, x,
y, z), ``nan`` where verification stopped before a pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..geometry import quat_wxyz_to_rot, rot_to_quat_wxyz, se3
from .atomic import atomic_write

HEADER = "#t_query_ns,t_match_ns,inliers,accepted,reason,x,y,z,qw,qx,qy,qz"


def write_loops(path: str | Path, loops) -> None:
    """``loops`` ((t_query_ns, t_match_ns, vigraph.loops.Loop) each) as loops.csv, atomically."""
    with atomic_write(path) as fh:
        fh.write(HEADER + "\n")
        for t_q, t_m, lp in loops:
            if lp.T_match_query is None:
                pose = ["nan"] * 7
            else:
                q = rot_to_quat_wxyz(lp.T_match_query[:3, :3])
                pose = [f"{v:.9f}" for v in lp.T_match_query[:3, 3]] + [f"{v:.12f}" for v in q]
            reason = lp.reason.replace(",", ";")
            fh.write(",".join([str(int(t_q)), str(int(t_m)), str(int(lp.inliers)),
                               str(int(lp.accepted)), reason, *pose]) + "\n")


def read_loops(path: str | Path) -> list[dict]:
    """loops.csv as dicts (t_query_ns, t_match_ns, inliers, accepted, reason, T_match_query:
    4x4 or None); a malformed line is a DatasetError naming it."""
    path = Path(path)
    out = []
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            f = line.split(",")
            if len(f) != 12:
                raise DatasetError(f"expected 12 columns, got {len(f)}", path, n)
            try:
                tq, tm, inl, acc = int(f[0]), int(f[1]), int(f[2]), int(f[3])
                v = np.array([float(x) for x in f[5:]])
            except ValueError as e:
                raise DatasetError(str(e), path, n) from None
            T = None
            if np.all(np.isfinite(v)):
                q = v[3:] / np.linalg.norm(v[3:])
                T = se3(quat_wxyz_to_rot(q), v[:3])
            out.append({"t_query_ns": tq, "t_match_ns": tm, "inliers": inl, "accepted": bool(acc),
                        "reason": f[4], "T_match_query": T})
    return out
