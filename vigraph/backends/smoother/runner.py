"""The smoother's loop: keyframes, IMU factors, smart factors, iSAM2 / fixed-lag / batch.

Per keyframe j (state X(j) pose, V(j) velocity, B(j) bias):
  CombinedImuFactor(X(j-1), V(j-1), X(j), V(j), B(j-1), B(j)) with the preintegrated readings,
  the new state predicted from the last estimate; every track seen at j either grows its smart
  factor IN PLACE (iSAM2 is told through ISAM2UpdateParams.newAffectedKeys, keeping a
  track-id -> factor-slot map) or, once seen in ``min_observations`` keyframes, enters the graph.
Fixed-lag: IncrementalFixedLagSmoother with the keyframe times; a track's smart factor enters
  once, complete (when the track ends, is full, or its first keyframe is about to leave the
  window), so the smoother marginalises it with the poses and no factor is ever removed.
Batch: Levenberg-Marquardt over all keyframes (including those before the initialisation
  window, seeded by integrating the IMU backwards), warm-started from the iSAM2 solution.
Failures (IndeterminantLinearSystemException and other GTSAM errors) restart iSAM2 from the last
  good state with priors, and are counted.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field

import numpy as np

import gtsam
from gtsam.symbol_shorthand import B, V, X

from ...config import SmootherConfig
from ...errors import VigraphError
from ...types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from ..seed import Seed
from .factors import ImuStream, Projection, bias, gaussian, imu_params, pose

# Priors of a restart after a failure (relative to the last good state).
RESTART_SIGMAS = dict(rot=0.01, pos=0.05, vel=0.1, ba=0.05, bg=0.005)


@dataclass
class Track:
    obs: list = field(default_factory=list)     # [(keyframe index, pixel)]
    factor: object = None
    slot: int = -1


@dataclass
class SmootherOutput:
    trajectory: Trajectory            # one row per camera frame from the first keyframe
    keyframe_frames: np.ndarray       # frame index of every keyframe
    stats: dict


def select_keyframes(tracks: FeatureTracks, first: int, last: int, cfg: SmootherConfig) -> np.ndarray:
    """Frame indices of the keyframes in [first, last] by the configured policy."""
    t = tracks.frame_t_ns
    if cfg.keyframe == "every":
        return np.arange(first, last + 1)
    if cfg.keyframe not in ("time", "parallax"):
        raise VigraphError(f"smoother.keyframe {cfg.keyframe!r} is not one of every, time, parallax")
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


class Smoother:
    def __init__(self, imu: ImuSamples, noise: ImuNoise, camera: CameraModel, tracks: FeatureTracks,
                 gravity: float, cfg: SmootherConfig):
        self.cfg = cfg
        self.tracks = tracks
        self.params = imu_params(noise, gravity, cfg.integration_sigma)
        self.stream = ImuStream(imu, self.params, cfg.imu_substeps)
        self.proj = Projection(camera, cfg)
        self.stats = {"failures_recovered": 0, "failure_messages": [], "update_ms": []}

    # -- helpers ---------------------------------------------------------------------------
    def _new_solver(self):
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        p.relinearizeSkip = self.cfg.relinearize_skip
        if self.cfg.mode == "fixed-lag":
            return gtsam.IncrementalFixedLagSmoother(self.cfg.lag_s, p)
        return gtsam.ISAM2(p)

    def _priors(self, graph, j, seed: Seed, state, b):
        cov = np.zeros((6, 6))
        cov[:3, :3] = seed.cov_rot
        R = state.pose().rotation().matrix()
        cov[3:, 3:] = R.T @ seed.cov_pos @ R  # GTSAM's translation perturbation is body-frame
        graph.add(gtsam.PriorFactorPose3(X(j), state.pose(), gaussian(cov)))
        graph.add(gtsam.PriorFactorVector(V(j), state.velocity(), gaussian(seed.cov_vel)))
        bc = np.zeros((6, 6))
        bc[:3, :3] = seed.cov_ba
        bc[3:, 3:] = seed.cov_bg
        graph.add(gtsam.PriorFactorConstantBias(B(j), b, gaussian(bc)))

    # -- the incremental run --------------------------------------------------------------
    def run(self, seed: Seed, keyframes: np.ndarray, progress=None) -> dict:
        """iSAM2 or fixed-lag over the keyframes; returns the estimates per keyframe."""
        cfg = self.cfg
        t = self.tracks.frame_t_ns
        solver = self._new_solver()
        fixed_lag = cfg.mode == "fixed-lag"
        tracks: dict[int, Track] = {}
        nav = gtsam.NavState(pose(seed.state.R_W_B, seed.state.p_W), seed.state.v_W)
        b = bias(seed.state.b_a, seed.state.b_g)
        est = {}  # keyframe index -> (NavState, bias)
        covs = {}
        first_j = 0
        peak_rss = []
        it = range(len(keyframes)) if progress is None else progress(range(len(keyframes)))
        for j in it:
            started = time.perf_counter()
            f = int(keyframes[j])
            graph = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            if j == first_j:
                self._priors(graph, j, seed, nav, b)
            else:
                pim = self.stream.preintegrate(int(t[keyframes[j - 1]]), int(t[f]), b)
                graph.add(gtsam.CombinedImuFactor(X(j - 1), V(j - 1), X(j), V(j), B(j - 1), B(j), pim))
                nav = pim.predict(nav, b)
            values.insert(X(j), nav.pose())
            values.insert(V(j), nav.velocity())
            values.insert(B(j), b)
            affected = {}
            remove = []
            new_tracks = []
            ids, uv = self.tracks.at_frame(f)
            z = self.proj.pixels(uv) if len(uv) else uv
            if fixed_lag:
                committed = self._fixed_lag_tracks(tracks, ids, z, j, keyframes, first_j)
            for tid, zz in zip(ids.tolist(), z) if not fixed_lag else ():
                tr = tracks.setdefault(tid, Track())
                if cfg.max_factor_keyframes and tr.factor is not None and len(tr.obs) >= cfg.max_factor_keyframes:
                    # freeze this segment; the track continues in a new factor from its last keyframe
                    tr = tracks[tid] = Track(obs=[tr.obs[-1]])
                tr.obs.append((j, zz))
                if tr.factor is not None:
                    tr.factor.add(gtsam.Point2(float(zz[0]), float(zz[1])), X(j))
                    affected[tr.slot] = {X(j)}
                elif len(tr.obs) >= cfg.min_observations:
                    tr.factor = self.proj.factor([(X(k), p) for k, p in tr.obs])
                    new_tracks.append(tid)
            n_before = graph.size()
            for tid in new_tracks:
                graph.add(tracks[tid].factor)
            if fixed_lag:
                for fac in committed:
                    graph.add(fac)
            try:
                if fixed_lag:
                    stamps = {X(j): t[f] * 1e-9, V(j): t[f] * 1e-9, B(j): t[f] * 1e-9}
                    solver.update(graph, values, stamps, remove)
                    slots = list(solver.getISAM2Result().getNewFactorsIndices())
                    for _ in range(cfg.isam2_iterations):
                        solver.update()
                    current = solver.calculateEstimate()
                else:
                    up = gtsam.ISAM2UpdateParams()
                    up.newAffectedKeys = affected
                    up.removeFactorIndices = remove
                    res = solver.update(graph, values, up)
                    slots = list(res.getNewFactorsIndices())
                    for _ in range(cfg.isam2_iterations):
                        solver.update()
                    current = None
                for k, tid in enumerate(new_tracks):
                    tracks[tid].slot = slots[n_before + k]
                nav, b = self._read(solver, current, j)
            except RuntimeError as e:  # IndeterminantLinearSystemException and friends
                self._fail(e)
                solver = self._new_solver()
                tracks = {}
                first_j = j
                restart = Seed(seed.state, np.eye(3) * RESTART_SIGMAS["rot"] ** 2,
                               np.eye(3) * RESTART_SIGMAS["pos"] ** 2, np.eye(3) * RESTART_SIGMAS["vel"] ** 2,
                               np.eye(3) * RESTART_SIGMAS["ba"] ** 2, np.eye(3) * RESTART_SIGMAS["bg"] ** 2)
                g2 = gtsam.NonlinearFactorGraph()
                v2 = gtsam.Values()
                self._priors(g2, j, restart, nav, b)
                v2.insert(X(j), nav.pose())
                v2.insert(V(j), nav.velocity())
                v2.insert(B(j), b)
                if fixed_lag:
                    solver.update(g2, v2, {X(j): t[f] * 1e-9, V(j): t[f] * 1e-9, B(j): t[f] * 1e-9}, [])
                else:
                    solver.update(g2, v2)
            est[j] = (nav, b)
            if fixed_lag:
                # fixed-lag smoothing: a keyframe's estimate keeps improving while it is in the
                # window; keep the latest, and its covariance just before it leaves
                leaving = t[f] - (cfg.lag_s - 1.5 * cfg.keyframe_interval_s) * 1e9
                lo = j - 2 * int(cfg.lag_s / max(cfg.keyframe_interval_s, 1e-3)) - 5
                for k in range(max(first_j, lo), j):
                    if k in est and current is not None and current.exists(X(k)):
                        est[k] = (gtsam.NavState(current.atPose3(X(k)), current.atVector(V(k))),
                                  current.atConstantBias(B(k)))
                        if cfg.covariances and k not in covs and t[keyframes[k]] <= leaving:
                            try:
                                covs[k] = self._cov(solver, k, est[k][0])
                            except Exception:
                                pass
            self.stats["update_ms"].append((time.perf_counter() - started) * 1e3)
            peak_rss.append(_rss_kb())
        if fixed_lag and cfg.covariances:  # the keyframes still in the window at the end
            for k in est:
                if k not in covs:
                    try:
                        covs[k] = self._cov(solver, k, est[k][0])
                    except Exception:
                        pass
        self.stats["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        self.stats["rss_mb_by_keyframe"] = [r / 1024 for r in peak_rss[:: max(1, len(peak_rss) // 50)]]
        if not fixed_lag:
            final = solver.calculateEstimate()
            for j in list(est):
                if final.exists(X(j)):
                    est[j] = (gtsam.NavState(final.atPose3(X(j)), final.atVector(V(j))),
                              final.atConstantBias(B(j)))
            if cfg.covariances:
                for j in est:
                    try:
                        covs[j] = self._cov(solver, j, est[j][0])
                    except Exception:  # a keyframe of a solver lost to a failure restart
                        pass
        return {"est": est, "covs": covs, "solver": solver}

    def _fixed_lag_tracks(self, tracks, ids, z, j, keyframes, first_j) -> list:
        """Fixed-lag: a track's factor enters the graph ONCE, complete - when the track ends,
        reaches ``max_factor_keyframes``, or its first keyframe is about to leave the window -
        so the smoother marginalises it properly and no factor ever needs removing."""
        cfg = self.cfg
        t = self.tracks.frame_t_ns
        t_now = t[keyframes[j]]
        horizon = t_now - (cfg.lag_s - 2 * cfg.keyframe_interval_s) * 1e9
        seen = set(ids.tolist())
        out = []
        for tid, zz in zip(ids.tolist(), z):
            tracks.setdefault(tid, Track()).obs.append((j, zz))
        for tid in list(tracks):
            tr = tracks[tid]
            tr.obs = [(k, p) for k, p in tr.obs if k >= first_j]
            ended = tid not in seen
            full = cfg.max_factor_keyframes and len(tr.obs) >= cfg.max_factor_keyframes
            leaving = bool(tr.obs) and t[keyframes[tr.obs[0][0]]] <= horizon
            if ended or full or leaving:
                if len(tr.obs) >= cfg.min_observations:
                    out.append(self.proj.factor([(X(k), p) for k, p in tr.obs]))
                if ended:
                    del tracks[tid]
                else:  # continues in a new factor from its last keyframe
                    tr.obs = tr.obs[-1:]
        return out

    def _read(self, solver, current, j):
        if current is not None:
            return (gtsam.NavState(current.atPose3(X(j)), current.atVector(V(j))),
                    current.atConstantBias(B(j)))
        return (gtsam.NavState(solver.calculateEstimatePose3(X(j)), solver.calculateEstimateVector(V(j))),
                solver.calculateEstimateConstantBias(B(j)))

    def _cov(self, solver, j, nav) -> np.ndarray:
        """9x9 [rotation (body), position (world), velocity (world)] marginal covariance."""
        C = np.zeros((9, 9))
        C[:6, :6] = solver.marginalCovariance(X(j))
        C[6:, 6:] = solver.marginalCovariance(V(j))
        return world_covariance(C, nav.pose().rotation().matrix())

    def _fail(self, e):
        self.stats["failures_recovered"] += 1
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if len(self.stats["failure_messages"]) < 10:
            self.stats["failure_messages"].append(msg[:200])

    # -- batch --------------------------------------------------------------------------
    def batch(self, seed: Seed, keyframes: np.ndarray, j0: int, warm: dict) -> dict:
        """LM over all keyframes; ``j0`` is the index of the seed's keyframe, ``warm`` the
        incremental estimates for keyframes j0.. (keyframes before j0 are integrated back)."""
        t = self.tracks.frame_t_ns
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        n = len(keyframes)
        init = {j: warm[j - j0] for j in range(j0, n) if (j - j0) in warm}
        # keyframes before the initialisation window: integrate backwards from j0
        nav0, b0 = init[j0]
        for j in range(j0 - 1, -1, -1):
            nav1, b1 = init[j + 1]
            pim = self.stream.preintegrate(int(t[keyframes[j]]), int(t[keyframes[j + 1]]), b1)
            init[j] = (_backward(nav1, pim, np.asarray(self.params.n_gravity)), b1)
        for j in range(n):
            values.insert(X(j), init[j][0].pose())
            values.insert(V(j), init[j][0].velocity())
            values.insert(B(j), init[j][1])
            if j > 0:
                pim = self.stream.preintegrate(int(t[keyframes[j - 1]]), int(t[keyframes[j]]), init[j - 1][1])
                graph.add(gtsam.CombinedImuFactor(X(j - 1), V(j - 1), X(j), V(j), B(j - 1), B(j), pim))
        nav_seed = gtsam.NavState(pose(seed.state.R_W_B, seed.state.p_W), seed.state.v_W)
        self._priors(graph, j0, seed, nav_seed, bias(seed.state.b_a, seed.state.b_g))
        kf_of = {int(f): j for j, f in enumerate(keyframes)}
        obs = {}
        for f, j in kf_of.items():
            ids, uv = self.tracks.at_frame(f)
            z = self.proj.pixels(uv) if len(uv) else uv
            for tid, zz in zip(ids.tolist(), z):
                obs.setdefault(tid, []).append((X(j), zz))
        L = self.cfg.batch_max_factor_keyframes
        for tid, o in obs.items():
            # the same segmentation as the incremental run: segments of L keyframes, overlapping by one
            segments = [o] if not L or len(o) <= L else [o[i:i + L] for i in range(0, len(o) - 1, L - 1)]
            for seg in segments:
                if len(seg) >= min(self.cfg.min_observations, len(o)) and len(seg) >= 2:
                    graph.add(self.proj.factor(seg))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.cfg.batch_max_iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        except RuntimeError as e:
            self._fail(e)
            result = values
        est = {j: (gtsam.NavState(result.atPose3(X(j)), result.atVector(V(j))), result.atConstantBias(B(j)))
               for j in range(n)}
        covs = {}
        if self.cfg.covariances:
            try:
                marg = gtsam.Marginals(graph, result)
                for j in range(n):
                    covs[j] = self._cov(marg, j, est[j][0])
            except RuntimeError as e:
                self._fail(e)
        return {"est": est, "covs": covs, "error_before": graph.error(values),
                "error_after": graph.error(result)}


def world_covariance(C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A 9x9 covariance in GTSAM's tangents [rotation (body), translation (body), velocity] ->
    the outputs' [rotation (body), position (world), velocity (world)]: p = t + R dt."""
    T = np.eye(9)
    T[3:6, 3:6] = R
    return T @ C @ T.T


def _rss_kb() -> float:
    """Current resident set size [kB] (Linux /proc; the peak where unavailable)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * (resource.getpagesize() / 1024)
    except OSError:
        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _backward(nav1, pim, g_W):
    """The state at the start of a preintegration interval from the state at its end."""
    dt = pim.deltaTij()
    R1 = nav1.pose().rotation().matrix()
    dR = pim.deltaRij().matrix()
    R0 = R1 @ dR.T
    v0 = nav1.velocity() - np.asarray(g_W) * dt - R0 @ pim.deltaVij()
    p0 = nav1.pose().translation() - v0 * dt - 0.5 * np.asarray(g_W) * dt * dt - R0 @ pim.deltaPij()
    return gtsam.NavState(pose(R0, p0), v0)
