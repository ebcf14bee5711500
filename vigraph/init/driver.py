"""Sliding-window driver: the closed form on successive windows of a sequence.

Window j uses the camera frames start_j + i * frame_step, i = 0 .. frames - 1, with
start_j = first + j * stride. :func:`run_windows` solves every window (``vigraph init``);
:func:`first_initialization` the successive windows from a frame until one passes its guards,
within a time limit (``vigraph run``, as VINS-Mono and ORB-SLAM3 retry). Each window gives one
InitResult and one row of init.csv:

    t0_ns,status,vx,vy,vz,gx,gy,gz,roll,pitch,bax,bay,baz,bgx,bgy,bgz,g_norm,
    n_frames,n_features,window_s,solve_ms

(v and g in the body frame at t0, SI units, radians; status 'ok' or the reason; solve_ms the
wall time spent on the window, all stages).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ..config import STANDARD_GRAVITY, InitConfig
from ..errors import INIT_HINTS, VigraphError
from ..io.atomic import atomic_write
from ..types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, InitResult
from .initializer import refit_residual, try_initialize
from .robust import clean_window, refined_inliers
from .window import make_window

# A time offset beyond this share of the search span is "on the edge" (not determined), and so
# many passing windows are tried for one that is determined. Two: each costs a robust solve and
# a search (2.5 s on the real hand-held slice, where five never determined it: 10 s of its 15 s
# initialisation), and an offset the windows leave open is estimated by the back-end's pass.
OFFSET_EDGE = 0.95
OFFSET_EDGE_WINDOWS = 2

INIT_CSV_COLUMNS = ("t0_ns,status,vx,vy,vz,gx,gy,gz,roll,pitch,bax,bay,baz,bgx,bgy,bgz,"
                    "g_norm,n_frames,n_features,window_s,solve_ms")


def window_starts(n_frames: int, cfg: InitConfig, first: int = 0, last: int | None = None) -> list[int]:
    """First frame of every window that fits in frames [first, last] (default: all n_frames)."""
    if cfg.frames < 2 or cfg.frame_step < 1 or cfg.stride < 1:
        raise VigraphError(f"init: frames >= 2, frame_step >= 1 and stride >= 1 are required "
                           f"(got {cfg.frames}, {cfg.frame_step}, {cfg.stride})")
    last = n_frames - 1 if last is None else last
    span = (cfg.frames - 1) * cfg.frame_step
    return list(range(first, max(last - span + 1, first), cfg.stride))


def window_frames(start: int, cfg: InitConfig) -> np.ndarray:
    """The frame indices of the window that starts at frame ``start``."""
    return start + cfg.frame_step * np.arange(cfg.frames)


def run_windows(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, noise: ImuNoise,
                cfg: InitConfig, starts: list[int] | None = None, progress: bool = False,
                gravity: float = STANDARD_GRAVITY, last: int | None = None, rig: tuple = ()) -> Iterator[InitResult]:
    """Yield the InitResult of every window (see the module docstring; an ill-conditioned one
    grown within frames [start, ``last``]: :func:`solve_start`), |g| = ``gravity``; ``rig``: a
    rig's other cameras, (CameraModel, FeatureTracks on these frames) each, whose observations
    the windows take too (window.make_window)."""
    if starts is None:
        starts = window_starts(tracks.n_frames, cfg)
    it = starts
    if progress:
        from ..progress import bar
        it = bar(starts, desc="init windows")
    for s in it:
        yield solve_start(imu, tracks, camera, noise, cfg, s, gravity, last, rig)


def solve_start(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, noise: ImuNoise,
                cfg: InitConfig, start: int, gravity: float = STANDARD_GRAVITY, last: int | None = None,
                rig: tuple = ()) -> InitResult:
    """The window at frame ``start``, grown while it is ill-conditioned: solved again with the
    frames taken every 2, 3 .. (1 + ``cfg.grow_steps``) x ``cfg.frame_step`` (a longer span:
    more excitation and parallax; a large stated IMU noise needs it) as long as it fits in
    frames [start, ``last``]. The first grown window that passes is the result; if none does,
    the window as configured (its reason, the growth said in its message)."""
    last = tracks.n_frames - 1 if last is None else last
    r = _solve(imu, tracks, camera, noise, cfg, window_frames(start, cfg), gravity, rig)
    if r.status != "ill_conditioned":
        return r
    tried = []
    for k in range(2, cfg.grow_steps + 2):
        frames = window_frames(start, dataclasses.replace(cfg, frame_step=cfg.frame_step * k))
        if frames[-1] > last:
            break
        grown = _solve(imu, tracks, camera, noise, cfg, frames, gravity, rig)
        if grown.ok:
            return dataclasses.replace(grown, notes=(*grown.notes, f"window grown to frames every "
                                                                   f"{cfg.frame_step * k} (x{k}): ill-conditioned "
                                                                   f"at {cfg.frame_step}"))
        tried.append(f"x{k}: {grown.status}")
    if not tried:
        return r
    return dataclasses.replace(r, message=f"{r.message} (grown {', '.join(tried)})")


def _solve(imu, tracks, camera, noise, cfg: InitConfig, frames: np.ndarray, gravity: float, rig: tuple = ()
           ) -> InitResult:
    win = make_window(tracks, camera, frames, cfg.pixel_noise, cfg.min_track_length, cfg.max_features, imu, rig)
    return try_initialize(imu, win, noise, cfg, gravity)


@dataclass(frozen=True, eq=False)
class InitSearch:
    """The first window that passed: its ``result``, its first ``frame``, how many windows were
    ``tried``, the ``reasons`` (status -> count) of those that failed before it, and the
    camera-IMU time offset found on it (``time_offset_s``, relative to the frame times given;
    0 unless searched; ``offset_curve``: the (offset [s], residual) pairs evaluated;
    ``time_offset_sigma_s`` its 1-sigma from the residual's curvature; ``offset_significant``:
    with the automatic clock, whether it is told apart from 0 - False: the clocks are taken as
    synchronised and ``time_offset_s`` is 0, ``offset_found_s`` keeps what the search found)."""

    result: InitResult
    frame: int
    tried: int
    reasons: dict = field(default_factory=dict)
    time_offset_s: float = 0.0
    offset_curve: tuple = ()
    time_offset_sigma_s: float = float("nan")
    offset_significant: bool | None = None
    offset_found_s: float = float("nan")


def search_time_offset(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, noise: ImuNoise,
                       cfg: InitConfig, start: int, span_s: float, gravity: float = STANDARD_GRAVITY,
                       at_zero: InitResult | None = None, rig: tuple = ()
                       ) -> tuple[float, InitResult, tuple, bool, float]:
    """The camera-IMU time offset in [-span_s, span_s] [s] that best fits the window starting at
    frame ``start``: the refined closed form's weighted residual rho(d) at the frame times
    shifted by d is sqrt(noise^2 + (d * image motion)^2), so rho^2 is a parabola in d. It is
    evaluated at 0, +-span/2, +-span; a parabola through the best and its neighbours gives d1,
    one through d1 and d1 +- span/8 the answer, all on the same observations (with
    ``cfg.robust``: the inliers of the solution at 0, solved plainly), each rho(d) refined from
    the solution at 0 (initializer.refit_residual: a few iterations, not a solve) and the window
    solved in full once, at the answer. Returns (offset, the
    InitResult there, the (offset, residual) pairs tried, whether it is determined: the final
    parabola convex and the optimum inside the span, and its 1-sigma); the window must pass at
    0.
    """
    # the frames of the window solved at 0 (grown when ill-conditioned: solve_start)
    frames = window_frames(start, cfg) if at_zero is None else np.searchsorted(tracks.frame_t_ns, at_zero.frame_t_ns)
    seen: dict[float, float] = {}  # offset -> residual

    def window(d: float):
        return make_window(tracks.shifted(d), camera, frames, cfg.pixel_noise, cfg.min_track_length,
                           cfg.max_features, imu, tuple((cam, tr.shifted(d)) for cam, tr in rig))

    # one set of observations for every d: the inliers of the solution at 0 (a robust solve per d
    # would let the outlier test absorb the clock error, and rho(d) would not be one curve)
    keep, plain = None, cfg
    w0 = window(0.0)
    r0 = at_zero if at_zero is not None else try_initialize(imu, w0, noise, cfg, gravity)
    if cfg.robust and r0.ok:
        # the gate, not the inlier threshold: at a wrong clock, fast-moving features fit worse
        keep = refined_inliers(imu, w0, r0.v_B0, r0.g_B0, r0.b_a, r0.b_g, cfg.outlier_gate_sigma)
        keep &= np.isin(w0.feature_ids[w0.obs_feature], r0.feature_ids)
        plain = dataclasses.replace(cfg, robust=False)

    def at(d: float):
        return window(d) if keep is None else clean_window(window(d), keep, cfg.min_track_length)

    def f(d: float) -> float:
        # rho(d) refined from the solution at 0 (refit_residual): a few iterations, not a solve
        d = float(np.clip(d, -span_s, span_s))
        if d not in seen:
            seen[d] = refit_residual(imu, at(d), plain, r0, gravity) if r0.ok else float("nan")
        return seen[d] ** 2 if np.isfinite(seen[d]) else np.inf

    parabolas = []  # (a, b, c) of every parabola fitted, rho^2 = a d^2 + b d + c

    def vertex(x: np.ndarray, y: np.ndarray) -> float:
        """The parabola's minimum through three points (the middle one if it is not convex)."""
        a, b, c = np.linalg.solve(np.vander(x, 3), y)
        parabolas.append((a, b, c))
        return float(-b / (2 * a)) if a > 0 else float(x[1])

    grid = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * span_s
    vals = np.array([f(d) for d in grid])
    k = int(np.clip(np.argmin(vals), 1, 3))
    x, y = grid[k - 1:k + 2], vals[k - 1:k + 2]
    d1 = vertex(x, y) if np.all(np.isfinite(y)) else float(grid[np.argmin(vals)])
    h = span_s / 8
    x2 = np.clip(np.array([d1 - h, d1, d1 + h]), -span_s, span_s)
    y2 = np.array([f(d) for d in x2])
    best = vertex(x2, y2) if np.all(np.isfinite(y2)) and len(set(x2)) == 3 else d1
    best = float(np.clip(best, -span_s, span_s))
    if not np.isfinite(f(best)):  # the vertex could not be refined: the best point tried
        best = min(seen, key=lambda d: f(d))
    # the window solved in full at the offset found (the seed's solution)
    result = r0 if best == 0.0 else try_initialize(imu, at(best), noise, plain, gravity)
    curve = tuple(sorted(seen.items()))
    a, b, c = parabolas[-1] if parabolas else (0.0, 0.0, 0.0)
    determined = a > 0 and abs(best) < OFFSET_EDGE * span_s and result.ok
    # rho^2 is the mean of M squared whitened residuals of variance s^2 (1 when the stated noise is
    # right; the parabola's minimum rho_min^2 estimates it), so the chi-square M rho^2(d) / s^2
    # has the Hessian 2 M a / s^2 and d's variance is s^2 / (M a)
    n_res = 2 * len(window(0.0).obs_feature) if keep is None else 2 * int(keep.sum())
    rho_min = np.sqrt(max(c - b * b / (4 * a), 1e-12)) if determined else np.nan
    sigma = float(rho_min / np.sqrt(n_res * a)) if determined and n_res else float("nan")
    return best, result, curve, bool(determined), sigma


# The automatic clock takes an offset found as the clocks' when it is this many sigmas from 0:
# the curvature's sigma leaves out the model's systematic error (on a slow window after a rest,
# synchronised data gave -1.75 +- 0.54 ms), and 15 ms is 30-60 of them (docs/time_offset.md).
OFFSET_SIGNIFICANT_SIGMAS = 5.0


def offset_decision(d: float, sigma: float) -> bool:
    """Whether an offset ``d`` found with ``sigma`` is told apart from 0 (OFFSET_SIGNIFICANT_SIGMAS)."""
    return bool(np.isfinite(sigma)) and abs(d) > OFFSET_SIGNIFICANT_SIGMAS * sigma


def first_initialization(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, noise: ImuNoise,
                         cfg: InitConfig, first: int, last: int, search_s: float,
                         gravity: float = STANDARD_GRAVITY, offset_span_s: float = 0.0,
                         max_wall_s: float = float("inf"), progress: bool = False,
                         offset_auto: bool = False, at_first: InitResult | None = None, rig: tuple = ()) -> InitSearch:
    """The closed form on the windows from frame ``first`` (every ``cfg.stride`` frames, inside
    [first, last]) until one passes its guards; windows starting more than ``search_s`` seconds
    after ``first`` are not tried, nor any after ``max_wall_s`` seconds of work. With
    ``offset_span_s`` > 0 the camera-IMU time offset is searched on the window that passed
    (:func:`search_time_offset`); a window whose offset is not determined hands over to the
    next passing windows (up to OFFSET_EDGE_WINDOWS; the first is kept if none does
    better); with ``offset_auto`` an offset that is not significant (:func:`offset_decision`)
    gives the window's solution at 0 (the clocks taken as synchronised). ``at_first``: the
    window at ``first`` already solved (not solved again); ``rig``: as :func:`run_windows`'s. None
    passing is a VigraphError that says why (the reasons of the windows tried) and what to do
    (errors.INIT_HINTS)."""
    started = time.perf_counter()
    t_limit = tracks.frame_t_ns[first] + int(search_s * 1e9)
    starts = [s for s in window_starts(tracks.n_frames, cfg, first, last) if tracks.frame_t_ns[s] <= t_limit]
    reasons = Counter()
    failed = []  # the starts of the windows that failed
    tried = 0
    edge, edge_windows = None, 0  # the first passing window whose offset lay on the span's edge
    known = at_first is not None and starts and starts[0] == first
    solved = run_windows(imu, tracks, camera, noise, cfg, starts[1:] if known else starts, progress,
                         gravity=gravity, last=last, rig=rig)
    if known:
        solved = itertools.chain([at_first], solved)
    for tried, (s, r) in enumerate(zip(starts, solved), 1):
        if r.ok:
            if offset_span_s > 0:
                at_zero = r
                d, r, curve, determined, sigma = search_time_offset(imu, tracks, camera, noise, cfg, s,
                                                                    offset_span_s, gravity, r, rig)
                found = InitSearch(r, s, tried, dict(reasons), d, curve, sigma, offset_found_s=d)
                if not r.ok:  # the window fails at the offset found: its solution at 0 stands
                    found = dataclasses.replace(found, result=at_zero, time_offset_s=0.0)
                if offset_auto and determined:
                    significant = offset_decision(d, sigma)
                    found = dataclasses.replace(found, offset_significant=significant)
                    if not significant:
                        return dataclasses.replace(found, result=at_zero, time_offset_s=0.0)
                # a flat or edge optimum is a window with too little image motion to tell the
                # clocks apart: the next passing windows (up to OFFSET_EDGE_WINDOWS) are tried
                if determined:
                    return found
                edge, edge_windows = edge or found, edge_windows + 1
                if edge_windows >= OFFSET_EDGE_WINDOWS:
                    return edge
                continue
            return InitSearch(r, s, tried, dict(reasons))
        reasons[r.status] += 1
        failed.append(s)
        if time.perf_counter() - started > max_wall_s:
            break
    if edge is not None:
        return edge
    span = (cfg.frames - 1) * cfg.frame_step
    why = ", ".join(f"{k} x{v}" for k, v in reasons.most_common()) or (
        f"no complete window: {last - first + 1} frames in range, a window spans {span + 1} "
        f"(init.frames {cfg.frames} every {cfg.frame_step})")
    what = f"{tried} of {len(starts)} windows in {time.perf_counter() - started:.0f} s of work"
    hint = f": {INIT_HINTS.get(reasons.most_common(1)[0][0], '')}" if reasons else ""
    cause = noise_diagnosis(imu, tracks, camera, noise, cfg, failed, gravity, rig) if failed else ""
    if cause:
        hint = f": {cause}"
    searched = (min(int(tracks.frame_t_ns[min(last, tracks.n_frames - 1)]), t_limit) - int(tracks.frame_t_ns[first])) * 1e-9
    raise VigraphError(f"initialisation failed: no window passed in the {searched:.1f} s of data searched "
                       f"({what}; {why}){hint}")


# A datasheet's noise of an industrial MEMS IMU (EuRoC's ADIS16448, the simulator's default):
# what a stated noise is held against when no window initialises.
DATASHEET_NOISE = {"gyro_noise_density": 1.6968e-4, "accel_noise_density": 2.0e-3,
                   "gyro_random_walk": 1.9393e-5, "accel_random_walk": 3.0e-3}
# A stated density this far (either way) from the datasheet's is put to the test, on so many
# of the failed windows.
NOISE_SUSPECT_RATIO = 10.0
NOISE_TEST_WINDOWS = 3
_NOISE_NAMES = {"accel_noise_density": ("accelerometer noise density", "m/s^2/sqrt(Hz)"),
                "gyro_noise_density": ("gyroscope noise density", "rad/s/sqrt(Hz)")}


def noise_diagnosis(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, noise: ImuNoise,
                    cfg: InitConfig, failed: list[int], gravity: float = STANDARD_GRAVITY, rig: tuple = ()) -> str:
    """Whether the stated IMU noise is why no window passed, found by trying: when a stated
    density is NOISE_SUSPECT_RATIO or more from the datasheet's (DATASHEET_NOISE), up to
    NOISE_TEST_WINDOWS of the ``failed`` windows are solved again with the datasheet's noise;
    if any then passes, the sentence naming the stated value (else "": the noise is not it)."""
    ratios = {k: getattr(noise, k) / DATASHEET_NOISE[k] for k in _NOISE_NAMES if getattr(noise, k) > 0}
    suspect = {k: r for k, r in ratios.items() if r >= NOISE_SUSPECT_RATIO or r <= 1 / NOISE_SUSPECT_RATIO}
    if not suspect:
        return ""
    datasheet = ImuNoise(**DATASHEET_NOISE, rate_hz=noise.rate_hz)
    pick = [failed[int(i)] for i in np.unique(np.linspace(0, len(failed) - 1, min(NOISE_TEST_WINDOWS, len(failed))).round())]
    passed = sum(r.ok for r in run_windows(imu, tracks, camera, datasheet, cfg, pick, gravity=gravity, rig=rig))
    if not passed:
        return ""
    k = max(suspect, key=lambda name: abs(np.log(suspect[name])))
    label, unit = _NOISE_NAMES[k]
    r = suspect[k]
    how = f"{r:.0f}x" if r > 1 else f"1/{1 / r:.0f} of"
    return (f"the stated IMU noise is the cause: {passed} of {len(pick)} of the failed windows pass with a "
            f"datasheet's noise (accelerometer {DATASHEET_NOISE['accel_noise_density']:g}, gyroscope "
            f"{DATASHEET_NOISE['gyro_noise_density']:g}), and the stated {label} {getattr(noise, k):.3g} {unit} "
            f"is {how} that: check the IMU noise values (imu0/sensor.yaml or --imu-calib; values inflated for "
            f"a filter, or in other units)")


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.9g}"


def init_csv_row(r: InitResult) -> str:
    """One row of init.csv (the module docstring's columns)."""
    vals = [*r.v_B0, *r.g_B0, r.roll, r.pitch, *r.b_a, *r.b_g, r.g_norm]
    return ",".join([str(r.t0_ns), r.status, *map(_fmt, vals), str(len(r.frame_t_ns)),
                     str(len(r.feature_ids)), f"{r.window_s:.6f}",
                     f"{r.timings_ms.get('total', float('nan')):.3f}"])


def write_init_csv(path: str | Path, results: list[InitResult]) -> None:
    """init.csv with one row per window, written atomically."""
    with atomic_write(path) as fh:
        fh.write(INIT_CSV_COLUMNS + "\n")
        fh.writelines(init_csv_row(r) + "\n" for r in results)
