"""A first run against later ones (issue 44 item 2): the whole `vigraph run` process on a tracks
dataset (no images: the tracker does not hide the compile), with numba's kernel cache empty
(a new NUMBA_CACHE_DIR each time: a fresh install) and then filled (the same folder again).

    python benchmarks/first_run.py [--runs 3] [--backends smoother msckf] [--duration 20] [--after-demo]

Prints per back-end the median wall time of the cold and the warm runs and their ratio, and
the kernels each cold run compiled (the cache files it wrote). ``--after-demo``: the new cache
first filled by `vigraph demo`, as README.md's install command does (its "cold" run is then the
first run after that set-up; "kernels compiled" the ones the demo did not).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed(cmd: list[str], env: dict) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--backends", nargs="*", default=["smoother", "msckf"])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--after-demo", action="store_true", help="each new cache filled by `vigraph demo` first")
    args = ap.parse_args()
    vigraph = [shutil.which("vigraph") or str(Path(sys.executable).parent / "vigraph")]
    with tempfile.TemporaryDirectory(prefix="vigraph-first-run-") as tmp:
        tmp = Path(tmp)
        ds = tmp / "ds"
        subprocess.run(vigraph + ["simulate", "--scenario", "msckf-circle", "--duration", str(args.duration),
                                  "--out", str(ds)], check=True, stdout=subprocess.DEVNULL)
        print("| back-end | cold run [s] (median) | warm run [s] (median) | cold / warm | kernels compiled |")
        print("|---|---|---|---|---|")
        for backend in args.backends:
            cold, warm, kernels = [], [], 0
            for i in range(args.runs):
                cache = tmp / f"cache-{backend}-{i}"
                env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
                out = tmp / f"run-{backend}-{i}"
                before = 0
                if args.after_demo:
                    timed(vigraph + ["demo", "--out", str(tmp / f"demo-{backend}-{i}")], env)
                    before = len(list(cache.rglob("*.nbi")))
                cold.append(timed(vigraph + ["run", str(ds), "--backend", backend, "--out", str(out)], env))
                kernels = len(list(cache.rglob("*.nbi"))) - before
                warm.append(timed(vigraph + ["run", str(ds), "--backend", backend, "--out", str(out),
                                             "--overwrite"], env))
            c, w = statistics.median(cold), statistics.median(warm)
            print(f"| {backend} | {c:.2f} | {w:.2f} | {c / w:.2f}x | {kernels} |", flush=True)


if __name__ == "__main__":
    main()
