"""The batch's graph, built segment by segment from the data (segments.py; docs/smoother.md
"Batch", docs/long_recording.md "Split batch").

A factor belongs to the segment of its latest frame: the IMU factor j-1 -> j, keyframe j's camera
tie and zero-velocity factor, an observation at frame j (a projection factor on its landmark),
a smart factor at its last keyframe; the seed's priors to the segment of the seed's keyframe, the
calibration's priors to the first. A problem holds no GTSAM object (the factors are made where
they are used: in a worker, one segment at a time), so a 30-minute graph never sits in one
process's memory.
"""

from __future__ import annotations

import numpy as np

import gtsam

from gtsam.symbol_shorthand import B, L, V, X

from ..seed import Seed
from .factors import KeyframeFactors, bias, pose

# A feature seen only from keyframes closer together than this [m] (at rest) gets no factor in
# the batch solve: its triangulation is degenerate at the start and flips to a garbage point
# under any step, and Levenberg-Marquardt then finds no step that lowers the error.
BATCH_MIN_BASELINE_M = 0.01


class BatchProblem:
    """The batch's factors on keyframes 0..n-1 (``keyframes``: their frames) in segments
    ``bounds`` (keyframe indices, [0, ..., n]); ``init`` keyframe -> (NavState, ConstantBias),
    the start, which also fixes what the factors are linearised with beyond the states (the
    preintegration's bias, a rolling-shutter row's motion, a camera tie's twist)."""

    def __init__(self, factors: KeyframeFactors, seed: Seed, keyframes: np.ndarray, j0: int, init: dict,
                 E0, td0: float, bounds: list[int]):
        cfg = factors.cfg
        self.factors, self.cfg, self.seed, self.j0 = factors, cfg, seed, j0
        self.keyframes = np.asarray(keyframes)
        self.bounds = list(bounds)
        n = len(keyframes)
        self._R = np.array([init[j][0].pose().rotation().matrix() for j in range(n)])
        self._p = np.array([init[j][0].pose().translation() for j in range(n)])
        self._v = np.array([init[j][0].velocity() for j in range(n)])
        self._b = np.array([init[j][1].vector() for j in range(n)])
        self._E0 = None if E0 is None else E0.matrix()
        self.td0 = td0
        self._cache = {}
        segment = np.searchsorted(self.bounds, np.arange(n), side="right") - 1
        # every track's observations in one flat array, a track's contiguous (by keyframe; the
        # tracks in the order they appear): the factors below are ranges of it, so a worker gets
        # a few arrays, not millions of objects (and the main process never holds them either)
        J, T, Z, prev, zupt = [], [], [], {}, []
        for j, f in enumerate(self.keyframes):
            ids, z = factors.observations(int(f))
            # every camera's of a rig (factors.rig_observations; the first camera's alone without one)
            state = self.state(j)
            ids_all, z_all = factors.rig_observations(int(f), ids, factors.with_rows(int(f), z, *state), *state) \
                if len(ids) else (ids, z)
            J.append(np.full(len(ids_all), j, np.int32))
            T.append(np.asarray(ids_all, np.int64))
            Z.append(np.asarray(z_all, float).reshape(len(ids_all), -1)
                     if len(ids_all) else np.zeros((0, 2)))  # (a frame without features: a blackout)
            if cfg.zupt and j > 0 and factors.at_rest(int(self.keyframes[j - 1]), int(f), self.state(j - 1)[1],
                                                      prev, ids, z):
                zupt.append(j)
            prev = dict(zip(ids.tolist(), z))
        self.zupt = [[j for j in zupt if segment[j] == s] for s in range(self.segments)]
        values = self.initial_values()
        tid, jj = np.concatenate(T), np.concatenate(J)
        width = max((z.shape[1] for z in Z if len(z)), default=2)
        Zc = np.concatenate([z for z in Z if len(z)]) if len(tid) else np.zeros((0, width))
        del T, J, Z
        _, first, inverse = np.unique(tid, return_index=True, return_inverse=True)
        rank = np.argsort(np.argsort(first))[inverse]  # a track's place by its first observation
        order = np.lexsort((jj, rank))
        self.obs_j, self.obs_z, rank = jj[order], Zc[order], rank[order]
        starts = np.r_[np.flatnonzero(np.r_[True, rank[1:] != rank[:-1]]), len(rank)] if len(rank) else np.zeros(1, int)
        del tid, jj, Zc, order, rank
        self.landmarks = [[] for _ in range(self.segments)]  # (key, lo, hi) of flat ranges
        self.smart = [[] for _ in range(self.segments)]  # (lo, hi) per smart factor
        self.landmark_values = {}  # landmark key -> its start (Point3)
        n_max = cfg.batch_max_factor_keyframes
        for i in range(len(starts) - 1):
            lo, hi = int(starts[i]), int(starts[i + 1])
            pieces = [(lo, hi)] if not n_max or hi - lo <= n_max else \
                [(a, min(a + n_max, hi)) for a in range(lo, hi - 1, n_max - 1)]
            for a, b in pieces:
                if self.usable(a, b, hi - lo):
                    self.smart[segment[self.obs_j[b - 1]]].append((a, b))
            if cfg.batch_landmarks == "explicit" and self.usable(lo, hi, hi - lo):
                p = factors.triangulate(self.observations(lo, hi), values)
                if p is not None:
                    self.landmark_values[L(i)] = p
                    seg = segment[self.obs_j[lo:hi]]
                    for s in np.unique(seg):
                        idx = np.flatnonzero(seg == s)
                        self.landmarks[s].append((L(i), lo + int(idx[0]), lo + int(idx[-1]) + 1))
        # each segment's smart factors by their first keyframe: neighbours share keyframes, and
        # factors.linearize sums runs of them into one Hessian each
        self.smart = [sorted(x, key=lambda ab: int(self.obs_j[ab[0]])) for x in self.smart]
        for k, p in self.landmark_values.items():
            values.insert(k, p)
        self.start = values  # the Values to start from (not sent to a worker)
        self.vision_factors = {"covariance": sum(len(x) for x in self.smart)}
        self.vision_factors["solve"] = (sum(b - a for x in self.landmarks for _, a, b in x)
                                        if cfg.batch_landmarks == "explicit" else self.vision_factors["covariance"])

    @property
    def segments(self) -> int:
        """How many segments."""
        return len(self.bounds) - 1

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_cache"], d["start"] = {}, None
        d["factors"] = self.factors.frames_only()  # the observations travel as obs_j, obs_z
        return d

    def has_smart(self, kind: str) -> bool:
        """Whether :meth:`graph` of ``kind`` holds smart factors."""
        return kind == "covariance" or self.cfg.batch_landmarks != "explicit"

    def state(self, j: int) -> tuple:
        """Keyframe j's start (NavState, ConstantBias)."""
        return gtsam.NavState(pose(self._R[j], self._p[j]), self._v[j]), \
            gtsam.imuBias.ConstantBias(self._b[j, :3], self._b[j, 3:])

    def usable(self, lo: int, hi: int, n_track: int) -> bool:
        """A track (its observations lo:hi of the flat arrays) gets factors: enough observations
        and a baseline."""
        if hi - lo < min(self.cfg.min_observations, n_track) or hi - lo < 2:
            return False
        P = self._p[self.obs_j[lo:hi]]
        return float(np.linalg.norm(P.max(0) - P.min(0))) >= BATCH_MIN_BASELINE_M

    def observations(self, lo: int, hi: int) -> list:
        """[(keyframe, measurement)] of the flat range lo:hi."""
        return list(zip(self.obs_j[lo:hi].tolist(), self.obs_z[lo:hi]))

    def initial_values(self):
        """The states' start (and the camera poses', the calibration's) as Values, without the
        landmarks (:attr:`landmark_values`)."""
        values = gtsam.Values()
        for j in range(len(self.keyframes)):
            nav, b = self.state(j)
            values.insert(X(j), nav.pose())
            values.insert(V(j), nav.velocity())
            values.insert(B(j), b)
        if self.factors.calib is not None:
            scratch = gtsam.NonlinearFactorGraph()
            E0 = self.E0
            self.factors.calib.start(scratch, values, E0, self.td0, e_prior=False)
            for j in range(len(self.keyframes)):
                self.factors.camera(scratch, values, j, int(self.keyframes[j]), *self.state(j), E0, self.td0)
        return values

    @property
    def E0(self):
        """The extrinsics' start (Pose3), or None when they are not estimated."""
        return None if self._E0 is None else gtsam.Pose3(self._E0)

    def _imu(self, j: int):
        f = self._cache.get(j)
        if f is None:
            f = self._cache[j] = self.factors.imu_factor(j, int(self.keyframes[j - 1]), int(self.keyframes[j]),
                                                         self.state(j - 1)[1])[0]
        return f

    def graph(self, s: int, kind: str = "solve"):
        """Segment s's factors (module docstring); ``kind`` 'solve' has the vision of
        ``batch_landmarks``, 'covariance' smart factors (docs/smoother.md "Batch")."""
        f, cfg, seed = self.factors, self.cfg, self.seed
        a, b = self.bounds[s], self.bounds[s + 1]
        g = gtsam.NonlinearFactorGraph()
        for j in range(max(a, 1), b):
            g.add(self._imu(j))
        if a <= self.j0 < b:
            nav = gtsam.NavState(pose(seed.state.R_W_B, seed.state.p_W), seed.state.v_W)
            f.priors(g, self.j0, seed, nav, bias(seed.state.b_a, seed.state.b_g), with_extrinsics=True)
        if f.calib is not None:
            scratch = gtsam.Values()
            E0 = self.E0
            if s == 0:
                f.calib.start(g, scratch, E0, self.td0, e_prior=False)
            for j in range(a, b):
                f.camera(g, scratch, j, int(self.keyframes[j]), *self.state(j), E0, self.td0)
        for j in self.zupt[s]:
            g.add(f.zero_velocity(j, cfg.zupt_sigma))
        if kind == "solve" and cfg.batch_landmarks == "explicit":
            for key, lo, hi in self.landmarks[s]:
                for factor in f.proj.landmark_factors([(f.pose_key(j), z) for j, z in self.observations(lo, hi)], key):
                    g.add(factor)
        else:
            for lo, hi in self.smart[s]:
                g.add(f.smart_factor(self.observations(lo, hi)))
        return g


# Fewer segments than this: one graph. Built again at every iteration, in Python, a segment's
# graph costs more than GTSAM's own Levenberg-Marquardt on the whole: the 60 s peer set took
# 51 s in 2 segments against 16-33 s as one graph (docs/long_recording.md).
MIN_SEGMENTS = 4


def segment_bounds(n: int, length: int) -> list[int]:
    """[0, length, 2 length, ..., n] (the last segment takes a remainder shorter than half), or
    [0, n] below MIN_SEGMENTS segments."""
    if length <= 0 or n < MIN_SEGMENTS * length:
        return [0, n]
    b = list(range(0, n, length))
    if n - b[-1] < length // 2:
        b.pop()
    return b + [n]
