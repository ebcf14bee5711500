"""The split batch on a Dask scheduler against the local pool on the same cores (issue 44 item 4).

Starts a scheduler and ``--workers`` Dask workers (one thread each) on this machine, simulates a
circle of ``--duration`` s (tracks), and runs `vigraph run --mode batch` in turn with
``--workers N`` (the local pool) and ``--dask tcp://127.0.0.1:PORT``, ``--runs`` times each
(loops off: the batch alone). Prints the medians of the whole run, the warm start and the split
solve, the Dask / local ratio and the largest position difference between the two.

    python benchmarks/dask_batch.py [--duration 180] [--workers 2] [--runs 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--port", type=int, default=8799)
    ap.add_argument("--seed", type=int, default=0, help="the simulation's seed")
    args = ap.parse_args()
    bin_dir = Path(sys.executable).parent
    vigraph, dask = shutil.which("vigraph") or str(bin_dir / "vigraph"), shutil.which("dask") or str(bin_dir / "dask")
    work = Path(tempfile.mkdtemp(prefix="dask-batch-"))
    address = f"tcp://127.0.0.1:{args.port}"
    procs = [subprocess.Popen([dask, "scheduler", "--port", str(args.port), "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        time.sleep(3)
        procs.append(subprocess.Popen([dask, "worker", address, "--nworkers", str(args.workers), "--nthreads", "1",
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        time.sleep(8)
        ds = work / "circle"
        subprocess.run([vigraph, "simulate", "--scenario", "msckf-circle", "--duration", str(args.duration),
                        "--seed", str(args.seed), "--out", str(ds)], check=True, stdout=subprocess.DEVNULL)
        rows = {"local": [], "dask": []}
        for _ in range(args.runs):
            for name, extra in (("local", ["--workers", str(args.workers)]), ("dask", ["--dask", address])):
                out = work / name
                t = time.perf_counter()
                subprocess.run([vigraph, "run", str(ds), "--mode", "batch", *extra, "--set", "loops.enabled=false",
                                "--out", str(out), "--overwrite"], check=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
                wall = time.perf_counter() - t
                b = json.loads((out / "summary.json").read_text())["backend_stats"]
                rows[name].append((wall, b["incremental_s"], b["batch_s"], b["batch_warm_chunks"]))
        p = {n: np.loadtxt(work / n / "trajectory.tum")[:, 1:4] for n in rows}
        med = {n: [statistics.median(r[i] for r in rows[n]) for i in range(3)] for n in rows}
        print(f"| {args.duration:.0f} s circle, {args.workers} workers | run [s] | warm start [s] | split solve [s] "
              "| warm-start chunks |")
        print("|---|---|---|---|---|")
        for n in rows:
            print(f"| {n} | {med[n][0]:.1f} | {med[n][1]:.1f} | {med[n][2]:.1f} | {rows[n][-1][3]} |")
        print(f"| dask / local | {med['dask'][0] / med['local'][0]:.2f}x | {med['dask'][1] / med['local'][1]:.2f}x | "
              f"{med['dask'][2] / med['local'][2]:.2f}x | |")
        print(f"\nlargest position difference, Dask against local: {np.abs(p['dask'] - p['local']).max():.2e} m")
    finally:
        for q in reversed(procs):
            q.terminate()
            q.wait(30)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
