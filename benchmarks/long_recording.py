"""Long recordings (issue 26): each back-end on 5, 10 and 30 minutes of simulated tracks.

Sequences: the msckf-circle (``circle``) and EuRoC's V2_02 trajectory replayed forth and back
(``loop``: ``replay.loop``), 0.5 px tracks, EuRoC IMU noise. Each back-end runs as its own
``vigraph run`` process (so its peak RSS is its own) and the table gives, from its
summary.json and run folder: peak RSS, RSS per minute of data, the back-end's wall time and
real-time factor, the ATE (SE3, % of the distance), failures (iSAM2 rebuilt, restarted) and the share
of states.csv rows with a covariance.

    python benchmarks/long_recording.py [--minutes 5 10 30] [--scenarios circle loop]
        [--backends fixed-lag isam2 batch] [--data DIR] [--timeout 7200]

``--data DIR`` keeps the simulated datasets there (made once, reused); default a temporary
folder. Prints a markdown table (docs/long_recording.md).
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

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
BACKENDS = {"fixed-lag": ["--mode", "fixed-lag"], "isam2": ["--mode", "isam2"], "batch": ["--mode", "batch"],
            "msckf": ["--backend", "msckf"]}


def dataset(scenario: str, minutes: float, root: Path) -> Path:
    """The simulated dataset (made once under ``root``)."""
    from vigraph.config import SimConfig, with_values
    from vigraph.frontends.sim import simulate, write_dataset
    d = root / f"{scenario}_{minutes:g}min"
    if (d / "mav0").exists():
        return d
    cfg = SimConfig(duration=60.0 * minutes)
    if scenario == "circle":
        sim = simulate("msckf-circle", cfg, seed=1)
    else:
        gt = SHARED / "euroc" / "groundtruth" / "V2_02_medium.txt"
        sim = simulate(f"replay:{gt}", with_values(cfg, {"replay.loop": True}), seed=1)
    write_dataset(sim, d)
    return d


# The simulated tracks' pixel noise, told to every stage.
HALF_PIXEL = ("--set", "init.pixel_noise=0.5", "--set", "smoother.pixel_noise=0.5", "--set", "msckf.pixel_noise=0.5")


def run_one(ds: Path, backend: str, out: Path, timeout: float, extra: tuple = (), sets: tuple = HALF_PIXEL,
            gt: Path | None = None) -> dict:
    """One ``vigraph run`` process on ``ds`` (a folder or a bag; its ground truth ``gt``, default
    the folder's): its row of the table (or the reason it has none), and its ``summary``."""
    cmd = [sys.executable, "-c", "from vigraph.cli import entry; entry()", "run", str(ds), "--out", str(out),
           *BACKENDS[backend], *extra, *sets]
    t = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    wall = time.perf_counter() - t
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["rc %d" % p.returncode])[-1][:120]}
    s = json.loads((out / "summary.json").read_text())
    from vigraph.eval import evaluate
    from vigraph.io.dataset import read_ground_truth
    from vigraph.io.states import read_states
    traj = read_states(out / "states.csv")
    truth = read_ground_truth(gt or ds / "mav0" / "state_groundtruth_estimate0" / "data.csv")
    m = evaluate(traj, truth, "se3").metrics
    cov = traj.cov is not None and np.isfinite(traj.cov).all(axis=(1, 2))
    bs = s.get("backend_stats", {})
    return {"peak_rss_mb": s.get("peak_rss_mb"), "wall_s": wall, "backend_s": s["wall_time_s"]["backend_s"],
            "sequence_s": s["sequence_s"], "ate_m": m["ate"]["translation"]["rmse"],
            "ate_pct": m["ate_pct_of_distance"], "failures": _failures(bs),
            "covariance_share": float(np.mean(cov)) if traj.cov is not None else 0.0,
            "update_p95_ms": bs.get("update_ms_p95"), "workers": bs.get("batch_workers"),
            "worker_rss_mb": bs.get("batch_worker_peak_rss_mb"), "solve_s": bs.get("batch_s"), "summary": s}


def _failures(bs: dict) -> str:
    """'failures (rebuilt, restarted)' of a run's backend_stats (docs/smoother.md)."""
    n = bs.get("failures_recovered", 0)
    return f"{n} ({bs.get('solver_rebuilds', 0)}, {bs.get('solver_restarts', 0)})" if n else "0"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", nargs="*", type=float, default=[5.0, 10.0, 30.0])
    ap.add_argument("--scenarios", nargs="*", default=["circle", "loop"], choices=["circle", "loop"])
    ap.add_argument("--backends", nargs="*", default=["fixed-lag", "isam2", "batch"], choices=sorted(BACKENDS))
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--timeout", type=float, default=7200.0)
    ap.add_argument("--workers", nargs="*", type=int, default=[0],
                    help="the batch's workers (one row each; 0 = one per core, the default)")
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    root = args.data or Path(tmp.name)
    root.mkdir(parents=True, exist_ok=True)
    print("| sequence | minutes | back-end | peak RSS [MB] | RSS per minute of data [MB] | back-end wall [s] "
          "| real-time factor | ATE [m] | ATE [% of distance] | failures (rebuilt, restarted) | rows with a covariance | update p95 [ms] "
          "| batch workers | worker peak RSS [MB] | all processes' peaks summed [MB] | batch solve [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for sc in args.scenarios:
        for minutes in args.minutes:
            ds = dataset(sc, minutes, root)
            runs = [(b, w) for b in args.backends for w in (args.workers if b == "batch" else [0])]
            for b, w in runs:
                out = Path(tmp.name) / f"run_{sc}_{minutes:g}_{b}_{w}"
                r = run_one(ds, b, out, args.timeout, ("--workers", str(w)) if w else ())
                if "error" in r:
                    print(f"| {sc} | {minutes:g} | {b} | {r['error']} |||||||||||||", flush=True)
                    continue
                rss = r["peak_rss_mb"]
                total = rss + (r["workers"] * r["worker_rss_mb"] if r["worker_rss_mb"] else 0.0)  # None: one process
                p95 = r["update_p95_ms"]
                print(f"| {sc} | {minutes:g} | {b} | {rss:.0f} | {rss / minutes:.0f} | {r['backend_s']:.0f} | "
                      f"{r['sequence_s'] / r['backend_s']:.1f} | {r['ate_m']:.4f} | {r['ate_pct']:.4f} | "
                      f"{r['failures']} | {100 * r['covariance_share']:.1f}% | "
                      f"{_num(p95)} | {r['workers'] or '-'} | {_num(r['worker_rss_mb'])} | {total:.0f} | {_num(r['solve_s'])} |",
                      flush=True)


def _num(x) -> str:
    return "-" if not x else f"{x:.0f}"


if __name__ == "__main__":
    main()
