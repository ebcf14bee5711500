"""A hand-held-like rendered sequence with a consumer device's flaws, from pixels to trajectory.

A EuRoC Vicon-room trajectory replayed (walking-speed motion) and rendered through a 1280x720
RealSense-class camera (camera.model handheld) at 19 Hz with the `realistic` preset plus what a
consumer device adds: rolling shutter (28 us per line: 20 ms readout), a 15 ms camera-IMU offset
(no hardware synchronisation), 8 ms frame jitter and 3% dropped frames, JPEG; an IMU at 220 Hz
with 15% interval jitter, 5% near-duplicate stamps, 1.5x EuRoC's noise and real-size biases.
Then `vigraph run`'s pipeline with the time offset estimated: the KLT (tracking statistics
against the rendered truth, frames per second), the initialisation (when, after the first
frame; the offset it found), each back-end (ATE, the total offset, wall time against the
sequence's duration).

    python benchmarks/handheld_render.py [--duration 30] [--sequence V2_02_medium]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate
from vigraph.pipeline import run

from images_e2e import BACKENDS, render_and_track, tracking_stats  # noqa: E402  (the benchmarks' shared helpers)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
HANDHELD = {"preset": "realistic", "camera.model": "handheld", "camera.rate_hz": 19.0,
            "camera.line_delay_us": 28.0, "camera.time_offset_s": 0.015, "camera.frame_jitter_ms": 8.0,
            "camera.frame_drop_rate": 0.03, "imu.rate_hz": 220.0, "imu.rate_jitter": 0.15,
            "imu.duplicate_rate": 0.05, "imu.gyro_noise_density": 2.5e-4, "imu.accel_noise_density": 3.0e-3,
            "imu.gyro_random_walk": 3.9e-5, "imu.accel_random_walk": 6.0e-3,
            "imu.gyro_bias": [0.004, -0.012, 0.008], "imu.accel_bias": [0.06, -0.09, 0.12]}
RUN = {"camera.estimate_time_offset": True}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--sequence", default="V2_02_medium")
    ap.add_argument("--backends", nargs="*", default=["msckf", "isam2", "batch"])
    args = ap.parse_args()
    cfg = with_values(SimConfig(duration=args.duration), HANDHELD)
    sim = simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / (args.sequence + '.txt')}", cfg, seed=1)
    ds, tracks, render_s, klt_s = render_and_track(sim)
    tr = tracking_stats(sim, tracks, klt_s)
    dt = np.diff(sim.frame_t_ns) * 1e-9
    speed = np.linalg.norm(sim.ground_truth.v_W, axis=1)
    print(f"## {args.sequence}, {args.duration:g} s, hand-held-like (1280x720)\n")
    print(f"frames {len(sim.frame_t_ns)} (spacing {dt.min() * 1e3:.0f}-{dt.max() * 1e3:.0f} ms), IMU samples "
          f"{len(sim.imu.t_ns)}, speed median {np.median(speed):.2f} / max {speed.max():.2f} m/s; rendered at "
          f"{len(sim.frame_t_ns) / render_s:.1f} frames/s\n")
    print("| features / frame | median track length | error median / p90 [px] | outliers > 3 px | KLT frames/s |")
    print("|---|---|---|---|---|")
    print(f"| {tr['features_per_frame']:.0f} | {tr['track_length']:.0f} | {tr['err_median']:.2f} / "
          f"{tr['err_p90']:.2f} | {100 * tr['outliers']:.1f}% | {tr['klt_fps']:.1f} |\n")
    ds = dataclasses.replace(ds, tracks=tracks)
    print("| back-end | ATE rmse [m] | ATE % dist | init at [s] | offset by init [ms] | offset total [ms] "
          "| KLT + init + back-end [s] | x duration |")
    print("|---|---|---|---|---|---|---|---|")
    for label in args.backends:
        try:
            r = run(ds, with_values(RunConfig(), {**BACKENDS[label], **RUN}))
        except Exception as e:  # report, do not stop the table
            print(f"| {label} | failed: {str(e).splitlines()[0][:100]} |||||||")
            continue
        m = evaluate(r.trajectory, sim.ground_truth, "posyaw").metrics
        w = r.summary["wall_time_s"]
        off = r.summary["time_offset_s"]
        total = klt_s + w["init_s"] + w["backend_s"]
        t_init = (int(r.init.frame_t_ns[-1]) - int(tracks.frame_t_ns[0])) * 1e-9
        print(f"| {label} | {m['ate']['translation']['rmse']:.4f} | {m['ate_pct_of_distance']:.3f} | {t_init:.1f} | "
              f"{1e3 * (off['estimated_by_init'] or 0):.2f} | {1e3 * off['total']:.2f} | {total:.1f} | "
              f"{total / args.duration:.2f} |", flush=True)


if __name__ == "__main__":
    main()
