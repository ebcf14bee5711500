"""Intrinsics online (issue 45, docs/camera_model.md "Intrinsics online"): a simulated recording
run with cam0's calibration given wrong - fx 1% too long, fy 1% too short, cx +3 px, cy -3 px -
and ``camera.estimate_intrinsics``, against the run with the true calibration and with the wrong
one as given. Per run: ATE (posyaw) of each, the recovered intrinsics' errors (fx, fy [%], cx, cy
[px]) and, for the MSCKF, its mean NEES of position and orientation (first-pose alignment, the
filter's gauge) with the two-sided 95% bounds over the runs.

    python benchmarks/intrinsics.py [--scenarios msckf-circle replay:V1_03_difficult] [--seeds 5 6 7]
        [--duration 30] [--backends msckf smoother]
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


def one(ds, gt, backend: str, estimate: bool) -> dict:
    r = run(ds, with_values(RunConfig(), {"backend": backend, "camera.estimate_intrinsics": estimate}))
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
    args = ap.parse_args()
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


if __name__ == "__main__":
    main()
