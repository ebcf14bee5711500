"""The initialiser of one window: guards, the closed form, refinement, covariance.

Order of work (each step can end the window with a typed InitError):

1. Counting guards (Theorem 1 of RR-7530): with gravity known n_obs >= 3 (N_f >= 2) or 4
   (N_f = 1), unknown n_obs >= 4 / 5; estimating b_A needs one frame more (else it is held).
2. Excitation (Properties 7-9): the B0-frame specific force R(t) a_m(t), averaged over 0.1 s,
   must vary by at least ``min_accel_excitation`` (constant velocity or constant acceleration:
   the scale is unobservable). Rotation below ``min_rotation_deg``: b_A is unobservable and is
   held at its prior (said in ``notes``).
3. Geometry: all rays (in B0) in one plane = features and poses coplanar -> degenerate.
4. The closed form (closed_form.py) with unit weights, then again with 1/(sigma |p_C|).
5. The gyro bias by variable projection (refine.py), then the closed form at that bias.
6. Cheirality picks among the candidates; two survivors of the refinement -> 'ambiguous'.
7. Gauss-Newton refinement on the gravity sphere with both biases (refine.py).
8. Covariance: the sandwich N^-1 + N^-1 G C G^T N^-1 of the weighted estimator, with the
   pixel noise (and bias priors) in N, and in C the IMU white noise entering through the
   preintegration errors nu (preintegration.error_covariance) and the prior uncertainty of
   any held bias; G = sum_i H_i^T P_i B_i is the reduced sensitivity to them. Then guards on
   the fit (weighted RMS residual) and on the gravity-direction and depth sigmas.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..config import STANDARD_GRAVITY, InitConfig
from ..errors import InitError
from ..types import ImuNoise, ImuSamples, InitResult
from . import closed_form as cf
from .gyro_bias import gyro_bias_from_rotations
from .linear_system import (build_rows, camera_points, degenerate_features, nuisance_rows,
                            ratio_rows, reduce, row_starts)
from .preintegration import Preintegrated, error_covariance, preintegrate
from .robust import angular_errors, clean_window, inlier_observations, refined_inliers
from .refine import (COST_TOL, Layout, State, gauss_newton, gyro_bias_variable_projection, gyro_columns,
                     linearize, through_L)
from .window import Window

# Averaging interval for the excitation measure [s] (removes accelerometer white noise).
EXCITATION_BIN_S = 0.1
# Rays whose smallest/largest singular value is below this are coplanar.
COPLANAR_TOL = 1e-3
# Two refined solutions whose costs differ by less than this (the 95% chi-square of one
# degree of freedom) fit equally well: the window is ambiguous.
AMBIGUITY_CHI2 = 3.84
# ... and differ by more than this many sigmas (else they are one solution).
AMBIGUITY_SIGMA = 3.0


def min_frames(n_features: int, gravity_known: bool, accel_bias: bool) -> int:
    """Theorem 1 of RR-7530 (plus one frame for the three bias unknowns)."""
    base = (3 if n_features >= 2 else 4) if gravity_known else (4 if n_features >= 2 else 5)
    return base + (1 if accel_bias else 0)


def roll_pitch(g: np.ndarray) -> tuple[float, float]:
    """Roll and pitch of B0 from gravity in B0 (ZYX: g_B0 = |g| [sp, -sr cp, -cr cp])."""
    return float(np.arctan2(-g[1], -g[2])), float(np.arctan2(g[0], np.hypot(g[1], g[2])))


def roll_pitch_jacobian(g: np.ndarray) -> np.ndarray:
    """d(roll, pitch) / d g_B0 (2, 3) by central differences."""
    J = np.zeros((2, 3))
    h = 1e-7 * max(np.linalg.norm(g), 1.0)
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        J[:, k] = (np.array(roll_pitch(g + d)) - np.array(roll_pitch(g - d))) / (2 * h)
    return J


def excitation(pre: Preintegrated) -> float:
    """RMS variation [m/s^2] of the B0-frame specific force, averaged over 0.1 s bins."""
    t = (pre.grid_t_ns - pre.grid_t_ns[0]).astype(float) * 1e-9
    bins = np.floor(t / EXCITATION_BIN_S).astype(int)
    nb = bins.max() + 1
    if nb < 2:
        return 0.0
    counts = np.bincount(bins, minlength=nb)
    means = np.stack([np.bincount(bins, pre.grid_f[:, k], minlength=nb) for k in range(3)], 1)
    means = means[counts > 0] / counts[counts > 0, None]
    return float(np.sqrt(np.mean(np.sum((means - means.mean(0)) ** 2, axis=1))))


def rotation_span_deg(pre: Preintegrated) -> float:
    """Largest rotation of any frame relative to B0 [deg]."""
    tr = np.clip((np.trace(pre.R, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(tr).max()))


def rays_coplanar(win: Window, pre: Preintegrated) -> bool:
    """True when every bearing of the window (turned into B0) lies in one plane: features and
    camera poses coplanar, the geometry degenerate."""
    d = np.einsum("mij,mj->mi", pre.R[win.obs_frame] @ win.T_B_C[:3, :3], win.bearing)
    s = np.linalg.svd(d, compute_uv=False)
    return len(s) < 3 or s[2] < COPLANAR_TOL * s[0]


def cheirality_violations(win: Window, pre: Preintegrated, theta: np.ndarray, F0: np.ndarray) -> float:
    """Fraction of observations whose point lies behind the camera along its ray."""
    p_C = camera_points(win, pre, F0, theta)
    return float(np.mean(np.sum(p_C * win.bearing, axis=1) <= 0))


def _distance_weights(win: Window, pre: Preintegrated, cand) -> np.ndarray:
    """1 / (sigma |p_C|) per row for a candidate (candidate, theta, F0)."""
    d = np.linalg.norm(camera_points(win, pre, cand[2], cand[1]), axis=1)
    return np.repeat(1.0 / (win.pixel_sigma_rad * np.maximum(d, 1e-3)), 2)


@dataclasses.dataclass(frozen=True)
class _Model:
    """What the linear solve treats as unknown: gravity known or not, b_A free (with prior)."""

    gravity_known: bool
    G: float
    accel_bias: bool
    b_a_prior: np.ndarray
    b_a_sigma: float
    rank_tol: float
    solver: str = "lsq"


def _linear(win: Window, pre: Preintegrated, rows, w: np.ndarray, m: _Model):
    """Closed-form candidates [(Candidate, theta (9,), F0)] and the spectrum."""
    p = 9 if m.accel_bias else 6
    rhs = rows.rhs if m.accel_bias else rows.rhs - rows.H[:, 6:9] @ m.b_a_prior
    red = reduce(rows.J, rows.H[:, :p], rhs, w, row_starts(win))
    N, n = red.N, red.n
    if m.accel_bias and m.b_a_sigma > 0:
        N = N.copy()
        n = n.copy()
        N[6:9, 6:9] += np.eye(3) / m.b_a_sigma ** 2
        n[6:9] += m.b_a_prior / m.b_a_sigma ** 2
    sp = cf.spectrum(N, m.rank_tol)
    if m.solver == "ratio":
        return _ratio(win, pre, w, m, p), sp
    if not m.gravity_known:
        if sp.rank < p:
            raise InitError("rank_deficient", f"the system has rank {sp.rank} of {p} (condition "
                            f"{sp.condition:.1e}); with unknown gravity more frames are needed")
        cands = [cf.solve_unknown_gravity(N, n)]
    elif sp.rank == p:
        cands = cf.solve_constrained(N, n, m.G)
    elif sp.rank == p - 1:
        cands = cf.solve_null_space(N, n, sp, m.G)
        if not cands:
            raise InitError("rank_deficient", "the null space of the system does not involve "
                            "gravity: |g| cannot resolve it")
    else:
        raise InitError("rank_deficient", f"the system has rank {sp.rank} of {p} "
                        f"(condition {sp.condition:.1e})")
    out = []
    for c in cands:
        theta = c.theta if p == 9 else np.concatenate([c.theta, m.b_a_prior])
        out.append((c, theta, red.features(c.theta[:p])))
    return out, sp


def _ratio(win: Window, pre: Preintegrated, w: np.ndarray, m: _Model, p: int):
    """The ratio solve's candidate (closed_form.solve_ratio) with the rows' weights ``w`` (two
    per observation); gravity free (its magnitude reported in the note), b_A with its prior."""
    T, D = ratio_rows(win, pre, p, m.b_a_prior)
    prior = None
    nf = win.n_features
    if p == 9 and m.b_a_sigma > 0:
        prior = np.zeros((3, T.shape[-1]))
        prior[:, 3 * nf + 6:3 * nf + 9] = np.eye(3) / m.b_a_sigma
        prior[:, -1] = -m.b_a_prior / m.b_a_sigma
    try:
        x, _ = cf.solve_ratio(T, D, w[::2], prior)
    except np.linalg.LinAlgError as e:
        raise InitError("rank_deficient", f"the ratio solve is degenerate ({e})") from None
    theta = x[3 * nf:]
    theta = theta if p == 9 else np.concatenate([theta, m.b_a_prior])
    cand = cf.Candidate(theta[:p], "ratio", f"|g| = {np.linalg.norm(theta[3:6]):.3f} m/s^2")
    return [(cand, theta, x[:3 * nf].reshape(nf, 3))]


def _linear_with_fallback(win, pre, rows, w, m: _Model, notes: list):
    """The closed form; when b_A free makes it rank deficient (b_A weakly observable), the
    closed form with b_A at its prior instead (the refinement still estimates b_A)."""
    try:
        return _linear(win, pre, rows, w, m)
    except InitError as e:
        if not m.accel_bias or e.reason != "rank_deficient":
            raise
        note = "closed form with b_a free is rank deficient: started from b_a at its prior"
        if note not in notes:
            notes.append(note)
        return _linear(win, pre, rows, w, dataclasses.replace(m, accel_bias=False))


def _rows_residual(rows, win: Window, theta: np.ndarray, F0: np.ndarray) -> np.ndarray:
    J = rows.J.reshape(-1, 2, 3)
    return (np.einsum("mci,mi->mc", J, F0[win.obs_feature]).reshape(-1) + rows.H @ theta
            - rows.rhs)


# Reasons a window may fail because of outliers (then it is solved again from its inliers).
OUTLIER_REASONS = ("no_fit", "cheirality")
# Re-classifications of the observations against the refined solution (initialize).
REFINED_PASSES = 2


def initialize(imu: ImuSamples, win: Window, noise: ImuNoise, cfg: InitConfig,
               gravity: float = STANDARD_GRAVITY) -> InitResult:
    """Solve one window (module docstring) with |g| = ``gravity`` [m/s^2] when
    ``cfg.gravity_known``: an InitResult with the state in B0 (the body at the window's first
    frame); raises InitError when the window cannot determine the state.

    With ``cfg.robust`` (docs/closed_form.md, "Outliers"): a solution whose observations all
    lie within ``outlier_gate_sigma`` of it stands (clean data is solved exactly as without);
    a window that failed for a reason outliers cause (no_fit, cheirality) or whose solution
    leaves an observation beyond the gate is solved again from the inliers of a RANSAC over
    feature subsets (robust.py), and features whose refined residual still fails the
    chi-square gate at ``gate_prob`` (drifting tracks) are dropped and it is solved once more."""
    t_start = time.perf_counter()
    gaps = imu.gap_overlap(int(win.frame_t_ns[0]), int(win.frame_t_ns[-1]))
    if gaps:  # readings filled in (vigraph.imu_gaps): the closed form takes its IMU as measured
        g = gaps[0][0]
        raise InitError("imu_gap", f"the window holds {sum(o for _, o in gaps) * 1e3:.0f} ms of IMU readings that "
                        f"were not measured (a {g.length_s * 1e3:.0f} ms gap or clipped stretch)")
    first_error = None
    try:
        res = _solve_window(imu, win, noise, cfg, gravity)
        if not cfg.robust or _clean(imu, win, res, cfg):
            return res
    except InitError as e:
        if not cfg.robust or e.reason not in OUTLIER_REASONS:
            raise
        first_error = e
    try:
        res, n_out, n_drift = _solve_inliers(imu, win, noise, cfg, gravity)
    except InitError as e:
        if first_error is None:
            raise
        # the typed "cannot" of the whole window stands, with what its inliers gave
        raise InitError(first_error.reason, f"{first_error.detail}; from the RANSAC inliers: {e}") from None
    note = f"robust: {n_out} outlier observation(s) and {n_drift} drifting feature(s) left out"
    timings = dict(res.timings_ms, total=(time.perf_counter() - t_start) * 1e3)
    return dataclasses.replace(res, notes=tuple(res.notes) + (note,), timings_ms=timings)


def _solve_inliers(imu: ImuSamples, win: Window, noise: ImuNoise, cfg: InitConfig, gravity: float):
    """(the solution from the window's inliers, outlier observations, drifting features left
    out): RANSAC (robust.inlier_observations), then the observations classified again against
    the refined solution (robust.refined_inliers), then the chi-square gate per feature."""
    model = _Model(cfg.gravity_known, gravity, False, np.asarray(cfg.accel_bias_prior, float), 0.0, cfg.rank_tol)
    rng = np.random.default_rng(int(win.frame_t_ns[0]) % (2 ** 32))  # reproducible per window
    inl = inlier_observations(imu, win, cfg, model, _linear, rng)
    cleaned = clean_window(win, inl, cfg.min_track_length)
    res = _solve_window(imu, cleaned, noise, cfg, gravity)
    # the re-solves start from the solution before (nearly the same observations)
    for _ in range(REFINED_PASSES):
        inl2 = refined_inliers(imu, win, res.v_B0, res.g_B0, res.b_a, res.b_g, cfg.outlier_sigma)
        if np.array_equal(inl2, inl):
            break
        inl, cleaned = inl2, clean_window(win, inl2, cfg.min_track_length)
        res = _solve_window(imu, cleaned, noise, cfg, gravity, warm=res)
    drifting = _failing_features(imu, cleaned, res, cfg)
    if drifting.any():
        cleaned = cleaned.subset(~drifting)
        res = _solve_window(imu, cleaned, noise, cfg, gravity, warm=res)
    return res, int((~inl).sum()), int(drifting.sum())


def _errors(imu: ImuSamples, win: Window, res: InitResult):
    """(the window restricted to the result's features, their observations' angular errors
    [sigma]) at the solution ``res``."""
    keep = np.isin(win.feature_ids, res.feature_ids)
    sub = win.subset(keep) if not keep.all() else win
    pre = preintegrate(imu, sub.frame_t_ns, res.b_g)
    theta = np.concatenate([res.v_B0, res.g_B0, res.b_a])
    return sub, angular_errors(sub, pre, theta, res.F0)


def _clean(imu: ImuSamples, win: Window, res: InitResult, cfg: InitConfig) -> bool:
    """No observation beyond the outlier gate (6 sigma by default: never in Gaussian noise,
    where P(e > 6) = exp(-18) per observation)."""
    _, e = _errors(imu, win, res)
    return bool(np.all(e < cfg.outlier_gate_sigma))


def _failing_features(imu: ImuSamples, win: Window, res: InitResult, cfg: InitConfig) -> np.ndarray:
    """(N_f,) over ``win``'s features: those whose refined residual fails the chi-square gate."""
    sub, e = _errors(imu, win, res)
    bad = np.zeros(win.n_features, bool)
    bad[np.isin(win.feature_ids, sub.feature_ids[_feature_chi2_fails(sub, e, cfg)])] = True
    return bad


def _feature_chi2_fails(win: Window, e: np.ndarray, cfg: InitConfig) -> np.ndarray:
    """Features whose sum of squared angular errors exceeds the ``gate_prob`` quantile of
    chi-square with 2 m - 3 degrees of freedom (m observations, 3 taken by the point)."""
    from scipy.special import gammaincinv
    m = np.bincount(win.obs_feature, minlength=win.n_features)
    chi2 = np.bincount(win.obs_feature, weights=np.where(np.isfinite(e), e, 1e6) ** 2, minlength=win.n_features)
    dof = np.maximum(2 * m - 3, 1)
    return chi2 > 2.0 * gammaincinv(dof / 2.0, cfg.gate_prob)


def _solve_window(imu: ImuSamples, win: Window, noise: ImuNoise, cfg: InitConfig,
                  gravity: float = STANDARD_GRAVITY, warm: InitResult | None = None) -> InitResult:
    """One window, every observation taken as it is (module docstring, steps 1-8). ``warm``: the
    solution of a window with nearly the same observations (the robust path's re-solves after a
    re-classification): the refinement starts from it with every unknown free (steps 4-6
    skipped: no closed form, no vision gyro bias, one start) and its rivals stand."""
    t_start = time.perf_counter()
    timings: dict = {}
    notes: list[str] = []
    win, pre, rows, w_unit, estimate_ba = _checked_window(imu, win, cfg, timings, notes)
    model = _Model(cfg.gravity_known, gravity, estimate_ba, np.asarray(cfg.accel_bias_prior, float),
                   cfg.accel_bias_prior_sigma if cfg.use_bias_priors else 0.0, cfg.rank_tol, cfg.linear_solver)
    t = time.perf_counter()
    if warm is not None and cfg.refine:
        starts, sp = _warm_start(imu, win, warm, model, estimate_ba)
        branch, closed = warm.branch.removesuffix("+d"), None
    else:
        starts, sp, branch, closed = _closed_form_starts(imu, win, pre, rows, w_unit, model, cfg, timings, notes)
    timings["solve"] = (time.perf_counter() - t) * 1e3 - timings.get("gyro_bias", 0.0)

    use = cfg.use_bias_priors
    lay = Layout("sphere" if cfg.gravity_known else "free", estimate_ba,
                 cfg.estimate_gyro_bias and cfg.refine,
                 (model.b_a_prior, cfg.accel_bias_prior_sigma if use else 0.0),
                 (np.asarray(cfg.gyro_bias_prior, float), cfg.gyro_bias_prior_sigma if use else 0.0))
    t = time.perf_counter()
    st, lin, iters, rivals = _refined(imu, win, starts, closed, lay, cfg, gravity, warm is not None)
    timings["refine"] = (time.perf_counter() - t) * 1e3

    t = time.perf_counter()
    held = []
    m = len(lin.L)
    if not estimate_ba:
        held.append((through_L(lin.L, lin.rows3.H.reshape(m, 3, 9)[:, :, 6:9]),
                     cfg.accel_bias_prior_sigma))
    if not lay.gyro_bias:
        held.append((gyro_columns(win, lin.pre, st, lin.rows3, lin.L), cfg.gyro_bias_prior_sigma))
    cov_psi, cov_F0 = _covariance(win, lin, st, noise, held)
    timings["covariance"] = (time.perf_counter() - t) * 1e3

    # one start from a warm solution: the rivals are those of the solve it came from
    alternatives = warm.alternatives if warm is not None else _distinct(st, rivals, cov_psi, lay.gravity == "sphere")
    result = _assemble(win, st, lin, lay, cov_psi, cov_F0, cfg, branch + ("+d" if cfg.refine else ""),
                       sp, notes, alternatives, timings, t_start, iters)
    _quality_guards(result, cfg)
    return result


def _checked_window(imu: ImuSamples, win: Window, cfg: InitConfig, timings: dict, notes: list):
    """The guards before a solve (module docstring, steps 1-2): enough features and frames
    (Theorem 1), excitation, rotation for b_A, rays not coplanar; the window preintegrated at
    the gyro bias prior, its bearing rows, features without parallax dropped. Returns (window,
    preintegration, rows, unit row weights, whether b_A is estimated); raises InitError."""
    n, nf = win.n_frames, win.n_features
    if nf == 0:
        raise InitError("too_few_features", "no feature is observed in enough frames of the window")
    need = min_frames(nf, cfg.gravity_known, False)
    if n < need:
        raise InitError("too_few_frames", f"{n} frames with {nf} feature(s): at least {need} needed "
                        f"(gravity {'known' if cfg.gravity_known else 'unknown'}, Theorem 1)")
    estimate_ba = cfg.estimate_accel_bias
    if estimate_ba and n < min_frames(nf, cfg.gravity_known, True):
        estimate_ba = False
        notes.append(f"accel bias held at its prior: {n} frames are too few to estimate it")

    t = time.perf_counter()
    pre = preintegrate(imu, win.frame_t_ns, np.asarray(cfg.gyro_bias_prior, float))
    timings["preintegration"] = (time.perf_counter() - t) * 1e3
    _check_excitation(pre, cfg, "", win)
    rot = rotation_span_deg(pre)
    if estimate_ba and rot < cfg.min_rotation_deg:
        estimate_ba = False
        notes.append(f"accel bias held at its prior: the window rotates only {rot:.1f} deg "
                     f"(< {cfg.min_rotation_deg} deg), b_a is unobservable")
    if rays_coplanar(win, pre):
        raise InitError("degenerate_geometry", "all rays lie in one plane: features and camera "
                        "poses are coplanar")

    rows = build_rows(win, pre)
    w_unit = np.full(len(rows.rhs), 1.0 / win.pixel_sigma_rad)
    bad = degenerate_features(rows.J, w_unit, row_starts(win))
    if bad.any():
        notes.append(f"{int(bad.sum())} feature(s) without parallax dropped")
        win = win.subset(~bad)
        if win.n_features == 0:
            raise InitError("too_few_features", "no feature has parallax in the window")
        rows = build_rows(win, pre)
        w_unit = w_unit[: len(rows.rhs)]
    n_unknowns = 3 * win.n_features + 6 + 3 * estimate_ba - int(cfg.gravity_known)
    if len(rows.rhs) < n_unknowns:
        raise InitError("too_few_features", f"{len(rows.rhs)} equations for {n_unknowns} unknowns")
    return win, pre, rows, w_unit, estimate_ba


def _closed_form_starts(imu: ImuSamples, win: Window, pre, rows, w_unit, model: _Model, cfg: InitConfig,
                        timings: dict, notes: list):
    """The refinement's starts from the closed form (module docstring, steps 3-6): the linear
    solve, re-weighted by distance; the gyro bias from vision (and the solve again at it); with
    b_A free, the solve with b_A held as a second start; candidates with too many points behind
    the camera left out. Returns (starts, spectrum, branch, the candidates kept: (candidate,
    theta, F0, behind-camera fraction))."""
    cands, sp = _linear_with_fallback(win, pre, rows, w_unit, model, notes)
    w = w_unit
    for _ in range(cfg.reweight_passes if cfg.weight_by_distance else 0):
        # iteratively re-weighted: 1 / (sigma |p_C|) from the last solution makes each row an
        # angle, removing the pull of the algebraic residual towards a smaller scene
        w = _distance_weights(win, pre, _best(win, pre, cands))
        cands, sp = _linear_with_fallback(win, pre, rows, w, model, notes)

    b_g = np.asarray(cfg.gyro_bias_prior, float)
    if cfg.estimate_gyro_bias and cfg.refine:
        t = time.perf_counter()
        b_g, iters = _gyro_bias(imu, win, w, model, win.n_frames, win.n_features, b_g, cfg)
        timings["gyro_bias"] = (time.perf_counter() - t) * 1e3
        timings["gyro_bias_iterations"] = iters
        pre = preintegrate(imu, win.frame_t_ns, b_g)
        _check_excitation(pre, cfg, " once the gyro bias is removed", win)
        rows = build_rows(win, pre)
        cands, sp = _linear_with_fallback(win, pre, rows, w, model, notes)

    if model.accel_bias:
        # the closed form with b_A free is ill-conditioned over a short window; the one with
        # b_A at its prior is a second start for the refinement (the lower final cost wins)
        try:
            held, _ = _linear(win, pre, rows, w, dataclasses.replace(model, accel_bias=False))
            cands = cands + held
        except InitError:
            pass
    scored = sorted(((c, th, F0, cheirality_violations(win, pre, th, F0)) for c, th, F0 in cands),
                    key=lambda s: s[3])
    notes += [c.note for c, *_ in scored if c.note]
    ok = [s for s in scored if s[3] <= cfg.max_cheirality_violations]
    if not ok:
        raise InitError("cheirality", f"every solution puts {100 * scored[0][3]:.0f}% of the "
                        f"observations behind the camera")
    starts = []
    for c, th, F0, _ in ok:
        st = State(th[0:3].copy(), th[3:6].copy(), th[6:9].copy(), b_g.copy(), F0.copy())
        if model.accel_bias:
            # b_A is weakly observable over a short window and the closed form's b_A carries
            # its algebraic-error bias: start it at its prior
            st.b_a = model.b_a_prior.copy()
        starts.append(st)
    return starts, sp, ok[0][0].branch, ok


def _refined(imu: ImuSamples, win: Window, starts: list, closed, lay: Layout, cfg: InitConfig,
             gravity: float, from_warm: bool):
    """The refinement (module docstring, step 7) of the ``starts``: from a warm solution all
    unknowns at once; else progressively (_refine_progressively); without ``cfg.refine`` the
    closed form itself (``closed``: its candidates), only linearised for its covariance. The
    best end by cost among those with few points behind the camera. Returns (state,
    linearisation, iterations, rivals: the other ends that fit as well, within AMBIGUITY_CHI2)."""
    if cfg.refine and from_warm:
        ends = [gauss_newton(win, imu, starts[0], lay, gravity, cfg.max_iterations)]
    elif cfg.refine:
        ends = _refine_progressively(win, imu, starts, lay, cfg, gravity)
    else:
        ends = []
        for st, (c, th, F0, _) in zip(starts, closed):
            st.b_a = th[6:9].copy()
            ends.append((st, linearize(win, imu, st, lay, gravity), 0))
    refined = [(st, lin, iters, cheirality_violations(win, lin.pre, st.theta(), st.F0))
               for st, lin, iters in ends]
    refined.sort(key=lambda r: (r[3] > cfg.max_cheirality_violations, r[1].cost))
    st, lin, iters, viol = refined[0]
    if viol > cfg.max_cheirality_violations:
        raise InitError("cheirality", f"the refined solution puts {100 * viol:.0f}% of the "
                        f"observations behind the camera")
    # another solution that fits as well (within the 95% chi-square of one degree of freedom)
    # makes the window ambiguous; worse local minima are discarded
    rivals = [r for r in refined[1:] if r[3] <= cfg.max_cheirality_violations
              and r[1].cost - lin.cost < AMBIGUITY_CHI2]
    return st, lin, iters, rivals


def _warm_start(imu: ImuSamples, win: Window, warm: InitResult, model: _Model, estimate_ba: bool):
    """([the refinement's start from ``warm``], the spectrum of the window's linear system at
    ``warm``'s gyro bias). A feature ``warm`` did not have starts at its linear triangulation
    given ``warm``'s state (the per-feature least squares of its bearing rows, unit weights; the
    refinement takes it from there)."""
    pre = preintegrate(imu, win.frame_t_ns, warm.b_g)
    rows = build_rows(win, pre)
    theta = np.concatenate([warm.v_B0, warm.g_B0, warm.b_a if estimate_ba else model.b_a_prior])
    w = np.full(len(rows.rhs), 1.0 / win.pixel_sigma_rad)
    red = reduce(rows.J, rows.H, rows.rhs, w, row_starts(win))
    p = 9 if estimate_ba else 6
    N = red.N[:p, :p].copy()
    if estimate_ba and model.b_a_sigma > 0:  # as _linear's system
        N[6:9, 6:9] += np.eye(3) / model.b_a_sigma ** 2
    sp = cf.spectrum(N, model.rank_tol)
    F0 = red.features(theta)
    row = {int(f): i for i, f in enumerate(warm.feature_ids)}
    known = np.array([int(f) in row for f in win.feature_ids])
    F0[known] = warm.F0[[row[int(f)] for f in win.feature_ids[known]]]
    return [State(warm.v_B0.copy(), warm.g_B0.copy(), theta[6:9].copy(), warm.b_g.copy(), F0)], sp


def _distinct(st: State, rivals, cov_psi: np.ndarray, sphere: bool) -> tuple:
    """The rival solutions that differ from ``st`` beyond its uncertainty (velocity more than
    AMBIGUITY_SIGMA sigma away in the velocity covariance, or gravity more than that many
    direction sigmas): two starts ending at slightly different points of a flat valley are one
    solution, not two."""
    Cv = cov_psi[:3, :3]
    G = np.linalg.norm(st.g)
    if sphere:  # tangent coordinates of the gravity sphere [rad]
        sig_dir = np.sqrt(max(np.trace(cov_psi[3:5, 3:5]), 1e-30) / 2)
    else:
        sig_dir = np.sqrt(max(np.trace(cov_psi[3:6, 3:6]), 1e-30) / 3) / G
    out = []
    for r in rivals:
        dv = r[0].V0 - st.V0
        ang = np.arccos(np.clip(r[0].g @ st.g / (G * np.linalg.norm(r[0].g)), -1, 1))
        if dv @ np.linalg.solve(Cv, dv) > AMBIGUITY_SIGMA ** 2 or ang > AMBIGUITY_SIGMA * sig_dir:
            out.append((r[0].V0.copy(), r[0].g.copy()))
    return tuple(out)


def _refine_progressively(win, imu, starts: list, lay: Layout, cfg: InitConfig, gravity: float):
    """Release the unknowns in stages: velocity, gravity and features with both biases at
    their current values; then the gyro bias; then the accel bias. Each stage starts where the
    last ended, so the weak, curved directions (gyro bias, b_A / tilt) are entered from a
    consistent point instead of from the closed form's algebraic-error solution.

    All ``starts`` go through a stage before the next; starts that a stage brought to the same
    point (:func:`_same_point`: the closed forms with b_A free and held usually meet in the
    first stage) go on as one. Returns [(state, linearisation, iterations)] per distinct end."""
    stages = [dataclasses.replace(lay, accel_bias=False, gyro_bias=False)]
    if lay.gyro_bias:
        stages.append(dataclasses.replace(lay, accel_bias=False))
    if lay.accel_bias:
        stages.append(lay)
    runs = [(st, None, 0) for st in starts]
    for stage in stages:
        ended = []
        for st, lin, total in runs:
            known = None if lin is None else (lin.rows3, lin.e, lin.L)  # at st, its b_g
            st, lin, it = gauss_newton(win, imu, st, stage, gravity, cfg.max_iterations, known)
            ended.append((st, lin, total + it))
        ended.sort(key=lambda r: r[1].cost)
        runs = []
        for r in ended:
            if not any(_same_point(r[0], k[0], k[1], stage) for k in runs):
                runs.append(r)
    return runs


# Two refined states closer than this (squared, in the units of the estimate's own sigma: the
# reduced information over psi) are one point: a hundredth of a sigma apart - or within what
# the refinement's tolerance leaves of one minimum (each end within COST_TOL x cost of it).
SAME_POINT_CHI2 = 1e-4


def _same_point(a: State, b: State, lin_b, lay: Layout) -> bool:
    """Whether ``a`` and ``b`` are one solution of the stage ``lay``: the held biases equal and
    the free unknowns psi within SAME_POINT_CHI2 of each other in the information N of ``b``'s
    linearisation ``lin_b`` (the features follow psi: eliminated)."""
    if not lay.accel_bias and not np.array_equal(a.b_a, b.b_a):
        return False
    if not lay.gyro_bias and not np.array_equal(a.b_g, b.b_g):
        return False
    G = np.linalg.norm(b.g)
    d = [a.V0 - b.V0]
    d.append(lin_b.T.T @ (a.g - b.g) / G if lay.gravity == "sphere" else a.g - b.g)
    if lay.accel_bias:
        d.append(a.b_a - b.b_a)
    if lay.gyro_bias:
        d.append(a.b_g - b.b_g)
    d = np.concatenate(d)
    return bool(d @ lin_b.red.N @ d <= max(SAME_POINT_CHI2, 4 * COST_TOL * lin_b.cost))


def _best(win, pre, cands):
    return min(cands, key=lambda c: cheirality_violations(win, pre, c[1], c[2]))


def _check_excitation(pre: Preintegrated, cfg: InitConfig, when: str, win: Window) -> None:
    """InitError 'no_excitation' when the acceleration varies too little for the scale - unless
    a rig's second camera sees the window's features: its baseline gives the scale, and
    V0 and g follow from P_k - S_k = dt_k V0 + dt_k^2 / 2 g however the body accelerates."""
    if win.obs_camera is not None and (win.obs_camera > 0).any():
        return
    exc = excitation(pre)
    if exc < cfg.min_accel_excitation:
        raise InitError("no_excitation", f"acceleration varies by {exc:.3f} m/s^2 over the window"
                        f"{when} (< {cfg.min_accel_excitation} m/s^2): (nearly) constant "
                        f"velocity, the scale is unobservable")


def _gyro_bias(imu, win, w, model: _Model, n, nf, b_g_prior, cfg: InitConfig):
    """A first gyro bias for the refinement: from the camera rotations (gyro_bias.py) when
    enough features are shared with the first frame; else by variable projection over b_g
    (whose algebraic residual is biased under noise, hence only the fallback). Its inner model is the smoothest one the window supports:
    gravity a free 3-vector (branch a: no |g| branch switching) and b_A held; with b_A free
    the residual over b_g has spurious minima (b_A absorbs the tilt of a wrong rotation)."""
    inner = dataclasses.replace(model, accel_bias=False,
                                gravity_known=model.gravity_known and n < min_frames(nf, False, False))

    def solve_at(bg):
        pre_b = preintegrate(imu, win.frame_t_ns, bg)
        rows_b = build_rows(win, pre_b)
        try:
            cands, _ = _linear(win, pre_b, rows_b, w, inner)
        except (InitError, np.linalg.LinAlgError):
            return np.full(len(rows_b.rhs), 1e6)
        _, th, F0 = _best(win, pre_b, cands)
        return _rows_residual(rows_b, win, th, F0) * w

    start = gyro_bias_from_rotations(imu, win, b_g_prior)
    if start is not None and np.all(np.isfinite(start)):
        return start, 0
    prior = (b_g_prior, cfg.gyro_bias_prior_sigma if cfg.use_bias_priors else 0.0)
    return gyro_bias_variable_projection(b_g_prior, solve_at, prior)


def _covariance(win: Window, lin, st: State, noise: ImuNoise, held):
    """Cov(psi) and Cov(F0_i) (N_f, 3, 3) of the weighted estimator under pixel and IMU noise
    and the prior uncertainty of held biases (``held``: [(d rows / d param (2m, 3), sigma)])."""
    red = lin.red
    Ninv = np.linalg.inv(red.N)
    cols = [through_L(lin.L, nuisance_rows(win, lin.pre, lin.rows3, st.F0, st.theta()))]
    C_blocks = [error_covariance(lin.pre, noise)]
    for D, sigma in held:
        cols.append(D)
        C_blocks.append(np.eye(3) * sigma ** 2)
    Bn = np.hstack(cols)
    C = _block_diag(C_blocks)
    E = np.add.reduceat(np.einsum("ri,rc->ric", red.Jw, Bn), row_starts(win), axis=0)
    AinvB = red.Ainv @ red.B
    G = red.Hw.T @ Bn - np.einsum("fip,fic->pc", AinvB, E)
    NG = Ninv @ G
    cov = Ninv + NG @ C @ NG.T
    # features: Cov(F0_i) = Ainv + Ainv [B Ninv B^T + K C K^T] Ainv, K = E - B Ninv G
    K = E - red.B @ NG
    inner = np.einsum("fip,pq,fjq->fij", red.B, Ninv, red.B) + K @ C @ np.swapaxes(K, 1, 2)
    cov_F0 = red.Ainv + red.Ainv @ inner @ red.Ainv
    return 0.5 * (cov + cov.T), cov_F0


def _block_diag(blocks) -> np.ndarray:
    size = sum(b.shape[0] for b in blocks)
    out = np.zeros((size, size))
    i = 0
    for b in blocks:
        out[i:i + len(b), i:i + len(b)] = b
        i += len(b)
    return out


def _assemble(win, st, lin, lay, cov_psi, cov_F0, cfg, branch, sp, notes, alternatives,
              timings, t_start, iters) -> InitResult:
    g = st.g
    G = np.linalg.norm(g)
    roll, pitch = roll_pitch(g)
    # map Cov(psi) to [v (3), roll/pitch (2), b_a (3), b_g (3)] and to g_B0 (3)
    p = lay.size
    Kg = np.zeros((3, p))
    K = np.zeros((11, p))
    K[0:3, 0:3] = np.eye(3)
    if lay.gravity == "sphere":
        Kg[:, 3:5] = G * lin.T
    else:
        Kg[:, 3:6] = np.eye(3)
    K[3:5] = roll_pitch_jacobian(g) @ Kg
    held = []
    if lay.accel_bias:
        K[5:8, lay.accel_index] = np.eye(3)
    else:
        held.append((slice(5, 8), cfg.accel_bias_prior_sigma))
    if lay.gyro_bias:
        K[8:11, lay.gyro_index] = np.eye(3)
    else:
        held.append((slice(8, 11), cfg.gyro_bias_prior_sigma))
    cov = K @ cov_psi @ K.T
    for sl, sig in held:
        cov[sl, sl] = np.eye(3) * sig ** 2
    cov_g = Kg @ cov_psi @ Kg.T
    # the joint covariance over [v_B0, g_B0, b_a, b_g] (no roll/pitch: singular at pitch +-90)
    K12 = np.zeros((12, p))
    K12[0:3] = K[0:3]
    K12[3:6] = Kg
    K12[6:12] = K[5:11]
    cov_state = K12 @ cov_psi @ K12.T
    for sl, sig in held:
        s12 = slice(sl.start + 1, sl.stop + 1)  # b_a 5:8 -> 6:9, b_g 8:11 -> 9:12
        cov_state[s12, :] = 0.0
        cov_state[:, s12] = 0.0
        cov_state[s12, s12] = np.eye(3) * sig ** 2
    # depth along the first camera's optical axis, where the feature is seen in frame 0
    R_CB = win.T_B_C[:3, :3].T
    p_C0 = (st.F0 - win.T_B_C[:3, 3]) @ R_CB.T
    seen0 = np.zeros(win.n_features, bool)
    seen0[win.obs_feature[win.obs_frame == 0]] = True
    depth = np.where(seen0, p_C0[:, 2], np.nan)
    rz = R_CB[2]
    depth_sigma = np.sqrt(np.clip(np.einsum("i,fij,j->f", rz, cov_F0, rz), 0, None))
    res = lin.e
    timings["total"] = (time.perf_counter() - t_start) * 1e3
    timings["iterations"] = iters
    return InitResult(
        status="ambiguous" if alternatives else "ok", frame_t_ns=win.frame_t_ns,
        v_B0=st.V0, g_B0=g, roll=roll, pitch=pitch, b_a=st.b_a, b_g=st.b_g, g_norm=float(G),
        feature_ids=win.feature_ids, F0=st.F0, depth=depth, depth_sigma=depth_sigma, cov=cov,
        cov_g=cov_g, cov_state=0.5 * (cov_state + cov_state.T), branch=branch, residual=float(np.sqrt(np.mean(res ** 2))), rank=sp.rank,
        condition=sp.condition,
        message="two solutions satisfy every constraint" if alternatives else "",
        notes=tuple(notes), alternatives=alternatives, timings_ms=timings)


def _quality_guards(res: InitResult, cfg: InitConfig) -> None:
    """Refuse estimates that do not fit or are too uncertain (never a silently wrong one)."""
    if res.residual > cfg.max_residual:
        raise InitError("no_fit", f"weighted RMS residual {res.residual:.2f} > {cfg.max_residual} "
                        f"(pixel_noise {cfg.pixel_noise} px): the solution does not explain the "
                        f"tracks (outliers, a wrong bias or a local minimum)", res.residual)
    G = np.linalg.norm(res.g_B0)
    P = np.eye(3) - np.outer(res.g_B0, res.g_B0) / G ** 2
    sig_dir = np.degrees(np.sqrt(max(np.trace(P @ res.cov_g @ P), 0.0) / 2) / G)
    if sig_dir > cfg.max_gravity_sigma_deg:
        raise InitError("ill_conditioned", f"gravity direction sigma {sig_dir:.2f} deg > "
                        f"{cfg.max_gravity_sigma_deg} deg: too little excitation or parallax", res.residual)
    rel = res.depth_sigma / np.maximum(np.linalg.norm(res.F0, axis=1), 1e-9)
    if np.median(rel) > cfg.max_depth_rel_sigma:
        raise InitError("ill_conditioned", f"median relative depth sigma {np.median(rel):.2f} > "
                        f"{cfg.max_depth_rel_sigma}: the scale is weakly determined", res.residual)


def refit_residual(imu: ImuSamples, win: Window, cfg: InitConfig, start: InitResult,
                   gravity: float = STANDARD_GRAVITY) -> float:
    """The weighted RMS residual of ``win`` refined from ``start``, the solution of a nearby
    problem (the same window at another clock, driver.search_time_offset): Levenberg-Marquardt
    from it over velocity, gravity (on its sphere when ``cfg.gravity_known``), the biases (as
    ``cfg`` estimates them, with its priors) and the features of ``start`` - all of them: with
    b_A held the 15 ms replay's residual curve put its minimum at 7.7 ms. A few iterations
    instead of a solve from nothing (the linear closed form, the vision gyro bias, two starts in
    three stages, the covariance); NaN when the window cannot be linearised there."""
    sub = win.subset(np.isin(win.feature_ids, start.feature_ids))
    if sub.n_features == 0:
        return float("nan")
    row = {int(f): i for i, f in enumerate(start.feature_ids)}
    F0 = start.F0[[row[int(f)] for f in sub.feature_ids]]
    lay = Layout("sphere" if cfg.gravity_known else "free", cfg.estimate_accel_bias, cfg.estimate_gyro_bias and cfg.refine,
                 accel_prior=(np.asarray(cfg.accel_bias_prior, float), cfg.accel_bias_prior_sigma if cfg.use_bias_priors else 0.0),
                 gyro_prior=(np.asarray(cfg.gyro_bias_prior, float),
                             cfg.gyro_bias_prior_sigma if cfg.use_bias_priors else 0.0))
    st = State(start.v_B0.copy(), start.g_B0.copy(), start.b_a.copy(), start.b_g.copy(), F0.copy())
    try:
        _, lin, _ = gauss_newton(sub, imu, st, lay, gravity, cfg.max_iterations)
    except (np.linalg.LinAlgError, ValueError, InitError):
        return float("nan")
    return float(np.sqrt(np.mean(lin.e ** 2)))


def try_initialize(imu: ImuSamples, win: Window, noise: ImuNoise, cfg: InitConfig,
                   gravity: float = STANDARD_GRAVITY) -> InitResult:
    """Like :func:`initialize`, but a window that cannot determine the state comes back as an
    InitResult whose ``status`` is the reason (and ``message`` says why) instead of raising."""
    t0 = time.perf_counter()
    residual = float("nan")
    try:
        return initialize(imu, win, noise, cfg, gravity)
    except InitError as e:
        reason, message, residual = e.reason, str(e), e.residual
    except np.linalg.LinAlgError as e:  # a singular system the guards did not foresee
        reason, message = "rank_deficient", f"rank_deficient: singular system ({e})"
    return InitResult(status=reason, frame_t_ns=win.frame_t_ns, feature_ids=win.feature_ids,
                      message=message, residual=residual, timings_ms={"total": (time.perf_counter() - t0) * 1e3})
