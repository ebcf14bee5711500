"""SO(3) / SE(3) helpers.

Conventions (docs/architecture.md): rotation matrices act on column vectors, ``T_A_B`` maps coordinates in
B into A (``p_A = R_A_B p_B + t_A_B``). Quaternions are Hamilton, unit, and appear only at the
boundary: ``wxyz`` (EuRoC) or ``xyzw`` (TUM). Every function accepts stacked inputs
(leading dimensions ``...``).

Exp/log follow the usual Rodrigues formulas; the log goes through the quaternion
(``phi = 2 atan2(|q_v|, q_w) q_v / |q_v|``) so it is accurate near 0 and near pi alike.
"""

from __future__ import annotations

import math

import numpy as np

# Below this angle [rad] the Rodrigues coefficients switch to their Taylor series.
_SMALL_ANGLE = 1e-5


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``. (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcast), as np.cross without its per-call overhead (10x on
    the small stacks of the initialisation's inner loops)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def tangent_basis(b: np.ndarray) -> np.ndarray:
    """(m, 2, 3): two unit vectors orthogonal to each unit vector b (m, 3), and to each other."""
    e = np.zeros_like(b)
    e[np.arange(len(b)), np.argmin(np.abs(b), axis=1)] = 1.0
    u1 = cross(b, e)
    u1 /= np.linalg.norm(u1, axis=1, keepdims=True)
    u2 = cross(b, u1)
    return np.stack([u1, u2], axis=1)


def _rodrigues_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3, Taylor-safe at 0."""
    theta = np.asarray(theta, dtype=float)
    small = theta < _SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    s, co, t2 = np.sin(t), np.cos(t), t * t
    a, b, c = s / t, (1.0 - co) / t2, (t - s) / (t2 * t)
    if np.any(small):  # the series (only where needed: the common case skips three wheres)
        th2 = theta * theta
        a = np.where(small, 1.0 - th2 / 6.0, a)
        b = np.where(small, 0.5 - th2 / 24.0, b)
        c = np.where(small, 1.0 / 6.0 - th2 / 120.0, c)
    return a, b, c


def rodrigues_into(x: float, y: float, z: float, out: np.ndarray) -> None:
    """out (3, 3) = Exp([x, y, z]) by Rodrigues (the series below _SMALL_ANGLE), in scalar
    arithmetic: so3_exp runs it for one vector (numpy's per-call cost dominates at 3 x 3), and
    inertial_kernels compiles this same function (numba) for its loops."""
    th2 = x * x + y * y + z * z
    th = math.sqrt(th2)
    if th < _SMALL_ANGLE:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    d = 1.0 - b * th2
    out[0, 0], out[0, 1], out[0, 2] = d + b * x * x, b * x * y - a * z, b * x * z + a * y
    out[1, 0], out[1, 1], out[1, 2] = b * x * y + a * z, d + b * y * y, b * y * z - a * x
    out[2, 0], out[2, 1], out[2, 2] = b * x * z - a * y, b * y * z + a * x, d + b * z * z


def _so3_exp_one(phi: np.ndarray) -> np.ndarray:
    out = np.empty((3, 3))
    rodrigues_into(float(phi[0]), float(phi[1]), float(phi[2]), out)
    return out


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Exponential map so(3) -> SO(3). (..., 3) -> (..., 3, 3).

    Rodrigues: I + a [phi]x + b [phi]x^2 with [phi]x^2 = phi phi^T - |phi|^2 I."""
    phi = np.asarray(phi, dtype=float)
    if phi.shape == (3,):
        return _so3_exp_one(phi)
    th2 = np.einsum("...i,...i->...", phi, phi)
    a, b, _ = _rodrigues_coeffs(np.sqrt(th2))
    a, b = a[..., None, None], b[..., None, None]
    out = (b * phi[..., :, None]) * phi[..., None, :]
    diag = 1.0 - b[..., 0, 0] * th2
    out[..., 0, 0] += diag
    out[..., 1, 1] += diag
    out[..., 2, 2] += diag
    ap = a[..., 0, 0, None] * phi
    out[..., 0, 1] -= ap[..., 2]
    out[..., 0, 2] += ap[..., 1]
    out[..., 1, 0] += ap[..., 2]
    out[..., 1, 2] -= ap[..., 0]
    out[..., 2, 0] -= ap[..., 1]
    out[..., 2, 1] += ap[..., 0]
    return out


def so3_log(R: np.ndarray) -> np.ndarray:
    """Logarithm SO(3) -> so(3), angle in [0, pi]. (..., 3, 3) -> (..., 3)."""
    q = rot_to_quat_wxyz(R)
    w = q[..., 0]
    v = q[..., 1:]
    # q and -q are the same rotation: take w >= 0 so the angle is <= pi.
    sign = np.where(w < 0, -1.0, 1.0)
    w = w * sign
    v = v * sign[..., None]
    vn = np.linalg.norm(v, axis=-1)
    theta = 2.0 * np.arctan2(vn, w)
    small = vn < 1e-12
    scale = np.where(small, 2.0 / np.where(w == 0, 1.0, w), theta / np.where(small, 1.0, vn))
    return v * scale[..., None]


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3): Exp(phi + d) ~= Exp(phi) Exp(Jr(phi) d). (..., 3) -> (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    _, b, c = _rodrigues_coeffs(theta)
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye - b[..., None, None] * K + c[..., None, None] * (K @ K)


def left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): Jl(phi) = Jr(-phi)."""
    return right_jacobian(-np.asarray(phi, dtype=float))


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`right_jacobian`. (..., 3) -> (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < _SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    # d = 1/t^2 - (1 + cos t) / (2 t sin t); Taylor 1/12 + t^2/720
    d = np.where(small, 1.0 / 12.0 + theta**2 / 720.0,
                 1.0 / (t * t) - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t)))
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + 0.5 * K + d[..., None, None] * (K @ K)


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), for matrices that lost orthogonality. (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


# --- quaternions -------------------------------------------------------------------------

def quat_wxyz_to_rot(q: np.ndarray) -> np.ndarray:
    """Unit (or unnormalised) quaternion w,x,y,z -> rotation matrix. (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("zero-norm quaternion")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion w,x,y,z with w >= 0. (..., 3, 3) -> (..., 4)."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    from scipy.spatial.transform import Rotation  # (imported here: 0.27 s that the KLT's process skips)
    xyzw = Rotation.from_matrix(flat).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def quat_xyzw_to_rot(q: np.ndarray) -> np.ndarray:
    """Quaternion x,y,z,w (TUM order) -> rotation matrix."""
    q = np.asarray(q, dtype=float)
    return quat_wxyz_to_rot(np.concatenate([q[..., 3:], q[..., :3]], axis=-1))


def rot_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> quaternion x,y,z,w (TUM order), w >= 0."""
    q = rot_to_quat_wxyz(R)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_multiply_wxyz(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of w,x,y,z quaternions. (..., 4)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


# --- SE(3) --------------------------------------------------------------------------------

def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous 4x4 matrix from R (..., 3, 3) and t (..., 3)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (..., 4, 4): T_B_A from T_A_B."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return se3(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def se3_compose(T_A_B: np.ndarray, T_B_C: np.ndarray) -> np.ndarray:
    """T_A_C = T_A_B T_B_C. (..., 4, 4)."""
    return np.asarray(T_A_B, dtype=float) @ np.asarray(T_B_C, dtype=float)


def adjoint(T: np.ndarray) -> np.ndarray:
    """The 6x6 adjoint of T for [rotation, translation] tangents: Exp(Ad xi) T = T Exp(xi)."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def transform_points(T_A_B: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """p_A = R_A_B p_B + t_A_B for points (..., 3)."""
    T_A_B = np.asarray(T_A_B, dtype=float)
    return np.asarray(p_B, dtype=float) @ T_A_B[:3, :3].T + T_A_B[:3, 3]


def interpolate_poses(t_query_ns: np.ndarray, t_ns: np.ndarray, R: np.ndarray,
                      p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose at arbitrary times: slerp for rotation, linear for position.

    Parameters
    ----------
    t_query_ns : (M,) int64 query times [ns], each within [t_ns[0], t_ns[-1]].
    t_ns : (N,) int64 strictly increasing sample times [ns].
    R : (N, 3, 3) rotations, p : (N, 3) positions at t_ns.

    Returns
    -------
    (R_q (M, 3, 3), p_q (M, 3)).

    Raises
    ------
    ValueError if a query lies outside the sampled interval (no extrapolation).
    """
    t_query_ns = np.asarray(t_query_ns, dtype=np.int64)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if t_query_ns.size and (t_query_ns.min() < t_ns[0] or t_query_ns.max() > t_ns[-1]):
        raise ValueError("interpolation query outside the sampled time range")
    # Work in float seconds relative to the first sample: int64 ns are exact, the offset
    # keeps doubles at sub-ns resolution over days.
    tq = (t_query_ns - t_ns[0]).astype(float) * 1e-9
    ts = (t_ns - t_ns[0]).astype(float) * 1e-9
    if len(t_ns) == 1:
        return np.repeat(np.asarray(R, float), len(tq), axis=0), np.repeat(np.asarray(p, float), len(tq), axis=0)
    from scipy.spatial.transform import Rotation, Slerp
    slerp = Slerp(ts, Rotation.from_matrix(np.asarray(R, dtype=float)))
    R_q = slerp(tq).as_matrix()
    p = np.asarray(p, dtype=float)
    p_q = np.stack([np.interp(tq, ts, p[:, k]) for k in range(3)], axis=-1)
    return R_q, p_q
