"""A user's own recording run with the files they have: each calibration combination, the stated
IMU noise x1 / x10 / x0.1, on simulated replays (truth known) and the real hand-held slice.

Simulated EuRoC replays (``--duration`` s, the simulator's EuRoC noise, seed 1): the same data
run with the stated noise the truth, x10 and x0.1 (``imu.noise`` stated, and auto); ATE
(posyaw) against the run with the true noise, the densities measured against the truth, the
time to the first accepted window (the end of the window the back-end starts from, from the
first frame), the initialisation's cost per window tried and the wall time by stage.

The real hand-held slice (../shared, no ground truth: judged by when the trajectory starts and
its speeds, a hand-held device moves at <= 2 m/s) from each calibration combination of issue
24 (the folder's yaml files; a Kalibr camchain with intrinsics + imu.yaml over the folder with
no yaml files; an imu.yaml alone over the folder; the recording's own camchain without
intrinsics over the folder's camera yaml) and with the stated noise x10 and x0.1.

    python benchmarks/own_recording.py [--duration 30] [--sequences ...] [--backends msckf isam2]
        [--no-real] [--no-sim]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from vigraph.config import SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

from filter_vs_smoother import config  # noqa: E402  (the benchmarks' shared back-end labels)

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
REAL = SHARED / "real_handheld" / "dmvio_room_70-90s"
NOISE_KEYS = {"gyro_noise_density": "gyroscope_noise_density", "gyro_random_walk": "gyroscope_random_walk",
              "accel_noise_density": "accelerometer_noise_density", "accel_random_walk": "accelerometer_random_walk"}


def stages(r) -> str:
    w = r.summary["wall_time_s"]
    return " / ".join(f"{w.get(k, 0.0):.1f}" for k in ("load_s", "init_s", "offset_refinement_s", "backend_s"))


def first_window_s(r) -> float:
    """The end of the accepted initialisation window, from the data's first frame [s]."""
    return r.summary["init_at_s"] + r.init.window_s


def per_window_ms(r) -> float:
    return 1e3 * r.summary["wall_time_s"]["init_s"] / max(r.summary["init_windows_tried"], 1)


def simulated(args) -> None:
    print("| sequence | back-end | stated noise | imu.noise | ATE [m] | ratio to true noise | first window ends [s] "
          "| init per window [ms] | wall: load / init / offset / back-end [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    measured = []
    for seq in args.sequences:
        sim = simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / f'{seq}.txt'}", SimConfig(duration=args.duration), seed=1)
        with tempfile.TemporaryDirectory() as d:
            write_dataset(sim, Path(d) / "ds")
            ds = read_dataset(Path(d) / "ds", warn=False)
            for label in args.backends:
                base = None
                for scale, mode in ((1.0, "stated"), (10.0, "stated"), (0.1, "stated"), (10.0, "auto"), (0.1, "auto")):
                    noise = dataclasses.replace(ds.imu_noise, **{k: getattr(ds.imu_noise, k) * scale for k in
                                                                 ("accel_noise_density", "gyro_noise_density")})
                    rc = with_values(config(label, sim.pixel_noise), {"imu.noise": mode})
                    try:
                        r = run(dataclasses.replace(ds, imu_noise=noise), rc)
                    except Exception as e:  # report, do not stop the table
                        print(f"| {seq} | {label} | x{scale:g} | {mode} | failed: {str(e).splitlines()[0][:80]} |||||")
                        continue
                    ate = evaluate(r.trajectory, sim.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"]
                    base = ate if scale == 1.0 else base
                    ratio = f"{ate / base:.2f}" if base else "-"
                    print(f"| {seq} | {label} | x{scale:g} | {mode} | {ate:.4f} | {ratio} | {first_window_s(r):.2f} | "
                          f"{per_window_ms(r):.0f} | {stages(r)} |", flush=True)
                    if scale == 1.0 and label == args.backends[0]:
                        est = r.summary["imu_noise"]["estimated"]
                        measured.append((seq, est, ds.imu_noise))
    print("\n| sequence | accel measured / truth | gyro measured / truth |")
    print("|---|---|---|")
    for seq, est, truth in measured:
        print(f"| {seq} | {est['accel_noise_density'] / truth.accel_noise_density:.2f} | "
              f"{est['gyro_noise_density'] / truth.gyro_noise_density:.2f} |")


def _link_data(dst: Path) -> Path:
    """A folder with the slice's data files (links) and no yaml files."""
    for sensor in ("cam0", "imu0"):
        (dst / "mav0" / sensor).mkdir(parents=True)
        for p in (REAL / "mav0" / sensor).iterdir():
            if p.suffix != ".yaml":
                (dst / "mav0" / sensor / p.name).symlink_to(p)
    return dst


def _kalibr_files(d: Path, scale: float = 1.0) -> tuple[Path, Path]:
    """A full Kalibr camchain (the recording's extrinsics with the folder camera's intrinsics)
    and an imu.yaml with the recording's noise, its densities x ``scale``."""
    cam = yaml.safe_load((REAL / "mav0" / "cam0" / "sensor.yaml").read_text())
    given = yaml.safe_load((REAL / "kalibr" / "camchain.yaml").read_text())["cam0"]
    chain = {"cam0": {"T_cam_imu": given["T_cam_imu"], "camera_model": "pinhole", "intrinsics": cam["intrinsics"],
                      "distortion_model": "radtan", "distortion_coeffs": cam["distortion_coefficients"],
                      "resolution": cam["resolution"]}}
    imu = {"imu0": {k: given[k] * (scale if "noise_density" in k else 1.0) for k in NOISE_KEYS.values()} | {
        "update_rate": 200.0}}
    (d / "camchain.yaml").write_text(yaml.safe_dump(chain))
    (d / f"imu_x{scale:g}.yaml").write_text(yaml.safe_dump(imu))
    return d / "camchain.yaml", d / f"imu_x{scale:g}.yaml"


def real(args) -> None:
    if not REAL.exists():
        print(f"\n(no real slice at {REAL})")
        return
    print("\n| real slice: calibration | accel / gyro density used | back-end | result | trajectory from [s] "
          "| path [m] | speed median / 95% [m/s] | init windows | init per window [ms] | "
          "wall: load / init / offset / back-end [s] | whole run [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        bare = _link_data(d / "bare")
        chain, imu1 = _kalibr_files(d)
        cases = [("folder yaml files", REAL, {}), ("camchain + imu.yaml, folder without yaml", bare,
                                                  {"calib": str(chain), "imu_calib": str(imu1)}),
                 ("imu.yaml alone over the folder", REAL, {"imu_calib": str(imu1)}),
                 ("own camchain (no intrinsics) over the folder", REAL,
                  {"calib": str(REAL / "kalibr" / "camchain.yaml")})]
        for scale in (10.0, 0.1):
            cases.append((f"imu.yaml, noise x{scale:g}", REAL, {"imu_calib": str(_kalibr_files(d, scale)[1])}))
        for name, root, files in cases:
            for label in args.real_backends:
                rc = with_values(config(label, 1.0), files)
                t = time.perf_counter()
                try:
                    r = run(root, rc)
                except Exception as e:  # report, do not stop the table
                    print(f"| {name} | | {label} | failed after {time.perf_counter() - t:.0f} s: "
                          f"{str(e).splitlines()[0][:160]} ||||||||", flush=True)
                    continue
                wall = time.perf_counter() - t
                tr = r.trajectory
                step = np.linalg.norm(np.diff(tr.p_W, axis=0), axis=1)
                speed = step / np.maximum(np.diff(tr.t_ns) * 1e-9, 1e-6)
                st = r.summary["imu_noise"]["used"]
                print(f"| {name} | {st['accel_noise_density']:.3g} / {st['gyro_noise_density']:.3g} | {label} | ran | "
                      f"{r.summary['estimated_from_s']:.2f} | {step.sum():.2f} | {np.median(speed):.2f} / "
                      f"{np.percentile(speed, 95):.2f} | {r.summary['init_windows_tried']} | {per_window_ms(r):.0f} | "
                      f"{stages(r)} | {wall:.1f} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--sequences", nargs="*", default=["V1_01_easy", "MH_03_medium"])
    ap.add_argument("--backends", nargs="*", default=["msckf", "isam2"])
    ap.add_argument("--real-backends", nargs="*", default=["isam2"])
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--no-sim", action="store_true")
    args = ap.parse_args()
    if not args.no_sim:
        simulated(args)
    if not args.no_real:
        real(args)


if __name__ == "__main__":
    main()
