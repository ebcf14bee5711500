"""From pixels to trajectory: rendered EuRoC and TUM-VI replays through the KLT, the closed-form
initialisation and every back-end, against the rendered truth. Writes docs/images_e2e.md.

Per sequence (``--duration`` s from the start of the ground truth, the sensor flaws of the
``realistic`` preset, seed 1): the dataset is rendered (mav0/cam0/data/*.jpg, no tracks.csv),
tracked once by the KLT (`vigraph track`'s tracker), then every back-end runs on those tracks
(`vigraph run`'s pipeline: closed-form init, back-end). Reported: ATE (% of distance,
position+yaw alignment on all poses) and RPE; the initialisation's time after the first motion
(the end of its window: when its result exists); tracking statistics against the rendered
truth (vigraph.frontends.sim.truth: features per frame, median track length, the
reprojection error of every observation of a track against the 3-D point under its first
observation: median, 90th percentile, outliers beyond 3 px); the wall time of each stage and
the whole pipeline's real-time factor (tracking + init + back-end). Then one sequence with
each flaw alone on a clean camera (blur, rolling shutter, time offset, JPEG).

    python benchmarks/images_e2e.py [--duration 60] [--sequences V1_01_easy ...] [--no-flaws]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.eval import evaluate
from vigraph.frontends.klt import KltTracker, track_dataset
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.frontends.sim.truth import tracking_errors
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DOCS = Path(__file__).resolve().parents[1] / "docs"
SEQUENCES = {  # name: (ground truth, camera model)
    "V1_01_easy": ("euroc/groundtruth/V1_01_easy.txt", "euroc"),
    "V2_02_medium": ("euroc/groundtruth/V2_02_medium.txt", "euroc"),
    "MH_01_easy": ("euroc/groundtruth/MH_01_easy.txt", "euroc"),
    "MH_03_medium": ("euroc/groundtruth/MH_03_medium.txt", "euroc"),
    "MH_05_difficult": ("euroc/groundtruth/MH_05_difficult.txt", "euroc"),
    "TUM-VI room1": ("tumvi/groundtruth/dataset-room1_512_16.txt", "tumvi"),
}
BACKENDS = {
    "batch": {"backend": "smoother", "smoother.mode": "batch"},
    "isam2": {"backend": "smoother"},
    "msckf": {"backend": "msckf"},
    "graph-msckf": {"backend": "graph-msckf"},
    "imu-only": {"backend": "imu-only"},
}
FLAWS = {  # each alone on a clean rendered camera
    "clean": {},
    "motion blur (8 ms exposure)": {"camera.exposure_ms": 8.0},
    "rolling shutter (30 us/line)": {"camera.line_delay_us": 30.0},
    "time offset (15 ms)": {"camera.time_offset_s": 0.015},
    "JPEG (quality 70)": {"camera.jpeg_quality": 70},
}
FLAW_BACKENDS = ("batch", "isam2", "msckf")
# The analysis written under the tables (kept when the tables are regenerated).
ANALYSIS_MARK = "<!-- analysis: kept by benchmarks/images_e2e.py -->"
# Beyond this reprojection error [px] an observation is an outlier of its track.
OUTLIER_PX = 3.0
# Speed [m/s] above which the vehicle is moving (the first motion: a hand-held camera turns
# and trembles from the start, but only translation makes the scale observable).
MOVING_MPS = 0.1


class TimedKlt(KltTracker):
    """The KLT with wall-clock accounting per stage (Lucas-Kanade is the rest of a step)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.clock = {"gyro prediction": 0.0, "RANSAC (undistortion, E)": 0.0, "detection": 0.0, "step": 0.0}

    def _timed(self, name, fn, *a):
        s = time.perf_counter()
        out = fn(*a)
        self.clock[name] += time.perf_counter() - s
        return out

    def _predict(self, *a):
        return self._timed("gyro prediction", super()._predict, *a)

    def _ransac(self, *a):
        return self._timed("RANSAC (undistortion, E)", super()._ransac, *a)

    def _detect(self, *a):
        return self._timed("detection", super()._detect, *a)

    def step(self, *a):
        return self._timed("step", super().step, *a)


def klt_profile(ds) -> list[str]:
    """Where a tracked frame's time goes: image decoding and the tracker's stages."""
    tr = TimedKlt(ds.camera, None, ds.imu)
    decode = 0.0
    n = len(ds.frame_t_ns)
    for f in range(n):
        s = time.perf_counter()
        img = ds.image(f)
        decode += time.perf_counter() - s
        tr.step(int(ds.frame_t_ns[f]), img)
    c = tr.clock
    lk = c["step"] - c["gyro prediction"] - c["RANSAC (undistortion, E)"] - c["detection"]
    rows = [("image decoding (JPEG)", decode), ("Lucas-Kanade, forward and backward", lk),
            ("gyro prediction", c["gyro prediction"]), ("RANSAC (undistortion, E)", c["RANSAC (undistortion, E)"]),
            ("detection (per cell)", c["detection"])]
    total = decode + c["step"]
    out = ["| stage | ms / frame | share |", "|---|---|---|"]
    out += [f"| {name} | {v / n * 1e3:.2f} | {v / total:.0%} |" for name, v in rows]
    out.append(f"| **all** | {total / n * 1e3:.2f} | {n / total:.0f} frames/s |")
    return out


def first_motion_ns(sim) -> int:
    """The first time the true speed exceeds MOVING_MPS."""
    gt = sim.ground_truth
    moving = np.flatnonzero(np.linalg.norm(gt.v_W, axis=1) > MOVING_MPS)
    return int(gt.t_ns[moving[0]]) if len(moving) else int(gt.t_ns[0])


def tracking_stats(sim, tracks, klt_s: float) -> dict:
    e = tracking_errors(sim, tracks)
    later = e[e > 0]
    return {"features_per_frame": float(np.mean(tracks.features_per_frame())),
            "track_length": float(np.median(tracks.track_lengths())),
            "err_median": float(np.nanmedian(later)), "err_p90": float(np.nanpercentile(later, 90)),
            "outliers": float(np.mean(later > OUTLIER_PX)), "klt_fps": tracks.n_frames / klt_s}


def render_and_track(sim, profile: list | None = None):
    """Render ``sim`` to a temporary dataset and track it with the KLT: (the dataset with its
    images read, the tracks, render seconds, KLT seconds); ``profile`` gets the KLT's stage
    table (klt_profile) appended."""
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        write_dataset(sim, Path(d) / "ds")
        render_s = time.perf_counter() - t
        ds = read_dataset(Path(d) / "ds")
        t = time.perf_counter()
        tracks, _ = track_dataset(ds)
        klt_s = time.perf_counter() - t
        if profile is not None:
            profile.extend(klt_profile(ds))
    return ds, tracks, render_s, klt_s


def one_sequence(name: str, gt: Path, model: str, sim_values: dict, duration: float, backends,
                 profile: list | None = None) -> tuple:
    cfg = with_values(SimConfig(duration=duration), {"camera.model": model, **sim_values})
    sim = simulate(f"replay:{gt}", cfg, seed=1)
    ds, tracks, render_s, klt_s = render_and_track(sim, profile)
    track = tracking_stats(sim, tracks, klt_s)
    track["render_fps"] = len(sim.frame_t_ns) / render_s
    ds = dataclasses.replace(ds, tracks=tracks)
    moved = first_motion_ns(sim)
    rows = {}
    for label in backends:
        try:
            r = run(ds, with_values(RunConfig(), BACKENDS[label]))
        except Exception as e:  # report, do not stop the table
            rows[label] = {"error": str(e).splitlines()[0][:90]}
            continue
        ev = evaluate(r.trajectory, sim.ground_truth, "posyaw")
        m = ev.metrics
        rpe = [x["translation_pct"]["mean"] for x in m.get("rpe", [])]
        w = r.summary["wall_time_s"]
        rows[label] = {"ate_pct": m["ate_pct_of_distance"], "ate_m": m["ate"]["translation"]["rmse"],
                       "rpe_pct": float(np.mean(rpe)) if rpe else float("nan"), "distance": m["path_length_m"],
                       "init_after_motion_s": (int(r.init.frame_t_ns[-1]) - moved) * 1e-9,
                       "init_s": w["init_s"], "backend_s": w["backend_s"],
                       "pipeline_rt": r.summary["sequence_s"] / (klt_s + w["init_s"] + w["backend_s"])}
    return track, rows, klt_s


def fmt(x, f="{:.3f}"):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f.format(x)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequences", nargs="*", default=list(SEQUENCES))
    ap.add_argument("--flaw-sequence", default="V2_02_medium")
    ap.add_argument("--no-flaws", action="store_true")
    ap.add_argument("--out", default=str(DOCS / "images_e2e.md"))
    args = ap.parse_args()
    lines = ["# From pixels to trajectory (rendered images)", "",
             f"`python benchmarks/images_e2e.py --duration {args.duration:g}` on this 2-core machine. "
             "Rendered replays with the `realistic` preset (shot and read noise, exposure changes, 4 ms "
             "motion blur, 1 ms frame jitter, 1% dropped frames, JPEG quality 92, 2% IMU interval jitter; "
             "global shutter, synchronised), seed 1, default configuration everywhere (1 px pixel noise). "
             "ATE after position+yaw alignment on all poses; init = when the first window that passes "
             f"ends, after the first motion (speed above {MOVING_MPS:g} m/s); tracking errors against the rendered truth (the 3-D point "
             f"under a track's first observation, reprojected), outliers beyond {OUTLIER_PX:g} px; "
             "real-time factor of the whole pipeline = data seconds / (KLT + init + back-end seconds).", ""]
    ahead = ["| sequence | back-end | distance [m] | ATE rmse [m] | ATE % dist | RPE mean [%] | init after motion [s] "
             "| init [s] | back-end [s] | pipeline x real time |", "|---|---|---|---|---|---|---|---|---|---|"]
    thead = ["| sequence | features / frame | median track length | error median / p90 [px] | outliers > 3 px "
             "| KLT frames/s | render frames/s |", "|---|---|---|---|---|---|---|"]
    arows, trows = [], []

    def emit(seq, track, rows):
        trows.append(f"| {seq} | {track['features_per_frame']:.0f} | {track['track_length']:.0f} | "
                     f"{track['err_median']:.2f} / {track['err_p90']:.2f} | {100 * track['outliers']:.1f}% | "
                     f"{track['klt_fps']:.0f} | {track['render_fps']:.1f} |")
        for label, x in rows.items():
            if "error" in x:
                arows.append(f"| {seq} | {label} | failed: {x['error']} | | | | | | | |")
                continue
            arows.append(f"| {seq} | {label} | {x['distance']:.1f} | {x['ate_m']:.4f} | {x['ate_pct']:.3f} | "
                         f"{fmt(x['rpe_pct'])} | {x['init_after_motion_s']:.1f} | {x['init_s']:.1f} | "
                         f"{x['backend_s']:.1f} | {x['pipeline_rt']:.1f} |")
        print("\n".join(thead + trows[-1:] + ahead + arows[-len(rows):]), flush=True)

    profile: list[str] = []
    for i, seq in enumerate(args.sequences):
        gt, model = SEQUENCES[seq]
        track, rows, _ = one_sequence(seq, SHARED / gt, model, {"preset": "realistic"}, args.duration, BACKENDS,
                                      profile if i == 0 else None)
        emit(seq, track, rows)
    lines += ["## Tracking against the rendered truth", ""] + thead + trows
    lines += ["", "## Accuracy, initialisation and speed", ""] + ahead + arows
    lines += ["", f"## Where the tracking time goes ({args.sequences[0]}, 752x480)", ""] + profile
    if not args.no_flaws:
        trows, arows = [], []
        gt, model = SEQUENCES[args.flaw_sequence]
        for flaw, values in FLAWS.items():
            track, rows, _ = one_sequence(flaw, SHARED / gt, model, {"camera.render": True, **values},
                                          args.duration, FLAW_BACKENDS)
            emit(flaw, track, rows)
        lines += ["", f"## One flaw at a time ({args.flaw_sequence}, otherwise clean)", ""] + thead + trows
        lines += [""] + ahead + arows
    out = Path(args.out)
    kept = ""  # the written analysis below the tables survives a rerun
    if out.exists() and ANALYSIS_MARK in out.read_text():
        kept = ANALYSIS_MARK + out.read_text().split(ANALYSIS_MARK, 1)[1]
    out.write_text("\n".join(lines) + "\n\n" + kept)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
