"""A rendered ROS 2 bag of 10 minutes with images through ``vigraph run BAG`` (issue 26): the
images' share of memory stays flat.

Renders the msckf-circle (``vigraph simulate --render``, 752x480, 20 Hz), writes it as a ROS 2
bag (``vigraph to-bag``), and runs each back-end on the bag as its own process (KLT on the
bag's images, then the back-end). From each run's summary.json the table gives the process's
resident memory at 25, 50 and 100% of the frames tracked (features.rss_mb_by_frame: the images
are read, decoded and dropped one by one, so this is the tracks' growth alone) and at 25, 50 and
100% of the back-end's keyframes (backend_stats.rss_mb_by_keyframe: what the estimator holds),
the peak, wall times, real-time factor and the ATE (SE3) against the rendering's ground truth.

    python benchmarks/long_bag.py [--minutes 10] [--backends isam2 batch] [--data DIR]

``--data DIR`` keeps the rendering and the bag there (made once, reused; the rendering takes
~11 minutes for 10 minutes of data on 2 cores). Prints a markdown table (docs/long_recording.md).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from long_recording import run_one

CLI = [sys.executable, "-c", "from vigraph.cli import entry; entry()"]


def rendered_bag(minutes: float, root: Path) -> tuple[Path, Path]:
    """(the rendered dataset folder, its ROS 2 bag), made once under ``root``."""
    d, bag = root / f"render_{minutes:g}min", root / f"render_{minutes:g}min_bag"
    if not (d / "mav0").exists():
        subprocess.run([*CLI, "simulate", "--scenario", "msckf-circle", "--duration", str(60 * minutes),
                        "--render", "--out", str(d)], check=True)
    if not bag.exists():
        subprocess.run([*CLI, "to-bag", str(d), "--out", str(bag)], check=True)
    return d, bag


def at_shares(series: list, shares=(0.25, 0.5, 1.0)) -> list[float]:
    """The RSS [MB] of a series of [index, MB] pairs (or plain MB samples) at the given shares."""
    values = [v[1] if isinstance(v, (list, tuple)) else v for v in series]
    return [values[min(len(values) - 1, max(0, int(round(s * len(values))) - 1))] for s in shares] if values else []


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--backends", nargs="*", default=["isam2", "batch"])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--timeout", type=float, default=7200.0)
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    root = args.data or Path(tmp.name)
    root.mkdir(parents=True, exist_ok=True)
    d, bag = rendered_bag(args.minutes, root)
    calib = ("--calib", str(d / "mav0" / "cam0" / "sensor.yaml"), "--imu-calib", str(d / "mav0" / "imu0" / "sensor.yaml"))
    gt = d / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    print("| back-end | frames | tracking RSS at 25 / 50 / 100% of the frames [MB] | back-end RSS at 25 / 50 / 100% "
          "of the keyframes [MB] | peak RSS [MB] | tracking + init [s] | back-end [s] | real time | ATE [m] | failures (rebuilt, restarted) "
          "| rows with a covariance |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for b in args.backends:
        r = run_one(bag, b, Path(tmp.name) / f"run_{b}", args.timeout, calib, sets=(), gt=gt)
        if "error" in r:
            print(f"| {b} | {r['error']} ||||||||||", flush=True)
            continue
        s = r["summary"]
        track = at_shares(s["features"].get("rss_mb_by_frame", []))
        est = at_shares(s["backend_stats"].get("rss_mb_by_keyframe", []))
        w = s["wall_time_s"]
        print(f"| {b} | {s['frames_processed']} | {' / '.join(f'{v:.0f}' for v in track)} | "
              f"{' / '.join(f'{v:.0f}' for v in est)} | {r['peak_rss_mb']:.0f} | {w['load_s'] + w['init_s']:.0f} | "
              f"{w['backend_s']:.0f} | {s['sequence_s'] / r['wall_s']:.1f}x | {r['ate_m']:.4f} | {r['failures']} | "
              f"{100 * r['covariance_share']:.0f}% |",
              flush=True)


if __name__ == "__main__":
    main()
