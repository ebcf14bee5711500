"""The batch smoother (docs/smoother.md): Levenberg-Marquardt over all keyframes (including
those before the initialisation window, seeded by integrating the IMU backwards), warm-started
from a fixed-lag (or, ``batch_warm_start``, an iSAM2) run without covariances; for a split solve
on several workers, in chunks at once (warm_start.py, segments.py)."""

from __future__ import annotations

import os
import time
from dataclasses import replace

import numpy as np

import gtsam
from gtsam.symbol_shorthand import B, V, X

from ...config import SmootherConfig
from ..seed import Seed
from . import warm_start
from .batch_problem import BatchProblem, segment_bounds
from .factors import KeyframeFactors, joint_covariances, linearize, marginals, pose, world_covariance
from .fixed_lag import FixedLagSmoother
from .incremental import select_keyframes
from .isam2 import Isam2Smoother
from .results import MAX_MESSAGES, Record, SmootherResult, first_line
from .segments import Covariances, SegmentedSolver, chunk_workers, dask_worker_count, executor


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
        self.record = Record(bias_walks_raised=factors.bias_walks_raised)
        self.each = lambda x: x
        self.segment_stats = {"batch_segments": 1, "batch_workers": 1}

    def run(self, seed: Seed, first: int, last: int, each=lambda x: x, observe=None) -> SmootherResult:
        """The batch solution from the first frame the IMU covers to ``last`` (the seed at frame
        ``first``) on the keyframes of ``batch_keyframe`` (every frame by default); the warm
        start's iSAM2 runs on the incremental smoothers' keyframes (and tells ``observe``)."""
        tracks = self.f.tracks
        self.each = each  # the segmented solve's passes too
        cfg_b = replace(self.cfg, keyframe=self.cfg.batch_keyframe)
        kfs = select_keyframes(tracks, first, last, cfg_b, self.f.rig)
        covered = int(np.searchsorted(tracks.frame_t_ns, self.f.imu.t_ns[0]))  # the IMU's first frame
        if first > covered:
            before = select_keyframes(tracks, covered, first, cfg_b, self.f.rig)
            kfs = np.concatenate([before[:-1], kfs])
        j0 = int(np.searchsorted(kfs, first))
        started = time.perf_counter()
        warm_kfs = select_keyframes(tracks, first, last, self.cfg, self.f.rig)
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
        if len(segment_bounds(len(keyframes), length)) <= 2:
            return 1
        if self.cfg.batch_dask:  # the warm start's chunks on the scheduler's workers too
            return dask_worker_count(self.cfg.batch_dask)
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
        from ...process_pool import blas_share
        ends = [b for _, _, b in plan[1:]] + [None]
        # this process runs chunk 0 beside the workers: the cores' BLAS threads shared by all
        with threadpool_limits(blas_share(len(plan)), user_api="blas"), \
                chunk_workers(len(plan) - 1, self.cfg.batch_dask, len(plan)) as pool:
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
                    self.record.covariance_missing(self._time_s(j), j, first_line(e))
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


def _backward(nav1, pim, g_W):
    """The state at the start of a preintegration interval from the state at its end."""
    dt = pim.deltaTij()
    R1 = nav1.pose().rotation().matrix()
    dR = pim.deltaRij().matrix()
    R0 = R1 @ dR.T
    v0 = nav1.velocity() - np.asarray(g_W) * dt - R0 @ pim.deltaVij()
    p0 = nav1.pose().translation() - v0 * dt - 0.5 * np.asarray(g_W) * dt * dt - R0 @ pim.deltaPij()
    return gtsam.NavState(pose(R0, p0), v0)
