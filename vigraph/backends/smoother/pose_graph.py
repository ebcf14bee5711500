"""A pose graph after a back-end (docs/loop_closure.md "A pose graph after the filter"): the
loops of vigraph.loops applied to an estimate that cannot take re-identified landmarks (the
filters, fixed-lag's window), the ov_secondary pattern.

One Pose3 node per row of the trajectory. Between consecutive rows a BetweenFactorPose3 holds
the estimate's own relative pose, with the noise of a random walk: sigma_rot = ROT_WALK sqrt(dt),
sigma_pos = POS_WALK sqrt(dt) (dt the rows' spacing; a visual-inertial odometry's drift is of
this order: 3 cm and 0.2 deg after 10 s). Each accepted loop is a BetweenFactorPose3 from the
matched row to the query row with T_match_query and its covariance under a Huber loss
(factors.loop_factor). The first row is held by a
prior (the gauge). Levenberg-Marquardt from the estimate; each row's velocity is turned with its
pose (v' = R' R^T v). The corrected trajectory carries no covariance: the pose graph's is not
the back-end's.
"""

from __future__ import annotations

import numpy as np

import gtsam

from .factors import loop_factor

# Random-walk densities of the odometry edges: rad/sqrt(s), m/sqrt(s).
ROT_WALK = 1e-3
POS_WALK = 1e-2
# The gauge prior's sigma on the first row (rad, m).
GAUGE_SIGMA = 1e-6


def corrected(traj, loops) -> tuple:
    """(the trajectory with the loops applied, {"error_before", "error_after", "iterations"});
    ``loops``: [(row of the query, row of the match, T_match_query 4x4, 6x6 covariance
    [rotation, translation])]."""
    from ...types import Trajectory
    n = len(traj)
    poses = [gtsam.Pose3(gtsam.Rot3(traj.R_W_B[i]), gtsam.Point3(*traj.p_W[i])) for i in range(n)]
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for i, P in enumerate(poses):
        values.insert(i, P)
    graph.add(gtsam.PriorFactorPose3(0, poses[0], gtsam.noiseModel.Isotropic.Sigma(6, GAUGE_SIGMA)))
    dt = np.diff(traj.t_ns) * 1e-9
    for i in range(n - 1):
        s = np.sqrt(max(dt[i], 1e-6))
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, ROT_WALK * s), np.full(3, POS_WALK * s)])
        graph.add(gtsam.BetweenFactorPose3(i, i + 1, poses[i].between(poses[i + 1]), noise))
    for q, m, T, cov in loops:
        graph.add(loop_factor(int(m), int(q), T, cov))
    before = graph.error(values)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams())
    out = opt.optimize()
    R = np.array([out.atPose3(i).rotation().matrix() for i in range(n)])
    p = np.array([out.atPose3(i).translation() for i in range(n)])
    v = None if traj.v_W is None else np.einsum("nij,nkj,nk->ni", R, traj.R_W_B, traj.v_W)
    fixed = Trajectory(traj.t_ns, p, R, v, traj.b_g, traj.b_a, None)
    return fixed, {"error_before": float(before), "error_after": float(graph.error(out)),
                   "iterations": int(opt.iterations())}
