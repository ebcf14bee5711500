"""KLT frontend: speed on the real 752x480 EuRoC images, the V1_01 track statistics, and the
synthetic textured-plane accuracy. Prints a table.

    python benchmarks/klt.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.test_klt import plane_tracking_errors, textured_plane_sequence  # noqa: E402
from vigraph.config import KltConfig  # noqa: E402
from vigraph.frontends.klt import KltTracker, track_dataset  # noqa: E402
from vigraph.io.dataset import read_dataset  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"


def main():
    ds = read_dataset(SHARED / "euroc" / "V1_01_easy")
    imgs = [ds.image(i) for i in range(len(ds.frame_t_ns))]
    best = 0.0
    for _ in range(3):
        tr = KltTracker(ds.camera, KltConfig(), ds.imu)
        t = time.perf_counter()
        for i, im in enumerate(imgs):
            tr.step(int(ds.frame_t_ns[i]), im)
        best = max(best, len(imgs) / (time.perf_counter() - t))
    tracks, st = track_dataset(ds)
    d = [np.linalg.norm(uv[-1] - uv[0]) for uv in (tracks.track(t)[1] for t in tracks.track_ids) if len(uv) >= 10]
    print("| quantity | value |\n|---|---|")
    print(f"| frames per second, 752x480, gyro-aided (best of 3, images in memory) | {best:.0f} |")
    print(f"| features per frame (V1_01, 95 frames) | {np.mean(st.features_per_frame):.1f} |")
    print(f"| median track length [frames] | {np.median(tracks.track_lengths()):.0f} |")
    print(f"| RANSAC inlier ratio | {100 * np.mean(st.ransac_inlier_ratios):.1f}% |")
    print(f"| lost by LK / forward-backward / RANSAC | {st.lost_lk} / {st.lost_fb} / {st.lost_ransac} |")
    print(f"| track displacement over the slice, median / p90 / max [px] (tracks >= 10 frames) | "
          f"{np.median(d):.2f} / {np.percentile(d, 90):.2f} / {np.max(d):.2f} |")
    rng = np.random.default_rng(12345)
    errs, swaps = plane_tracking_errors(*textured_plane_sequence(rng))
    print(f"| synthetic plane: median / p95 error [px], identity swaps | "
          f"{np.median(errs):.3f} / {np.percentile(errs, 95):.3f}, {swaps} |")


if __name__ == "__main__":
    main()
