"""A recording's calibration from the files a user has, value by value.

The files (any may be absent): the folder's ``mav0/cam0/sensor.yaml`` and
``mav0/imu0/sensor.yaml`` (ASL), then ``--calib`` (a Kalibr camchain.yaml, or an ASL cam0
sensor.yaml) and ``--imu-calib`` (a Kalibr imu.yaml, or an ASL imu0 sensor.yaml), each later file
overriding the earlier ones for the values it gives. A file is ASL when it has ``T_BS``, else
Kalibr (docs/architecture.md section 3 for their keys and frames). The values:

- ``camera``: resolution, intrinsics and distortion, taken together from the last file that
  gives intrinsics (a camchain without intrinsics over the folder's camera yaml keeps the
  folder's camera);
- ``T_B_C``: the camera in the IMU frame (ASL: inv(T_BS of imu0) T_BS of cam0; Kalibr: inv of
  T_cam_imu, or T_imu_cam);
- ``time_offset_s``: Kalibr's timeshift_cam_imu (t_imu = t_cam + shift);
- ``line_delay``: a rolling shutter's delay per row [s] (Kalibr's rolling-shutter models; row v
  at t + v * line_delay), in either kind of camera file: the camera's readout_s =
  line_delay * (height - 1) (0, a global shutter, when no file gives it);
- ``imu_noise``: the four densities and random walks, together (ASL keys or Kalibr's; a
  camchain's camera section may carry them);
- ``imu_rate_hz`` / ``camera_rate_hz``: from a file, else measured from the stamps.

What a command needs (``needs``: "camera" (with T_B_C), "imu_noise") must be determined, else one
DatasetError says which value is missing and which files could give it; what it does not need
may stay None (``vigraph track`` reads no IMU noise). :attr:`Resolved.sources` says which file
gave each value (summary.json ``calibration``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..geometry import se3_inverse, so3_log
from ..types import CameraModel, ImuNoise
from .sensor_yaml import DISTORTION_ALIASES, as_float, as_vector, load_yaml, parse_transform

IMU_KEYS = ("gyroscope_noise_density", "accelerometer_noise_density", "gyroscope_random_walk",
            "accelerometer_random_walk")
# The keys vigraph reads from a camchain's camera section (others, e.g. rostopic, are Kalibr's own).
CAMERA_KEYS = ("T_cam_imu", "T_imu_cam", "camera_model", "intrinsics", "distortion_model", "distortion_coeffs",
               "resolution", "timeshift_cam_imu", "line_delay", *IMU_KEYS)
NEEDS_ALL = ("camera", "imu_noise")
# A camchain's T_cn_cnm1 (camera n from camera n-1) may disagree with the chain of its cameras'
# T_cam_imu by at most this much (translation [m], rotation [deg]): Kalibr writes both from one
# estimate, so a larger gap is an edited or mixed-up file (issue 45).
CHAIN_TOL_M, CHAIN_TOL_DEG = 1e-3, 0.1


@dataclass(frozen=True)
class Parts:
    """What one calibration file gives (None: not given). ``T_body_cam`` / ``T_body_imu``: an ASL
    file's T_BS (in its body frame); ``T_B_C``: a Kalibr file's extrinsics (in the IMU frame)."""

    source: str
    camera: tuple | None = None          # (width or None, height or None, fx, fy, cx, cy, distortion, coeffs)
    resolution: tuple | None = None      # (width, height)
    T_B_C: np.ndarray | None = None
    T_body_cam: np.ndarray | None = None
    T_body_imu: np.ndarray | None = None
    time_offset_s: float | None = None
    line_delay_s: float | None = None
    noise: tuple | None = None           # (gyro nd, accel nd, gyro rw, accel rw)
    imu_rate_hz: float | None = None
    camera_rate_hz: float | None = None


@dataclass(frozen=True)
class Resolved:
    """The calibration a reader hands on: ``camera`` (None if not needed and not given),
    ``noise`` (likewise), ``time_offset_s`` (None: not given) and ``sources`` (value -> file)."""

    camera: CameraModel | None
    noise: ImuNoise | None
    time_offset_s: float | None
    sources: dict = field(default_factory=dict)

    def summary(self) -> list[str]:
        """'value: file' lines (summary.json ``calibration``)."""
        return [f"{k}: {v}" for k, v in self.sources.items()]


def _refuse_misspelt(sec: dict, where: str, path: Path, keys: tuple[str, ...]) -> None:
    """A key of ``sec`` that is none of ``keys`` but close to one ('intrinsic' for 'intrinsics')
    is refused naming both: read as absent, it gave 'no camera calibration' without a word of
    the key (issue 44). Kalibr's own other keys (rostopic, cam_overlaps) are far from all."""
    import difflib
    for k in sec:
        if isinstance(k, str) and k not in keys:
            near = difflib.get_close_matches(k, keys, n=1, cutoff=0.85)
            if near:
                raise DatasetError(f"unknown key '{k}' in {where} (did you mean '{near[0]}'?)", path)


def _section(doc: dict, name: str, path: Path, keys: tuple[str, ...]) -> dict:
    """Section ``name`` of a Kalibr file, or its top level when that holds the ``keys`` itself;
    a file with neither (a misspelt section: 'camera0:' for 'cam0:') is refused, never read as
    empty."""
    if name in doc:
        sec = doc[name]
        if not isinstance(sec, dict):
            raise DatasetError(f"'{name}' must be a mapping", path)
        _refuse_misspelt(sec, name, path, keys)
        return sec
    if any(k in doc for k in keys):
        _refuse_misspelt(doc, "the top level", path, keys)
        return doc  # a file with the keys at the top level
    found = ", ".join(repr(k) for k in doc) or "nothing"
    raise DatasetError(f"no '{name}' section (the file holds {found}) and none of its keys at the top level "
                       f"({', '.join(keys[:4])}, ...): Kalibr names the sections {name[:-1]}0, {name[:-1]}1, ...",
                       path)


def _noise_of(doc: dict, path: Path, required: bool) -> tuple | None:
    present = [k for k in IMU_KEYS if k in doc]
    if not present and not required:
        return None
    missing = [k for k in IMU_KEYS if k not in doc]
    if missing:
        raise DatasetError(f"missing key '{missing[0]}' (an IMU noise needs {', '.join(IMU_KEYS)})", path)
    # a white noise of 0 is no sensor's, and every estimator weighs the IMU by its inverse
    return tuple(as_float(doc, k, path, positive=k.endswith("noise_density")) for k in IMU_KEYS)


def _camera_of(doc: dict, path: Path, resolution_key: str = "resolution", coeffs_key: str = "distortion_coeffs"):
    """(camera tuple, resolution) of a camera section with intrinsics (None, None without)."""
    res = tuple(int(x) for x in as_vector(doc, resolution_key, path, (2,))) if resolution_key in doc else None
    if "intrinsics" not in doc:
        return None, res
    model = str(doc.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise DatasetError(f"camera_model '{model}' is not supported (only 'pinhole')", path)
    fx, fy, cx, cy = as_vector(doc, "intrinsics", path, (4,))
    name = str(doc.get("distortion_model", "none") or "none").lower()
    if name not in DISTORTION_ALIASES:
        raise DatasetError(f"distortion_model '{name}' is not supported (radial-tangential, equidistant or none)",
                           path)
    dist = DISTORTION_ALIASES[name]
    if dist == "none":
        coeffs = np.zeros(0)
        if coeffs_key in doc and np.any(np.asarray(doc[coeffs_key] or [], float)):
            raise DatasetError(f"distortion_model is none but {coeffs_key} are non-zero", path)
    else:
        coeffs = as_vector(doc, coeffs_key, path, (4, 5) if dist == "radtan" else (4,))
    w, h = res if res is not None else (None, None)
    return (w, h, float(fx), float(fy), float(cx), float(cy), dist, coeffs), res


def is_asl(doc: dict) -> bool:
    """An ASL sensor.yaml (it has T_BS) rather than a Kalibr file."""
    return "T_BS" in doc


def _open(path: str | Path, label: str | None, what: str, missing: str) -> tuple[Path, str, dict]:
    """(path, its label in the sources: ``label`` or the path, the YAML document)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(missing, path)
    return path, label or str(path), load_yaml(path, what)


def camera_file(path: str | Path, label: str | None = None, asl: bool | None = None,
                camera: str = "cam0") -> Parts:
    """The parts of a camera calibration file: an ASL sensor.yaml (one camera's) or a Kalibr
    camchain, whose section ``camera`` (cam0, cam1, ...) is read and whose chain is checked
    (:func:`check_chain`) (``asl``: which, None = found from the keys; ``label`` names it in the
    sources, default its path)."""
    path, label, doc = _open(path, label, "camera calibration file", "calibration file not found")
    if asl or (asl is None and is_asl(doc)):
        cam, res = _camera_of(doc, path, coeffs_key="distortion_coefficients")
        if cam is None:
            raise DatasetError("missing key 'intrinsics'", path)
        rate = float(doc.get("rate_hz", 0.0) or 0.0) or None
        return Parts(label, camera=cam, resolution=res, T_body_cam=parse_transform(doc, "T_BS", path),
                     camera_rate_hz=rate, line_delay_s=_line_delay(doc, path))
    check_chain(doc, path)
    if camera != "cam0" and camera not in doc:  # only cam0 may be the file's top level
        held = ", ".join(k for k in doc if isinstance(k, str) and k.startswith("cam")) or "no camera section"
        raise DatasetError(f"no '{camera}' section (the file holds {held})", path)
    sec = _section(doc, camera, path, CAMERA_KEYS + ("T_cn_cnm1",))
    if not any(k in sec for k in CAMERA_KEYS):
        raise DatasetError(f"the camera section holds none of the keys vigraph reads ({', '.join(CAMERA_KEYS[:8])}, "
                           f"the IMU noise keys): misspelt?", path)
    T = _imu_from_camera(sec, path)
    cam, res = _camera_of(sec, path)
    offset = None
    if "timeshift_cam_imu" in sec:
        v = sec["timeshift_cam_imu"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise DatasetError(f"key 'timeshift_cam_imu' must be a number of seconds, got {v!r}", path)
        offset = float(v)
    return Parts(label, camera=cam, resolution=res, T_B_C=T, time_offset_s=offset,
                 noise=_noise_of(sec, path, required=False), line_delay_s=_line_delay(sec, path))


def camchain_cameras(doc: dict) -> list[str]:
    """The camera sections of a Kalibr camchain, in order: cam0, cam1, ... as long as they run
    on without a gap."""
    names = []
    while f"cam{len(names)}" in doc and isinstance(doc[f"cam{len(names)}"], dict):
        names.append(f"cam{len(names)}")
    return names


def check_chain(doc: dict, path: Path) -> None:
    """Refuse a camchain whose T_cn_cnm1 (camera n from camera n-1) disagrees with its cameras'
    T_cam_imu, T_cn_imu inv(T_cnm1_imu), by more than CHAIN_TOL_M / CHAIN_TOL_DEG: a camera's
    extrinsics read from one and its neighbour's from the other would put the rig together
    wrong (the chain read the wrong way round is the mistake users of stereo readers report).
    The error names the T_cn_cnm1 line."""
    cams = camchain_cameras(doc)
    for prev, name in zip(cams, cams[1:]):
        sec = doc[name]
        T_n, T_prev = _imu_from_camera(sec, path), _imu_from_camera(doc[prev], path)
        if "T_cn_cnm1" not in sec or T_n is None or T_prev is None:
            continue
        T_chain = se3_inverse(T_n) @ T_prev
        T_file = parse_transform(sec, "T_cn_cnm1", path)
        dt, dr = _gap(T_chain, T_file)
        if dt > CHAIN_TOL_M or dr > CHAIN_TOL_DEG:
            inverted = max(np.array(_gap(T_chain, se3_inverse(T_file))) / (CHAIN_TOL_M, CHAIN_TOL_DEG)) <= 1
            hint = " (it is the inverse, T_cnm1_cn: Kalibr's T_cn_cnm1 maps camera n-1 into camera n)" if inverted else ""
            raise DatasetError(f"{name}'s T_cn_cnm1 disagrees with T_cam_imu of {name} and {prev} by "
                               f"{dt * 1e3:.1f} mm / {dr:.2f} deg (at most {CHAIN_TOL_M * 1e3:g} mm / "
                               f"{CHAIN_TOL_DEG:g} deg){hint}", path, _key_line(path, name, "T_cn_cnm1"))


def _gap(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation [m], rotation [deg]) between two rigid transforms."""
    D = se3_inverse(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(D[:3, :3]))))


def _imu_from_camera(sec: dict, path: Path) -> np.ndarray | None:
    """A camchain section's T_imu_cam (the camera in the IMU frame: given, or T_cam_imu
    inverted; None when it gives neither)."""
    if "T_cam_imu" in sec:
        return np.linalg.inv(parse_transform(sec, "T_cam_imu", path))
    if "T_imu_cam" in sec:
        return parse_transform(sec, "T_imu_cam", path)
    return None


def _key_line(path: Path, section: str, key: str) -> int | None:
    """The 1-based line of ``key`` inside the top-level ``section`` of a YAML file (None if not
    found): for an error that names where a value is."""
    inside = False
    for i, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if line and not line[0].isspace():
            inside = line.split(":", 1)[0].strip() == section
        elif inside and line.strip().split(":", 1)[0] == key:
            return i
    return None


def _line_delay(doc: dict, path: Path) -> float | None:
    """A camera section's rolling-shutter ``line_delay`` [s per row] (None: not given)."""
    if "line_delay" not in doc:
        return None
    v = as_float(doc, "line_delay", path)
    if not 0 <= v < 1e-3:
        raise DatasetError(f"key 'line_delay' must be the delay from one row to the next in seconds "
                           f"(0 to 1e-3; 30 us = 3e-05), got {v!r}", path)
    return v


def imu_file(path: str | Path, label: str | None = None, asl: bool | None = None) -> Parts:
    """The parts of an IMU calibration file: an ASL imu0 sensor.yaml or a Kalibr imu.yaml
    (``asl`` and ``label`` as for :func:`camera_file`); an IMU rate it does not give is measured
    from the stamps."""
    path, label, doc = _open(path, label, "IMU calibration file", "IMU calibration file not found")
    if asl or (asl is None and is_asl(doc)):
        rate = as_float(doc, "rate_hz", path, positive=True) if "rate_hz" in doc else None
        return Parts(label, noise=_noise_of(doc, path, required=True), imu_rate_hz=rate,
                     T_body_imu=parse_transform(doc, "T_BS", path))
    sec = _section(doc, "imu0", path, IMU_KEYS)
    rate = as_float(sec, "update_rate", path, positive=True) if "update_rate" in sec else None
    return Parts(label, noise=_noise_of(sec, path, required=True), imu_rate_hz=rate)


def resolve(parts: list[Parts], needs: tuple[str, ...] = NEEDS_ALL, measured_imu_rate: float | None = None,
            measured_camera_rate: float | None = None, hints: dict | None = None) -> Resolved:
    """The calibration from ``parts`` (lowest precedence first; module docstring), with the
    values ``needs`` asks for required (``hints``: value -> what could give it, for the error)."""
    hints = hints or {}
    sources: dict[str, str] = {}

    def last(attr):
        for p in reversed(parts):
            if getattr(p, attr) is not None:
                return getattr(p, attr), p.source
        return None, None

    cam, cam_src = last("camera")
    camera = None
    T_B_C, T_src = None, None
    for p in reversed(parts):  # the last file with extrinsics: Kalibr's directly, ASL's via the IMU's T_BS
        if p.T_B_C is not None:
            T_B_C, T_src = p.T_B_C, p.source
            break
        if p.T_body_cam is not None:
            T_body_imu, imu_src = last("T_body_imu")
            T_B_C = (np.linalg.inv(T_body_imu) @ p.T_body_cam) if T_body_imu is not None else p.T_body_cam
            T_src = p.source + (f" (with T_BS of {imu_src})" if imu_src else "")
            break
    offset, off_src = last("time_offset_s")
    cam_rate, rate_src = last("camera_rate_hz")
    delay, delay_src = last("line_delay_s")
    if cam is not None:
        w, h = cam[0], cam[1]
        if w is None:
            res, res_src = last("resolution")
            if res is None:
                raise DatasetError("missing key 'resolution' (the file gives intrinsics, and no other calibration "
                                   "file the resolution)", cam_src)
            (w, h), sources["resolution"] = res, res_src
        if T_B_C is None and "camera" in needs:
            raise DatasetError(f"no camera-IMU extrinsics: none of {', '.join(p.source for p in parts)} gives "
                               f"T_cam_imu / T_imu_cam (Kalibr) or T_BS (ASL)")
        try:
            camera = CameraModel(int(w), int(h), cam[2], cam[3], cam[4], cam[5], cam[6], cam[7],
                                 T_B_C if T_B_C is not None else np.eye(4),
                                 cam_rate or measured_camera_rate or 0.0, (delay or 0.0) * (int(h) - 1))
        except ValueError as e:
            raise DatasetError(f"{cam_src}: {e}") from None
        sources["camera"] = cam_src
        sources["T_B_C"] = T_src or "none given (identity)"
        sources["camera_rate_hz"] = rate_src or "measured from the frame stamps"
        sources["readout_s"] = delay_src or "none given (global shutter)"
    elif "camera" in needs:
        raise DatasetError(f"no camera calibration: {hints.get('camera', 'no file gives the intrinsics')}")
    noise_vals, noise_src = last("noise")
    noise = None
    if noise_vals is not None:
        rate, irate_src = last("imu_rate_hz")
        rate = rate or measured_imu_rate
        if not rate:
            raise DatasetError(f"no IMU rate: {noise_src} gives none, and the IMU stream too few samples to measure it")
        noise = ImuNoise(*noise_vals, rate)
        sources["imu_noise"] = noise_src
        sources["imu_rate_hz"] = irate_src or "measured from the IMU stamps"
    elif "imu_noise" in needs:
        raise DatasetError(f"no IMU noise: {hints.get('imu_noise', 'no file gives it')}")
    if offset is not None:
        sources["time_offset_s"] = off_src
    return Resolved(camera, noise, offset, sources)
