"""A pose graph after a back-end (docs/loop_closure.md "A pose graph after the filter"): the
loops of vigraph.loops applied to an estimate that cannot take re-identified landmarks (the
filters, fixed-lag's window), the ov_secondary pattern.

One Pose3 node per row of the trajectory. Between consecutive rows a BetweenFactorPose3 holds
the estimate's own relative pose, with the noise of a random walk in the distance travelled (a
visual-inertial odometry drifts per metre, not per second) and a small one in time (standing
still, the yaw still drifts): per axis sigma^2 = ROT_WALK_M^2 d + ROT_WALK_S^2 dt for the
rotation, POS_WALK_M^2 d + POS_WALK_S^2 dt for the position (d the rows' distance, dt their
spacing). Each accepted loop is a BetweenFactorPose3 from the matched row to the query row with
T_match_query and LOOP_COV_SCALE times its covariance under a Huber loss (factors.loop_factor),
times n more for each of the n loops of one query (they share its image points, and so their
errors: covariance intersection with equal weights, the correlation being unknown).

Both weights are measured (docs/loop_closure.md "Weights of the pose graph"): the MSCKF's and
fixed-lag's relative-pose error over 10-30 s on the V1_03 and V2_02 replays and the 3-minute
circle is 3.4-4.6 mm and 0.06-0.07 deg per axis per sqrt(metre); the loops' errors against the
truth have a NEES of 39-65 (median 20-32) where 6 is expected: the PnP covariance counts the
KLT's errors as independent pixel noise and leaves out the estimate's own error near the match
(with the true poses in its place the NEES is still 14.6). The earlier weights, 1e-2 m and 1e-3
rad per sqrt(second) with the PnP covariance as it is, let two loops biased by one query's
features pull a good odometry off (the V1_03 replay's MSCKF 0.0108 -> 0.0166 m; 0.0131 m now). The first row is held by a
prior (the gauge). Levenberg-Marquardt from the estimate; each row's velocity is turned with its
pose (v' = R' R^T v). The corrected trajectory carries no covariance: the pose graph's is not
the back-end's.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

import gtsam

from .factors import loop_factor

# Random-walk densities of the odometry edges per axis: in distance rad/sqrt(m), m/sqrt(m)
# (measured, module docstring), in time rad/sqrt(s), m/sqrt(s).
ROT_WALK_M = 1e-3
POS_WALK_M = 4e-3
ROT_WALK_S = 2e-4
POS_WALK_S = 1e-3
# The loops' covariances in the pose graph: the PnP covariance's variance measured 4-7x too
# small (module docstring).
LOOP_COV_SCALE = 4.0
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
    dt = np.maximum(np.diff(traj.t_ns) * 1e-9, 1e-6)
    dd = np.linalg.norm(np.diff(traj.p_W, axis=0), axis=1)
    s_rot = np.sqrt(ROT_WALK_M ** 2 * dd + ROT_WALK_S ** 2 * dt)
    s_pos = np.sqrt(POS_WALK_M ** 2 * dd + POS_WALK_S ** 2 * dt)
    for i in range(n - 1):
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, s_rot[i]), np.full(3, s_pos[i])])
        graph.add(gtsam.BetweenFactorPose3(i, i + 1, poses[i].between(poses[i + 1]), noise))
    per_query = Counter(int(q) for q, _, _, _ in loops)
    for q, m, T, cov in loops:
        # the loops of one query share its image points and their errors: with the
        # correlation unknown, covariance intersection's equal weights (n times each covariance)
        scale = LOOP_COV_SCALE * per_query[int(q)]
        graph.add(loop_factor(int(m), int(q), T, scale * np.asarray(cov)))
    before = graph.error(values)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams())
    out = opt.optimize()
    R = np.array([out.atPose3(i).rotation().matrix() for i in range(n)])
    p = np.array([out.atPose3(i).translation() for i in range(n)])
    v = None if traj.v_W is None else np.einsum("nij,nkj,nk->ni", R, traj.R_W_B, traj.v_W)
    fixed = Trajectory(traj.t_ns, p, R, v, traj.b_g, traj.b_a, None)
    return fixed, {"error_before": float(before), "error_after": float(graph.error(out)),
                   "iterations": int(opt.iterations())}
