"""Association and alignment of an estimated trajectory with ground truth.

Association: every estimate time within the ground truth's span (plus ``max_gap_ns`` of
tolerance at the ends) gets the ground truth interpolated there (linear position, slerp);
nothing matching is an error, and a seconds-versus-nanoseconds mix-up (spans ~1e9 apart) is
named as such.

Alignment (est -> gt), on all matched poses or the first ``n_first``:
- 'se3'   : rotation + translation (Umeyama 1991 without scale),
- 'sim3'  : + scale (Umeyama 1991),
- 'posyaw': translation + rotation about gravity (z) only, the 4-DoF gauge of VIO
            (yaw = atan2(sum (p x q)_z, sum p.q) over the centred xy coordinates),
- 'none'.
With n_first = 1 the alignment uses the first pose itself (its full pose for se3, its position
and yaw for posyaw), as rpg_trajectory_evaluation's first-frame alignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import EvalError
from ..geometry import interpolate_poses, so3_exp
from ..types import Trajectory

ALIGNMENTS = ("se3", "sim3", "posyaw", "none")
# Time spans this many orders of magnitude apart mean seconds were read as nanoseconds.
_UNIT_RATIO = 1e6


@dataclass(frozen=True)
class Alignment:
    """p_gt ~ s R p_est + t; R_gt ~ R R_est."""

    method: str
    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    def apply(self, traj: Trajectory) -> Trajectory:
        """The trajectory moved by the alignment: positions and velocities rotated (and scaled),
        orientations rotated, covariances transformed (body-frame rotation errors unchanged)."""
        p = self.s * traj.p_W @ self.R.T + self.t
        R = None if traj.R_W_B is None else self.R @ traj.R_W_B
        v = None if traj.v_W is None else self.s * traj.v_W @ self.R.T
        cov = None
        if traj.cov is not None:
            k = traj.cov.shape[1]
            T = np.eye(k)
            # rotation errors are body-frame (right perturbation): unchanged; position and
            # velocity rotate (and scale) with the world frame
            T[3:6, 3:6] = self.s * self.R
            if k == 9:
                T[6:9, 6:9] = self.s * self.R
            cov = T @ traj.cov @ T.T
        return Trajectory(traj.t_ns, p, R, v, traj.b_g, traj.b_a, cov)


def _unit_hint(est: Trajectory, gt: Trajectory) -> str:
    e, g = float(np.median(est.t_ns)), float(np.median(gt.t_ns))
    if e > 0 and g > 0:
        r = g / e
        if r > _UNIT_RATIO:
            return ("; the estimate's timestamps look like seconds read as nanoseconds "
                    "(about 1e9 times smaller than the ground truth's)")
        if r < 1 / _UNIT_RATIO:
            return ("; the ground truth's timestamps look like seconds read as nanoseconds "
                    "(about 1e9 times smaller than the estimate's)")
    return ""


def associate(est: Trajectory, gt: Trajectory, max_gap_ns: int = 20_000_000,
              min_matches: int = 2) -> tuple[Trajectory, Trajectory]:
    """(est restricted to the matched times, gt interpolated at those times)."""
    if len(gt) < 2:
        raise EvalError("ground truth needs at least 2 poses")
    lo, hi = gt.t_ns[0] - max_gap_ns, gt.t_ns[-1] + max_gap_ns
    m = (est.t_ns >= lo) & (est.t_ns <= hi)
    # ground-truth holes longer than the tolerance are not interpolated across
    j = np.clip(np.searchsorted(gt.t_ns, est.t_ns), 1, len(gt) - 1)
    gap = gt.t_ns[j] - gt.t_ns[j - 1]
    near = np.minimum(np.abs(est.t_ns - gt.t_ns[j - 1]), np.abs(gt.t_ns[j] - est.t_ns))
    m &= (gap <= 10 * max_gap_ns) | (near <= max_gap_ns)
    if m.sum() < min_matches:
        raise EvalError(
            f"only {int(m.sum())} of {len(est)} estimate poses fall inside the ground truth "
            f"({gt.t_ns[0] * 1e-9:.3f} to {gt.t_ns[-1] * 1e-9:.3f} s; estimate "
            f"{est.t_ns[0] * 1e-9:.3f} to {est.t_ns[-1] * 1e-9:.3f} s){_unit_hint(est, gt)}")
    e = est.select(m)
    tq = np.clip(e.t_ns, gt.t_ns[0], gt.t_ns[-1])
    if gt.R_W_B is not None:
        R, p = interpolate_poses(tq, gt.t_ns, gt.R_W_B, gt.p_W)
    else:
        R = None
        ts = (gt.t_ns - gt.t_ns[0]).astype(float)
        p = np.stack([np.interp((tq - gt.t_ns[0]).astype(float), ts, gt.p_W[:, k]) for k in range(3)], 1)
    def lin(a):
        if a is None:
            return None
        ts = (gt.t_ns - gt.t_ns[0]).astype(float)
        return np.stack([np.interp((tq - gt.t_ns[0]).astype(float), ts, a[:, k]) for k in range(3)], 1)
    return e, Trajectory(e.t_ns, p, R, lin(gt.v_W), lin(gt.b_g), lin(gt.b_a))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """R, t, s minimising sum |dst - (s R src + t)|^2 (Umeyama 1991). src, dst (N, 3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    C = b.T @ a / len(src)
    U, D, Vt = np.linalg.svd(C)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = 1.0
    if with_scale:
        var = np.mean(np.sum(a * a, axis=1))
        if var <= 0:
            raise EvalError("Sim3 alignment of a trajectory that does not move")
        s = float(np.trace(np.diag(D) @ S) / var)
    return R, mu_d - s * R @ mu_s, s


def _yaw(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def align(est: Trajectory, gt: Trajectory, method: str = "posyaw", n_first: int | None = None) -> Alignment:
    """The alignment of associated trajectories (same times), see the module docstring."""
    if method not in ALIGNMENTS:
        raise EvalError(f"unknown alignment {method!r} (one of {', '.join(ALIGNMENTS)})")
    if method == "none":
        return Alignment("none", np.eye(3), np.zeros(3))
    n = len(est) if not n_first or n_first <= 0 else min(n_first, len(est))
    P, Q = est.p_W[:n], gt.p_W[:n]
    if n == 1:
        if method == "sim3":
            raise EvalError("Sim3 alignment needs more than one pose")
        if est.R_W_B is None or gt.R_W_B is None:
            raise EvalError("first-frame alignment needs orientations")
        dR = gt.R_W_B[0] @ est.R_W_B[0].T
        if method == "posyaw":
            dR = so3_exp(np.array([0, 0, _yaw(dR)]))
        return Alignment(method, dR, Q[0] - dR @ P[0])
    if method in ("se3", "sim3"):
        R, t, s = umeyama(P, Q, method == "sim3")
        return Alignment(method, R, t, s)
    # posyaw: yaw about z from the centred xy coordinates, then the translation
    a, b = P - P.mean(0), Q - Q.mean(0)
    yaw = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    R = so3_exp(np.array([0.0, 0.0, yaw]))
    return Alignment("posyaw", R, Q.mean(0) - R @ P.mean(0))
