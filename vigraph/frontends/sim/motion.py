"""Smooth rigid-body motion for the simulator, with exact derivatives.

Position is a vector B-spline p_W(t) (degree >= 3, so C2); orientation is a B-spline s(t) in
R^4 normalised to a unit quaternion q = s / |s| (w, x, y, z; body-to-world). Velocity and
acceleration are the spline's derivatives; the body angular rate follows from
q_dot = 1/2 q (x) [0, omega_B]:

    omega_B = 2 vec(q* (x) q_dot),   q_dot = s_dot/|s| - s (s . s_dot)/|s|^3.

The IMU reads omega_B and the specific force f_B = R_W_B^T (a_W - g_W). Because both come
from the same spline as the ground truth, the simulated IMU integrates back onto the ground
truth exactly (up to the integrator's own error).

Time inside is float seconds relative to ``t0_ns``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline, make_lsq_spline

from ...geometry import quat_multiply_wxyz, quat_wxyz_to_rot, rot_to_quat_wxyz


def _sign_continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive samples are on the same hemisphere."""
    q = q.copy()
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


@dataclass(frozen=True)
class SplineMotion:
    """A body trajectory: world-from-body pose, velocity, acceleration and angular rate.

    t0_ns : int64 epoch of t = 0; t_end : last valid time [s]; pos : position B-spline
    (values (3,)); quat : unnormalised quaternion B-spline (w, x, y, z).
    """

    t0_ns: int
    t_end: float
    pos: BSpline
    quat: BSpline

    # -- constructors -------------------------------------------------------------------
    @classmethod
    def interpolate(cls, t0_ns: int, t: np.ndarray, p: np.ndarray, q_wxyz: np.ndarray,
                    degree: int = 5) -> "SplineMotion":
        """Interpolating spline through exact samples (times [s] relative to t0_ns)."""
        q = _sign_continuous(np.asarray(q_wxyz, float))
        ps = make_interp_spline(t, p, k=degree)
        qs = make_interp_spline(t, q, k=degree)
        return cls(int(t0_ns), float(t[-1]), ps, qs)

    @classmethod
    def fit(cls, t0_ns: int, t: np.ndarray, p: np.ndarray, q_wxyz: np.ndarray,
            knot_spacing: float, degree: int = 5) -> "SplineMotion":
        """Least-squares spline with uniform knots: smooths noisy motion-capture samples.

        The samples are first resampled to a uniform grid (linear / normalised-linear), so gaps
        in the capture do not break the fit.
        """
        t = np.asarray(t, float)
        q = _sign_continuous(np.asarray(q_wxyz, float))
        n_int = max(1, int(np.floor((t[-1] - t[0]) / knot_spacing)))
        span = n_int * knot_spacing
        grid = np.linspace(t[0], t[0] + span, max(4 * n_int, degree + 2) + 1)
        pg = np.stack([np.interp(grid, t, p[:, k]) for k in range(3)], 1)
        qg = np.stack([np.interp(grid, t, q[:, k]) for k in range(4)], 1)
        qg /= np.linalg.norm(qg, axis=1, keepdims=True)
        inner = np.linspace(t[0], t[0] + span, n_int + 1)[1:-1]
        knots = np.r_[[grid[0]] * (degree + 1), inner, [grid[-1]] * (degree + 1)]
        ps = make_lsq_spline(grid, pg, knots, k=degree)
        qs = make_lsq_spline(grid, qg, knots, k=degree)
        return cls(int(t0_ns), float(grid[-1]), ps, qs)

    # -- evaluation ------------------------------------------------------------------
    def t_rel(self, t_ns: np.ndarray) -> np.ndarray:
        """Seconds since t0 of int64 ns timestamps."""
        return (np.asarray(t_ns, dtype=np.int64) - self.t0_ns).astype(float) * 1e-9

    def position(self, t: np.ndarray) -> np.ndarray:
        """Body position p_W (N, 3) [m] at t (N,) seconds since t0."""
        return self.pos(t)

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """Body velocity v_W (N, 3) [m/s] at t (N,) seconds since t0."""
        return self.pos(t, 1)

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        """Body acceleration in W (N, 3) [m/s^2] at t (N,) seconds since t0."""
        return self.pos(t, 2)

    def quaternion(self, t: np.ndarray) -> np.ndarray:
        """Body-to-world unit quaternions (w, x, y, z) (N, 4) at t (N,) seconds since t0."""
        s = self.quat(t)
        return s / np.linalg.norm(s, axis=-1, keepdims=True)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        """R_W_B (N, 3, 3) at t (N,) seconds since t0."""
        return quat_wxyz_to_rot(self.quat(t))

    def angular_velocity_body(self, t: np.ndarray) -> np.ndarray:
        """omega_B [rad/s] (..., 3)."""
        s = self.quat(t)
        sd = self.quat(t, 1)
        n = np.linalg.norm(s, axis=-1, keepdims=True)
        q = s / n
        qd = sd / n - s * (np.sum(s * sd, axis=-1, keepdims=True) / n**3)
        conj = q * np.array([1.0, -1.0, -1.0, -1.0])
        return 2.0 * quat_multiply_wxyz(conj, qd)[..., 1:]

    def specific_force_body(self, t: np.ndarray, g_W: np.ndarray) -> np.ndarray:
        """f_B = R_W_B^T (a_W - g_W) [m/s^2] (..., 3)."""
        R = self.rotation(t)
        a = self.acceleration(t) - np.asarray(g_W, float)
        return np.einsum("...ji,...j->...i", R, a)


def rotations_to_quats(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of rotations (N, 3, 3), signs made continuous along N (for
    spline fitting)."""
    return _sign_continuous(rot_to_quat_wxyz(R))
