"""The multi-state-constraint Kalman filter (Mourikis & Roumeliotis, ICRA 2007), numpy/scipy.

State (eq. 1-5): the IMU state and up to N_max camera-pose clones; error state
[dtheta, db_g, dv, db_a, dp] (15) + [dtheta_Ci, dp_Ci] (6 each), rotations as world-frame
(left) perturbations R = Exp(dtheta) R_hat (the paper's quaternion error in the global frame).

Per camera frame:
1. propagation to the frame time (propagation.py, eq. 10-13), P_II <- Phi P_II Phi^T + Q_d,
   P_IC <- Phi P_IC;
2. augmentation (eq. 14-16) with the camera pose R_W_C = R_W_B R_B_C, p_W_C = p_W_B + R_W_B p_B_C
   and J = d(clone)/d(IMU error) = [[I, 0, 0, 0, 0], [-[R_W_B p_B_C]x, 0, 0, 0, I]];
3. update triggers (section 3.5): every track that ended (not seen in this frame) with >= 3
   observations; and when the clones exceed N_max, the N_max/3 clones evenly spaced (every
   other one) from the second-oldest are removed after an update with every feature they
   observed - the oldest clone stays (when both happen in one frame, one update with both sets);
4. the update (measurement.py): batched inverse-depth triangulation, residuals and Jacobians
   (eq. 20-23), left-null-space projection (eq. 25-26), a chi-square gate per feature at 95%,
   the QR compression of the stacked H_X (eq. 28-30) from its information and the update
   P <- P - K H P (eq. 31-33 with the optimal gain, symmetrised; state.linear_update).
5. with ``max_slam`` > 0, the hybrid filter (Li & Mourikis 2012; docs/hybrid_msckf.md): long
   tracks at a clone removal are kept in the state as SLAM features (world positions),
   updated at every frame, marginalised when their track ends.
Rolling shutter (camera.readout_s > 0; vigraph/rolling_shutter.py, docs/camera_model.md): an
observation in row v is of the camera's pose at its row's time, the clone's pose moved by the
body's motion over v * line_delay (from the gyro and the state at the clone's time, recorded
with the observation); its Jacobians act on the clone as a global shutter's, evaluated at the
row's pose, with H_theta about the clone's centre (H_theta = J_h R_r^T [p_f - p_W_C]x).
At rest (tracks not moving, and the IMU agreeing through a chi-square test) a zero-velocity
measurement is applied: the features then have no parallax and would leave the IMU alone.
First-estimates Jacobians (``fej``, Li & Mourikis 2012): the propagation's attitude couplings
are evaluated at the propagated (pre-update) velocity and position; with ``fej_measurement``
also, as OpenVINS does them, the measurement Jacobians H_X, H_f at each clone's first estimate
(the pose it was cloned with) and the feature triangulated from the current clones, while the
residual stays at the current estimate, r = z - h(x_hat): the unobservable yaw and translation
stay in the null space of every H the filter applies. Measured in docs/msckf_consistency.md:
from a closed-form start (errors of centimetres and a degree) the first estimates are poor
linearisation points and the measurement part makes the NEES far too high, so both are off by
default. (An earlier variant also took the residual at the first estimates,
r_fe - H_fe (x_hat - x_fe): position NEES 21-30.)
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.special import gammaincinv

from ...camera import intrinsics_jacobian, undistort_points, with_intrinsics
from ...config import MsckfConfig
from ...geometry import skew, so3_exp, so3_log
from ...rolling_shutter import body_motion, camera_motion, row_poses, row_times_s
from ...types import CameraModel, ImuNoise, ImuSamples, Trajectory
from ..base import BackendInput, BackendOutput, BackendStats
from ..seed import Seed, extrinsics_variances
from ...rig import StillSeen
from ...standstill import imu_at_rest, tracks_at_rest
from .measurement import (covariance_factor, feature_jacobians, gate_statistics, project_features, projected_intrinsics,
                          projected_jacobian, triangulate)
from .propagation import BA, BG, N_IMU, OUTPUT_ROWS, POS, TH, VEL, ImuPropagator, output_covariance

# Frames whose observations the filter reads and undistorts at once (_ObservationBlocks).
UNDISTORT_BLOCK_FRAMES = 20
# A SLAM feature closer than this to the camera plane [m] is marginalised (_slam_measurements).
SLAM_MIN_DEPTH_M = 0.1
# The time offset's place in the error state, after the IMU's 15 (when it is estimated); the
# camera-IMU extrinsics' 6 (rotation, translation) follow it (when estimated).
TD = N_IMU
from .state import CovarianceState



class Clones:
    """The camera-pose clones, oldest first, as arrays (a correction moves all of them in one
    batch): ids ``cid``, the camera's pose in the world
    (R (n, 3, 3) = R_W_C, p (n, 3) = p_W_C [m]) and its first estimate (R_fe, p_fe)."""

    def __init__(self):
        self.cid = np.zeros(0, np.int64)
        self.R, self.R_fe = np.zeros((0, 3, 3)), np.zeros((0, 3, 3))
        self.p, self.p_fe = np.zeros((0, 3)), np.zeros((0, 3))

    def __len__(self) -> int:
        return len(self.cid)

    def append(self, cid: int, R: np.ndarray, p: np.ndarray) -> None:
        """A new clone (the newest) at pose (R, p), which is also its first estimate."""
        self.cid = np.r_[self.cid, cid]
        self.R, self.R_fe = np.concatenate([self.R, R[None]]), np.concatenate([self.R_fe, R[None]])
        self.p, self.p_fe = np.concatenate([self.p, p[None]]), np.concatenate([self.p_fe, p[None]])

    def remove(self, positions: list[int]) -> None:
        """Drop the clones at ``positions`` (indices, oldest = 0)."""
        keep = np.ones(len(self), bool)
        keep[positions] = False
        for name in ("cid", "R", "R_fe", "p", "p_fe"):
            setattr(self, name, getattr(self, name)[keep])

    def correct(self, dc: np.ndarray) -> None:
        """Apply the clones' error states dc (n, 6) [dtheta (world frame), dp]."""
        from ...inertial_kernels import exp_times  # numba (numpy's batch: ~0.1 ms a correction)
        self.R = exp_times(np.ascontiguousarray(dc[:, :3]), self.R)
        self.p = self.p + dc[:, 3:]


@dataclass
class FilterStats:
    """Counters of a run (mutable while the filter runs; :class:`MsckfStats` is the result)."""

    updates: int = 0
    features_used: int = 0
    features_rejected_chi2: int = 0
    features_rejected_triangulation: int = 0
    zupts: int = 0
    slam_promoted: int = 0
    slam_updates: int = 0
    slam_rejected_chi2: int = 0
    update_ms: list = field(default_factory=list)
    used_ids: set = field(default_factory=set)       # tracks of an update (the viewer's inliers)
    rejected_ids: set = field(default_factory=set)   # tracks the triangulation or the gate refused
    slam_ids: set = field(default_factory=set)       # tracks promoted to SLAM features


@dataclass(frozen=True)
class MsckfStats(BackendStats):
    """The MSCKF's report: vision updates, features used and rejected (chi-square gate,
    triangulation), zero-velocity updates and the filter's wall time [s]; ``update_ms`` are
    the vision updates' times."""

    updates: int = 0
    features_used: int = 0
    features_rejected_chi2: int = 0
    features_rejected_triangulation: int = 0
    zero_velocity_updates: int = 0
    filter_s: float = 0.0
    time_offset_s: dict = field(default_factory=dict)
    extrinsics: dict = field(default_factory=dict)
    slam_features: int = 0
    slam_updates: int = 0
    slam_rejected_chi2: int = 0
    intrinsics: list = field(default_factory=list)
    readout: list = field(default_factory=list)


def chi2_ppf(p: float, dof) -> np.ndarray:
    """Chi-square quantile, 2 P^-1(dof / 2, p) (scipy.special: importing scipy.stats for it
    costs a second at start-up)."""
    return 2.0 * gammaincinv(np.asarray(dof, float) / 2.0, p)


def _length_groups(n: np.ndarray) -> list[np.ndarray]:
    """Indices of features grouped by their (padded) length: <= 8, 9-16, > 16 observations."""
    groups = [np.flatnonzero(n <= 8), np.flatnonzero((n > 8) & (n <= 16)), np.flatnonzero(n > 16)]
    return [g for g in groups if len(g)]


class Msckf:
    """The filter loop (module docstring) on one camera: the nominal IMU state (R = R_W_B,
    v = v_W, p = p_W, biases), the clones and their tracks, the update triggers; every operation
    on the uncertainty goes to ``state`` (CovarianceState by default: the EKF; the information
    form of vigraph.backends.graph_msckf runs the same loop on a factor-graph window).
    ``gravity`` [m/s^2] is |g| (g_W = [0, 0, -gravity]); ``cfg`` the MsckfConfig."""

    def __init__(self, imu: ImuSamples, noise: ImuNoise, camera: CameraModel, gravity: float,
                 cfg: MsckfConfig, state=None, time_offset_sigma: float | None = None,
                 extrinsics_sigma: tuple[float, float] | None = None, extrinsics_held: np.ndarray | None = None,
                 rig: tuple = (), intrinsics_sigma: tuple[float, float] | None = None,
                 readout_sigma: float | None = None):
        self.cfg = cfg
        self.cam = camera
        self.R_BC = camera.T_B_C[:3, :3]
        self.p_BC = camera.T_B_C[:3, 3]
        # a rig (issue 45; docs/stereo.md): the other cameras' CameraModels, each held rigidly
        # at T_C0_Ck from the first camera (whose pose the clones are): an observation of camera
        # k is one of the pose (R_W_C R_C0Ck, p_W_C + R_W_C p_C0Ck), the same algebra as a
        # rolling shutter's row (_jacobians)
        self.rig = tuple(rig)
        self.cams = [camera, *self.rig]  # their intrinsics move when estimated (_correct)
        T0 = camera.T_B_C
        rel = [np.linalg.solve(T0, c.T_B_C) for c in self.cams]
        self._R_0k = np.array([np.eye(3)] + [T[:3, :3] for T in rel[1:]])
        self._p_0k = np.array([np.zeros(3)] + [T[:3, 3] for T in rel[1:]])
        self.prop = ImuPropagator(imu, noise, gravity)
        # the camera-IMU time offset t_d in the state (Li & Mourikis 2014): an image stamped t
        # was taken at t + t_d; t_d is what remains after the offset already applied
        self.td_sigma0 = time_offset_sigma
        # the extrinsics T_B_C in the state (OpenVINS's calib_cam_extrinsics; docs/camera_model.md):
        # R_BC = Exp(dphi) R_BC_hat (body frame), p_BC = p_BC_hat + dp; prior sigmas (rad, m)
        self.ext_sigma0 = extrinsics_sigma
        n_td = int(time_offset_sigma is not None)
        self.EXT = slice(N_IMU + n_td, N_IMU + n_td + 6) if extrinsics_sigma is not None else None
        # every camera's intrinsics [fx, fy, cx, cy, coeffs] in the state (docs/camera_model.md
        # "Intrinsics online"): (first column, size) per camera, after the extrinsics
        self.intr_sigma0 = intrinsics_sigma
        self.INTR: list[tuple[int, int]] = []
        o = N_IMU + n_td + 6 * (extrinsics_sigma is not None)
        for c in (self.cams if intrinsics_sigma is not None else ()):
            self.INTR.append((o, 4 + len(c.coeffs)))
            o += 4 + len(c.coeffs)
        # each rolling-shutter camera's readout [s] in the state (docs/camera_model.md "Readout
        # online"): (state column, camera index); the clones' twists and the readout each row
        # motion was computed with give its Jacobian and the residual's first-order correction
        self.ro_sigma0 = readout_sigma
        self.RO: list[tuple[int, int]] = []
        for k, c in enumerate(self.cams if readout_sigma is not None else ()):
            if c.readout_s > 0:
                self.RO.append((o, k))
                o += 1
        self._twist: dict[int, np.ndarray] = {}
        self._readout_at: dict = {}
        self.base = o  # IMU (+ t_d, T_B_C, intrinsics, readouts): the SLAM features follow
        if state is not None and self.base > N_IMU and getattr(state, "core", N_IMU) != self.base:
            raise ValueError("this filter state has no calibration variables (time offset, extrinsics)")
        self.state = CovarianceState(self.base) if state is None else state
        # ``extrinsics_held`` (6, 6): the extrinsics start with this covariance (a first pass's,
        # run_msckf) and are considered, never corrected: a Schmidt state (state.linear_update)
        self.ext_held = extrinsics_held
        if extrinsics_held is not None:
            if self.EXT is None or not isinstance(self.state, CovarianceState):
                raise ValueError("extrinsics held as considered states need them in a covariance-form state")
            self.state.consider = self.EXT
        self.slam_ids: list[int] = []         # SLAM feature k: track id, error states base + 3k
        self.slam_f = np.zeros((0, 3))        # their world positions [m] (k, 3)
        self.td = 0.0
        self.sigma = cfg.pixel_noise  # [px]: the update works on raw pixels
        self._f_px = 0.5 * (camera.fx + camera.fy)
        self.sigma_norm = cfg.pixel_noise / self._f_px  # triangulation
        self.stats = FilterStats()
        self.clones = Clones()
        self.tracks: dict[int, list] = {}  # track id -> [(clone id, u, v [px], x, y normalised)]
        self._first_cid = -1  # the newest clone the first camera took (process_frame)
        self._alone_cids: set[int] = set()  # the clones of a rig's frames of their own (process_frame's window)
        self._still_seen = StillSeen()  # a frame's tracks for the ended ones (a rig's frames of their own)
        self._next_cid = 0
        self._consumed: set[int] = set()  # tracks already used in an update (no_reuse)
        self._row_motion: dict[int, tuple] = {}  # clone id -> its observations' (dR_C, dp_C)
        # by dof (a rig's frames of their own may double the clones: process_frame's window)
        self._chi2 = np.r_[np.inf, chi2_ppf(cfg.chi2_prob, np.arange(1, 4 * cfg.n_max * len(self.cams) + 8))]

    # -- state ------------------------------------------------------------------------------
    def start(self, seed: Seed):
        """Start at the seed's time and state with its prior covariance (and no clones)."""
        s = seed.state
        self.t = s.t_ns
        self.R, self.v, self.p = s.R_W_B.copy(), s.v_W.copy(), s.p_W.copy()
        self.b_g, self.b_a = s.b_g.copy(), s.b_a.copy()
        self.fe = (self.v.copy(), self.p.copy())
        P0 = self.initial_covariance(seed)
        if self.base > N_IMU:
            P0 = np.pad(P0, ((0, self.base - N_IMU), (0, self.base - N_IMU)))
            if self.td_sigma0 is not None:
                P0[TD, TD] = self.td_sigma0 ** 2
            if self.EXT is not None:
                # the seed was solved with the extrinsics as given: its error is correlated with
                # theirs (Seed.with_extrinsics; without that the filter is 5-10 sigma off)
                e = self.EXT.start
                P0[:N_IMU, :N_IMU], cross = seed.with_extrinsics(*self.ext_sigma0)
                P0[:N_IMU, e:e + 6] = cross
                P0[e:e + 6, :N_IMU] = cross.T
                P0[e:e + 6, e:e + 6] = (np.diag(extrinsics_variances(*self.ext_sigma0)) if self.ext_held is None
                                        else self.ext_held)
            for (o, d), c in zip(self.INTR, self.cams):  # the given intrinsics, uncorrelated with the seed
                s_px, s_k = self.intr_sigma0
                P0[np.arange(o, o + d), np.arange(o, o + d)] = np.r_[np.full(4, s_px), np.full(d - 4, s_k)] ** 2
            for col, _ in self.RO:
                P0[col, col] = self.ro_sigma0 ** 2
        self.state.start(P0)

    @property
    def core(self) -> int:
        """Where the clones start in the error state: base + 3 per SLAM feature (the state's)."""
        return self.state.core

    @property
    def P(self) -> np.ndarray:
        """The error-state covariance in the EKF layout (read-only view of the state's)."""
        return self.state.covariance()

    def initial_covariance(self, seed: Seed) -> np.ndarray:
        """The IMU error state's covariance from the seed (15 x 15, Seed.error_covariance)."""
        return seed.error_covariance()

    @property
    def dim(self) -> int:
        """Size of the error state: 15 (+1 with the time offset) + 6 per clone."""
        return self.core + 6 * len(self.clones)

    def propagate(self, t1: int):
        """Propagate the nominal state and the uncertainty to t1 [ns] (eq. 10-13)."""
        R, v, p, Phi, Qd = self.prop.step(self.R, self.v, self.p, self.b_g, self.b_a, self.t, t1,
                                          fe=self.fe if self.cfg.fej else None)
        self.state.propagate(Phi, Qd)
        self.R, self.v, self.p, self.t = R, v, p, t1
        self.fe = (v.copy(), p.copy())  # the propagated (pre-update) state: FEJ's first estimates

    def augment(self):
        """Clone the camera pose at the current time (eq. 14-16)."""
        R_WC = self.R @ self.R_BC
        p_WC = self.p + self.R @ self.p_BC
        J = np.zeros((6, self.core))
        J[0:3, TH] = np.eye(3)  # world-frame attitude errors: the camera turns with the body
        J[3:6, TH] = -skew(self.R @ self.p_BC)
        J[3:6, POS] = np.eye(3)
        if self.td_sigma0 is not None:
            # the clone is the pose at t + t_d: d(clone)/d(t_d) = the camera's angular velocity
            # and the velocity of its centre (Li & Mourikis 2014, eq. 19)
            w_W = self.R @ (self.prop.gyro_at(self.t) - self.b_g)
            J[0:3, TD] = w_W
            J[3:6, TD] = self.v + np.cross(w_W, self.R @ self.p_BC)
        if self.EXT is not None:
            # R_W_C = Exp(dth) R Exp(dphi) R_BC: dth_C = dth + R dphi; p_W_C = p + R (p_BC + dp_BC)
            e = self.EXT.start
            J[0:3, e:e + 3] = self.R
            J[3:6, e + 3:e + 6] = self.R
        self.state.augment(J)
        if self.RO:  # the clone's twist [w_W, velocity of the first camera's centre]: a row's motion
            w_W = self.R @ (self.prop.gyro_at(self.t) - self.b_g)
            self._twist[self._next_cid] = np.r_[w_W, self.v + np.cross(w_W, self.R @ self.p_BC)]
        self.clones.append(self._next_cid, R_WC, p_WC)
        self._next_cid += 1

    def observe(self, ids: np.ndarray, uv: np.ndarray, z: np.ndarray | None = None, rig_obs: tuple = ()):
        """Record (clone id, raw pixel u, v, undistorted normalised x, y) per track (``z``
        computed here unless given: run_msckf undistorts all observations in one batch). With a
        rig, ``rig_obs`` holds (ids, uv, z) of each other camera in this frame, and every
        observation is (clone id, u, v, x, y, row or -1, camera index)."""
        if z is None:
            z = undistort_points(self.cam, uv)
        cid = int(self.clones.cid[-1])
        skip = self._consumed.union(self.slam_ids)
        obs = np.hstack([uv, z])
        if self.cam.readout_s > 0:  # the camera's motion to each row's time, kept by clone; an
            # observation carries its row in it
            self._row_motion[cid] = self.row_motion(uv)
            if self.RO:  # the readout these rows were computed at (_readout_rows)
                self._readout_at[(cid, 0)] = self.cam.readout_s
            obs = np.hstack([obs, np.arange(len(uv))[:, None]])
        parts = [(ids, obs)]
        if self.rig:  # [.., row or -1, camera index]; a rolling-shutter camera's rows kept by (clone, camera)
            def tagged(o, k):  # o: [u, v, x, y] or [u, v, x, y, row]
                cols = [o] if o.shape[1] == 5 else [o, np.full((len(o), 1), -1.0)]
                return np.hstack(cols + [np.full((len(o), 1), float(k))])
            parts = [(ids, tagged(obs, 0))]
            for k, (i_k, uv_k, z_k) in enumerate(rig_obs, 1):
                o = np.hstack([uv_k, z_k])
                if self.cams[k].readout_s > 0:
                    self._row_motion[(cid, k)] = self.row_motion(uv_k, k)
                    if self.RO:
                        self._readout_at[(cid, k)] = self.cams[k].readout_s
                    o = np.hstack([o, np.arange(len(uv_k))[:, None]])
                parts.append((i_k, tagged(o, k)))
        for ids_k, obs_k in parts:
            for tid, o in zip(ids_k.tolist(), obs_k.tolist()):
                if tid not in skip:
                    self.tracks.setdefault(tid, []).append((cid, *o))

    def row_motion(self, uv: np.ndarray, k: int = 0):
        """(dR_C (k, 3, 3), dp_C (k, 3)): the camera's motion from the current time to each
        pixel's row time (vigraph.rolling_shutter), from the current state; of the rig's camera
        ``k`` (in its own frame, its extrinsics the first camera's times T_C0_Ck)."""
        cam = self.cams[k]
        dR_B, dp_B = body_motion(self.prop.imu, self.t, row_times_s(cam, uv), self.R, self.v,
                                 self.b_g, self.b_a, self.prop.g)
        if k == 0:
            return camera_motion(cam, dR_B, dp_B, self.R_BC, self.p_BC)
        return camera_motion(cam, dR_B, dp_B, self.R_BC @ self._R_0k[k], self.p_BC + self.R_BC @ self._p_0k[k])

    def _stack(self, feats: list[list[tuple]]):
        """The observations of tracks (lists of observe's tuples, their clones alive), padded:
        mask (T, M), clone positions cl (T, M), raw pixels uv (T, M, 2), normalised z (T, M, 2),
        ``rows``: with a rolling shutter or a rig (dR_C (T, M, 3, 3), dp_C (T, M, 3)), each
        observation's camera from its clone: the motion to its row (an observation's sixth value
        is its row in its clone's ``_row_motion``; -1 none) and, on a rig's camera k, T_C0_Ck
        (identity and 0 where padded), else None; and ``cams`` (T, M) the observations' camera
        indices on a rig, else None."""
        n = np.array([len(f) for f in feats])
        T, M = len(feats), int(n.max())
        flat = np.array([o for f in feats for o in f], float)
        t_i = np.repeat(np.arange(T), n)
        m_i = np.arange(len(flat)) - np.repeat(np.cumsum(n) - n, n)
        mask = np.zeros((T, M), bool)
        mask[t_i, m_i] = True
        cl = np.zeros((T, M), np.int64)
        cl[t_i, m_i] = np.searchsorted(self.clones.cid, flat[:, 0].astype(np.int64))  # ids increase
        uv, z = np.zeros((T, M, 2)), np.zeros((T, M, 2))
        uv[t_i, m_i], z[t_i, m_i] = flat[:, 1:3], flat[:, 3:5]
        rows = cams = None
        if flat.shape[1] > 5:
            dR = np.broadcast_to(np.eye(3), (T, M, 3, 3)).copy()
            dp = np.zeros((T, M, 3))
            cids, row = flat[:, 0].astype(np.int64), flat[:, 5].astype(np.int64)
            k = flat[:, 6].astype(np.int64) if self.rig else np.zeros(len(flat), np.int64)
            for c, kk in np.unique(np.c_[cids, k][row >= 0], axis=0):
                sel = (cids == c) & (k == kk) & (row >= 0)
                R_c, p_c = self._row_motion[int(c) if kk == 0 else (int(c), int(kk))]
                dR[t_i[sel], m_i[sel]], dp[t_i[sel], m_i[sel]] = R_c[row[sel]], p_c[row[sel]]
            if self.rig:  # camera k's pose from the clone's: T_C0_Ck, then its row's motion
                cams = np.zeros((T, M), np.int64)
                cams[t_i, m_i] = k
                on = k > 0
                R0k, p0k = self._R_0k[k[on]], self._p_0k[k[on]]
                dR_k, dp_k = dR[t_i[on], m_i[on]], dp[t_i[on], m_i[on]]
                dR[t_i[on], m_i[on]] = R0k @ dR_k
                dp[t_i[on], m_i[on]] = p0k + (R0k @ dp_k[..., None])[..., 0]
            rows = (dR, dp)
        return mask, cl, uv, z, rows, cams

    @staticmethod
    def _poses(R_WC: np.ndarray, p_WC: np.ndarray, rows):
        """The camera poses the observations measure: the clones' (R_WC, p_WC) moved to each
        row's time by ``rows`` (:meth:`_stack`'s) with a rolling shutter, else themselves."""
        return (R_WC, p_WC) if rows is None else row_poses(R_WC, p_WC, *rows)

    def _jacobians(self, R_WC: np.ndarray, p_WC: np.ndarray, uv, mask, p_f, rows, cams=None):
        """measurement.feature_jacobians on the clone poses (R_WC, p_WC) of the observations: at
        the row poses (``rows``, as :meth:`_stack` gives them) with a rolling shutter or a rig's
        cameras, H_theta then about the clone's centre, H_theta = J_h R_r^T [p_f - p_W_C]x =
        H_theta(row) - H_p [p_r - p_W_C]x (module docstring); on a rig each observation projected
        through its own camera (``cams``)."""
        if rows is None:
            return feature_jacobians(R_WC, p_WC, uv, mask, p_f, self.cam)
        R_r, p_r = row_poses(R_WC, p_WC, *rows)
        if cams is None:
            r, Hc, Hf = feature_jacobians(R_r, p_r, uv, mask, p_f, self.cam)
        else:  # one pass per camera model; an observation's blocks are zero in the others'
            parts = [feature_jacobians(R_r, p_r, uv, mask & (cams == k), p_f, cam)
                     for k, cam in enumerate(self.cams) if (mask & (cams == k)).any()]
            r, Hc, Hf = (sum(x[i] for x in parts) for i in range(3))
        Hc[..., :3] -= Hc[..., 3:] @ skew(p_r - p_WC)
        return r, Hc, Hf

    # -- the update -------------------------------------------------------------------------
    def update(self, track_ids: list[int], extra=None):
        """EKF update with the given tracks (their observations in the current clones) and
        ``extra`` linear rows (H, r, state columns; the SLAM features' of this frame, noise
        ``sigma``) in the same update (with only those when no track passes)."""
        started = time.perf_counter()
        gated = self._gated_features(track_ids)
        if gated is None:
            if extra is not None:
                self._correct(self.state.linear_update(*extra, self.sigma))
            return
        *gated, intr = gated
        self._correct(self.state.vision_update(*gated, self.sigma, extra, intr=intr))
        self.stats.updates += 1
        self.stats.features_used += len(gated[0])
        self.stats.update_ms.append((time.perf_counter() - started) * 1e3)

    def _gated_features(self, track_ids: list[int]):
        """The tracks' measurements that pass triangulation and the chi-square gate, as
        state.vision_update takes them (r, Hc, Hf, r0, W, cl, mask), or None when none does."""
        feats = [(tid, obs) for tid, obs in ((tid, self.tracks.get(tid, ())) for tid in track_ids)
                 if len(obs) >= self.cfg.min_track_length]
        if self.cfg.max_features_per_update and len(feats) > self.cfg.max_features_per_update:
            feats = sorted(feats, key=lambda f: len(f[1]), reverse=True)[: self.cfg.max_features_per_update]
        if not feats:
            return None
        tids = np.array([tid for tid, _ in feats])
        feats = [obs for _, obs in feats]
        mask, cl, uv, z, rows, cams = self._stack(feats)
        M = mask.shape[1]
        if self.INTR:  # the rays through the intrinsics as they are now
            z = self._undistorted(uv, mask, cams)
        bad = ~np.all(np.isfinite(z), axis=2) & mask      # rays at or beyond 90 degrees
        mask &= ~bad
        z[~mask] = 0.0
        R_WC, p_WC = self.clones.R[cl], self.clones.p[cl]
        p_f, ok, rms = triangulate(*self._poses(R_WC, p_WC, rows), z, mask, self.sigma_norm)
        dist = np.linalg.norm(p_f - p_WC[:, 0], axis=1)
        ok &= (dist < self.cfg.max_range) & (rms < 10 * self.sigma_norm + 1e-12)
        self.stats.features_rejected_triangulation += int((~ok).sum())
        self.stats.rejected_ids.update(tids[~ok].tolist())
        if not ok.any():
            return None
        sel = np.flatnonzero(ok)
        tids = tids[sel]
        mask, cl, uv, p_f = mask[sel], cl[sel], uv[sel], p_f[sel]
        rows = None if rows is None else (rows[0][sel], rows[1][sel])
        cams = None if cams is None else cams[sel]
        r, Hc, Hf = self._jacobians(R_WC[sel], p_WC[sel], uv, mask, p_f, rows, cams)
        if self.cfg.fej and self.cfg.fej_measurement:  # Jacobians at the first estimates, residual kept (module docstring)
            R_fe, p_fe = self.clones.R_fe[cl], self.clones.p_fe[cl]
            _, Hc, Hf = self._jacobians(R_fe, p_fe, uv, mask, p_f, rows, cams)
        HI = None
        if self.INTR or self.RO:  # the calibration's columns: intrinsics, readouts
            HI, shift = self._calibration_rows(R_WC[sel], p_WC[sel], rows, cams, mask, p_f, Hc, uv, cl)
            r = r - shift  # the rows' motion was computed at an earlier readout: to first order
        r0, Q, W = project_features(r, Hc, Hf)
        # chi-square gate per feature: 2 m - 3 degrees of freedom (padded rows are zero and
        # the projector's 3 redundant directions carry no residual); S on each feature's own
        # clones, features grouped by length so that short tracks are not padded to long ones
        nobs = mask.sum(1)
        last = M - np.argmax(mask[:, ::-1], axis=1)  # observations used: a prefix (with holes)
        maha = np.empty(len(sel))
        groups = _length_groups(last)
        # each group's oldest clone (H0 is zero before it); H0 and the factor of the clones'
        # covariance only from the earliest of them on (its trailing blocks factor P's:
        # gate_statistics), the clone positions counted from there (padding is masked out)
        firsts = [int(cl[g][mask[g]].min()) for g in groups]
        c0 = min(firsts)
        gate_cols = slice(self.core + 6 * c0, None)
        if HI is not None:  # the intrinsics' columns last: H0 is still zero before a feature's first clone
            gate_cols = np.r_[np.arange(self.core + 6 * c0, self.dim), self._calibration_cols()]
        F_cc = covariance_factor(self.state.covariance(gate_cols))
        for group, first in zip(groups, firsts):
            Mb = int(last[group].max())
            H0 = projected_jacobian(Hc[group, :Mb], Q[group, :2 * Mb], W[group, :, :Mb], cl[group, :Mb] - c0,
                                    len(self.clones) - c0, mask[group, :Mb])
            if HI is not None:
                H0 = np.concatenate([H0, projected_intrinsics(HI[group, :Mb], Q[group, :2 * Mb])], axis=2)
            maha[group] = gate_statistics(H0, r0[group, :2 * Mb], F_cc, self.sigma, 6 * (first - c0))
        gate = maha < self._chi2[2 * nobs - 3]
        self.stats.features_rejected_chi2 += int((~gate).sum())
        self.stats.rejected_ids.update(tids[~gate].tolist())
        self.stats.used_ids.update(tids[gate].tolist())
        if not gate.any():
            return None
        g = np.flatnonzero(gate)
        intr = None if HI is None else (HI[g], Q[g], self._calibration_cols())
        return r[g], Hc[g], Hf[g], r0[g], W[g], cl[g], mask[g], intr

    # -- the intrinsics in the state (docs/camera_model.md "Intrinsics online") -----------------
    def _calibration_cols(self) -> np.ndarray:
        """The state columns of every camera's intrinsics, in camera order, then the readouts'."""
        return np.concatenate([np.arange(o, o + d) for o, d in self.INTR] + [np.array([c for c, _ in self.RO], int)])

    def _calibration_rows(self, R_WC, p_WC, rows, cams, mask, p_f, Hc, uv, cl) -> tuple[np.ndarray, np.ndarray]:
        """(d uv / d [intrinsics, readouts] (T, M, 2, d) on :meth:`_calibration_cols`, the residual's
        correction (T, M, 2)): the intrinsics' rows (:meth:`_intrinsics_rows`) and the readouts'
        (:meth:`_readout_rows`)."""
        parts, shift = [], np.zeros(mask.shape + (2,))
        if self.INTR:
            parts.append(self._intrinsics_rows(R_WC, p_WC, rows, cams, mask, p_f))
        if self.RO:
            H_ro, shift = self._readout_rows(Hc, uv, cl, cams, mask)
            parts.append(H_ro)
        return np.concatenate(parts, axis=3), shift

    def _readout_rows(self, Hc, uv, cl, cams, mask) -> tuple[np.ndarray, np.ndarray]:
        """d uv / d readout (T, M, 2, n) of each rolling-shutter camera's observations: the row's
        pose is the clone's moved by its twist over v / (height - 1) of the readout, so
        H = Hc [w_W; v_C] v / (height - 1) (Hc about the clone); and the residual's correction
        H (readout - readout_0) for row motions computed at readout_0 (docs/camera_model.md)."""
        H = np.zeros(mask.shape + (2, len(self.RO)))
        shift = np.zeros(mask.shape + (2,))
        cids = self.clones.cid[cl]
        kk = np.zeros(mask.shape, np.int64) if cams is None else cams
        for j, (_, k) in enumerate(self.RO):
            cam = self.cams[k]
            sel = mask & (kk == k)
            if not sel.any():
                continue
            tw = np.array([self._twist[int(c)] for c in cids[sel]])
            frac = np.clip(uv[sel][:, 1], 0.0, cam.height - 1) / (cam.height - 1)
            h = np.einsum("sak,sk->sa", Hc[sel], tw) * frac[:, None]
            H[sel, :, j] = h
            l0 = np.array([self._readout_at[(int(c), k)] for c in cids[sel]])
            shift[sel] = h * (cam.readout_s - l0)[:, None]
        return H, shift

    def _undistorted(self, uv: np.ndarray, mask: np.ndarray, cams) -> np.ndarray:
        """Normalised rays (T, M, 2) of the raw pixels ``uv`` through each observation's camera
        as now estimated (0 where padded)."""
        z = np.zeros(uv.shape)
        cams = np.zeros(mask.shape, np.int64) if cams is None else cams  # None: the first camera's
        for k, cam in enumerate(self.cams):
            sel = mask & (cams == k)
            if sel.any():
                z[sel] = undistort_points(cam, uv[sel])
        return z

    def _intrinsics_rows(self, R_WC, p_WC, rows, cams, mask, p_f) -> np.ndarray:
        """d uv / d intrinsics (T, M, 2, d) of each observation, on its own camera's columns
        (camera.intrinsics_jacobian at the point in its camera, the poses of _jacobians)."""
        R_r, p_r = self._poses(R_WC, p_WC, rows)
        p_C = np.einsum("tmji,tmj->tmi", R_r, p_f[:, None, :] - p_r)  # R_r^T (p_f - p_r)
        HI = np.zeros(mask.shape + (2, sum(d for _, d in self.INTR)))
        cams = np.zeros(mask.shape, np.int64) if cams is None else cams  # None: the first camera's
        o = 0
        for k, (cam, (_, d)) in enumerate(zip(self.cams, self.INTR)):
            sel = mask & (cams == k)
            if sel.any():
                HI[sel, :, o:o + d] = intrinsics_jacobian(cam, p_C[sel])
            o += d
        return HI

    def _correct(self, dx: np.ndarray):
        """Apply the correction dx (EKF layout) to the nominal state and the clones."""
        self.R = so3_exp(dx[TH]) @ self.R
        self.b_g = self.b_g + dx[BG]
        self.v = self.v + dx[VEL]
        self.b_a = self.b_a + dx[BA]
        self.p = self.p + dx[POS]
        if self.td_sigma0 is not None:
            self.td += float(dx[TD])
        if self.EXT is not None:
            e = self.EXT.start
            self.R_BC = so3_exp(dx[e:e + 3]) @ self.R_BC
            self.p_BC = self.p_BC + dx[e + 3:e + 6]
        for k, (o, d) in enumerate(self.INTR):
            self.cams[k] = with_intrinsics(self.cams[k], dx[o:o + d])
        for col, k in self.RO:  # (a readout stays positive: its rows' times)
            self.cams[k] = dataclasses.replace(self.cams[k], readout_s=max(self.cams[k].readout_s + float(dx[col]),
                                                                           1e-6))
        if self.INTR or self.RO:
            self.cam = self.cams[0]
        if len(self.slam_f):
            self.slam_f = self.slam_f + dx[self.base:self.core].reshape(-1, 3)
        if len(self.clones):
            self.clones.correct(dx[self.core:].reshape(-1, 6))

    def remove_clones(self, positions: list[int]):
        """Drop the clones at ``positions`` (indices into ``clones``) and their observations."""
        self.state.marginalize_clones(positions)
        gone = set(self.clones.cid[positions].tolist())
        self.clones.remove(positions)
        self._alone_cids -= gone
        for key in [key for key in self._row_motion if (key[0] if isinstance(key, tuple) else key) in gone]:
            del self._row_motion[key]
        for key in [key for key in self._readout_at if key[0] in gone]:
            del self._readout_at[key]
        for c in gone:
            self._twist.pop(c, None)
        for tid in list(self.tracks):
            obs = [o for o in self.tracks[tid] if o[0] not in gone]
            if obs:
                self.tracks[tid] = obs
            else:
                del self.tracks[tid]

    # -- zero-velocity update ---------------------------------------------------------------
    def _standstill(self, t_ns: int, ids: np.ndarray, uv: np.ndarray) -> bool:
        """At rest (``imu_at_rest`` and ``tracks_at_rest``): without parallax the features give
        no update, so the vehicle's rest is measured directly (as OpenVINS' zero-velocity update)."""
        if not len(self.clones) or len(ids) < 10:
            return False
        if not imu_at_rest(self.prop.imu, self.t, t_ns, self.b_g, self.b_a, np.linalg.norm(self.prop.g)):
            return False
        last = self._first_cid if self._still_seen.alone_before else int(self.clones.cid[-1])
        # the first camera's pixels in the newest clone it took (on a rig, its observation comes first)
        prev = {tid: np.array(o[1:3]) for tid, obs in self.tracks.items()
                for o in [self._first_camera_in(obs, last)] if o is not None}
        return tracks_at_rest(prev, ids, uv, self.cfg.zupt_disparity_px)

    def _first_camera_in(self, obs: list, cid: int):
        """A track's observation by the first camera in clone ``cid`` (None if none)."""
        for o in reversed(obs):
            if o[0] > cid:  # a newer clone's (a frame the first camera did not take)
                continue
            if o[0] != cid:
                return None
            if not self.rig or o[6] == 0:
                return o
        return None

    def _zero_velocity_update(self):
        """v_W = 0 as a measurement (sigma ``zupt_sigma``), unless a 99% chi-square test says
        the velocity is not zero."""
        r = -self.v
        S = self.state.covariance(VEL) + self.cfg.zupt_sigma ** 2 * np.eye(3)
        if r @ np.linalg.solve(S, r) > chi2_ppf(0.99, 3):
            return  # the IMU says it moves: not at rest
        self._correct(self.state.linear_update(np.eye(3), r, np.arange(VEL.start, VEL.stop), self.cfg.zupt_sigma))
        self.stats.zupts += 1

    # -- one camera frame ---------------------------------------------------------------------
    def process_frame(self, t_ns: int, ids: np.ndarray, uv: np.ndarray, z: np.ndarray | None = None,
                      rig_obs: tuple = ()):
        """One camera frame at t_ns [ns] with its tracks (ids, raw pixels uv (k, 2), optionally
        their undistorted normalised coordinates z; a rig's other cameras' (ids, uv, z) in
        ``rig_obs``): ZUPT check, propagation, augmentation, the update triggers of section 3.5
        and the clone removal (a track ends when no camera sees it)."""
        t_ns = t_ns + int(round(self.td * 1e9))  # the capture time on the IMU clock
        # a frame of its own of an unsynchronised rig (the first camera took none here:
        # rig.with_unpaired): it ends no track and measures no SLAM feature, neither does the
        # first camera's frame after it for what that frame did not see (the tracks live in
        # either of the two)
        alone = not len(ids) and any(len(o[0]) for o in rig_obs)
        still = self.cfg.zupt and not alone and self._standstill(t_ns, ids, uv)
        self.propagate(t_ns)
        if still:
            self._zero_velocity_update()
        self.augment()
        self.observe(ids, uv, z, rig_obs)
        if not alone:  # (the newest clone but after a frame of its own: _standstill)
            self._first_cid = int(self.clones.cid[-1])
        else:
            self._alone_cids.add(int(self.clones.cid[-1]))
        seen = self._still_seen(set(ids.tolist()).union(*(o[0].tolist() for o in rig_obs)), alone)
        ended = [tid for tid in self.tracks if tid not in seen]
        users, positions = [], []
        if len(self.clones) - len(self._alone_cids) > self.cfg.n_max:  # the window is counted in
            # the first camera's frames: a rig's frames of their own come on top (the same span of time)
            positions = self._clones_to_remove(max(1, self.cfg.n_max // 3))
            cids = set(self.clones.cid[positions].tolist())
            users = [tid for tid, obs in self.tracks.items()
                     if tid in seen and any(o[0] in cids for o in obs)]
        promote = self._promotion_candidates(users)
        slam_rows, lost = self._slam_measurements(ids, uv) if self.slam_ids and not alone else (None, None)
        if ended or users or slam_rows is not None:  # both triggers and the SLAM features: one update
            self.update(ended + users, slam_rows)
        kept = {tid: self.tracks[tid] for tid in promote}
        for tid in ended:
            self.tracks.pop(tid, None)
        for tid in users:  # their measurements are used: they must not be used again
            self.tracks.pop(tid, None)
            if self.cfg.no_reuse:
                self._consumed.add(tid)
        if lost is not None and lost.any():
            self._drop_slam(lost)
        for tid, obs in kept.items():
            self._promote(tid, obs)
        if positions:
            self.remove_clones(positions)

    def _clones_to_remove(self, n_rm: int) -> list[int]:
        """The positions of the clones a full window drops: ``n_rm`` of the first camera's,
        evenly spaced from the second-oldest (every other one), each with the frame of its own
        that follows it (a rig's: rig.with_unpaired)."""
        if not self._alone_cids:
            return list(range(1, 1 + 2 * n_rm, 2))[:n_rm]
        cid = self.clones.cid.tolist()
        own = [i for i, c in enumerate(cid) if c not in self._alone_cids]
        picked = own[1:1 + 2 * n_rm:2][:n_rm]
        return sorted(set(picked) | {i + 1 for i in picked if i + 1 < len(cid) and cid[i + 1] in self._alone_cids})

    # -- SLAM features (the hybrid filter, docs/hybrid_msckf.md) ---------------------------------
    def _promotion_candidates(self, users: list[int]) -> list[int]:
        """The tracks to keep in the state as SLAM features: of those about to be used at a clone
        removal (alive and long: seen by at least ``slam_min_track`` clones), the longest, as
        many as free SLAM slots (``max_slam``)."""
        free = self.cfg.max_slam - len(self.slam_ids)
        if free <= 0 or not users:
            return []
        seen = {tid: self._clones_seeing(self.tracks[tid]) for tid in users}
        long = [tid for tid in users if seen[tid] >= self.cfg.slam_min_track]
        return sorted(long, key=lambda tid: seen[tid], reverse=True)[:free]

    def _clones_seeing(self, obs: list) -> int:
        """How many clones a track's observations are in (on a rig a clone may hold several)."""
        return len({o[0] for o in obs}) if self.rig else len(obs)

    def _promote(self, tid: int, obs: list) -> None:
        """Delayed initialisation of a SLAM feature from its track's observations (already used
        by this frame's MSCKF update for what they say about the clones): triangulated at the
        updated clones, r ~ H_X dx + H_f df + n split by the QR of H_f = [Q1 Q2] [R1; 0]; the
        Q1 part determines the feature, f = f_hat + R1^-1 Q1^T r, with error
        -R1^-1 (Q1^T H_X dx + Q1^T n): Cov(f) = R1^-1 (Q1^T H_X P H_X^T Q1 + s^2 I) R1^-T and
        Cov(f, x) = -R1^-1 Q1^T H_X P (the Q2 part is the MSCKF update already made)."""
        if len(obs) < 3:
            return
        mask, cl, uv, z, rows, cams = self._stack([obs])
        if self.INTR:
            z = self._undistorted(uv, mask, cams)
        R_WC, p_WC = self.clones.R[cl], self.clones.p[cl]
        p_f, ok, rms = triangulate(*self._poses(R_WC, p_WC, rows), z, mask, self.sigma_norm)
        if not ok[0] or rms[0] > 3 * self.sigma_norm or np.linalg.norm(p_f[0] - p_WC[0, 0]) > self.cfg.max_range:
            return
        r, Hc, Hf = self._jacobians(R_WC, p_WC, uv, mask, p_f, rows, cams)
        M = cl.shape[1]
        # H_X on the track's clones only: columns (6 per clone seen), the rest of H_X is zero
        seen_by = np.unique(cl[0])
        cols = (self.core + 6 * seen_by[:, None] + np.arange(6)).reshape(-1)
        pos = {int(k): j for j, k in enumerate(seen_by)}
        Hx = np.zeros((2 * M, len(cols)))
        for i in range(M):
            j = pos[int(cl[0, i])]
            Hx[2 * i:2 * i + 2, 6 * j:6 * j + 6] = Hc[0, i]
        if self.INTR or self.RO:  # the calibration's columns too
            HI, shift = self._calibration_rows(R_WC, p_WC, rows, cams, mask, p_f, Hc, uv, cl)
            r = r - shift
            Hx = np.concatenate([Hx, HI[0].reshape(2 * M, -1)], axis=1)
            cols = np.r_[cols, self._calibration_cols()]
        Q, R1 = np.linalg.qr(Hf[0].reshape(2 * M, 3))
        # the position from the track alone, Cov = s^2 (R1^T R1)^-1: promoted only when its
        # largest sigma is below slam_max_rel_sigma of its distance (XYZ is nearly linear only
        # then; V2_02 replay: 1.0 -> ATE 0.037 m and 14% of the updates gated out, 0.1 -> 0.009 m
        # and 5.5%); a far, low-parallax point stays with the MSCKF
        sd = self.sigma * np.sqrt(np.linalg.eigvalsh(np.linalg.inv(R1.T @ R1))[-1])
        if not sd < self.cfg.slam_max_rel_sigma * np.linalg.norm(p_f[0] - p_WC[0, -1]):
            return
        dx = self.state.add_landmark(Q.T @ Hx, cols, R1, Q.T @ r[0].reshape(-1), self.sigma)
        self.slam_ids.append(tid)
        self.stats.slam_ids.add(tid)
        self.slam_f = np.concatenate([self.slam_f, p_f[:1]])
        self._correct(dx)
        self.stats.slam_promoted += 1

    def _slam_measurements(self, ids: np.ndarray, uv: np.ndarray):
        """The SLAM features seen in this frame as measurements on the newest clone, each gated
        (chi-square, 2 dof): (H, r, state columns) of those that pass, for this frame's update
        (None when none does), and the mask of the features lost (not seen: their track ended)."""
        R_c, p_c = self.clones.R[-1], self.clones.p[-1]
        # a landmark that has come within SLAM_MIN_DEPTH_M of the camera (or behind it) is lost
        # too: its projection's Jacobian grows as 1 / depth and would break the update
        depth = (self.slam_f - p_c) @ R_c[:, 2]
        row = {tid: i for i, tid in enumerate(ids.tolist())}
        at = np.array([row.get(tid, -1) for tid in self.slam_ids], int)   # its row in this frame
        lost = (at < 0) | ~(depth >= SLAM_MIN_DEPTH_M)
        ks = np.flatnonzero(~lost)
        if not len(ks):
            return None, lost
        if self.cfg.slam_drift_px > 0:  # the tracks' drift since the last frame (docs/hybrid_msckf.md)
            dist = np.linalg.norm(self.slam_f[ks] - p_c, axis=1)
            self.state.drift_landmarks((self.base + 3 * ks).tolist(), self.cfg.slam_drift_px * dist / self._f_px)
        T = len(ks)
        rows = None
        if self.cam.readout_s > 0:  # this frame's rows: the motion from the newest clone (observe's)
            dR, dp = self._row_motion[int(self.clones.cid[-1])]
            rows = (dR[at[ks]][:, None], dp[at[ks]][:, None])
        R_T, p_T = np.broadcast_to(R_c, (T, 1, 3, 3)), np.broadcast_to(p_c, (T, 1, 3))
        one = np.ones((T, 1), bool)
        r, Hc, Hf = self._jacobians(R_T, p_T, uv[at[ks]][:, None, :], one, self.slam_f[ks], rows)
        cc = self.core + 6 * (len(self.clones) - 1)
        cols_c = np.arange(cc, cc + 6)
        fcols = self.base + 3 * ks[:, None] + np.arange(3)                          # (T, 3)
        # each feature's 2 x 2 innovation covariance on its 3 columns and the clone's 6 (and the
        # intrinsics'), batched
        calib = bool(self.INTR or self.RO)
        icols = self._calibration_cols() if calib else np.zeros(0, np.int64)
        HI = None
        if calib:  # this frame's rows were computed at the current readout: no correction
            newest = np.full((T, 1), len(self.clones) - 1)
            HI = self._calibration_rows(R_T, p_T, rows, None, one, self.slam_f[ks], Hc, uv[at[ks]][:, None, :],
                                        newest)[0][:, 0]
        cols = np.concatenate([fcols, np.broadcast_to(cols_c, (T, 6)), np.broadcast_to(icols, (T, len(icols)))],
                              axis=1)                                               # (T, 9 + d)
        Hi = np.concatenate([Hf[:, 0], Hc[:, 0]] + ([HI] if HI is not None else []), axis=2)  # (T, 2, 9 + d)
        P = self.state.covariance()
        S = Hi @ P[cols[:, :, None], cols[:, None, :]] @ np.swapaxes(Hi, 1, 2) + self.sigma ** 2 * np.eye(2)
        d2 = np.einsum("ti,ti->t", r[:, 0], np.linalg.solve(S, r[:, 0, :, None])[..., 0])
        good = np.flatnonzero(np.isfinite(d2) & (d2 <= self._chi2[2]))
        n = len(good)
        self.stats.slam_rejected_chi2 += T - n
        self.stats.slam_updates += n
        if not n:
            return None, lost
        # H on [the good features' 3 columns each, the clone's 6]: block-diagonal in the features
        H = np.zeros((n, 2, n, 3))
        H[np.arange(n), :, np.arange(n)] = Hf[good, 0]
        H = np.concatenate([H.reshape(2 * n, 3 * n), Hc[good, 0].reshape(2 * n, 6)]
                           + ([HI[good].reshape(2 * n, -1)] if HI is not None else []), axis=1)
        return (H, r[good, 0].reshape(-1), np.r_[fcols[good].ravel(), cols_c, icols]), lost

    def _drop_slam(self, lost: np.ndarray) -> None:
        """Marginalise the SLAM features of the mask ``lost``."""
        gone = np.flatnonzero(lost)
        self.state.remove_landmarks((self.base + 3 * gone).tolist())
        self.slam_ids = [t for t, x in zip(self.slam_ids, lost) if not x]
        self.slam_f = self.slam_f[~lost]

    def state_row(self):
        """The state with the covariance of [rotation, position, velocity], the rotation as the
        body-frame perturbation the outputs use (dtheta_B = R^T dtheta_W)."""
        return (self.t, self.R.copy(), self.p.copy(), self.v.copy(), self.b_g.copy(), self.b_a.copy(),
                output_covariance(self.state.covariance(OUTPUT_ROWS), self.R))


def single_blas_thread():
    """A context in which BLAS runs on one thread: the filters' 200 x 200 algebra is faster so
    than on a contended pool (threadpoolctl; a no-op without it)."""
    from contextlib import nullcontext
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: only speed depends on it
        return nullcontext()
    return threadpool_limits(1, user_api="blas")


def run_filter(inp: BackendInput, cfg: MsckfConfig, state=None, time_offset_sigma: float | None = None,
               extrinsics_sigma: tuple[float, float] | None = None,
               extrinsics_held: np.ndarray | None = None,
               intrinsics_sigma: tuple[float, float] | None = None,
               readout_sigma: float | None = None) -> BackendOutput:
    """The filter loop from ``inp.first_frame`` (the seed's time) to ``inp.last_frame`` with
    the MSCKF settings ``cfg`` and the uncertainty in ``state`` (a CovarianceState unless
    given): one state per camera frame at its capture time, with the covariance of [rotation,
    position, velocity]. ``time_offset_sigma`` [s]: estimate the camera-IMU time offset that
    remains in the frame times (prior sigma); ``extrinsics_sigma`` (rad, m): estimate the
    camera-IMU extrinsics from the camera's (prior sigmas); both reported in the stats;
    ``extrinsics_held`` (6, 6): instead, the extrinsics considered with this covariance and
    never corrected (a Schmidt state; :func:`run_msckf`'s second pass); ``intrinsics_sigma``
    (px, coefficient): every camera's intrinsics estimated (prior sigmas of fx, fy, cx, cy and of
    each distortion coefficient); ``readout_sigma`` [s]: every rolling-shutter camera's readout
    estimated."""
    with single_blas_thread():
        return _run(inp, cfg, state, time_offset_sigma, extrinsics_sigma, extrinsics_held, intrinsics_sigma,
                    readout_sigma)


def calibration_sigmas(inp: BackendInput) -> dict:
    """run_filter's keyword arguments for the calibration the run's ``camera`` section asks to
    estimate: the time offset (``estimate_time_offset``, sigma msckf.time_offset_sigma) and the
    extrinsics (``estimate_extrinsics``, sigmas camera.extrinsics_sigma_deg / _m)."""
    camera = inp.sections.get("camera")
    out = {}
    if camera is not None and camera.estimate_time_offset:
        out["time_offset_sigma"] = inp.config.time_offset_sigma
    if camera is not None and camera.estimate_extrinsics:
        out["extrinsics_sigma"] = camera.extrinsics_sigmas
    if camera is not None and camera.estimate_intrinsics:
        out["intrinsics_sigma"] = (camera.intrinsics_sigma_px, camera.distortion_sigma)
    if camera is not None and camera.estimate_readout:
        out["readout_sigma"] = camera.readout_sigma_ms * 1e-3
    return out


def run_msckf(inp: BackendInput) -> BackendOutput:
    """The ``msckf`` back-end: the EKF (covariance form) with ``inp.config`` (MsckfConfig);
    the time offset and the extrinsics in its state as the run's ``camera`` section asks.
    With the extrinsics estimated and ``extrinsics_two_pass``, the run is two passes
    (:func:`second_pass`)."""
    sigmas = calibration_sigmas(inp)
    if "extrinsics_sigma" not in sigmas or not inp.config.extrinsics_two_pass:
        return run_filter(inp, inp.config, **sigmas)
    first = run_filter(dataclasses.replace(inp, observer=None), inp.config, **sigmas)
    return second_pass(inp, sigmas, first)


def second_pass(inp: BackendInput, sigmas: dict, first: BackendOutput) -> BackendOutput:
    """The run again from the first pass's extrinsics, held (docs/camera_model.md "Extrinsics
    in two passes"). A filter cannot revise its past: while the extrinsics are uncertain (the
    first seconds, 1 deg / 2 cm) each camera update moves the body through them, and the drift
    it leaves stays (V1_01 replay: 2.7x the true calibration's ATE with the estimate 0.03 deg /
    2.8 mm off at the end). So the first pass estimates them over the whole recording and the
    second starts there, with the first pass's final covariance C1 on them as a considered
    (Schmidt) state: in every S, never corrected, C1 never reduced, so the data is not counted
    twice. The seed was solved at other extrinsics (the given or a warm-up's): its error follows
    theirs, so it is widened by J S J^T (its sensitivity J, the given prior S) where J is
    still in it, and carries no cross-covariance with the held extrinsics. The stats report
    the first pass's estimate (``passes`` 2)."""
    ext = first.stats.extrinsics
    C1 = np.array(ext["covariance"])
    camera = dataclasses.replace(inp.camera, T_B_C=np.array(ext["T_B_C"]))
    # a rig's other cameras move with the first (the filter holds them rigidly to it)
    move = camera.T_B_C @ np.linalg.inv(inp.camera.T_B_C)
    rig = tuple((dataclasses.replace(cam, T_B_C=move @ cam.T_B_C), tr) for cam, tr in inp.rig)
    seed = inp.seed
    J = seed.ext_jacobian
    if J is not None:
        S = np.diag(extrinsics_variances(*sigmas["extrinsics_sigma"]))
        seed = dataclasses.replace(seed.with_added(J @ S @ J.T), ext_jacobian=np.zeros((15, 6)))
    kw = {k: v for k, v in sigmas.items() if k != "extrinsics_sigma"}
    s1 = np.sqrt(np.diag(C1))
    out = run_filter(dataclasses.replace(inp, camera=camera, seed=seed, rig=rig), inp.config, **kw,
                     extrinsics_sigma=(float(s1[:3].max()), float(s1[3:].max())), extrinsics_held=C1)
    stats = dataclasses.replace(out.stats, extrinsics={**ext, "passes": 2})
    return dataclasses.replace(out, stats=stats)


def extrinsics_summary(f: Msckf, given: np.ndarray) -> dict:
    """The estimated T_B_C (row-major 4x4), its 1-sigma (rotation [deg], translation [m] per axis,
    body frame) and its change from the ``given`` calibration (angle [deg], distance [m])."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = f.R_BC, f.p_BC
    C = f.state.covariance()[f.EXT, f.EXT]
    ang = np.degrees(np.linalg.norm(so3_log(f.R_BC @ given[:3, :3].T)))
    out = {"T_B_C": T.tolist(), "sigma_rot_deg": np.degrees(np.sqrt(np.diag(C)[:3])).tolist(),
           "sigma_pos_m": np.sqrt(np.diag(C)[3:]).tolist(), "change_deg": float(ang),
           "change_m": float(np.linalg.norm(f.p_BC - given[:3, 3]))}
    if f.cfg.extrinsics_two_pass:  # the second pass's start (run_msckf): [dphi, dp_BC], rad and m
        out["covariance"] = C.tolist()
    return out


# The distortion coefficients' names, in CameraModel.coeffs' order (vigraph/camera.py).
COEFFICIENT_NAMES = {"radtan": ["k1", "k2", "p1", "p2", "k3"], "equidistant": ["k1", "k2", "k3", "k4"]}


def intrinsics_summary(f: Msckf, given: list) -> list[dict]:
    """Per camera of the rig (the first first): its estimated intrinsics [fx, fy, cx, cy,
    coeffs...] (``value``), their 1-sigma and the change from the ``given`` cameras'."""
    from ...camera import intrinsics_vector
    P = f.state.covariance()
    out = []
    for cam, g, (o, d) in zip(f.cams, given, f.INTR):
        v = intrinsics_vector(cam)
        names = COEFFICIENT_NAMES.get(cam.distortion, [])
        out.append({"names": ["fx", "fy", "cx", "cy"] + names[:d - 4], "value": v.tolist(),
                    "sigma": np.sqrt(np.diag(P)[o:o + d]).tolist(), "change": (v - intrinsics_vector(g)).tolist()})
    return out


class _ObservationBlocks:
    """Each frame's (ids, raw uv, undistorted z) for the filter, read and undistorted
    UNDISTORT_BLOCK_FRAMES frames at a time (tracks.in_frames): a call per frame cost 0.27 s
    more than one batch on 1200 frames, and a streamed source (frontends/track_stream) cannot
    give every frame at once; a block of 20 keeps the filter one block behind the tracker."""

    def __init__(self, tracks, camera, last_frame: int):
        self.tracks, self.camera, self.last = tracks, camera, last_frame
        self.first, self.bounds = 0, np.zeros(1, np.int64)
        self.ids = self.uv = self.z = None

    def at(self, fr: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(track ids, uv (k, 2), z (k, 2)) of frame ``fr`` (frames asked for in increasing order)."""
        k = fr - self.first
        if not 0 <= k < len(self.bounds) - 1:
            frames = np.arange(fr, min(fr + UNDISTORT_BLOCK_FRAMES, self.last + 1))
            self.ids, pos, self.uv = self.tracks.in_frames(frames)
            self.z = undistort_points(self.camera, self.uv)  # the triangulation's input, once per observation
            self.first, k = fr, 0
            self.bounds = np.searchsorted(pos, np.arange(len(frames) + 1))  # (stored order: by frame)
        a, b = self.bounds[k], self.bounds[k + 1]
        return self.ids[a:b], self.uv[a:b], self.z[a:b]


def _run(inp: BackendInput, cfg: MsckfConfig, state, time_offset_sigma, extrinsics_sigma,
         extrinsics_held, intrinsics_sigma=None, readout_sigma=None) -> BackendOutput:
    tracks, start_frame, last_frame = inp.tracks, inp.first_frame, inp.last_frame
    f = Msckf(inp.imu, inp.noise, inp.camera, inp.gravity, cfg, state, time_offset_sigma, extrinsics_sigma,
              extrinsics_held, tuple(cam for cam, _ in inp.rig), intrinsics_sigma, readout_sigma)
    f.start(inp.seed)
    rows, windows = [], []
    frames = range(start_frame, last_frame + 1)
    started = time.perf_counter()
    block = _ObservationBlocks(tracks, inp.camera, last_frame)
    rig_blocks = [_ObservationBlocks(tr, cam, last_frame) for cam, tr in inp.rig]  # on the first camera's frames
    for fr in inp.each(frames):
        ids, uv, z = block.at(fr)
        rig_obs = tuple(b.at(fr) for b in rig_blocks)
        if fr == start_frame:
            f.augment()
            f.observe(ids, uv, z, rig_obs)
        elif int(tracks.frame_t_ns[fr]) + int(round(f.td * 1e9)) > int(inp.imu.t_ns[-1]):
            break  # the estimated offset puts the last frames after the IMU's last sample
        else:
            f.process_frame(int(tracks.frame_t_ns[fr]), ids, uv, z, rig_obs)
        rows.append(f.state_row())
        inp.observe(fr, *rows[-1][:3])
        windows.append(f.clones.cid.copy())  # clone k is row k: one clone per frame from the first
    t, R, p, v, bg, ba, C = map(np.array, zip(*rows))
    t = t.astype(np.int64)
    for k in range(1, len(t)):  # capture times follow the offset's estimate: keep them increasing
        t[k] = max(t[k], t[k - 1] + 1)
    s = f.stats
    td = {}
    if f.td_sigma0 is not None:
        td = {"backend_correction": f.td, "backend_sigma": float(np.sqrt(f.state.covariance()[TD, TD]))}
    ext = extrinsics_summary(f, inp.camera.T_B_C) if f.EXT is not None else {}
    intr = intrinsics_summary(f, [inp.camera] + [cam for cam, _ in inp.rig]) if f.INTR else []
    P_end = f.state.covariance()
    readout = [{"camera": k, "value": f.cams[k].readout_s, "sigma": float(np.sqrt(P_end[col, col])),
                "change": f.cams[k].readout_s - ([inp.camera] + [c for c, _ in inp.rig])[k].readout_s}
               for col, k in f.RO]
    stats = MsckfStats(update_ms=tuple(s.update_ms), updates=s.updates, features_used=s.features_used,
                       features_rejected_chi2=s.features_rejected_chi2,
                       features_rejected_triangulation=s.features_rejected_triangulation,
                       zero_velocity_updates=s.zupts, filter_s=time.perf_counter() - started, time_offset_s=td,
                       extrinsics=ext, intrinsics=intr, readout=readout,
                       slam_features=s.slam_promoted, slam_updates=s.slam_updates,
                       slam_rejected_chi2=s.slam_rejected_chi2, camera_updates=s.features_used + s.slam_updates)
    status = {tid: "rejected" for tid in s.rejected_ids} | {tid: "used" for tid in s.used_ids}
    status |= {tid: "slam" for tid in s.slam_ids}
    return BackendOutput(Trajectory(t.astype(np.int64), p, R, v, bg, ba, C), np.array(frames)[:len(rows)], stats,
                         tuple(windows), status)
