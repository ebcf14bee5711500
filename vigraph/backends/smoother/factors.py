"""GTSAM factors of the smoother: IMU preintegration (CombinedImuFactor), smart projection
factors, priors. The only package (with runner.py) that imports gtsam.

IMU: PreintegrationCombinedParams.MakeSharedU(g) (z up), continuous-time covariances
density^2 I (DESIGN.md), bias random walks random_walk^2 I. The readings are integrated
with midpoint values (the cubic through the neighbouring samples, as in vigraph.init), which
makes GTSAM's constant-reading step second-order accurate on real, instantaneous samples.

Vision: SmartProjectionPoseFactorCal3DS2 on raw pixels for radial-tangential cameras, and
SmartProjectionPoseFactorCal3_S2 on undistorted pixels (f x + c with the camera's f, c) for the
other models; body_P_sensor = T_B_C; ZERO_ON_DEGENERACY, a landmark distance threshold and
dynamic outlier rejection.
"""

from __future__ import annotations

import numpy as np

import gtsam

from ...camera import undistort_points
from ...geometry import so3_exp
from ...config import SmootherConfig
from ...init.preintegration import interp_readings
from ...types import CameraModel, ImuNoise, ImuSamples


def imu_params(noise: ImuNoise, gravity: float, integration_sigma: float):
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity)
    I3 = np.eye(3)
    p.setGyroscopeCovariance(noise.gyro_noise_density ** 2 * I3)
    p.setAccelerometerCovariance(noise.accel_noise_density ** 2 * I3)
    p.setBiasOmegaCovariance(noise.gyro_random_walk ** 2 * I3)
    p.setBiasAccCovariance(noise.accel_random_walk ** 2 * I3)
    p.setIntegrationCovariance(integration_sigma ** 2 * I3)
    return p


class ImuStream:
    """Preintegration between arbitrary times from the IMU samples: each sample interval is
    split into ``substeps`` equal steps, each integrated with the reading at its midpoint (the
    cubic through the nearby samples) and the acceleration turned to the step's midpoint
    attitude, so GTSAM's constant-reading step becomes a midpoint rule."""

    def __init__(self, imu: ImuSamples, params, substeps: int = 2):
        self.imu = imu
        self.params = params
        self.substeps = max(1, int(substeps))
        self._y = np.hstack([imu.gyro, imu.accel])

    def preintegrate(self, t0: int, t1: int, bias) -> "gtsam.PreintegratedCombinedMeasurements":
        imu = self.imu
        inside = (imu.t_ns > t0) & (imu.t_ns < t1)
        grid = np.concatenate([[t0], imu.t_ns[inside], [t1]])
        lo = max(0, int(np.searchsorted(imu.t_ns, t0)) - 3)
        hi = min(len(imu), int(np.searchsorted(imu.t_ns, t1, side="right")) + 3)
        m = self.substeps
        frac = (np.arange(m) + 0.5) / m
        mid = (grid[:-1, None] + np.round(np.diff(grid)[:, None] * frac).astype(np.int64)).reshape(-1)
        y = interp_readings(imu.t_ns[lo:hi], self._y[lo:hi], mid)
        dt = np.repeat(np.diff(grid) * 1e-9 / m, m)
        # GTSAM rotates a step's acceleration with the rotation at the START of the step (first
        # order); turning the reading by half the step's (bias-corrected) rotation makes it the
        # midpoint rotation, i.e. a second-order step
        w = y[:, :3] - bias.gyroscope()
        a = y[:, 3:] - bias.accelerometer()
        a_mid = np.einsum("nij,nj->ni", so3_exp(0.5 * w * dt[:, None]), a) + bias.accelerometer()
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        for k in range(len(dt)):
            if dt[k] > 0:
                pim.integrateMeasurement(a_mid[k], y[k, :3], dt[k])
        return pim


class Projection:
    """Builds smart factors and converts raw pixels for them."""

    def __init__(self, cam: CameraModel, cfg: SmootherConfig):
        self.cam = cam
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_noise)
        self.params = gtsam.SmartProjectionParams()
        self.params.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
        self.params.setLinearizationMode(gtsam.LinearizationMode.HESSIAN)
        self.params.setLandmarkDistanceThreshold(cfg.landmark_distance_threshold)
        self.params.setDynamicOutlierRejectionThreshold(cfg.outlier_threshold)
        self.params.setRankTolerance(cfg.rank_tolerance)
        self.body_P_sensor = gtsam.Pose3(cam.T_B_C)
        if cam.distortion == "radtan":
            c = list(cam.coeffs) + [0.0] * (5 - len(cam.coeffs))
            if abs(c[4]) > 0:
                raise ValueError("Cal3DS2 has no k3: radial-tangential with k3 is not supported")
            self.K = gtsam.Cal3DS2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy, c[0], c[1], c[2], c[3])
            self._cls = gtsam.SmartProjectionPoseFactorCal3DS2
            self.raw = True
        else:
            self.K = gtsam.Cal3_S2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy)
            self._cls = gtsam.SmartProjectionPoseFactorCal3_S2
            self.raw = False

    def pixels(self, uv: np.ndarray) -> np.ndarray:
        """What the factors measure: raw pixels (Cal3DS2) or undistorted pixels (Cal3_S2)."""
        if self.raw:
            return np.asarray(uv, float)
        xy = undistort_points(self.cam, uv)
        return xy * [self.cam.fx, self.cam.fy] + [self.cam.cx, self.cam.cy]

    def factor(self, obs):
        """A smart factor from [(key, pixel (2,))]."""
        f = self._cls(self.noise, self.K, self.body_P_sensor, self.params)
        for key, z in obs:
            f.add(gtsam.Point2(float(z[0]), float(z[1])), key)
        return f


def bias(b_a, b_g):
    return gtsam.imuBias.ConstantBias(np.asarray(b_a, float), np.asarray(b_g, float))


def pose(R, p):
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R, float)), np.asarray(p, float))


def gaussian(cov: np.ndarray):
    cov = 0.5 * (cov + cov.T)
    return gtsam.noiseModel.Gaussian.Covariance(cov)
