"""Fixed-lag (and iSAM2) memory and update time over a long simulated sequence.

A 10-minute msckf-circle simulation (EuRoC noise, 0.5 px); the resident memory after each
keyframe (sampled) and the per-keyframe update time (median, p95) of the fixed-lag smoother,
and of iSAM2 for contrast (its graph grows with the sequence).

    python benchmarks/smoother_memory.py [--duration 600] [--modes fixed-lag isam2]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.pipeline import run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--modes", nargs="*", default=["fixed-lag", "isam2"])
    args = ap.parse_args()
    sim = simulate("msckf-circle", SimConfig(duration=args.duration), seed=1)
    with tempfile.TemporaryDirectory() as d:
        write_dataset(sim, Path(d) / "ds")
        print("| mode | keyframes | RSS at 10% / 25% / 50% / 75% / 100% of the run [MB] | peak RSS [MB] | "
              "update median / p95 [ms] | real-time factor |")
        print("|---|---|---|---|---|---|")
        for mode in args.modes:
            cfg = with_values(RunConfig(), {"init.pixel_noise": 0.5, "smoother.pixel_noise": 0.5,
                                            "smoother.mode": mode, "smoother.covariances": False})
            r = run(Path(d) / "ds", cfg)
            st = r.summary["backend_stats"]
            rss = np.array(st.get("rss_mb_by_keyframe") or [])
            from vigraph.backends.smoother import runner  # noqa: F401 (for the raw series below)
            qs = [rss[min(len(rss) - 1, int(q * (len(rss) - 1)))] for q in (0.1, 0.25, 0.5, 0.75, 1.0)] if len(rss) else []
            print(f"| {mode} | {st['keyframes']} | " + " / ".join(f"{x:.0f}" for x in qs)
                  + f" | {st['peak_rss_mb']:.0f} | {st['update_ms_median']:.1f} / {st['update_ms_p95']:.1f} | "
                  f"{r.summary['realtime_factor']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
