"""IMU preintegration over an initialisation window (Martinelli RR-7530 eq. 18, 42-43).

With B0 the body frame at the window's first frame (a fixed frame in which gravity is the
unknown chi_g = g_B0) and R(t) = R_B0_B(t) the gyro-integrated rotation (Martinelli's
Xi(t) = R(t)^T), the body position in B0 is

    P(t) = V0 dt + 1/2 g_B0 dt^2 + S(t) - M(t) b_A                              (eq. 42-43)
    S(t) = int_0^t int_0^tau R(s) a_m(s) ds dtau = int_0^t (t - s) R(s) a_m(s) ds
    M(t) = int_0^t int_0^tau R(s) ds dtau                                        (3x3)

R is integrated exactly on SO(3) (eq. 18; not I + [omega]x dt) by the 4th-order Magnus steps
of vigraph.inertial (per sample interval of length h,
R_(k+1) = R_k Exp(h/6 (w_0 + 4 w_m + w_1) + h^2/12 w_0 x w_1)), and the integrals by Simpson's
rule on each interval, v_(k+1) = v_k + h/6 (f_0 + 4 f_m + f_1),
p_(k+1) = p_k + h v_k + h^2/6 (f_0 + 2 f_m), with f = R a_m (or R for M). Readings between
samples (midpoints, frame times off the IMU grid) come from vigraph.inertial's cubic through
the four nearest samples; errors are O(h^4).

The same module propagates the covariance of the preintegration errors (rotation delta-theta
in B0, left perturbation R = Exp(dtheta) R_hat, and position) caused by the IMU white noise,
jointly over the frames: needed for an honest covariance of the closed-form estimate.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..arrays import kernel_array
from ..errors import ImuError, InitError
from ..geometry import skew, so3_exp
from ..inertial import integrate_rotations, interp_readings
from ..types import ImuNoise, ImuSamples


@dataclass(frozen=True, eq=False)
class Preintegrated:
    """Preintegrated quantities at the window's frames (index 0 = B0).

    dt : (n,) seconds since the first frame; R : (n, 3, 3) R_B0_Bk; S : (n, 3); M : (n, 3, 3);
    grid_t_ns / grid_R / grid_f : the integration grid with rotations and B0-frame specific
    force R a_m (for excitation checks); b_g : the gyro bias removed [rad/s]; V, VM : the
    single integrals (velocity increments); mid_* and h: the grid's midpoint values (used by
    the MSCKF's propagation).
    """

    dt: np.ndarray
    R: np.ndarray
    S: np.ndarray
    M: np.ndarray
    grid_t_ns: np.ndarray
    grid_R: np.ndarray
    grid_f: np.ndarray
    b_g: np.ndarray
    frame_grid_index: np.ndarray
    V: np.ndarray = None          # (n, 3) int_0^t R a_m
    VM: np.ndarray = None         # (n, 3, 3) int_0^t R
    mid_R: np.ndarray = None      # (G-1, 3, 3) rotations at the interval midpoints
    mid_a: np.ndarray = None      # (G-1, 3) accelerometer at the midpoints
    grid_w: np.ndarray = None     # (G, 3) bias-corrected gyro on the grid
    mid_w: np.ndarray = None      # (G-1, 3) bias-corrected gyro at the midpoints
    h: np.ndarray = None          # (G-1,) interval lengths [s]


@lru_cache(maxsize=32)
def _grid_readings(imu: ImuSamples, frame_key: bytes):
    """The integration grid of the frames (their times and the IMU's samples between them) and
    the readings on it and at its interval midpoints (cubic through nearby samples), read-only:
    the same for every gyro bias, so a window's refinement (its finite differences over b_g, its
    iterations) interpolates once (ImuSamples hash by identity; the cache holds the last 32)."""
    frame_t_ns = np.frombuffer(frame_key, np.int64)
    t0, t1 = int(frame_t_ns[0]), int(frame_t_ns[-1])
    inside = (imu.t_ns > t0) & (imu.t_ns < t1)
    grid = np.union1d(imu.t_ns[inside], frame_t_ns)
    lo = max(0, int(np.searchsorted(imu.t_ns, t0)) - 3)
    hi = min(len(imu), int(np.searchsorted(imu.t_ns, t1, side="right")) + 3)
    ts, ys = imu.t_ns[lo:hi], np.hstack([imu.gyro[lo:hi], imu.accel[lo:hi]])
    mid_ns = grid[:-1] + (np.diff(grid) // 2)
    # the exact midpoint in seconds (an odd ns interval's half-ns is kept in h below)
    try:
        y_grid = interp_readings(ts, ys, grid)
        y_mid = interp_readings(ts, ys, mid_ns)
    except ImuError as e:
        raise InitError("no_imu", str(e)) from None
    h = np.diff(grid).astype(float) * 1e-9
    for a in (grid, y_grid, y_mid, h):
        a.flags.writeable = False
    return grid, y_grid, y_mid, h


def preintegrate(imu: ImuSamples, frame_t_ns: np.ndarray, b_g=None) -> Preintegrated:
    """Integrate R, S, M from the first to the last frame time (gyro bias b_g removed)."""
    frame_t_ns = np.asarray(frame_t_ns, np.int64)
    t0, t1 = int(frame_t_ns[0]), int(frame_t_ns[-1])
    if imu.t_ns[0] > t0 or imu.t_ns[-1] < t1:
        raise InitError("no_imu", "the IMU data does not cover the window "
                        f"({t0} to {t1} ns; IMU {imu.t_ns[0]} to {imu.t_ns[-1]} ns)")
    b_g = np.zeros(3) if b_g is None else np.asarray(b_g, float)
    grid, y_grid, y_mid, h = _grid_readings(imu, frame_t_ns.tobytes())
    w_g, a_g = y_grid[:, :3] - b_g, y_grid[:, 3:]
    w_m, a_m = y_mid[:, :3] - b_g, y_mid[:, 3:]
    R, Rm = integrate_rotations(np.eye(3), w_g, w_m, h)  # at grid points and midpoints
    fi = np.searchsorted(grid, frame_t_ns)
    # Simpson integration of f = R a (S) and f = R (M), compiled (kernels.integrate_forces)
    from .kernels import integrate_forces  # numba: compiled (or loaded) at the first window
    c = kernel_array
    f_grid, V, S, VM, M = integrate_forces(c(R), c(Rm), c(a_g), c(a_m), c(h), c(fi, np.int64))
    dt = (frame_t_ns - t0).astype(float) * 1e-9
    return Preintegrated(dt, R[fi], S, M, grid, R, f_grid, b_g, fi, V, VM, Rm, a_m, w_g, w_m, h)


@dataclass(frozen=True, eq=False)
class RowStates:
    """The preintegrated quantities at each observation's own time t_k + d (a rolling shutter's
    row delay d after its frame k, :func:`at_rows`): dt (m,), R (m, 3, 3), S (m, 3), M (m, 3, 3),
    as Preintegrated's at the frames."""

    dt: np.ndarray
    R: np.ndarray
    S: np.ndarray
    M: np.ndarray


def at_rows(win, pre: Preintegrated) -> RowStates | None:
    """The window's observations at their rows' times (docs/closed_form.md "Rolling shutter"),
    None for a global shutter (Window.obs_dt None). From frame k over the row delay d, with the
    gyro w and the accelerometer a read halfway (Window.obs_imu) and the preintegration's b_g:

        R = R_k Exp((w - b_g) d),   dt = dt_k + d,
        S = S_k + d V_k + d^2/2 R_k a,   M = M_k + d VM_k + d^2/2 R_k

    (S and M to second order in d: S'' = R a, M'' = R; d <= the readout, ~15-30 ms). The
    closed form's rows keep their form, with the coefficients of V0, g and b_A taken at each
    row's time: dt, dt^2 / 2 and M, so the readout is not read as a clock offset."""
    if win.obs_dt is None:
        return None
    for w, p, rs in _AT_ROWS:  # the rows, the points and the RANSAC's tests of one (window, b_g)
        if w is win and p is pre:
            return rs
    k = win.obs_frame
    d = np.asarray(win.obs_dt, float)
    Rk = pre.R[k]
    R = Rk @ so3_exp((win.obs_imu[:, :3] - pre.b_g) * d[:, None])
    f = np.einsum("mij,mj->mi", Rk, win.obs_imu[:, 3:])
    S = pre.S[k] + d[:, None] * pre.V[k] + 0.5 * (d * d)[:, None] * f
    M = pre.M[k] + d[:, None, None] * pre.VM[k] + 0.5 * (d * d)[:, None, None] * Rk
    rs = RowStates(pre.dt[k] + d, R, S, M)
    _AT_ROWS.insert(0, (win, pre, rs))
    del _AT_ROWS[4:]
    return rs


# The last few (window, preintegration) pairs' row states, by identity: a solve asks for them
# from its rows, its points and every hypothesis of the RANSAC at one gyro bias.
_AT_ROWS: list = []


@dataclass(frozen=True, eq=False)
class GyroBiasJacobians:
    """First-order effect of a gyro-bias change delta on the preintegrated quantities at the
    window's frames (:func:`gyro_bias_jacobians`): R_k(b_g + delta) = R_k Exp(JR_k delta),
    S_k(b_g + delta) = S_k + JS_k delta, M_k(b_g + delta) b = M_k b + (sum_i b_i K_k[i]) delta."""

    JR: np.ndarray  # (n, 3, 3)
    JS: np.ndarray  # (n, 3, 3)
    K: np.ndarray   # (n, 3, 3, 3): K[k, i] for the unit vector e_i

    def JMb(self, b: np.ndarray) -> np.ndarray:
        """(n, 3, 3): d (M_k b) / d delta."""
        return np.einsum("i,kiab->kab", b, self.K)


def gyro_bias_jacobians(pre: Preintegrated) -> GyroBiasJacobians:
    """The gyro-bias Jacobians of R, S, M at the frames, integrated once with the quantities
    themselves (no re-integration at b_g + eps). A bias change delta turns the body rate by
    -delta; to first order (the right Jacobian of each step ~ I: a step turns by |w| h ~ 1e-2
    rad) the rotation's right perturbation is

        JR(t) = -R(t)^T int_0^t R(s) ds = -R(t)^T VM(t)                  (Forster et al. 2017, eq. 44)

    so the specific force f = R a_m moves by R [JR delta]x a_m = [f]x VM delta, and

        JS(t) = int_0^t int_0^tau [f(s)]x VM(s) ds dtau,
        d(M(t) b)/d delta = int_0^t int_0^tau [R(s) b]x VM(s) ds dtau = sum_i b_i K_i(t),

    on the grid by the same Simpson rule as S and M (VM at an interval's midpoint by the
    trapezoid over its first half)."""
    from .kernels import gyro_jacobians  # numba: compiled (or loaded) at the first refinement
    c = kernel_array
    JR, D = gyro_jacobians(c(pre.grid_R), c(pre.mid_R), c(pre.grid_f), c(pre.mid_a), c(pre.h),
                           c(pre.frame_grid_index, np.int64))
    return GyroBiasJacobians(JR, D[:, 0], D[:, 1:])


def error_covariance(pre: Preintegrated, noise: ImuNoise) -> np.ndarray:
    """Joint covariance of the preintegration errors nu_k = [dtheta_k, dp_k] (B0 frame) at
    frames k = 1..n-1 caused by IMU white noise: (6 (n-1), 6 (n-1)).

    Error dynamics (left perturbation R = Exp(dtheta) R_hat, f = R_hat a_m):
        dtheta' = -R_hat n_g,   dv' = -[f]x dtheta - R_hat n_a,   dp' = dv,
    discretised per grid interval j (length h_j; first order in h for the [f]x coupling, the
    white noise integrated exactly). Both noises enter in B0 rotated by R_hat, so they are
    isotropic there (covariance q h I per interval) and every error is a sum over the
    intervals' independent increments: the gyro's g_j (added to dtheta after interval j) reaches
    frame k at grid index K > j as

        dtheta_K += g_j,   dp_K += -(D_K - D_(j+1) - (T_K - T_(j+1)) C_(j+1)) g_j,

    with the running sums C_i = sum_(l<i) [f_l]x h_l, D_i = sum_(l<i) (h_l C_l + [f_l]x h_l^2 / 2),
    T_i = sum_(l<i) h_l; the accelerometer's reaches dp only, through the double integral:
    Cov(dp_a, dp_b) = q_a (t_a t_b m - (t_a + t_b) m^2 / 2 + m^3 / 3) I, m = min(t_a, t_b).
    Cov(nu_a, nu_b) = sum_(j < min(K_a, K_b)) q_g h_j A_aj A_bj^T + the accelerometer's, all
    frames at once (the recursion P = F P F^T + Q per interval, vectorised)."""
    h = np.diff(pre.grid_t_ns).astype(float) * 1e-9
    qg = noise.gyro_noise_density ** 2
    qa = noise.accel_noise_density ** 2
    fx = skew(pre.grid_f[:-1])  # (G-1, 3, 3)
    zero = np.zeros((1, 3, 3))
    C = np.concatenate([zero, np.cumsum(fx * h[:, None, None], axis=0)])  # (G, 3, 3)
    D = np.concatenate([zero, np.cumsum(h[:, None, None] * C[:-1] + 0.5 * fx * (h * h)[:, None, None], axis=0)])
    T = np.concatenate([[0.0], np.cumsum(h)])
    K = pre.frame_grid_index[1:]  # the frames k >= 1
    m = len(K)
    # A_p of frame a for increment j (zero unless j < K_a)
    Ap = -(D[K][:, None] - D[None, 1:] - (T[K][:, None] - T[None, 1:])[:, :, None, None] * C[None, 1:])
    mask = (np.arange(len(h))[None, :] < K[:, None]).astype(float)  # (m, G-1)
    A = np.concatenate([np.broadcast_to(np.eye(3), Ap.shape), Ap], axis=2) * mask[:, :, None, None]  # (m, G-1, 6, 3)
    A2 = np.swapaxes(A, 1, 2).reshape(6 * m, -1)  # rows (a, x), columns (j, k)
    Cov = (A2 * np.repeat(qg * h, 3)) @ A2.T
    ta = T[K]
    mm = np.minimum(ta[:, None], ta[None, :])
    pp = qa * (ta[:, None] * ta[None, :] * mm - (ta[:, None] + ta[None, :]) * mm ** 2 / 2 + mm ** 3 / 3)
    Cov = Cov.reshape(m, 6, m, 6)
    Cov[:, 3:, :, 3:] += pp[:, None, :, None] * np.eye(3)[None, :, None, :]
    return Cov.reshape(6 * m, 6 * m)
