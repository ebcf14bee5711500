"""Solve time of the closed form against the number of frames and features.

The timed part is the closed-form solve itself: building the bearing equations from the
preintegrated IMU, eliminating the features (per-feature Schur complement) and solving the
reduced system with the |g| constraint (branch c). Preintegration and the refinement are
reported separately. Median of 30 repetitions on a replayed EuRoC window.

    python benchmarks/init_speed.py
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vigraph.config import InitConfig, SimConfig, apply_overrides
from vigraph.frontends.sim import simulate
from vigraph.init import initialize, make_window
from vigraph.init import initializer as I
from vigraph.init.linear_system import build_rows
from vigraph.init.preintegration import preintegrate

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def median_ms(fn, reps=30):
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def main():
    gt = SHARED / "euroc" / "groundtruth" / "V2_01_easy.txt"
    scenario = f"replay:{gt}" if gt.exists() else "msckf-circle"
    res = simulate(scenario, apply_overrides(SimConfig(duration=30), ["camera.max_features=400"]), seed=1)
    model = I._Model(True, 9.81, False, np.zeros(3), 0.0, 1e-6)
    print(f"scenario: {Path(scenario).name}")
    print("| frames | features | observations | closed-form solve [ms] | per feature [us] | "
          "preintegration [ms] | full initialize (refine, gyro bias, covariance) [ms] |")
    print("|---|---|---|---|---|---|---|")
    for n_frames, n_features in [(10, 25), (10, 50), (10, 100), (10, 200), (20, 50), (20, 100),
                                 (20, 200), (20, 400)]:
        frames = 400 + np.arange(n_frames) * 2
        win = make_window(res.tracks, res.camera, frames, 0.5, 3, n_features)
        pre = preintegrate(res.imu, win.frame_t_ns)
        w = np.full(2 * len(win.obs_frame), 1 / win.pixel_sigma_rad)

        def solve():
            rows = build_rows(win, pre)
            I._linear(win, pre, rows, w, model)

        t_solve = median_ms(solve)
        t_pre = median_ms(lambda: preintegrate(res.imu, win.frame_t_ns))
        cfg = InitConfig(pixel_noise=0.5)
        t_full = median_ms(lambda: initialize(res.imu, win, res.imu_noise, cfg), reps=3)
        print(f"| {n_frames} | {win.n_features} | {len(win.obs_frame)} | {t_solve:.2f} | "
              f"{1e3 * t_solve / win.n_features:.1f} | {t_pre:.2f} | {t_full:.0f} |")


if __name__ == "__main__":
    main()
