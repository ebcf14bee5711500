"""Loop closure on rendered sequences (docs/loop_closure.md): each back-end without and with
loops, through the KLT, as `vigraph run` processes.

Per sequence and back-end: the ATE (posyaw, each stretch aligned alone) of the odometry
(trajectory_odometry.tum, the run without loops) and of the loop-closed estimate over the first
30 s / 60 s / 120 s / all; places, candidates, loops accepted; precision (accepted loops whose
relative pose is within 5 cm and 0.5 deg of the ground truth's); the loops' wall time per place
keyframe and their share of the run's; recall (the share of true revisits, every 0.5 s, with an
accepted loop); the run's wall time, its real-time factor and its peak memory.

    python benchmarks/loop_closure.py --data DATASET [DATASET ...] [--modes batch isam2]
        [--set loops.KEY=VALUE ...] [--out FILE.md]

A dataset is a rendered ASL folder with ground truth (e.g. `vigraph simulate --scenario
msckf-circle --duration 180 --preset realistic --render --seed 5 --out DIR`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.eval import evaluate, load_gt
from vigraph.geometry import interpolate_poses, se3, se3_inverse, so3_log
from vigraph.io.loops_csv import read_loops
from vigraph.io.tum import read_tum

from real_modes import emit  # noqa: E402  (the benchmarks' shared table output)

STRETCHES_S = (30.0, 60.0, 120.0, None)


def ate_over(traj, gt, upto_s: float | None) -> float | None:
    """ATE rmse [m] (posyaw) of the first ``upto_s`` seconds (None: all), aligned alone."""
    t0 = traj.t_ns[0]
    if upto_s is not None:
        if (traj.t_ns[-1] - t0) * 1e-9 < upto_s:
            return None
        traj = traj.select((traj.t_ns - t0) * 1e-9 <= upto_s)
    return evaluate(traj, gt, "posyaw").metrics["ate"]["translation"]["rmse"]


def precision(loops: list[dict], gt) -> tuple[int, int]:
    """(accepted loops within 5 cm / 0.5 deg of the truth, accepted loops)."""
    good = n = 0
    for lp in loops:
        if not lp["accepted"]:
            continue
        n += 1
        R, p = interpolate_poses(np.array([lp["t_match_ns"], lp["t_query_ns"]]), gt.t_ns, gt.R_W_B, gt.p_W)
        D = se3_inverse(se3_inverse(se3(R[0], p[0])) @ se3(R[1], p[1])) @ lp["T_match_query"]
        good += bool(np.linalg.norm(D[:3, 3]) <= 0.05 and np.degrees(np.linalg.norm(so3_log(D[:3, :3]))) <= 0.5)
    return good, n


# A true revisit for recall: the ground truth within this of a pose at least EXCLUDE_S earlier.
REVISIT_M, REVISIT_DEG, EXCLUDE_S, PLACE_S = 0.3, 20.0, 10.0, 0.5


def recall(loops: list[dict], gt, t0_ns: int, t1_ns: int) -> float | None:
    """The share of the place times (every PLACE_S over the run) that are true revisits (the
    ground truth within REVISIT_M and REVISIT_DEG of its pose EXCLUDE_S or more earlier) with an
    accepted loop whose query is within PLACE_S / 2 of it; None when there is no revisit."""
    t = np.arange(t0_ns, t1_ns, int(PLACE_S * 1e9))
    R, p = interpolate_poses(t, gt.t_ns, gt.R_W_B, gt.p_W)
    queries = np.array(sorted(lp["t_query_ns"] for lp in loops if lp["accepted"]), np.int64)
    revisits = found = 0
    for i in range(len(t)):
        old = t <= t[i] - EXCLUDE_S * 1e9
        if not old.any():
            continue
        near = np.linalg.norm(p[old] - p[i], axis=1) <= REVISIT_M
        ang = np.degrees(np.arccos(np.clip((np.einsum("nij,ij->n", R[old], R[i]) - 1) / 2, -1, 1)))
        if not (near & (ang <= REVISIT_DEG)).any():
            continue
        revisits += 1
        found += bool(len(queries) and np.abs(queries - t[i]).min() <= PLACE_S / 2 * 1e9)
    return found / revisits if revisits else None


def run(ds: Path, mode: str, sets: list[str], out: Path) -> dict:
    cmd = [sys.executable, "-m", "vigraph.cli", "run", str(ds), "--out", str(out), "--overwrite",
           "--set", "loops.enabled=true"]
    cmd += ["--backend", mode] if mode in ("msckf", "graph-msckf") else ["--mode", mode]
    for s in sets:
        cmd += ["--set", s]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    row = {"dataset": ds.name, "mode": mode, "rc": p.returncode, "wall_s": time.perf_counter() - t}
    if p.returncode not in (0, 3):
        row["said"] = (p.stderr.strip().splitlines() or [""])[-1]
        return row
    s = json.loads((out / "summary.json").read_text())
    gt = load_gt(ds)
    odo, closed = read_tum(out / "trajectory_odometry.tum"), read_tum(out / "trajectory.tum")
    lp = s["loops"]
    good, n = precision(read_loops(out / "loops.csv"), gt)
    loops_s = s["wall_time_s"].get("loops_s", 0.0)
    solve_s = lp["wall_time_s"].get("solve_s", 0.0)
    row.update(odo=[ate_over(odo, gt, u) for u in STRETCHES_S], closed=[ate_over(closed, gt, u) for u in STRETCHES_S],
               places=lp["places"], candidates=lp["candidates"], accepted=lp["accepted"], merged=lp["landmarks_merged"],
               precise=good, n_acc=n, applied=lp["applied"], peak_mb=s["peak_rss_mb"],
               recall=recall(read_loops(out / "loops.csv"), gt, int(closed.t_ns[0]), int(closed.t_ns[-1])),
               per_place_ms=1e3 * (loops_s - solve_s) / max(lp["places"], 1),
               share=(loops_s - solve_s) / s["pipeline_s"], pipeline_s=s["pipeline_s"],
               rt=s["sequence_s"] / s["pipeline_s"])
    return row


def fmt(x, f="{:.4f}"):
    return "-" if x is None else f.format(x)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, nargs="+", required=True)
    ap.add_argument("--modes", nargs="*", default=["batch", "isam2"])
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for ds in a.data:
            for mode in a.modes:
                r = run(ds, mode, a.sets, Path(tmp) / f"{ds.name}_{mode}")
                rows.append(r)
                print(json.dumps({k: v for k, v in r.items()}, default=str), file=sys.stderr, flush=True)
    heads = " / ".join("all" if u is None else f"{u:g} s" for u in STRETCHES_S)
    lines = [f"`python benchmarks/loop_closure.py --data {' '.join(str(d) for d in a.data)} --modes {' '.join(a.modes)}"
             + "".join(f" --set {s}" for s in a.sets) + "`", "",
             f"| sequence | mode | exit | ATE odometry {heads} [m] | ATE with loops {heads} [m] | with / without (all) "
             "| places | candidates | accepted | precise | recall | landmarks merged | loops per place [ms] "
             "| share of run | run [s] | x real time | peak RSS [MB] | applied |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "odo" not in r:
            lines.append(f"| {r['dataset']} | {r['mode']} | {r['rc']} | {r.get('said', '')} |" + " |" * 14)
            continue
        ratio = r["closed"][-1] / r["odo"][-1] if r["odo"][-1] else None
        lines.append(f"| {r['dataset']} | {r['mode']} | {r['rc']} | {' / '.join(fmt(x) for x in r['odo'])} "
                     f"| {' / '.join(fmt(x) for x in r['closed'])} | {fmt(ratio, '{:.2f}x')} | {r['places']} "
                     f"| {r['candidates']} | {r['accepted']} | {r['precise']}/{r['n_acc']} | {fmt(r['recall'], '{:.2f}')} "
                     f"| {r['merged']} | {r['per_place_ms']:.1f} | {100 * r['share']:.1f}% | {r['pipeline_s']:.1f} "
                     f"| {r['rt']:.2f} | {r['peak_mb']:.0f} | {r['applied']} |")
    emit(lines, a.out)


if __name__ == "__main__":
    main()
