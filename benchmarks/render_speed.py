"""Rendering speed: frames per second of the rendering simulator (ray casting, mip-mapped
textures, the sensor model, PNG/JPEG encoding and writing), per setting. Prints a table.

    python benchmarks/render_speed.py [--frames 1200]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from vigraph.config import SimConfig, with_values
from vigraph.frontends.sim import simulate
from vigraph.frontends.sim.images import render_images

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SETTINGS = {
    "clean (global shutter, PNG)": {},
    "realistic preset (noise, gain, 4 ms blur, JPEG, jitter)": {"preset": "realistic"},
    "rolling shutter 30 us/line": {"camera.line_delay_us": 30.0},
    "motion blur 8 ms (adaptive sub-frames)": {"camera.exposure_ms": 8.0},
    "2x2 supersampling": {"camera.supersample": 2},
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--sequence", default="V1_01_easy")
    args = ap.parse_args()
    duration = args.frames / 20.0
    gt = SHARED / "euroc" / "groundtruth" / f"{args.sequence}.txt"
    print(f"{args.sequence} replay, {args.frames} frames at 752x480 (EuRoC cam0), this machine\n")
    print("| setting | frames | wall time [s] | frames / s | ms / frame |")
    print("|---|---|---|---|---|")
    for name, values in SETTINGS.items():
        cfg = with_values(SimConfig(duration=duration - 0.01), {"camera.render": True, "replay.t0": 20.0, **values})
        sim = simulate(f"replay:{gt}", cfg, seed=1)
        warm = simulate(f"replay:{gt}", with_values(cfg, {"duration": 0.1}), seed=1)
        with tempfile.TemporaryDirectory() as d:
            render_images(warm, Path(d))  # numba's JIT (cached on disk after the first run)
            started = time.perf_counter()
            files = render_images(sim, Path(d))
            s = time.perf_counter() - started
        n = len(files)
        print(f"| {name} | {n} | {s:.1f} | {n / s:.1f} | {s / n * 1e3:.1f} |", flush=True)


if __name__ == "__main__":
    main()
