"""The back-end interface: one frozen input payload, one typed output, a registry by name.

A back-end is a function ``run(BackendInput) -> BackendOutput`` registered under its name
with :func:`register_backend`; ``vigraph.pipeline.run`` looks it up by ``RunConfig.backend``,
the CLI's ``--backend`` choices and the unknown-name error come from :func:`backend_names`.
docs/architecture.md shows how to add one (``imu_only.py`` is the worked example).

Frames and units (docs/architecture.md): world W z up, body B = IMU, times int64 ns, the
trajectory world-from-body with one row per camera frame from ``first_frame`` (the seed's
frame) to ``last_frame``; covariances over [rotation (body-frame perturbation, rad),
position (world, m), velocity (world, m/s)].
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from ..errors import ConfigError, VigraphError
from ..types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from .seed import Seed

# The modules of the built-in back-ends; importing one registers it (they import their heavy
# implementation, gtsam among it, only when run).
BUILTIN_BACKENDS = ("vigraph.backends.smoother", "vigraph.backends.msckf",
                    "vigraph.backends.graph_msckf", "vigraph.backends.imu_only")


@dataclass(frozen=True, eq=False)
class BackendInput:
    """Everything a back-end gets (read-only).

    imu, noise : the IMU readings (body frame) and their continuous-time noise densities.
    camera : cam0's model (intrinsics, distortion, T_B_C). tracks : the feature tracks (raw
    pixels). seed : the start state at frame ``first_frame`` and its prior covariance (from the
    closed form; a back-end may replace it, as the smoother's ``use_init_priors: false`` does).
    first_frame, last_frame : the frame range to estimate (indices into tracks.frame_t_ns,
    inclusive). gravity : |g| [m/s^2] (g_W = [0, 0, -gravity]). config : the back-end's own
    config section (None if it has none). sections : the further sections it declared it reads
    (e.g. graph-msckf reads ``smoother`` and ``msckf``). progress : wraps an iterable in a
    progress bar (or None). observer : called as ``observer(frame, t_ns, R_W_B, p_W)`` with each
    state as the back-end estimates it (a live view, ``vigraph run --viz rerun``; or None).
    seed_at : ``seed_at(tracks, camera, first, last)`` is the closed-form seed of the first
    initialisation window in frames [first, last] of ``tracks`` (this input's, so a replaced
    input's own) that passes, as (its frame, Seed), or None when none does (the split batch's
    warm start in parallel seeds its chunks with it; or None).
    start : an estimate of this run (a Trajectory, a row per frame, as a back-end's output) to
    start from, or None: the batch takes it in place of its incremental warm start (the
    loop-closed solve on re-identified tracks, vigraph/loops, starts from the odometry's).
    loops : loop closures as relative-pose measurements, each (query frame, matched frame,
    T_match_query 4x4, its 6x6 covariance [rotation, translation] in the query's body frame),
    both frames keyframes of this input's run: iSAM2 adds each when it reaches the query
    (pipeline.close_loops); empty for every other run.
    rig : the other cameras of a rig (cameras beyond the first), each (CameraModel, FeatureTracks
    on ``tracks``' frames: a stereo feature has the same id in every camera that sees it);
    empty for one camera (vigraph/rig.py).
    """

    imu: ImuSamples
    noise: ImuNoise
    camera: CameraModel
    tracks: FeatureTracks
    seed: Seed
    first_frame: int
    last_frame: int
    gravity: float
    config: Any = None
    sections: Mapping[str, Any] = field(default_factory=dict)
    progress: Callable[[Iterable], Iterable] | None = None
    observer: Callable[[int, int, np.ndarray, np.ndarray], None] | None = None
    seed_at: Callable[[FeatureTracks, CameraModel, int, int], tuple | None] | None = None
    start: Trajectory | None = None
    loops: tuple = ()
    rig: tuple = ()

    def __post_init__(self):
        n = self.tracks.n_frames
        if not 0 <= self.first_frame <= self.last_frame < n:
            raise VigraphError(f"back-end frame range [{self.first_frame}, {self.last_frame}] is not "
                               f"inside the {n} frames")
        if int(self.tracks.frame_t_ns[self.first_frame]) != self.seed.state.t_ns:
            raise VigraphError("the seed's time is not the time of first_frame")
        object.__setattr__(self, "sections", MappingProxyType(dict(self.sections)))

    def section(self, name: str) -> Any:
        """A further config section this back-end declared (``reads=``) at registration."""
        try:
            return self.sections[name]
        except KeyError:
            raise KeyError(f"config section {name!r} was not declared by this back-end") from None

    def each(self, items: Iterable) -> Iterable:
        """``items`` wrapped in the progress callback (if any)."""
        return items if self.progress is None else self.progress(items)

    def observe(self, frame: int, t_ns: int, R_W_B: np.ndarray, p_W: np.ndarray) -> None:
        """Tell the observer (if any) the state just estimated at camera frame ``frame``."""
        if self.observer is not None:
            self.observer(frame, t_ns, R_W_B, p_W)


@dataclass(frozen=True)
class BackendStats:
    """What every back-end reports: the wall time of each update [ms] (a keyframe for the
    smoothers, a camera frame for the filters), failures it recovered from (with up to ten
    messages), and ``camera_updates``: how many camera measurements entered the estimate (the
    filters' features used in an update, SLAM observations included; the smoothers' vision
    factors: smart factors or landmarks; None for a back-end that uses no camera) - 0 means the
    result is dead reckoning, which the run says. A back-end adds its own fields by subclassing
    (a frozen dataclass whose fields all have defaults)."""

    update_ms: tuple[float, ...] = ()
    failures_recovered: int = 0
    failure_messages: tuple[str, ...] = ()
    camera_updates: int | None = None

    def summary(self) -> dict:
        """The fields as a JSON-ready dict, the update times as their median and 95th percentile."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "update_ms"}
        ms = np.asarray(self.update_ms, float)
        out["update_ms_median"] = float(np.median(ms)) if ms.size else None
        out["update_ms_p95"] = float(np.percentile(ms, 95)) if ms.size else None
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


@dataclass(frozen=True, eq=False)
class BackendOutput:
    """A back-end's result: ``trajectory`` (one row per camera frame from the input's
    first_frame, with covariances where the back-end has them), ``keyframes`` (the frame
    indices of the states it estimated; every frame for a filter) and its ``stats``; for the
    viewer, where a back-end reports them: ``windows`` (per trajectory row, the rows of the
    states in its sliding window after that frame: a filter's clones) and ``track_status``
    (track id -> "used" in an update, "rejected" by its tests, or "slam" when kept as a
    landmark in the state)."""

    trajectory: Trajectory
    keyframes: np.ndarray
    stats: BackendStats
    windows: tuple = ()
    track_status: dict = field(default_factory=dict)


@dataclass(frozen=True)
class BackendSpec:
    """A registered back-end: its ``name``, ``run`` function, the RunConfig ``section`` with its
    settings (None: it has none), further sections it ``reads``, ``describe`` (its config ->
    the settings worth a top-level field of summary.json, e.g. the smoother's mode), a
    one-line ``help`` and ``offset_pass``: with ``camera.estimate_time_offset`` the pipeline
    refines the camera-IMU offset for it by an MSCKF pass (pipeline.refine_time_offset; False
    for a back-end that estimates the offset itself or uses no camera); ``estimates_extrinsics``:
    it honours ``camera.estimate_extrinsics`` (the pipeline then calibrates its seed:
    pipeline.calibrate_seed)."""

    name: str
    run: Callable[[BackendInput], BackendOutput]
    section: str | None = None
    reads: tuple[str, ...] = ()
    describe: Callable[[Any], dict] | None = None
    help: str = ""
    offset_pass: bool = True
    estimates_extrinsics: bool = False

    def settings(self, config: Any) -> dict:
        """The summary fields ``describe`` gives for this back-end's config section."""
        return dict(self.describe(config)) if self.describe is not None else {}


_REGISTRY: dict[str, BackendSpec] = {}
_loaded = False


def register_backend(name: str, *, section: str | None = None, reads: tuple[str, ...] = (),
                     describe: Callable[[Any], dict] | None = None, help: str = "", offset_pass: bool = True,
                     estimates_extrinsics: bool = False):
    """Decorator: register ``run(BackendInput) -> BackendOutput`` under ``name``."""
    def deco(fn: Callable[[BackendInput], BackendOutput]):
        if name in _REGISTRY and _REGISTRY[name].run is not fn:
            raise ValueError(f"a back-end named {name!r} is already registered")
        _REGISTRY[name] = BackendSpec(name, fn, section, tuple(reads), describe, help, offset_pass, estimates_extrinsics)
        return fn
    return deco


def _load_builtins() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for module in BUILTIN_BACKENDS:
            importlib.import_module(module)


def backend_names() -> tuple[str, ...]:
    """The registered back-ends' names: the built-ins in BUILTIN_BACKENDS' order, then the
    others in registration order."""
    _load_builtins()
    rank = {m: i for i, m in enumerate(BUILTIN_BACKENDS)}
    return tuple(sorted(_REGISTRY, key=lambda n: rank.get(_REGISTRY[n].run.__module__, len(rank))))


def get_backend(name: str) -> BackendSpec:
    """The back-end registered as ``name``; ConfigError naming the registered ones if none is."""
    _load_builtins()
    if name not in _REGISTRY:
        raise ConfigError(f"unknown backend {name!r} (one of {', '.join(backend_names())})")
    return _REGISTRY[name]
