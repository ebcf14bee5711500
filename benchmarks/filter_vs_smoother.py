"""Filter versus smoother: imu-only (the dead-reckoning baseline), msckf, graph-msckf (both factor
sources), fixed-lag, isam2 and batch on the same replays, started from the same closed-form
InitResult.

1. Every EuRoC ground truth replayed (EuRoC calibration and noise, 0.5 px, 150 features per
   frame, seed 1) for ``--duration`` seconds: ATE (position+yaw on all poses), RPE, NEES
   (position+yaw on the FIRST pose: a filter's gauge), runtime per camera frame.
2. A Monte Carlo over ``--seeds`` simulation seeds on ``--mc-sequence``: run directories named
   <back-end>_seed<N>, compared with `vigraph compare` into ``--out`` (report.md, report.html).

    python benchmarks/filter_vs_smoother.py [--duration 30] [--seeds 5] [--sequences ...]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from vigraph.cli import main as vigraph_main
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.eval import metrics as M
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DOCS = Path(__file__).resolve().parents[1] / "docs"
BACKENDS = ["imu-only", "msckf", "graph-msckf-ekf", "graph-msckf", "fixed-lag", "isam2", "batch"]


def config(label: str, pixel_noise: float) -> RunConfig:
    values = {"init.pixel_noise": pixel_noise, "msckf.pixel_noise": pixel_noise,
              "smoother.pixel_noise": pixel_noise}
    if label in ("msckf", "imu-only"):
        values["backend"] = label
    elif label.startswith("graph-msckf"):
        values.update({"backend": "graph-msckf",
                       "graph_msckf.factors": "msckf" if label == "graph-msckf-ekf" else "smoother"})
    else:
        values.update({"backend": "smoother", "smoother.mode": label})
    return with_values(RunConfig(), values)


def one(ds, gt, label, pixel_noise, out_dir=None):
    r = run(ds, config(label, pixel_noise), out_dir)
    ev = evaluate(r.trajectory, gt, "posyaw")
    ev1 = evaluate(r.trajectory, gt, "posyaw", n_first=1)
    nees = {k: float(np.mean(v)) for k, v in (M.nees(ev1.est, ev1.gt) or {}).items()}  # mean over time
    m = ev.metrics
    rpe = [x["translation_pct"]["mean"] for x in m.get("rpe", [])]
    frames = len(r.trajectory.t_ns)
    return {"label": label, "distance": m["path_length_m"], "ate": m["ate"]["translation"]["rmse"],
            "ate_pct": m["ate_pct_of_distance"], "rot_deg": m["ate"].get("rotation_deg", {}).get("rmse"),
            "rpe_pct": float(np.mean(rpe)) if rpe else None,
            "nees_p": nees.get("position"), "nees_o": nees.get("orientation"),
            "ms_per_frame": r.summary["wall_time_s"]["backend_s"] / frames * 1e3,
            "rt": r.summary["realtime_factor"]}


def fmt(v, f="{:.4f}"):
    return "-" if v is None or not np.isfinite(v) else f.format(v)


def row(seq, x):
    return (f"| {seq} | {x['label']} | {x['distance']:.1f} | {x['ate']:.4f} | {x['ate_pct']:.4f} | "
            f"{fmt(x['rot_deg'], '{:.3f}')} | {fmt(x['rpe_pct'], '{:.3f}')} | {fmt(x['nees_p'], '{:.2f}')} | "
            f"{fmt(x['nees_o'], '{:.2f}')} | {x['ms_per_frame']:.1f} | {x['rt']:.1f} |")


HEADER = ["| sequence | back-end | distance [m] | ATE rmse [m] | ATE % dist | rot rmse [deg] | RPE mean [%] | "
          "NEES pos | NEES rot | backend ms / frame | real-time factor |", "|---|---|---|---|---|---|---|---|---|---|---|"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--sequences", nargs="*")
    ap.add_argument("--backends", nargs="*", default=BACKENDS)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--mc-sequence", default="V1_01_easy")
    ap.add_argument("--out", default=str(DOCS / "filter_vs_smoother"))
    args = ap.parse_args()
    files = sorted(f for f in (SHARED / "euroc" / "groundtruth").glob("*.txt") if "original" not in f.name)
    if args.sequences is not None:
        files = [f for f in files if f.stem in args.sequences]
    print(f"## Replays ({args.duration:g} s, seed 1)\n")
    print("\n".join(HEADER), flush=True)
    per_backend: dict[str, list] = {}
    for f in files:
        sim = simulate(f"replay:{f}", SimConfig(duration=args.duration), seed=1)
        with tempfile.TemporaryDirectory() as d:
            write_dataset(sim, Path(d) / "ds")
            ds = read_dataset(Path(d) / "ds")
            for label in args.backends:
                try:
                    x = one(ds, ds.ground_truth, label, sim.pixel_noise)
                except Exception as e:  # report, do not stop the table
                    print(f"| {f.stem} | {label} | failed: {str(e).splitlines()[0][:80]} |", flush=True)
                    continue
                per_backend.setdefault(label, []).append(x)
                print(row(f.stem, x), flush=True)
    if per_backend:
        print("\n## Means over the sequences\n")
        print("| back-end | sequences | ATE % dist | RPE mean [%] | NEES pos | NEES rot | backend ms / frame |")
        print("|---|---|---|---|---|---|---|")
        for label, xs in per_backend.items():
            mean = lambda k: float(np.mean([x[k] for x in xs if x[k] is not None]))  # noqa: E731
            print(f"| {label} | {len(xs)} | {mean('ate_pct'):.4f} | {mean('rpe_pct'):.3f} | {mean('nees_p'):.2f} | "
                  f"{mean('nees_o'):.2f} | {mean('ms_per_frame'):.1f} |")
    if args.seeds > 0:
        gt_file = SHARED / "euroc" / "groundtruth" / f"{args.mc_sequence}.txt"
        print(f"\n## Monte Carlo: {args.mc_sequence}, {args.seeds} seeds ({args.duration:g} s)\n")
        print("\n".join(HEADER), flush=True)
        with tempfile.TemporaryDirectory() as d:
            runs = []
            gt_path = None
            for s in range(args.seeds):
                sim = simulate(f"replay:{gt_file}", SimConfig(duration=args.duration), seed=100 + s)
                ds_dir = Path(d) / f"ds{s}"
                write_dataset(sim, ds_dir)
                ds = read_dataset(ds_dir)
                gt_path = gt_path or ds_dir  # the replayed trajectory is the same for every seed
                for label in args.backends:
                    out = Path(d) / "runs" / f"{label}_seed{s}"
                    x = one(ds, ds.ground_truth, label, sim.pixel_noise, out)
                    runs.append(str(out))
                    print(row(f"seed {100 + s}", x), flush=True)
            vigraph_main(["compare", *runs, "--gt", str(gt_path), "--out", args.out])


if __name__ == "__main__":
    main()
