"""The fixed-lag smoother (docs/smoother.md): IncrementalFixedLagSmoother with the keyframe
times; a track's smart factor enters once, complete (when the track ends, is full, or its first
keyframe is about to leave the window), so the smoother marginalises it with the poses and no
factor is ever removed."""

from __future__ import annotations

import gtsam
from gtsam.symbol_shorthand import B, V, X

from .calibration import TD_KEY, E_KEY
from .factors import keyframe_of
from .incremental import IncrementalSmoother
from .results import Track


# fixed-lag checks its oldest kept keyframe's position sigma against the gauge cap this often [s]
# of data: its window's information is small and a stretch of weak IMU factors (a bridged gap:
# vision alone for 2 s) took the sigma past the cap within a few seconds (docs/faults.md); one
# marginal of one key in a 3 s window costs ~1 ms.
FIXED_LAG_GAUGE_STEP_S = 1.0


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
        seen = self.still_seen(set(ids.tolist()), self.alone is not None and bool(self.alone[self.kfs[j]]))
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
                    tr.obs = tr.last_keyframe()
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
