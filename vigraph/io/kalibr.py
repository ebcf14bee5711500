"""Kalibr calibration files (camchain.yaml, imu.yaml) as an alternative to ASL sensor.yaml.

camchain.yaml (``cam0`` section): ``camera_model`` (pinhole), ``intrinsics`` [fu, fv, pu, pv],
``distortion_model`` (radtan, equidistant), ``distortion_coeffs``, ``resolution`` [w, h],
``T_cam_imu`` (maps IMU coordinates into the camera: T_C_B; OpenVINS-style files give
``T_imu_cam`` = T_B_C instead) and ``timeshift_cam_imu`` (t_imu = t_cam + shift). imu.yaml
(``imu0`` section, or top level): ``gyroscope_noise_density``, ``gyroscope_random_walk``,
``accelerometer_noise_density``, ``accelerometer_random_walk``, ``update_rate``.

A value the Kalibr files give replaces the dataset's sensor.yaml value; what they leave out
is taken from sensor.yaml (some camchains carry only the extrinsics and the clock offset). IMU
noise keys found in the camchain's camera section (a hand-made file) count as the IMU's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..types import CameraModel, ImuNoise
from .sensor_yaml import DISTORTION_ALIASES, as_float, as_vector, load_yaml, parse_transform

IMU_KEYS = ("gyroscope_noise_density", "accelerometer_noise_density", "gyroscope_random_walk",
            "accelerometer_random_walk")


@dataclass(frozen=True)
class Calibration:
    """What a Kalibr calibration gives: the camera model, the IMU noise (None: keep the
    dataset's), the camera-IMU time offset timeshift_cam_imu [s] (None: not given) and which
    keys came from where (``sources``, for the run's record)."""

    camera: CameraModel
    noise: ImuNoise | None
    time_offset_s: float | None
    sources: tuple[str, ...] = ()


# The keys vigraph reads from a camchain's camera section (others, e.g. rostopic, are Kalibr's own).
CAMERA_KEYS = ("T_cam_imu", "T_imu_cam", "camera_model", "intrinsics", "distortion_model", "distortion_coeffs",
               "resolution", "timeshift_cam_imu", *IMU_KEYS)


def _section(doc: dict, name: str, path: Path, keys: tuple[str, ...]) -> dict:
    """Section ``name`` of a Kalibr file, or its top level when that holds the ``keys`` itself;
    a file with neither (a misspelt section: 'camera0:' for 'cam0:') is refused, never read as
    empty."""
    if name in doc:
        sec = doc[name]
        if not isinstance(sec, dict):
            raise DatasetError(f"'{name}' must be a mapping", path)
        return sec
    if any(k in doc for k in keys):
        return doc  # a file with the keys at the top level
    found = ", ".join(repr(k) for k in doc) or "nothing"
    raise DatasetError(f"no '{name}' section (the file holds {found}) and none of its keys at the top level "
                       f"({', '.join(keys[:4])}, ...): Kalibr names the sections {name[:-1]}0, {name[:-1]}1, ...",
                       path)


def read_calibration(camchain: str | Path, base_camera: CameraModel, base_noise: ImuNoise,
                     imu_yaml: str | Path | None = None) -> Calibration:
    """The calibration of ``camchain`` (cam0) and ``imu_yaml`` over the dataset's own
    ``base_camera`` and ``base_noise`` (module docstring)."""
    path = Path(camchain)
    if not path.is_file():
        raise DatasetError("calibration file not found", path)
    cam = _section(load_yaml(path, "Kalibr camchain"), "cam0", path, CAMERA_KEYS)
    if not any(k in cam for k in CAMERA_KEYS):
        raise DatasetError(f"the camera section holds none of the keys vigraph reads ({', '.join(CAMERA_KEYS[:8])}, "
                           f"the IMU noise keys): misspelt?", path)
    sources = []
    if "T_cam_imu" in cam:
        T_B_C = np.linalg.inv(parse_transform(cam, "T_cam_imu", path))
        sources.append("T_cam_imu")
    elif "T_imu_cam" in cam:
        T_B_C = parse_transform(cam, "T_imu_cam", path)
        sources.append("T_imu_cam")
    else:
        T_B_C = base_camera.T_B_C
    model = str(cam.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise DatasetError(f"camera_model '{model}' is not supported (only 'pinhole')", path)
    fx, fy, cx, cy = (as_vector(cam, "intrinsics", path, (4,)) if "intrinsics" in cam else
                      (base_camera.fx, base_camera.fy, base_camera.cx, base_camera.cy))
    w, h = (as_vector(cam, "resolution", path, (2,)) if "resolution" in cam else
            (base_camera.width, base_camera.height))
    dist, coeffs = base_camera.distortion, base_camera.coeffs
    if "distortion_model" in cam:
        name = str(cam["distortion_model"] or "none").lower()
        if name not in DISTORTION_ALIASES:
            raise DatasetError(f"distortion_model '{name}' is not supported (radtan, equidistant or none)", path)
        dist = DISTORTION_ALIASES[name]
        coeffs = np.zeros(0) if dist == "none" else as_vector(
            cam, "distortion_coeffs", path, (4, 5) if dist == "radtan" else (4,))
    sources += [k for k in ("intrinsics", "resolution", "distortion_model") if k in cam]
    try:
        camera = CameraModel(int(w), int(h), float(fx), float(fy), float(cx), float(cy), dist, coeffs,
                             T_B_C, base_camera.rate_hz)
    except ValueError as e:
        raise DatasetError(str(e), path) from None
    offset = None
    if "timeshift_cam_imu" in cam:
        v = cam["timeshift_cam_imu"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise DatasetError(f"key 'timeshift_cam_imu' must be a number of seconds, got {v!r}", path)
        offset = float(v)
        sources.append("timeshift_cam_imu")
    noise = None
    if imu_yaml is not None:
        noise = read_imu_noise(imu_yaml, base_noise)
        sources.append(f"IMU noise from {Path(imu_yaml).name}")
    elif all(k in cam for k in IMU_KEYS):
        noise = _noise(cam, path, base_noise)
        sources.append("IMU noise from the camchain")
    return Calibration(camera, noise, offset, tuple(sources))


def read_imu_noise(imu_yaml: str | Path, base_noise: ImuNoise) -> ImuNoise:
    """The IMU noise of a Kalibr imu.yaml (``update_rate`` missing: ``base_noise``'s rate)."""
    ipath = Path(imu_yaml)
    if not ipath.is_file():
        raise DatasetError("IMU calibration file not found", ipath)
    return _noise(_section(load_yaml(ipath, "Kalibr imu.yaml"), "imu0", ipath, IMU_KEYS), ipath, base_noise)


def _noise(doc: dict, path: Path, base: ImuNoise) -> ImuNoise:
    missing = [k for k in IMU_KEYS if k not in doc]
    if missing:
        raise DatasetError(f"missing key '{missing[0]}'", path)
    rate = as_float(doc, "update_rate", path, positive=True) if "update_rate" in doc else base.rate_hz
    return ImuNoise(as_float(doc, "gyroscope_noise_density", path), as_float(doc, "accelerometer_noise_density", path),
                    as_float(doc, "gyroscope_random_walk", path), as_float(doc, "accelerometer_random_walk", path),
                    rate)
