"""Unsynchronised clocks: a simulated camera-IMU offset recovered by the initialisation's
search, the MSCKF's state and the smoother (preintegrated at the initialisation's estimate),
and the ATE against the synchronised run.

EuRoC replays (``--duration`` s, EuRoC noise, 0.5 px, seeds ``--seeds``) simulated twice: synchronised,
and with the camera clock ``--offset-ms`` behind the IMU's (t_imu = t_cam + offset). The
synchronised data run as they are; the offset data with `camera.estimate_time_offset=true`.

``--default``: the DEFAULT configuration (the offset estimated unless camera.time_offset_s fixes
it) against the offset fixed at 0, on both: the synchronised replay's default run within 5% of
the fixed one, the offset replay's default run within 1.2x of the synchronised one; and the
cost in time (initialisation + offset refinement + back-end).

    python benchmarks/time_offset.py [--duration 30] [--offset-ms 15] [--sequences ...] [--default]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from vigraph.config import SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

from filter_vs_smoother import config  # noqa: E402  (the benchmarks' shared back-end labels)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--offset-ms", type=float, default=15.0)
    ap.add_argument("--sequences", nargs="*", default=["V2_02_medium", "MH_03_medium", "V1_01_easy"])
    ap.add_argument("--backends", nargs="*", default=["msckf", "isam2", "batch"])
    ap.add_argument("--seeds", nargs="*", type=int, default=[1], help="noise seeds (each sequence once per seed)")
    ap.add_argument("--default", action="store_true", help="the default configuration against the offset fixed")
    args = ap.parse_args()
    if args.default:
        return default_against_fixed(args)
    ratios: dict[str, list] = {}
    print("| sequence | back-end | offset by init [ms] | total [ms] | error [ms] | ATE synchronised [m] "
          "| ATE with offset [m] | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for seq, seed in [(q, s) for q in args.sequences for s in args.seeds]:
        gt = SHARED / "euroc" / "groundtruth" / f"{seq}.txt"
        if len(args.seeds) > 1:
            seq = f"{seq} seed {seed}"
        with tempfile.TemporaryDirectory() as d:
            data = replay_pair(gt, seed, args, Path(d))
            for label in args.backends:
                out = {}
                for name in ("sync", "offset"):
                    sim, ds = data[name]
                    rc = with_values(config(label, sim.pixel_noise), {"camera.estimate_time_offset": name == "offset"})
                    try:
                        r = run(ds, rc)
                    except Exception as e:  # report, do not stop the table
                        out[name] = (str(e).splitlines()[0][:60], None)
                        continue
                    ate = evaluate(r.trajectory, sim.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]
                    out[name] = (ate, r.summary["time_offset_s"])
                (a0, _), (a1, off) = out["sync"], out["offset"]
                if off is None or not isinstance(a0, float):
                    print(f"| {seq} | {label} | failed: {a1 if off is None else a0} ||||||")
                    continue
                init_ms = 1e3 * (off["estimated_by_init"] or 0.0)
                total_ms = 1e3 * off["total"]
                print(f"| {seq} | {label} | {init_ms:.2f} | {total_ms:.2f} | {total_ms - args.offset_ms:+.2f} | "
                      f"{a0:.4f} | {a1:.4f} | {a1 / a0:.2f} |", flush=True)
                ratios.setdefault(label, []).append((a0, a1, total_ms - args.offset_ms))
    print("\n| back-end | runs | mean ATE synchronised [m] | mean ATE with offset [m] | ratio of means | "
          "largest offset error [ms] |")
    print("|---|---|---|---|---|---|")
    for label, xs in ratios.items():
        a0, a1, e = (np.array(v) for v in zip(*xs))
        print(f"| {label} | {len(xs)} | {a0.mean():.4f} | {a1.mean():.4f} | {a1.mean() / a0.mean():.2f} | "
              f"{np.abs(e).max():.2f} |")


def replay_pair(gt: Path, seed: int, args, d: Path) -> dict:
    """{"sync": (sim, dataset), "offset": (sim, dataset)}: the replay of ``gt`` simulated with
    the same noise synchronised and with the camera ``args.offset_ms`` behind, written to ``d``."""
    data = {}
    for name, off in (("sync", 0.0), ("offset", args.offset_ms * 1e-3)):
        sim = simulate(f"replay:{gt}", with_values(SimConfig(duration=args.duration),
                                                   {"camera.time_offset_s": off}), seed=seed)
        write_dataset(sim, d / name)
        data[name] = (sim, read_dataset(d / name, warn=False))
    return data


def _stage_s(r) -> float:
    w = r.summary["wall_time_s"]
    return sum(w.get(k, 0.0) for k in ("init_s", "offset_refinement_s", "backend_s"))


def default_against_fixed(args) -> None:
    """The default run (offset estimated) and the run with the offset fixed at 0, on the
    synchronised and the offset replay of each sequence."""
    print("| sequence | back-end | sync, fixed at 0 [m] | sync, default [m] | ratio | offset, default [m] | "
          "ratio to sync fixed | offset found [ms] | time fixed / default [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    means: dict[str, list] = {}
    for seq, seed in [(q, s) for q in args.sequences for s in args.seeds]:
        gt = SHARED / "euroc" / "groundtruth" / f"{seq}.txt"
        with tempfile.TemporaryDirectory() as d:
            data = replay_pair(gt, seed, args, Path(d))
            for label in args.backends:
                res = {}
                for name, fixed in (("sync", True), ("sync", False), ("offset", False)):
                    sim, ds = data[name]
                    rc = config(label, sim.pixel_noise)
                    if fixed:
                        rc = with_values(rc, {"camera.time_offset_s": 0.0})
                    try:
                        r = run(ds, rc)
                    except Exception as e:  # report, do not stop the table
                        res[(name, fixed)] = (None, str(e).splitlines()[0][:60], None, None)
                        continue
                    ate = evaluate(r.trajectory, sim.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]
                    res[(name, fixed)] = (ate, None, r.summary["time_offset_s"]["total"], _stage_s(r))
                a, b, c = res[("sync", True)], res[("sync", False)], res[("offset", False)]
                if a[0] is None or b[0] is None or c[0] is None:
                    print(f"| {seq} | {label} | failed: {a[1] or b[1] or c[1]} ||||||||", flush=True)
                    continue
                means.setdefault(label, []).append((a[0], b[0], c[0]))
                print(f"| {seq} seed {seed} | {label} | {a[0]:.4f} | {b[0]:.4f} | {b[0] / a[0]:.3f} | {c[0]:.4f} | "
                      f"{c[0] / a[0]:.2f} | {1e3 * c[2]:.2f} | {a[3]:.1f} / {b[3]:.1f} |", flush=True)
    print("\n| back-end | runs | mean ATE sync, fixed [m] | mean ATE sync, default [m] | ratio of means "
          "| mean ATE offset, default [m] | ratio of means |")
    print("|---|---|---|---|---|---|---|")
    for label, rows in means.items():
        a, b, c = np.mean(rows, axis=0)
        print(f"| {label} | {len(rows)} | {a:.4f} | {b:.4f} | {b / a:.3f} | {c:.4f} | {c / a:.2f} |")


if __name__ == "__main__":
    main()
