"""vigraph against OpenVINS on identical measurements: OpenVINS's own simulation (a peer set:
measurements made by OpenVINS's simulator in the ASL layout, with OpenVINS's estimates on exactly
those measurements in ``openvins/<configuration>/openvins.tum`` and its timings in
``openvins_timing.json``).

Every vigraph back-end runs on the set with its defaults (the msckf with its 20 SLAM features,
docs/hybrid_msckf.md; and ``msckf-pure``: ``msckf.max_slam: 0``), told the set's pixel noise
(``--pixel-noise``, 1 px for OpenVINS's simulator); vigraph initialises itself, OpenVINS was
started from the true state. Per estimator: ATE (position+yaw on all its poses), RPE (mean
translation error over 10-50% of the path), NEES of position and orientation (the estimate
aligned on its FIRST pose - a filter's gauge - then the median over time and the share of the
poses inside the 95% chi-square bounds of 3 dof; OpenVINS's TUM files carry no covariance) and
the estimator's wall time (vigraph: the back-end; OpenVINS: its estimator, from its timing file).

    python benchmarks/peer_openvins.py [--dataset DIR] [--backends ...] [--repeat N] [--out docs/peer_openvins.md]

``--repeat N``: each back-end N times in one process, its times the median of the runs after the
first (warm, as OpenVINS's target reads; this machine's speed drifts by up to 1.6x within a
sitting, so one run's time says little).

``--images [DIR]``: the images set instead (../shared/data/peer/openvins_images_V2_02: OpenVINS
with its own KLT and dynamic initialisation on vigraph's rendering of V2_02). The rendering in
DIR is reused (it must be the one that set's README names: V2_02's replay, 60 s, preset
``realistic``, seed 3), else rendered there with that README's command. Every back-end then runs
from the images (the KLT, the closed form, the back-end) at the run's defaults; the table adds
the whole pipeline's time (vigraph: the run from reading the images to its summary, the KLT
tracking in a process of its own beside the initialisation and the back-end; OpenVINS: its image
loading and estimator loop) and vigraph's stages (which overlap).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.config import with_values
from vigraph.eval import evaluate
from vigraph.eval import metrics as M
from vigraph.io.dataset import read_dataset
from vigraph.io.tum import read_tum
from vigraph.pipeline import run

from filter_vs_smoother import config  # noqa: E402  (the benchmarks' shared back-end labels)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DEFAULT = SHARED / "peer" / "openvins_sim_MH_03_medium"
IMAGES_PEER = SHARED / "peer" / "openvins_images_V2_02"
IMAGES_TRUTH = SHARED / "euroc" / "groundtruth" / "V2_02_medium.txt"
# the images set's rendering (its README's command)
RENDER = ["--duration", "60", "--render", "--preset", "realistic", "--seed", "3"]
DEFAULT_RENDERING = Path(tempfile.gettempdir()) / "vigraph_V202_render"
BACKENDS = ["imu-only", "msckf", "msckf-pure", "graph-msckf", "fixed-lag", "isam2", "batch"]
# labels that are a back-end with settings of their own
VARIANTS = {"msckf-pure": ("msckf", {"msckf.max_slam": 0})}
HEADER = ["| estimator | poses | ATE rmse [m] | ATE % dist | RPE mean [%] | NEES pos (median) | "
          "NEES pos inside 95% | NEES rot (median) | NEES rot inside 95% | time [s] |",
          "|---|---|---|---|---|---|---|---|---|---|"]


def timings(summary: dict) -> dict:
    """A run's wall times [s] (summary.json): its stages, the whole run (``pipeline_s``), the
    tracker's (``tracking_s``: to its last frame when it streamed, else loading and tracking) and
    the back-end's own (``estimator_s``: less its waits for the tracker's frames)."""
    wall = summary["wall_time_s"]
    features = summary.get("features")  # (a dict when the run tracked the images)
    streamed = features.get("streamed") if isinstance(features, dict) else None
    waited = streamed["waited_s"]["backend"] if streamed else 0.0
    return {**wall, "pipeline_s": summary["pipeline_s"],
            "tracking_s": streamed["tracking_s"] if streamed else wall["load_s"],
            "estimator_s": wall["backend_s"] - waited}


def metrics(traj, gt) -> dict:
    """ATE, RPE and NEES summaries of one estimate against the ground truth."""
    ev = evaluate(traj, gt, "posyaw")
    m = ev.metrics
    rpe = [x["translation_pct"]["mean"] for x in m.get("rpe", [])]
    out = {"poses": len(traj.t_ns), "ate": m["ate"]["translation"]["rmse"], "ate_pct": m["ate_pct_of_distance"],
           "rpe": float(np.mean(rpe)) if rpe else None}
    first = evaluate(traj, gt, "posyaw", n_first=1)
    lo, hi = M.nees_bounds(3)
    for k, v in (M.nees(first.est, first.gt) or {}).items():
        out[f"nees_{k}"] = (float(np.median(v)), float(np.mean((v >= lo) & (v <= hi))))
    return out


def row(name: str, x: dict, seconds: float | None) -> str:
    def f(v, fmt):
        return "-" if v is None or not np.isfinite(v) else fmt.format(v)
    p = x.get("nees_position", (None, None))
    o = x.get("nees_orientation", (None, None))
    return (f"| {name} | {x['poses']} | {x['ate']:.4f} | {x['ate_pct']:.4f} | {f(x['rpe'], '{:.3f}')} | "
            f"{f(p[0], '{:.2f}')} | {f(p[1] and 100 * p[1], '{:.0f}%')} | {f(o[0], '{:.2f}')} | "
            f"{f(o[1] and 100 * o[1], '{:.0f}%')} | {f(seconds, '{:.2f}')} |")


def rendering(root: Path) -> Path:
    """The images set's rendering in ``root``: reused when it is the one the set's README names,
    rendered there when ``root`` holds nothing; anything else is refused (not overwritten)."""
    sim = root / "mav0" / "sim.yaml"
    if not root.exists() or not any(root.iterdir()):
        cmd = [sys.executable, "-c", "from vigraph.cli import entry; entry()", "simulate", "--scenario",
               f"replay:{IMAGES_TRUTH}", *RENDER, "--out", str(root)]
        print(f"rendering the images set into {root} ...", file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True)
    import yaml
    meta = yaml.safe_load(sim.read_text()) if sim.exists() else {}
    if not (str(meta.get("scenario", "")).endswith("V2_02_medium.txt") and meta.get("seed") == 3
            and float(meta.get("config", {}).get("duration", 0)) == 60.0
            and (root / "mav0" / "cam0" / "data").is_dir()):
        sys.exit(f"{root}: not the images set's rendering (V2_02 replay, 60 s, seed 3, with images): "
                 "give an empty or new folder to render it")
    return root


def peers(root: Path, images: bool) -> list:
    """[(label, OpenVINS's estimate, its timing)] of the set."""
    if images:
        return [("OpenVINS (its KLT and initialiser)", IMAGES_PEER / "openvins.tum",
                 json.loads((IMAGES_PEER / "openvins_timing.json").read_text()))]
    out = []
    for tum in sorted((root / "openvins").glob("*/openvins.tum")):
        timing = json.loads((tum.parent / "openvins_timing.json").read_text()) \
            if (tum.parent / "openvins_timing.json").exists() else {}
        out.append((f"OpenVINS {tum.parent.name}", tum, timing))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=str(DEFAULT), help="a peer set (ASL layout with openvins/)")
    ap.add_argument("--images", nargs="?", const=str(DEFAULT_RENDERING), metavar="DIR",
                    help=f"the images set, its rendering in DIR (default {DEFAULT_RENDERING}; rendered there "
                         "when empty)")
    ap.add_argument("--backends", nargs="*", default=BACKENDS)
    ap.add_argument("--pixel-noise", type=float, default=1.0)
    ap.add_argument("--out", help="also write the table to this markdown file")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="run each back-end N times in this process; its times are the median of the runs "
                         "after the first (warm: the kernels loaded, the caches filled; the estimate is the "
                         "same every run)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    images = args.images is not None
    root = rendering(Path(args.images)) if images else Path(args.dataset)
    ds = read_dataset(root)
    gt = ds.ground_truth
    repeat = f" --repeat {args.repeat}" if args.repeat > 1 else ""
    if images:
        lines = ["# vigraph against OpenVINS end to end on vigraph's rendered images", "",
                 f"`python benchmarks/peer_openvins.py --images{repeat}`. The rendering `{root.name}` of V2_02 (60 s, preset "
                 "realistic, seed 3); OpenVINS with its own KLT and initialiser "
                 f"({IMAGES_PEER.relative_to(SHARED.parent)}), vigraph from the images with its defaults (its KLT, "
                 "the closed form from the first frame, the back-end). ATE after position+yaw alignment on all "
                 "poses; NEES as below; time: the estimator (vigraph: the back-end's wall time less its waits for "
                 "the tracker's frames; OpenVINS: its whole estimator, its KLT included); pipeline: vigraph's run from "
                 "reading the dataset to its summary (the KLT tracks in a process of its own while the closed form and "
                 "the back-end run, klt.stream; the last column: the tracker's wall time to its last frame, the "
                 "initialisation's and the back-end's, which overlap it), OpenVINS's image loading and estimator loop. "
                 "Wall times on the shared 2-core machine"
                 + (f", vigraph's the median of {args.repeat - 1} warm runs after a first" if args.repeat > 1 else "")
                 + ".", "",
                 HEADER[0] + " pipeline [s] | KLT / init / back-end [s] |", HEADER[1] + "---|---|"]
    else:
        lines = ["# vigraph against OpenVINS on OpenVINS's own simulation", "",
                 f"`python benchmarks/peer_openvins.py{repeat} --out docs/peer_openvins.md`. Peer set `{root.name}`: "
                 f"{ds.tracks.n_frames} frames, {(ds.tracks.frame_t_ns[-1] - ds.tracks.frame_t_ns[0]) * 1e-9:.1f} s, "
                 f"pixel noise told to vigraph {args.pixel_noise:g} px. OpenVINS started from the true state, vigraph "
                 "initialises itself. ATE after position+yaw alignment on all poses; NEES after alignment on the "
                 "first pose, its median over time and the share of poses inside the 95% bounds of 3 dof "
                 "(0.22-9.35); time: the estimator's wall time (vigraph: the back-end"
                 + (f", the median of {args.repeat - 1} warm runs after a first" if args.repeat > 1 else "")
                 + ").", "", *HEADER]
    print("\n".join(lines), flush=True)
    for label, tum, timing in peers(root, images):
        lines.append(row(label, metrics(read_tum(tum), gt), timing.get("estimator_wall_s"))
                     + (f" {timing.get('loop_wall_s', float('nan')):.2f} | - |" if images else ""))
        print(lines[-1], flush=True)
    for label in args.backends:
        started = time.perf_counter()
        try:
            runs = []
            with tempfile.TemporaryDirectory() as d:
                base, extra = VARIANTS.get(label, (label, {}))
                for k in range(args.repeat):
                    r = run(ds, with_values(config(base, args.pixel_noise), extra), Path(d) / f"run{k}")
                    runs.append(r.summary)
        except Exception as e:  # report, do not stop the table
            lines.append(f"| vigraph {label} | failed: {str(e).splitlines()[0][:80]} | | | | | | | | |"
                     + (" | |" if images else ""))
            print(lines[-1], flush=True)
            continue
        wall = time.perf_counter() - started
        warm = runs[1:] or runs
        stages = {k: float(np.median([timings(x).get(k, 0.0) for x in warm])) for k in timings(runs[-1])}
        each = " / ".join(f"{stages[k]:.2f}" for k in ("tracking_s", "init_s", "backend_s"))
        lines.append(row(f"vigraph {label}", metrics(r.trajectory, gt), stages["estimator_s"])
                     + (f" {stages['pipeline_s']:.2f} | {each} |" if images else ""))
        print(lines[-1], f"(whole run {wall:.1f} s)", file=sys.stderr, flush=True)
        print(lines[-1], flush=True)
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
