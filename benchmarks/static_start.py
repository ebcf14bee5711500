"""Starts at rest: every back-end on replays that stand still first, with the static
initialisation (init.standstill, the default) and without it (the closed form waits for the
motion).

EuRoC ground truths replayed for ``--duration`` seconds after ``--rest`` seconds at rest and a
2 s ramp into the motion (replay.rest_s; EuRoC calibration and noise, 0.5 px, seeds 1..``--seeds``). Per
back-end: the share of the camera frames the trajectory covers, ATE (position+yaw on all poses
it has; % of the distance of the whole sequence), where the initialisation was found; for the
run from rest also its ATE on the poses the run from the motion has ("common poses": the same
frames, aligned on their own; the first seconds of slow motion without parallax are the
hardest poses, and only the run from rest has them).

    python benchmarks/static_start.py [--duration 30] [--rest 3] [--sequences ...]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from vigraph.config import SimConfig, apply_overrides, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

from filter_vs_smoother import config  # noqa: E402  (the benchmarks' shared back-end labels)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
BACKENDS = ["imu-only", "msckf", "graph-msckf", "fixed-lag", "isam2", "batch"]
SEQUENCES = ["MH_01_easy", "MH_03_medium", "MH_05_difficult", "V1_01_easy", "V2_02_medium"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rest", type=float, default=3.0)
    ap.add_argument("--sequences", nargs="*", default=SEQUENCES)
    ap.add_argument("--backends", nargs="*", default=BACKENDS)
    ap.add_argument("--seeds", type=int, default=1, help="noise seeds per sequence (1, 2, ...)")
    args = ap.parse_args()
    print("| sequence | back-end | start | frames covered | ATE [m] | ATE % dist | ATE common poses [m] | init at [s] |")
    print("|---|---|---|---|---|---|---|---|")
    summary: dict = {}
    for seq, seed in [(q, s) for q in args.sequences for s in range(1, args.seeds + 1)]:
        cfg = apply_overrides(SimConfig(duration=args.duration), [f"replay.rest_s={args.rest}"])
        sim = simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / (seq + '.txt')}", cfg, seed=seed)
        if args.seeds > 1:
            seq = f"{seq.split(' ')[0]} seed {seed}"
        with tempfile.TemporaryDirectory() as d:
            write_dataset(sim, Path(d) / "ds")
            ds = read_dataset(Path(d) / "ds")
            n = ds.tracks.n_frames
            for label in args.backends:
                runs = {}
                for standstill in (False, True):
                    rc = with_values(config(label, sim.pixel_noise), {"init.standstill": standstill})
                    start = "at rest" if standstill else "at the motion"
                    try:
                        r = run(ds, rc)
                    except Exception as e:  # report, do not stop the table
                        print(f"| {seq} | {label} | {start} | failed: {str(e).splitlines()[0][:80]} | | | | |")
                        continue
                    runs[standstill] = r.trajectory
                    m = evaluate(r.trajectory, sim.ground_truth, "posyaw").metrics
                    common = "-"
                    if standstill and False in runs:
                        tr = r.trajectory
                        sub = tr.select(tr.t_ns >= runs[False].t_ns[0])
                        c = evaluate(sub, sim.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]
                        common = f"{c:.4f}"
                        summary.setdefault((label, "at rest, common poses"), []).append((cover_of(sub, n), 100 * c / _distance(sim)))
                    cover = 100 * r.summary["frames_processed"] / n
                    t_init = (r.init.t0_ns - ds.tracks.frame_t_ns[0]) * 1e-9
                    pct = 100 * m["ate"]["translation"]["rmse"] / _distance(sim)
                    summary.setdefault((label, start), []).append((cover, pct))
                    print(f"| {seq} | {label} | {start} | {cover:.1f}% | {m['ate']['translation']['rmse']:.4f} | "
                          f"{pct:.4f} | {common} | {t_init:.2f} |", flush=True)
    print("\n| back-end | start | runs | frames covered (min) | ATE % dist (mean) | ATE % dist (median) |")
    print("|---|---|---|---|---|---|")
    for (label, start), xs in summary.items():
        pct = [p for _, p in xs]
        print(f"| {label} | {start} | {len(xs)} | {min(c for c, _ in xs):.1f}% | "
              f"{sum(pct) / len(pct):.4f} | {sorted(pct)[len(pct) // 2]:.4f} |")


def cover_of(tr, n: int) -> float:
    """Share [%] of the n camera frames the trajectory tr has."""
    return 100 * len(tr.t_ns) / n


def _distance(sim) -> float:
    """Path length [m] of the whole simulated sequence."""
    import numpy as np
    return float(np.sum(np.linalg.norm(np.diff(sim.ground_truth.p_W, axis=0), axis=1)))


if __name__ == "__main__":
    main()
