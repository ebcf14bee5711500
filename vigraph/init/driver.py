"""Sliding-window driver: the closed form on successive windows of a sequence.

Window j uses the camera frames start_j + i * frame_step, i = 0 .. frames - 1, with
start_j = j * stride. Each window gives one InitResult and one row of init.csv:

    t0_ns,status,vx,vy,vz,gx,gy,gz,roll,pitch,bax,bay,baz,bgx,bgy,bgz,g_norm,
    n_frames,n_features,window_s,solve_ms

(v and g in the body frame at t0, SI units, radians; status 'ok' or the reason; solve_ms the
wall time spent on the window, all stages).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from ..config import InitConfig
from ..errors import VigraphError
from ..io.atomic import atomic_write
from ..types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, InitResult
from .initializer import try_initialize
from .window import make_window

INIT_CSV_COLUMNS = ("t0_ns,status,vx,vy,vz,gx,gy,gz,roll,pitch,bax,bay,baz,bgx,bgy,bgz,"
                    "g_norm,n_frames,n_features,window_s,solve_ms")


def window_starts(n_frames: int, cfg: InitConfig) -> list[int]:
    """First frame of every window that fits in the sequence."""
    if cfg.frames < 2 or cfg.frame_step < 1 or cfg.stride < 1:
        raise VigraphError(f"init: frames >= 2, frame_step >= 1 and stride >= 1 are required "
                           f"(got {cfg.frames}, {cfg.frame_step}, {cfg.stride})")
    span = (cfg.frames - 1) * cfg.frame_step
    return list(range(0, max(n_frames - span, 0), cfg.stride))


def window_frames(start: int, cfg: InitConfig) -> np.ndarray:
    return start + cfg.frame_step * np.arange(cfg.frames)


def imu_covers(imu: ImuSamples, t0: int, t1: int) -> bool:
    return imu.t_ns[0] <= t0 and imu.t_ns[-1] >= t1


def run_windows(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, noise: ImuNoise,
                cfg: InitConfig, starts: list[int] | None = None,
                progress: bool = False) -> Iterator[InitResult]:
    """Yield the InitResult of every window (see the module docstring)."""
    if starts is None:
        starts = window_starts(tracks.n_frames, cfg)
    it = starts
    if progress:
        from ..progress import bar
        it = bar(starts, desc="init windows")
    for s in it:
        frames = window_frames(s, cfg)
        win = make_window(tracks, camera, frames, cfg.pixel_noise, cfg.min_track_length,
                          cfg.max_features)
        yield try_initialize(imu, win, noise, cfg)


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.9g}"


def init_csv_row(r: InitResult) -> str:
    vals = [*r.v_B0, *r.g_B0, r.roll, r.pitch, *r.b_a, *r.b_g, r.g_norm]
    return ",".join([str(r.t0_ns), r.status, *map(_fmt, vals), str(len(r.frame_t_ns)),
                     str(len(r.feature_ids)), f"{r.window_s:.6f}",
                     f"{r.timings_ms.get('total', float('nan')):.3f}"])


def write_init_csv(path: str | Path, results: list[InitResult]) -> None:
    with atomic_write(path) as fh:
        fh.write(INIT_CSV_COLUMNS + "\n")
        fh.writelines(init_csv_row(r) + "\n" for r in results)
