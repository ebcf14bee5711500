"""The smoother's strategies: iSAM2, fixed-lag and batch over keyframes (docs/smoother.md).

Per keyframe j (state X(j) pose, V(j) velocity, B(j) bias), the shared loop of
:class:`IncrementalSmoother` adds CombinedImuFactor(X(j-1), V(j-1), X(j), V(j), B(j-1), B(j))
with the preintegrated readings, the new state predicted from the last estimate, and the
smart factors the strategy says are due; then the strategy updates its solver and reads the
estimate. A failure (IndeterminantLinearSystemException and other GTSAM errors) restarts the
solver from the last good state with priors, and is counted.

- :class:`Isam2Smoother`: every track seen at j either grows its smart factor IN PLACE (iSAM2
  is told through ISAM2UpdateParams.newAffectedKeys, keeping a track-id -> factor-slot map)
  or, once seen in ``min_observations`` keyframes, enters the graph. With a rolling shutter a
  factor's rig (one camera per observation) is fixed when it is made: a grown track's factor is
  made anew and replaces the old one (ISAM2UpdateParams.removeFactorIndices).
- :class:`FixedLagSmoother`: IncrementalFixedLagSmoother with the keyframe times; a track's
  smart factor enters once, complete (when the track ends, is full, or its first keyframe is
  about to leave the window), so the smoother marginalises it with the poses and no factor is
  ever removed.
- :class:`BatchSmoother`: Levenberg-Marquardt over all keyframes (including those before the
  initialisation window, seeded by integrating the IMU backwards), warm-started from a
  fixed-lag (or, ``batch_warm_start``, an iSAM2) run without covariances; for a split solve
  on several workers, in chunks at once (warm_start.py).
Each returns a :class:`SmootherResult`; :func:`run_smoother` is the ``smoother`` back-end.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

import gtsam
from gtsam.symbol_shorthand import B, V, X

from ...config import SmootherConfig
from ...errors import VigraphWarning
from ...memory import peak_rss_mb, rss_mb
from ...types import FeatureTracks
from ..base import BackendInput, BackendOutput, BackendStats
from ..seed import Seed, naive_seed
from .calibration import TD_KEY, E_KEY, C, CameraCalibration
from .batch_problem import BatchProblem, segment_bounds
from .factors import (GAUGE_FREE_INFO, RESTART_SIGMAS, KeyframeFactors, bias, joint_covariances, joint_prior,
                      keyframe_covariance, keyframe_of, linearize, loop_factor, marginals, pose, world_covariance)
from . import warm_start
from .segments import Covariances, SegmentedSolver, executor

# With loop factors, the newest keyframes the horizon's marginalisation keeps at the root in
# time order when max_factor_keyframes is 0 (the reach of the tracks' factors otherwise).
LOOP_ROOT_KEYFRAMES = 15
# Failure messages kept in the stats (the count is complete).
MAX_MESSAGES = 10
# What gtsam raises for an under-constrained system or a key it no longer holds
# (pybind11's translations of the C++ exceptions).
GTSAM_ERRORS = (RuntimeError, IndexError, ValueError)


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


@dataclass
class _Record:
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
        self.failures += 1
        if len(self.messages) < MAX_MESSAGES:
            self.messages.append(_first_line(e))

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


def _first_line(e: Exception) -> str:
    """An exception's message in one line (gtsam's name the variable on the second)."""
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    return " ".join(lines[:2])[:200] if lines else type(e).__name__


def restart_seed(seed: Seed) -> Seed:
    """The loose priors of a restart that has no marginal of the past (RESTART_SIGMAS)."""
    return Seed(seed.state, np.eye(3) * RESTART_SIGMAS["rot"] ** 2, np.eye(3) * RESTART_SIGMAS["pos"] ** 2,
                np.eye(3) * RESTART_SIGMAS["vel"] ** 2, np.eye(3) * RESTART_SIGMAS["ba"] ** 2,
                np.eye(3) * RESTART_SIGMAS["bg"] ** 2)


def anchor_information(P: np.ndarray, cap: float) -> np.ndarray | None:
    """The information (3, 3) that brings a position covariance ``P`` down to ``cap`` [m] (1-sigma)
    along the directions where it exceeds it, and no other (docs/smoother.md "The gauge at iSAM2's
    horizon"), or None when it is inside the cap."""
    lam, U = np.linalg.eigh(0.5 * (P + P.T))
    cap2 = cap ** 2
    add = np.where(lam > cap2, 1.0 / cap2 - 1.0 / np.maximum(lam, 1e-300), 0.0)
    return (U * add) @ U.T if add.any() else None


def select_keyframes(tracks: FeatureTracks, first: int, last: int, cfg: SmootherConfig) -> np.ndarray:
    """Frame indices of the keyframes in [first, last] by the configured policy (the last
    frame is always one)."""
    t = tracks.frame_t_ns
    if cfg.keyframe == "every":
        return np.arange(first, last + 1)
    out = [first]
    last_uv = dict(zip(*tracks.at_frame(first)))
    for f in range(first + 1, last + 1):
        dt = (t[f] - t[out[-1]]) * 1e-9
        if cfg.keyframe == "time":
            if dt >= cfg.keyframe_interval_s - 1e-6:
                out.append(f)
            continue
        ids, uv = tracks.at_frame(f)
        common = [np.linalg.norm(u - last_uv[i]) for i, u in zip(ids.tolist(), uv) if i in last_uv]
        moved = np.median(common) if common else np.inf
        if moved >= cfg.keyframe_parallax_px or dt >= cfg.keyframe_interval_s:
            out.append(f)
            last_uv = dict(zip(ids.tolist(), uv))
    if out[-1] != last:
        out.append(last)
    return np.array(out)


class IncrementalSmoother:
    """The keyframe loop shared by iSAM2 and the fixed-lag smoother. Subclasses choose the
    solver (:meth:`_new_solver`), when tracks enter (:meth:`_track_factors`), the update call
    (:meth:`_update`), how estimates are read (:meth:`_estimate`) and refreshed
    (:meth:`_after_keyframe`, :meth:`_finish`). ``covariances``: compute marginal covariances
    (default: the config's)."""

    def __init__(self, factors: KeyframeFactors, cfg: SmootherConfig, covariances: bool | None = None,
                 record: _Record | None = None, loops: tuple = ()):
        self.f = factors
        self.loops = loops  # BackendInput.loops (iSAM2 adds them: _loop_factors)
        self.cfg = cfg
        self.covariances = cfg.covariances if covariances is None else covariances
        self.record = record or _Record(bias_walks_raised=factors.bias_walks_raised)
        self.t = factors.tracks.frame_t_ns
        self.observe = None  # told each keyframe's estimate (run's observe)
        self._refused = []  # (keyframe, nav) whose marginal the solver refused (_retry_covariances)

    def keyframes(self, first: int, last: int) -> np.ndarray:
        """The keyframes (frame indices) of the frame range."""
        return select_keyframes(self.f.tracks, first, last, self.cfg)

    def run(self, seed: Seed, first: int, last: int, each=lambda x: x, observe=None) -> SmootherResult:
        """Smooth from frame ``first`` (the seed's) to ``last``; ``each`` wraps the keyframe
        loop (a progress bar), ``observe(frame, t_ns, R_W_B, p_W)`` is told each keyframe's
        estimate when it is made (BackendInput.observe)."""
        kfs = self.keyframes(first, last)
        self.track_status = {}
        self.observe = observe
        states, covs = self.smooth(seed, kfs, each)
        return SmootherResult(kfs, states, covs, self.record.stats(len(kfs)), self.track_status)

    def smooth(self, seed: Seed, keyframes: np.ndarray, each=lambda x: x) -> tuple[dict, dict]:
        """The loop over ``keyframes`` (the first at the seed's time): (states, covariances)
        per keyframe index."""
        self.kfs = keyframes
        j_of = {int(f): k for k, f in enumerate(keyframes)}
        self._loops_at = {}  # keyframe of the query -> [(keyframe of the match, T_match_query, cov)]
        for q, m, T, cov in self.loops:
            if int(q) in j_of and int(m) in j_of and j_of[int(m)] < j_of[int(q)]:
                self._loops_at.setdefault(j_of[int(q)], []).append((j_of[int(m)], T, cov))
        self.solver = self._new_solver()
        self.first_j = 0
        self._bare = False  # the solver at first_j starts from the bare restart priors (_restart)
        self._slots_before = 0  # the solver's factor slots before the current update
        nav = gtsam.NavState(pose(seed.state.R_W_B, seed.state.p_W), seed.state.v_W)
        b = bias(seed.state.b_a, seed.state.b_g)
        est, covs = {}, {}
        self._est, self._covs = est, covs
        prev = {}  # track id -> pixel at the previous keyframe (the standstill test)
        calib = self.f.calib
        self.calib_now = (calib.T_B_C, 0.0) if calib is not None else None  # (E, t_d) estimates
        for j in each(range(len(keyframes))):
            started = time.perf_counter()
            f = int(keyframes[j])
            graph = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            if j > 0:
                factor, pim = self.f.imu_factor(j, int(keyframes[j - 1]), f, b)
                nav = self._across_gap(j, f, pim.predict(nav, b), nav)
            if j != self.first_j:
                graph.add(factor)
            elif self._bare:  # after a restart that did not take (_restart)
                self.f.priors(graph, j, restart_seed(seed), nav, b)
            else:
                self.f.priors(graph, j, seed, nav, b, with_extrinsics=True)
            values.insert(X(j), nav.pose())
            values.insert(V(j), nav.velocity())
            values.insert(B(j), b)
            if calib is not None:
                if j == self.first_j:
                    calib.start(graph, values, *self.calib_now, e_prior=self._bare)
                self.f.camera(graph, values, j, f, nav, b, *self.calib_now)
            ids, z = self.f.observations(f)
            if self.cfg.zupt and j > self.first_j and self.f.at_rest(int(keyframes[j - 1]), f, b, prev, ids, z):
                graph.add(self.f.zero_velocity(j, self.cfg.zupt_sigma))
                self.record.zupts += 1
            prev = dict(zip(ids.tolist(), z))
            n_before = graph.size()
            for factor in self._track_factors(j, ids, self.f.with_rows(f, z, nav, b)):
                graph.add(factor)
            self.record.vision_factors += graph.size() - n_before
            for factor in self._loop_factors(j):
                graph.add(factor)
            failed = False
            try:
                try:
                    self._update(graph, values, j, n_before)
                except RuntimeError as e:  # IndeterminantLinearSystemException and friends
                    failed = True
                    self.record.fail(e)
                    t_fail = time.perf_counter()
                    if not self._recover(graph, values, j, n_before):
                        raise
                    self.record.rebuilds += 1
                    self.record.recovered(self._time_s(j), j, "rebuilt: a new solver given everything the old one "
                                          "held, in a fresh ordering", time.perf_counter() - t_fail, "nothing")
                nav, b = self._estimate(j)
                if calib is not None:
                    self.calib_now = self._calibration_estimate()
            except RuntimeError as e:
                if not failed:
                    self.record.fail(e)
                self.record.restarts += 1
                nav, b = self._restart(j, f, seed, nav, b, graph, values)
            self._bare = self._bare and j < self.first_j
            est[j] = (nav, b)
            if self.observe is not None:
                self.observe(f, int(self.t[f]), nav.pose().rotation().matrix(), nav.pose().translation())
            self._after_keyframe(j, est, covs)
            self.record.update_ms.append((time.perf_counter() - started) * 1e3)
            self.record.rss_mb.append(rss_mb())
        self._finish(est, covs)
        return est, covs

    def _across_gap(self, j: int, f: int, predicted, previous):
        """Keyframe j's start: the IMU's prediction ``predicted``; where the readings since the
        last keyframe were filled in (ImuSamples.gaps, vigraph/imu_gaps.py) the IMU measured
        nothing, and a smart factor linearised at a prediction a tenth of a radian off is an
        outlier that never comes back: the pose from vision instead - the tracks' landmarks
        triangulated at the current estimate, resected (KeyframeFactors.resection) - and the
        velocity from the positions, when there are enough of them."""
        imu = self.f.imu
        t0, t1 = int(self.t[self.kfs[j - 1]]), int(self.t[f])
        if not imu.gaps or not imu.gap_overlap(t0, t1) or j - 1 < self.first_j:
            return predicted
        try:
            values = self._values()
        except GTSAM_ERRORS:
            return predicted
        ids, z = self.f.observations(f)
        points, pixels = [], []
        for tid, zz in zip(ids.tolist(), z):
            tr = self.tracks.get(tid)
            obs = [o for o in tr.obs if o[0] >= self.first_j] if tr is not None else []
            if len(obs) >= 2:
                p = self.f.triangulate(obs, values)
                if p is not None:
                    points.append(p)
                    pixels.append(zz)
        pose = self.f.resection(predicted.pose(), np.array(points), np.array(pixels))
        if pose is None:
            return predicted
        dt = (t1 - t0) * 1e-9
        v = (pose.translation() - previous.pose().translation()) / dt
        self.record.resections += 1
        return gtsam.NavState(pose, v)

    def _values(self):
        """The solver's current estimate (a Values)."""
        raise NotImplementedError

    def _time_s(self, j: int) -> float:
        """Keyframe j's time [s] from the data's first frame (as summary.json counts)."""
        return float((int(self.t[self.kfs[j]]) - int(self.t[0])) * 1e-9)

    def _restart(self, j: int, f: int, seed: Seed, nav, b, graph, values) -> tuple:
        """After a failed update that no rebuild mended (:meth:`_recover`; ``graph``, ``values``:
        the update's): a new solver that keeps what the old one knew - keyframe j's (and the
        calibration's) joint marginal in everything the old solver held with this update
        (:meth:`_marginal_prior`) as one prior. Only where that marginal cannot be had, or its
        solver fails too, a bare start at j (its prediction with the RESTART_SIGMAS priors, the
        calibration's at its last estimates); and if that fails, keyframe j stays at its
        prediction and the next keyframe starts bare. Never raises; each recovery is recorded
        with what it cost and lost. Returns keyframe j's (nav, b)."""
        started = time.perf_counter()
        calib = self.f.calib
        held = self._marginal_prior(j, graph, values)
        self._keep_past(j, held[3] if held is not None else None)
        lost = f"the tracks' factors open at x{j}"
        for kind in (("marginals", "bare") if held is not None else ("bare",)):
            self.solver = self._new_solver()
            self.first_j = j
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            if kind == "marginals":
                graph.add(held[0])
                values.insert(held[1])
                nav, b = held[2]
            else:
                self.f.priors(graph, j, restart_seed(seed), nav, b)
                values.insert(X(j), nav.pose())
                values.insert(V(j), nav.velocity())
                values.insert(B(j), b)
                if calib is not None:
                    calib.start(graph, values, *self.calib_now)
            if calib is not None:
                self.f.camera(graph, values, j, f, nav, b, *self.calib_now)
            try:
                self._solver_update(graph, values, j)
                nav, b = self._estimate(j)
                if calib is not None:
                    self.calib_now = self._calibration_estimate()
            except GTSAM_ERRORS as e:
                self.record.fail(e)
                continue
            what = (f"restarted from the marginal of x{j} in everything the solver held (what it knew of the past)"
                    if kind == "marginals" else "restarted from the prediction with loose priors (RESTART_SIGMAS): "
                    "no marginal of the past could be had")
            self.record.recovered(self._time_s(j), j, what, time.perf_counter() - started,
                                  lost + ("" if kind == "marginals" else "; everything the solver knew of the past"))
            return nav, b
        self.solver = self._new_solver()
        self.first_j, self._bare = j + 1, True
        self.record.recovered(self._time_s(j), j, "no solver took: the keyframe kept at its IMU prediction, the next "
                              "one started from loose priors", time.perf_counter() - started,
                              lost + "; everything the solver knew of the past")
        return nav, b

    def _marginal_prior(self, j: int, graph, values):
        """(prior, values, (nav, b)): keyframe j's X, V, B (and the calibration's variables) at
        the old solver's linearisation point with their joint marginal covariance in everything
        it held and this update (``graph``, ``values``) - the graph its rebuild was given - in a
        fresh ordering (factors.marginals), the position sigma capped at the gauge cap
        (:func:`anchor_information`); None when that marginal cannot be had."""
        keys = [X(j), V(j), B(j)] + (self.f.calib.keys() if self.f.calib is not None else [])
        try:
            theta = gtsam.Values(self.solver.getLinearizationPoint())
            held, _ = self._held_graph()
            if self._held().size() != self._slots_before + graph.size():  # the update's factors did not go in
                held.push_back(graph)
            if values.size() and not theta.exists(values.keys()[0]):
                theta.insert(values)
            m = marginals(linearize(held, theta), theta)
            J = m.jointMarginalCovariance(keys)
            cov = np.block([[J.at(a, c) for c in keys] for a in keys])
        except GTSAM_ERRORS:
            return None
        if not np.all(np.isfinite(cov)):
            return None
        add = anchor_information(cov[3:6, 3:6], self.f.gauge_cap_m)
        if add is not None:  # (the joint's Schur complement on the position gains exactly this)
            info = np.linalg.inv(cov)
            info[3:6, 3:6] += add
            cov = np.linalg.inv(info)
        at = gtsam.Values()
        for key in keys:
            at.insert(key, theta.atPose3(key) if key in (X(j), E_KEY) else
                      theta.atConstantBias(key) if key == B(j) else theta.atVector(key))
        nav = gtsam.NavState(at.atPose3(X(j)), at.atVector(V(j)))
        return joint_prior(keys, at, cov), at, (nav, at.atConstantBias(B(j))), m

    def _keep_past(self, j: int, m) -> None:
        """Before a restart replaces the solver: the keyframes it still held before j keep their
        smoothed estimates (its estimate, else its linearisation point, not the estimate each had
        when it was the newest) and, with ``m`` (the Marginals of everything it held) and
        covariances asked for, their covariances."""
        try:
            now = self.solver.calculateEstimate()
        except GTSAM_ERRORS:
            now = self.solver.getLinearizationPoint()
        held = [k for k in range(self.first_j, j) if k in self._est and now.exists(X(k)) and now.exists(V(k))]
        for k in held:
            self._est[k] = (gtsam.NavState(now.atPose3(X(k)), now.atVector(V(k))), now.atConstantBias(B(k)))
        todo = [k for k in held if k not in self._covs]
        if m is None or not self.covariances or not todo:
            return
        try:
            for k, Ck in joint_covariances(m, todo).items():
                self._covs[k] = world_covariance(Ck, self._est[k][0].pose().rotation().matrix())
        except GTSAM_ERRORS:
            pass  # those keyframes' rows go without (and say so)

    def _gauge_anchor(self, k: int, now):
        """A graph with, if keyframe k's position sigma exceeds the gauge cap
        (factors.gauge_cap_m), a prior on its position at its estimate (in Values ``now``) that
        brings it down to the cap along those directions (docs/smoother.md "The gauge at the
        horizon"): it keeps the pivots of the newest keyframes inside GTSAM's Cholesky test.
        iSAM2 anchors its horizon's boundary, fixed-lag the oldest keyframe of its window."""
        graph = gtsam.NonlinearFactorGraph()
        try:
            P = self.solver.marginalCovariance(X(k))[3:, 3:]  # body-frame translation: isotropic caps alike
        except GTSAM_ERRORS:  # no marginal to cap: the next step tries again
            return graph
        add = anchor_information(P, self.f.gauge_cap_m)
        if add is None:
            return graph
        info = np.eye(6) * GAUGE_FREE_INFO
        info[3:, 3:] += add
        graph.add(gtsam.PriorFactorPose3(X(k), now.atPose3(X(k)), gtsam.noiseModel.Gaussian.Information(info)))
        self.record.gauge_anchors += 1
        return graph

    def _recover(self, graph, values, j: int, n_before: int) -> bool:
        """After a failed update: the solver rebuilt with everything it held (True), or not
        possible (False: the caller restarts)."""
        return False

    def _covariance(self, covs: dict, k: int, nav) -> None:
        """covs[k] from the solver's marginals; a keyframe they refuse waits for
        :meth:`_retry_covariances`."""
        try:
            covs[k] = keyframe_covariance(self.solver, k, nav)
        except GTSAM_ERRORS:
            self._refused.append((k, nav))

    def _held_graph(self, skip=frozenset(), upto: int | None = None) -> tuple:
        """(graph, moved): the factors the solver holds (in its first ``upto`` slots), but those
        in slots ``skip``, as one graph, and each kept slot's index in it."""
        held = self._held()
        graph, moved = gtsam.NonlinearFactorGraph(), {}
        for i in range(held.size() if upto is None else min(upto, held.size())):
            f = held.at(i)
            if f is not None and i not in skip:
                moved[i] = graph.size()
                graph.push_back(f)
        return graph, moved

    def _held(self):
        """The solver's factor graph (its slots; a removed factor's is empty)."""
        return self.solver.getFactorsUnsafe() if hasattr(self.solver, "getFactorsUnsafe") else self.solver.getFactors()

    def _recover(self, graph, values, j: int, n_before: int) -> bool:
        """A failed update (GTSAM's Cholesky test, docs/smoother.md "Recovering from a failed
        update") rebuilt: a new solver (:meth:`_rebuilt`) given every factor and value the old one
        held, with this update's, in one batch elimination (a fresh ordering, which the test's
        verdict depends on). The tracks' factor slots follow the factors. False if that fails too."""
        theta = gtsam.Values(self.solver.getLinearizationPoint())
        added = self._held().size() == self._slots_before + graph.size()  # added before eliminating
        fresh_graph, moved = self._held_graph(set(self._removed))
        if not added:
            for i in range(graph.size()):
                moved[self._slots_before + i] = fresh_graph.size()
                fresh_graph.push_back(graph.at(i))
        if values.size() and not theta.exists(values.keys()[0]):  # added with the factors, or none
            theta.insert(values)
        try:
            fresh = self._rebuilt(fresh_graph, theta, j)
        except GTSAM_ERRORS:
            return False
        self.solver = fresh
        for k, tr in enumerate(self._new_segments):
            tr.slot = self._slots_before + n_before + k
        self._move_slots(moved)
        return True

    def _segments(self) -> list:
        """Every track segment with a factor in the solver."""
        return [tr for tr in self.tracks.values() if tr.factor is not None and tr.slot >= 0]

    def _move_slots(self, moved: dict) -> None:
        """The segments' factor slots after a rebuild (old slot -> new; -1: gone)."""
        for tr in self._segments():
            tr.slot = moved.get(tr.slot, -1)

    def _retry_covariances(self, covs: dict) -> None:
        """The keyframes whose marginal the solver refused (GTSAM's Cholesky test on the joint of
        a clique and its separator: at the stops of the replayed loop, docs/smoother.md
        "Recovering from a failed update") from the Marginals of the solver's whole linear graph, in a fresh
        ordering (factors.marginals; ``covariances_retried``). If those fail too, or the keyframe
        is no longer in the solver (lost to a restart), it is a ``covariance_failure``."""
        refused, self._refused = self._refused, []
        if not refused:
            return
        try:
            graph, _ = self._held_graph()
            theta = self.solver.getLinearizationPoint()
            m, why = marginals(linearize(graph, theta), theta), ""
        except GTSAM_ERRORS as e:
            m, why = None, _first_line(e)
        for k, nav in refused:  # each on its own: one refused keyframe loses only its own rows
            if m is not None:
                try:
                    covs[k] = keyframe_covariance(m, k, nav)
                    self.record.covariances_retried += 1
                    continue
                except GTSAM_ERRORS as e:
                    why = _first_line(e)
            self.record.covariance_missing(self._time_s(k), k, why)

    def _params(self):
        p = gtsam.ISAM2Params()
        thr = self.cfg.relinearize_threshold
        if self.f.calib is None:
            p.setRelinearizeThreshold(thr)
        else:  # the camera poses and calibration, stiffly tied to the body, relinearised sooner
            m = gtsam.ISAM2ThresholdMap()
            tied = min(thr, RELINEARIZE_THRESHOLD_TIED)
            for ch, n, t in (("x", 6, thr), ("v", 3, thr), ("b", 6, thr), ("l", 3, thr),
                             ("c", 6, tied), ("e", 6, tied), ("d", 1, tied)):
                m.insert((ch, np.full(n, t)))
            p.setRelinearizeThreshold(m)
        p.relinearizeSkip = self.cfg.relinearize_skip
        return p

    # -- the strategy's part -------------------------------------------------------------------
    # the tracks' factors this update replaces (their slots) and adds (their Track, in order):
    # none for a strategy whose factors enter once (fixed-lag)
    _removed: list = []
    _new_segments: list = []

    def _new_solver(self):
        """A new solver (and no tracks in it)."""
        raise NotImplementedError

    def _loop_factors(self, j: int) -> list:
        """The loop factors that enter with keyframe j (none but in iSAM2)."""
        return []

    def _track_factors(self, j: int, ids: np.ndarray, z: np.ndarray) -> list:
        raise NotImplementedError

    def _solver_update(self, graph, values, j: int):
        raise NotImplementedError

    def _update(self, graph, values, j: int, n_before: int) -> None:
        raise NotImplementedError

    def _estimate(self, j: int) -> tuple:
        raise NotImplementedError

    def _calibration_estimate(self) -> tuple:
        """(E, t_d): the solver's estimates of the camera's calibration."""
        raise NotImplementedError

    def _rebuilt(self, graph, theta, j: int):
        """A new solver given ``graph`` at ``theta`` in one batch elimination (:meth:`_recover`)."""
        raise NotImplementedError

    def _after_keyframe(self, j: int, est: dict, covs: dict) -> None:
        pass

    def _finish(self, est: dict, covs: dict) -> None:
        pass


class Isam2Smoother(IncrementalSmoother):
    """iSAM2 over all keyframes, smart factors grown in place (module docstring). With
    ``isam2_horizon_s``, every ISAM2_HORIZON_STEP_S the keyframes older than the horizon are
    marginalised (docs/long_recording.md "iSAM2's horizon"): their estimate and covariance are
    taken then and are final, and the solver's memory and update time stop growing."""

    def _new_solver(self):
        self.tracks: dict[int, Track] = {}
        self._new_segments: list[Track] = []  # the tracks whose new factor this update adds, in order
        self._affected: dict = {}
        self._removed: list[int] = []
        # the tracks' earlier segments (max_factor_keyframes) while the gate at the solution may
        # come (_polish: not after a marginalisation, whose cut ends keeping them)
        self._frozen: list[Track] = []
        self._kept_from = 0  # keyframes before it are marginalised (final in est and covs)
        self._marginalised_at = None  # the time [ns] of the last marginalisation
        return gtsam.ISAM2(self._params())

    def _after_keyframe(self, j, est, covs) -> None:
        h = self.cfg.isam2_horizon_s
        t_now = int(self.t[self.kfs[j]])
        if not h:
            return
        if self._marginalised_at is None:
            self._marginalised_at = t_now
        if t_now - self._marginalised_at < ISAM2_HORIZON_STEP_S * 1e9:
            return
        lo = max(self._kept_from, self.first_j)
        old = [k for k in range(lo, j) if self.t[self.kfs[k]] < t_now - h * 1e9]
        if old:
            self._marginalise(old, est, covs)
        self._marginalised_at = t_now

    def _marginalise(self, old: list, est: dict, covs: dict) -> None:
        """Keyframes ``old`` (the oldest in the solver) out of it: their estimates and covariances
        recorded, then eliminated first (iSAM2's constrained ordering, everything re-eliminated)
        so that they are the Bayes tree's leaves, and marginalised (ISAM2.marginalizeLeaves: a
        linear marginal on what they touched). A track whose factor reaches back among them
        continues in a new factor from its last keyframe, as one past max_factor_keyframes."""
        s = self.solver
        now = s.calculateEstimate()
        for k in old:
            est[k] = (gtsam.NavState(now.atPose3(X(k)), now.atVector(V(k))), now.atConstantBias(B(k)))
            if self.covariances:
                self._covariance(covs, k, est[k][0])
        self._retry_covariances(covs)  # before they leave the solver
        keys = [key for k in old for key in ((X(k), V(k), B(k), C(k)) if self.f.calib is not None else
                                             (X(k), V(k), B(k)))]
        groups, every, leaves = gtsam.KeyGroupMap(), gtsam.KeyList(), gtsam.KeyList()
        for key in keys:
            groups.insert2(key, 0)
            leaves.push_back(key)
        # the others in time order, the calibration last: the newest keyframes at the root, where
        # the next updates touch the tree (one group for all let COLAMD put them anywhere)
        cut = old[-1] + 1
        last_group = 2 + max(est) - cut  # est: every keyframe so far, the newest the last
        # with loop factors a time order fills every separator with the loops that cross it (a
        # loop ties keyframes up to the horizon apart: 3-7 GB at this step on the 3-minute
        # circle): COLAMD orders the window then, but for its newest keyframes, still at the root
        free_below = max(est) - (self.cfg.max_factor_keyframes or LOOP_ROOT_KEYFRAMES) if self.loops else -1
        for key in now.keys():
            j = keyframe_of(key)
            group = 1 if j is not None and j < free_below else (1 + j - cut if j is not None else last_group)
            groups.insert2(key, group)  # (old ones keep 0)
            every.push_back(key)
        up = gtsam.ISAM2UpdateParams()
        up.constrainedKeys = groups
        up.extraReelimKeys = every
        s.update(self._gauge_anchor(cut, now), gtsam.Values(), up)
        s.marginalizeLeaves(leaves)
        for tid in list(self.tracks):
            tr = self.tracks[tid]
            if tr.obs[-1][0] < cut:
                del self.tracks[tid]  # its factor is in the marginal now
            elif tr.obs[0][0] < cut and tr.factor is not None:
                self.tracks[tid] = Track(obs=[tr.obs[-1]])
            elif tr.obs[0][0] < cut:  # no factor yet: none may reach the marginalised
                tr.obs = [o for o in tr.obs if o[0] >= cut]
        self._frozen = []  # no gate at the solution after a marginalisation (_polish)
        self._kept_from = cut

    def _track_factors(self, j, ids, z) -> list:
        cfg = self.cfg
        self._affected, self._new_segments, self._removed = {}, [], []
        for tid, zz in zip(ids.tolist(), z):
            tr = self.tracks.setdefault(tid, Track())
            if cfg.max_factor_keyframes and tr.factor is not None and len(tr.obs) >= cfg.max_factor_keyframes:
                # freeze this segment; the track continues in a new factor from its last keyframe
                if cfg.isam2_final_iterations and not self._kept_from:  # (for the gate at the solution)
                    self._frozen.append(tr)
                tr = self.tracks[tid] = Track(obs=[tr.obs[-1]])
            tr.obs.append((j, zz))
            if tr.factor is not None and len(zz) > 2:  # a rolling shutter's rig: the factor anew
                self._removed.append(tr.slot)
                tr.factor = self.f.smart_factor(tr.obs)
                self._new_segments.append(tr)
            elif tr.factor is not None:
                key = self.f.pose_key(j)
                tr.factor.add(gtsam.Point2(float(zz[0]), float(zz[1])), key)
                self._affected[tr.slot] = {key}
            elif len(tr.obs) >= cfg.min_observations:
                tr.factor = self.f.smart_factor(tr.obs)
                self._new_segments.append(tr)
        return [tr.factor for tr in self._new_segments]

    def _solver_update(self, graph, values, j):
        return self.solver.update(graph, values)

    def _loop_factors(self, j) -> list:
        """BackendInput.loops whose query is keyframe j, each a BetweenFactorPose3 from the
        matched keyframe's pose to j's with T_match_query and its covariance under a Huber loss
        (factors.loop_factor), when the matched keyframe is still in the solver (not lost to a
        restart or the horizon). iSAM2 then relinearises what the loop moves."""
        out = []
        for m, T, cov in self._loops_at.get(j, []):
            if m >= self._kept_from and self.solver.valueExists(X(m)):
                out.append(loop_factor(X(m), X(j), T, cov))
                self.record.loop_factors = (self.record.loop_factors or 0) + 1
        return out

    def _update(self, graph, values, j, n_before) -> None:
        up = gtsam.ISAM2UpdateParams()
        up.newAffectedKeys = self._affected
        if self._removed:
            up.removeFactorIndices = self._removed
        self._slots_before = self.solver.getFactorsUnsafe().size()
        res = self.solver.update(graph, values, up)
        slots = list(res.getNewFactorsIndices())
        for _ in range(self.cfg.isam2_iterations):
            self.solver.update()
        for k, tr in enumerate(self._new_segments):
            tr.slot = slots[n_before + k]

    def _rebuilt(self, graph, theta, j):
        fresh = gtsam.ISAM2(self._params())
        fresh.update(graph, theta)
        return fresh

    def _segments(self) -> list:
        """Every track segment with a factor in the solver (the frozen ones and the current)."""
        return self._frozen + super()._segments()

    def _estimate(self, j):
        s = self.solver
        return (gtsam.NavState(s.calculateEstimatePose3(X(j)), s.calculateEstimateVector(V(j))),
                s.calculateEstimateConstantBias(B(j)))

    def _values(self):
        return self.solver.calculateEstimate()

    def _calibration_estimate(self):
        s, c = self.solver, self.f.calib
        return (s.calculateEstimatePose3(E_KEY) if c.extrinsics is not None else c.T_B_C,
                float(s.calculateEstimateVector(TD_KEY)[0]) if c.time_offset is not None else 0.0)

    def _polish(self) -> None:
        """The final estimate converged, its outliers gated at the solution (docs/smoother.md
        "iSAM2's final estimate"). iSAM2 relinearises a variable only once its step exceeds
        ``relinearize_threshold``, so the graph is left linearised where the estimate was up to
        that far away: Gauss-Newton steps with everything relinearised (:meth:`_converge`).
        Then a segment whose triangulation there has an error beyond the inlier bound
        (factors.inlier_bound_px) leaves the graph, and the steps are repeated. Not after a
        marginalisation: the marginal's linearisation is fixed, and relinearising its neighbours
        against it moved them away from it."""
        if not self.cfg.isam2_final_iterations or self._kept_from:
            return
        graph, moved = self._held_graph()
        start = graph.error(self.solver.calculateEstimate())
        err, _ = self._converge(graph, moved, start)
        values = self.solver.calculateEstimate()
        out = [tr for tr in self._segments()
               if tr.factor.point(values).valid() and not self.f.smart_factor(tr.obs, gated=True).point(values).valid()]
        if out:
            graph, moved = self._held_graph({tr.slot for tr in out})
            gated, kept = self._converge(graph, moved, np.inf)  # (another graph: its first step kept)
            if kept:
                err = gated
                self.record.gated_at_solution = len(out)
                for tr in out:
                    tr.factor = self.f.smart_factor(tr.obs, gated=True)  # (its status: rejected)
        self.record.final_error = [start, err]

    def _converge(self, graph, moved: dict, err: float) -> tuple[float, bool]:
        """Up to ``isam2_final_iterations`` Gauss-Newton steps on ``graph`` (the held factors,
        ``moved``: their slots in it; ``err`` its error now, inf when it is not the solver's
        graph), each a new ISAM2 given it at the last estimate (one batch elimination,
        everything relinearised), while the error falls by more than ISAM2_FINAL_TOL relative;
        a step that raises it is dropped (a gate switching a track can). (The error at the end,
        whether a step was kept.)"""
        kept = False
        for _ in range(self.cfg.isam2_final_iterations):
            fresh = gtsam.ISAM2(self._params())
            try:
                fresh.update(graph, self.solver.calculateEstimate())
            except GTSAM_ERRORS:
                break
            new = graph.error(fresh.calculateEstimate())
            if not new < err:
                break
            self.solver, fell, err = fresh, (err - new) / err, new
            if not kept:
                self._move_slots(moved)  # (the next steps' solvers have the same slots)
                kept = True
            self.record.final_iterations += 1
            if fell < ISAM2_FINAL_TOL:
                break
        return err, kept

    def _finish(self, est, covs) -> None:
        self._polish()
        final = self.solver.calculateEstimate()
        for j in list(est):
            if final.exists(X(j)):
                est[j] = (gtsam.NavState(final.atPose3(X(j)), final.atVector(V(j))),
                          final.atConstantBias(B(j)))
        # each track (its last segment) as its smart factor sees it at the solution: a valid
        # triangulation is used, a degenerate, far or outlier one contributes nothing
        self.track_status = {tid: "used" if tr.factor.point(final).valid() else "rejected"
                             for tid, tr in self.tracks.items() if tr.factor is not None and final.exists(X(tr.obs[-1][0]))}
        if self.f.calib is not None:
            self.record.calibration = self.f.calib.summary(final, self.solver if self.covariances else None)
        if self.covariances:
            for j in est:
                if j not in covs:  # (those marginalised have theirs)
                    self._covariance(covs, j, est[j][0])
            self._retry_covariances(covs)


class FixedLagSmoother(IncrementalSmoother):
    """IncrementalFixedLagSmoother over the last ``lag_s`` seconds; complete tracks enter once
    (module docstring); a keyframe's estimate is the latest one while it is in the window, its
    covariance taken just before it leaves."""

    def _new_solver(self):
        self.tracks: dict[int, Track] = {}
        self.current = getattr(self, "current", None)
        self._anchored_at = None  # the time [ns] of the last gauge check
        params = self._params()
        # its factors are marginalised at their linearisation point: relinearised at every
        # update, not iSAM2's every relinearize_skip (config.SmootherConfig)
        params.relinearizeSkip = self.cfg.fixed_lag_relinearize_skip
        return gtsam.IncrementalFixedLagSmoother(self.cfg.lag_s, params)

    def _stamps(self, keys, j: int) -> dict:
        """The smoother's timestamps [s] of ``keys`` (each its keyframe's time) at keyframe j; the
        calibration stays in the window: stamped now, always."""
        now = self.t[self.kfs[j]] * 1e-9
        out = {}
        for key in keys:
            k = keyframe_of(key)
            out[key] = now if k is None else self.t[self.kfs[k]] * 1e-9
        if self.f.calib is not None:
            out.update({k: now for k in self.f.calib.keys()})
        return out

    def _track_factors(self, j, ids, z) -> list:
        """A track's factor enters the graph ONCE, complete - when the track ends, reaches
        ``max_factor_keyframes``, or its first keyframe is about to leave the window - so the
        smoother marginalises it properly and no factor ever needs removing."""
        cfg = self.cfg
        t_now = self.t[self.kfs[j]]
        horizon = t_now - (self._lag(j) - 2 * cfg.keyframe_interval_s) * 1e9
        seen = set(ids.tolist())
        out = []
        for tid, zz in zip(ids.tolist(), z):
            self.tracks.setdefault(tid, Track()).obs.append((j, zz))
        for tid in list(self.tracks):
            tr = self.tracks[tid]
            tr.obs = [(k, p) for k, p in tr.obs if k >= self.first_j]
            ended = tid not in seen
            full = cfg.max_factor_keyframes and len(tr.obs) >= cfg.max_factor_keyframes
            leaving = bool(tr.obs) and self.t[self.kfs[tr.obs[0][0]]] <= horizon
            if ended or full or leaving:
                if len(tr.obs) >= cfg.min_observations:
                    out.append(self.f.smart_factor(tr.obs))
                if ended:
                    del self.tracks[tid]
                else:  # continues in a new factor from its last keyframe
                    tr.obs = tr.obs[-1:]
        return out

    def _lag(self, j: int) -> float:
        """The window [s] at keyframe j: ``lag_s``, held open across stretches of filled-in IMU
        readings (ImuSamples.gaps) that end within it - longer by their length - so that vision
        across a gap is smoothed with the measured IMU on either side of it (a 2 s gap in a 3 s
        window left 1 s of measured readings: fixed-lag's ATE 0.165 m against 0.0117 m clean; a
        window held open: 0.0061 m; docs/faults.md)."""
        now = int(self.t[self.kfs[j]])
        lag = self.cfg.lag_s
        for g in self.f.imu.gaps:
            if g.t0_ns < now and g.t1_ns > now - (self.cfg.lag_s + g.length_s) * 1e9:
                lag += g.length_s
        return lag

    def _solver_update(self, graph, values, j):
        lag = self._lag(j)
        if lag != self.solver.smootherLag():
            self.solver.setSmootherLag(lag)
        self.solver.update(graph, values, self._stamps(values.keys(), j), [])
        self.current = self.solver.calculateEstimate()

    def _update(self, graph, values, j, n_before) -> None:
        self._slots_before = self.solver.getFactors().size()
        self._solver_update(graph, values, j)
        for _ in range(self.cfg.isam2_iterations):
            self.solver.update()
        if self.cfg.isam2_iterations:
            self.current = self.solver.calculateEstimate()

    def _rebuilt(self, graph, theta, j):
        fresh = gtsam.IncrementalFixedLagSmoother(self._lag(j), self.solver.params())
        fresh.update(graph, theta, self._stamps(theta.keys(), j), [])
        self.current = fresh.calculateEstimate()
        return fresh

    def _estimate(self, j):
        c = self.current
        return gtsam.NavState(c.atPose3(X(j)), c.atVector(V(j))), c.atConstantBias(B(j))

    def _values(self):
        return self.current

    def _calibration_estimate(self):
        v, c = self.current, self.f.calib
        return (v.atPose3(E_KEY) if c.extrinsics is not None else c.T_B_C,
                float(v.atVector(TD_KEY)[0]) if c.time_offset is not None else 0.0)

    def _after_keyframe(self, j, est, covs) -> None:
        # fixed-lag smoothing: a keyframe's estimate keeps improving while it is in the window;
        # keep the latest, and its covariance just before it leaves
        cfg, c = self.cfg, self.current
        self._check_gauge(j)
        lag = self._lag(j)
        leaving = self.t[self.kfs[j]] - (lag - 1.5 * cfg.keyframe_interval_s) * 1e9
        lo = j - 2 * int(lag / max(cfg.keyframe_interval_s, 1e-3)) - 5
        for k in range(max(self.first_j, lo), j):
            if k in est and c is not None and c.exists(X(k)):
                est[k] = (gtsam.NavState(c.atPose3(X(k)), c.atVector(V(k))), c.atConstantBias(B(k)))
                if self.covariances and k not in covs and self.t[self.kfs[k]] <= leaving:
                    self._covariance(covs, k, est[k][0])
        self._retry_covariances(covs)

    def _check_gauge(self, j: int) -> None:
        """Every ISAM2_HORIZON_STEP_S, the gauge anchor (:meth:`_gauge_anchor`) on the oldest
        keyframe of the window that stays for the next update (its marginal carries the
        window's absolute information from then on)."""
        t_now = int(self.t[self.kfs[j]])
        if self._anchored_at is None:
            self._anchored_at = t_now
        if t_now - self._anchored_at < FIXED_LAG_GAUGE_STEP_S * 1e9 or self.current is None:
            return
        self._anchored_at = t_now
        keep = t_now - (self._lag(j) - 2 * self.cfg.keyframe_interval_s) * 1e9
        k = next((k for k in range(self.first_j, j) if self.t[self.kfs[k]] >= keep and self.current.exists(X(k))), None)
        if k is None:
            return
        graph = self._gauge_anchor(k, self.current)
        if graph.size():
            try:
                self.solver.update(graph, gtsam.Values(), {}, [])
                self.current = self.solver.calculateEstimate()
            except RuntimeError as e:  # counted; the next keyframe's update restarts if it must
                self.record.fail(e)

    def _finish(self, est, covs) -> None:
        if self.covariances:  # the keyframes still in the window at the end
            for k in est:
                if k not in covs:
                    self._covariance(covs, k, est[k][0])
            self._retry_covariances(covs)
        if self.f.calib is not None and self.current is not None:
            self.record.calibration = self.f.calib.summary(self.current, self.solver if self.covariances else None)


class BatchSmoother:
    """Levenberg-Marquardt over all keyframes from the sequence start, warm-started from an
    incremental run (``batch_warm_start``: fixed-lag or iSAM2, without covariances) from the
    seed's frame; the keyframes before it are integrated backwards from the seed's keyframe."""

    def __init__(self, factors: KeyframeFactors, cfg: SmootherConfig, seed_at=None, start=None):
        self.f = factors
        self.cfg = cfg
        self.seed_at = seed_at  # BackendInput.seed_at: the parallel warm start's chunk seeds
        self.start = start  # BackendInput.start: an estimate in place of the warm start
        self.warm_chunks = 1
        self.calib_now = None
        self.record = _Record(bias_walks_raised=factors.bias_walks_raised)
        self.each = lambda x: x
        self.segment_stats = {"batch_segments": 1, "batch_workers": 1}

    def run(self, seed: Seed, first: int, last: int, each=lambda x: x, observe=None) -> SmootherResult:
        """The batch solution from the first frame the IMU covers to ``last`` (the seed at frame
        ``first``) on the keyframes of ``batch_keyframe`` (every frame by default); the warm
        start's iSAM2 runs on the incremental smoothers' keyframes (and tells ``observe``)."""
        tracks = self.f.tracks
        self.each = each  # the segmented solve's passes too
        cfg_b = replace(self.cfg, keyframe=self.cfg.batch_keyframe)
        kfs = select_keyframes(tracks, first, last, cfg_b)
        covered = int(np.searchsorted(tracks.frame_t_ns, self.f.imu.t_ns[0]))  # the IMU's first frame
        if first > covered:
            before = select_keyframes(tracks, covered, first, cfg_b)
            kfs = np.concatenate([before[:-1], kfs])
        j0 = int(np.searchsorted(kfs, first))
        started = time.perf_counter()
        warm_kfs = select_keyframes(tracks, first, last, self.cfg)
        if self.start is not None:
            warm = self._from_start(warm_kfs)
        else:
            warm = self._warm_start(seed, warm_kfs, self._split(kfs), each, observe)
        incremental_s = time.perf_counter() - started
        t = time.perf_counter()
        est, covs, before_err, after_err, iters = self.solve(seed, kfs, j0, warm)
        stats = self.record.stats(len(kfs), incremental_s=incremental_s, batch_s=time.perf_counter() - t,
                                  batch_error_before=before_err, batch_error_after=after_err, batch_iterations=iters,
                                  batch_warm_chunks=self.warm_chunks, **self.segment_stats)
        return SmootherResult(kfs, est, covs, stats)

    def _split(self, keyframes: np.ndarray) -> int:
        """The workers of a split solve of ``keyframes`` (1: solved as one graph, or one worker)."""
        length = self._segment_length(keyframes)
        if len(segment_bounds(len(keyframes), length)) <= 2 or self.cfg.batch_dask:
            return 1
        return max(1, self.cfg.batch_workers or os.cpu_count() or 1)

    def _segment_length(self, keyframes: np.ndarray) -> int:
        """batch_segment_s in keyframes (0: not split)."""
        if self.cfg.batch_segment_s <= 0:
            return 0
        return int(round(self.cfg.batch_segment_s / max(_frame_interval_s(self.f.tracks.frame_t_ns, keyframes), 1e-9)))

    def _warm_start(self, seed: Seed, keyframes: np.ndarray, workers: int, each, observe) -> dict:
        """The incremental run's estimates by frame: one run from the seed, or, for a split solve
        on several workers, chunks from their own closed-form seeds run at once and joined
        (warm_start.py; serial when a chunk finds no seed or too little to align on, when the
        calibration is estimated, or without ``seed_at``)."""
        strategy = FixedLagSmoother if self.cfg.batch_warm_start == "fixed-lag" else Isam2Smoother
        t_ns = self.f.tracks.frame_t_ns
        chunks = warm_start.chunk_count(t_ns, keyframes, workers)
        plan = self._chunk_seeds(keyframes, chunks) if chunks > 1 and self.f.calib is None else None
        if plan is None:
            self.warm_chunks = 1
            run = strategy(self.f, self.cfg, covariances=False, record=self.record)
            run.observe = observe
            warm, _ = run.smooth(seed, keyframes, each)
            self.calib_now = run.calib_now
            # returned without the warm start's solver (iSAM2's Bayes tree: 2.2 GB after 5
            # minutes): freed before the solve, not held beside the bundle adjustment's
            return {int(keyframes[j]): x for j, x in warm.items()}
        from threadpoolctl import threadpool_limits
        from ...process_pool import WorkerPool, blas_share
        ends = [b for _, _, b in plan[1:]] + [None]
        # this process runs chunk 0 beside the workers: the cores' BLAS threads shared by all
        with threadpool_limits(blas_share(len(plan)), user_api="blas"), \
                WorkerPool(len(plan) - 1, sharing=len(plan)) as pool:
            futs = [pool.submit(warm_start.run_chunk, strategy, self.f.between(start, end or int(keyframes[-1])),
                                self.cfg, s, warm_start.chunk_keyframes(keyframes, start, end))
                    for (start, s, _), end in zip(plan[1:], ends[1:])]
            run = strategy(self.f, self.cfg, covariances=False, record=self.record)
            run.observe = observe
            first = warm_start.chunk_keyframes(keyframes, int(keyframes[0]), ends[0])
            est, _ = run.smooth(seed, first, each)
            del run
            joined = {int(first[j]): warm_start.to_arrays(*x) for j, x in est.items()}
            for (start, _, boundary), fut in zip(plan[1:], futs):
                part, counters = fut.result()
                self._add(counters)
                joined = warm_start.join(joined, part, boundary, t_ns)
        self.calib_now, self.warm_chunks = None, len(plan)
        return {f: warm_start.from_arrays(*x) for f, x in joined.items()}

    def _from_start(self, keyframes: np.ndarray) -> dict:
        """The warm start's estimates by frame taken from BackendInput.start (its rows at
        ``keyframes``' times; a keyframe it lacks is predicted from the one before, as in
        :meth:`solve`). The calibration starts from its prior value."""
        traj, t_ns = self.start, self.f.tracks.frame_t_ns
        rows = np.searchsorted(traj.t_ns, t_ns[keyframes])
        out = {}
        for f, r in zip(keyframes.tolist(), rows.tolist()):
            if r < len(traj.t_ns) and traj.t_ns[r] == t_ns[f]:
                nav = gtsam.NavState(pose(traj.R_W_B[r], traj.p_W[r]), traj.v_W[r])
                out[int(f)] = (nav, gtsam.imuBias.ConstantBias(traj.b_a[r], traj.b_g[r]))
        return out

    def _chunk_seeds(self, keyframes: np.ndarray, chunks: int) -> list | None:
        """[(start frame, seed, boundary)] of each chunk (the first: the run's seed at its first
        keyframe, boundary None), or None when a chunk finds no closed-form seed in its overlap
        early enough to align on."""
        if self.seed_at is None:
            return None
        t_ns = self.f.tracks.frame_t_ns
        plan = [(int(keyframes[0]), None, None)]
        for b in warm_start.boundaries(keyframes, chunks):
            found = self.seed_at(warm_start.overlap_start(t_ns, b), b)
            if found is None or not warm_start.alignable(keyframes, found[0], b, t_ns):
                return None
            plan.append((found[0], found[1], b))
        return plan

    def _add(self, counters: dict) -> None:
        """A worker chunk's counters added to the run's."""
        r = self.record
        r.failures += counters["failures"]
        r.restarts += counters["restarts"]
        r.rebuilds += counters["rebuilds"]
        r.zupts += counters["zupts"]
        r.gauge_anchors += counters["gauge_anchors"]
        r.messages.extend(counters["messages"][:max(0, MAX_MESSAGES - len(r.messages))])
        r.update_ms.extend(counters["update_ms"])

    def solve(self, seed: Seed, keyframes: np.ndarray, j0: int, warm: dict):
        """LM over all keyframes; ``j0`` is the index of the seed's keyframe, ``warm`` the
        incremental estimates by frame (from the seed's on; a keyframe between them starts at
        the IMU's prediction from the one before). Returns (states, covariances, graph error
        before, after, Levenberg-Marquardt iterations)."""
        t = self.f.tracks.frame_t_ns
        n = len(keyframes)
        self._kfs = keyframes
        init, last = {}, None
        for j in range(j0, n):
            f = int(keyframes[j])
            if f in warm:
                last = f
                init[j] = warm[f]
            elif last is not None:  # no incremental estimate: predicted from the last one
                nav0, b0 = warm[last]
                init[j] = (self.f.stream.preintegrate(int(t[last]), int(t[f]), b0).predict(nav0, b0), b0)
        # keyframes before the initialisation window: integrate backwards from j0
        for j in range(j0 - 1, -1, -1):
            nav1, b1 = init[j + 1]
            pim = self.f.stream.preintegrate(int(t[keyframes[j]]), int(t[keyframes[j + 1]]), b1)
            init[j] = (_backward(nav1, pim, np.asarray(self.f.params.n_gravity)), b1)
        calib = self.f.calib
        E0, td0 = (getattr(self, "calib_now", None) or (calib.T_B_C, 0.0)) if calib is not None else (None, 0.0)
        problem = BatchProblem(self.f, seed, keyframes, j0, init, E0, td0,
                               segment_bounds(n, self._segment_length(keyframes)))
        self.record.vision_factors = problem.vision_factors["solve"]  # the batch's, not the warm start's
        values, problem.start = problem.start, None
        if problem.segments == 1:
            return self._monolithic(problem, values, n)
        return self._segmented(problem, values, n)

    def _time_s(self, j: int) -> float:
        """Keyframe j's time [s] from the data's first frame."""
        t = self.f.tracks.frame_t_ns
        return float((int(t[self._kfs[j]]) - int(t[0])) * 1e-9)

    def _monolithic(self, problem: BatchProblem, values, n: int):
        """GTSAM's Levenberg-Marquardt and marginals on the whole graph."""
        graph = problem.graph(0)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.cfg.batch_max_iterations)
        if self.start is not None:
            # the loop-closed solve (BackendInput.start): merged landmarks tie the visits, and
            # nested dissection orders such a graph with less fill than COLAMD (60 s of the
            # rendered circle: 23 s against 46 s, the same solution; on 3 minutes COLAMD was
            # still at it after 8.7 min and 10.5 GB where METIS took 5 min, 3.6 GB)
            params.setOrderingType("METIS")
        iters = 0
        try:
            lm = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
            result = lm.optimize()
            iters = int(lm.iterations())
            del lm
        except RuntimeError as e:
            self.record.fail(e)
            result = values
        errors = graph.error(values), graph.error(result)
        del graph  # the bundle adjustment's factors are not needed for the covariances
        est = _states(result, n)
        marg = None
        if self.cfg.covariances:
            try:
                # with explicit landmarks, GTSAM's marginals of the whole bundle adjustment cost
                # 0.17 s per keyframe on a 30 s replay (104 of 110 s: long tracks make the cliques
                # large) and on the peer set found the system indeterminate. The covariances come
                # from the smart-factor graph of the same measurements at the solution instead:
                # tracks split into segments of batch_max_factor_keyframes, so they are larger
                # than the bundle adjustment's (docs/smoother.md "Batch"). Its Bayes tree was
                # 5.3 GB after 5 minutes: long runs take them by segments (_segmented)
                m = marginals(linearize(problem.graph(0, "covariance"), result), result)
                missing = {}
                marg = (joint_covariances(m, range(n), missing), m)
                for j, why in missing.items():
                    self.record.covariance_missing(self._time_s(j), j, why)
            except RuntimeError as e:
                self.record.fail(e)
                for j in range(n):
                    self.record.covariance_missing(self._time_s(j), j, _first_line(e))
        return self._outputs(result, est, marg, errors, iters)

    def _segmented(self, problem: BatchProblem, values, n: int):
        """Levenberg-Marquardt and marginals by segments (segments.py) on the workers of
        ``batch_workers`` / ``batch_dask``."""
        workers = min(self.cfg.batch_workers or os.cpu_count() or 1, problem.segments)
        ex = executor(problem, workers, self.cfg.batch_dask, self.each)
        try:
            try:
                res = SegmentedSolver(problem, ex).optimize(values, self.cfg.batch_max_iterations)
                result, errors, iters = res.values, (res.error_before, res.error_after), res.iterations
            except RuntimeError as e:
                self.record.fail(e)
                result, errors, iters = values, (float("nan"), float("nan")), 0
            est = _states(result, n)
            marg = None
            if self.cfg.covariances:
                try:
                    solver = SegmentedSolver(problem, ex, "covariance")
                    covs, other, missing, anchored = solver.marginals(result, self.f.calib.keys() if self.f.calib
                                                                      is not None else [])
                    marg = (covs, Covariances(other))
                    for j, why in sorted(missing.items()):
                        self.record.covariance_missing(self._time_s(j), j, why)
                    self.record.gauge_anchors += len(anchored)
                    self.covariances_anchored_at_s = [round(self._time_s(problem.bounds[k]), 3) for k in anchored]
                except RuntimeError as e:
                    self.record.fail(e)
        except BaseException as e:
            ex.close(e)
            raise
        ex.close()
        self.segment_stats = {"batch_segments": problem.segments, "batch_workers": ex.workers,
                              "batch_worker_peak_rss_mb": ex.worker_peak_rss_mb,
                              "batch_covariances_anchored_at_s": tuple(getattr(self, "covariances_anchored_at_s", ()))}
        return self._outputs(result, est, marg, errors, iters)

    def _outputs(self, result, est: dict, marg, errors: tuple, iters: int):
        covs = {}
        calib = self.f.calib
        if marg is not None:  # (keyframe -> 9x9 GTSAM-tangent covariance, what has the calibration's)
            for j, C in marg[0].items():
                covs[j] = world_covariance(C, est[j][0].pose().rotation().matrix())
            if calib is not None:
                self.record.calibration = calib.summary(result, marg[1])
        if calib is not None and not self.record.calibration.get("extrinsics", {}).get("sigma_rot_deg"):
            self.record.calibration = calib.summary(result)
        return est, covs, errors[0], errors[1], iters


def _states(result, n: int) -> dict:
    return {j: (gtsam.NavState(result.atPose3(X(j)), result.atVector(V(j))), result.atConstantBias(B(j)))
            for j in range(n)}


def _frame_interval_s(t_ns: np.ndarray, keyframes: np.ndarray) -> float:
    """The median interval [s] between the batch's keyframes."""
    return float(np.median(np.diff(t_ns[keyframes]))) * 1e-9 if len(keyframes) > 1 else 1.0


# iSAM2's relinearisation threshold for the variables tied to the body by calibration.py's
# stiff tie (camera poses C, extrinsics E, offset d). At the solver's 0.01 they moved that far
# on a stale linearisation of a constraint with a 1e-4 sigma: estimating an exact calibration
# cost iSAM2 1.26x its ATE on a V2_02 replay (0.0084 -> 0.0106 m); at 0.003 it is 0.0071 m,
# for 1.7x the update time (docs/camera_model.md).
RELINEARIZE_THRESHOLD_TIED = 0.003
# iSAM2's final Gauss-Newton steps stop when the graph's error falls by less than this
# (relative), as Levenberg-Marquardt's relative error tolerance in the batch.
ISAM2_FINAL_TOL = 1e-3

# iSAM2 with a horizon marginalises the keyframes older than it this often [s] of data. Each
# time the whole tree is re-eliminated once, about a batch solve of the horizon: 1.6-2.6 s on
# the circle, so every 10 s it was a fifth of the run; every 30 s, 2.8-3.1 s.
ISAM2_HORIZON_STEP_S = 30.0
# fixed-lag checks its oldest kept keyframe's position sigma against the gauge cap this often [s]
# of data: its window's information is small and a stretch of weak IMU factors (a bridged gap:
# vision alone for 2 s) took the sigma past the cap within a few seconds (docs/faults.md); one
# marginal of one key in a 3 s window costs ~1 ms.
FIXED_LAG_GAUGE_STEP_S = 1.0

STRATEGIES = {"isam2": Isam2Smoother, "fixed-lag": FixedLagSmoother, "batch": BatchSmoother}


def run_smoother(inp: BackendInput) -> BackendOutput:
    """The ``smoother`` back-end: the strategy of ``inp.config.mode`` from ``inp.first_frame``
    (batch: from frame 0) to ``inp.last_frame``; one state per camera frame. With
    ``use_init_priors: false`` the closed-form seed is replaced by :func:`naive_seed`."""
    cfg: SmootherConfig = inp.config
    seed = inp.seed if cfg.use_init_priors else naive_seed(inp.seed.state.t_ns)
    calib = calibration_of(inp)
    factors = KeyframeFactors(inp.imu, inp.noise, inp.camera, inp.tracks, inp.gravity, cfg, calib)
    for name, (stated, used) in factors.bias_walks_raised.items():
        warnings.warn(f"{name} {stated:.2g} raised to {used:.2g} in the smoother: below it GTSAM's Cholesky "
                      "can take a bias as undetermined, and the updates fail (factors.bias_walk_floor)",
                      VigraphWarning, stacklevel=2)
    seed_at = (lambda a, b: inp.seed_at(inp.tracks, inp.camera, a, b)) if inp.seed_at and cfg.use_init_priors else None
    extra = {"seed_at": seed_at, "start": inp.start} if cfg.mode == "batch" else {}
    if cfg.mode == "isam2" and inp.loops:
        extra = {"loops": inp.loops}
    result = STRATEGIES[cfg.mode](factors, cfg, **extra).run(seed, inp.first_frame, inp.last_frame, inp.each,
                                                             inp.observe)
    traj = factors.trajectory(result.keyframes, result.states, result.covariances)
    return BackendOutput(traj, result.keyframes, result.stats, track_status=result.track_status)


def calibration_of(inp: BackendInput) -> CameraCalibration | None:
    """The camera calibration the smoother estimates in its graph (calibration.py), as the run's
    ``camera`` section asks: the extrinsics (``estimate_extrinsics``) and the time offset
    (``estimate_time_offset``, prior msckf.time_offset_sigma); None when neither."""
    camera = inp.sections.get("camera")
    ext = td = None
    if camera is not None and camera.estimate_extrinsics:
        ext = camera.extrinsics_sigmas
    if camera is not None and camera.estimate_time_offset:
        msckf = inp.sections.get("msckf")
        td = msckf.time_offset_sigma if msckf is not None else 0.005
    if ext is None and td is None:
        return None
    return CameraCalibration(inp.camera.T_B_C, ext, td)


def _backward(nav1, pim, g_W):
    """The state at the start of a preintegration interval from the state at its end."""
    dt = pim.deltaTij()
    R1 = nav1.pose().rotation().matrix()
    dR = pim.deltaRij().matrix()
    R0 = R1 @ dR.T
    v0 = nav1.velocity() - np.asarray(g_W) * dt - R0 @ pim.deltaVij()
    p0 = nav1.pose().translation() - v0 * dt - 0.5 * np.asarray(g_W) * dt * dt - R0 @ pim.deltaPij()
    return gtsam.NavState(pose(R0, p0), v0)
