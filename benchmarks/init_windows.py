"""Cost per window of the closed-form initialisation as a run meets it (issue 24, item 4).

Every window of the first ``--windows`` the run's default InitConfig would try, solved with
try_initialize (all stages: preintegration, linear solve, gyro bias, refinement, covariance,
and the RANSAC when the window is not clean), on clean simulated EuRoC replays (the
simulator's default noise, 0.5 px) and, with ``--dataset``, on a recorded dataset with its
tracks (e.g. the real slice tracked once by ``vigraph track``). Prints the median and 90th
percentile wall time per window, the stage medians and the verdicts.

    python benchmarks/init_windows.py [--sequences MH_03_medium V1_01_easy] [--windows 20] [--seed 1] [--set KEY=VALUE]
        [--dataset DS [--tracks tracks.csv] --calib camchain.yaml --imu-calib imu.yaml]

(the real slice: ``vigraph track ../shared/data/real_handheld/dmvio_room_70-90s --out T`` once,
then ``--dataset ../shared/data/real_handheld/dmvio_room_70-90s --tracks T/tracks.csv``; the
IMU noise is the one a run uses, imu.noise auto.)
"""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np

from vigraph.config import RunConfig, SimConfig, apply_overrides
from vigraph.frontends.sim import simulate
from vigraph.init.driver import run_windows, window_starts
from vigraph.io.dataset import read_dataset
from vigraph.io.tracks import read_tracks
from vigraph.pipeline import noise_of_run

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
STAGES = ("preintegration", "solve", "gyro_bias", "refine", "covariance")


def measure(name: str, imu, tracks, camera, noise, n_windows: int) -> None:
    cfg = RunConfig().init
    starts = window_starts(tracks.n_frames, cfg)[:n_windows]
    next(run_windows(imu, tracks, camera, noise, cfg, starts[:1]))  # compile / warm the caches
    walls, stages, verdicts = [], {k: [] for k in STAGES}, Counter()
    for s in starts:
        t = time.perf_counter()
        r = next(run_windows(imu, tracks, camera, noise, cfg, [s]))
        walls.append(time.perf_counter() - t)
        verdicts[r.status] += 1
        for k in STAGES:
            if k in r.timings_ms:
                stages[k].append(r.timings_ms[k])
    w = 1e3 * np.array(walls)
    st = " | ".join(f"{np.median(stages[k]):.0f}" if stages[k] else "-" for k in STAGES)
    print(f"| {name} | {len(w)} | {np.median(w):.0f} | {np.percentile(w, 90):.0f} | {st} | "
          f"{', '.join(f'{k} x{v}' for k, v in verdicts.most_common())} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", nargs="*", default=["MH_03_medium", "V1_01_easy", "V2_02_medium"])
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1, help="the replays' simulation seed (default 1)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a SimConfig key of the replays, e.g. camera.outlier_rate=0.05 (repeatable)")
    ap.add_argument("--dataset", help="a recorded dataset with cam0/tracks.csv (or --tracks)")
    ap.add_argument("--tracks", help="the dataset's tracks (vigraph track's tracks.csv)")
    ap.add_argument("--calib")
    ap.add_argument("--imu-calib")
    args = ap.parse_args()
    print("| data | windows | median per window [ms] | p90 [ms] | " + " | ".join(f"{k} [ms]" for k in STAGES)
          + " | verdicts |")
    print("|---|---|---|---|" + "---|" * len(STAGES) + "---|")
    for seq in args.sequences:
        gt = SHARED / "euroc" / "groundtruth" / f"{seq}.txt"
        res = simulate(f"replay:{gt}", apply_overrides(SimConfig(duration=30), args.set), seed=args.seed)
        label = f"{seq} (simulated tracks{', ' + ', '.join(args.set) if args.set else ''})"
        measure(label, res.imu, res.tracks, res.camera, res.imu_noise, args.windows)
    if args.dataset:
        ds = read_dataset(args.dataset, calib=args.calib, imu_calib=args.imu_calib, warn=False)
        tracks = read_tracks(args.tracks) if args.tracks else ds.tracks
        if tracks is None:
            raise SystemExit(f"{args.dataset}: no cam0/tracks.csv (run vigraph track first, give --tracks)")
        ds = noise_of_run(ds, RunConfig())[0]
        measure(Path(args.dataset).name, ds.imu, tracks, ds.camera, ds.imu_noise, args.windows)


if __name__ == "__main__":
    main()
