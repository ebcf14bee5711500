"""The smoother's factors linearised once, for a filter (graph-msckf with
``factors: smoother``): each factor becomes whitened Jacobian rows (keys, A, b) at the current
estimate, to be added to a square-root information window that never relinearises
(vigraph.backends.graph_msckf.info_window). The window and its loop know no gtsam: keys are
opaque here, and everything gtsam stays in this package.
"""

from __future__ import annotations

import numpy as np

import gtsam
from gtsam.symbol_shorthand import B, V, X

from ...config import SmootherConfig
from ...types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from ..graph_msckf.info_window import information_sqrt
from ..seed import JOINT_BA, JOINT_BG, JOINT_POS, JOINT_TH, JOINT_VEL, Seed
from .factors import KeyframeFactors, bias, pose, world_covariance
from .incremental import select_keyframes


def joint_prior(seed: Seed, keys) -> tuple:
    """The seed's JOINT covariance (the closed form's correlations of velocity, tilt and
    biases, as the MSCKF starts from) as a linear prior (keys, A, b) on (pose, velocity, bias)
    in GTSAM's tangent spaces: Pose3 [body rotation, body translation], world velocity, bias
    [b_a, b_g]. Separate priors (the smoother's) drop the correlations and made the
    once-linearised filter overconfident (V2_01's replay: 0.7% of the distance, NEES 333)."""
    R = seed.state.R_W_B
    T = np.zeros((15, 15))            # EKF error [th_W, b_g, v, b_a, p_W] -> GTSAM tangent
    T[0:3, JOINT_TH] = R.T
    T[3:6, JOINT_POS] = R.T
    T[6:9, JOINT_VEL] = np.eye(3)
    T[9:12, JOINT_BA] = np.eye(3)
    T[12:15, JOINT_BG] = np.eye(3)
    C = T @ seed.cov_joint @ T.T
    L = np.linalg.cholesky(0.5 * (C + C.T))
    return list(keys), np.linalg.inv(L), np.zeros(15)


class LinearizedKeyframes:
    """The smoother's keyframe graph (KeyframeFactors) as linear factors for a filter: the
    current estimate of every keyframe state, the linearisation of each new factor there, the
    estimate moved by a solved step. Keyframe j's variables are :meth:`variables`."""

    def __init__(self, imu: ImuSamples, noise: ImuNoise, camera: CameraModel, tracks: FeatureTracks,
                 gravity: float, cfg: SmootherConfig, rig: tuple = ()):
        self.factors = KeyframeFactors(imu, noise, camera, tracks, gravity, cfg, rig=rig)
        self.cfg = cfg
        self.values = gtsam.Values()
        self.states: dict = {}      # keyframe index -> (NavState, ConstantBias), as solved
        self.covs: dict = {}
        self._nav = self._b = None

    def keyframes(self, first: int, last: int) -> np.ndarray:
        """The smoother's keyframes (frame indices) in [first, last]."""
        return select_keyframes(self.factors.tracks, first, last, self.cfg, self.factors.rig)

    @staticmethod
    def variables(j: int) -> list[tuple]:
        """[(key, dimension)] of keyframe j: pose (6), velocity (3), bias (6)."""
        return [(X(j), 6), (V(j), 3), (B(j), 6)]

    def observations(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(track ids, measured pixels) of a camera frame."""
        return self.factors.observations(frame)

    def measurements(self, frame: int, ids: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(track ids, measurements) of the frame: its pixels ``z`` of tracks ``ids`` as its factors
        measure them (KeyframeFactors.with_rows) at the newest keyframe's prediction (after
        :meth:`add_keyframe`), with a rig's other cameras' (KeyframeFactors.rig_observations)."""
        f, nav, b = self.factors, self._nav, self._b
        return f.rig_observations(frame, ids, f.with_rows(frame, z, nav, b), nav, b)

    def bias(self) -> tuple[np.ndarray, np.ndarray]:
        """(b_g [rad/s], b_a [m/s^2]) of the newest keyframe."""
        return self._b.gyroscope(), self._b.accelerometer()

    def linearised(self, factor):
        """(keys, A, b) of a factor linearised at the current values (whitened), None if
        degenerate. IMU factors and priors linearise to Jacobian factors; smart factors to
        Hessian factors (the Schur complement of the landmark), square-rooted here."""
        gf = factor.linearize(self.values)
        keys = [k for k in gf.keys()]
        if isinstance(gf, gtsam.JacobianFactor):
            Ab = gf.augmentedJacobian()
            return keys, Ab[:, :-1], Ab[:, -1]
        Ab = gf.augmentedInformation()
        if not np.any(Ab[:-1, :-1]):
            return None  # a degenerate smart factor (ZERO_ON_DEGENERACY)
        return (keys, *information_sqrt(Ab[:-1, :-1], Ab[:-1, -1]))

    def add_keyframe(self, j: int, frames: np.ndarray, seed: Seed, zupt_sigma: float | None) -> list:
        """Keyframe j (camera frame frames[j]) enters: at j = 0 the seed's priors (its joint
        prior if it has one), else the CombinedImuFactor from j-1 with the state predicted
        through it; with ``zupt_sigma`` [m/s] a zero-velocity factor on V(j). Returns the
        factors linearised at the prediction."""
        graph = gtsam.NonlinearFactorGraph()
        if j == 0:
            self._nav = gtsam.NavState(pose(seed.state.R_W_B, seed.state.p_W), seed.state.v_W)
            self._b = bias(seed.state.b_a, seed.state.b_g)
            if seed.cov_joint is None:
                self.factors.priors(graph, 0, seed, self._nav, self._b)
        else:
            factor, pim = self.factors.imu_factor(j, int(frames[j - 1]), int(frames[j]), self._b)
            graph.add(factor)
            self._nav = pim.predict(self._nav, self._b)
        self.values.insert(X(j), self._nav.pose())
        self.values.insert(V(j), self._nav.velocity())
        self.values.insert(B(j), self._b)
        if zupt_sigma is not None:
            graph.add(self.factors.zero_velocity(j, zupt_sigma))
        out = [self.linearised(graph.at(k)) for k in range(graph.size())]
        if j == 0 and seed.cov_joint is not None:
            out.append(joint_prior(seed, [X(0), V(0), B(0)]))
        return out

    def smart(self, obs) -> tuple | None:
        """A smart factor over [(keyframe index, pixel)] linearised now (None if degenerate)."""
        return self.linearised(self.factors.smart_factor(obs))

    def retract(self, j: int, delta: dict, cov9: np.ndarray | None) -> None:
        """Move the estimate by the solved step ``delta`` (key -> vector) and record keyframe
        j's state, with its 9x9 window covariance in GTSAM's tangents (``cov9``) if given."""
        vv = gtsam.VectorValues()
        for key, d in delta.items():
            vv.insert(key, d)
        self.values = self.values.retract(vv)
        self._nav = gtsam.NavState(self.values.atPose3(X(j)), self.values.atVector(V(j)))
        self._b = self.values.atConstantBias(B(j))
        self.states[j] = (self._nav, self._b)
        if cov9 is not None:
            self.covs[j] = world_covariance(cov9, self._nav.pose().rotation().matrix())

    def trajectory(self, keyframes: np.ndarray) -> Trajectory:
        """One row per camera frame from the recorded keyframe states (KeyframeFactors)."""
        return self.factors.trajectory(keyframes, self.states, self.covs)
