"""ROS bag reading: time and memory against the size of the bag (vigraph.io.rosbag).

Bags of EuRoC-sized raw images (752x480 mono8, the shared V1_01's 95 frames cycled at 40 Hz to
reach the size) with V1_01's whole IMU (145.6 s, 200 Hz) and ground truth, written by
``vigraph.io.rosbag_write`` as ROS 1 (EuRoC's format) and ROS 2 MCAP. For each, in a fresh
process: ``read_bag`` (the IMU and ground truth read whole, the image topic indexed) and then
every image read in order (the tracker's access), with the process's peak resident memory,
against a process that imports the same modules and opens the bag without reading it.

    python benchmarks/rosbag_read.py [--frames 5800] [--formats ros1 ros2-mcap] [--keep DIR] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc" / "V1_01_easy"


def _measure(mode: str, bag: str, root: str) -> None:
    """Child process: one measurement, printed as JSON."""
    import resource

    from vigraph.io.dataset import read_bag
    from vigraph.io.rosbag import open_bag
    mav0 = Path(root) / "mav0"
    cal = {"calib": mav0 / "cam0" / "sensor.yaml", "imu_calib": mav0 / "imu0" / "sensor.yaml"}
    import cv2  # noqa: F401 - the decoding's library, loaded in every mode
    out = {}
    t = time.perf_counter()
    if mode == "baseline":
        open_bag(bag).close()
    else:
        ds = read_bag(bag, warn=False, **cal)
        out["read_s"] = time.perf_counter() - t
        out["frames"] = len(ds.frame_t_ns)
        if mode == "images":
            t = time.perf_counter()
            checksum = sum(int(ds.image(i)[240, 376]) for i in range(len(ds.frame_t_ns)))
            out["images_s"] = time.perf_counter() - t
            out["checksum"] = checksum
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def _child(mode: str, bag: Path, root: Path) -> dict:
    res = subprocess.run([sys.executable, __file__, "--measure", mode, str(bag), str(root)], capture_output=True,
                         text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _cycled(ds, n: int, hz: float):
    """The dataset with n frames at hz, its images cycled (the IMU and ground truth as they are)."""
    t = ds.frame_t_ns[0] + (np.arange(n) * 1e9 / hz).astype(np.int64)
    if t[-1] > ds.imu.t_ns[-1]:
        raise SystemExit(f"{n} frames at {hz} Hz outrun the IMU's {(ds.imu.t_ns[-1] - ds.frame_t_ns[0]) * 1e-9:.0f} s")
    paths = tuple(ds.image_paths[k % len(ds.image_paths)] for k in range(n))
    return dataclasses.replace(ds, frame_t_ns=t, image_paths=paths, warnings=())


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=5800, help="images in each bag (5800: a 2.1 GB bag)")
    ap.add_argument("--formats", nargs="+", default=["ros1", "ros2-mcap"], choices=["ros1", "ros2-sqlite3", "ros2-mcap"])
    ap.add_argument("--keep", help="folder to write the bags into (default: a temporary one, removed)")
    ap.add_argument("--out", help="also write the table to this Markdown file")
    ap.add_argument("--measure", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        return _measure(*args.measure)
    from vigraph.io.dataset import read_dataset
    from vigraph.io.rosbag_write import write_bag
    ds = _cycled(read_dataset(SHARED, warn=False), args.frames, 40.0)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="vigraph-bags-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for fmt in args.formats:
        ros = 1 if fmt == "ros1" else 2
        bag = work / ("rec.bag" if ros == 1 else f"rec-{fmt}")
        t = time.perf_counter()
        write_bag(ds, bag, ros=ros, storage=fmt.split("-")[-1], gt="pose")
        write_s = time.perf_counter() - t
        base, index, images = (_child(m, bag, SHARED) for m in ("baseline", "index", "images"))
        assert images["frames"] == args.frames
        rows.append((fmt, _size(bag) / 1e9, write_s, index["read_s"], index["max_rss_mb"] - base["max_rss_mb"],
                     images["images_s"], args.frames / images["images_s"], images["max_rss_mb"] - base["max_rss_mb"],
                     base["max_rss_mb"]))
        if not args.keep:
            import shutil
            shutil.rmtree(bag) if bag.is_dir() else bag.unlink()
    head = ("| bag | size GB | write s | read_bag s | read_bag RSS +MB | all images s | images/s | "
            "with images RSS +MB | baseline RSS MB |\n|---|---|---|---|---|---|---|---|---|")
    lines = [head] + [f"| {r[0]} | {r[1]:.2f} | {r[2]:.0f} | {r[3]:.1f} | {r[4]:.0f} | {r[5]:.1f} | {r[6]:.0f} | "
                      f"{r[7]:.0f} | {r[8]:.0f} |" for r in rows]
    table = "\n".join(lines)
    print(f"{args.frames} frames of 752x480 mono8 ({args.frames * 752 * 480 / 1e9:.2f} GB of pixels), "
          f"{len(ds.imu.t_ns)} IMU samples, {len(ds.ground_truth)} ground-truth poses")
    print(table)
    if args.out:
        Path(args.out).write_text(f"{table}\n")


if __name__ == "__main__":
    main()
