"""The dataset layer: one :class:`Dataset` for every source of recordings, and the reading.

Sources: an ASL folder (EuRoC / TUM-VI layout, vigraph/io/euroc.py) and a ROS 1 / ROS 2 bag
(vigraph/io/rosbag.py). Both hand their raw streams to what they share (vigraph/io/streams.py:
:class:`Dataset`, the IMU's conditioning, the frames' spacing and coverage notes) and take their
calibration value by value from the files the user has (vigraph/io/calibration.py);
:func:`read_dataset` dispatches on the path, then checks the recording as a whole
(vigraph/io/plausibility.py: units, image size) and says what it noticed.
:func:`read_ground_truth` reads ground truth (or an estimate) from any supported source.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

from ..config import STANDARD_GRAVITY
from ..errors import DatasetError, VigraphWarning
from ..types import Trajectory
from .calibration import NEEDS_ALL
# the shared layer, named here as before (vigraph.io.dataset.Dataset, ...)
from .streams import Dataset, condition_imu, coverage_notes, frame_spacing_notes  # noqa: F401


def read_dataset(root: str | Path, load_tracks: bool = True, warn: bool = True, calib: str | Path | None = None,
                 imu_calib: str | Path | None = None, topics: dict | None = None,
                 gravity: float = STANDARD_GRAVITY, needs: tuple[str, ...] = NEEDS_ALL,
                 camera: str = "cam0") -> Dataset:
    """Load a recording: an ASL dataset folder (EuRoC or TUM-VI) or a ROS bag (``topics`` maps
    image_topic / imu_topic / gt_topic to the topics to read, None = found from the bag), its
    calibration from the folder's sensor.yaml files and ``calib`` (a Kalibr camchain.yaml or an
    ASL cam0 sensor.yaml) / ``imu_calib`` (a Kalibr imu.yaml or an ASL imu0 sensor.yaml), value
    by value (vigraph.io.calibration); ``needs`` the values the caller uses ("camera",
    "imu_noise"): only those must be determined. ``camera``: which of the recording's cameras
    is read (cam0, cam1, ...: the folder mav0/<camera>, the camchain's section of that name).

    Raises DatasetError naming the file (and line) for anything missing or malformed, and for
    data in the wrong units or images of another size than the calibration's
    (vigraph.io.plausibility; |g| = ``gravity`` is what the accelerometer should read); IMU
    gaps, merged near-duplicate IMU samples, irregular sampling and implausible noise values
    are warned about (one VigraphWarning each) and recorded in ``Dataset.warnings``.
    """
    from .rosbag import bag_source, is_bag
    topics = {k: v for k, v in (topics or {}).items() if v is not None}
    if is_bag(root):
        ds = bag_source(root, calib=calib, imu_calib=imu_calib, needs=needs, camera=camera, **topics)
    else:
        if topics:
            flag = "--" + next(iter(topics)).replace("_", "-")
            raise DatasetError(f"{flag} is for ROS bags; this is a dataset folder", root)
        from .euroc import read_folder
        ds = read_folder(root, load_tracks, calib, imu_calib, needs, camera)
    ds = _checked(ds, gravity)
    if warn:
        for n in ds.warnings:
            warnings.warn(n, VigraphWarning, stacklevel=2)
    return ds


def _checked(ds: Dataset, gravity: float) -> Dataset:
    """The recording as a whole against what real sensors give (vigraph.io.plausibility): an
    error for units or image sizes that cannot be right, the noise's warnings added."""
    from .plausibility import check_recording, image_size_error
    notes = check_recording(ds.imu, ds.frame_t_ns, ds.imu_noise, gravity, ds.imu_source, ds.frames_source,
                            ds.source_of("imu_noise"))
    first = ds.first_image() if ds.camera is not None else None
    if first is not None:  # one image against the calibration's size (not every frame refused later)
        i, where = first
        try:
            shape = dataclasses.replace(ds, camera=None).image(i).shape
        except DatasetError:
            shape = None  # unreadable: the tracker names it and skips the frame
        why = shape and image_size_error(shape, ds.camera.width, ds.camera.height)
        if why:
            raise DatasetError(why, where)
    return dataclasses.replace(ds, warnings=tuple(ds.warnings) + tuple(notes))


def read_bag(path: str | Path, image_topic: str | None = None, imu_topic: str | None = None,
             gt_topic: str | None = None, calib: str | Path | None = None, imu_calib: str | Path | None = None,
             warn: bool = True, needs: tuple[str, ...] = NEEDS_ALL, gravity: float = 9.81):
    """A bag read as :func:`read_dataset` reads one (checked, its notes warned
    about when ``warn``)."""
    return read_dataset(path, warn=warn, calib=calib, imu_calib=imu_calib, gravity=gravity, needs=needs,
                        topics={"image_topic": image_topic, "imu_topic": imu_topic, "gt_topic": gt_topic})


def read_ground_truth(path: str | Path, what: str = "ground-truth file", topic: str | None = None) -> Trajectory:
    """Ground truth from any supported source: an ASL dataset folder, an EuRoC csv (17, 8 or 4
    columns), a TUM file (8 whitespace-separated columns, seconds) or a ROS bag (its ``topic``,
    or the one found from the message types); ``what`` names the file in errors (the same
    readers load estimates)."""
    from .rosbag import is_bag, read_ground_truth_bag
    path = Path(path)
    if is_bag(path):
        return read_ground_truth_bag(path, topic)
    from .euroc import read_ground_truth_file, read_ground_truth_of_folder
    return read_ground_truth_of_folder(path) if path.is_dir() else read_ground_truth_file(path, what)
