"""The IMU white-noise densities measured from the readings (vigraph.imu_noise) against the
simulator's truth and against what real datasets' calibration files state.

Simulated EuRoC replays (30 s, seed 1) with the simulator's EuRoC noise, x10 and x0.1 of it
(the measurement does not read the stated values: each row's truth is what was simulated);
the real EuRoC V1_01 IMU and the real hand-held slice with its Kalibr file.

    python benchmarks/imu_noise.py [--sequences MH_03_medium V1_01_easy V2_02_medium]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from vigraph.config import SimConfig
from vigraph.frontends.sim import simulate
from vigraph.imu_noise import estimate_noise
from vigraph.io.dataset import read_dataset

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", nargs="*", default=["MH_03_medium", "V1_01_easy", "V2_02_medium"])
    args = ap.parse_args()
    print("| data | accel measured | accel truth / stated | ratio | gyro measured | gyro truth / stated | ratio |")
    print("|---|---|---|---|---|---|---|")

    def row(name, est, ref, what):
        a, g = est.accel_noise_density, est.gyro_noise_density
        print(f"| {name} | {a:.3g} | {ref.accel_noise_density:.3g} ({what}) | {a / ref.accel_noise_density:.2f} | "
              f"{g:.3g} | {ref.gyro_noise_density:.3g} ({what}) | {g / ref.gyro_noise_density:.2f} |", flush=True)

    for seq in args.sequences:
        gt = SHARED / "euroc" / "groundtruth" / f"{seq}.txt"
        base = SimConfig(duration=30).imu
        for scale in (1.0, 10.0, 0.1):
            imu_cfg = dataclasses.replace(base, gyro_noise_density=base.gyro_noise_density * scale,
                                          accel_noise_density=base.accel_noise_density * scale)
            res = simulate(f"replay:{gt}", dataclasses.replace(SimConfig(duration=30), imu=imu_cfg), seed=1)
            row(f"{seq} simulated, noise x{scale:g}", estimate_noise(res.imu), res.imu_noise, "truth")
    v1 = SHARED / "euroc" / "V1_01_easy"
    if v1.exists():
        ds = read_dataset(v1, warn=False)
        row("EuRoC V1_01 (real, ADIS16448)", estimate_noise(ds.imu), ds.imu_noise, "stated")
    rh = SHARED / "real_handheld" / "dmvio_room_70-90s"
    if rh.exists():
        ds = read_dataset(rh, calib=rh / "kalibr" / "camchain.yaml", warn=False)
        row("real hand-held slice (consumer IMU)", estimate_noise(ds.imu), ds.imu_noise, "stated")


if __name__ == "__main__":
    main()
