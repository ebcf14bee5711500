"""The ``vigraph`` command: thin argparse wrappers over library functions.

A user error (bad input, bad option, an undeterminable state) prints one line
``vigraph: error: ...`` on stderr and exits with code 2; warnings print as
``vigraph: warning: ...``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

from . import __version__
from .errors import VigraphError, show_warning

# Heavy modules (numpy, scipy, the back-ends) are imported inside the commands, after main()
# has taken over Ctrl-C: an interrupt during the imports is one line too.

EXIT_USAGE = 2
EXIT_FAILURE = 1  # the machine ran out of something (memory), not a user error
EXIT_INTERRUPTED = 130


def topics_of(args) -> dict:
    """The ROS bag topics given on the command line (vigraph.io.rosbag.topics_of)."""
    from .io.rosbag import topics_of as _topics_of
    return _topics_of(args)


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors on one line and exits 2 (no usage dump)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        print(f"vigraph: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _config(cls, args, flags: dict):
    """The config of a command: defaults, then the --config YAML file, then the flags that were
    given (a flag overrides the file only when given: ``flags`` maps a config key to the
    flag's value, None = not given), then --set overrides."""
    from .config import apply_overrides, load_yaml_config, with_values
    cfg = load_yaml_config(cls, args.config) if getattr(args, "config", None) else cls()
    cfg = with_values(cfg, {k: v for k, v in flags.items() if v is not None})
    return apply_overrides(cfg, getattr(args, "set", None) or [])


def _sim_config(args):
    from .config import SimConfig
    return _config(SimConfig, args, {"preset": args.preset, "duration": args.duration,
                                     "camera.render": True if args.render else None,
                                     "camera.cameras": getattr(args, "cameras", None)})


def cmd_simulate(args) -> int:
    """vigraph simulate: a scenario into an ASL dataset folder."""
    from .frontends.sim import simulate, write_dataset
    from .io.outputs import check_output
    cfg = _sim_config(args)
    replay = args.scenario.split(":", 1)[1] if args.scenario.startswith("replay:") else None
    inputs = [replay, args.config, cfg.camera.texture_dir]
    check_output(args.out, "simulate", args.overwrite, inputs)  # before the work
    result = simulate(args.scenario, cfg, seed=args.seed)
    started = time.perf_counter()
    write_dataset(result, args.out, overwrite=args.overwrite, progress=True, inputs=inputs)
    for note in result.notes:
        print(f"vigraph: note: {note}", file=sys.stderr)
    s = result.summary()
    written = time.perf_counter() - started
    if cfg.camera.render:
        what = f"{s['frames']} rendered images"
        took = (f"{s['wall_time_s']:.1f} s to simulate, {written:.1f} s to render and write "
                f"({s['frames'] / max(written, 1e-9):.1f} frames/s)")
    else:
        what = f"{s['frames']} frames, {s['tracks']} tracks, {s['features_per_frame_mean']} features/frame"
        took = f"{s['wall_time_s'] + written:.1f} s to simulate and write"
    print(f"wrote {args.out}: {s['duration_s']} s, {s['imu_samples']} IMU samples, {what} ({took})")
    return 0


def cmd_demo(args) -> int:
    """The whole story on the built-in scenario: simulate, closed-form initialisation, the
    smoother (iSAM2) and the MSCKF from the same InitResult, a comparison report with plots."""
    from .config import RunConfig, SimConfig, with_values
    from .eval import evaluate
    from .eval.init_metrics import init_result_errors
    from .eval.report import write_report
    from .frontends.sim import simulate, write_dataset
    from .pipeline import run
    from .io.atomic import atomic_directory
    from .io.outputs import check_output, open_folder
    labels = (("smoother-isam2", "smoother"), ("msckf", "msckf"))
    if args.out:  # a previous demo is replaced output by output (each its own command's)
        check_output(args.out, "demo", args.overwrite)
        base = open_folder(args.out, "demo", ["dataset", "report", *(label for label, _ in labels)])
    else:
        base = Path(tempfile.mkdtemp(prefix="vigraph-demo-"))
    result = simulate("msckf-circle", SimConfig(duration=args.duration), seed=args.seed)
    dataset = base / "dataset"
    write_dataset(result, dataset, overwrite=True)
    s = result.summary()
    print("vigraph demo: simulated scenario 'msckf-circle' (MSCKF paper, section 4.1)")
    width = max(len(k) for k in s)
    for k, v in s.items():
        print(f"  {k:<{width}}  {v}")
    print(f"  {'dataset':<{width}}  {dataset}")
    evals = []
    for label, backend in labels:
        px = result.pixel_noise
        rcfg = with_values(RunConfig(), {"backend": backend, "init.pixel_noise": px,
                                         "smoother.pixel_noise": px, "msckf.pixel_noise": px})
        res = run(dataset, rcfg, base / label, overwrite=True, progress=True)
        if not evals:  # both start from this InitResult
            e = init_result_errors(res.init, result.ground_truth, rcfg.gravity)
            print(f"closed-form init at t = {(res.init.t0_ns - result.frame_t_ns[0]) * 1e-9:.2f} s "
                  f"(branch {res.init.branch}, {len(res.init.feature_ids)} features, "
                  f"{res.init.window_s:.1f} s window): gravity direction error "
                  f"{e['gravity_direction_error_deg']['median']:.2f} deg, velocity error {velocity_text(e)}")
        ev = evaluate(res.trajectory, result.ground_truth, "posyaw", name=label)
        evals.append(ev)
        # in metres, as eval, compare and the report give it
        print(f"{label}: {ate_text(ev.metrics)}, {res.summary['realtime_factor']:.1f}x real time -> {base / label}")
    with atomic_directory(base / "report", "compare", overwrite=True) as tmp:
        md, html_path = write_report(evals, tmp, title="vigraph demo: smoother versus MSCKF",
                                     gt_name=str(dataset),
                                     runs=[(base / ev.name, result.ground_truth) for ev in evals])
    print(f"comparison report: {base / 'report' / Path(html_path).name} (and {Path(md).name}, plots, metrics.json)")
    return 0


def _init_config(args):
    from .config import InitConfig
    return _config(InitConfig, args, {name: getattr(args, name) for name in ("frames", "frame_step", "stride")})


def cmd_init(args) -> int:
    """vigraph init: the closed form on every window -> init.csv (and plots), with the IMU noise
    a run would use (imu.noise: auto, pipeline.noise_of_run)."""
    from .errors import DatasetError
    from .init import run_windows, write_init_csv
    from .io.dataset import read_dataset
    from .io.outputs import check_output, register_path
    cfg = _init_config(args)
    inputs = _inputs_of(args)
    check_output(args.out, "init", args.overwrite, inputs, kind="file")
    if args.plot:
        check_output(args.plot, "init", args.overwrite, inputs, flag="--plot")
    ds = read_dataset(args.dataset, calib=args.calib, imu_calib=args.imu_calib, topics=topics_of(args),
                      gravity=args.gravity, camera=_camera_of(args))
    ds = ds.shifted(args.time_offset if args.time_offset is not None else ds.time_offset_s or 0.0)
    tracks = ds.tracks
    if tracks is None:  # no tracks.csv: track the images
        if not ds.has_images:
            raise DatasetError(f"no {_camera_of(args)}/tracks.csv and no images to track", ds.root)
        from .frontends.klt import track_dataset
        tracks, _ = track_dataset(ds, progress=True)
    from .config import RunConfig
    from .pipeline import bridged, check_extrinsics, noise_of_run
    ds, _ = noise_of_run(ds, RunConfig())  # the noise a run would use (imu.noise: auto)
    ds, _ = bridged(ds, RunConfig())  # gaps and clipped readings marked: a window on them says so (imu_gap)
    check_extrinsics(ds, tracks)
    results = list(run_windows(ds.imu, tracks, ds.camera, ds.imu_noise, cfg, progress=True, gravity=args.gravity))
    if not results:
        raise DatasetError(f"the sequence has {tracks.n_frames} frames: too few for one "
                           f"window of {cfg.frames} frames every {cfg.frame_step}", ds.root)
    write_init_csv(args.out, results)
    register_path(args.out, "init")
    n_ok = sum(r.ok for r in results)
    print(f"wrote {args.out}: {len(results)} windows, {n_ok} ok")
    counts = {}
    for r in results:
        if not r.ok:
            counts[r.status] = counts.get(r.status, 0) + 1
    for k, v in sorted(counts.items()):
        print(f"  {k}: {v}")
    if args.plot:
        from .init.plots import plot_windows
        from .io.atomic import atomic_directory
        with atomic_directory(args.plot, "init", overwrite=args.overwrite, inputs=inputs) as tmp:
            names = [p.name for p in plot_windows(results, ds.ground_truth, tmp, args.gravity, cfg.max_residual)]
        for name in names:
            print(f"  plot {Path(args.plot) / name}")
    return 0


def _inputs_of(args) -> list:
    """The files a command reads (its dataset, calibration and config): never an output."""
    return [getattr(args, k, None) for k in ("dataset", "calib", "imu_calib", "config")]


def _rpe_lengths(args):
    if args.rpe_lengths == "euroc":
        from .eval.metrics import EUROC_LENGTHS
        return list(EUROC_LENGTHS)
    if args.rpe_lengths in (None, "rpg"):
        return None
    try:
        return [float(x) for x in args.rpe_lengths.split(",")]
    except ValueError:
        from .errors import ConfigError
        raise ConfigError(f"--rpe-lengths: 'rpg', 'euroc' or comma-separated metres, got "
                          f"{args.rpe_lengths!r}") from None


def _run_name(path: Path) -> str:
    return path.name if path.is_dir() else path.stem


def cmd_track(args) -> int:
    """vigraph track: KLT on the cam0 images -> tracks.csv (and drawn frames)."""
    from .config import KltConfig
    from .frontends.klt import draw_tracks, track_dataset
    from .io.dataset import read_dataset
    from .io.outputs import check_output, register_path
    from .io.tracks import write_tracks
    cfg = _config(KltConfig, args, {"max_features": args.max_features, "clahe": args.clahe})
    inputs = _inputs_of(args)
    check_output(args.out, "track", args.overwrite, inputs, kind="file")
    if args.viz:
        check_output(args.viz, "track", args.overwrite, inputs, flag="--viz")
    ds = read_dataset(args.dataset, load_tracks=False, calib=args.calib, topics=topics_of(args),
                      needs=("camera",), camera=_camera_of(args))  # tracking reads the gyroscope, not its noise
    tracks_csv = Path(ds.root) / "mav0" / _camera_of(args) / "tracks.csv"
    if not ds.has_images and tracks_csv.exists():
        from .errors import DatasetError
        raise DatasetError("no images to track: the dataset holds pre-tracked features "
                           f"({tracks_csv.parent.name}/tracks.csv), which `vigraph run` reads as they are", tracks_csv)
    offset = ds.time_offset_s or 0.0  # the gyro prediction needs the frames on the IMU clock
    from .config import RunConfig
    from .pipeline import bridged
    on_imu_clock, _ = bridged(ds.shifted(offset), RunConfig())  # (no cubic through samples a gap apart)
    tracks, st = track_dataset(on_imu_clock, cfg, progress=True)
    tracks = tracks.shifted(-offset)  # tracks.csv keeps the camera's stamps
    write_tracks(args.out, tracks)
    register_path(args.out, "track")
    import numpy as np
    lengths = tracks.track_lengths()
    fps = st.frames / max(sum(st.ms_per_frame) * 1e-3, 1e-9)
    print(f"wrote {args.out}: {len(lengths)} tracks over {st.frames} frames, "
          f"{np.mean(st.features_per_frame) if st.features_per_frame else 0:.0f} features/frame, "
          f"median track length {np.median(lengths) if len(lengths) else 0:.0f}, "
          f"RANSAC inliers {100 * np.mean(st.ransac_inlier_ratios) if st.ransac_inlier_ratios else 100:.1f}%, "
          f"{fps:.0f} frames/s; skipped {st.missing_images} missing and {st.bad_images} unreadable images")
    if args.viz:
        from .io.atomic import atomic_directory
        from .io.images import write_png
        with atomic_directory(args.viz, "track", overwrite=args.overwrite, inputs=inputs) as tmp:
            for f in range(0, tracks.n_frames, max(1, args.viz_every)):
                if not ds.has_image(f):
                    continue
                try:
                    img = ds.image(f)
                except VigraphError:
                    continue
                write_png(tmp / f"{ds.frame_t_ns[f]}.png", draw_tracks(img, tracks, f))
        print(f"  drew tracks into {args.viz}")
    return 0


def cmd_eval(args) -> int:
    """vigraph eval: one run (or init.csv) against ground truth -> metrics.json and plots."""
    from .eval import load_estimate, load_gt
    from .eval.init_metrics import init_metrics, is_init_csv, read_init_csv
    from .eval.plots import all_plots
    from .eval.report import METRICS_DROP
    from .io.atomic import atomic_directory, write_json_atomic
    from .io.outputs import check_output
    src = Path(args.estimate)
    inputs = [src, args.gt]
    out = check_output(args.out, "eval", args.overwrite, inputs)
    gt = load_gt(args.gt, args.gt_topic)
    if src.is_file() and is_init_csv(src):
        m = init_metrics(read_init_csv(src), gt)
        with atomic_directory(out, "eval", overwrite=args.overwrite, inputs=inputs) as tmp:
            write_json_atomic(tmp / "metrics.json", m, drop=METRICS_DROP)
        g = m["gravity_direction_error_deg"]
        print(f"{src}: {m['ok']}/{m['windows']} windows ok; gravity direction error median "
              f"{g['median']:.3f} deg, velocity error median {velocity_text(m)}")
        return 0
    est = load_estimate(src)
    ev = _evaluate(est, gt, args, src, name=_run_name(src))
    odo = _odometry_eval(src, gt, args, ev.name)
    metrics = ev.metrics if odo is None else ev.metrics | {"odometry": odo.metrics}
    with atomic_directory(out, "eval", overwrite=args.overwrite, inputs=inputs) as tmp:
        write_json_atomic(tmp / "metrics.json", metrics, drop=METRICS_DROP)
        all_plots([ev] if odo is None else [ev, odo], tmp, loops=_loop_pairs({ev.name: src}))
    print(f"{ev.name}: {ate_text(ev.metrics)} over {ev.metrics['poses_matched']} of "
          f"{ev.metrics['poses_estimated']} poses, {args.align} alignment; wrote {out}/metrics.json and plots")
    if odo is not None:
        print(f"  {odo.name}: {ate_text(odo.metrics)} (metrics.json odometry)")
    return 0


def _loop_pairs(runs: dict) -> dict:
    """name -> the accepted loops' (t_query_ns, t_match_ns) of each run folder with a loops.csv."""
    from .io.loops_csv import read_loops
    out = {}
    for name, src in runs.items():
        f = Path(src) / "loops.csv"
        if Path(src).is_dir() and f.exists():
            out[name] = [(lp["t_query_ns"], lp["t_match_ns"]) for lp in read_loops(f) if lp["accepted"]]
    return out


def _odometry_eval(src: Path, gt, args, name: str):
    """The run's estimate without loops (trajectory_odometry.tum, a run with loops.enabled)
    scored as the run is, or None when it has none."""
    f = src / "trajectory_odometry.tum" if src.is_dir() else None
    if f is None or not f.exists():
        return None
    from .io.tum import read_tum
    return _evaluate(read_tum(f), gt, args, src, name=f"{name} (odometry)", say_empty=False)


def cmd_compare(args) -> int:
    """vigraph compare: several runs against one ground truth -> report.md and report.html."""
    from .eval import load_estimate, load_gt
    from .eval.report import write_report
    from .io.atomic import atomic_directory
    from .io.outputs import check_output
    paths = [Path(r) for r in args.runs]
    inputs = [*paths, args.gt]
    out = check_output(args.out, "compare", args.overwrite, inputs)
    gt = load_gt(args.gt, args.gt_topic)
    names = [_run_name(p) for p in paths]
    if len(set(names)) < len(names):  # e.g. several stamped_traj_estimate.txt: add the folder
        names = [f"{p.parent.name}/{n}" if names.count(n) > 1 else n for p, n in zip(paths, names)]
    seen: dict = {}
    for i, n in enumerate(names):  # still the same (one run given twice): numbered in order
        seen[n] = seen.get(n, 0) + 1
        if seen[n] > 1:
            names[i] = f"{n} ({seen[n]})"
    evals, runs = [], []
    for p, n in zip(paths, names):  # a run with loops: its odometry beside it
        evals.append(_evaluate(load_estimate(p), gt, args, p, name=n))
        runs.append((p if p.is_dir() else None, gt))
        odo = _odometry_eval(p, gt, args, n)
        if odo is not None:
            evals.append(odo)
            runs.append((None, gt))
    with atomic_directory(out, "compare", overwrite=args.overwrite, inputs=inputs) as tmp:
        md, html_path = write_report(evals, tmp, gt_name=str(args.gt),
                                     runs=runs, loops=_loop_pairs(dict(zip(names, paths))))
    md, html_path = out / Path(md).name, out / Path(html_path).name
    for ev in evals:
        print(f"  {ev.name}: {ate_text(ev.metrics)}")
    print(f"wrote {md} and {html_path}")
    return 0


def _batch_doc() -> str:
    """vigraph batch --help's description: the MATRIX.yaml format (vigraph/batch.py's docstring,
    one text for both)."""
    from . import batch
    return batch.__doc__


def cmd_batch(args) -> int:
    """vigraph batch: datasets x back-ends x seeds from a MATRIX.yaml."""
    from .batch import run_batch
    import os
    workers = args.workers if args.workers else (os.cpu_count() or 1)
    res = run_batch(args.matrix, args.out, workers=workers, dask_address=args.dask, progress=True)
    runs = res["runs"]
    ok = sum(1 for v in runs.values() if v in ("ok", "skipped (finished)"))
    skipped = sum(1 for v in runs.values() if v == "skipped (finished)")
    # a resumed batch says what it did not run again
    again = f" ({skipped} finished by an earlier batch into {args.out}: skipped)" if skipped else ""
    print(f"batch: {ok}/{len(runs)} runs finished{again}")
    for name, status in sorted(runs.items()):
        if status not in ("ok", "skipped (finished)"):
            print(f"  {name}: {status}")
    for r in res["reports"]:
        print(f"  report {r}")
    return 0 if ok == len(runs) else 1


# Below this path length [m] a percentage of the distance says nothing.
MIN_PATH_FOR_PCT_M = 0.5


def ate_text(m: dict) -> str:
    """'ATE rmse 0.0123 m (0.123% of 10.0 m)'; on a path too short for a percentage, the path's
    length alone."""
    rmse, path = m["ate"]["translation"]["rmse"], m["path_length_m"]
    if path < MIN_PATH_FOR_PCT_M:
        return f"ATE rmse {rmse:.4f} m (the ground truth moves {path:.3g} m: too little for a % of the distance)"
    return f"ATE rmse {rmse:.4f} m ({m['ate_pct_of_distance']:.3f}% of {path:.1f} m)"


def velocity_text(m: dict) -> str:
    """The initialisation's median velocity error from init_metrics: in m/s, and as a share of
    the speed where the windows moved (none at rest)."""
    mps, pct = m["velocity_error_mps"], m["velocity_error_pct_of_speed"]
    text = f"{mps['median']:.3f} m/s"
    return text + (f" ({pct['median']:.1f}% of the speed)" if pct["n"] else " (at rest: no share of the speed)")


def _count(text: str, why: str = "at least 1") -> int:
    """A whole number >= 1 (a count of processes, every N-th frame); ``why`` the refusal's words."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n}: {why}")
    return n


def _positive_int(text: str) -> int:
    """--first N: a pose count >= 1 (0 would silently mean all poses)."""
    return _count(text, "align on at least the first pose (1); leave --first out to align on all poses")


def _evaluate(est, gt, args, src: Path, name: str, say_empty: bool = True):
    """eval.evaluate with the command's options; an error names the estimate and the ground
    truth it was compared with (a wrong-sequence ground truth is the usual cause);
    ``say_empty``: warn of an RPE length no pair of poses spans (once per run: not again for its
    odometry)."""
    from .errors import EvalError
    from .eval import evaluate
    from .eval.evaluate import segments_of
    try:
        ev = evaluate(est, gt, args.align, args.first, _rpe_lengths(args), name=name, segments=segments_of(src))
    except EvalError as e:
        raise EvalError(f"{src} against the ground truth {args.gt}: {e}") from None
    empty = [r["length_m"] for r in ev.metrics.get("rpe") or [] if not r.get("pairs")]
    if empty and say_empty:  # a length longer than the path: said, not a silent null (issue 44)
        from .errors import VigraphWarning
        path_m = ev.metrics.get("path_length_m")
        along = f"'s {path_m:.1f} m path" if isinstance(path_m, (int, float)) else ""
        warnings.warn(f"{name}: no two poses {', '.join(f'{x:g}' for x in empty)} m apart along the ground "
                      f"truth{along}: the RPE at that length is empty (--rpe-lengths)", VigraphWarning)
    return ev


def cmd_to_bag(args) -> int:
    """vigraph to-bag: a dataset (with images) written as a ROS 1 .bag or a ROS 2 bag folder."""
    from .errors import DatasetError
    from .io.dataset import read_dataset
    from .io.outputs import check_output
    from .io.rosbag_write import write_bag
    out = check_output(args.out, "to-bag", args.overwrite, _inputs_of(args), kind="file")
    ds = read_dataset(args.dataset, load_tracks=False, calib=args.calib, needs=())
    if not ds.has_images:
        raise DatasetError("no images to write (a bag carries the camera's images, not tracks.csv)", ds.root)
    ros = 1 if out.suffix == ".bag" else 2
    write_bag(ds, out, ros=ros, compressed=args.compressed, gt=None if args.gt == "none" else args.gt,
              storage=args.storage, overwrite=args.overwrite,
              topics={"image": args.image_topic, "imu": args.imu_topic, "gt": args.gt_topic})
    n = sum(ds.has_image(f) for f in range(len(ds.frame_t_ns)))
    gt = "no ground truth" if ds.ground_truth is None or args.gt == "none" else f"{len(ds.ground_truth)} ground-truth poses"
    print(f"wrote {out} (ROS {ros}{'' if ros == 1 else ', ' + args.storage}): {n} images, "
          f"{len(ds.imu.t_ns)} IMU samples, {gt}")
    return 0


def _eval_options(p):
    p.add_argument("--gt", required=True, help="ground truth: EuRoC csv, TUM file, ASL dataset folder or ROS bag")
    p.add_argument("--gt-topic", dest="gt_topic", metavar="TOPIC", help="with a ROS bag as --gt: its ground-truth "
                   "topic (default: a PoseStamped, TransformStamped, Odometry or PointStamped topic)")
    p.add_argument("--align", default="posyaw", choices=["se3", "sim3", "posyaw", "none"],
                   help="trajectory alignment before the metrics: se3, sim3 (with scale), posyaw (position and "
                        "yaw, the gauge of a visual-inertial estimate; default) or none")
    p.add_argument("--first", type=_positive_int, default=None,
                   help="align on the first N poses only (1 = first frame)")
    p.add_argument("--rpe-lengths", dest="rpe_lengths", default=None,
                   help="'rpg' (10-50%% of the path, default), 'euroc' (7-35 m) or metres a,b,c")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)


def _run_config(args):
    from .config import RunConfig
    cfg = _config(RunConfig, args, {"backend": args.backend, "smoother.mode": args.mode,
                                    "smoother.batch_workers": args.workers, "smoother.batch_dask": args.dask,
                                    "t0": args.t0,
                                    "duration": args.duration, "calib": _path(args.calib),
                                    "imu_calib": _path(args.imu_calib), **topics_of(args),
                                    "cameras": [args.camera] if args.camera else None})
    _refuse_unused_run_flags(args, cfg)
    return cfg


def _refuse_unused_run_flags(args, cfg) -> None:
    """A flag the run would not use is refused (exit 2), not ignored: --mode is the smoother
    back-end's, --workers and --dask its batch's, and --dask needs dask installed (issue 44)."""
    from .errors import ConfigError
    smoother = cfg.backend == "smoother"
    if getattr(args, "mode", None) and not smoother:
        raise ConfigError(f"--mode {args.mode} is the smoother back-end's (isam2, fixed-lag, batch); "
                          f"--backend {cfg.backend} has no mode")
    batch = smoother and cfg.smoother.mode == "batch"
    for flag, value in (("--workers", getattr(args, "workers", None)), ("--dask", getattr(args, "dask", None))):
        if value is not None and not batch:
            what = f"--backend {cfg.backend}" if not smoother else f"--mode {cfg.smoother.mode}"
            raise ConfigError(f"{flag} is the batch's (the split solve's workers: --mode batch); "
                              f"{what} does not use it")
    if getattr(args, "dask", None):
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise ConfigError("--dask needs the dask[distributed] package (pip install 'dask[distributed]')") from None


def _camera_of(args) -> str:
    """The camera --camera names (default cam0), its name checked as the config checks it."""
    from .config import RunConfig
    name = getattr(args, "camera", None) or "cam0"
    RunConfig(cameras=(name,))  # a ConfigError (exit 2) for a name that is not camN
    return name


def _path(p: str | None) -> str | None:
    return None if p is None else str(Path(p).resolve())


def _calib_options(p, imu: bool = True, topics: tuple[str, ...] = ("image", "imu", "gt"), run: bool = False) -> None:
    """--calib camchain.yaml and (``imu``) --imu-calib imu.yaml over the dataset's own sensor.yaml
    files, value by value (vigraph.io.calibration), --camera (which camera is read; ``run``: the
    RunConfig key it sets) and the ``topics`` of a ROS bag the command reads."""
    p.add_argument("--calib", metavar="CAMCHAIN", help="Kalibr camchain.yaml (T_cam_imu, intrinsics, distortion, "
                   "resolution, timeshift_cam_imu; what it gives replaces the folder's cam0/sensor.yaml values) "
                   "or an ASL cam0/sensor.yaml; a ROS bag needs one")
    p.add_argument("--camera", metavar="NAME", help="which camera of the recording (default cam0): its folder "
                   "mav0/NAME, the camchain's section NAME and, in a bag, that section's rostopic or --image-topic"
                   + (" (cameras=[NAME])" if run else ""))
    if imu:
        p.add_argument("--imu-calib", dest="imu_calib", metavar="IMU_YAML", help="Kalibr imu.yaml (noise densities, "
                       "random walks, update_rate) or an ASL imu0/sensor.yaml, over the folder's imu0/sensor.yaml; "
                       "a ROS bag needs one unless the camchain carries the IMU noise")
    if "image" in topics:
        p.add_argument("--image-topic", dest="image_topic", metavar="TOPIC", help="ROS bag: the camera topic "
                       "(default: the bag's sensor_msgs/Image or CompressedImage topic)")
    if "imu" in topics:
        p.add_argument("--imu-topic", dest="imu_topic", metavar="TOPIC",
                       help="ROS bag: the IMU topic (default: the bag's sensor_msgs/Imu topic)")
    if "gt" in topics:
        p.add_argument("--gt-topic", dest="gt_topic", metavar="TOPIC", help="ROS bag: the ground-truth topic "
                       "(default: a PoseStamped, TransformStamped, Odometry or PointStamped topic, if any)")



def cmd_run(args) -> int:
    """vigraph run: closed-form init + back-end -> a run directory."""
    from .io.outputs import check_output
    from .pipeline import run
    cfg = _run_config(args)
    check_output(args.out, "run", args.overwrite, _inputs_of(args))
    res = run(args.dataset, cfg, args.out, overwrite=args.overwrite, progress=True, viz=args.viz)
    print(f"wrote {args.out}: {run_line(res.summary, res.init.branch)}")
    if args.viz and args.viz != "rerun":
        print(f"  Rerun recording {args.viz} (open it with `rerun {args.viz}`)")
    return diverged_exit(res.summary)


# `vigraph run` (and a batch's runs) that wrote a trajectory which diverged: its own exit code
EXIT_DIVERGED = 3


def diverged_exit(summary: dict) -> int:
    """EXIT_DIVERGED with one line on stderr when the run's estimate diverged (summary.json
    ``divergence``, vigraph.divergence), else 0."""
    d = summary.get("divergence")
    if not d:
        return 0
    print(f"vigraph: diverged: the estimate left the measurements at {d['at_s']:.1f} s ({d['why']}); the run "
          f"folder is written, but its trajectory is wrong from there (summary.json divergence)", file=sys.stderr)
    return EXIT_DIVERGED


# --overwrite's rule (vigraph.io.outputs): what the command itself wrote, nothing else.
_OVERWRITE_HELP = ("replace a previous output of this same command (never an input, nor a file or folder "
                   "this command did not write)")


def _secs(x: float) -> str:
    """Seconds to one decimal, never '-0.0' (a start a few ms before the first frame)."""
    v = round(float(x), 1)
    return f"{0.0 if v == 0 else v:.1f}"


def run_line(s: dict, branch: str) -> str:
    """A run's success line from its summary: what was estimated (from when, and what was not),
    how fast, where it initialised, and whether the camera was used at all."""
    # the whole run's time (loading, initialisation, back-end, loops, outputs), not the back-end's
    total = s.get("pipeline_s") or 0.0
    rate = f"{s['sequence_s'] / total:.1f}x real time" if total > 0 else "no time measured"
    rate += f"; the back-end {s['wall_time_s']['backend_s']:.1f} s" if s.get("wall_time_s", {}).get("backend_s") else ""
    line = (f"{s['frames_processed']} frames, {s['sequence_s']:.1f} s of data from {_secs(s['estimated_from_s'])} s in "
            f"{total:.1f} s ({rate}), initialised {_secs(s['init_at_s'])} s into the data "
            f"({branch}), {s['failures_recovered']} failures recovered")
    feats = s.get("features") if isinstance(s.get("features"), dict) else {}
    unread = [f"{feats[k]} {what}" for k, what in (("bad_images", "unreadable"), ("missing_images", "missing"))
              if feats.get(k)]
    if unread:  # those frames went by without vision: the count above holds them
        line += f" ({' and '.join(unread)} image(s) skipped: IMU only there)"
    skipped = s["estimated_from_s"] - s.get("requested_from_s", 0.0)
    no_imu = (s.get("streams") or {}).get("frames_without_imu", {})
    if skipped > 0.5:
        before = no_imu.get("before", {}).get("seconds", 0.0) if not s.get("requested_from_s") else 0.0
        why = "no window initialised there"
        if before > 0.5 * skipped:
            why = f"no IMU readings for the first {before:.1f} s" + (
                f", then no window initialised for {skipped - before:.1f} s" if skipped - before > 0.5 else "")
        line += (f"; the first {skipped:.1f} s{' after --t0' if s.get('requested_from_s') else ''} are not "
                 f"estimated ({why})")
    if "after" in no_imu:
        line += f"; the last {no_imu['after']['seconds']:.1f} s are not estimated (no IMU readings after that)"
    segs = s.get("segments") or []
    if len(segs) > 1:
        line += (f"; in {len(segs)} segments, each in its own world frame (split at IMU gaps the camera could not "
                 f"bridge: summary.json gaps)")
    if s.get("divergence"):
        line += f"; DIVERGED at {s['divergence']['at_s']:.1f} s"
    if s.get("segments_not_estimated"):
        line += f"; {len(s['segments_not_estimated'])} segment(s) could not be estimated (summary.json)"
    if s.get("camera_updates") == 0:
        st = s.get("backend_stats") or {}
        updates = st.get("keyframes") or s["frames_processed"]  # the smoothers test rest per keyframe
        why = ("the vehicle stood still: no parallax, zero-velocity updates held it"
               if (st.get("zero_velocity_updates") or 0) >= 0.5 * updates
               else "every feature was rejected - check the pixel noise, the calibration and the tracks")
        line += f"; NO camera measurement was used: the trajectory is IMU dead reckoning ({why})"
    return line


def _config_options(p, cls_name: str, example: str) -> None:
    """--config FILE and repeatable --set KEY=VALUE for a command whose settings are ``cls_name``."""
    p.add_argument("--config", help=f"YAML file with {cls_name} keys")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help=f"override one {cls_name} key, e.g. {example} (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of every subcommand (back-end choices from the registry)."""
    p = _Parser(prog="vigraph", description="Visual-inertial navigation research toolkit.")
    p.add_argument("--version", action="version", version=f"vigraph {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    for add in (_add_simulate, _add_init, _add_track, _add_run, _add_to_bag, _add_eval, _add_compare,
                _add_batch, _add_demo):
        add(sub)
    return p


def _add_simulate(sub) -> None:
    """`vigraph simulate`: a simulated dataset."""
    from .config import SIM_PRESETS
    s = sub.add_parser("simulate", help="simulate a dataset in the ASL layout")
    s.add_argument("--scenario", required=True,
                   help="seed-random | msckf-circle | replay:<ground-truth file>")
    s.add_argument("--duration", type=float, default=None, help="seconds (default 30)")
    s.add_argument("--render", action="store_true",
                   help="write rendered cam0 images instead of tracks.csv (camera.render)")
    s.add_argument("--cameras", type=_count, default=None, help="cameras of the rig (camera.cameras, default 1): "
                   "cam1, cam2, ... each camera.baseline_m (0.11) to the right of the one before")
    s.add_argument("--preset", choices=tuple(SIM_PRESETS),
                   help="sensor flaws: clean (default) or realistic (noise, blur, jitter, JPEG, ...)")
    s.add_argument("--seed", type=int, default=0, help="random seed of the noise, features and flaws (default 0)")
    s.add_argument("--out", required=True, help="output dataset folder")
    _config_options(s, "SimConfig", "camera.pixel_noise=1.0")
    s.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    s.set_defaults(func=cmd_simulate)


def _add_init(sub) -> None:
    """`vigraph init`: the closed form on successive windows."""
    from .config import STANDARD_GRAVITY
    i = sub.add_parser("init", help="closed-form initialisation on successive windows")
    i.add_argument("dataset", help="ASL dataset folder (images or mav0/cam0/tracks.csv) or ROS bag")
    i.add_argument("--out", required=True, help="init.csv to write")
    i.add_argument("--frames", type=int, help="frames per window (default 10)")
    i.add_argument("--frame-step", dest="frame_step", type=int,
                   help="use every K-th camera frame (default 4)")
    i.add_argument("--stride", type=int, help="frames between window starts (default 10)")
    i.add_argument("--plot", metavar="DIR", help="write plots: speed, roll, pitch against ground truth and every "
                   "window's residual with why it failed (residual.png)")
    i.add_argument("--gravity", type=float, default=STANDARD_GRAVITY, help="|g| [m/s^2] (default 9.81)")
    _config_options(i, "InitConfig", "pixel_noise=0.5")
    _calib_options(i)
    i.add_argument("--time-offset", dest="time_offset", type=float, default=None,
                   help="camera-IMU time offset timeshift_cam_imu [s] (default: the calibration's, else 0)")
    i.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    i.set_defaults(func=cmd_init)


def _add_track(sub) -> None:
    """`vigraph track`: KLT tracks of cam0."""
    k = sub.add_parser("track", help="KLT feature tracking of cam0 images -> tracks.csv")
    k.add_argument("dataset", help="ASL dataset folder with mav0/cam0/data/*.png, or ROS bag")
    k.add_argument("--out", required=True, help="tracks.csv to write")
    k.add_argument("--viz", help="folder for PNG frames with the tracks drawn")
    k.add_argument("--viz-every", dest="viz_every", type=_count, default=10,
                   help="draw every N-th frame (default 10: a PNG of every frame outweighed the images 5x)")
    k.add_argument("--max-features", dest="max_features", type=int, default=None,
                   help="features tracked per frame (klt.max_features)")
    k.add_argument("--clahe", action="store_true", default=None, help="equalise exposure (CLAHE) before tracking")
    _config_options(k, "KltConfig", "fb_threshold_px=1.0")
    _calib_options(k, imu=False, topics=("image", "imu"))
    k.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    k.set_defaults(func=cmd_track)


def _add_run(sub) -> None:
    """`vigraph run`: a dataset to a run folder."""
    from .backends import backend_names, get_backend
    from .config import SmootherConfig, allowed_values
    r = sub.add_parser("run", help="closed-form init + back-end on a dataset -> a run directory")
    r.add_argument("dataset", help="ASL dataset folder (images or mav0/cam0/tracks.csv) or ROS bag "
                   "(.bag, .db3, .mcap or a ROS 2 bag folder)")
    r.add_argument("--backend", choices=backend_names(),
                   help="the back-end (default smoother): " + "; ".join(
                       f"{n}: {get_backend(n).help}" for n in backend_names()))
    r.add_argument("--mode", choices=allowed_values(SmootherConfig, "mode"),
                   help="smoother mode (default isam2)")
    r.add_argument("--out", required=True, help="run directory to write")
    r.add_argument("--workers", type=int, help="the batch's segments on this many local processes "
                   "(smoother.batch_workers; default one per core)")
    r.add_argument("--dask", metavar="ADDRESS", help="the batch's segments on an existing Dask scheduler, "
                   "e.g. tcp://host:8786 (smoother.batch_dask)")
    _config_options(r, "RunConfig", "smoother.pixel_noise=0.5 or klt.max_features=200")
    r.add_argument("--t0", type=float, help="start [s] from the beginning of the dataset")
    r.add_argument("--duration", type=float, help="seconds to process (default: all)")
    _calib_options(r, run=True)
    r.add_argument("--viz", metavar="rerun|FILE.rrd", help="log the run to Rerun (the viz extra: pip install -e '.[viz]'): "
                   "'rerun' spawns the viewer, FILE.rrd writes a recording to open with `rerun FILE.rrd` "
                   "(trajectories, keyframe covariances, features on the images, the filter's window, the "
                   "initialisation window, velocity, biases and NEES over time)")
    r.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP + " (--out and the --viz file)")
    r.set_defaults(func=cmd_run)


def _add_to_bag(sub) -> None:
    """`vigraph to-bag`: a dataset as a ROS bag."""
    from .io.rosbag_write import GT_KINDS
    o = sub.add_parser("to-bag", help="write a dataset with images as a ROS bag (for systems that read bags)")
    o.add_argument("dataset", help="ASL dataset folder with cam0 images")
    o.add_argument("--out", required=True, help="NAME.bag (ROS 1) or a folder name (ROS 2 bag)")
    o.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="ROS 2 storage (default sqlite3)")
    o.add_argument("--compressed", action="store_true", help="sensor_msgs/CompressedImage (PNG, lossless)")
    o.add_argument("--gt", choices=(*GT_KINDS, "none"), default="pose",
                   help="ground truth as PoseStamped (default), TransformStamped, Odometry or not at all")
    o.add_argument("--calib", metavar="CAMCHAIN", help="Kalibr camchain.yaml over the folder's cam0/sensor.yaml "
                   "(for reading the folder: a bag carries no calibration)")
    for name, default in (("image", "/cam0/image_raw"), ("imu", "/imu0"), ("gt", "/vicon/body")):
        o.add_argument(f"--{name}-topic", dest=f"{name}_topic", metavar="TOPIC", default=default,
                       help=f"the topic to write the {'ground truth' if name == 'gt' else name.upper() if name == 'imu' else 'images'} "
                            f"on (default {default})")
    o.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    o.set_defaults(func=cmd_to_bag)


def _add_eval(sub) -> None:
    """`vigraph eval`: a run against ground truth."""
    e = sub.add_parser("eval", help="evaluate a run (or init.csv) against ground truth")
    e.add_argument("estimate", help="run directory, trajectory file (TUM/EuRoC csv) or init.csv")
    _eval_options(e)
    e.set_defaults(func=cmd_eval)


def _add_compare(sub) -> None:
    """`vigraph compare`: runs against ground truth, a report."""
    c = sub.add_parser("compare", help="compare runs against ground truth: Markdown + HTML report")
    c.add_argument("runs", nargs="+", help="run directories or trajectory files")
    _eval_options(c)
    c.set_defaults(func=cmd_compare)


def _add_batch(sub) -> None:
    """`vigraph batch`: a matrix of runs."""
    b = sub.add_parser("batch", help="datasets x back-ends x seeds from a MATRIX.yaml, then reports",
                       description=_batch_doc(), formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("matrix", help="MATRIX.yaml (the format above; an example: examples/batch_matrix.yaml)")
    b.add_argument("--out", required=True, help="output folder (re-running skips finished runs)")
    b.add_argument("--workers", type=_count, default=None,
                   help="runs at once on this many local processes (default one per core)")
    b.add_argument("--dask", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    b.set_defaults(func=cmd_batch)


def _add_demo(sub) -> None:
    """`vigraph demo`: the built-in scenario end to end."""
    d = sub.add_parser("demo", help="run the built-in simulated scenario end to end")
    d.add_argument("--duration", type=float, default=30.0, help="seconds of the scenario to simulate (default 30)")
    d.add_argument("--seed", type=int, default=0, help="the simulation's random seed (noise, features; default 0)")
    d.add_argument("--out", help="folder for the demo's outputs (default: a temporary folder)")
    d.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    d.set_defaults(func=cmd_demo)


def main(argv: list[str] | None = None, exiting: bool = False) -> int:
    """Run the ``vigraph`` command: returns the exit code (2 for a user error, printed on one
    line; 130 when interrupted, also in one line: the clean-up Ctrl-C starts - workers stopped,
    half-written outputs removed - runs with SIGINT ignored, vigraph/process_pool.py and
    io/atomic.py). ``exiting``: the process ends after it (:func:`entry`), so an interrupt leaves
    SIGINT ignored (a second Ctrl-C cannot break the exit); else the caller's handler is back."""
    import signal

    handler = signal.getsignal(signal.SIGINT)
    unraisable = sys.unraisablehook
    sys.unraisablehook = _interrupt_not_lost(unraisable)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return EXIT_USAGE
        warnings.showwarning = show_warning
        return int(args.func(args) or 0)
    except VigraphError as e:
        print(f"vigraph: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:  # a memory limit (ulimit -v, a container's): the output was not written
        from .memory import peak_rss_mb
        print(f"vigraph: error: out of memory (peak resident {peak_rss_mb():.0f} MB); nothing was written "
              f"(docs/long_recording.md: the memory each back-end needs)", file=sys.stderr)
        return EXIT_FAILURE
    except BaseException as e:
        if not _interrupted(e):
            raise
        if threading_main():
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # the command is over: no second one mid-exit
        # CPython marks an interrupt that escaped an exec() of a string (dataclasses build their
        # __init__ so, during an import) as unhandled and ends the process by SIGINT (exit -2)
        # even though it was caught: a clean exec() clears that mark
        exec("None")
        term = _in_chain(e, Terminated)
        if term is not None:
            print(f"vigraph: terminated ({signal.Signals(term.signum).name})", file=sys.stderr)
            return 128 + term.signum
        print("vigraph: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        sys.unraisablehook = unraisable
        if threading_main() and handler is not None and not (exiting and signal.getsignal(signal.SIGINT)
                                                               is signal.SIG_IGN):
            signal.signal(signal.SIGINT, handler)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (``kill PID``, a closed terminal) taken as Ctrl-C is: the same clean-up
    (workers stopped, half-written outputs removed), then exit 128 + the signal's number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _terminate(signum, frame) -> None:
    """The console command's SIGTERM and SIGHUP handler: one shot (a second signal must not
    break the clean-up the first one starts), raised where the main thread is."""
    import signal
    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    raise Terminated(signum)


def _in_chain(e: BaseException, kind: type):
    """The first exception of type ``kind`` in ``e``'s chain of causes, or None (a library may
    wrap an interrupt in its own error)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, kind):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def entry() -> None:
    """The ``vigraph`` console command (and ``python -m vigraph.cli``). SIGTERM and SIGHUP are
    taken as Ctrl-C is (:class:`Terminated`). Interrupted, it ends at once when the clean-up is
    done: the interpreter's own exit would run what the interrupt cut short (a library's
    half-made import prints its allocator's leak report from a destructor and exits 1)."""
    import signal
    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, _terminate)
    code = main(exiting=True)
    if code in (EXIT_INTERRUPTED, 128 + signal.SIGTERM, 128 + signal.SIGHUP):
        import os
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def _interrupt_not_lost(previous):
    """An unraisable-exception hook that re-raises a Ctrl-C the interpreter had to drop: one that
    lands in a C callback (numba's compile cache notifies through ctypes) is printed as "Exception
    ignored" and the command would run on to exit 0. A bare helper thread (``threading.Thread``
    would wait in Python code for it to start, and the interrupt would land in this hook) raises
    it again in the main thread a moment later, once the callback has returned - were it dropped
    again, this hook comes round again. A dropped :class:`Terminated` comes back as itself (the
    SIGINT that brings it back raises it), so the command still ends as terminated, 128 + its
    signal, not as interrupted (130: 2 of 25 SIGTERMs of a loaded run before). Every other
    unraisable goes to ``previous``."""
    import _thread
    import signal
    import time

    def again():
        time.sleep(0.01)
        _thread.interrupt_main()

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, KeyboardInterrupt):
            if isinstance(exc, Terminated) and threading_main():
                before = signal.getsignal(signal.SIGINT)

                def as_itself(signum, frame):
                    signal.signal(signal.SIGINT, before)
                    raise exc
                signal.signal(signal.SIGINT, as_itself)
            _thread.start_new_thread(again, ())
        else:
            previous(unraisable)
    return hook


def threading_main() -> bool:
    """True in the main thread (the only one that may set signal handlers)."""
    import threading
    return threading.current_thread() is threading.main_thread()


def _interrupted(e: BaseException) -> bool:
    """A KeyboardInterrupt, or an error it caused (a library that turns it into its own: open3d
    raises ImportError when Ctrl-C hits its import)."""
    return _in_chain(e, KeyboardInterrupt) is not None


if __name__ == "__main__":  # pragma: no cover
    entry()
