"""The camera as it really is (issue 25): every back-end's ATE with the rolling-shutter model off
and on, against the same scene seen by a global shutter, and the cost in time.

EuRoC replays (``--duration`` s, EuRoC IMU noise, 0.5 px tracks) simulated with the camera
``--cameras`` (euroc: 752x480; handheld: the 1280x720 preset) and rolling-shutter readouts
``--readouts-ms`` (first row to last; 0 = global shutter). Each rolling-shutter sequence runs
with the model on (the calibration's line_delay, as a user with it has) and off
(``camera.readout_s=0``); the ratio is ATE(model on) / ATE(global shutter of the same scene),
the bar 1.5x. With ``--render`` the sequences are rendered (images, KLT) instead of simulated
tracks (slow: minutes per sequence).

    python benchmarks/camera_model.py [--sequences V2_02_medium MH_03_medium] [--readouts-ms 0 15 30]
        [--cameras euroc handheld] [--backends msckf isam2 batch] [--duration 40] [--render]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from vigraph.config import SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

from filter_vs_smoother import config  # noqa: E402  (the benchmarks' shared back-end labels)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
HEIGHT = {"euroc": 480, "handheld": 720}


def dataset(seq: str, camera: str, readout_ms: float, duration: float, render: bool, root: Path) -> Path:
    height = HEIGHT[camera]
    values = {"camera.model": camera, "camera.line_delay_us": 1e3 * readout_ms / (height - 1)}
    if render:
        values.update({"camera.render": True, "camera.exposure_ms": 0.0})
    sim = simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / f'{seq}.txt'}",
                   with_values(SimConfig(duration=duration), values), seed=1)
    d = root / f"{seq}_{camera}_{readout_ms:g}"
    write_dataset(sim, d)
    return d


def ate(d: Path, label: str, readout_off: bool) -> tuple[float, float, float]:
    ds = read_dataset(d, warn=False)
    cfg = config(label, 0.5)
    values = {"camera.estimate_time_offset": False}
    if readout_off:
        values["camera.readout_s"] = 0.0
    t = time.perf_counter()
    r = run(ds, with_values(cfg, values))
    wall = time.perf_counter() - t
    m = evaluate(r.trajectory, ds.ground_truth, "se3").metrics
    return m["ate"]["translation"]["rmse"], m["ate_pct_of_distance"], r.summary["wall_time_s"]["backend_s"] or wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", nargs="*", default=["V2_02_medium", "MH_03_medium"])
    ap.add_argument("--cameras", nargs="*", default=["euroc", "handheld"], choices=sorted(HEIGHT))
    ap.add_argument("--readouts-ms", nargs="*", type=float, default=[15.0, 30.0])
    ap.add_argument("--backends", nargs="*", default=["msckf", "isam2", "batch"])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--render", action="store_true")
    args = ap.parse_args()
    print("| sequence | camera | readout [ms] | back-end | ATE global shutter [m] | ATE model off [m] "
          "| ATE model on [m] | on / global | back-end time off -> on [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for seq in args.sequences:
            for cam in args.cameras:
                gs = dataset(seq, cam, 0.0, args.duration, args.render, root)
                base = {b: ate(gs, b, False) for b in args.backends}
                for ro in args.readouts_ms:
                    rs = dataset(seq, cam, ro, args.duration, args.render, root)
                    for b in args.backends:
                        off, on = ate(rs, b, True), ate(rs, b, False)
                        print(f"| {seq} | {cam} | {ro:g} | {b} | {base[b][0]:.4f} | {off[0]:.4f} | {on[0]:.4f} | "
                              f"{on[0] / base[b][0]:.2f} | {off[2]:.1f} -> {on[2]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
