"""What a smoother run returns and records (docs/smoother.md): its stats (SmootherStats, the
back-end's BackendStats with the smoother's counts), its result (SmootherResult), a track's
factor slot (Track) and the running record every strategy keeps (Record)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...memory import peak_rss_mb
from ..base import BackendStats


# Failure messages kept in the stats (the count is complete).
MAX_MESSAGES = 10


@dataclass(frozen=True)
class SmootherStats(BackendStats):
    """The smoother's report: ``keyframes``, keyframes whose marginal covariance could not be
    computed (``covariance_failures``; their rows go without one, ``covariance_gaps`` says why), those whose marginal GTSAM's
    query refused and the solver's whole linear graph gave (``covariances_retried``), peak and
    per-keyframe resident memory [MB], the incremental run's time [s] and, in batch mode, the batch solve's time [s]
    and its graph error before and after, and its Levenberg-Marquardt iterations; the segments it
    was solved in, on how many workers, and their peak resident memory [MB] (None: here); the
    IMU bias random walks raised to their floor ({name: [stated, used]}, factors.bias_walk_floor);
    of the failures (``failures_recovered``), those iSAM2 recovered from by rebuilding its solver
    with all it held (``solver_rebuilds``: nothing lost) and those that restarted it from the last
    state (``solver_restarts``: the smoothing and covariances before are lost); iSAM2's final
    Gauss-Newton steps taken, the track segments its gate at the solution took out and the
    graph's error before and after them (the last without those segments)
    (``isam2_final_iterations``, ``isam2_gated_at_solution``, ``isam2_final_error``;
    Isam2Smoother._polish)."""

    keyframes: int = 0
    zero_velocity_updates: int = 0
    covariance_failures: int = 0
    covariances_retried: int = 0
    peak_rss_mb: float = 0.0
    rss_mb_by_keyframe: tuple[float, ...] = ()
    incremental_s: float = 0.0
    batch_s: float | None = None
    batch_error_before: float | None = None
    batch_error_after: float | None = None
    batch_iterations: int | None = None
    batch_segments: int | None = None
    batch_workers: int | None = None
    batch_worker_peak_rss_mb: float | None = None
    batch_warm_chunks: int | None = None
    batch_covariances_anchored_at_s: tuple = ()
    calibration: dict = field(default_factory=dict)
    time_offset_s: dict = field(default_factory=dict)
    bias_walks_raised: dict = field(default_factory=dict)
    solver_rebuilds: int = 0
    solver_restarts: int = 0
    gauge_anchors: int = 0
    isam2_final_iterations: int = 0
    isam2_gated_at_solution: int = 0
    isam2_final_error: tuple = ()
    recoveries: tuple = ()
    keyframes_resected: int = 0
    covariance_gaps: tuple = ()
    loop_factors: int | None = None


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """What a strategy returns: the keyframes (frame indices), the estimate of each
    (keyframe index -> (gtsam NavState, ConstantBias)), their 9x9 covariances (keyframe index
    -> [rotation (body), position (world), velocity (world)]), the stats and, where the strategy
    says, each track's status at the solution (BackendOutput.track_status)."""

    keyframes: np.ndarray
    states: dict
    covariances: dict
    stats: SmootherStats
    track_status: dict = field(default_factory=dict)


@dataclass
class Track:
    """A track's keyframe observations [(keyframe index, pixel)], its smart factor and slot."""

    obs: list = field(default_factory=list)
    factor: object = None
    slot: int = -1

    def last_keyframe(self) -> list:
        """The observations of its last keyframe (a rig's cameras give one each): where the
        track goes on in a new factor."""
        return [o for o in self.obs if o[0] == self.obs[-1][0]]


@dataclass
class Record:
    """Counters filled while a strategy runs."""

    failures: int = 0
    messages: list = field(default_factory=list)
    covariance_failures: int = 0
    covariances_retried: int = 0
    zupts: int = 0
    vision_factors: int = 0
    update_ms: list = field(default_factory=list)
    rss_mb: list = field(default_factory=list)
    calibration: dict = field(default_factory=dict)
    bias_walks_raised: dict = field(default_factory=dict)
    rebuilds: int = 0
    restarts: int = 0
    gauge_anchors: int = 0
    final_iterations: int = 0
    gated_at_solution: int = 0
    final_error: list = field(default_factory=list)  # the graph's error before and after
    recoveries: list = field(default_factory=list)  # each recovery: when, how, its cost, what was lost
    resections: int = 0  # keyframes started from vision across filled-in IMU readings
    covariance_gaps: list = field(default_factory=list)  # keyframes without a covariance, and why
    loop_factors: int | None = None  # loop closures added (BackendInput.loops; None: none given)

    def fail(self, e: Exception) -> None:
        """One failed update, counted; its message kept (the first MAX_MESSAGES, in one line)."""
        self.failures += 1
        if len(self.messages) < MAX_MESSAGES:
            self.messages.append(first_line(e))

    def covariance_missing(self, t_s: float, j: int, why: str) -> None:
        """Keyframe ``j`` (at ``t_s``) has no covariance: its rows go without one, and say why
        (summary.json covariance_gaps)."""
        self.covariance_failures += 1
        if len(self.covariance_gaps) < MAX_MESSAGES:
            self.covariance_gaps.append({"t_s": round(t_s, 3), "keyframe": int(j), "why": why})

    def recovered(self, t_s: float, j: int, how: str, cost_s: float, lost: str) -> None:
        """One recovery from a failed update (kept for the first MAX_MESSAGES; the counts are
        complete): at ``t_s`` [s] from the data's first frame, keyframe ``j``, ``how``, its wall
        time ``cost_s`` and what the estimate ``lost``."""
        if len(self.recoveries) < MAX_MESSAGES:
            self.recoveries.append({"t_s": round(t_s, 3), "keyframe": int(j), "how": how,
                                    "cost_s": round(cost_s, 4), "lost": lost})

    def stats(self, keyframes: int, **extra) -> SmootherStats:
        """The run's SmootherStats over ``keyframes`` (the memory series thinned to ~50 points);
        ``extra``: the strategy's own fields."""
        rss = self.rss_mb[:: max(1, len(self.rss_mb) // 50)]
        return SmootherStats(update_ms=tuple(self.update_ms), failures_recovered=self.failures,
                             failure_messages=tuple(self.messages), keyframes=keyframes,
                             zero_velocity_updates=self.zupts, camera_updates=self.vision_factors,
                             covariance_failures=self.covariance_failures,
                             covariances_retried=self.covariances_retried,
                             peak_rss_mb=peak_rss_mb(), rss_mb_by_keyframe=tuple(rss), calibration=self.calibration,
                             time_offset_s=self.calibration.get("time_offset_s", {}),
                             bias_walks_raised=self.bias_walks_raised, solver_rebuilds=self.rebuilds,
                             solver_restarts=self.restarts, gauge_anchors=self.gauge_anchors,
                             isam2_final_iterations=self.final_iterations,
                             isam2_gated_at_solution=self.gated_at_solution,
                             isam2_final_error=tuple(self.final_error), recoveries=tuple(self.recoveries),
                             keyframes_resected=self.resections, covariance_gaps=tuple(self.covariance_gaps),
                             loop_factors=self.loop_factors, **extra)


def first_line(e: Exception) -> str:
    """An exception's message in one line (gtsam's name the variable on the second)."""
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    return " ".join(lines[:2])[:200] if lines else type(e).__name__
