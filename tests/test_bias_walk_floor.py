"""The smoother's floor on the IMU bias random walks (backends/smoother/factors.py,
docs/smoother.md "Bias random-walk floor"): GTSAM's Cholesky takes a bias pivot that keeps less
than 2^-24 of its diagonal as undetermined; a random walk far stiffer than what else is known of
the bias (a restart's prior) makes every update fail."""

from importlib import metadata

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")
from gtsam.symbol_shorthand import B, V, X  # noqa: E402

from vigraph.backends.smoother.factors import (BIAS_WALK_MARGIN, BIAS_WALK_MIN_DT_S, RESTART_SIGMAS,  # noqa: E402
                                               bias_walk_floor, bias_walks, imu_params)
from vigraph.types import ImuNoise  # noqa: E402

# A consumer device's camchain (the real hand-held slice's): gyroscope_random_walk 2.6e-6.
STIFF = ImuNoise(gyro_noise_density=3.74e-5, accel_noise_density=0.02, gyro_random_walk=2.6e-6,
                 accel_random_walk=0.0245, rate_hz=200.0)
EUROC = ImuNoise(gyro_noise_density=1.6968e-4, accel_noise_density=2.0e-3, gyro_random_walk=1.9393e-5,
                 accel_random_walk=3.0e-3, rate_hz=200.0)


def test_floor_follows_from_the_pivot_test():
    floor = bias_walk_floor()
    for name, key in (("gyro_random_walk", "bg"), ("accel_random_walk", "ba")):
        # the pivot of a bias known to its prior sigma: 1/sigma^2 of a diagonal 1/(rw^2 dt)
        ratio = (floor[name] ** 2 * BIAS_WALK_MIN_DT_S) / RESTART_SIGMAS[key] ** 2
        assert ratio == pytest.approx(BIAS_WALK_MARGIN ** 2) and ratio > 2.0 ** -24


def test_only_walks_below_the_floor_are_raised():
    used, raised = bias_walks(EUROC)
    assert raised == {} and used["gyro_random_walk"] == EUROC.gyro_random_walk
    used, raised = bias_walks(STIFF)
    assert set(raised) == {"gyro_random_walk"}
    assert raised["gyro_random_walk"] == (STIFF.gyro_random_walk, bias_walk_floor()["gyro_random_walk"])
    assert used["accel_random_walk"] == STIFF.accel_random_walk


def _restart_graph(params, dt=0.1, n=20):
    """A restart's graph: priors on X0, V0, B0 (RESTART_SIGMAS), one CombinedImuFactor at rest."""
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    for _ in range(n):
        pim.integrateMeasurement(np.array([0.0, 0.0, 9.81]), np.zeros(3), dt / n)
    g = gtsam.NonlinearFactorGraph()
    s = RESTART_SIGMAS
    g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, s["rot"]), np.full(3, s["pos"])])))
    g.add(gtsam.PriorFactorVector(V(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, s["vel"])))
    g.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, s["ba"]), np.full(3, s["bg"])])))
    g.add(gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim))
    v = gtsam.Values()
    for j in (0, 1):
        v.insert(X(j), gtsam.Pose3())
        v.insert(V(j), np.zeros(3))
        v.insert(B(j), gtsam.imuBias.ConstantBias())
    return g.linearize(v)


def _eliminate(lin) -> None:
    # the order that failed on the device: the poses and velocities first, the newer bias before the older
    lin.eliminateMultifrontal(gtsam.Ordering([X(1), X(0), V(1), V(0), B(1), B(0)]))


def test_floored_walk_eliminates_where_the_stated_one_may_not():
    # with the floor, the restart's graph eliminates in the order that failed
    _eliminate(_restart_graph(imu_params(STIFF, 9.81, 1e-4)))
    raw = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    raw.setGyroscopeCovariance(STIFF.gyro_noise_density ** 2 * np.eye(3))
    raw.setAccelerometerCovariance(STIFF.accel_noise_density ** 2 * np.eye(3))
    raw.setBiasOmegaCovariance(STIFF.gyro_random_walk ** 2 * np.eye(3))
    raw.setBiasAccCovariance(STIFF.accel_random_walk ** 2 * np.eye(3))
    raw.setIntegrationCovariance(1e-8 * np.eye(3))
    # the stated walk: the bias pivot keeps 1/sigma^2 of 1/(rw^2 dt), ~2.7e-8 < 2^-24
    kept = (STIFF.gyro_random_walk ** 2 * 0.1) / RESTART_SIGMAS["bg"] ** 2
    assert kept < 2.0 ** -24
    version = tuple(int(x) for x in metadata.version("gtsam").split(".")[:2])
    if version >= (4, 3):  # the normalised pivot test of GTSAM 4.3
        with pytest.raises(RuntimeError, match="Indeterminant|Indeterminate"):
            _eliminate(_restart_graph(raw))


def test_marginals_fall_back_to_a_time_ordered_bayes_tree(monkeypatch):
    """factors.marginals: when GTSAM's Marginals (COLAMD) takes the system as undetermined, a
    Bayes tree eliminated in time order answers the same joint queries, with the same numbers
    (here against GTSAM's own Marginals, where it passes)."""
    from vigraph.backends.smoother import factors
    lin = _restart_graph(imu_params(STIFF, 9.81, 1e-4))
    values = gtsam.Values()
    for j in (0, 1):
        values.insert(X(j), gtsam.Pose3())
        values.insert(V(j), np.zeros(3))
        values.insert(B(j), gtsam.imuBias.ConstantBias())
    exact = factors.joint_covariances(gtsam.Marginals(lin, values), [0, 1])

    class Refusing:
        def __init__(self, *args):
            raise RuntimeError("Indeterminant linear system (refused)")

    monkeypatch.setattr(factors.gtsam, "Marginals", Refusing)
    tree = factors.marginals(lin, values)
    assert isinstance(tree, gtsam.GaussianBayesTree)
    for j, C in factors.joint_covariances(tree, [0, 1]).items():
        scale = np.sqrt(np.outer(np.diag(exact[j]), np.diag(exact[j])))
        np.testing.assert_allclose(C / scale, exact[j] / scale, atol=1e-6)
