"""MSCKF consistency on msckf-circle (the seed's section 4.1, Fig. 1): 20 Monte Carlo runs, the
average NEES of position and orientation against the two-sided 95% chi-square bounds (3 dof),
without first-estimates Jacobians, with them in the propagation, and in the measurement Jacobians too; errors with +-3 sigma like Fig. 1 into docs/.

The filter's gauge is its first pose (position and yaw fixed at the start), so the estimate is
aligned to the ground truth on the first pose only (position + yaw) before the NEES.

    python benchmarks/msckf_consistency.py [--runs 20] [--duration 20]

``--extrinsics``: instead, the filter with the camera-IMU extrinsics in its state (issue 25)
from a calibration 1 deg / 1 cm off, against the filter with the true extrinsics (printed, for
docs/camera_model.md; the docs' files are left as they are).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.eval import metrics as M
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.frontends.sim.calibrations import extrinsics_error, miscalibrated
from vigraph.geometry import so3_log
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

DOCS = Path(__file__).resolve().parents[1] / "docs"


# (label, msckf.fej, msckf.fej_measurement, msckf.max_slam)
VARIANTS = [("off", False, False, 0), ("propagation", True, False, 0), ("propagation + measurement", True, True, 0),
            ("off, hybrid (max_slam 20)", False, False, 20)]


def one(seed, fej, duration, fej_measurement=False, max_slam=0, extrinsics_off=None, **values):
    """One Monte Carlo run; ``extrinsics_off`` (deg, m): the calibration given that far off and the
    extrinsics estimated; ``values``: more configuration."""
    res = simulate("msckf-circle", SimConfig(duration=duration), seed=100 + seed)
    cfg = with_values(RunConfig(), {"backend": "msckf", "init.pixel_noise": res.pixel_noise,
                                    "msckf.pixel_noise": res.pixel_noise, "msckf.fej": fej,
                                    "msckf.fej_measurement": fej_measurement, "msckf.max_slam": max_slam,
                                    "camera.estimate_extrinsics": extrinsics_off is not None, **values})
    with tempfile.TemporaryDirectory() as d:
        write_dataset(res, Path(d) / "ds")
        ds = read_dataset(Path(d) / "ds", warn=False)
        if extrinsics_off is not None:
            ds = dataclasses.replace(ds, camera=miscalibrated(ds.camera, *extrinsics_off))
        r = run(ds, cfg)
    ev = evaluate(r.trajectory, res.ground_truth, "posyaw", n_first=1)
    n = M.nees(ev.est, ev.gt)
    return ev, n, r.summary


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--extrinsics", action="store_true", help="the extrinsics estimated (printed only)")
    args = ap.parse_args()
    if args.extrinsics:
        return extrinsics_consistency(args)
    lo, hi = chi2.ppf(0.025, 3 * args.runs) / args.runs, chi2.ppf(0.975, 3 * args.runs) / args.runs
    lines = ["| FEJ (and SLAM features) | runs | mean NEES position | mean NEES orientation | 95% bounds (3 dof, "
             f"{args.runs} runs) | ATE rmse [m] (median) | real-time factor (median) |", "|---|---|---|---|---|---|---|"]
    figs = {}
    for label, fej, fej_m, max_slam in VARIANTS:
        P, O, ates, rts = [], [], [], []
        for s in range(args.runs):
            ev, n, summ = one(s, fej, args.duration, fej_m, max_slam)
            P.append(n["position"])
            O.append(n["orientation"])
            ates.append(ev.metrics["ate"]["translation"]["rmse"])
            rts.append(summ["realtime_factor"])
            if s == 0 and not fej_m and not max_slam:
                figs[fej] = ev
        L = min(len(x) for x in P)
        mp = np.mean([x[:L] for x in P], axis=0)
        mo = np.mean([x[:L] for x in O], axis=0)
        lines.append(f"| {label} | {args.runs} | {mp.mean():.2f} | {mo.mean():.2f} | [{lo:.2f}, {hi:.2f}] | "
                     f"{np.median(ates):.4f} | {np.median(rts):.1f} |")
        print(lines[-1], flush=True)
    _fig(figs, DOCS / "msckf_consistency.png")
    text = ["# MSCKF consistency (msckf-circle, Monte Carlo)", "",
            f"`python benchmarks/msckf_consistency.py --runs {args.runs} --duration {args.duration:g}`; "
            "NEES averaged over runs and time, aligned on the first pose (the filter's gauge).", ""] + lines + [
            "", "![errors with 3-sigma bounds](msckf_consistency.png)", ""]
    (DOCS / "msckf_consistency.md").write_text("\n".join(text))
    print("\n".join(text))


def extrinsics_consistency(args):
    lo, hi = chi2.ppf(0.025, 3 * args.runs) / args.runs, chi2.ppf(0.975, 3 * args.runs) / args.runs
    print("| extrinsics | runs | mean NEES position | mean NEES orientation | 95% bounds | ATE rmse [m] (median) "
          "| extrinsics error [deg, mm] (median) |")
    print("|---|---|---|---|---|---|---|")
    for label, off, values in (("true, held", None, {}),
                               ("1 deg / 1 cm off, estimated (two passes, the default)", (1.0, 0.01), {}),
                               ("1 deg / 1 cm off, estimated, one pass", (1.0, 0.01), {"msckf.extrinsics_two_pass": False})):
        P, O, ates, errs = [], [], [], []
        for s in range(args.runs):
            ev, n, summ = one(s, False, args.duration, extrinsics_off=off, **values)
            P.append(n["position"])
            O.append(n["orientation"])
            ates.append(ev.metrics["ate"]["translation"]["rmse"])
            ext = summ["backend_stats"].get("extrinsics")
            if ext:
                true = simulate("msckf-circle", SimConfig(duration=1.0), seed=100 + s).camera.T_B_C
                ang, dist = extrinsics_error(np.array(ext["T_B_C"]), true)
                errs.append((ang, 1e3 * dist))
        L = min(len(x) for x in P)
        mp, mo = np.mean([x[:L] for x in P], axis=0), np.mean([x[:L] for x in O], axis=0)
        e = np.median(errs, axis=0) if errs else (np.nan, np.nan)
        print(f"| {label} | {args.runs} | {mp.mean():.2f} | {mo.mean():.2f} | [{lo:.2f}, {hi:.2f}] | "
              f"{np.median(ates):.4f} | {e[0]:.3f}, {e[1]:.1f} |", flush=True)


def _fig(figs, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    for col, (fej, ev) in enumerate(sorted(figs.items())):
        t = (ev.gt.t_ns - ev.gt.t_ns[0]) * 1e-9
        ep = ev.est.p_W - ev.gt.p_W
        sp = np.sqrt(np.diagonal(ev.est.cov[:, 3:6, 3:6], axis1=1, axis2=2))
        eo = so3_log(np.swapaxes(ev.est.R_W_B, 1, 2) @ ev.gt.R_W_B)
        so = np.sqrt(np.diagonal(ev.est.cov[:, 0:3, 0:3], axis1=1, axis2=2))
        for k, c in enumerate("xyz"):
            axes[0, col].plot(t, ep[:, k], color=f"C{k}", lw=0.8, label=f"{c} error")
            axes[0, col].plot(t, 3 * sp[:, k], color=f"C{k}", ls="--", lw=0.6)
            axes[0, col].plot(t, -3 * sp[:, k], color=f"C{k}", ls="--", lw=0.6)
            axes[1, col].plot(t, np.degrees(eo[:, k]), color=f"C{k}", lw=0.8)
            axes[1, col].plot(t, 3 * np.degrees(so[:, k]), color=f"C{k}", ls="--", lw=0.6)
            axes[1, col].plot(t, -3 * np.degrees(so[:, k]), color=f"C{k}", ls="--", lw=0.6)
        axes[0, col].set_title(f"FEJ {fej}: position error [m] and +-3 sigma")
        axes[1, col].set_title("orientation error [deg] (body frame) and +-3 sigma")
        axes[1, col].set_xlabel("time [s]")
        axes[0, col].legend(fontsize=7)
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
