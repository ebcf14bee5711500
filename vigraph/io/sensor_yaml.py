"""ASL sensor.yaml files (EuRoC, TUM-VI): IMU noise, camera intrinsics and extrinsics.

The files start with the OpenCV directive ``%YAML:1.0``, which PyYAML refuses; it is dropped.
``T_BS`` is the sensor-to-body transform (``T_B_S`` in vigraph's naming).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import DatasetError, yaml_problem
from ..types import CameraModel, ImuNoise
from .table import read_text

# distortion_model spellings found in ASL / Kalibr files -> vigraph's names
DISTORTION_ALIASES = {
    "radial-tangential": "radtan", "radtan": "radtan", "plumb_bob": "radtan",
    "equidistant": "equidistant", "fisheye": "equidistant", "kannala-brandt": "equidistant",
    "none": "none", "": "none",
}


def load_yaml(path: Path, what: str) -> dict:
    """Parse a (possibly OpenCV-flavoured) YAML file into a dict."""
    text = read_text(path, what)
    lines = text.splitlines()
    if lines and lines[0].lstrip().startswith("%YAML"):
        lines[0] = ""  # keep line numbers
    # OpenCV matrices are tagged "!!opencv-matrix": drop the tag, keep the mapping.
    body = "\n".join(lines).replace("!!opencv-matrix", "")
    try:
        doc = yaml.safe_load(body)
    except yaml.YAMLError as e:
        line, problem = yaml_problem(e)
        raise DatasetError(f"invalid YAML: {problem}", path, line) from None
    if not isinstance(doc, dict):
        raise DatasetError("expected a YAML mapping of keys to values", path)
    return doc


def require(doc: dict, key: str, path: Path) -> Any:
    """doc[key], or a DatasetError naming the key and the file."""
    if key not in doc or doc[key] is None:
        raise DatasetError(f"missing key '{key}'", path)
    return doc[key]


def as_float(doc: dict, key: str, path: Path, positive: bool = False) -> float:
    """doc[key] as a finite non-negative (``positive``: > 0) number, or a DatasetError."""
    v = require(doc, key, path)
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise DatasetError(f"key '{key}' must be a number, got {v!r}", path) from None
    if not np.isfinite(f) or (positive and f <= 0) or f < 0:
        raise DatasetError(f"key '{key}' must be a finite {'positive' if positive else 'non-negative'} "
                           f"number, got {v!r}", path)
    return f


def as_vector(doc: dict, key: str, path: Path, lengths: tuple[int, ...]) -> np.ndarray:
    """doc[key] as a vector of one of the ``lengths`` of finite numbers, or a DatasetError."""
    v = require(doc, key, path)
    try:
        arr = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise DatasetError(f"key '{key}' must be a list of numbers, got {v!r}", path) from None
    if len(arr) not in lengths or not np.all(np.isfinite(arr)):
        raise DatasetError(f"key '{key}' must hold {' or '.join(map(str, lengths))} finite numbers, "
                           f"got {len(arr)}", path)
    return arr


def parse_transform(doc: dict, key: str, path: Path) -> np.ndarray:
    """A 4x4 rigid transform given as {rows, cols, data} (ASL) or a nested list (Kalibr)."""
    v = require(doc, key, path)
    data = v.get("data") if isinstance(v, dict) else v
    if data is None:
        raise DatasetError(f"key '{key}' has no 'data'", path)
    try:
        T = np.asarray(data, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        raise DatasetError(f"key '{key}' must be a 4x4 matrix (16 numbers)", path) from None
    if not np.all(np.isfinite(T)):
        raise DatasetError(f"key '{key}' has non-finite entries", path)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise DatasetError(f"key '{key}' is not a rigid transform (rotation block not orthonormal)",
                           path)
    # Re-orthonormalise: files carry ~1e-9 rounding.
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    T[3] = [0, 0, 0, 1]
    return T


def read_imu_yaml(path: Path) -> tuple[ImuNoise, np.ndarray]:
    """(ImuNoise, T_Body_Imu 4x4) from imu0/sensor.yaml."""
    doc = load_yaml(path, "IMU sensor.yaml")
    noise = ImuNoise(
        # a white noise of 0 is no sensor's, and every estimator weighs the IMU by its inverse
        gyro_noise_density=as_float(doc, "gyroscope_noise_density", path, positive=True),
        accel_noise_density=as_float(doc, "accelerometer_noise_density", path, positive=True),
        gyro_random_walk=as_float(doc, "gyroscope_random_walk", path),
        accel_random_walk=as_float(doc, "accelerometer_random_walk", path),
        rate_hz=as_float(doc, "rate_hz", path, positive=True),
    )
    return noise, parse_transform(doc, "T_BS", path)


def read_camera_yaml(path: Path, T_Body_Imu: np.ndarray | None = None) -> CameraModel:
    """CameraModel from cam0/sensor.yaml; T_B_C is expressed in the IMU frame B.

    ASL's T_BS of a camera is relative to the dataset's body frame; if the IMU is not at the
    body origin (imu0 T_BS != I), ``T_B_C = inv(T_Body_Imu) T_Body_Cam``.
    """
    doc = load_yaml(path, "camera sensor.yaml")
    T_body_cam = parse_transform(doc, "T_BS", path)
    if T_Body_Imu is not None:
        T_body_cam = np.linalg.inv(T_Body_Imu) @ T_body_cam
    model = str(require(doc, "camera_model", path)).lower()
    if model != "pinhole":
        raise DatasetError(f"camera_model '{model}' is not supported (only 'pinhole')", path)
    res = as_vector(doc, "resolution", path, (2,))
    fx, fy, cx, cy = as_vector(doc, "intrinsics", path, (4,))
    dist_name = str(doc.get("distortion_model", "none") or "none").lower()
    if dist_name not in DISTORTION_ALIASES:
        raise DatasetError(f"distortion_model '{dist_name}' is not supported "
                           f"(radial-tangential, equidistant or none)", path)
    dist = DISTORTION_ALIASES[dist_name]
    if dist == "none":
        coeffs = np.zeros(0)
        if "distortion_coefficients" in doc and np.any(np.asarray(doc["distortion_coefficients"] or [], float)):
            raise DatasetError("distortion_model is none but distortion_coefficients are non-zero", path)
    else:
        coeffs = as_vector(doc, "distortion_coefficients", path, (4, 5) if dist == "radtan" else (4,))
    rate = float(doc.get("rate_hz", 0.0) or 0.0)
    try:
        return CameraModel(int(res[0]), int(res[1]), fx, fy, cx, cy, dist, coeffs, T_body_cam, rate)
    except ValueError as e:
        raise DatasetError(str(e), path) from None


def imu_yaml_text(noise: ImuNoise, T_BS: np.ndarray | None = None, comment: str = "") -> str:
    """sensor.yaml text for an IMU, in the ASL layout."""
    T = np.eye(4) if T_BS is None else T_BS
    return (
        "%YAML:1.0\n"
        "sensor_type: imu\n"
        f"comment: {comment or 'vigraph'}\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: {_fmt_list(T.reshape(-1))}\n"
        f"rate_hz: {noise.rate_hz:g}\n"
        f"gyroscope_noise_density: {noise.gyro_noise_density!r}\n"
        f"gyroscope_random_walk: {noise.gyro_random_walk!r}\n"
        f"accelerometer_noise_density: {noise.accel_noise_density!r}\n"
        f"accelerometer_random_walk: {noise.accel_random_walk!r}\n"
    )


_DIST_FILE_NAMES = {"radtan": "radial-tangential", "equidistant": "equidistant", "none": "none"}


def camera_yaml_text(cam: CameraModel, comment: str = "") -> str:
    """sensor.yaml text for a camera, in the ASL layout (T_BS = the camera in the IMU frame)."""
    return (
        "%YAML:1.0\n"
        "sensor_type: camera\n"
        f"comment: {comment or 'vigraph'}\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: {_fmt_list(cam.T_B_C.reshape(-1))}\n"
        f"rate_hz: {cam.rate_hz:g}\n"
        f"resolution: [{cam.width}, {cam.height}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: {_fmt_list([cam.fx, cam.fy, cam.cx, cam.cy])}\n"
        f"distortion_model: {_DIST_FILE_NAMES[cam.distortion]}\n"
        f"distortion_coefficients: {_fmt_list(cam.coeffs)}\n"
        + (f"line_delay: {cam.line_delay_s!r}  # rolling shutter: row v at t + v * line_delay [s]\n"
           if cam.readout_s > 0 else "")
    )


def _fmt_list(values) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"
