"""From the closed-form InitResult to the start state and its prior covariance (the gauge).

World W: z along -g_B0, yaw 0 and position 0 at the first frame of the initialisation window.
With roll r and pitch p of B0 (ZYX), R_W_B0 = Ry(p) Rx(r), so that R_W_B0 g_B0 = [0, 0, -|g|];
v_W = R_W_B0 v_B0. Prior covariances: tilt from the gravity-direction covariance of the closed
form, yaw and position tight (they are the gauge), velocity and biases from the InitResult.
Rotation covariances are of a body-frame (right) perturbation, as GTSAM's Pose3 and the MSCKF's
error state use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import so3_exp
from ..types import InitResult, NavState

# The gauge (yaw, position at the first frame) is fixed "tightly", not exactly: GTSAM needs a
# finite prior, and a rank-deficient information matrix helps no one.
GAUGE_YAW_SIGMA = 1e-4  # rad
GAUGE_POSITION_SIGMA = 1e-4  # m


@dataclass(frozen=True, eq=False)
class Seed:
    """The start state and its prior: cov_rot (3, 3) body-frame, cov_pos (3, 3) world,
    cov_vel (3, 3) world, cov_ba (3, 3), cov_bg (3, 3)."""

    state: NavState
    cov_rot: np.ndarray
    cov_pos: np.ndarray
    cov_vel: np.ndarray
    cov_ba: np.ndarray
    cov_bg: np.ndarray


def world_from_gravity(g_B0: np.ndarray) -> np.ndarray:
    """R_W_B0 with yaw 0 and R_W_B0 g_B0 = [0, 0, -|g|]."""
    g = np.asarray(g_B0, float)
    roll = np.arctan2(-g[1], -g[2])
    pitch = np.arctan2(g[0], np.hypot(g[1], g[2]))
    return so3_exp([0.0, pitch, 0.0]) @ so3_exp([roll, 0.0, 0.0])


def seed_from_init(init: InitResult) -> Seed:
    R = world_from_gravity(init.g_B0)
    G = np.linalg.norm(init.g_B0)
    P = np.eye(3) - np.outer(init.g_B0, init.g_B0) / G ** 2
    sig_tilt2 = max(np.trace(P @ init.cov_g @ P) / 2, 1e-12) / G ** 2
    cov_rot_W = np.diag([sig_tilt2, sig_tilt2, GAUGE_YAW_SIGMA ** 2])
    state = NavState(init.t0_ns, R, np.zeros(3), R @ init.v_B0, init.b_g, init.b_a)
    return Seed(state, R.T @ cov_rot_W @ R, np.eye(3) * GAUGE_POSITION_SIGMA ** 2,
                R @ init.cov[0:3, 0:3] @ R.T, init.cov[5:8, 5:8], init.cov[8:11, 8:11])


def naive_seed(t0_ns: int, R_W_B: np.ndarray | None = None) -> Seed:
    """What GTSAM's examples do: identity rotation, zero velocity and biases, loose priors."""
    R = np.eye(3) if R_W_B is None else R_W_B
    state = NavState(t0_ns, R, np.zeros(3), np.zeros(3))
    return Seed(state, np.diag([0.1, 0.1, GAUGE_YAW_SIGMA]) ** 2, np.eye(3) * GAUGE_POSITION_SIGMA ** 2,
                np.eye(3) * 1.0, np.eye(3) * 0.1 ** 2, np.eye(3) * 0.01 ** 2)
