"""iSAM2 under a rolling shutter over seeds (docs/camera_model.md "Rolling shutter in iSAM2"):
12 s msckf-circles with a 30 us/row readout (14.4 ms) and the same scene with a global
shutter; iSAM2's ATE (SE3) and whole-run time with the rows modelled, relinearisation
considered every 10th update and every update (smoother.rolling_shutter_relinearize_skip).

    python benchmarks/rolling_shutter_seeds.py [--seeds 5 6 7 8 9 10 11 12] [--duration 12]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

LINE_DELAY_US = 30.0


def ate(d: Path, skip: int) -> tuple[float, float, bool]:
    """(ATE [m], whole-run time [s], diverged) of iSAM2 on dataset ``d``."""
    ds = read_dataset(d, warn=False)
    cfg = with_values(RunConfig(backend="smoother"), {"smoother.mode": "isam2", "camera.estimate_time_offset": False,
                                                      "smoother.rolling_shutter_relinearize_skip": skip})
    t = time.perf_counter()
    r = run(ds, cfg)
    took = time.perf_counter() - t
    m = evaluate(r.trajectory, ds.ground_truth, "se3").metrics
    return m["ate"]["translation"]["rmse"], took, r.summary.get("diverged_at_s") is not None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", nargs="*", type=int, default=[5, 6, 7, 8, 9, 10, 11, 12])
    ap.add_argument("--duration", type=float, default=12.0)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="rs-seeds-"))
    print("| seed | RS, skip 10 [m] | RS, skip 1 [m] | GS [m] | RS skip 1 / GS |")
    print("|---|---|---|---|---|")
    for seed in args.seeds:
        for name, delay in (("rolling", LINE_DELAY_US), ("global", 0.0)):
            sim = simulate("msckf-circle", with_values(SimConfig(duration=args.duration),
                                                       {"camera.line_delay_us": delay}), seed=seed)
            write_dataset(sim, root / f"{name}{seed}")
        r10, r1 = ate(root / f"rolling{seed}", 10), ate(root / f"rolling{seed}", 1)
        gs = ate(root / f"global{seed}", 1)  # a global shutter does not read the key

        def cell(a):
            return f"{a[0]:.4f} ({a[1]:.1f} s){', diverged' if a[2] else ''}"
        print(f"| {seed} | {cell(r10)} | {cell(r1)} | {cell(gs)} | {r1[0] / gs[0]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
