"""A slow, weakly exciting start, mono against stereo (issue 45, docs/stereo.md): a rendered-free
replay of a EuRoC ground truth from ``--t0`` whose first ``--slow`` seconds are played at
``--rate`` times the speed (replay.slow_s / slow_rate: accelerations scale by rate^2), on a
simulated rig of two cameras 11 cm apart, run on cam0 alone and on cam0 + cam1 through the
pipeline. Per run: where the estimate starts (summary.json ``init_at_s``, seconds into the
data), the windows tried, ATE (posyaw) over what was estimated and the real-time factor.

    python benchmarks/stereo_start.py [--sequences MH_04_difficult V1_03_difficult V2_03_difficult]
        [--seeds 5 6] [--backends smoother msckf] [--duration 20] [--slow 10] [--rate 0.3] [--t0 10]

(the shared EuRoC ground truth, ../shared/data/euroc/groundtruth.)
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from stereo import SHARED
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_ground_truth
from vigraph.pipeline import run


def one(d: Path, cameras: list[str], backend: str) -> dict:
    t = time.perf_counter()
    r = run(d, with_values(RunConfig(), {"cameras": cameras, "backend": backend}))
    wall = time.perf_counter() - t
    m = evaluate(r.trajectory, read_ground_truth(d), "posyaw").metrics
    return {"at": r.summary["init_at_s"], "tried": r.summary["init_windows_tried"],
            "ate": m["ate"]["translation"]["rmse"], "rt": r.summary["sequence_s"] / wall}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", nargs="*", default=["MH_04_difficult", "V1_03_difficult", "V2_03_difficult"])
    ap.add_argument("--seeds", nargs="*", type=int, default=[5, 6])
    ap.add_argument("--backends", nargs="*", default=["smoother", "msckf"])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--slow", type=float, default=10.0, help="seconds played slowed (replay.slow_s)")
    ap.add_argument("--rate", type=float, default=0.3, help="their speed (replay.slow_rate)")
    ap.add_argument("--t0", type=float, default=10.0, help="where in the ground truth the replay starts [s]")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="stereo-start-"))
    print("| sequence | seed | back-end | estimated from mono / stereo [s] | windows tried mono / stereo | "
          "ATE mono / stereo [m] | real time mono / stereo [x] |")
    print("|---|---|---|---|---|---|---|")
    starts = []
    for seq in args.sequences:
        for seed in args.seeds:
            cfg = with_values(SimConfig(duration=args.duration), {
                "camera.cameras": 2, "replay.t0": args.t0, "replay.slow_s": args.slow, "replay.slow_rate": args.rate})
            d = root / f"{seq}_{seed}"
            write_dataset(simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / (seq + '.txt')}", cfg, seed=seed), d)
            for backend in args.backends:
                mono, stereo = one(d, ["cam0"], backend), one(d, ["cam0", "cam1"], backend)
                starts.append(stereo["at"])
                print(f"| {seq} | {seed} | {backend} | {mono['at']:.2f} / {stereo['at']:.2f} | {mono['tried']} / "
                      f"{stereo['tried']} | {mono['ate']:.4f} / {stereo['ate']:.4f} | {mono['rt']:.1f} / "
                      f"{stereo['rt']:.1f} |", flush=True)
    print(f"\nstereo estimates from: median {np.median(starts):.2f} s, latest {max(starts):.2f} s into the data "
          f"over {len(starts)} runs")


if __name__ == "__main__":
    main()
