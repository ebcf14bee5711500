"""EuRoC / ASL dataset folders (also TUM-VI, which uses the same layout).

Layout read::

    <root>/mav0/imu0/data.csv          #timestamp [ns], w_x w_y w_z [rad/s], a_x a_y a_z [m/s^2]
    <root>/mav0/imu0/sensor.yaml       noise densities, random walks, rate_hz, T_BS
    <root>/mav0/cam0/data.csv          #timestamp [ns], filename
    <root>/mav0/cam0/sensor.yaml       T_BS, resolution, intrinsics, distortion
    <root>/mav0/cam0/data/*.png        images (optional when tracks.csv exists)
    <root>/mav0/cam0/tracks.csv        optional pre-tracked features
    <root>/mav0/state_groundtruth_estimate0/data.csv  (17 columns), or vicon0/ or mocap0/
                                       (pose, 8 columns), or leica0/ (position, 4 columns)

``root`` may be the folder holding ``mav0`` or ``mav0`` itself. Ground-truth poses of a
vicon0 / mocap0 marker are moved into the IMU frame with their sensor.yaml's T_BS.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..config import STANDARD_GRAVITY
from ..errors import DatasetError, VigraphWarning
from ..geometry import quat_wxyz_to_rot, quat_xyzw_to_rot
from ..types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from .plausibility import check_recording, image_size_error
from .sensor_yaml import load_yaml, parse_transform, read_camera_yaml, read_imu_yaml
from .table import read_table, read_text
from .tracks import read_tracks

# A gap longer than this many nominal sample periods is reported.
IMU_GAP_PERIODS = 3.0
# IMU samples closer than this fraction of the median interval are one (merged streams).
NEAR_DUPLICATE_PERIODS = 0.1
# Interval std / mean above which the sampling is reported as irregular.
IRREGULAR_STD = 0.1
# Quaternions in ground truth files are normalised; further off than this means wrong columns.
QUAT_NORM_TOL = 1e-2
GT_FOLDERS = ("state_groundtruth_estimate0", "vicon0", "mocap0", "leica0")


@dataclass(frozen=True, eq=False)
class Dataset:
    """A loaded ASL dataset. Images are not read until :meth:`image` is called.

    frame_t_ns : (F,) cam0 frame times; image_paths : per frame, the image file or None when
    it is listed but missing (empty when ``images`` gives them); images : where the frames'
    images come from when they are not files (a ROS bag's image topic,
    :class:`vigraph.io.rosbag.BagImages`); tracks : cam0/tracks.csv if present; ground_truth : the body
    (IMU) trajectory in the ground-truth world frame, if any; gt_source : the folder it came
    from; warnings : what the reader noticed but accepted; time_offset_s : the calibration's
    camera-IMU offset timeshift_cam_imu [s] (t_imu = t_cam + shift; None if it gives none) and
    calibration : where the camera and IMU calibration came from.
    """

    root: Path
    imu: ImuSamples
    imu_noise: ImuNoise
    camera: CameraModel
    frame_t_ns: np.ndarray
    image_paths: tuple
    tracks: Optional[FeatureTracks] = None
    ground_truth: Optional[Trajectory] = None
    gt_source: str = ""
    warnings: tuple = ()
    time_offset_s: Optional[float] = None
    calibration: tuple = ("sensor.yaml",)
    images: Optional[object] = None

    def shifted(self, offset_s: float) -> "Dataset":
        """The dataset with its camera times moved onto the IMU clock: t_imu = t_cam +
        ``offset_s`` (frame times and tracks; images and everything else unchanged)."""
        if offset_s == 0:
            return self
        tracks = None if self.tracks is None else self.tracks.shifted(offset_s)
        return dataclasses.replace(self, frame_t_ns=self.frame_t_ns + int(round(offset_s * 1e9)), tracks=tracks)

    @property
    def n_missing_images(self) -> int:
        """Frames listed in cam0/data.csv whose image file does not exist."""
        return sum(p is None for p in self.image_paths)

    @property
    def has_images(self) -> bool:
        """True if cam0 has at least one image (a file on disk, or a bag's image message)."""
        if self.images is not None:
            return len(self.frame_t_ns) > 0
        return any(p is not None for p in self.image_paths)

    def has_image(self, i: int) -> bool:
        """True if frame i has an image to read (it may still fail to decode)."""
        return self.images is not None or self.image_paths[i] is not None

    def image(self, i: int) -> np.ndarray:
        """Grayscale image of frame i (uint8, H x W)."""
        if self.images is not None:
            return self.images.gray(i, (self.camera.width, self.camera.height))
        from .images import load_gray
        p = self.image_paths[i]
        if p is None:
            raise DatasetError(f"image of frame {i} (t={self.frame_t_ns[i]}) is missing")
        return load_gray(p, (self.camera.width, self.camera.height))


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
    merged near-duplicates (:func:`condition_imu`)."""
    path = Path(path)
    table = read_table(path, 7, what="IMU data file")
    return condition_imu(table.ints[:, 0], table.floats[:, :3], table.floats[:, 3:6], rate_hz, str(path),
                         lambda row: f"line {table.line_of(row)}")


def condition_imu(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, rate_hz: float | None, where: str,
                  position) -> tuple[ImuSamples, list[str]]:
    """IMU samples (increasing times ``t`` [ns]) made ready to integrate, and one note each
    about merged near-duplicates, gaps (> IMU_GAP_PERIODS sample periods) and irregular
    sampling; ``where`` names the source and ``position(row)`` a row of it ("line 12",
    "message 12").

    Consumer devices merge separate accelerometer and gyro streams: a sample is then followed
    microseconds later by another that repeats one sensor's reading beside the other's new one.
    Policy: a run of samples closer than NEAR_DUPLICATE_PERIODS of the median interval is
    merged into its last sample (which carries the newest reading of both sensors); the
    irregular intervals that remain are integrated as they are (every integrator uses each
    sample's own time)."""
    notes = []
    row = np.arange(len(t))  # each kept sample's row in the source
    if len(t) > 2:
        dt = np.diff(t)
        median = float(np.median(dt))
        close = np.flatnonzero(dt < NEAR_DUPLICATE_PERIODS * median)
        if close.size:
            keep = np.ones(len(t), bool)
            keep[close] = False  # the earlier sample of each close pair: the run's last stays
            notes.append(f"{where}: {close.size} near-duplicate IMU sample(s) (less than "
                         f"{NEAR_DUPLICATE_PERIODS * median * 1e-6:.2f} ms after the previous one, first at "
                         f"{position(int(close[0]) + 1)}) merged into the later sample "
                         f"(merged accelerometer/gyro streams)")
            t, gyro, accel, row = t[keep], gyro[keep], accel[keep], row[keep]
            dt = np.diff(t)
        period = 1e9 / rate_hz if rate_hz else float(np.median(dt))
        big = np.flatnonzero(dt > IMU_GAP_PERIODS * period)
        if big.size:
            notes.append(f"{where}: {big.size} IMU gap(s) longer than {IMU_GAP_PERIODS:g} sample periods "
                         f"({period * 1e-6:.2f} ms), the first at {position(int(row[big[0] + 1]))}: "
                         f"{dt[big[0]] * 1e-6:.1f} ms, the longest {dt[big].max() * 1e-6:.1f} ms; the "
                         f"integration spans them")
        regular = np.delete(dt, big)
        jitter = float(np.std(regular) / np.mean(regular)) if regular.size > 1 else 0.0
        if jitter > IRREGULAR_STD:
            notes.append(f"{where}: irregular IMU sampling (interval std {100 * jitter:.0f}% of its mean "
                         f"{np.mean(regular) * 1e-6:.2f} ms); every sample is integrated at its own time")
    return ImuSamples(t, gyro, accel), notes


def frame_spacing_notes(path: Path, frame_t: np.ndarray) -> list[str]:
    """One note when the camera's frame spacing is irregular (interval std above
    IRREGULAR_STD of the median, or intervals beyond IMU_GAP_PERIODS medians: dropped frames):
    every frame is used at its own time, nothing is resampled."""
    if len(frame_t) < 3:
        return []
    dt = np.diff(frame_t).astype(float)
    med = float(np.median(dt))
    jitter = float(np.std(dt) / med)
    long = int(np.sum(dt > IMU_GAP_PERIODS * med))
    if jitter <= IRREGULAR_STD and not long:
        return []
    return [f"{path}: irregular frame spacing ({dt.min() * 1e-6:.0f}-{dt.max() * 1e-6:.0f} ms, median "
            f"{med * 1e-6:.1f} ms, std {100 * jitter:.0f}% of it, {long} interval(s) beyond "
            f"{IMU_GAP_PERIODS:g} medians); every frame is used at its own time"]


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


# The camera's frames covering less than this share of the IMU stream are said (V1_01 as
# published: 4.75 s of images in 145 s of IMU).
MIN_CAMERA_COVERAGE = 0.5


def coverage_notes(where: str | Path, frame_t: np.ndarray, imu_t: np.ndarray) -> list[str]:
    """A note when the camera's frames (listed in ``where``) span a small part of the IMU stream
    (only that part can be estimated)."""
    if len(frame_t) < 2 or len(imu_t) < 2:
        return []
    cam_s, imu_s = (frame_t[-1] - frame_t[0]) * 1e-9, (imu_t[-1] - imu_t[0]) * 1e-9
    if cam_s >= MIN_CAMERA_COVERAGE * imu_s:
        return []
    return [f"{where}: the frames cover {cam_s:.2f} s of the IMU's {imu_s:.1f} s "
            f"({100 * cam_s / imu_s:.0f}%, from {(frame_t[0] - imu_t[0]) * 1e-9:.2f} s into it): only that "
            "part can be estimated"]


def read_dataset(root: str | Path, load_tracks: bool = True, warn: bool = True, calib: str | Path | None = None,
                 imu_calib: str | Path | None = None, topics: dict | None = None,
                 gravity: float = STANDARD_GRAVITY) -> Dataset:
    """Load an ASL dataset folder (EuRoC or TUM-VI), with the Kalibr calibration ``calib``
    (camchain.yaml) and ``imu_calib`` (imu.yaml) over its sensor.yaml files when given
    (vigraph.io.kalibr) - or a ROS bag (vigraph.io.rosbag.read_bag; ``topics`` maps
    image_topic / imu_topic / gt_topic to the topics to read, None = found from the bag).

    Raises DatasetError naming the file (and line) for anything missing or malformed, and for
    data in the wrong units or images of another size than the calibration's
    (vigraph.io.plausibility; |g| = ``gravity`` is what the accelerometer should read); IMU
    gaps, merged near-duplicate IMU samples, irregular sampling and implausible noise values
    are warned about (one VigraphWarning each) and recorded in ``Dataset.warnings``.
    """
    from .rosbag import is_bag, read_bag
    topics = {k: v for k, v in (topics or {}).items() if v is not None}
    if is_bag(root):
        return read_bag(root, calib=calib, imu_calib=imu_calib, warn=warn, gravity=gravity, **topics)
    if topics:
        flag = "--" + next(iter(topics)).replace("_", "-")
        raise DatasetError(f"{flag} is for ROS bags; this is a dataset folder", root)
    mav0 = _mav0(Path(root))
    for sub in ("imu0", "cam0"):
        if not (mav0 / sub).is_dir():
            raise DatasetError(f"folder '{sub}' not found", mav0 / sub)
    noise, T_body_imu = read_imu_yaml(mav0 / "imu0" / "sensor.yaml")
    imu, notes = read_imu_csv(mav0 / "imu0" / "data.csv", noise.rate_hz)
    camera = read_camera_yaml(mav0 / "cam0" / "sensor.yaml", T_body_imu)
    offset, sources = None, ("sensor.yaml",)
    noise_file = mav0 / "imu0" / "sensor.yaml"
    if imu_calib is not None and calib is None:
        raise DatasetError("an IMU calibration (--imu-calib) needs the camchain (--calib) beside it", imu_calib)
    if calib is not None:
        from .kalibr import read_calibration
        cal = read_calibration(calib, camera, noise, imu_calib)
        camera, noise, offset = cal.camera, cal.noise or noise, cal.time_offset_s
        sources = (f"{Path(calib).name}: {', '.join(cal.sources) or 'nothing'}; the rest from sensor.yaml",)
        if cal.noise is not None:
            noise_file = Path(imu_calib or calib)
    frame_t, names = read_frames_csv(mav0 / "cam0" / "data.csv")
    notes += check_recording(imu, frame_t, noise, gravity, mav0 / "imu0" / "data.csv", mav0 / "cam0" / "data.csv",
                             noise_file)
    notes += frame_spacing_notes(mav0 / "cam0" / "data.csv", frame_t)
    notes += coverage_notes(mav0 / "cam0" / "data.csv", frame_t, imu.t_ns)
    img_dir = mav0 / "cam0" / "data"
    if img_dir.is_dir():
        present = {p.name for p in img_dir.iterdir()}
        paths = tuple(img_dir / n if n in present else None for n in names)
        missing = sum(p is None for p in paths)
        if missing:
            notes.append(f"{img_dir}: {missing} of {len(paths)} images listed in cam0/data.csv "
                         f"are missing; those frames are skipped by the image tracker")
        first = next((q for q in paths if q is not None), None)
        if first is not None:  # one image, against the calibration's size (not every frame refused later)
            from .images import load_gray
            try:
                size = load_gray(first).shape
            except DatasetError:
                size = None  # unreadable: the tracker names it and skips the frame
            why = size and image_size_error(size, camera.width, camera.height)
            if why:
                raise DatasetError(why, first)
    else:
        paths = tuple(None for _ in names)
    tracks = None
    tracks_csv = mav0 / "cam0" / "tracks.csv"
    if load_tracks and tracks_csv.exists():
        tracks = read_tracks(tracks_csv, frame_t)
    if not img_dir.is_dir() and not tracks_csv.exists():
        notes.append(f"{mav0 / 'cam0'}: neither images (data/) nor tracks.csv")
    gt, source = read_groundtruth_folder(mav0, T_body_imu)
    if warn:
        for n in notes:
            warnings.warn(n, VigraphWarning, stacklevel=2)
    return Dataset(mav0.parent, imu, noise, camera, frame_t, paths, tracks, gt, source, tuple(notes), offset,
                   sources)


def read_ground_truth(path: str | Path, what: str = "ground-truth file", topic: str | None = None) -> Trajectory:
    """Ground truth from any supported source: an ASL dataset folder, an EuRoC csv (17, 8 or 4
    columns), a TUM file (8 whitespace-separated columns, seconds) or a ROS bag (its ``topic``,
    or the one found from the message types); ``what`` names the file in errors (the same
    readers load estimates)."""
    path = Path(path)
    from .rosbag import is_bag, read_ground_truth_bag
    if is_bag(path):
        return read_ground_truth_bag(path, topic)
    if path.is_dir():
        mav0 = _mav0(path)
        T_body_imu = np.eye(4)
        yml = mav0 / "imu0" / "sensor.yaml"
        if yml.exists():
            T_body_imu = read_imu_yaml(yml)[1]
        traj, _ = read_groundtruth_folder(mav0, T_body_imu)
        if traj is None:
            raise DatasetError(f"no ground truth folder ({', '.join(GT_FOLDERS)})", mav0)
        return traj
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
