"""Simulator benchmark: time to simulate (and write) 60 s, noise-free IMU integration error
over 10 s, and re-projection error of the tracks, per scenario. Prints a Markdown table.

    python benchmarks/simulator.py [--shared ../shared/data]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.camera import project
from vigraph.config import SimConfig
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.frontends.sim.camera import camera_poses
from vigraph.inertial import integrate
from vigraph.types import NavState


def reprojection(res):
    R_W_C, p_W_C = camera_poses(res.motion, res.camera, res.frame_t_ns)
    tr = res.tracks
    f = tr.frame_idx
    lm = res.track_landmark[tr.track_id]
    p_C = np.einsum("nji,nj->ni", R_W_C[f], res.world.landmarks[lm] - p_W_C[f])
    return tr.uv - project(res.camera, p_C)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    args = ap.parse_args()
    shared = Path(args.shared)
    scenarios = ["msckf-circle", "seed-random"]
    for rel in ["euroc/groundtruth/V2_01_easy.txt", "euroc/groundtruth/MH_04_difficult.txt",
                "tumvi/groundtruth/dataset-room1_512_16.txt"]:
        if (shared / rel).exists():
            scenarios.append(f"replay:{shared / rel}")
    print("| scenario | simulate 60 s [s] | write [s] | obs/frame | IMU integration error 10 s, noise-free [m] | reprojection max, noise-free [px] | reprojection std, 0.5 px noise [px] |")
    print("|---|---|---|---|---|---|---|")
    for sc in scenarios:
        t = time.perf_counter()
        res = simulate(sc, SimConfig(duration=60.0), seed=1)
        t_sim = time.perf_counter() - t
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            write_dataset(res, Path(d) / "ds")
            t_write = time.perf_counter() - t
        clean = simulate(sc, SimConfig(duration=10.0, noise=False), seed=1)
        gt = clean.ground_truth
        s0 = NavState(gt.t_ns[0], gt.R_W_B[0], gt.p_W[0], gt.v_W[0], gt.b_g[0], gt.b_a[0])
        _, _, P = integrate(clean.imu, s0, [0, 0, -clean.gravity])
        e_int = np.linalg.norm(P - gt.p_W, axis=1).max()
        e_clean = np.abs(reprojection(clean)).max()
        noisy = simulate(sc, SimConfig(duration=10.0), seed=1)
        r = reprojection(noisy)
        name = sc if not sc.startswith("replay:") else "replay:" + Path(sc[7:]).stem
        print(f"| {name} | {t_sim:.2f} | {t_write:.2f} | {res.tracks.features_per_frame().mean():.0f} "
              f"| {e_int:.2e} | {e_clean:.1e} | {r.std():.3f} (set {noisy.pixel_noise:.2f}) |")


if __name__ == "__main__":
    main()
