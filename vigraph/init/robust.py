"""Outliers in the closed form's window (docs/closed_form.md, "Outliers"): hypothesise and test.

The linear closed form is a least-squares solution: one 30 px observation among a thousand
moves it, and a few such make the window fail (no_fit, cheirality) or pass with a biased
gravity. Its cost (~1 ms for a few features) makes a RANSAC over small FEATURE subsets
affordable:

1. hypothesis: the closed form (b_A at its prior, unit weights) from ``ransac_features``
   random features - theta = [V0, g_B0, b_A];
2. test: every feature's F0 given theta (its 3x3 least squares), every observation's angular
   error e = |b x p_C| / |p_C| / sigma (b the measured bearing, p_C the point seen from that
   frame); an observation is an inlier if e < ``outlier_sigma``, and each feature's F0 is
   re-solved from its inlier observations once (a 30 px observation drags its own feature);
3. score: the inlier observations (ties: the smaller sum of inlier e^2); a new best is
   improved by the closed form from all its inliers, repeated while that gains inliers
   (LO-RANSAC, Chum et al. 2003: a 5-feature hypothesis is too noisy to be final); the number of
   iterations adapts to the best hypothesis's inlier ratio (w: 99% chance of one clean subset,
   N = log(0.01) / log(1 - w^k)), between ``ransac_min_iterations`` and ``ransac_iterations``,
   and no hypothesis past the minimum is drawn after ``ransac_max_s`` seconds (a time bound:
   on a slow machine or a window of many features the result then depends on the clock).

The window keeps the best hypothesis's inlier observations (a feature with fewer than
``min_track_length`` of them is dropped) and is solved by the full initialiser. A window
whose inliers cannot determine the state says so (the typed InitError of the initialiser).
Slowly drifting tracks pass a single hypothesis's test more easily; the initialiser's
chi-square gate on the refined solution catches what is left of them (initializer.py).
"""

from __future__ import annotations

import time

import numpy as np

from ..arrays import kernel_array
from ..config import InitConfig
from ..errors import InitError
from ..geometry import cross
from ..types import ImuSamples
from .linear_system import RIDGE, build_rows, camera_points, observation_poses, row_starts
from .preintegration import preintegrate
from .window import Window

# At least this many observations must be inliers for a feature to keep them.
MIN_INLIER_OBS = 3
# Local optimisation steps of a new best hypothesis (the closed form from its inliers).
LOCAL_STEPS = 3
# Re-weighting steps of each feature's F0 in a hypothesis's test, and the Cauchy scale [sigma].
IRLS_STEPS = 4
CAUCHY_SIGMA = 2.0


def angular_errors(win: Window, pre, theta: np.ndarray, F0: np.ndarray) -> np.ndarray:
    """(m,) angle between each measured bearing and the point F0 of its feature seen from its
    frame, over the pixel's angular sigma (behind the camera: inf)."""
    p_C = camera_points(win, pre, F0, theta)
    d = np.linalg.norm(p_C, axis=1)
    sin = np.linalg.norm(cross(win.bearing, p_C), axis=1) / np.maximum(d, 1e-12)
    e = sin / win.pixel_sigma_rad
    return np.where(np.sum(win.bearing * p_C, axis=1) > 0, e, np.inf)


def inlier_observations(imu: ImuSamples, win: Window, cfg: InitConfig, model, linear_solve,
                        rng: np.random.Generator) -> np.ndarray:
    """Boolean (m,) over the window's observations: the best hypothesis's inliers (module
    docstring); all True when the window has too few features for a subset to be drawn.
    ``model`` and ``linear_solve`` are the initialiser's linear model and solver."""
    nf = win.n_features
    k = cfg.ransac_features
    if nf < 2 * k:
        return np.ones(len(win.obs_feature), bool)
    pre = preintegrate(imu, win.frame_t_ns, np.asarray(cfg.gyro_bias_prior, float))
    rows = build_rows(win, pre)
    starts = row_starts(win)
    w = np.full(len(rows.rhs), 1.0 / win.pixel_sigma_rad)
    thr = cfg.outlier_sigma
    best, best_key = None, (-1, 0.0)
    n_iter, it = cfg.ransac_iterations, 0
    deadline = time.perf_counter() + cfg.ransac_max_s
    while it < n_iter and (it < cfg.ransac_min_iterations or time.perf_counter() < deadline):
        it += 1
        keep = np.zeros(nf, bool)
        keep[rng.choice(nf, k, replace=False)] = True
        sub = win.subset(keep)
        try:
            cands, _ = linear_solve(sub, pre, build_rows(sub, pre), w[np.repeat(keep[win.obs_feature], 2)], model)
        except (InitError, np.linalg.LinAlgError):
            continue
        for _, theta, _ in cands:
            inl, cost = _test(win, pre, rows, starts, w, theta, thr)
            key = (int(inl.sum()), -cost)
            if key > best_key:
                best, best_key = inl, key
                # local optimisation (LO-RANSAC): the closed form again from all the inliers, as
                # long as that gains inliers - a 5-feature hypothesis is too noisy to be final
                for _ in range(LOCAL_STEPS):
                    sub = clean_window(win, best, MIN_INLIER_OBS)
                    if sub.n_features < k:
                        break
                    try:
                        lo, _ = linear_solve(sub, pre, build_rows(sub, pre),
                                             np.full(2 * len(sub.obs_feature), 1.0 / win.pixel_sigma_rad), model)
                    except (InitError, np.linalg.LinAlgError):
                        break
                    tests = [_test(win, pre, rows, starts, w, th, thr) for _, th, _ in lo]
                    inl2, cost2 = max(tests, key=lambda x: (int(x[0].sum()), -x[1]))
                    if (int(inl2.sum()), -cost2) <= best_key:
                        break
                    best, best_key = inl2, (int(inl2.sum()), -cost2)
        if best is not None:
            # a subset is clean when its features are: the share of all-inlier features
            clean = np.mean(np.minimum.reduceat(best.astype(int), win.feature_starts))
            need = 0.0 if clean >= 1 else np.log(0.01) / np.log(min(max(1.0 - clean ** k, 1e-12), 1 - 1e-12))
            n_iter = int(np.clip(np.ceil(need), cfg.ransac_min_iterations, cfg.ransac_iterations))
    if best is None:
        return np.ones(len(win.obs_feature), bool)
    return best


def refined_inliers(imu: ImuSamples, win: Window, v_B0, g_B0, b_a, b_g, thr: float) -> np.ndarray:
    """Boolean (m,) over ``win``'s observations: those within ``thr`` sigmas of a (refined)
    solution, every feature's F0 re-solved from its inliers. A 5-feature hypothesis, even
    locally optimised, is noisy enough to throw away good observations of far features; the
    refined solution classifies them as it would any observation."""
    pre = preintegrate(imu, win.frame_t_ns, np.asarray(b_g, float))
    rows = build_rows(win, pre)
    w = np.full(len(rows.rhs), 1.0 / win.pixel_sigma_rad)
    theta = np.concatenate([v_B0, g_B0, b_a])
    return _test(win, pre, rows, row_starts(win), w, theta, thr)[0]


def _test(win: Window, pre, rows, starts, w, theta: np.ndarray, thr: float) -> tuple[np.ndarray, float]:
    """(inlier observations, sum of their e^2) of one hypothesis theta (threshold ``thr``
    sigmas). Each feature's F0 given theta is re-weighted least squares with Cauchy weights
    1 / (1 + (e / CAUCHY_SIGMA)^2): a plain fit lets one 30 px observation drag its feature so
    far that its good observations fail the test and the whole feature is lost. Compiled
    (kernels.hypothesis_test; ``starts``: the features' first rows, row_starts)."""
    from .kernels import hypothesis_test  # numba: compiled (or loaded) at the first hypothesis
    c = kernel_array
    R_CB = c(win.T_B_C[:3, :3].T)
    P, R, at = observation_poses(win, pre, theta)
    inl, cost = hypothesis_test(c(rows.J), c(rows.H), c(rows.rhs), c(w), c(starts // 2, np.int64), c(win.bearing),
                                c(at, np.int64), c(theta), c(P), c(R), R_CB, c(observation_offsets(win)),
                                win.pixel_sigma_rad, thr, IRLS_STEPS, CAUCHY_SIGMA, RIDGE)
    return inl, float(cost)


def observation_offsets(win: Window) -> np.ndarray:
    """(m, 3): each observation's R_CB p_BC, plus on a rig its camera's centre c_k (window.py):
    p_C = R_CB R_k^T (F - P_k) - offset is then the point from its own camera."""
    off = np.broadcast_to(win.T_B_C[:3, :3].T @ win.T_B_C[:3, 3], (len(win.obs_frame), 3))
    return off + win.obs_center if win.obs_center is not None else off


def clean_window(win: Window, inliers: np.ndarray, min_track_length: int) -> Window:
    """The window with only the inlier observations; features left with fewer than
    max(MIN_INLIER_OBS, min_track_length) observations dropped."""
    if inliers.all():
        return win
    m = inliers
    counts = np.bincount(win.obs_feature[m], minlength=win.n_features)
    keep_f = counts >= max(MIN_INLIER_OBS, min_track_length)
    m = m & keep_f[win.obs_feature]
    new_index = np.cumsum(keep_f) - 1
    return win.observations(m, win.feature_ids[keep_f], new_index[win.obs_feature[m]])
