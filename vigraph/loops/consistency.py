"""Pairwise consistency of the accepted loops (docs/loop_closure.md "Wrong loops"), after
PCM (Mangelson et al., ICRA 2018, "Pairwise Consistent Measurement Set Maximization"): two
loops whose queries are near in time must agree with each other through the odometry.

Loops i and j (queries q_i, q_j within ``loops.consistency_s``; matches m_i, m_j) close a
cycle with the estimate's own relative poses between the queries and between the matches:

    E_ij = (T_mi_qi T_qi_qj)^-1 (T_mi_mj T_mj_qj),   T_a_b = T_W_a^-1 T_W_b (the odometry),

which is the identity up to the two loops' errors and the odometry's drift over the paths
q_i..q_j and m_i..m_j. The pair is consistent when E_ij's translation and rotation are within
the drift gate's bounds (verify.drift_gate: ``max_drift_pct`` of those paths plus twice
DRIFT_FLOOR_M, ``max_drift_deg_per_m`` plus twice DRIFT_FLOOR_DEG). PCM keeps the largest
set of loops that are pairwise consistent (a maximum clique); here greedily: while an
inconsistent pair is left, the loop in the most inconsistent pairs (ties: the fewest
consistent ones, then the later) is refused. A wrong loop among true ones for the same stretch
disagrees with each of them; a loop without neighbours has no one to disagree with and stays.
"""

from __future__ import annotations

import numpy as np

from ..geometry import se3_inverse, so3_log
from .verify import DRIFT_FLOOR_DEG, DRIFT_FLOOR_M


def cycle_error(Ti: np.ndarray, Tj: np.ndarray, T_qi_qj: np.ndarray, T_mi_mj: np.ndarray) -> tuple[float, float]:
    """The cycle of loops T_mi_qi = ``Ti`` and T_mj_qj = ``Tj`` through the odometry's
    T_qi_qj and T_mi_mj (module docstring): its translation [m] and rotation [deg]."""
    E = se3_inverse(Ti @ T_qi_qj) @ T_mi_mj @ Tj
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(E[:3, :3]))))


def inconsistent(loops: list, poses, t_ns: np.ndarray, cfg) -> dict:
    """Loop index -> why refused, for the accepted ``loops`` (verify.Loop) that the greedy
    pairwise-consistency test takes out (module docstring); ``poses`` the estimate's
    (verify.Poses), ``t_ns`` the frames' times."""
    n = len(loops)
    bad = [set() for _ in range(n)]
    good = [set() for _ in range(n)]
    tq = np.array([t_ns[lp.query] for lp in loops], np.int64)
    order = np.argsort(tq, kind="stable")
    for a, i in enumerate(order):
        for j in order[a + 1:]:
            if tq[j] - tq[i] > cfg.consistency_s * 1e9:
                break
            li, lj = loops[i], loops[j]
            T_qq = se3_inverse(poses.T_W_B(li.query)) @ poses.T_W_B(lj.query)
            T_mm = se3_inverse(poses.T_W_B(li.match)) @ poses.T_W_B(lj.match)
            dp, dr = cycle_error(li.T_match_query, lj.T_match_query, T_qq, T_mm)
            path = poses.path_between(li.query, lj.query) + poses.path_between(li.match, lj.match)
            ok = (dp <= 2 * DRIFT_FLOOR_M + cfg.max_drift_pct / 100.0 * path
                  and dr <= 2 * DRIFT_FLOOR_DEG + cfg.max_drift_deg_per_m * path)
            (good if ok else bad)[i].add(j)
            (good if ok else bad)[j].add(i)
    out = {}
    while True:
        worst = max(range(n), key=lambda k: (len(bad[k]), -len(good[k]), tq[k]), default=None)
        if worst is None or not bad[worst]:
            return out
        out[worst] = (f"inconsistent: with {len(bad[worst])} of {len(bad[worst]) + len(good[worst])} "
                      "loops of neighbouring queries")
        for k in bad[worst]:
            bad[k].discard(worst)
        for k in good[worst]:
            good[k].discard(worst)
        bad[worst], good[worst] = set(), set()
