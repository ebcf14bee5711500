"""Refinement of the closed-form solution: Gauss-Newton on the gravity manifold, with the gyro
bias (item (d) and the gyro-bias item of the closed-form issue).

The closed form is exact for a known gyro bias, but a real gyro's bias (EuRoC: 0.02-0.08
rad/s) rotates the integrated Xi(t) and breaks it (Kaiser, Martinelli, Fontana, Scaramuzza,
RA-L 2017). Here the closed-form residual is minimised over

    psi = [V0, delta (2: tangent of the gravity sphere), b_A (if estimated), b_g (if estimated)]

with the feature positions eliminated at every step exactly as in the linear solve. Gravity
stays on the sphere |g| = G: g = G (cos|d| g_hat + sin|d| T d / |d|), T an orthonormal
basis of the tangent plane at g_hat (this is the roll/pitch refinement of RR-7530 eq. 33,
parameterised without the gimbal lock of roll/pitch at pitch = +-90 deg, which EuRoC's IMU,
x axis up, sits at). The b_g columns are the derivative of the residuals w.r.t. the bias,
analytic through the preintegration's first-order bias Jacobians (gyro_columns,
preintegration.gyro_bias_jacobians; they were finite differences, three re-integrations per
step); every iteration re-integrates at the new b_g, so the fixed point is exact.
The residual is the geometric one (the angle between the predicted and the measured ray, in
units of its sigma, see angular_residuals), not the algebraic u^T p_C of the linear system:
with fixed weights the algebraic residual shrinks with the scene, which biases the scale
under noise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..arrays import kernel_array
from ..geometry import skew
from ..types import ImuSamples
from .linear_system import Reduced, build_rows, camera_points, reduce, row_starts
from .preintegration import Preintegrated, gyro_bias_jacobians, preintegrate
from .window import Window

# A relative cost decrease below this ends the iteration.
COST_TOL = 1e-8


def sphere_tangent(g_hat: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to the unit vector g_hat."""
    e = np.zeros(3)
    e[np.argmin(np.abs(g_hat))] = 1.0
    t1 = skew(g_hat) @ e
    t1 /= np.linalg.norm(t1)
    return np.column_stack([t1, skew(g_hat) @ t1])


def sphere_exp(g_hat: np.ndarray, T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The unit vector reached from g_hat along the tangent step T d (T: the sphere's tangent basis
    at g_hat, d (2,) [rad])."""
    v = T @ d
    a = np.linalg.norm(v)
    if a < 1e-15:
        return g_hat
    out = np.cos(a) * g_hat + np.sin(a) * v / a
    return out / np.linalg.norm(out)


@dataclass
class State:
    """The unknowns during refinement (mutable working copy)."""

    V0: np.ndarray
    g: np.ndarray
    b_a: np.ndarray
    b_g: np.ndarray
    F0: np.ndarray

    def theta(self) -> np.ndarray:
        """[V0, g, b_a] (9,): the closed form's reduced unknowns."""
        return np.concatenate([self.V0, self.g, self.b_a])


@dataclass(frozen=True)
class Layout:
    """Which unknowns are free: gravity 'sphere' (2) or 'free' (3); biases estimated or held.
    Estimated biases may carry a Gaussian prior (mean, sigma; sigma 0 = none), added to the
    normal equations as a pseudo-measurement."""

    gravity: str
    accel_bias: bool
    gyro_bias: bool
    accel_prior: tuple = (np.zeros(3), 0.0)
    gyro_prior: tuple = (np.zeros(3), 0.0)

    @property
    def size(self) -> int:
        """Number of free parameters: V0 (3), gravity (2 on the sphere or 3), b_A (3 if estimated),
        b_g (3 if estimated)."""
        return 3 + (2 if self.gravity == "sphere" else 3) + 3 * self.accel_bias + 3 * self.gyro_bias

    @property
    def accel_index(self) -> slice:
        """Slice of b_A in the parameter vector (empty if held)."""
        j = 5 if self.gravity == "sphere" else 6
        return slice(j, j + 3)

    @property
    def gyro_index(self) -> slice:
        """Slice of b_g in the parameter vector (empty if held)."""
        j = self.accel_index.start + 3 * self.accel_bias
        return slice(j, j + 3)

    def prior_terms(self, st: "State") -> list[tuple[slice, np.ndarray, float]]:
        """(psi slice, prior residual (current - mean) / sigma, sigma) of the active priors."""
        out = []
        if self.accel_bias and self.accel_prior[1] > 0:
            out.append((self.accel_index, (st.b_a - self.accel_prior[0]) / self.accel_prior[1],
                        self.accel_prior[1]))
        if self.gyro_bias and self.gyro_prior[1] > 0:
            out.append((self.gyro_index, (st.b_g - self.gyro_prior[0]) / self.gyro_prior[1],
                        self.gyro_prior[1]))
        return out


@dataclass(frozen=True, eq=False)
class Linearization:
    """The Gauss-Newton linearisation at a state: reduced system over psi (with priors),
    the angular residuals e (2m,) in units of sigma, the map L (m, 2, 3) from derivatives of
    [u1^T p_C, u2^T p_C, b^T p_C] to derivatives of e, and the three-direction rows."""

    red: Reduced
    pre: Preintegrated
    rows3: object
    e: np.ndarray
    L: np.ndarray
    Hpsi: np.ndarray
    T: np.ndarray
    cost: float


# The preintegration and bearing rows of the last few (window, gyro bias) pairs: a refinement's
# stages with the gyro bias held, its rejected trial steps and its covariance all linearise at
# a bias already integrated (by identity of the window and the IMU; a few entries only).
_AT_BIAS: list = []
_AT_BIAS_SIZE = 4


@dataclass(eq=False)
class _AtBias:
    pre: Preintegrated
    rows3: object
    jac: object = None


def at_bias(win: Window, imu: ImuSamples, b_g: np.ndarray) -> _AtBias:
    """The preintegration of ``win`` at the gyro bias ``b_g`` and its three-direction rows
    (cached: _AT_BIAS)."""
    key = np.asarray(b_g, float).tobytes()
    for w, i, k, item in _AT_BIAS:
        if w is win and i is imu and k == key:
            return item
    pre = preintegrate(imu, win.frame_t_ns, b_g)
    item = _AtBias(pre, build_rows(win, pre, win.directions))
    _AT_BIAS.insert(0, (win, imu, key, item))
    del _AT_BIAS[_AT_BIAS_SIZE:]
    return item


def angular_residuals(win: Window, pre: Preintegrated, st: State, rows3=None):
    """The geometric residual of every observation: with s = [u1^T p_C, u2^T p_C] (u the
    tangents of the measured bearing b), s_b = b^T p_C, d = |p_C| and D = d + s_b,

        e = 2 s / (sigma D),

    i.e. 2 tan(angle / 2) between the predicted ray and the measured one, split along u1, u2,
    in units of sigma: = the angle for small errors, and growing without bound as the point
    moves behind the camera (the algebraic u^T p_C = 0 also holds on the antipodal ray, which
    would give the iteration a mirrored minimum).

    Returns (rows3, e (m, 2), L (m, 2, 3)) where rows3 hold [u1, u2, b]^T p_C (linear in the
    unknowns) and L maps their derivatives to those of e:
    de_c = 2 / (sigma D) (ds_c - (s_c / D) ((s / d) . ds + (1 + s_b / d) ds_b)).
    ``rows3``: the rows of ``pre`` if already built."""
    from .kernels import angular_residuals as residuals  # numba: compiled at the first refinement
    rows3 = build_rows(win, pre, win.directions) if rows3 is None else rows3
    c = kernel_array
    e, L = residuals(c(rows3.J), c(rows3.H), c(rows3.rhs), c(st.F0), c(win.obs_feature, np.int64),
                     c(st.theta()), win.pixel_sigma_rad)
    return rows3, e, L


def gyro_columns(win: Window, pre: Preintegrated, st: State, rows3, L: np.ndarray, jac=None) -> np.ndarray:
    """d e / d b_g (2m, 3), analytic (preintegration.gyro_bias_jacobians): with x = F0 - P_k,
    p_C = R_CB (R_k^T x - p_BC), R_k^T -> Exp(-JR_k delta) R_k^T and P_k -> P_k + (JS_k -
    d(M_k b_A)) delta,

        d p_C / d delta = R_CB ([R_k^T x]x JR_k - R_k^T (JS_k - d(M_k b_A)/d delta)),

    and e follows through L (angular_residuals) from s = U3 p_C. ``jac``: those of ``pre`` if
    already computed."""
    from .kernels import gyro_rows  # numba: compiled at the first refinement with b_g free
    jac = gyro_bias_jacobians(pre) if jac is None else jac
    c = kernel_array
    p_C = camera_points(win, pre, st.F0, st.theta(), centred=False)  # the kernel recovers R_k^T x from it
    return gyro_rows(c(rows3.U), c(L), c(p_C), c(win.T_B_C[:3, :3]), c(win.T_B_C[:3, 3]), c(jac.JR),
                     c(jac.JS - jac.JMb(st.b_a)), c(pre.R), c(win.obs_frame, np.int64))


def through_L(L: np.ndarray, X3: np.ndarray) -> np.ndarray:
    """Map derivatives of s (m, 3, q) to derivatives of e (2m, q) (compiled: kernels.through_L)."""
    from .kernels import through_L as kernel
    return kernel(kernel_array(L), kernel_array(X3))


def linearize(win: Window, imu: ImuSamples, st: State, lay: Layout, G: float,
              residuals=None) -> Linearization:
    """Residuals and the reduced normal equations over psi at the state. ``residuals``: what
    :func:`angular_residuals` gives at ``st`` when already computed (a trial's, or the last
    stage's at the same state)."""
    item = at_bias(win, imu, st.b_g)
    pre = item.pre
    rows3, e2, L = angular_residuals(win, pre, st, item.rows3) if residuals is None else residuals
    m = len(L)
    e = e2.reshape(-1)
    Je = through_L(L, rows3.J.reshape(m, 3, 3))
    He = through_L(L, rows3.H.reshape(m, 3, 9))
    cols = [He[:, 0:3]]
    T = None
    if lay.gravity == "sphere":
        T = sphere_tangent(st.g / np.linalg.norm(st.g))
        cols.append(He[:, 3:6] @ (G * T))
    else:
        cols.append(He[:, 3:6])
    if lay.accel_bias:
        cols.append(He[:, 6:9])
    if lay.gyro_bias:
        if item.jac is None:
            item.jac = gyro_bias_jacobians(pre)
        cols.append(gyro_columns(win, pre, st, rows3, L, item.jac))
    Hpsi = np.column_stack(cols)
    red = reduce(Je, Hpsi, -e, np.ones(len(e)), row_starts(win))
    cost = float(e @ e)
    N, n = red.N.copy(), red.n.copy()
    for sl, r_prior, sigma in lay.prior_terms(st):
        N[sl, sl] += np.eye(3) / sigma ** 2
        n[sl] -= r_prior / sigma
        cost += float(r_prior @ r_prior)
    red = dataclasses.replace(red, N=N, n=n)
    return Linearization(red, pre, rows3, e, L, Hpsi, T, cost)


def trial_cost(win: Window, imu: ImuSamples, st: State, lay: Layout) -> tuple[float, tuple]:
    """The cost :func:`linearize` gives at ``st`` (the same operations: the same number),
    without the Jacobians: what a trial step is accepted on; and the residuals it computed
    (:func:`angular_residuals`), for the linearisation of a step taken."""
    item = at_bias(win, imu, st.b_g)
    residuals = angular_residuals(win, item.pre, st, item.rows3)
    e = residuals[1].reshape(-1)
    cost = float(e @ e)
    for _, r_prior, _ in lay.prior_terms(st):
        cost += float(r_prior @ r_prior)
    return cost, residuals


def apply_step(st: State, lay: Layout, step: np.ndarray, dF0: np.ndarray, T, G: float) -> State:
    """The state moved by a Gauss-Newton step (V0, gravity on its sphere of radius G or free, the
    estimated biases) and the feature update dF0."""
    j = 3
    V0 = st.V0 + step[0:3]
    if lay.gravity == "sphere":
        g = G * sphere_exp(st.g / np.linalg.norm(st.g), T, step[j:j + 2])
        j += 2
    else:
        g = st.g + step[j:j + 3]
        j += 3
    b_a = st.b_a.copy()
    if lay.accel_bias:
        b_a = b_a + step[j:j + 3]
        j += 3
    b_g = st.b_g.copy()
    if lay.gyro_bias:
        b_g = b_g + step[j:j + 3]
    return State(V0, g, b_a, b_g, st.F0 + dF0)


def gauss_newton(win: Window, imu: ImuSamples, st: State, lay: Layout, G: float,
                 max_iterations: int, residuals=None) -> tuple[State, Linearization, int]:
    """Levenberg-Marquardt (Gauss-Newton with Marquardt damping) on the angular residuals.
    The weak direction b_A / gravity tilt / velocity is curved (the gravity sphere, the gyro
    bias), where plain Gauss-Newton steps overshoot; damping keeps the iteration count low.
    It ends when a step gains less than COST_TOL of the cost, or before a step when the model
    predicts less than that (:func:`_decrement`: one linearisation fewer per run).
    ``residuals``: :func:`angular_residuals` at ``st`` if known (the stage before ended there).
    Returns the state, its linearisation and the number of iterations (steps taken)."""
    lin = linearize(win, imu, st, lay, G, residuals)
    cost = lin.cost
    lam = 1e-6
    it = 0
    for it in range(1, max_iterations + 1):
        red = lin.red
        if _decrement(red) <= COST_TOL * cost + 1e-30:
            it -= 1
            break  # the full Gauss-Newton step would gain less than the tolerance: converged
        D = np.diag(np.diag(red.N))
        accepted = False
        for _ in range(12):
            try:
                step = np.linalg.solve(red.N + lam * D, red.n)
            except np.linalg.LinAlgError:
                step = np.linalg.lstsq(red.N + lam * D, red.n, rcond=None)[0]
            new = apply_step(st, lay, step, red.features(step), lin.T, G)
            try:  # the trial's cost first; the Jacobians only for a step taken
                c, residuals = trial_cost(win, imu, new, lay)
                if np.isfinite(c) and c <= cost * (1 + 1e-12) + 1e-30:
                    new_lin = linearize(win, imu, new, lay, G, residuals)
                    accepted = True
                    break
            except (np.linalg.LinAlgError, ValueError):
                pass
            lam *= 8
        if not accepted:
            break  # no step decreases the cost: at the minimum to working precision
        st, lin = new, new_lin
        done = cost - new_lin.cost <= COST_TOL * cost + 1e-30
        cost = new_lin.cost
        lam = max(lam / 8, 1e-12)
        if done:
            break
    return st, lin, it


def _decrement(red: Reduced) -> float:
    """The cost decrease the Gauss-Newton model predicts for its full step, n^T N^-1 n (the
    Newton decrement squared, Boyd & Vandenberghe 9.5.1: cost(x) ~ cost - 2 n^T x + x^T N x);
    inf when N is singular."""
    try:
        return float(red.n @ np.linalg.solve(red.N, red.n))
    except np.linalg.LinAlgError:
        return float("inf")


def gyro_bias_variable_projection(b_g0: np.ndarray, solve_at, prior=(np.zeros(3), 0.0),
                                  max_iterations: int = 12, eps: float = 1e-5,
                                  radius: float = 0.02) -> tuple[np.ndarray, int]:
    """Minimise the closed-form residual over the gyro bias alone, the linear unknowns solved
    in closed form at every b_g (variable projection, Golub-Pereyra; as Kaiser et al. 2017).

    ``solve_at(b_g) -> weighted residual vector`` runs the closed form at b_g. A trust-region
    Gauss-Newton (Levenberg-Marquardt) on the 3 parameters with a forward-difference Jacobian;
    the radius starts at ``radius`` rad/s so the first steps follow the descent from the prior
    instead of jumping into a far, spurious basin. ``prior`` (mean, sigma > 0) appends
    (b_g - mean) / sigma to the residual. Returns (b_g, iterations)."""
    mean, sigma = np.asarray(prior[0], float), float(prior[1])
    inner = solve_at

    def solve_at(b):  # noqa: F811 - the residual with the prior appended
        r = inner(b)
        return np.concatenate([r, (b - mean) / sigma]) if sigma > 0 else r

    b = np.asarray(b_g0, float).copy()
    r = solve_at(b)
    cost = r @ r
    delta = radius
    it = 0
    for it in range(1, max_iterations + 1):
        J = np.column_stack([(solve_at(b + eps * e) - r) / eps for e in np.eye(3)])
        JtJ = J.T @ J
        g = J.T @ r
        D = np.diag(np.diag(JtJ)) + 1e-30 * np.eye(3)
        lam = 0.0
        for _ in range(60):  # smallest damping whose step fits the trust region
            step = -np.linalg.solve(JtJ + lam * D, g)
            if np.linalg.norm(step) <= delta:
                break
            lam = 1e-6 if lam == 0 else lam * 4
        r_new = solve_at(b + step)
        c_new = r_new @ r_new
        predicted = -(2 * g @ step + step @ JtJ @ step)
        rho = (cost - c_new) / predicted if predicted > 0 else -1.0
        if rho > 0.75 and np.linalg.norm(step) > 0.9 * delta:
            delta *= 2
        elif rho < 0.25:
            delta /= 4
        if c_new < cost:
            done = cost - c_new <= 1e-8 * cost or np.linalg.norm(step) < 1e-9
            b, r, cost = b + step, r_new, c_new
            if done:
                break
        elif delta < 1e-9:
            break
    return b, it
