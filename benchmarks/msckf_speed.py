"""MSCKF speed: where a frame's time goes, and the update's cost against the number of features.

1. A replay of an EuRoC ground truth (20 Hz camera, 200 Hz IMU, 150 features per frame,
   N_max = 30): the filter's wall time per frame split into propagation, augmentation and
   bookkeeping, and the update; the real-time factor (data seconds per filter second).
2. With the window full (N_max clones), one update with the first T of the live tracks, for
   growing T (the chi-square gate, compression and Kalman update included): time per update
   and per feature. The cost is linear in the features up to the compression, after which the
   Kalman update's size is bounded by the clones (6 N_max rows).

    python benchmarks/msckf_speed.py [--sequence V1_01_easy] [--duration 30]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from vigraph.backends.msckf import filter as F
from vigraph.backends.seed import seed_from_init
from vigraph.camera import undistort_points
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.frontends.sim import simulate
from vigraph.init import first_initialization

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


class Timed(F.Msckf):
    """The filter with wall-clock accounting per stage."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.clock = {"propagate": 0.0, "update": 0.0}

    def propagate(self, t1):
        s = time.perf_counter()
        super().propagate(t1)
        self.clock["propagate"] += time.perf_counter() - s

    def update(self, ids, extra=None):
        s = time.perf_counter()
        super().update(ids, extra)
        self.clock["update"] += time.perf_counter() - s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequence", default="V1_01_easy")
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    sim = simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / (args.sequence + '.txt')}",
                   SimConfig(duration=args.duration), seed=1)
    cfg = with_values(RunConfig(), {"backend": "msckf", "init.pixel_noise": sim.pixel_noise,
                                    "msckf.pixel_noise": sim.pixel_noise})
    search = first_initialization(sim.imu, sim.tracks, sim.camera, sim.imu_noise, cfg.init, 0,
                                  sim.tracks.n_frames - 1, cfg.init_search_s, cfg.gravity)
    seed, f0 = seed_from_init(search.result), search.frame
    tr = sim.tracks
    with threadpool_limits(1, user_api="blas"):
        # 1. per-frame split
        f = Timed(sim.imu, sim.imu_noise, sim.camera, cfg.gravity, cfg.msckf)
        f.start(seed)
        start = time.perf_counter()
        z_all = undistort_points(sim.camera, tr.uv)  # as run_msckf: once, in one batch
        ids, uv = tr.at_frame(f0)
        f.augment()
        a = int(np.searchsorted(tr.frame_idx, f0))
        f.observe(ids, uv, z_all[a:a + len(ids)])
        frames = range(f0 + 1, tr.n_frames)
        full = None
        for fr in frames:
            ids, uv = tr.at_frame(fr)
            a = int(np.searchsorted(tr.frame_idx, fr))
            f.process_frame(int(tr.frame_t_ns[fr]), ids, uv, z_all[a:a + len(ids)])
            if full is None and len(f.clones) == cfg.msckf.n_max:
                c = time.perf_counter()
                full = copy.deepcopy(f)
                full_copy_s = time.perf_counter() - c
        total = time.perf_counter() - start
        if full is None:
            raise SystemExit("the window never filled: use a longer --duration")
        total -= full_copy_s
        n = len(frames)
        other = total - f.clock["propagate"] - f.clock["update"]
        print(f"{args.sequence}, {args.duration:g} s replay, {n} frames, "
              f"{np.mean(tr.features_per_frame()):.0f} features per frame, N_max {cfg.msckf.n_max}\n")
        print("| stage | total [s] | per frame [ms] | share |")
        print("|---|---|---|---|")
        for name, v in (("propagation", f.clock["propagate"]), ("update", f.clock["update"]),
                        ("augmentation, bookkeeping, undistortion", other)):
            print(f"| {name} | {v:.2f} | {v / n * 1e3:.2f} | {v / total:.0%} |")
        print(f"| **all** | {total:.2f} | {total / n * 1e3:.2f} | real-time factor {n / 20.0 / total:.1f} |")
        # 2. update cost against the number of features (window full)
        print("\n| features in the update | observations | update [ms] | per feature [ms] |")
        print("|---|---|---|---|")
        live = sorted(full.tracks, key=lambda t: -len(full.tracks[t]))
        live = [t for t in live if len(full.tracks[t]) >= 3]
        for T in (5, 10, 20, 40, 80, 160):
            if T > len(live):
                break
            best = np.inf
            for _ in range(3):
                g = copy.deepcopy(full)
                g.cfg = dataclasses.replace(g.cfg, max_features_per_update=0)
                s = time.perf_counter()
                g.update(live[:T])
                best = min(best, time.perf_counter() - s)
            n_obs = sum(len(full.tracks[t]) for t in live[:T])
            print(f"| {T} | {n_obs} | {best * 1e3:.1f} | {best * 1e3 / T:.2f} |")


if __name__ == "__main__":
    main()
