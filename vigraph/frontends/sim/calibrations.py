"""Built-in sensor calibrations for the simulator (published EuRoC and TUM-VI values), so a
fresh clone simulates realistic data without any dataset on disk."""

from __future__ import annotations

import numpy as np

from ...types import CameraModel

# EuRoC MAV cam0 (MT9M034), T_BS = camera in the IMU frame.
EUROC_CAM0_T_B_C = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])
EUROC_CAM0 = dict(width=752, height=480, fx=458.654, fy=457.296, cx=367.215, cy=248.375,
                  distortion="radtan",
                  coeffs=[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])

# TUM-VI cam0 (512x512, equidistant); Kalibr gives T_cam_imu, vigraph wants T_B_C = inverse.
TUMVI_CAM0_T_C_B = np.array([
    [-0.9995250378696743, 0.029615343885863205, -0.008522328211654736, 0.04727988224914392],
    [0.0075019185074052044, -0.03439736061393144, -0.9993800792498829, -0.047443232143367084],
    [-0.02989013031643309, -0.998969345370175, 0.03415885127385616, -0.0681999605066297],
    [0.0, 0.0, 0.0, 1.0]])
TUMVI_CAM0 = dict(width=512, height=512, fx=190.97847715128717, fy=190.9733070521226,
                  cx=254.93170605935475, cy=256.8974428996504, distortion="equidistant",
                  coeffs=[0.0034823894022493434, 0.0007150348452162257,
                          -0.0020532361418706202, 0.00020293673591811182])

# A hand-held RGB-D device's colour camera (RealSense-class: 1280x720, about 70 deg wide,
# rolling shutter, no distortion model), mounted as EuRoC's cam0 so replayed rooms stay in view.
HANDHELD_CAM0 = dict(width=1280, height=720, fx=910.0, fy=910.0, cx=640.0, cy=360.0,
                     distortion="radtan", coeffs=[0.0, 0.0, 0.0, 0.0])

# EuRoC imu0 (ADIS16448) noise: see config.ImuSimConfig defaults.


def _orthonormal(T: np.ndarray) -> np.ndarray:
    T = T.copy()
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ Vt
    return T


def camera_model(name: str, rate_hz: float) -> CameraModel:
    """'euroc' | 'tumvi' | 'pinhole' (EuRoC intrinsics and extrinsics, no distortion) |
    'ideal' (EuRoC intrinsics, no distortion, camera at the IMU with optical axis = body z) |
    'handheld' (1280x720 pinhole of a RealSense-class device, EuRoC's extrinsics)."""
    if name == "euroc":
        return CameraModel(**EUROC_CAM0, T_B_C=_orthonormal(EUROC_CAM0_T_B_C), rate_hz=rate_hz)
    if name == "tumvi":
        T = np.linalg.inv(_orthonormal(TUMVI_CAM0_T_C_B))
        return CameraModel(**TUMVI_CAM0, T_B_C=_orthonormal(T), rate_hz=rate_hz)
    base = {k: v for k, v in EUROC_CAM0.items() if k not in ("distortion", "coeffs")}
    if name == "pinhole":
        return CameraModel(**base, T_B_C=_orthonormal(EUROC_CAM0_T_B_C), rate_hz=rate_hz)
    if name == "handheld":
        return CameraModel(**HANDHELD_CAM0, T_B_C=_orthonormal(EUROC_CAM0_T_B_C), rate_hz=rate_hz)
    if name == "ideal":
        return CameraModel(**base, T_B_C=np.eye(4), rate_hz=rate_hz)
    from ...errors import ConfigError
    raise ConfigError(f"camera.model {name!r} is not one of euroc, tumvi, pinhole, ideal, handheld")


# The direction a miscalibration turns the camera about (skew to every axis) and moves it along.
MISCALIBRATION_AXIS = np.array([1.0, -0.6, 0.4]) / np.linalg.norm([1.0, -0.6, 0.4])
MISCALIBRATION_SHIFT = np.array([0.6, 0.8, 0.0])


def miscalibrated(camera: CameraModel, deg: float, m: float) -> CameraModel:
    """``camera`` with its extrinsics T_B_C turned by ``deg`` about a skew axis and moved by ``m``
    in the body's x-y plane: a user's slightly wrong calibration (issue 25's benchmarks)."""
    import dataclasses

    from ...geometry import so3_exp
    T = camera.T_B_C.copy()
    T[:3, :3] = so3_exp(np.radians(deg) * MISCALIBRATION_AXIS) @ T[:3, :3]
    T[:3, 3] += MISCALIBRATION_SHIFT * m
    return dataclasses.replace(camera, T_B_C=T)


def extrinsics_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation [deg], translation [m]) between two T_B_C."""
    from ...geometry import so3_log
    return (float(np.degrees(np.linalg.norm(so3_log(T[:3, :3] @ T_true[:3, :3].T)))),
            float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])))
