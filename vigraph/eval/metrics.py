"""Trajectory metrics: ATE, RPE, drift, scale, roll/pitch, NEES (numpy/scipy only).

All functions take ASSOCIATED trajectories (same timestamps, see align.associate).

- ATE: per-pose |p_est - p_gt| after alignment; RMSE, mean, median, max, std; rotation error
  angle(R_gt^T R_est) in degrees.
- RPE, two pair selections:
  * by frames (i, i + delta), exactly evo's definition, and
  * by distance, rpg_trajectory_evaluation's: for each start i the end j whose ground-truth
    distance from the start is closest to d_i + L (within 0.2 L). The error is
    E = (T_gt_i^-1 T_gt_j)^-1 (T_est_i^-1 T_est_j); translation |t_E| [m] and in % of L,
    rotation angle(E) [deg] and deg/m.
  Lengths: 10-50% of the path length (rpg) or fixed (EuRoC's 7-35 m).
- NEES: e^T P^-1 e per pose for position (P = cov[3:6, 3:6]) and orientation
  (e = log(R_est^T R_gt), body-frame, P = cov[0:3, 0:3]), with chi-square bounds.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from ..geometry import so3_log
from ..types import Trajectory

RPG_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)
EUROC_LENGTHS = (7.0, 14.0, 21.0, 28.0, 35.0)
# rpg's tolerance on the sub-trajectory length, as a fraction of it
RPG_MAX_DIST_DIFF = 0.2


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"rmse": float("nan"), "mean": float("nan"), "median": float("nan"),
                "max": float("nan"), "std": float("nan"), "n": 0}
    return {"rmse": float(np.sqrt(np.mean(x ** 2))), "mean": float(np.mean(x)),
            "median": float(np.median(x)), "max": float(np.max(x)), "std": float(np.std(x)),
            "n": int(x.size)}


def rotation_angles_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of R_a^T R_b per pose [deg]."""
    return np.degrees(np.linalg.norm(so3_log(np.swapaxes(R_a, -1, -2) @ R_b), axis=-1))


def ate(est: Trajectory, gt: Trajectory) -> dict:
    """Absolute errors of an aligned estimate: translation [m] and rotation [deg] statistics."""
    e = np.linalg.norm(est.p_W - gt.p_W, axis=1)
    out = {"translation": _stats(e)}
    if est.R_W_B is not None and gt.R_W_B is not None:
        out["rotation_deg"] = _stats(rotation_angles_deg(gt.R_W_B, est.R_W_B))
    return out


def _T(R, p):
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1
    return T


def rpe_pairs_frames(n: int, delta: int) -> np.ndarray:
    """(i, i + delta) for every i (evo's pairs for delta in frames)."""
    i = np.arange(max(n - delta, 0))
    return np.stack([i, i + delta], 1)


def path_distances(p: np.ndarray) -> np.ndarray:
    """Distance travelled from the start at every pose [m]."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def rpe_pairs_length(p_gt: np.ndarray, length: float,
                     max_dist_diff: float | None = None) -> np.ndarray:
    """rpg's comparison indices: for each start i, the j >= i whose distance from the start is
    closest to d_i + length, if within max_dist_diff (default 0.2 length)."""
    if max_dist_diff is None:
        max_dist_diff = RPG_MAX_DIST_DIFF * length
    d = path_distances(p_gt)
    pairs = []
    for i in range(len(d)):
        target = d[i] + length
        # distances are non-decreasing: the closest is at the insertion point or just before
        j = int(np.searchsorted(d, target))
        best, err = -1, max_dist_diff
        for c in (j - 1, j, j + 1):
            if i <= c < len(d) and abs(d[c] - target) < err:
                best, err = c, abs(d[c] - target)
        if best != -1:
            pairs.append((i, best))
    return np.array(pairs, dtype=int).reshape(-1, 2)


def relative_errors(est: Trajectory, gt: Trajectory, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation error [m] (K,), rotation error [deg] (K,)) of the relative poses."""
    if len(pairs) == 0:
        return np.zeros(0), np.zeros(0)
    Te = _T(est.R_W_B, est.p_W)
    Tg = _T(gt.R_W_B, gt.p_W)
    i, j = pairs[:, 0], pairs[:, 1]
    rel_e = np.linalg.inv(Te[i]) @ Te[j]
    rel_g = np.linalg.inv(Tg[i]) @ Tg[j]
    E = np.linalg.inv(rel_g) @ rel_e
    return np.linalg.norm(E[:, :3, 3], axis=1), np.degrees(np.linalg.norm(so3_log(E[:, :3, :3]), axis=1))


def rpe_frames(est: Trajectory, gt: Trajectory, delta: int = 1) -> dict:
    """Relative pose error over pairs ``delta`` frames apart (evo's frame pairs): translation [m]
    and rotation [deg] statistics."""
    t, r = relative_errors(est, gt, rpe_pairs_frames(len(est), delta))
    return {"delta_frames": delta, "translation": _stats(t), "rotation_deg": _stats(r)}


def rpe_lengths(est: Trajectory, gt: Trajectory, lengths=None) -> list[dict]:
    """rpg-style RPE for each sub-trajectory length (default 10-50% of the path length)."""
    if lengths is None:
        total = path_distances(gt.p_W)[-1]
        lengths = [round(f * total, 3) for f in RPG_FRACTIONS]
    out = []
    for L in lengths:
        if L <= 0:
            continue
        t, r = relative_errors(est, gt, rpe_pairs_length(gt.p_W, L))
        out.append({"length_m": float(L), "pairs": int(len(t)), "translation": _stats(t),
                    "translation_pct": _stats(100 * t / L), "rotation_deg": _stats(r),
                    "rotation_deg_per_m": _stats(r / L), "errors_m": t.tolist()})
    return out


def yaw_of(R: np.ndarray) -> np.ndarray:
    """Yaw [rad] (rotation about world z, ZYX) of rotation matrices (..., 3, 3)."""
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def drift_and_tilt(est: Trajectory, gt: Trajectory) -> dict:
    """Yaw drift [deg/m] (slope of the yaw error against distance travelled), yaw error at
    the end, and roll/pitch (tilt) error: the angle between the body-frame gravity directions
    R_est^T e_z and R_gt^T e_z [deg]."""
    dR = est.R_W_B @ np.swapaxes(gt.R_W_B, 1, 2)  # world-frame rotation error
    yaw_err = np.degrees(np.unwrap(yaw_of(dR)))
    d = path_distances(gt.p_W)
    slope = float(np.polyfit(d, yaw_err, 1)[0]) if d[-1] > 0 and len(d) > 1 else float("nan")
    ze = est.R_W_B[:, 2, :]  # R^T e_z = third row of R
    zg = gt.R_W_B[:, 2, :]
    tilt = np.degrees(np.arccos(np.clip(np.sum(ze * zg, axis=1), -1, 1)))
    return {"yaw_drift_deg_per_m": slope, "yaw_error_end_deg": float(yaw_err[-1] - yaw_err[0]),
            "tilt_error_deg": _stats(tilt)}


def nees(est: Trajectory, gt: Trajectory) -> dict | None:
    """Per-pose NEES of position and orientation (3 dof each) where covariances exist (NaN for
    the poses without one)."""
    if est.cov is None or not est.has_cov.any():
        return None
    ok = est.has_cov

    def nees_of(e, P):
        out = np.full(len(est), np.nan)
        out[ok] = np.einsum("ni,ni->n", e[ok], np.linalg.solve(P[ok], e[ok][:, :, None])[:, :, 0])
        return out
    out = {"position": nees_of(est.p_W - gt.p_W, est.cov[:, 3:6, 3:6])}
    if est.R_W_B is not None and gt.R_W_B is not None:
        out["orientation"] = nees_of(so3_log(np.swapaxes(est.R_W_B, 1, 2) @ gt.R_W_B), est.cov[:, 0:3, 0:3])
    return out


def nees_bounds(dof: int, n_runs: int = 1, p: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square bounds of the mean NEES over n_runs runs."""
    a = (1 - p) / 2
    return float(chi2.ppf(a, dof * n_runs) / n_runs), float(chi2.ppf(1 - a, dof * n_runs) / n_runs)


def scale_error_pct(s: float) -> float:
    """Scale error of the estimate from the Sim3 scale s (est -> gt): 100 (1/s - 1)."""
    return 100.0 * (1.0 / s - 1.0)
