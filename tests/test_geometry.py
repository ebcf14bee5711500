import numpy as np
import pytest

from vigraph import geometry as g

# Round trips are exact up to double rounding.
TIGHT = 1e-12
# Central differences with step 1e-6 are accurate to ~1e-8.
NUMERIC = 1e-7


def random_rotvecs(rng, n, max_angle=np.pi):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, (n, 1))


def test_skew_is_cross_product(rng):
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b), atol=TIGHT)


@pytest.mark.parametrize("scale", [1e-12, 1e-7, 1e-3, 1.0, np.pi - 1e-6, np.pi - 1e-10])
def test_exp_log_round_trip_near_zero_and_pi(rng, scale):
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    phi = axis * scale
    R = g.so3_exp(phi)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    back = g.so3_log(R)
    if scale < np.pi - 1e-3:
        np.testing.assert_allclose(back, phi, atol=1e-9 * max(1, scale))
    else:  # at pi, phi and -phi are the same rotation
        np.testing.assert_allclose(g.so3_exp(back), R, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(back, axis=1), scale, atol=1e-7)


def test_exp_matches_scipy(rng):
    from scipy.spatial.transform import Rotation
    phi = random_rotvecs(rng, 100)
    np.testing.assert_allclose(g.so3_exp(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-13)


def test_quaternion_orders_round_trip(rng):
    R = g.so3_exp(random_rotvecs(rng, 100))
    q = g.rot_to_quat_wxyz(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(g.quat_wxyz_to_rot(q), R, atol=TIGHT)
    qx = g.rot_to_quat_xyzw(R)
    np.testing.assert_allclose(qx[:, :3], q[:, 1:], atol=TIGHT)
    np.testing.assert_allclose(g.quat_xyzw_to_rot(qx), R, atol=TIGHT)
    # known value: 90 degrees about z
    np.testing.assert_allclose(g.quat_wxyz_to_rot([np.sqrt(0.5), 0, 0, np.sqrt(0.5)]),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=TIGHT)


def test_quat_multiply_is_rotation_composition(rng):
    R1, R2 = g.so3_exp(random_rotvecs(rng, 2))
    q = g.quat_multiply_wxyz(g.rot_to_quat_wxyz(R1), g.rot_to_quat_wxyz(R2))
    np.testing.assert_allclose(g.quat_wxyz_to_rot(q), R1 @ R2, atol=TIGHT)


def test_se3_compose_inverse(rng):
    R = g.so3_exp(random_rotvecs(rng, 2))
    t = rng.normal(size=(2, 3))
    T1, T2 = g.se3(R, t)
    np.testing.assert_allclose(g.se3_compose(T1, g.se3_inverse(T1)), np.eye(4), atol=TIGHT)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(g.transform_points(g.se3_compose(T1, T2), p),
                               g.transform_points(T1, g.transform_points(T2, p)), atol=TIGHT)


def test_right_jacobian_numeric(rng):
    for phi in random_rotvecs(rng, 5, 3.0):
        Jr = g.right_jacobian(phi)
        num = np.zeros((3, 3))
        h = 1e-6
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            num[:, k] = (g.so3_log(g.so3_exp(phi).T @ g.so3_exp(phi + d))
                         - g.so3_log(g.so3_exp(phi).T @ g.so3_exp(phi - d))) / (2 * h)
        np.testing.assert_allclose(Jr, num, atol=NUMERIC)
        np.testing.assert_allclose(g.right_jacobian_inv(phi) @ Jr, np.eye(3), atol=1e-10)
    np.testing.assert_allclose(g.right_jacobian(np.zeros(3)), np.eye(3), atol=TIGHT)


def test_interpolate_poses(rng):
    t = np.array([0, 1_000_000_000, 3_000_000_000], dtype=np.int64)
    phi = np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]])
    R = g.so3_exp(phi)
    p = np.array([[0, 0, 0], [1.0, 0, 0], [1, 2, 0.0]])
    Rq, pq = g.interpolate_poses(np.array([500_000_000, 2_000_000_000, 3_000_000_000]), t, R, p)
    np.testing.assert_allclose(g.so3_log(Rq), [[0, 0, 0.5], [0, 0, 1.5], [0, 0, 2.0]], atol=1e-12)
    np.testing.assert_allclose(pq, [[0.5, 0, 0], [1, 1, 0], [1, 2, 0]], atol=1e-12)
    with pytest.raises(ValueError):
        g.interpolate_poses(np.array([4_000_000_000]), t, R, p)


def test_project_to_so3(rng):
    R = g.so3_exp(random_rotvecs(rng, 3)) + 1e-4 * rng.normal(size=(3, 3, 3))
    Rp = g.project_to_so3(R)
    np.testing.assert_allclose(np.swapaxes(Rp, 1, 2) @ Rp, np.broadcast_to(np.eye(3), Rp.shape), atol=1e-12)
    assert np.all(np.linalg.det(Rp) > 0)


def test_rotations_on_a_grid(rng):
    """inertial.integrate_rotations (the compiled Magnus chain): exact for a constant rate
    (the Magnus vector is w h), its midpoints at h/2, one-vector so3_exp agrees with the batch,
    and fourth order for a varying rate (halving h divides the error by ~16)."""
    from vigraph.inertial import integrate_rotations
    R0 = g.so3_exp(random_rotvecs(rng, 1))[0]
    w = np.array([0.3, -1.2, 0.7])
    h = np.full(20, 0.01)
    Rg, Rm = integrate_rotations(R0, np.tile(w, (21, 1)), np.tile(w, (20, 1)), h)
    t = np.arange(21) * 0.01
    np.testing.assert_allclose(Rg, R0 @ g.so3_exp(t[:, None] * w), atol=TIGHT)
    np.testing.assert_allclose(Rm, R0 @ g.so3_exp((t[:-1] + 0.005)[:, None] * w), atol=TIGHT)
    for v in random_rotvecs(rng, 5):
        np.testing.assert_allclose(g.so3_exp(v), g.so3_exp(v[None])[0], atol=TIGHT)

    def rate(s):
        return np.column_stack([np.sin(3 * s), np.cos(5 * s), 0.5 + s])

    def final(n):  # over 1 s in n steps
        s = np.linspace(0.0, 1.0, n + 1)
        return integrate_rotations(np.eye(3), rate(s), rate(0.5 * (s[1:] + s[:-1])), np.diff(s))[0][-1]

    ref = final(4096)
    e1, e2 = (np.linalg.norm(g.so3_log(final(n).T @ ref)) for n in (16, 32))
    assert 10 < e1 / e2 < 25
