"""Closed-form initialisation on replayed EuRoC trajectories (the issue's accuracy targets).

For every EuRoC ground truth in ../shared/data/euroc/groundtruth: a replay simulation
(EuRoC cam0/imu0 calibration and noise, 0.5 px, 150 features per frame), windows of 10 frames
every 4th frame (1.8 s) started every second; per window the gravity-direction error and the
velocity error relative to the speed. "Real motion": mean true speed >= 0.2 m/s and the true
acceleration varying by >= 0.25 m/s^2 (2.5 times the guard's threshold) over the window.

Configurations: `default` (biases as simulated: a random walk from zero); 1% and 5% of the
observations gross outliers (each displaced 30 px in a random direction), 5% of the tracks
drifting off their landmark (a random walk of 0.3 px per frame), and 1% gross outliers with the
outlier handling off (`init.robust: false`, what the closed form did before); and with the
real-size biases of EuRoC V1_01 (gyro [-0.0022, 0.0215, 0.0770] rad/s, accel
[-0.018, 0.066, 0.031] m/s^2), with and without the gyro-bias estimation.

    python benchmarks/init_replay.py [--duration 60] [--sequences MH_01_easy V2_01_easy ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from vigraph.config import InitConfig, SimConfig, apply_overrides
from vigraph.frontends.sim import simulate
from vigraph.init import run_windows, window_starts, window_frames

# "Real motion": moving, and accelerating well above what the guard needs (2.5x its 0.1).
MIN_SPEED = 0.2  # m/s
MIN_ACCEL_VARIATION = 0.25  # m/s^2, RMS of 0.1 s means over the window
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
EUROC_BIAS = ["imu.gyro_bias=[-0.0022, 0.0215, 0.0770]", "imu.accel_bias=[-0.018, 0.066, 0.031]"]
GROSS = "camera.gross_outlier_px=30"
CONFIGS = {
    "default": ([], {}),
    "1% gross outliers (30 px)": (["camera.gross_outlier_rate=0.01", GROSS], {}),
    "5% gross outliers (30 px)": (["camera.gross_outlier_rate=0.05", GROSS], {}),
    "5% drifting tracks (0.3 px/frame)": (["camera.outlier_rate=0.05", "camera.outlier_step_px=0.3"], {}),
    "1% gross outliers, robust off": (["camera.gross_outlier_rate=0.01", GROSS], {"robust": False}),
    "EuRoC biases, b_g estimated": (EUROC_BIAS, {}),
    "EuRoC biases, b_g held at 0": (EUROC_BIAS, {"estimate_gyro_bias": False}),
    "ratio solver (init.linear_solver)": ([], {"linear_solver": "ratio"}),
    "ratio solver, 1% gross outliers": (["camera.gross_outlier_rate=0.01", GROSS], {"linear_solver": "ratio"}),
}


def real_motion(res, frames_t):
    t = res.motion.t_rel(np.arange(frames_t[0], frames_t[-1], 10_000_000))
    a = res.motion.acceleration(t)
    speed = np.linalg.norm(res.motion.velocity(t), axis=1).mean()
    bins = (np.arange(len(t)) // 10)
    means = np.array([a[bins == b].mean(0) for b in np.unique(bins)])
    var = np.sqrt(np.mean(np.sum((means - means.mean(0)) ** 2, axis=1)))
    return speed >= MIN_SPEED and var >= MIN_ACCEL_VARIATION


def evaluate(seq_file: Path, sets, overrides, duration):
    res = simulate(f"replay:{seq_file}", apply_overrides(SimConfig(duration=duration), sets), seed=1)
    cfg = dataclasses.replace(InitConfig(pixel_noise=res.pixel_noise, stride=20), **overrides)
    gt = res.ground_truth
    rows = []
    t0 = time.perf_counter()
    starts = window_starts(res.tracks.n_frames, cfg)
    for s, r in zip(starts, run_windows(res.imu, res.tracks, res.camera, res.imu_noise, cfg, starts)):
        fr_t = res.frame_t_ns[window_frames(s, cfg)]
        moving = real_motion(res, fr_t)
        i = np.searchsorted(gt.t_ns, fr_t[0])
        R0 = gt.R_W_B[i]
        g = R0.T @ np.array([0, 0, -res.gravity])
        v = R0.T @ gt.v_W[i]
        if r.ok:
            ang = np.degrees(np.arccos(np.clip(r.g_B0 @ g / (np.linalg.norm(r.g_B0) * res.gravity), -1, 1)))
            verr = np.linalg.norm(r.v_B0 - v) / max(np.linalg.norm(v), 1e-9)
        else:
            ang = verr = np.nan
        rows.append((moving, r.status, ang, verr, r.timings_ms.get("total", np.nan)))
    return rows, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequences", nargs="*")
    ap.add_argument("--configs", nargs="*", default=list(CONFIGS))
    args = ap.parse_args()
    files = sorted((SHARED / "euroc" / "groundtruth").glob("*.txt"))
    files = [f for f in files if "original" not in f.name]
    if args.sequences:
        files = [f for f in files if f.stem in args.sequences]
    print("| configuration | sequence | windows | with real motion | passed (of real motion) | "
          "median gravity err [deg] | median velocity err [% of speed] | median time per window [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.configs:
        sets, overrides = CONFIGS[name]
        allrows = []
        for f in files:
            rows, _ = evaluate(f, sets, overrides, args.duration)
            allrows += rows
            _print(name, f.stem, rows)
        _print(name, "**all**", allrows)


def _print(name, seq, rows):
    mv = [r for r in rows if r[0]]
    ok = [r for r in mv if r[1] == "ok"]
    g = np.median([r[2] for r in ok]) if ok else np.nan
    v = np.median([r[3] for r in ok]) * 100 if ok else np.nan
    t = np.median([r[4] for r in rows])
    print(f"| {name} | {seq} | {len(rows)} | {len(mv)} | {len(ok)} ({100 * len(ok) / max(len(mv), 1):.0f}%) "
          f"| {g:.3f} | {v:.2f} | {t:.0f} |", flush=True)


if __name__ == "__main__":
    main()
