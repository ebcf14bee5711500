"""What every source of recordings hands on: one :class:`Dataset`, the IMU's conditioning
(:func:`condition_imu`) and the frames' spacing and coverage notes. The readers (ASL folders,
vigraph/io/euroc.py; ROS bags, vigraph/io/rosbag.py) build on this module, and
vigraph/io/dataset.py dispatches between them (it imports them; they import only this).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import DatasetError
from ..types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory

# A gap longer than this many nominal sample periods is reported.
IMU_GAP_PERIODS = 3.0
# IMU samples closer than this fraction of the median interval are one (merged streams).
NEAR_DUPLICATE_PERIODS = 0.1
# Interval std / mean above which the sampling is reported as irregular.
IRREGULAR_STD = 0.1



@dataclass(frozen=True, eq=False)
class Dataset:
    """A loaded recording (an ASL folder or a ROS bag). Images are not read until :meth:`image`
    is called.

    frame_t_ns : (F,) cam0 frame times; image_paths : per frame, the image file or None when
    it is listed but missing (empty when ``images`` gives them); images : where the frames'
    images come from when they are not files (a ROS bag's image topic,
    :class:`vigraph.io.rosbag.BagImages`); tracks : cam0/tracks.csv if present; ground_truth : the body
    (IMU) trajectory in the ground-truth world frame, if any; gt_source : the folder it came
    from; warnings : what the reader noticed but accepted; time_offset_s : the calibration's
    camera-IMU offset timeshift_cam_imu [s] (t_imu = t_cam + shift; None if it gives none) and
    calibration : which file gave each calibration value ('value: file' lines, io/calibration.py);
    imu_source, frames_source : where the IMU stream and the frame stamps came from (a file, a
    bag's topic: named in the checks' messages).
    rig : the run's other cameras, (CameraModel, FeatureTracks on this camera's frames) each
    (vigraph/rig.py; empty as read).
    ``camera`` and ``imu_noise`` are None only when the reading command did not need them
    (``vigraph track`` reads no IMU noise, ``vigraph to-bag`` no camera).
    """

    root: Path
    imu: ImuSamples
    imu_noise: Optional[ImuNoise]
    camera: Optional[CameraModel]
    frame_t_ns: np.ndarray
    image_paths: tuple
    tracks: Optional[FeatureTracks] = None
    ground_truth: Optional[Trajectory] = None
    gt_source: str = ""
    warnings: tuple = ()
    time_offset_s: Optional[float] = None
    calibration: tuple = ()
    images: Optional[object] = None
    imu_source: str = ""
    frames_source: str = ""
    rig: tuple = ()
    rig_names: tuple = ()  # the rig's other cameras' names (cam1, ...), as ``rig``

    def shifted(self, offset_s: float) -> "Dataset":
        """The dataset with its camera times moved onto the IMU clock: t_imu = t_cam +
        ``offset_s`` (frame times and tracks; images and everything else unchanged)."""
        if offset_s == 0:
            return self
        tracks = None if self.tracks is None else self.tracks.shifted(offset_s)
        rig = tuple((e[0], e[1].shifted(offset_s)) if isinstance(e, tuple) else e for e in self.rig)
        return dataclasses.replace(self, frame_t_ns=self.frame_t_ns + int(round(offset_s * 1e9)), tracks=tracks,
                                   rig=rig)

    def source_of(self, value: str) -> str:
        """The file that gave the calibration ``value`` ('T_B_C', 'imu_noise', 'camera', ...:
        the keys of :attr:`calibration`), or '' when none is recorded."""
        return next((line.split(": ", 1)[1] for line in self.calibration if line.startswith(value + ": ")), "")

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
        """Grayscale image of frame i (uint8, H x W), of the calibration's size when there is one."""
        size = None if self.camera is None else (self.camera.width, self.camera.height)
        if self.images is not None:
            return self.images.gray(i, size)
        from .images import load_gray
        p = self.image_paths[i]
        if p is None:
            raise DatasetError(f"image of frame {i} (t={self.frame_t_ns[i]}) is missing")
        return load_gray(p, size)

    def first_image(self) -> tuple[int, object] | None:
        """(index, where) of the first frame with an image to read, or None."""
        if self.images is not None:
            return (0, f"{self.root} topic {getattr(self.images, 'topic', '')}") if len(self.frame_t_ns) else None
        i = next((k for k, q in enumerate(self.image_paths) if q is not None), None)
        return None if i is None else (i, self.image_paths[i])



def condition_imu(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, rate_hz: float | None, where: str,
                  position) -> tuple[ImuSamples, list[str]]:
    """IMU samples (increasing times ``t`` [ns]) made ready to integrate, and one note each
    about merged near-duplicates, gaps (> IMU_GAP_PERIODS sample periods) and irregular
    sampling; ``where`` names the source and ``position(row)`` a row of it ("line 12",
    "message 12").

    Consumer devices merge separate accelerometer and gyro streams: a sample is then followed
    microseconds later by another that repeats one sensor's reading beside the other's new one.
    Policy: a run of samples closer than NEAR_DUPLICATE_PERIODS of the median interval (a
    repeated stamp among them) is merged into its last sample (which carries the newest reading of both sensors); the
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
            notes.append(f"{where}: {close.size} near-duplicate IMU sample(s) (at the same time as the previous "
                         f"one or less than {NEAR_DUPLICATE_PERIODS * median * 1e-6:.2f} ms after it, first at "
                         f"{position(int(close[0]) + 1)}) merged into the later sample "
                         f"(merged accelerometer/gyro streams)")
            t, gyro, accel, row = t[keep], gyro[keep], accel[keep], row[keep]
            dt = np.diff(t)
        period = 1e9 / rate_hz if rate_hz else float(np.median(dt))
        big = np.flatnonzero(dt > IMU_GAP_PERIODS * period)
        if big.size:
            notes.append(f"{where}: {big.size} IMU gap(s) longer than {IMU_GAP_PERIODS:g} sample periods "
                         f"({period * 1e-6:.2f} ms), the first at {position(int(row[big[0] + 1]))}: "
                         f"{dt[big[0]] * 1e-6:.1f} ms, the longest {dt[big].max() * 1e-6:.1f} ms (a run bridges "
                         f"them or splits at them: summary.json gaps)")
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
