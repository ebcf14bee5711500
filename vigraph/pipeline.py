"""run(dataset, config) -> RunResult: frontend -> closed-form init -> back-end -> outputs.

1. Features: cam0/tracks.csv (the image tracker when there is none, once it exists).
2. Initialisation: the closed form on successive windows from t0 (stride ``init.stride``)
   until one passes its guards, as VINS-Mono and ORB-SLAM3 retry; none within
   ``init_search_s`` is an error that says why (the reasons of the windows tried).
3. Back-end from the initialisation window's first frame (batch: from the sequence start).
4. The run directory (DESIGN.md): trajectory.tum, states.csv, init.json, summary.json,
   config.yaml, each written atomically.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .config import RunConfig, dump_yaml, to_dict
from .errors import DatasetError, VigraphError
from .init import make_window, try_initialize, window_frames
from .io.atomic import write_text_atomic
from .io.euroc import Dataset, read_dataset
from .io.states import write_states
from .io.tum import write_tum
from .types import FeatureTracks, InitResult, Trajectory

BACKENDS = ("smoother", "msckf", "graph-msckf")


@dataclass(frozen=True, eq=False)
class RunResult:
    trajectory: Trajectory
    init: InitResult
    summary: dict
    out_dir: Path | None


def _time_range(ds: Dataset, tracks: FeatureTracks, cfg: RunConfig) -> tuple[int, int]:
    t_start = max(int(ds.imu.t_ns[0]), int(tracks.frame_t_ns[0]))
    first = int(np.searchsorted(tracks.frame_t_ns, t_start + int(round(cfg.t0 * 1e9))))
    if first >= tracks.n_frames:
        raise VigraphError(f"--t0 {cfg.t0} s is after the last frame")
    if cfg.duration > 0:
        last = int(np.searchsorted(tracks.frame_t_ns, tracks.frame_t_ns[first] + int(cfg.duration * 1e9),
                                   side="right")) - 1
    else:
        last = tracks.n_frames - 1
    # the IMU must cover every processed frame
    last = min(last, int(np.searchsorted(tracks.frame_t_ns, ds.imu.t_ns[-1], side="right")) - 1)
    return first, last


def find_init(ds: Dataset, tracks: FeatureTracks, first: int, last: int, cfg: RunConfig):
    """(InitResult, its first frame) of the first window that passes the guards."""
    icfg = cfg.init
    span = (icfg.frames - 1) * icfg.frame_step
    t_limit = tracks.frame_t_ns[first] + int(cfg.init_search_s * 1e9)
    reasons = Counter()
    tried = 0
    s = first
    while s + span <= last and tracks.frame_t_ns[s] <= t_limit:
        frames = s + icfg.frame_step * np.arange(icfg.frames)
        win = make_window(tracks, ds.camera, frames, icfg.pixel_noise, icfg.min_track_length, icfg.max_features)
        r = try_initialize(ds.imu, win, ds.imu_noise, icfg)
        tried += 1
        if r.ok:
            return r, s, tried, reasons
        reasons[r.status] += 1
        s += icfg.stride
    why = ", ".join(f"{k} x{v}" for k, v in reasons.most_common()) or (
        f"no complete window: {last - first + 1} frames in range, a window spans {span + 1} "
        f"(init.frames {icfg.frames} every {icfg.frame_step})")
    hint = ""
    if reasons and reasons.most_common(1)[0][0] == "no_excitation":
        hint = ": no window with enough acceleration"
    raise VigraphError(f"initialisation failed in {cfg.init_search_s:g} s ({tried} windows{hint}; "
                       f"{why})")


def run(dataset: str | Path | Dataset, cfg: RunConfig | None = None, out_dir: str | Path | None = None,
        overwrite: bool = False, progress: bool = False) -> RunResult:
    cfg = cfg or RunConfig()
    if cfg.backend not in BACKENDS:
        raise VigraphError(f"unknown backend {cfg.backend!r} (one of {', '.join(BACKENDS)})")
    timings = {}
    t = time.perf_counter()
    ds = dataset if isinstance(dataset, Dataset) else read_dataset(dataset)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and out.exists() and any(out.iterdir()) and not overwrite:
        raise VigraphError(f"{out} already exists and is not empty (choose another --out or pass --overwrite)")
    tracks = ds.tracks
    klt_stats = None
    if tracks is None:  # no tracks.csv: track the images
        from .frontends.klt import track_dataset
        tracks, klt_stats = track_dataset(ds, progress=progress)
    timings["load_s"] = time.perf_counter() - t
    first, last = _time_range(ds, tracks, cfg)

    t = time.perf_counter()
    init, init_frame, tried, reasons = find_init(ds, tracks, first, last, cfg)
    timings["init_s"] = time.perf_counter() - t

    from .backends.seed import naive_seed, seed_from_init
    seed = seed_from_init(init)
    if cfg.backend == "smoother" and not cfg.smoother.use_init_priors:
        seed = naive_seed(init.t0_ns)  # GTSAM's examples: identity rotation, zero velocity
    t = time.perf_counter()
    bar = None
    if progress:
        from .progress import bar as make_bar
        bar = lambda it: make_bar(it, desc=f"{cfg.backend} keyframes")  # noqa: E731
    if cfg.backend == "smoother":
        from .backends.smoother import run_smoother
        res = run_smoother(ds.imu, ds.imu_noise, ds.camera, tracks, seed, init_frame, last,
                           cfg.init.gravity, cfg.smoother, bar)
        traj, stats = res.trajectory, res.stats
    elif cfg.backend == "msckf":
        from .backends.msckf import run_msckf
        traj, stats = run_msckf(ds.imu, ds.imu_noise, ds.camera, tracks, seed, init_frame, last,
                                cfg.init.gravity, cfg.msckf, bar)
    elif cfg.backend == "graph-msckf":
        from .backends.smoother.graph_msckf import run_graph_msckf, run_graph_msckf_model
        if cfg.graph_msckf.factors == "msckf":
            traj, stats = run_graph_msckf_model(ds.imu, ds.imu_noise, ds.camera, tracks, seed, init_frame,
                                                last, cfg.init.gravity, cfg.msckf, bar)
        elif cfg.graph_msckf.factors == "smoother":
            traj, stats = run_graph_msckf(ds.imu, ds.imu_noise, ds.camera, tracks, seed, init_frame, last,
                                          cfg.init.gravity, cfg.smoother, cfg.graph_msckf, bar)
        else:
            raise VigraphError(f"graph_msckf.factors {cfg.graph_msckf.factors!r} is not one of smoother, msckf")
    else:
        raise VigraphError(f"backend {cfg.backend!r} is not one of smoother, msckf, graph-msckf")
    timings["backend_s"] = time.perf_counter() - t
    if "update_ms" in stats:
        ms = stats.pop("update_ms")
        stats["update_ms_median"] = float(np.median(ms)) if ms else None
        stats["update_ms_p95"] = float(np.percentile(ms, 95)) if ms else None
    duration = (traj.t_ns[-1] - traj.t_ns[0]) * 1e-9 if len(traj) > 1 else 0.0
    summary = {
        "vigraph": __version__, "dataset": str(ds.root), "backend": cfg.backend,
        "mode": cfg.smoother.mode if cfg.backend == "smoother" else None,
        "fej": cfg.msckf.fej if cfg.backend == "msckf" else None,
        "frames_processed": int(len(traj)), "frames_in_range": int(last - first + 1),
        "first_frame_t_ns": int(traj.t_ns[0]), "init_frame_t_ns": int(init.t0_ns),
        "init_windows_tried": tried, "init_failures": dict(reasons),
        "sequence_s": float(duration), "wall_time_s": timings,
        "realtime_factor": float(duration / timings["backend_s"]) if timings["backend_s"] > 0 else None,
        "failures_recovered": int(stats.get("failures_recovered", 0)),
        "backend_stats": stats, "dataset_warnings": list(ds.warnings),
        "features": "cam0/tracks.csv" if klt_stats is None else {
            "source": "KLT tracker", "missing_images": klt_stats.missing_images,
            "bad_images": klt_stats.bad_images,
            "features_per_frame": float(np.mean(klt_stats.features_per_frame)) if klt_stats.features_per_frame else 0.0},
    }
    result = RunResult(traj, init, summary, out)
    if out is not None:
        write_run(out, result, cfg)
    return result


def init_json(init: InitResult) -> dict:
    def arr(a):
        return [None if not np.isfinite(x) else float(x) for x in np.ravel(a)]
    return {"status": init.status, "message": init.message, "branch": init.branch,
            "window": {"t0_ns": init.t0_ns, "frames": len(init.frame_t_ns), "duration_s": init.window_s,
                       "frame_t_ns": [int(x) for x in init.frame_t_ns]},
            "v_B0": arr(init.v_B0), "g_B0": arr(init.g_B0), "roll_rad": init.roll, "pitch_rad": init.pitch,
            "b_a": arr(init.b_a), "b_g": arr(init.b_g), "g_norm": init.g_norm,
            "n_features": int(len(init.feature_ids)), "residual": init.residual, "rank": init.rank,
            "condition": init.condition, "cov_labels": ["vx", "vy", "vz", "roll", "pitch", "bax", "bay",
                                                        "baz", "bgx", "bgy", "bgz"],
            "cov": [arr(r) for r in init.cov], "notes": list(init.notes),
            "timings_ms": {k: float(v) for k, v in init.timings_ms.items()}}


def write_run(out: Path, result: RunResult, cfg: RunConfig) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.tum", result.trajectory)
    write_states(out / "states.csv", result.trajectory)
    write_text_atomic(out / "init.json", json.dumps(init_json(result.init), indent=2))
    write_text_atomic(out / "summary.json", json.dumps(_clean(result.summary | {"config": to_dict(cfg)}), indent=2))
    write_text_atomic(out / "config.yaml", dump_yaml(cfg))


def _clean(x):
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
