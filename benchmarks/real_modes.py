"""Every back-end and smoother mode on a real recording from its own files, as a user runs it.

No ground truth: each run is judged by its exit code, what it said (failures recovered, a
divergence named), its path and speeds (a hand-held device moves at <= 2 m/s), and the
trajectories' agreement with each other (RMS of the position difference after an SE3
alignment on the frames both have, the gauge of a visual-inertial run being 4-DoF and the
scale observed). imu-only (dead reckoning) is the baseline: shown, not held to the agreement.

Each run is `vigraph run DATASET --calib CAMCHAIN [--imu-calib IMU] --backend B [--mode M]` in
a process of its own (the CLI a user has), its wall time measured around it.

    python benchmarks/real_modes.py [--dataset DIR] [--calib FILE] [--imu-calib FILE]
        [--runs msckf isam2 ...] [--set KEY=VALUE ...] [--out docs/real_modes.md]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.eval.align import align, associate
from vigraph.io.tum import read_tum

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
REAL = SHARED / "real_handheld" / "dmvio_room_70-90s"
RUNS = {"msckf": ["--backend", "msckf"], "msckf-pure": ["--backend", "msckf", "--set", "msckf.max_slam=0"],
        "graph-msckf": ["--backend", "graph-msckf"], "isam2": ["--mode", "isam2"],
        "fixed-lag": ["--mode", "fixed-lag"], "batch": ["--mode", "batch"], "imu-only": ["--backend", "imu-only"]}
BASELINE = "imu-only"
# the agreement the issue asks of every pair of estimators [m]
AGREEMENT_M = 0.2


def run_one(label: str, args, out: Path) -> dict:
    cmd = [sys.executable, "-m", "vigraph.cli", "run", str(args.dataset), "--out", str(out), *RUNS[label]]
    if args.calib:
        cmd += ["--calib", str(args.calib)]
    if args.imu_calib:
        cmd += ["--imu-calib", str(args.imu_calib)]
    for kv in args.set or []:
        cmd += ["--set", kv]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    row = {"label": label, "rc": p.returncode, "wall_s": time.perf_counter() - t,
           "said": (p.stdout.strip().splitlines() or p.stderr.strip().splitlines() or [""])[-1]}
    if p.returncode in (0, 3) and (out / "trajectory.tum").exists():
        s = json.loads((out / "summary.json").read_text())
        traj = read_tum(out / "trajectory.tum")
        d = np.linalg.norm(np.diff(traj.p_W, axis=0), axis=1)
        dt = np.diff(traj.t_ns) * 1e-9
        speed = d / np.maximum(dt, 1e-6)
        row.update(traj=traj, path_m=float(d.sum()), speed_median=float(np.median(speed)),
                   speed_max=float(speed.max()), failures=s.get("failures_recovered"),
                   diverged=(s.get("divergence") or {}).get("at_s"), frames=len(traj),
                   restarts=(s.get("backend_stats") or {}).get("solver_restarts"))
    return row


def agreement(a, b) -> float | None:
    """RMS [m] of a's positions against b's after an SE3 alignment of a onto b (their common frames)."""
    try:
        ea, eb = associate(a, b, max_gap_ns=400_000_000)
        al = align(ea, eb, "se3")
    except Exception:  # noqa: BLE001 - too few common frames
        return None
    return float(np.sqrt(np.mean(np.sum((al.apply(ea).p_W - eb.p_W) ** 2, axis=1))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, default=REAL)
    ap.add_argument("--calib", type=Path, default=None)
    ap.add_argument("--imu-calib", type=Path, default=None)
    ap.add_argument("--runs", nargs="*", default=list(RUNS), choices=list(RUNS))
    ap.add_argument("--set", action="append", metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None, help="also write the tables to this markdown file")
    args = ap.parse_args()
    if args.calib is None and (args.dataset / "kalibr" / "camchain.yaml").exists():
        args.calib = args.dataset / "kalibr" / "camchain.yaml"
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for label in args.runs:
            rows.append(run_one(label, args, Path(d) / label))
            print(f"{label}: rc {rows[-1]['rc']}, {rows[-1]['said'][:160]}", file=sys.stderr, flush=True)
    calib = " ".join(f"--{k.replace('_', '-')} {Path(getattr(args, k)).name}" for k in ("calib", "imu_calib")
                     if getattr(args, k))
    lines = [f"`python benchmarks/real_modes.py --dataset {args.dataset.name}"
             f"{''.join(f' --set {kv}' for kv in args.set or [])}` (each run: `vigraph run DATASET {calib} ...`)", "",
             "| run | exit | frames | failures recovered | restarts | diverged at [s] | path [m] | speed median / max "
             "[m/s] | wall [s] |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "traj" not in r:
            lines.append(f"| {r['label']} | {r['rc']} | - | - | - | - | - | - | {r['wall_s']:.1f} |")
            continue
        div = "-" if r["diverged"] is None else f"{r['diverged']:.1f}"
        lines.append(f"| {r['label']} | {r['rc']} | {r['frames']} | {r['failures']} | {r['restarts']} | {div} | "
                     f"{r['path_m']:.2f} | {r['speed_median']:.2f} / {r['speed_max']:.2f} | {r['wall_s']:.1f} |")
    ok = [r for r in rows if "traj" in r]
    lines += ["", "Agreement: RMS [m] of the row's positions against the column's after an SE3 alignment "
              "(common frames)", "", "| | " + " | ".join(r["label"] for r in ok) + " |",
              "|---|" + "---|" * len(ok)]
    worst = 0.0
    for a in ok:
        cells = []
        for b in ok:
            v = None if a is b else agreement(a["traj"], b["traj"])
            cells.append("-" if v is None else f"{v:.3f}")
            if v is not None and BASELINE not in (a["label"], b["label"]):
                worst = max(worst, v)
        lines.append(f"| {a['label']} | " + " | ".join(cells) + " |")
    held = all(r["rc"] == 0 and r.get("failures") == 0 for r in rows if r["label"] != BASELINE)
    lines += ["", f"Worst agreement between estimators (not {BASELINE}): {worst:.3f} m (target <= {AGREEMENT_M} m); "
              f"every estimator exit 0 with no failure recovered: {'yes' if held else 'no'}", ""]
    emit(lines, args.out)


def emit(lines: list[str], out: Path | None) -> None:
    """Print a benchmark's markdown lines, and write them to ``out`` when given."""
    text = "\n".join(lines)
    print(text)
    if out:
        out.write_text(text + "\n")


if __name__ == "__main__":
    main()
