"""Reproduce the Monte Carlo of Martinelli RR-7530 section 8.1 / Fig. 9.

Error of the feature distance, the speed, roll and pitch of the closed form against n_obs, for
N_f in {1, 2}, mu_a in {0, 0.3} m/s^2 and the four noise settings (sigma_gyro, sigma_acc) =
(0.3 deg/s, 1 cm/s^2), (1, 3), (3, 10), (10, 30) per 100 Hz sample; a frame every 0.3 s with
1 deg bearing noise; gravity known (branches b / c); the pure closed form (no refinement,
no biases) as in the paper, every run counted (no guards).

    python benchmarks/closed_form_montecarlo.py [--runs 100] [--out docs]

Writes docs/closed_form_montecarlo.md (tables of the median errors) and
docs/closed_form_montecarlo.png (the figure), and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from vigraph.config import InitConfig, SimConfig, apply_overrides
from vigraph.frontends.sim import simulate
from vigraph.init import make_window, roll_pitch, try_initialize

NOISE = [(0.3, 1.0), (1.0, 3.0), (3.0, 10.0), (10.0, 30.0)]  # deg/s, cm/s^2 per sample
N_OBS = list(range(3, 11))
MIN_RUNS = 10  # a median needs this many solvable runs (set from --runs)
CFG = InitConfig(estimate_accel_bias=False, estimate_gyro_bias=False, use_bias_priors=False,
                 refine=False, min_accel_excitation=0.0, max_gravity_sigma_deg=1e9,
                 max_depth_rel_sigma=1e9, max_residual=1e9, max_cheirality_violations=1.0,
                 accel_bias_prior_sigma=1e-9, gyro_bias_prior_sigma=1e-9)


def one_run(seed: int, n_f: int, mu_a: float, sg: float, sa: float):
    """Errors per n_obs: dict n_obs -> (distance %, speed %, roll deg, pitch deg)."""
    sets = [f"seed_random.mu_a={mu_a}", "imu.rate_hz=100", f"imu.gyro_sigma={np.deg2rad(sg)}",
            f"imu.accel_sigma={sa / 100}", "imu.gyro_random_walk=0", "imu.accel_random_walk=0"]
    res = simulate("seed-random", apply_overrides(SimConfig(duration=3.2), sets), seed=seed)
    gt = res.ground_truth
    R0 = gt.R_W_B[0]
    g_true = R0.T @ np.array([0, 0, -res.gravity])
    roll_t, pitch_t = roll_pitch(g_true)
    speed_t = np.linalg.norm(gt.v_W[0])
    rng = np.random.default_rng(seed)
    out = {}
    cfg = InitConfig(**{**CFG.__dict__, "pixel_noise": res.pixel_noise})
    # features seen in every frame of the longest window, N_f of them at random
    full = make_window(res.tracks, res.camera, np.arange(max(N_OBS)), res.pixel_noise,
                       max(N_OBS), None)
    if full.n_features < n_f:
        return out
    chosen = np.sort(rng.choice(full.feature_ids, n_f, replace=False))
    for n_obs in N_OBS:
        win = make_window(res.tracks, res.camera, np.arange(n_obs), res.pixel_noise, n_obs, None)
        win = win.subset(np.isin(win.feature_ids, chosen))
        r = try_initialize(res.imu, win, res.imu_noise, cfg)
        if r.status not in ("ok", "ambiguous"):
            continue
        lm = res.world.landmarks[res.track_landmark[r.feature_ids]]
        d_true = np.linalg.norm((lm - gt.p_W[0]) @ R0, axis=1)
        d_est = np.linalg.norm(r.F0, axis=1)
        out[n_obs] = (100 * np.mean(np.abs(d_est - d_true) / d_true),
                      100 * abs(np.linalg.norm(r.v_B0) - speed_t) / speed_t,
                      np.degrees(abs(np.angle(np.exp(1j * (r.roll - roll_t))))),
                      np.degrees(abs(r.pitch - pitch_t)))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs"))
    ap.add_argument("--refine", action="store_true",
                    help="evaluate the refined solution (Gauss-Newton on the gravity sphere) too")
    ap.add_argument("--solver", choices=["lsq", "ratio"], default="lsq",
                    help="init.linear_solver: least squares, or the bias-free ratio solve")
    args = ap.parse_args()
    global CFG
    if args.refine:
        CFG = dataclasses.replace(CFG, refine=True)
    CFG = dataclasses.replace(CFG, linear_solver=args.solver)
    global MIN_RUNS
    MIN_RUNS = max(1, min(10, args.runs // 2))
    started = time.perf_counter()
    results = {}  # (n_f, mu_a, noise index) -> n_obs -> list of error tuples
    for n_f in (1, 2):
        for mu_a in (0.0, 0.3):
            for k, (sg, sa) in enumerate(NOISE):
                acc = {n: [] for n in N_OBS}
                for seed in range(args.runs):
                    for n, e in one_run(seed, n_f, mu_a, sg, sa).items():
                        acc[n].append(e)
                results[(n_f, mu_a, k)] = acc
                print(f"done N_f={n_f} mu_a={mu_a} noise={NOISE[k]} ({time.perf_counter() - started:.0f} s)",
                      flush=True)
    lines = ["# Closed-form Monte Carlo (RR-7530 section 8.1, Fig. 9)", "",
             f"`python benchmarks/closed_form_montecarlo.py --runs {args.runs} --solver {args.solver}` "
             f"({time.perf_counter() - started:.0f} s). Median over {args.runs} runs of the "
             "error of the feature distance [%], the speed [%], roll and pitch [deg] of the pure "
             "closed form (lsq, gravity known: branch b at the rank-deficient n_obs, c above; ratio: "
             "gravity free), against "
             "n_obs. Noise per 100 Hz sample (sigma_gyro deg/s, sigma_acc cm/s^2); a frame every "
             "0.3 s with 1 deg bearing noise. Blank: fewer than 10 (or half the) runs solvable (Theorem 1 "
             "needs n_obs >= 4 for N_f = 1).", ""]
    names = ["distance %", "speed %", "roll deg", "pitch deg"]
    for n_f in (1, 2):
        for mu_a in (0.0, 0.3):
            lines += [f"## N_f = {n_f}, mu_a = {mu_a} m/s^2", "",
                      "| noise (gyro, acc) | quantity | " + " | ".join(f"n_obs={n}" for n in N_OBS) + " |",
                      "|---|---|" + "---|" * len(N_OBS)]
            for k, noise in enumerate(NOISE):
                acc = results[(n_f, mu_a, k)]
                for q, name in enumerate(names):
                    cells = []
                    for n in N_OBS:
                        v = [e[q] for e in acc[n]]
                        cells.append(f"{np.median(v):.2f}" if len(v) >= MIN_RUNS else "")
                    lines.append(f"| {noise} | {name} | " + " | ".join(cells) + " |")
            lines.append("")
    # trend checks the paper states
    def med(n_f, mu_a, k, q, n):
        v = [e[q] for e in results[(n_f, mu_a, k)][n]]
        return np.median(v) if len(v) >= MIN_RUNS else np.nan
    checks = []
    for q, name in enumerate(names):
        better_nf = np.nanmean([med(1, m, k, q, n) / med(2, m, k, q, n)
                                for m in (0.0, 0.3) for k in range(4) for n in N_OBS if n >= 5])
        better_mu = np.nanmean([med(f, 0.0, k, q, n) / med(f, 0.3, k, q, n)
                                for f in (1, 2) for k in range(4) for n in N_OBS if n >= 5])
        low_noise = np.nanmean([med(f, m, 0, q, n) / med(f, m, 3, q, n)
                                for f in (1, 2) for m in (0.0, 0.3) for n in N_OBS if n >= 5])
        more_obs = np.nanmean([med(f, m, k, q, 10) / med(f, m, k, q, 5)
                               for f in (1, 2) for m in (0.0, 0.3) for k in range(4)])
        checks.append(f"| {name} | {better_nf:.2f} | {better_mu:.2f} | {low_noise:.2f} | {more_obs:.2f} |")
    lines += ["## Trends (mean ratio of median errors, n_obs >= 5)", "",
              "| quantity | N_f=1 / N_f=2 (> 1: two features better) | mu_a=0 / mu_a=0.3 (> 1: 0.3 better) | "
              "lowest / highest IMU noise (< 1: rises with the noise) | n_obs 10 / n_obs 5 (< 1: falls with n_obs) |",
              "|---|---|---|---|---|"] + checks + [""]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "closed_form_montecarlo" + ("_refined" if args.refine else "") + ("_ratio" if args.solver == "ratio" else "")
    if args.refine:
        lines[0] += " - refined (Gauss-Newton on the gravity sphere)"
    (out / f"{stem}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    _figure(results, out / f"{stem}.png")


def _figure(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = ["feature distance [%]", "speed [%]", "roll [deg]", "pitch [deg]"]
    fig, axes = plt.subplots(2, 4, figsize=(15, 6.5), sharex=True)
    for row, n_f in enumerate((1, 2)):
        for q in range(4):
            ax = axes[row, q]
            for k, noise in enumerate(NOISE):
                for mu_a, ls in ((0.0, "--"), (0.3, "-")):
                    acc = results[(n_f, mu_a, k)]
                    y = [np.median([e[q] for e in acc[n]]) if len(acc[n]) >= MIN_RUNS else np.nan for n in N_OBS]
                    ax.semilogy(N_OBS, y, ls, marker="o", ms=3, color=f"C{k}",
                                label=f"{noise}, mu_a={mu_a}" if (row, q) == (0, 0) else None)
            ax.set_title(f"N_f = {n_f}: {names[q]}", fontsize=9)
            ax.grid(alpha=0.3, which="both")
            if row == 1:
                ax.set_xlabel("n_obs")
    fig.legend(loc="upper center", ncol=4, fontsize=7)
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
