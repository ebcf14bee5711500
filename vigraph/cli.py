"""The ``vigraph`` command: thin argparse wrappers over library functions.

A user error (bad input, bad option, an undeterminable state) prints one line
``vigraph: error: ...`` on stderr and exits with code 2; warnings print as
``vigraph: warning: ...``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import warnings
from pathlib import Path

from . import __version__
from .errors import VigraphError, VigraphWarning

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors on one line and exits 2 (no usage dump)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        print(f"vigraph: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _sim_config(args):
    from .config import SimConfig, apply_overrides, load_yaml_config
    cfg = load_yaml_config(SimConfig, args.config) if getattr(args, "config", None) else SimConfig()
    if args.duration is not None:
        cfg.duration = args.duration
    return apply_overrides(cfg, args.set or [])


def cmd_simulate(args) -> int:
    from .frontends.sim import simulate, write_dataset
    cfg = _sim_config(args)
    result = simulate(args.scenario, cfg, seed=args.seed)
    write_dataset(result, args.out, overwrite=args.overwrite)
    for note in result.notes:
        print(f"vigraph: note: {note}", file=sys.stderr)
    s = result.summary()
    print(f"wrote {args.out}: {s['duration_s']} s, {s['imu_samples']} IMU samples, "
          f"{s['frames']} frames, {s['tracks']} tracks, {s['features_per_frame_mean']} features/frame "
          f"({s['wall_time_s']} s)")
    return 0


def cmd_demo(args) -> int:
    from .config import SimConfig
    from .frontends.sim import simulate, write_dataset
    cfg = SimConfig(duration=args.duration)
    result = simulate("msckf-circle", cfg, seed=args.seed)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="vigraph-demo-")) / "dataset"
    write_dataset(result, out, overwrite=args.overwrite)
    s = result.summary()
    print("vigraph demo: simulated scenario 'msckf-circle' (MSCKF paper, section 4.1)")
    width = max(len(k) for k in s)
    for k, v in s.items():
        print(f"  {k:<{width}}  {v}")
    print(f"  {'dataset':<{width}}  {out}")
    return 0


def _init_config(args):
    from .config import InitConfig, apply_overrides, load_yaml_config
    cfg = load_yaml_config(InitConfig, args.config) if args.config else InitConfig()
    for name in ("frames", "frame_step", "stride"):
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    return apply_overrides(cfg, args.set or [])


def cmd_init(args) -> int:
    from .errors import DatasetError
    from .init import run_windows, write_init_csv
    from .io.euroc import read_dataset
    cfg = _init_config(args)
    ds = read_dataset(args.dataset)
    if ds.tracks is None:
        raise DatasetError("no cam0/tracks.csv: vigraph init needs feature tracks "
                           "(run `vigraph track` first)", ds.root)
    results = list(run_windows(ds.imu, ds.tracks, ds.camera, ds.imu_noise, cfg, progress=True))
    if not results:
        raise DatasetError(f"the sequence has {ds.tracks.n_frames} frames: too few for one "
                           f"window of {cfg.frames} frames every {cfg.frame_step}", ds.root)
    write_init_csv(args.out, results)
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
        for p in plot_windows(results, ds.ground_truth, args.plot, cfg.gravity):
            print(f"  plot {p}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="vigraph", description="Visual-inertial navigation research toolkit.")
    p.add_argument("--version", action="version", version=f"vigraph {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)

    s = sub.add_parser("simulate", help="simulate a dataset in the ASL layout")
    s.add_argument("--scenario", required=True,
                   help="seed-random | msckf-circle | replay:<ground-truth file>")
    s.add_argument("--duration", type=float, default=None, help="seconds (default 30)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True, help="output dataset folder")
    s.add_argument("--config", help="YAML file with SimConfig keys")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config key, e.g. camera.pixel_noise=1.0 (repeatable)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    s.set_defaults(func=cmd_simulate)

    i = sub.add_parser("init", help="closed-form initialisation on successive windows")
    i.add_argument("dataset", help="ASL dataset folder (with mav0/cam0/tracks.csv)")
    i.add_argument("--out", required=True, help="init.csv to write")
    i.add_argument("--frames", type=int, help="frames per window (default 10)")
    i.add_argument("--frame-step", dest="frame_step", type=int,
                   help="use every K-th camera frame (default 4)")
    i.add_argument("--stride", type=int, help="frames between window starts (default 10)")
    i.add_argument("--plot", metavar="DIR", help="write speed/roll/pitch plots against ground truth")
    i.add_argument("--config", help="YAML file with InitConfig keys")
    i.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override an InitConfig key, e.g. pixel_noise=0.5 (repeatable)")
    i.set_defaults(func=cmd_init)

    d = sub.add_parser("demo", help="run the built-in simulated scenario end to end")
    d.add_argument("--duration", type=float, default=30.0)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", help="folder for the demo's outputs (default: a temporary folder)")
    d.add_argument("--overwrite", action="store_true")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE

    def show_warning(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, VigraphWarning):
            print(f"vigraph: warning: {message}", file=sys.stderr)
        else:
            print(warnings.formatwarning(message, category, filename, lineno, line), file=sys.stderr, end="")

    warnings.showwarning = show_warning
    try:
        return int(args.func(args) or 0)
    except VigraphError as e:
        print(f"vigraph: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("vigraph: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
