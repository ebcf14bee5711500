"""iSAM2 over keyframes (docs/smoother.md): every track seen at keyframe j either grows its smart
factor IN PLACE (iSAM2 is told through ISAM2UpdateParams.newAffectedKeys, keeping a track-id ->
factor-slot map) or, once seen in ``min_observations`` keyframes, enters the graph. With a
rolling shutter a factor's rig (one camera per observation) is fixed when it is made: a grown
track's factor is made anew and replaces the old one (ISAM2UpdateParams.removeFactorIndices)."""

from __future__ import annotations

import numpy as np

import gtsam
from gtsam.symbol_shorthand import B, V, X

from .calibration import TD_KEY, E_KEY, C
from .factors import keyframe_of, loop_factor
from .incremental import GTSAM_ERRORS, IncrementalSmoother
from .results import Track


# With loop factors, the newest keyframes the horizon's marginalisation keeps at the root in
# time order when max_factor_keyframes is 0 (the reach of the tracks' factors otherwise).
LOOP_ROOT_KEYFRAMES = 15


# iSAM2's final Gauss-Newton steps stop when the graph's error falls by less than this
# (relative), as Levenberg-Marquardt's relative error tolerance in the batch.
ISAM2_FINAL_TOL = 1e-3


# iSAM2 with a horizon marginalises the keyframes older than it this often [s] of data. Each
# time the whole tree is re-eliminated once, about a batch solve of the horizon: 1.6-2.6 s on
# the circle, so every 10 s it was a fifth of the run; every 30 s, 2.8-3.1 s.
ISAM2_HORIZON_STEP_S = 30.0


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
                self.tracks[tid] = Track(obs=tr.last_keyframe())
            elif tr.obs[0][0] < cut:  # no factor yet: none may reach the marginalised
                tr.obs = [o for o in tr.obs if o[0] >= cut]
        self._frozen = []  # no gate at the solution after a marginalisation (_polish)
        self._kept_from = cut

    def _track_factors(self, j, ids, z) -> list:
        cfg = self.cfg
        self._affected, self._new_segments, self._removed = {}, [], []
        for tid, zs in _by_track(ids, z):
            tr = self.tracks.setdefault(tid, Track())
            if cfg.max_factor_keyframes and tr.factor is not None and len(tr.obs) >= cfg.max_factor_keyframes:
                # freeze this segment; the track continues in a new factor from its last keyframe
                if cfg.isam2_final_iterations and not self._kept_from:  # (for the gate at the solution)
                    self._frozen.append(tr)
                tr = self.tracks[tid] = Track(obs=tr.last_keyframe())
            tr.obs.extend((j, zz) for zz in zs)
            zz = zs[-1]
            if tr.factor is not None and len(zz) > 3:  # a rolling shutter's rig: the factor anew
                self._removed.append(tr.slot)
                tr.factor = self.f.smart_factor(tr.obs)
                self._new_segments.append(tr)
            elif tr.factor is not None:
                key = self.f.pose_key(j)
                for z1 in zs:  # (a rig's: the camera's index third)
                    if len(z1) == 3:
                        tr.factor.add(np.array([z1[0], z1[1]], float), key, int(z1[2]))
                    else:
                        tr.factor.add(gtsam.Point2(float(z1[0]), float(z1[1])), key)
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


def _by_track(ids, z):
    """The keyframe's measurements grouped by track id, in the order the ids first appear: one
    each from one camera, one per camera that sees it from a rig (vigraph/rig.py)."""
    groups: dict = {}
    for tid, zz in zip(ids.tolist(), z):
        groups.setdefault(tid, []).append(zz)
    return groups.items()
