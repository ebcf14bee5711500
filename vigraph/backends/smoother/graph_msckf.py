"""The MSCKF as a factor graph: linear factors, landmarks and old states marginalised, nothing
ever relinearised (docs/graph_msckf.md has the derivation).

Two factor sources, one window (info_window.InfoWindow, square-root information):

* ``factors: msckf`` - the EKF's own models on every frame (GraphMsckfModel): the
  propagation factor ||dx_k+1 - Phi dx_k||^2_(Q_d^-1), the seed as a prior, and per feature the
  stacked observations ||H_X dx + H_f dp_f - r||^2 / s^2 with the landmark eliminated (QR: the
  square root of the Schur complement). Started from the same InitResult and linearised at the same points as
  vigraph.backends.msckf, it gives the EKF's estimates and covariances (tests/test_graph_msckf.py).
* ``factors: smoother`` - the smoother's graph used as a filter (run_graph_msckf): the same
  keyframes, priors, CombinedImuFactor and smart projection factors as vigraph's iSAM2 and
  fixed-lag smoothers, each linearised once at the current estimate; a smart factor's
  linearisation IS the Schur complement of its landmark; a keyframe's velocity and bias are
  marginalised when the next keyframe's IMU factor is in, its pose when it leaves the window.
"""

from __future__ import annotations

import time

import numpy as np

from ...config import GraphMsckfConfig, MsckfConfig, SmootherConfig
from ...errors import VigraphError
from ...geometry import skew
from ...types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from ..msckf.filter import Clone, Msckf, imu_at_rest, tracks_at_rest
from ..msckf.propagation import BA, BG, N_IMU, POS, TH, VEL
from ..seed import Seed
from .info_window import InfoWindow, information_sqrt

POSE_ROWS = np.r_[0:3, 12:15]     # [dtheta, dp] in the IMU error state
REST_ROWS = np.r_[3:12]           # [db_g, dv, db_a]


class GraphMsckfModel(Msckf):
    """The MSCKF's schedule and models (propagation, augmentation, triggers, gate, ZUPT) on a
    factor-graph window (square-root information) instead of the covariance matrix.

    Variables: ("x", k) the IMU error state at the newest frame (15), ("c", cid) each older
    camera clone (6). The newest clone is the EKF's deterministic copy c = J x_pose of the IMU
    pose: it is no variable of its own until the next propagation, when the change of variables
    dx_pose = J^-1 dc turns the IMU pose into it; until then a factor on it acts on the IMU state
    through J. The covariance the EKF's gate and outputs read (``P``) is the window's L^-1 mapped
    to the EKF's layout.
    """

    def _start_covariance(self, P0: np.ndarray):
        self.win = InfoWindow()
        self._k = 0
        self.win.add_variable(("x", 0), N_IMU)
        Lp = np.linalg.cholesky(0.5 * (P0 + P0.T))  # the seed as a prior ||Lp^-1 dx||^2
        self.win.add_jacobian([("x", 0)], np.linalg.inv(Lp), np.zeros(N_IMU))
        self._tied = None       # cid of the clone that is still a function of the IMU pose
        self._J = None          # its d(clone)/d(IMU error) (6, 15)

    # -- the EKF-layout covariance ------------------------------------------------------------
    def _map(self) -> np.ndarray:
        """M with dx_EKF = M dx_window (EKF layout: IMU 15, then 6 per clone)."""
        n_w = self.win.n
        M = np.zeros((self.dim, n_w))
        M[:N_IMU] = self._rows(("x", self._k), n_w)
        for k, c in enumerate(self.clones):
            o = N_IMU + 6 * k
            if c.cid == self._tied:
                M[o:o + 6] = self._J @ M[:N_IMU]
            else:
                M[o:o + 6] = self._rows(("c", c.cid), n_w)
        return M

    def _rows(self, key, n_w) -> np.ndarray:
        idx = self.win.index([key])
        E = np.zeros((len(idx), n_w))
        E[np.arange(len(idx)), idx] = 1.0
        return E

    @property
    def P(self) -> np.ndarray:
        M = self._map()
        return M @ self.win.covariance() @ M.T

    # -- propagation and augmentation ----------------------------------------------------------
    def propagate(self, t1: int):
        R, v, p, Phi, Qd = self.prop.step(self.R, self.v, self.p, self.b_g, self.b_a, self.t, t1,
                                          fe=self.fe if self.cfg.fej else None)
        k, w = self._k, self.win
        xk, xn = ("x", k), ("x", k + 1)
        T = np.eye(N_IMU)
        prev = [xk]
        if self._tied is not None:
            # the tied clone becomes a variable: dx_k = T [dc; d(b_g, v, b_a)]
            Jp = self._J[:, POSE_ROWS]
            T = np.zeros((N_IMU, N_IMU))
            T[np.ix_(POSE_ROWS, np.arange(6))] = np.linalg.inv(Jp)
            T[np.ix_(REST_ROWS, np.arange(6, 15))] = np.eye(9)
            w.substitute(xk, T, [("c", self._tied), ("r", k)], [6, 9])
            prev = [("c", self._tied), ("r", k)]
            self._tied = None
        w.add_variable(xn, N_IMU)
        # ||dx_n - Phi dx_k||^2 over Q_d: whitened by Q_d's Cholesky factor
        Lq = np.linalg.cholesky(0.5 * (Qd + Qd.T))
        w.add_jacobian(prev + [xn], np.linalg.solve(Lq, np.hstack([-Phi @ T, np.eye(N_IMU)])),
                       np.zeros(N_IMU))
        w.marginalize([key for key in prev if key[0] != "c"])
        self._k = k + 1
        self.R, self.v, self.p, self.t = R, v, p, t1
        self.fe = (v.copy(), p.copy())

    def augment(self, frame: int):
        R_WC = self.R @ self.R_BC
        p_WC = self.p + self.R @ self.p_BC
        J = np.zeros((6, N_IMU))
        J[0:3, TH] = np.eye(3)
        J[3:6, TH] = -skew(self.R @ self.p_BC)
        J[3:6, POS] = np.eye(3)
        if self._tied is not None:
            raise RuntimeError("two clones tied to one IMU state")
        self._tied, self._J = self._next_cid, J
        self.clones.append(Clone(self._next_cid, frame, R_WC, p_WC, R_WC.copy(), p_WC.copy()))
        self._next_cid += 1

    def _drop_clone_states(self, positions: list[int]):
        gone = [self.clones[k].cid for k in positions]
        if self._tied in gone:  # a function of the IMU state: nothing to marginalise
            self._tied = None
        self.win.marginalize([("c", cid) for cid in gone])

    # -- updates: add the linear factor, solve, move the estimate -------------------------------
    def _kalman(self, H: np.ndarray, r: np.ndarray, cols: np.ndarray | None = None,
                sigma: float | None = None):
        """A linear measurement H dx_EKF = r (noise sigma) as a factor on the window, then the
        window's solution applied to the state (the EKF's correction)."""
        He = np.zeros((len(r), self.dim))
        if cols is None:
            He[:] = H
        else:
            He[:, cols] = H
        M = self._map()
        self.win.add_jacobian(list(self.win.keys), He @ M, r, self.sigma if sigma is None else sigma)
        self._apply(self.win.solve(), M)

    def _vision_update(self, r, Hc, Hf, r0, W, cl, mask):
        """Each gated feature's observations ||H_X dx + H_f dp_f - r||^2 / s^2 with its landmark
        eliminated: QR with the landmark's 3 columns first (GTSAM's elimination of a landmark;
        the rows left are the Schur complement's square root - and the MSCKF's A^T [H_X r],
        eq. 25-26, since A spans the left null space of H_f)."""
        M = self._map()
        rows, rhs = [], []
        s = self.sigma
        for t_i in range(len(cl)):
            obs = np.flatnonzero(mask[t_i])
            Hx = np.zeros((2 * len(obs), self.dim))
            for j, m in enumerate(obs):
                o = N_IMU + 6 * cl[t_i, m]
                Hx[2 * j:2 * j + 2, o:o + 6] = Hc[t_i, m]
            Rq = np.linalg.qr(np.column_stack([Hf[t_i, obs].reshape(-1, 3), Hx @ M,
                                               r[t_i, obs].reshape(-1)]) / s, mode="r")
            rows.append(Rq[3:, 3:-1])
            rhs.append(Rq[3:, -1])
        self.win.add_jacobian(list(self.win.keys), np.vstack(rows), np.concatenate(rhs))
        self._apply(self.win.solve(), M)

    def _apply(self, delta: dict, M: np.ndarray):
        d = np.concatenate([delta[k] for k in self.win.keys])
        self._correct(M @ d)


def run_graph_msckf_model(imu: ImuSamples, noise: ImuNoise, camera: CameraModel, tracks: FeatureTracks,
                          seed: Seed, start_frame: int, last_frame: int, gravity: float,
                          cfg: MsckfConfig, progress=None) -> tuple[Trajectory, dict]:
    """``factors: msckf``: the EKF's run loop with the factor-graph window."""
    from ..msckf.filter import run_msckf
    return run_msckf(imu, noise, camera, tracks, seed, start_frame, last_frame, gravity, cfg, progress,
                     cls=GraphMsckfModel)


# -- the smoother's factors used as a filter ------------------------------------------------------

def joint_prior(seed: Seed, keys) -> tuple:
    """The seed's JOINT covariance (the closed form's correlations of velocity, tilt and
    biases, as the MSCKF starts from) as a linear prior on (pose, velocity, bias) in GTSAM's
    tangent spaces: Pose3 [body rotation, body translation], world velocity, bias [b_a, b_g].
    Separate priors (the smoother's) drop the correlations and made this filter overconfident:
    linearised once, it never recovered (V2_01's replay: 0.7% of the distance, NEES 333)."""
    R = seed.state.R_W_B
    T = np.zeros((15, 15))            # EKF error [th_W, b_g, v, b_a, p_W] -> GTSAM tangent
    T[0:3, TH] = R.T
    T[3:6, POS] = R.T
    T[6:9, VEL] = np.eye(3)
    T[9:12, BA] = np.eye(3)
    T[12:15, BG] = np.eye(3)
    C = T @ seed.cov_joint @ T.T
    L = np.linalg.cholesky(0.5 * (C + C.T))
    return list(keys), np.linalg.inv(L), np.zeros(15)


def run_graph_msckf(imu: ImuSamples, noise: ImuNoise, camera: CameraModel, tracks: FeatureTracks,
                    seed: Seed, start_frame: int, last_frame: int, gravity: float,
                    cfg: SmootherConfig, gcfg: GraphMsckfConfig, progress=None):
    """``factors: smoother``: per keyframe j (the smoother's keyframes), the CombinedImuFactor
    from j-1 (at the first, the seed's joint prior), linearised at the prediction; velocity and bias of
    j-1 marginalised; tracks that ended, and those seen by the oldest pose when the window of
    ``gcfg.window`` poses is full, as smart factors linearised at the current estimate (their
    landmark eliminated by the Schur complement); the window solved once (one Gauss-Newton step of
    the linear factors = the Kalman update); the oldest pose marginalised when the window is
    exceeded. Returns (SmootherOutput-like trajectory, stats)."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    from . import _per_frame
    from .factors import bias as make_bias, pose as make_pose
    from .runner import Smoother, select_keyframes, world_covariance

    if gcfg.window < max(2, cfg.min_observations):
        raise VigraphError(f"graph_msckf.window {gcfg.window} must be at least smoother.min_observations "
                           f"({cfg.min_observations}): a track needs that many poses in the window")
    sm = Smoother(imu, noise, camera, tracks, gravity, cfg)
    t = tracks.frame_t_ns
    kfs = select_keyframes(tracks, start_frame, last_frame, cfg)
    win = InfoWindow()
    values = gtsam.Values()
    nav = gtsam.NavState(make_pose(seed.state.R_W_B, seed.state.p_W), seed.state.v_W)
    b = make_bias(seed.state.b_a, seed.state.b_g)
    obs: dict[int, list] = {}
    poses: list[int] = []          # keyframes whose pose is in the window, oldest first
    est, covs, update_ms = {}, {}, []
    n_smart = n_degenerate = n_zupt = 0
    it = range(len(kfs)) if progress is None else progress(range(len(kfs)))

    def linearised(factor):
        """(keys, A, b) of the factor linearised at the current values (whitened), None if
        degenerate. IMU factors and priors linearise to Jacobian factors; smart factors to
        Hessian factors (the Schur complement of the landmark), square-rooted here."""
        gf = factor.linearize(values)
        keys = [k for k in gf.keys()]
        if isinstance(gf, gtsam.JacobianFactor):
            Ab = gf.augmentedJacobian()
            return keys, Ab[:, :-1], Ab[:, -1]
        Ab = gf.augmentedInformation()
        if not np.any(Ab[:-1, :-1]):
            return None  # a degenerate smart factor (ZERO_ON_DEGENERACY)
        return (keys, *information_sqrt(Ab[:-1, :-1], Ab[:-1, -1]))

    for j in it:
        started = time.perf_counter()
        f = int(kfs[j])
        graph = gtsam.NonlinearFactorGraph()
        if j == 0 and seed.cov_joint is None:
            sm._priors(graph, 0, seed, nav, b)
        elif j > 0:
            pim = sm.stream.preintegrate(int(t[kfs[j - 1]]), int(t[f]), b)
            graph.add(gtsam.CombinedImuFactor(X(j - 1), V(j - 1), X(j), V(j), B(j - 1), B(j), pim))
            nav = pim.predict(nav, b)
        values.insert(X(j), nav.pose())
        values.insert(V(j), nav.velocity())
        values.insert(B(j), b)
        for key, dim in ((X(j), 6), (V(j), 3), (B(j), 6)):
            win.add_variable(key, dim)
        ids, uv = tracks.at_frame(f)
        z = sm.proj.pixels(uv) if len(uv) else uv
        if gcfg.zupt and j > 0 and len(ids) >= 10 and imu_at_rest(
                imu, int(t[kfs[j - 1]]), int(t[f]), b.gyroscope(), b.accelerometer(), gravity) and \
                tracks_at_rest({tid: o[-1][1] for tid, o in obs.items() if o[-1][0] == j - 1}, ids, z,
                               gcfg.zupt_disparity_px):
            graph.add(gtsam.PriorFactorVector(V(j), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, gcfg.zupt_sigma)))
            n_zupt += 1
        factors = [linearised(graph.at(k)) for k in range(graph.size())]
        if j == 0 and seed.cov_joint is not None:
            factors.append(joint_prior(seed, [X(0), V(0), B(0)]))
        poses.append(j)
        for tid, zz in zip(ids.tolist(), z):
            obs.setdefault(tid, []).append((j, zz))
        seen = set(ids.tolist())
        leaving = poses[0] if len(poses) > gcfg.window else None
        use = [tid for tid, o in obs.items() if tid not in seen or (leaving is not None and o[0][0] == leaving)]
        for tid in use:
            o = obs.pop(tid)
            if len(o) >= cfg.min_observations:
                n_smart += 1
                lin = linearised(sm.proj.factor([(X(k), p) for k, p in o]))
                if lin is None:
                    n_degenerate += 1
                else:
                    factors.append(lin)
        win.add_jacobians(factors)  # one re-triangularisation per keyframe

        delta = win.solve()
        vv = gtsam.VectorValues()
        for key, d in delta.items():
            vv.insert(key, d)
        values = values.retract(vv)
        nav = gtsam.NavState(values.atPose3(X(j)), values.atVector(V(j)))
        b = values.atConstantBias(B(j))
        est[j] = (nav, b)
        if cfg.covariances:
            C = win.covariance([X(j), V(j), B(j)])[:9, :9]  # the trailing block: cheap
            covs[j] = world_covariance(C, nav.pose().rotation().matrix())
        # the previous keyframe's velocity and bias, and the pose leaving the window, go now
        # that this keyframe's factors (the IMU factor involves them) are in and solved
        gone = [V(j - 1), B(j - 1)] if j > 0 else []
        if leaving is not None:
            gone.append(X(leaving))
            poses.pop(0)
        win.marginalize(gone)
        update_ms.append((time.perf_counter() - started) * 1e3)
    traj = _per_frame(sm, tracks, kfs, est, covs)
    stats = {"keyframes": int(len(kfs)), "smart_factors": n_smart, "degenerate_factors": n_degenerate,
             "window": gcfg.window, "factors": "smoother", "zero_velocity_updates": n_zupt,
             "update_ms": update_ms, "failures_recovered": 0}
    return traj, stats
