import numpy as np
import pytest

from vigraph.camera import distort_normalized, in_image, project, undistort_points, unproject
from vigraph.frontends.sim.calibrations import camera_model
from vigraph.types import CameraModel

# The requirement: pixel -> ray -> pixel over the whole image within 1e-9 px.
ROUND_TRIP_PX = 1e-9
# Central differences with h = 1e-6 on functions of unit scale.
NUMERIC = 1e-6

MODELS = ["euroc", "tumvi", "pinhole"]


def pixel_grid(cam, step=4):
    u, v = np.meshgrid(np.arange(0, cam.width, step, dtype=float), np.arange(0, cam.height, step, dtype=float))
    return np.column_stack([u.ravel(), v.ravel()])


@pytest.mark.parametrize("name", MODELS)
def test_round_trip_over_whole_image(name):
    cam = camera_model(name, 20.0)
    uv = pixel_grid(cam)
    if name == "tumvi":  # the fisheye's corners lie outside its image circle
        r = np.hypot(uv[:, 0] - cam.cx, uv[:, 1] - cam.cy)
        uv = uv[r < 0.5 * cam.width]
    rays = unproject(cam, uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-14)
    back = project(cam, rays * 3.7)
    err = np.abs(back - uv).max()
    assert err <= ROUND_TRIP_PX, err


def test_equidistant_beyond_ninety_degrees():
    cam = camera_model("tumvi", 20.0)
    p = np.array([[1.0, 0.2, -0.1], [0.0, 1.0, -0.3]])  # behind the image plane
    uv = project(cam, p)
    assert np.all(np.isfinite(uv))
    np.testing.assert_allclose(unproject(cam, uv), p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-12)


@pytest.mark.parametrize("name", MODELS)
def test_projection_jacobian_numeric(name, rng):
    cam = camera_model(name, 20.0)
    P = np.column_stack([rng.uniform(-1, 1, (20, 2)), rng.uniform(1.5, 4, 20)])
    P = np.vstack([P, [[0.0, 0.0, 2.0], [1e-12, -1e-12, 1.0]]])  # on and next to the axis
    _, J = project(cam, P, jacobian=True)
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        num = (project(cam, P + d) - project(cam, P - d)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, atol=NUMERIC * cam.fx)


@pytest.mark.parametrize("name", MODELS)
def test_distortion_jacobian_numeric(name, rng):
    cam = camera_model(name, 20.0)
    xy = rng.uniform(-0.6, 0.6, (30, 2))
    _, J = distort_normalized(cam, xy, jacobian=True)
    h = 1e-6
    for k in range(2):
        d = np.zeros(2)
        d[k] = h
        num = (distort_normalized(cam, xy + d) - distort_normalized(cam, xy - d)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, atol=NUMERIC)


def test_undistort_points_is_normalised_plane():
    cam = camera_model("euroc", 20.0)
    P = np.array([[0.3, -0.2, 2.0], [-1.0, 0.5, 3.0]])
    xy = undistort_points(cam, project(cam, P))
    np.testing.assert_allclose(xy, P[:, :2] / P[:, 2:], atol=1e-12)


def test_radtan_known_value():
    # x = 0.1, y = -0.2 by hand: r2 = 0.05
    cam = CameraModel(100, 100, 1.0, 1.0, 0.0, 0.0, "radtan", [0.1, 0.01, 0.001, 0.002])
    r2 = 0.05
    radial = 1 + 0.1 * r2 + 0.01 * r2 ** 2
    xd = 0.1 * radial + 2 * 0.001 * 0.1 * -0.2 + 0.002 * (r2 + 2 * 0.01)
    yd = -0.2 * radial + 0.001 * (r2 + 2 * 0.04) + 2 * 0.002 * 0.1 * -0.2
    np.testing.assert_allclose(distort_normalized(cam, [[0.1, -0.2]])[0], [xd, yd], atol=1e-15)


def test_in_image_and_behind_camera():
    cam = camera_model("euroc", 20.0)
    uv = project(cam, [[0, 0, -1.0]])
    assert not in_image(cam, uv)[0]
    assert in_image(cam, [[cam.cx, cam.cy]])[0]
    assert not in_image(cam, [[-0.5, 10]])[0]


def test_camera_model_validation():
    with pytest.raises(ValueError, match="distortion"):
        CameraModel(10, 10, 1, 1, 5, 5, "fisheye62", [])
    with pytest.raises(ValueError, match="coefficients"):
        CameraModel(10, 10, 1, 1, 5, 5, "radtan", [0.1])
    with pytest.raises(ValueError, match="rotation"):
        CameraModel(10, 10, 1, 1, 5, 5, "none", [], T_B_C=np.diag([1.0, 2, 1, 1]))


@pytest.mark.parametrize("name", MODELS)
def test_intrinsics_jacobian_numeric(name, rng):
    """d uv / d [fx, fy, cx, cy, coeffs] (camera.intrinsics_jacobian, the MSCKF's intrinsics
    columns) against central differences of the projection."""
    from vigraph.camera import intrinsics_jacobian, intrinsics_vector, with_intrinsics
    cam = camera_model(name, 20.0)
    P = np.column_stack([rng.uniform(-1, 1, (20, 2)), rng.uniform(2, 5, 20)])
    J = intrinsics_jacobian(cam, P)
    assert J.shape == (20, 2, 4 + len(cam.coeffs))
    for j in range(J.shape[2]):
        h = np.zeros(J.shape[2])
        h[j] = 1e-6
        num = (project(with_intrinsics(cam, h), P) - project(with_intrinsics(cam, -h), P)) / 2e-6
        np.testing.assert_allclose(J[:, :, j], num, atol=1e-4 * max(1.0, np.abs(num).max()))
    assert np.allclose(intrinsics_vector(with_intrinsics(cam, np.ones(J.shape[2]))), intrinsics_vector(cam) + 1)
