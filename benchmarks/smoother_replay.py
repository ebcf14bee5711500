"""Smoother (and MSCKF: --modes msckf msckf-fej) on replayed EuRoC trajectories: ATE after position+yaw alignment per sequence and
mode, real-time factor, and the effect of the closed-form seeding.

For each EuRoC ground truth (../shared/data/euroc/groundtruth): a replay simulation (EuRoC
cam0/imu0 calibration and noise, 0.5 px, 150 features per frame) of ``--duration`` seconds;
`vigraph run` with the smoother in isam2, fixed-lag and batch mode; and isam2 seeded with a
naive seed (identity rotation, zero velocity and biases, loose priors) instead of the closed form.

    python benchmarks/smoother_replay.py [--duration 60] [--sequences V2_01_easy ...] [--modes ...]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
MODES = ["isam2", "fixed-lag", "batch", "isam2-naive-seed"]
FILTERS = ["msckf", "msckf-fej"]  # --modes msckf msckf-fej: the MSCKF on the same data


def one(ds, gt, mode):
    values = {"init.pixel_noise": 0.5, "smoother.pixel_noise": 0.5, "msckf.pixel_noise": 0.5}
    if mode in FILTERS:
        values.update({"backend": "msckf", "msckf.fej": mode == "msckf-fej"})
    else:
        values.update({"smoother.mode": "isam2" if mode == "isam2-naive-seed" else mode,
                       "smoother.use_init_priors": mode != "isam2-naive-seed"})
    cfg = with_values(RunConfig(), values)
    try:
        r = run(ds, cfg)
    except Exception as e:  # report, do not stop the table
        return None, str(e).splitlines()[0][:80]
    ev = evaluate(r.trajectory, gt, "posyaw")
    return (r, ev), ""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequences", nargs="*")
    ap.add_argument("--modes", nargs="*", default=MODES)
    ap.add_argument("--noise-free", action="store_true")
    args = ap.parse_args()
    files = sorted(f for f in (SHARED / "euroc" / "groundtruth").glob("*.txt") if "original" not in f.name)
    if args.sequences:
        files = [f for f in files if f.stem in args.sequences]
    print("| sequence | mode | distance [m] | ATE rmse [m] | ATE % of distance | keyframes | "
          "backend time [s] | real-time factor | update median / p95 [ms] | failures recovered |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for f in files:
        sim = simulate(f"replay:{f}", SimConfig(duration=args.duration, noise=not args.noise_free), seed=1)
        with tempfile.TemporaryDirectory() as d:
            write_dataset(sim, Path(d) / "ds")
            ds = read_dataset(Path(d) / "ds")
            for mode in args.modes:
                out, err = one(ds, ds.ground_truth, mode)
                if out is None:
                    print(f"| {f.stem} | {mode} | - | failed: {err} | | | | | | |", flush=True)
                    continue
                r, ev = out
                m, s = ev.metrics, r.summary
                bs = s["backend_stats"]
                med, p95 = bs.get("update_ms_median") or float("nan"), bs.get("update_ms_p95") or float("nan")
                print(f"| {f.stem} | {mode} | {m['path_length_m']:.1f} | {m['ate']['translation']['rmse']:.4f} | "
                      f"{m['ate_pct_of_distance']:.4f} | {bs.get('keyframes', '-')} | {s['wall_time_s']['backend_s']:.1f} | "
                      f"{s['realtime_factor']:.1f} | {med:.1f} / {p95:.1f} | {s['failures_recovered']} |", flush=True)


if __name__ == "__main__":
    main()
