"""EuRoC / ASL dataset folders (also TUM-VI, which uses the same layout): the folder source of
the dataset layer (vigraph.io.dataset; read_dataset reads a folder through :func:`read_folder`).

Layout read::

    <root>/mav0/imu0/data.csv          #timestamp [ns], w_x w_y w_z [rad/s], a_x a_y a_z [m/s^2]
    <root>/mav0/imu0/sensor.yaml       noise densities, random walks, rate_hz, T_BS
    <root>/mav0/cam0/data.csv          #timestamp [ns], filename
    <root>/mav0/cam0/sensor.yaml       T_BS, resolution, intrinsics, distortion
    <root>/mav0/cam0/data/*.png        images (optional when tracks.csv exists)
    <root>/mav0/cam0/tracks.csv        optional pre-tracked features
    <root>/mav0/state_groundtruth_estimate0/data.csv  (17 columns), or vicon0/ or mocap0/
                                       (pose, 8 columns), or leica0/ (position, 4 columns)

``root`` may be the folder holding ``mav0`` or ``mav0`` itself. Either sensor.yaml may be
absent when ``--calib`` / ``--imu-calib`` give what it would (vigraph.io.calibration). Ground-
truth poses of a vicon0 / mocap0 marker are moved into the IMU frame with their sensor.yaml's
T_BS.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import DatasetError
from ..geometry import quat_wxyz_to_rot, quat_xyzw_to_rot
from ..types import ImuSamples, Trajectory
from .calibration import NEEDS_ALL, camera_file, imu_file, resolve
from .streams import Dataset, condition_imu, coverage_notes, frame_spacing_notes
from .sensor_yaml import load_yaml, parse_transform
from .table import read_table, read_text
from .tracks import read_tracks

# Quaternions in ground truth files are normalised; further off than this means wrong columns.
QUAT_NORM_TOL = 1e-2
GT_FOLDERS = ("state_groundtruth_estimate0", "vicon0", "mocap0", "leica0")


def _mav0(root: Path) -> Path:
    root = Path(root)
    if not root.exists():
        raise DatasetError("dataset folder not found", root)
    if not root.is_dir():
        raise DatasetError("dataset path is not a folder", root)
    if (root / "mav0").is_dir():
        return root / "mav0"
    if root.name == "mav0" or (root / "imu0").is_dir():
        return root
    raise DatasetError("not an ASL dataset: no mav0/ folder inside", root)


def read_imu_csv(path: str | Path, rate_hz: float | None = None) -> tuple[ImuSamples, list[str]]:
    """IMU samples from imu0/data.csv and one warning each about gaps (> 3 sample periods) and
    merged near-duplicates, a repeated stamp among them (:func:`condition_imu`); a stamp earlier
    than the row before is an error."""
    path = Path(path)
    # a repeated stamp is a near-duplicate at 0 ms: merged as the others are (condition_imu)
    table = read_table(path, 7, what="IMU data file", strictly_increasing=False)
    return condition_imu(table.ints[:, 0], table.floats[:, :3], table.floats[:, 3:6], rate_hz, str(path),
                         lambda row: f"line {table.line_of(row)}")


def read_frames_csv(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """(frame times (F,), file names) from cam0/data.csv (``timestamp,filename``)."""
    path = Path(path)
    text = read_text(path, "camera data file")
    from .table import parse_ns
    ts, names = [], []
    for i, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        fields = [f.strip() for f in s.split(",")]
        if len(fields) != 2:
            raise DatasetError(f"expected 2 columns (timestamp, filename), got {len(fields)}", path, i)
        t = parse_ns(fields[0], path, i)
        name = fields[1]
        if not name or "/" in name or "\\" in name or name in (".", ".."):
            raise DatasetError(f"'{name}' is not a plain file name", path, i)
        if ts and t <= ts[-1]:
            what = "duplicate timestamp" if t == ts[-1] else f"timestamp {t} is earlier than {ts[-1]}"
            raise DatasetError(f"{what} (timestamps must increase)", path, i)
        ts.append(t)
        names.append(name)
    if not ts:
        raise DatasetError("camera data file has no rows", path)
    return np.array(ts, dtype=np.int64), names


def _header_names(path: Path) -> list[str]:
    for raw in read_text(path, "file").splitlines():
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#") or s[0].isalpha():
            return [c.strip().lower() for c in s.lstrip("#").split(",")]
        return []
    return []


def _check_quats(table, q: np.ndarray) -> None:
    with np.errstate(over="ignore"):  # a huge entry gives an infinite norm: reported below
        norms = np.linalg.norm(q, axis=1)
    bad = np.abs(norms - 1) > QUAT_NORM_TOL
    if np.any(bad):
        row = int(np.argmax(bad))
        raise table.error(row, f"quaternion has norm {norms[row]:.4f}, not 1")


def _quat_order(path: Path, first_q_col: int) -> str:
    """'wxyz' (EuRoC) unless the header names x first (Kimera csv writes qx qy qz qw)."""
    names = _header_names(path)
    if len(names) > first_q_col and names[first_q_col].startswith("qx"):
        return "xyzw"
    return "wxyz"


def read_state_csv(path: str | Path) -> Trajectory:
    """EuRoC state ground truth: t, p(3), q_wxyz(4), v(3), b_g(3), b_a(3) (17 columns)."""
    path = Path(path)
    table = read_table(path, 17, what="ground-truth file", allow_header=True)
    f = table.floats
    q = f[:, 3:7]
    _check_quats(table, q)
    R = quat_xyzw_to_rot(q) if _quat_order(path, 4) == "xyzw" else quat_wxyz_to_rot(q)
    return Trajectory(table.ints[:, 0], f[:, :3], R, f[:, 7:10], f[:, 10:13], f[:, 13:16])


def read_pose_csv(path: str | Path) -> Trajectory:
    """Pose ground truth (vicon0 / mocap0): t, p(3), q_wxyz(4) (8 columns)."""
    path = Path(path)
    table = read_table(path, 8, what="ground-truth file", allow_header=True)
    q = table.floats[:, 3:7]
    _check_quats(table, q)
    R = quat_xyzw_to_rot(q) if _quat_order(path, 4) == "xyzw" else quat_wxyz_to_rot(q)
    return Trajectory(table.ints[:, 0], table.floats[:, :3], R)


def read_position_csv(path: str | Path) -> Trajectory:
    """Position-only ground truth (leica0): t, p(3) (4 columns)."""
    path = Path(path)
    table = read_table(path, 4, what="ground-truth file", allow_header=True)
    return Trajectory(table.ints[:, 0], table.floats[:, :3])


def _gt_to_imu(traj: Trajectory, T_body_sensor: np.ndarray, T_body_imu: np.ndarray) -> Trajectory:
    """Move a marker trajectory T_W_S into the IMU frame: T_W_B = T_W_S inv(T_body_S) T_body_B."""
    T_S_B = np.linalg.inv(T_body_sensor) @ T_body_imu
    if np.allclose(T_S_B, np.eye(4)) or traj.R_W_B is None:
        return traj
    R = traj.R_W_B @ T_S_B[:3, :3]
    p = traj.p_W + traj.R_W_B @ T_S_B[:3, 3]
    return Trajectory(traj.t_ns, p, R, traj.v_W, traj.b_g, traj.b_a, traj.cov)


def read_groundtruth_folder(mav0: Path, T_body_imu: np.ndarray) -> tuple[Optional[Trajectory], str]:
    """The first ground truth found under mav0 (see GT_FOLDERS), in the IMU frame."""
    for name in GT_FOLDERS:
        csv = mav0 / name / "data.csv"
        if not csv.exists():
            continue
        if name == "state_groundtruth_estimate0":
            return read_state_csv(csv), name
        traj = read_position_csv(csv) if name == "leica0" else read_pose_csv(csv)
        yml = mav0 / name / "sensor.yaml"
        if yml.exists():
            traj = _gt_to_imu(traj, parse_transform(load_yaml(yml, "sensor.yaml"), "T_BS", yml),
                              T_body_imu)
        return traj, name
    return None, ""




def _body_imu(mav0: Path) -> np.ndarray:
    """imu0/sensor.yaml's T_BS (the IMU in the body frame the ground truth and cameras use), or
    the identity when the folder has no IMU yaml."""
    yml = mav0 / "imu0" / "sensor.yaml"
    if not yml.exists():
        return np.eye(4)
    return parse_transform(load_yaml(yml, "IMU sensor.yaml"), "T_BS", yml)


def read_folder(root: str | Path, load_tracks: bool = True, calib: str | Path | None = None,
                imu_calib: str | Path | None = None, needs: tuple[str, ...] = NEEDS_ALL,
                camera: str = "cam0") -> Dataset:
    """An ASL dataset folder as a :class:`~vigraph.io.dataset.Dataset` (the source behind
    vigraph.io.dataset.read_dataset, which checks and warns): its streams, tracks and ground
    truth, its calibration from <camera>/ and imu0/sensor.yaml (either may be absent) under
    ``calib`` / ``imu_calib`` (vigraph.io.calibration), ``needs`` the values that must be
    determined. ``camera``: the camera folder read (cam0, cam1, ...; a camchain's section of
    the same name)."""
    mav0 = _mav0(Path(root))
    if not (mav0 / "imu0").is_dir():
        raise DatasetError("folder 'imu0' not found", mav0 / "imu0")
    cam_dir = mav0 / camera
    if not cam_dir.is_dir():
        has = sorted(p.name for p in mav0.iterdir() if p.is_dir() and p.name.startswith("cam"))
        raise DatasetError(f"folder '{camera}' not found" + (f" (the data has {', '.join(has)})"
                                                              if has and camera != "cam0" else ""), cam_dir)
    cam_yaml, imu_yaml = cam_dir / "sensor.yaml", mav0 / "imu0" / "sensor.yaml"
    parts = [camera_file(cam_yaml, asl=True)] if cam_yaml.exists() else []
    if imu_yaml.exists():
        parts.append(imu_file(imu_yaml, asl=True))
    if calib is not None:
        parts.append(camera_file(calib, camera=camera))
    if imu_calib is not None:
        parts.append(imu_file(imu_calib))
    stated_rate = next((p.imu_rate_hz for p in reversed(parts) if p.imu_rate_hz), None)
    imu, notes = read_imu_csv(mav0 / "imu0" / "data.csv", stated_rate)
    frame_t, names = read_frames_csv(cam_dir / "data.csv")
    cal = resolve(parts, needs, _median_rate(imu.t_ns), _median_rate(frame_t), hints={
        "camera": f"{cam_yaml} not found and no --calib gives the intrinsics (a Kalibr camchain.yaml with "
                  f"intrinsics and resolution, or an ASL {camera}/sensor.yaml)",
        "imu_noise": f"{imu_yaml} not found, and neither --imu-calib (a Kalibr imu.yaml or an ASL imu0/sensor.yaml) "
                     f"nor the camchain gives it"})
    notes += frame_spacing_notes(cam_dir / "data.csv", frame_t)
    notes += coverage_notes(cam_dir / "data.csv", frame_t, imu.t_ns)
    img_dir = cam_dir / "data"
    if img_dir.is_dir():
        present = {p.name for p in img_dir.iterdir()}
        paths = tuple(img_dir / n if n in present else None for n in names)
        missing = sum(p is None for p in paths)
        if missing:
            notes.append(f"{img_dir}: {missing} of {len(paths)} images listed in {camera}/data.csv "
                         f"are missing; those frames are skipped by the image tracker")
    else:
        paths = tuple(None for _ in names)
    tracks = None
    tracks_csv = cam_dir / "tracks.csv"
    if load_tracks and tracks_csv.exists():
        tracks = read_tracks(tracks_csv, frame_t)
    if not img_dir.is_dir() and not tracks_csv.exists():
        notes.append(f"{cam_dir}: neither images (data/) nor tracks.csv")
    gt, source = read_groundtruth_folder(mav0, _body_imu(mav0))
    return Dataset(mav0.parent, imu, cal.noise, cal.camera, frame_t, paths, tracks, gt, source, tuple(notes),
                   cal.time_offset_s, tuple(cal.summary()), imu_source=str(mav0 / "imu0" / "data.csv"),
                   frames_source=str(cam_dir / "data.csv"))


def _median_rate(t: np.ndarray) -> float | None:
    return 1e9 / float(np.median(np.diff(t))) if len(t) > 1 and np.median(np.diff(t)) > 0 else None


def read_ground_truth_of_folder(path: Path) -> Trajectory:
    """The ground truth of an ASL dataset folder (GT_FOLDERS), in the IMU frame."""
    mav0 = _mav0(path)
    traj, _ = read_groundtruth_folder(mav0, _body_imu(mav0))
    if traj is None:
        raise DatasetError(f"no ground truth folder ({', '.join(GT_FOLDERS)})", mav0)
    return traj


def read_ground_truth_file(path: Path, what: str = "ground-truth file") -> Trajectory:
    """A trajectory file: an EuRoC csv (17 state, 8 pose or 4 position columns) or a TUM file."""
    text = read_text(path, what)
    first = next((ln.strip() for ln in text.splitlines()
                  if ln.strip() and not ln.lstrip().startswith("#") and not ln.lstrip()[0].isalpha()), "")
    if "," not in first:
        from .tum import read_tum
        return read_tum(path, what=what)
    n = len(first.split(","))
    if n == 17:
        return read_state_csv(path)
    if n == 8:
        return read_pose_csv(path)
    if n == 4:
        return read_position_csv(path)
    raise DatasetError(f"unrecognised {what.replace(' file', '')} csv: {n} columns (expected 17 state, 8 pose "
                       f"or 4 position columns)", path)
