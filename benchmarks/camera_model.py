"""The camera as it really is (issue 25): every back-end's ATE with the rolling-shutter model off
and on, against the same scene seen by a global shutter, and the cost in time.

EuRoC replays (``--duration`` s, EuRoC IMU noise, 0.5 px tracks) simulated with the camera
``--cameras`` (euroc: 752x480; handheld: the 1280x720 preset) and rolling-shutter readouts
``--readouts-ms`` (first row to last; 0 = global shutter). Each rolling-shutter sequence runs
with the model on (the calibration's line_delay, as a user with it has) and off
(``camera.readout_s=0``); the ratio is ATE(model on) / ATE(global shutter of the same scene),
the bar 1.5x. With ``--render`` the sequences are rendered (images, KLT) instead of simulated
tracks (slow: minutes per sequence).

``--extrinsics``: the calibration given 0.5 deg / 1 cm, 1 deg / 1 cm and 2 deg / 2 cm off
(rotation about a skew axis, translation in x-y), each back-end with the extrinsics held (the
wrong ones) and estimated (``camera.estimate_extrinsics``), against the true calibration; the
estimate's error. ``--offsets``: a camera clock 15 ms behind the IMU's, each back-end estimating
the offset itself (``camera.estimate_time_offset``), against the synchronised replay.

    python benchmarks/camera_model.py [--sequences V2_02_medium MH_03_medium] [--readouts-ms 0 15 30]
        [--cameras euroc handheld] [--backends msckf isam2 batch] [--duration 40] [--render]
        [--extrinsics] [--offsets] [--speed] [--seed 1] [--set KEY=VALUE]

``--speed``: the MSCKF's back-end time with nothing modelled, the readout modelled, and all three
estimated (median of 3 runs each), on a global-shutter replay and one with the largest readout.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from vigraph.config import SimConfig, apply_overrides, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.frontends.sim.calibrations import extrinsics_error, miscalibrated
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

from filter_vs_smoother import config  # noqa: E402  (the benchmarks' shared back-end labels)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
HEIGHT = {"euroc": 480, "handheld": 720}
RUN_SET: list[str] = []  # --set KEY=VALUE: every run's configuration


def dataset(seq: str, camera: str, readout_ms: float, duration: float, render: bool, root: Path, seed: int = 1) -> Path:
    d = root / f"{seq}_{camera}_{readout_ms:g}_{seed}"
    if d.exists():  # made by another section of this run
        return d
    height = HEIGHT[camera]
    values = {"camera.model": camera, "camera.line_delay_us": 1e3 * readout_ms / (height - 1)}
    if render:
        values.update({"camera.render": True, "camera.exposure_ms": 0.0})
    sim = simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / f'{seq}.txt'}",
                   with_values(SimConfig(duration=duration), values), seed=seed)
    write_dataset(sim, d)
    return d


def ate(d, label: str, readout_off: bool, **values) -> tuple[float, float, float, dict]:
    """(ATE [m], ATE [% of the distance], back-end time [s], summary) of back-end ``label`` on the
    dataset ``d`` (a folder or a Dataset) with the configuration ``values``."""
    ds = read_dataset(d, warn=False) if isinstance(d, Path) else d
    cfg = apply_overrides(config(label, 0.5), RUN_SET)
    values = {"camera.estimate_time_offset": False, **values}
    if readout_off:
        values["camera.readout_s"] = 0.0
    r = run(ds, with_values(cfg, values))
    m = evaluate(r.trajectory, ds.ground_truth, "se3").metrics
    return m["ate"]["translation"]["rmse"], m["ate_pct_of_distance"], r.summary["wall_time_s"]["backend_s"], r.summary


def extrinsics_of(summary: dict) -> np.ndarray:
    """The estimated T_B_C in a run's summary (the MSCKF's stats or the smoothers' calibration)."""
    bs = summary["backend_stats"]
    return np.array((bs.get("extrinsics") or bs["calibration"]["extrinsics"])["T_B_C"])


def extrinsics_section(args, root: Path) -> None:
    print("\n| sequence | back-end | given off by | ATE true [m] | ATE held (wrong) [m] | ATE estimated [m] "
          "| estimated / true | estimate's error [deg, mm] | back-end time held -> estimated [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for seq in args.sequences:
        ds = read_dataset(dataset(seq, "euroc", 0.0, args.duration, args.render, root, args.seed), warn=False)
        true = {b: ate(ds, b, False) for b in args.backends}
        for deg, m in ((0.5, 0.01), (1.0, 0.01), (2.0, 0.02)):
            bad = dataclasses.replace(ds, camera=miscalibrated(ds.camera, deg, m))
            for b in args.backends:
                held, est = ate(bad, b, False), ate(bad, b, False, **{"camera.estimate_extrinsics": True})
                e = extrinsics_error(extrinsics_of(est[3]), ds.camera.T_B_C)
                print(f"| {seq} | {b} | {deg:g} deg, {100 * m:g} cm | {true[b][0]:.4f} | {held[0]:.4f} | {est[0]:.4f} | "
                      f"{est[0] / true[b][0]:.2f} | {e[0]:.3f}, {1e3 * e[1]:.1f} | {held[2]:.1f} -> {est[2]:.1f} |", flush=True)


def offsets_section(args, root: Path) -> None:
    print("\n| sequence | back-end | ATE synchronised [m] | ATE 15 ms, estimated [m] | ratio | offset found [ms] "
          "| error [ms] | back-end time [s] |")
    print("|---|---|---|---|---|---|---|---|")
    for seq in args.sequences:
        sync = dataset(seq, "euroc", 0.0, args.duration, args.render, root, args.seed)
        sim = simulate(f"replay:{SHARED / 'euroc' / 'groundtruth' / f'{seq}.txt'}",
                       with_values(SimConfig(duration=args.duration), {"camera.time_offset_s": 0.015}), seed=args.seed)
        off_d = root / f"{seq}_offset15"
        write_dataset(sim, off_d)
        for b in args.backends:
            base = ate(sync, b, False)
            est = ate(off_d, b, False, **{"camera.estimate_time_offset": True})
            total = est[3]["time_offset_s"]["total"]
            print(f"| {seq} | {b} | {base[0]:.4f} | {est[0]:.4f} | {est[0] / base[0]:.2f} | {1e3 * total:.3f} | "
                  f"{1e3 * (total - 0.015):+.3f} | {est[2]:.1f} |", flush=True)


def speed_section(args, root: Path, repeats: int = 3) -> None:
    """The MSCKF's back-end time with nothing estimated, with the rolling-shutter model, and with
    all three (readout, time offset, extrinsics): medians of ``repeats`` runs."""
    import numpy as np
    print("\n| sequence | readout [ms] | nothing modelled [s] | readout modelled [s] | all three [s] "
          "| all / nothing | + the seed's calibration [s] | all with it / nothing | features used: nothing -> all |")
    print("|---|---|---|---|---|---|---|---|---|")
    variants = (("nothing", {"camera.readout_s": 0.0}), ("readout", {}),
                ("all", {"camera.estimate_time_offset": True, "camera.estimate_extrinsics": True}))
    for seq in args.sequences:
        for ro in (0.0, max(args.readouts_ms)):
            ds = read_dataset(dataset(seq, "euroc", ro, args.duration, args.render, root, args.seed), warn=False)
            t, used, cal = {}, {}, {}
            for name, v in variants:
                runs = [ate(ds, "msckf", False, **v) for _ in range(repeats)]
                t[name] = float(np.median([r[2] for r in runs]))
                # the extrinsics' warm-up pass and the seed's re-solves (pipeline.calibrate_seed)
                cal[name] = float(np.median([r[3]["wall_time_s"].get("seed_calibration_s", 0.0) for r in runs]))
                used[name] = runs[0][3]["backend_stats"]["features_used"]
            print(f"| {seq} | {ro:g} | {t['nothing']:.2f} | {t['readout']:.2f} | {t['all']:.2f} | "
                  f"{t['all'] / t['nothing']:.2f} | {cal['all']:.2f} | {(t['all'] + cal['all']) / t['nothing']:.2f} | "
                  f"{used['nothing']} -> {used['all']} |", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", nargs="*", default=["V2_02_medium", "MH_03_medium"])
    ap.add_argument("--cameras", nargs="*", default=["euroc", "handheld"], choices=sorted(HEIGHT))
    ap.add_argument("--readouts-ms", nargs="*", type=float, default=[15.0, 30.0])
    ap.add_argument("--backends", nargs="*", default=["msckf", "isam2", "batch"])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=1, help="the simulation's seed")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="every run's configuration (e.g. msckf.extrinsics_two_pass=false)")
    ap.add_argument("--render", action="store_true")
    ap.add_argument("--extrinsics", action="store_true", help="the extrinsics section only")
    ap.add_argument("--offsets", action="store_true", help="the time-offset section only")
    ap.add_argument("--speed", action="store_true", help="the MSCKF's cost of the models only")
    args = ap.parse_args()
    RUN_SET.extend(args.set)
    if args.extrinsics or args.offsets or args.speed:
        with tempfile.TemporaryDirectory() as tmp:
            if args.extrinsics:
                extrinsics_section(args, Path(tmp))
            if args.offsets:
                offsets_section(args, Path(tmp))
            if args.speed:
                speed_section(args, Path(tmp))
        return
    print("| sequence | camera | readout [ms] | back-end | ATE global shutter [m] | ATE model off [m] "
          "| ATE model on [m] | on / global | back-end time off -> on [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for seq in args.sequences:
            for cam in args.cameras:
                gs = dataset(seq, cam, 0.0, args.duration, args.render, root, args.seed)
                base = {b: ate(gs, b, False) for b in args.backends}
                for ro in args.readouts_ms:
                    rs = dataset(seq, cam, ro, args.duration, args.render, root, args.seed)
                    for b in args.backends:
                        off, on = ate(rs, b, True), ate(rs, b, False)
                        print(f"| {seq} | {cam} | {ro:g} | {b} | {base[b][0]:.4f} | {off[0]:.4f} | {on[0]:.4f} | "
                              f"{on[0] / base[b][0]:.2f} | {off[2]:.1f} -> {on[2]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
