"""Intrinsics online (issue 45, docs/camera_model.md "Intrinsics online"): a simulated recording
run with cam0's calibration given wrong - fx 1% too long, fy 1% too short, cx +3 px, cy -3 px -
and ``camera.estimate_intrinsics``, against the run with the true calibration and with the wrong
one as given. Per run: ATE (posyaw) of each, the recovered intrinsics' errors (fx, fy [%], cx, cy
[px]) and, for the MSCKF, its mean NEES of position and orientation (first-pose alignment, the
filter's gauge) with the two-sided 95% bounds over the runs.

    python benchmarks/intrinsics.py [--scenarios msckf-circle replay:V1_03_difficult] [--seeds 5 6 7]
        [--duration 30] [--backends msckf smoother] [--readout]

``--readout``: instead, a rolling shutter (30 us a row, a 14.4 ms readout) given 30% long and
``camera.estimate_readout``: the readout recovered and the ATE of the three runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from stereo import scenario_of
from vigraph.camera import intrinsics_vector
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.eval import metrics as M
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

# the wrong calibration: [fx, fy] scaled, [cx, cy] moved [px]
SCALE = (1.01, 0.99)
SHIFT = (3.0, -3.0)


def wrong(cam):
    return dataclasses.replace(cam, fx=cam.fx * SCALE[0], fy=cam.fy * SCALE[1], cx=cam.cx + SHIFT[0],
                               cy=cam.cy + SHIFT[1])


def one(ds, gt, backend: str, estimate: bool, key: str = "camera.estimate_intrinsics") -> dict:
    r = run(ds, with_values(RunConfig(), {"backend": backend, key: estimate}))
    ev = evaluate(r.trajectory, gt, "posyaw")
    out = {"ate": ev.metrics["ate"]["translation"]["rmse"], "summary": r.summary}
    if backend == "msckf":
        first = evaluate(r.trajectory, gt, "posyaw", n_first=1)
        n = M.nees(first.est, first.gt)
        out["nees"] = (float(np.nanmean(n["position"])), float(np.nanmean(n["orientation"])))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="*", default=["msckf-circle", "replay:V1_03_difficult"])
    ap.add_argument("--seeds", nargs="*", type=int, default=[5, 6, 7])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--backends", nargs="*", default=["msckf", "smoother"])
    ap.add_argument("--readout", action="store_true", help="the readout given 30%% long, estimated")
    args = ap.parse_args()
    if args.readout:
        return readout(args)
    root = Path(tempfile.mkdtemp(prefix="intrinsics-bench-"))
    print("| data | seed | back-end | ATE true / wrong / wrong + estimated [m] | estimated / true | "
          "fx, fy error [%] | cx, cy error [px] | NEES position / orientation |")
    print("|---|---|---|---|---|---|---|---|")
    ratios, nees = [], []
    for sc in args.scenarios:
        for seed in args.seeds:
            d = root / f"{sc.replace(':', '_')}_{seed}"
            res = simulate(scenario_of(sc), SimConfig(duration=args.duration), seed=seed)
            write_dataset(res, d)
            ds = read_dataset(d, warn=False)
            bad = dataclasses.replace(ds, camera=wrong(ds.camera))
            truth = intrinsics_vector(ds.camera)
            for backend in args.backends:
                t, w, e = one(ds, res.ground_truth, backend, False), one(bad, res.ground_truth, backend, False), \
                    one(bad, res.ground_truth, backend, True)
                found = np.array(e["summary"]["intrinsics_pass"]["cameras"][0]["value"])
                err = found - truth
                ratios.append(e["ate"] / t["ate"])
                nees_txt = ""
                if "nees" in e:
                    nees.append(e["nees"])
                    nees_txt = f"{e['nees'][0]:.2f} / {e['nees'][1]:.2f}"
                print(f"| {sc} | {seed} | {backend} | {t['ate']:.4f} / {w['ate']:.4f} / {e['ate']:.4f} | "
                      f"{ratios[-1]:.2f}x | {100 * err[0] / truth[0]:+.3f}, {100 * err[1] / truth[1]:+.3f} | "
                      f"{err[2]:+.2f}, {err[3]:+.2f} | {nees_txt} |", flush=True)
    print(f"\nestimated / true-calibration ATE: median {np.median(ratios):.2f}x, worst {max(ratios):.2f}x "
          f"over {len(ratios)} runs")
    if nees:
        n = len(nees)
        lo, hi = chi2.ppf(0.025, 3 * n) / n, chi2.ppf(0.975, 3 * n) / n
        p, o = np.mean(nees, axis=0)
        print(f"MSCKF mean NEES over {n} runs: position {p:.2f}, orientation {o:.2f} (95% bounds [{lo:.2f}, {hi:.2f}])")


def readout(args) -> None:
    print("| data | seed | back-end | ATE true / wrong / wrong + estimated [m] | estimated / true | readout found "
          "[ms] (true) | error [%] | sigma [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    errs, ratios = [], []
    root = Path(tempfile.mkdtemp(prefix="readout-bench-"))
    for sc in args.scenarios:
        for seed in args.seeds:
            d = root / f"{sc.replace(':', '_')}_{seed}"
            res = simulate(scenario_of(sc), with_values(SimConfig(duration=args.duration), {"camera.line_delay_us": 30.0}),
                           seed=seed)
            write_dataset(res, d)
            ds = read_dataset(d, warn=False)
            true = ds.camera.readout_s
            bad = dataclasses.replace(ds, camera=dataclasses.replace(ds.camera, readout_s=1.3 * true))
            for backend in args.backends:
                key = "camera.estimate_readout"
                t, w, e = (one(ds, res.ground_truth, backend, False, key), one(bad, res.ground_truth, backend, False, key),
                           one(bad, res.ground_truth, backend, True, key))
                found = e["summary"]["estimated_calibration"]["cam0"]["readout_s"]
                errs.append(100 * (found["value"] - true) / true)
                ratios.append(e["ate"] / t["ate"])
                print(f"| {sc} | {seed} | {backend} | {t['ate']:.4f} / {w['ate']:.4f} / {e['ate']:.4f} | {ratios[-1]:.2f}x | "
                      f"{1e3 * found['value']:.3f} ({1e3 * true:.3f}) | {errs[-1]:+.2f} | {1e3 * found['sigma']:.3f} |",
                      flush=True)
    print(f"\nreadout error: worst {max(np.abs(errs)):.2f}%; estimated / true-readout ATE median {np.median(ratios):.2f}x, "
          f"worst {max(ratios):.2f}x over {len(ratios)} runs")


if __name__ == "__main__":
    main()
