"""The shared loop of the incremental smoothers (docs/smoother.md). Per keyframe j (state X(j)
pose, V(j) velocity, B(j) bias), :class:`IncrementalSmoother` adds CombinedImuFactor(X(j-1),
V(j-1), X(j), V(j), B(j-1), B(j)) with the preintegrated readings, the new state predicted from
the last estimate, and the smart factors the strategy says are due; then the strategy
(isam2.py, fixed_lag.py) updates its solver and reads the estimate. A failure
(IndeterminantLinearSystemException and other GTSAM errors) restarts the solver from the last
good state with priors, and is counted."""

from __future__ import annotations

import time

import numpy as np

import gtsam
from gtsam.symbol_shorthand import B, V, X

from ...config import SmootherConfig
from ...memory import rss_mb
from ...rig import StillSeen, rig_only_frames
from ...types import FeatureTracks
from ..seed import Seed
from .calibration import E_KEY
from .factors import (GAUGE_FREE_INFO, RESTART_SIGMAS, KeyframeFactors, bias, joint_covariances, joint_prior,
                      keyframe_covariance, linearize, marginals, pose, world_covariance)
from .results import Record, SmootherResult, first_line


# What gtsam raises for an under-constrained system or a key it no longer holds
# (pybind11's translations of the C++ exceptions).
GTSAM_ERRORS = (RuntimeError, IndexError, ValueError)


# iSAM2's relinearisation threshold for the variables tied to the body by calibration.py's
# stiff tie (camera poses C, extrinsics E, offset d). At the solver's 0.01 they moved that far
# on a stale linearisation of a constraint with a 1e-4 sigma: estimating an exact calibration
# cost iSAM2 1.26x its ATE on a V2_02 replay (0.0084 -> 0.0106 m); at 0.003 it is 0.0071 m,
# for 1.7x the update time (docs/camera_model.md).
RELINEARIZE_THRESHOLD_TIED = 0.003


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


def select_keyframes(tracks: FeatureTracks, first: int, last: int, cfg: SmootherConfig, rig: tuple = ()
                     ) -> np.ndarray:
    """Frame indices of the keyframes in [first, last] by the configured policy (the last
    frame is always one). ``rig``: the rig's other cameras, (CameraModel, FeatureTracks on these
    frames) each. A frame seen by them and not by the first camera (an unsynchronised rig's
    frame of its own: rig.with_unpaired) takes no part in the policy, whose parallax is the
    first camera's; it is a keyframe when the frame before it is one (a keyframe's partner: the
    rig's other view of that instant), and with ``every``."""
    t = tracks.frame_t_ns
    alone = rig_only_frames(tracks, rig)
    if cfg.keyframe == "every":
        return np.arange(first, last + 1)
    out = [first]
    anchor = first  # the policy's last keyframe (a partner does not move it)
    last_uv = dict(zip(*tracks.at_frame(first)))
    for f in range(first + 1, last + 1):
        if alone is not None and alone[f]:
            if out[-1] == f - 1 and not alone[f - 1]:
                out.append(f)
            continue
        dt = (t[f] - t[anchor]) * 1e-9
        if cfg.keyframe == "time":
            if dt >= cfg.keyframe_interval_s - 1e-6:
                out.append(f)
                anchor = f
            continue
        ids, uv = tracks.at_frame(f)
        common = [np.linalg.norm(u - last_uv[i]) for i, u in zip(ids.tolist(), uv) if i in last_uv]
        moved = np.median(common) if common else np.inf
        if moved >= cfg.keyframe_parallax_px or dt >= cfg.keyframe_interval_s:
            out.append(f)
            anchor = f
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
                 record: Record | None = None, loops: tuple = ()):
        self.f = factors
        self.loops = loops  # BackendInput.loops (iSAM2 adds them: _loop_factors)
        self.cfg = cfg
        self.covariances = cfg.covariances if covariances is None else covariances
        self.record = record or Record(bias_walks_raised=factors.bias_walks_raised)
        self.t = factors.tracks.frame_t_ns
        self.observe = None  # told each keyframe's estimate (run's observe)
        self._refused = []  # (keyframe, nav) whose marginal the solver refused (_retry_covariances)

    def keyframes(self, first: int, last: int) -> np.ndarray:
        """The keyframes (frame indices) of the frame range."""
        return select_keyframes(self.f.tracks, first, last, self.cfg, self.f.rig)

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
        prev_f = None  # its frame (a rig's frame of its own, which the first camera did not take, is none)
        alone = self.alone = rig_only_frames(self.f.tracks, self.f.rig)
        self.still_seen = StillSeen()  # which tracks ended (_track_factors; a rig's frames of their own)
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
            taken = alone is None or not alone[f]  # by the first camera (not a rig's frame of its own)
            if taken and self.cfg.zupt and j > self.first_j and prev_f is not None and \
                    self.f.at_rest(prev_f, f, b, prev, ids, z):
                graph.add(self.f.zero_velocity(j, self.cfg.zupt_sigma))
                self.record.zupts += 1
            if taken:
                prev, prev_f = dict(zip(ids.tolist(), z)), f
            n_before = graph.size()
            measured = self.f.rig_observations(f, ids, self.f.with_rows(f, z, nav, b), nav, b)
            for factor in self._track_factors(j, *measured):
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
            m, why = None, first_line(e)
        for k, nav in refused:  # each on its own: one refused keyframe loses only its own rows
            if m is not None:
                try:
                    covs[k] = keyframe_covariance(m, k, nav)
                    self.record.covariances_retried += 1
                    continue
                except GTSAM_ERRORS as e:
                    why = first_line(e)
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
        # a rolling shutter's grown tracks are new factors at every keyframe: relinearised sooner
        # (config.SmootherConfig rolling_shutter_relinearize_skip)
        rolling = self.f.proj.cam.readout_s > 0
        p.relinearizeSkip = self.cfg.rolling_shutter_relinearize_skip if rolling else self.cfg.relinearize_skip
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
