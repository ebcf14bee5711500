"""From the closed-form InitResult to the start state and its prior covariance (the gauge).

World W: z along -g_B0, yaw 0 and position 0 at the first frame of the initialisation window.
With roll r and pitch p of B0 (ZYX), R_W_B0 = Ry(p) Rx(r), so that R_W_B0 g_B0 = [0, 0, -|g|];
v_W = R_W_B0 v_B0. Prior covariances: tilt from the gravity-direction covariance of the closed
form, yaw and position tight (they are the gauge), velocity and biases from the InitResult.
Rotation covariances are of a body-frame (right) perturbation, as GTSAM's Pose3 and the MSCKF's
error state use.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import so3_exp, so3_log
from ..types import InitResult, NavState

# Blocks of Seed.cov_joint, the IMU error state [dtheta_W, b_g, v_W, b_a, p_W] (the MSCKF's).
JOINT_TH, JOINT_BG, JOINT_VEL, JOINT_BA, JOINT_POS = (slice(0, 3), slice(3, 6), slice(6, 9),
                                                      slice(9, 12), slice(12, 15))

# The gauge (yaw, position at the first frame) is fixed "tightly", not exactly: GTSAM needs a
# finite prior, and a rank-deficient information matrix helps no one.
GAUGE_YAW_SIGMA = 1e-4  # rad
GAUGE_POSITION_SIGMA = 1e-4  # m


@dataclass(frozen=True, eq=False)
class Seed:
    """The start state and its prior: cov_rot (3, 3) body-frame, cov_pos (3, 3) world,
    cov_vel (3, 3) world, cov_ba (3, 3), cov_bg (3, 3); and ``cov_joint`` (15, 15) the full
    covariance over [dtheta_W (world-frame attitude), b_g, v_W, b_a, p_W] with the closed form's
    correlations (velocity, tilt and accelerometer bias are strongly correlated over a short
    window: dropping the correlations makes the prior overconfident along the weak direction)."""

    state: NavState
    cov_rot: np.ndarray
    cov_pos: np.ndarray
    cov_vel: np.ndarray
    cov_ba: np.ndarray
    cov_bg: np.ndarray
    cov_joint: np.ndarray | None = None
    # d(error state [dtheta_W, b_g, v_W, b_a, p_W]) / d(extrinsics' error [dphi, dp_BC]), (15, 6):
    # how the closed form's answer moves with the camera-IMU extrinsics it was given
    # (pipeline.extrinsics_sensitivity); None when not measured
    ext_jacobian: np.ndarray | None = None

    def error_covariance(self) -> np.ndarray:
        """The covariance (15, 15) of the IMU error state [dtheta_W, b_g, v_W, b_a, p_W]:
        ``cov_joint`` where the closed form gave one (its correlations kept), else the separate
        blocks (the body-frame rotation covariance turned into the world frame)."""
        if self.cov_joint is not None:
            return self.cov_joint.copy()
        P = np.zeros((15, 15))
        R = self.state.R_W_B
        P[JOINT_TH, JOINT_TH] = R @ self.cov_rot @ R.T
        P[JOINT_BG, JOINT_BG], P[JOINT_VEL, JOINT_VEL] = self.cov_bg, self.cov_vel
        P[JOINT_BA, JOINT_BA], P[JOINT_POS, JOINT_POS] = self.cov_ba, self.cov_pos
        return P

    def with_extrinsics(self, rot_sigma: float, pos_sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """(P (15, 15), P_x (15, 6)): the error state's covariance and its cross-covariance with
        the extrinsics' error [dphi, dp_BC] (R_BC = Exp(dphi) R_BC_hat, p_BC = p_BC_hat + dp_BC;
        prior ``rot_sigma`` [rad], ``pos_sigma`` [m] per axis), for a back-end that estimates
        them. The closed form was solved with the extrinsics as given, so its error is
        e = e_own + J de with J = ``ext_jacobian``: P = P_own + J S J^T, P_x = J S
        (docs/camera_model.md). Without J, the looser :meth:`widened` and no correlation."""
        S = np.diag(extrinsics_variances(rot_sigma, pos_sigma))
        if self.ext_jacobian is None:
            return self.widened(rot_sigma).error_covariance(), np.zeros((15, 6))
        J = self.ext_jacobian
        return self.error_covariance() + J @ S @ J.T, J @ S

    def with_added(self, dP: np.ndarray) -> "Seed":
        """The seed with ``dP`` (15, 15, the error state's layout) more uncertainty, in its joint
        covariance and its separate blocks alike."""
        R = self.state.R_W_B
        joint = None if self.cov_joint is None else self.cov_joint + dP
        return replace(self, cov_joint=joint, cov_rot=self.cov_rot + R.T @ dP[JOINT_TH, JOINT_TH] @ R,
                       cov_vel=self.cov_vel + dP[JOINT_VEL, JOINT_VEL], cov_ba=self.cov_ba + dP[JOINT_BA, JOINT_BA],
                       cov_bg=self.cov_bg + dP[JOINT_BG, JOINT_BG], cov_pos=self.cov_pos + dP[JOINT_POS, JOINT_POS])

    def widened(self, rot_sigma: float) -> "Seed":
        """The seed with ``rot_sigma`` [rad] more attitude uncertainty per axis and the velocity's
        turn by it, |v| rot_sigma: what a closed form solved with the camera-IMU extrinsics as given
        carries when those are off by that much (its own covariance took them as exact); the
        back-ends that estimate the extrinsics start from it (docs/camera_model.md)."""
        d_rot = np.eye(3) * rot_sigma ** 2
        d_vel = np.eye(3) * (np.linalg.norm(self.state.v_W) * rot_sigma) ** 2
        joint = None
        if self.cov_joint is not None:
            joint = self.cov_joint.copy()
            joint[JOINT_TH, JOINT_TH] += d_rot  # isotropic: the same in the world frame
            joint[JOINT_VEL, JOINT_VEL] += d_vel
        return replace(self, cov_rot=self.cov_rot + d_rot, cov_vel=self.cov_vel + d_vel, cov_joint=joint)


def extrinsics_variances(rot_sigma: float, pos_sigma: float) -> np.ndarray:
    """(6,) the variances of the extrinsics' error [dphi, dp_BC] with these sigmas per axis."""
    return np.r_[np.full(3, rot_sigma ** 2), np.full(3, pos_sigma ** 2)]


def error_state(a: NavState, b: NavState) -> np.ndarray:
    """b - a in the error state [dtheta_W, b_g, v_W, b_a, p_W] (15,): R_b = Exp(dtheta_W) R_a."""
    return np.r_[so3_log(b.R_W_B @ a.R_W_B.T), b.b_g - a.b_g, b.v_W - a.v_W, b.b_a - a.b_a, b.p_W - a.p_W]


def without_yaw(J: np.ndarray, v_W: np.ndarray) -> np.ndarray:
    """J (15, k) over the error state with its world-yaw part removed: each seed sets its world's
    yaw to 0, so two seeds differ by a turn of the world about z (dtheta_z = psi, dv = psi e_z x v)
    that is the gauge, not an error; near a vertical body axis a small tilt moves it a lot."""
    u = np.zeros(15)
    u[2] = 1.0
    u[JOINT_VEL] = np.cross([0.0, 0.0, 1.0], v_W)
    return J - np.outer(u, J[2])


def world_from_gravity(g_B0: np.ndarray) -> np.ndarray:
    """R_W_B0 (3, 3) with yaw 0 and R_W_B0 g_B0 = [0, 0, -|g|] (g_B0 (3,) in B0 [m/s^2])."""
    g = np.asarray(g_B0, float)
    roll = np.arctan2(-g[1], -g[2])
    pitch = np.arctan2(g[0], np.hypot(g[1], g[2]))
    return so3_exp([0.0, pitch, 0.0]) @ so3_exp([roll, 0.0, 0.0])


def _joint_covariance(init: InitResult, R0: np.ndarray) -> np.ndarray:
    """Cov over [dtheta_W, b_g, v_W, b_a, p_W] from the closed form's joint covariance over
    [v_B0, g_B0, b_a, b_g]. With yaw held (the gauge), a gravity error dg in B0 is the world
    tilt [g_W]x dtheta = R0 dg, i.e. dtheta = (-(R0 dg)_y, (R0 dg)_x, 0) / |g|; and
    v_W = Exp(dtheta) R0 v_B0 gives dv_W = R0 dv_B0 - [v_W]x dtheta."""
    from ..geometry import skew
    G = np.linalg.norm(init.g_B0)
    Tg = np.zeros((3, 3))
    Tg[0] = -R0[1] / G
    Tg[1] = R0[0] / G
    v_W = R0 @ init.v_B0
    J = np.zeros((12, 12))  # rows [th, bg, v, ba]; columns [v_B0, g_B0, b_a, b_g]
    J[0:3, 3:6] = Tg
    J[3:6, 9:12] = np.eye(3)
    J[6:9, 0:3] = R0
    J[6:9, 3:6] = -skew(v_W) @ Tg
    J[9:12, 6:9] = np.eye(3)
    out = np.zeros((15, 15))
    out[:12, :12] = J @ init.cov_state @ J.T
    out[2, 2] += GAUGE_YAW_SIGMA ** 2
    out[12:15, 12:15] = np.eye(3) * GAUGE_POSITION_SIGMA ** 2
    return 0.5 * (out + out.T)


def seed_from_init(init: InitResult) -> Seed:
    """The start state at the initialisation window's first frame (module docstring: world
    frame from gravity with yaw 0, position 0) and its prior covariances from the closed form."""
    R = world_from_gravity(init.g_B0)
    G = np.linalg.norm(init.g_B0)
    P = np.eye(3) - np.outer(init.g_B0, init.g_B0) / G ** 2
    sig_tilt2 = max(np.trace(P @ init.cov_g @ P) / 2, 1e-12) / G ** 2
    cov_rot_W = np.diag([sig_tilt2, sig_tilt2, GAUGE_YAW_SIGMA ** 2])
    state = NavState(init.t0_ns, R, np.zeros(3), R @ init.v_B0, init.b_g, init.b_a)
    joint = _joint_covariance(init, R) if np.all(np.isfinite(init.cov_state)) else None
    return Seed(state, R.T @ cov_rot_W @ R, np.eye(3) * GAUGE_POSITION_SIGMA ** 2,
                R @ init.cov[0:3, 0:3] @ R.T, init.cov[5:8, 5:8], init.cov[8:11, 8:11], joint)


def naive_seed(t0_ns: int, R_W_B: np.ndarray | None = None) -> Seed:
    """A seed that knows nothing of the closed form (to measure what its seeding buys): at
    ``t0_ns``, rotation ``R_W_B`` (identity by default), zero velocity and biases, loose priors
    (0.1 rad tilt, 1 m/s, 0.1 m/s^2, 0.01 rad/s). GTSAM's ImuFactor examples put their prior on
    the TRUE first pose and velocity, which a real run does not have."""
    R = np.eye(3) if R_W_B is None else R_W_B
    state = NavState(t0_ns, R, np.zeros(3), np.zeros(3))
    return Seed(state, np.diag([0.1, 0.1, GAUGE_YAW_SIGMA]) ** 2, np.eye(3) * GAUGE_POSITION_SIGMA ** 2,
                np.eye(3) * 1.0, np.eye(3) * 0.1 ** 2, np.eye(3) * 0.01 ** 2)
