"""Mono against stereo (issue 45, docs/stereo.md): the same simulated rig (two cameras 11 cm
apart, `camera.cameras=2`) run on cam0 alone and on cam0 + cam1 by each back-end of ``--modes``
(the smoother's isam2, fixed-lag, batch; msckf (the hybrid, its default), msckf-pure
(max_slam 0), graph-msckf), through the CLI's pipeline and files. Per dataset: ATE
(posyaw), the Sim3 scale error, the pipeline's wall time and real-time factor.

    python benchmarks/stereo.py [--scenarios msckf-circle replay:V1_03_difficult] [--seeds 1 2 3]
        [--duration 30] [--preset clean|realistic] [--modes isam2 fixed-lag msckf msckf-pure graph-msckf]
        [--render] [--keep DIR] [--rig-offset-ms 25]

``--render``: the rig's images rendered and the pipeline run on them (cam0 tracked, cam1 matched
in the tracker's stream), its wall time the pipeline's; ``--keep DIR``: the simulated datasets
written there and reused when they are (rendering 60 s of two cameras takes minutes);
``--rig-offset-ms T``: an unsynchronised rig beside it (cam1's frames T ms after cam0's,
`camera.rig_offset_ms`: frames of their own, vigraph/rig.py), its stereo ATE in two more columns
(against mono and against the synchronised rig).

(a replay: the shared EuRoC ground truth of that sequence, ../shared/data/euroc/groundtruth.)
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.pipeline import run

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def scenario_of(name: str) -> str:
    if name.startswith("replay:") and not name.endswith(".txt"):
        return f"replay:{SHARED / 'euroc' / 'groundtruth' / (name.split(':', 1)[1] + '.txt')}"
    return name


# a mode's run configuration
MODES = {"isam2": {"smoother.mode": "isam2"}, "fixed-lag": {"smoother.mode": "fixed-lag"},
         "batch": {"smoother.mode": "batch"}, "msckf": {"backend": "msckf"},
         "msckf-pure": {"backend": "msckf", "msckf.max_slam": 0}, "graph-msckf": {"backend": "graph-msckf"}}


def one(d: Path, cameras: list[str], mode: str) -> dict:
    cfg = with_values(RunConfig(), {"cameras": cameras, **MODES[mode]})
    t = time.perf_counter()
    r = run(d, cfg)
    wall = time.perf_counter() - t
    from vigraph.io.dataset import read_ground_truth
    m = evaluate(r.trajectory, read_ground_truth(d), "posyaw").metrics
    seq = r.summary["sequence_s"]
    return {"ate": m["ate"]["translation"]["rmse"], "scale": abs(m.get("scale_error_pct") or 0.0),
            "wall": wall, "rt": seq / wall, "failures": r.summary["failures_recovered"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="*", default=["msckf-circle"])
    ap.add_argument("--seeds", nargs="*", type=int, default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--preset", default="clean")
    ap.add_argument("--modes", nargs="*", default=["isam2"], choices=sorted(MODES))
    ap.add_argument("--render", action="store_true", help="render the images and run from them")
    ap.add_argument("--keep", default=None, help="a folder for the datasets, reused when present")
    ap.add_argument("--rig-offset-ms", type=float, default=0.0, help="also an unsynchronised rig (cam1 this late)")
    args = ap.parse_args()
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="stereo-bench-"))
    late = args.rig_offset_ms > 0
    print("| data | mode | seed | mono ATE [m] | stereo ATE [m] | stereo / mono | scale err mono / stereo [%] | "
          "real time mono / stereo [x] |" + (" unsync. stereo ATE [m] | unsync. / mono | unsync. / sync. |" if late else ""))
    print("|---|---|---|---|---|---|---|---|" + ("---|---|---|" if late else ""))
    ratios, unsync = [], []
    for sc in args.scenarios:
        for seed in args.seeds:
            d = dataset(root, sc, seed, args, 0.0)
            d_late = dataset(root, sc, seed, args, args.rig_offset_ms) if late else None
            for mode in args.modes:
                mono, stereo = one(d, ["cam0"], mode), one(d, ["cam0", "cam1"], mode)
                ratios.append(stereo["ate"] / mono["ate"])
                row = (f"| {sc} | {mode} | {seed} | {mono['ate']:.4f} | {stereo['ate']:.4f} | {ratios[-1]:.2f}x | "
                       f"{mono['scale']:.2f} / {stereo['scale']:.2f} | {mono['rt']:.1f} / {stereo['rt']:.1f} |")
                if late:
                    u = one(d_late, ["cam0", "cam1"], mode)["ate"]
                    unsync.append(u / mono["ate"])
                    row += f" {u:.4f} | {unsync[-1]:.2f}x | {u / stereo['ate']:.2f}x |"
                print(row, flush=True)
    print(f"\nstereo / mono ATE: median {np.median(ratios):.2f}x, worst {max(ratios):.2f}x over {len(ratios)} runs")
    if late:
        print(f"unsynchronised ({args.rig_offset_ms:g} ms) stereo / mono ATE: median {np.median(unsync):.2f}x, "
              f"worst {max(unsync):.2f}x")


def dataset(root: Path, sc: str, seed: int, args, offset_ms: float) -> Path:
    """The simulated rig of scenario ``sc`` and ``seed`` (cam1 ``offset_ms`` late), written
    under ``root`` unless it is there."""
    keys = {"preset": args.preset, "camera.cameras": 2, "camera.render": args.render}
    if offset_ms:
        keys["camera.rig_offset_ms"] = offset_ms
    d = root / (f"{sc.replace(':', '_')}_{seed}_{args.duration:g}s_{args.preset}{'_render' if args.render else ''}"
                + (f"_late{offset_ms:g}ms" if offset_ms else ""))
    if not (d / "mav0").is_dir():
        write_dataset(simulate(scenario_of(sc), with_values(SimConfig(duration=args.duration), keys), seed=seed), d)
    return d


if __name__ == "__main__":
    main()
