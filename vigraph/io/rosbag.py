"""ROS bags as datasets: ROS 1 ``.bag`` files and ROS 2 bags (a folder with metadata.yaml, or
one ``.db3`` / ``.mcap`` file), read with the ``rosbags`` library - no ROS installation.

What is read (topics found from their message types when not named):

- images: ``sensor_msgs/Image`` (mono8/16, rgb8, bgr8, rgba8, bgra8, Bayer 8-bit) or
  ``sensor_msgs/CompressedImage`` (any format OpenCV decodes), turned into 8-bit grey as
  the folder reader's ``cv2.imread(..., IMREAD_GRAYSCALE)`` does;
- the IMU: ``sensor_msgs/Imu`` (angular_velocity, linear_acceleration);
- ground truth, if any: ``geometry_msgs`` PoseStamped, PoseWithCovarianceStamped,
  TransformStamped, PointStamped (position only) or ``nav_msgs/Odometry`` (its twist is in the
  child frame, REP 105: v_W = R_W_B v_B). The pose is taken as the IMU's: a bag carries no
  marker-to-IMU calibration (an ASL folder's vicon0/sensor.yaml).

Times are the messages' header stamps (the sensors' clocks), not the bag's record times; a
topic whose stamps are all zero (a driver that leaves them unset) falls back to the record
times, with a note. Messages are sorted by stamp; a repeated stamp keeps the first message.

Calibration: a bag holds none that vigraph reads, so ``calib`` is a Kalibr camchain.yaml (it
must give T_cam_imu, intrinsics and resolution) or an ASL cam0 sensor.yaml, and ``imu_calib``
a Kalibr imu.yaml or an ASL imu0 sensor.yaml (or the camchain carries the IMU noise keys).

Memory stays bounded for any size of bag: the IMU and ground truth are read whole (a few
numbers a sample), the image topic once for its stamps, and each frame's image when it is
asked for - by one streamed pass when frames are asked for in order (the tracker), by the
bag's time index otherwise (:class:`BagImages`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..types import Trajectory
from .calibration import NEEDS_ALL, camera_file, imu_file, resolve

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
IMU_TYPES = ("sensor_msgs/msg/Imu",)
GT_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
            "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry", "geometry_msgs/msg/PointStamped")
BAG_SUFFIXES = (".bag", ".db3", ".mcap")
# When a bag has several topics of a kind, the first whose name holds one of these is read.
PREFERRED = {"image": ("cam0", "left", "image_raw"), "IMU": ("imu0", "imu"),
             "ground-truth": ("groundtruth", "ground_truth", "vicon", "mocap", "leica", "gt")}
TOPIC_KEYS = ("image_topic", "imu_topic", "gt_topic")  # io.dataset.read_bag's topic arguments, RunConfig's keys


def is_bag(path: str | Path) -> bool:
    """True for a ROS 1 .bag, a ROS 2 .db3 / .mcap file or a ROS 2 bag folder (metadata.yaml)."""
    p = Path(path)
    if p.suffix in BAG_SUFFIXES:
        return not p.is_dir()
    return p.is_dir() and (p / "metadata.yaml").is_file()


def topics_of(source) -> dict:
    """The bag topics a RunConfig or the command line's arguments name (None: found from the bag)."""
    return {k: getattr(source, k, None) for k in TOPIC_KEYS}


def open_bag(path: str | Path):
    """An open rosbags AnyReader of ``path`` (ROS 2 bags without embedded message definitions
    use the Humble ones: the sensor messages read here are the same in every distribution)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    p = Path(path)
    if not p.exists():
        raise DatasetError("bag not found", p)
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # rosbags raises several unrelated types for a damaged file
        raise DatasetError(f"cannot read the bag ({type(e).__name__}: {e})", p) from None
    return reader


def stamp_ns(msg) -> int:
    """A message's header stamp [ns]."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _listing(reader) -> str:
    return ", ".join(f"{name} ({info.msgtype}, {info.msgcount})" for name, info in sorted(reader.topics.items()))


def find_topic(reader, path: Path, wanted: str | None, types: tuple, what: str, flag: str,
               required: bool = True) -> tuple[str | None, list[str]]:
    """(the topic to read, notes): ``wanted`` if given (checked to exist and to have one of
    ``types``), else the bag's topic of those types (PREFERRED names first when there are
    several; a note says which was taken). None when there is none and it is not ``required``."""
    topics = reader.topics
    if wanted is not None:
        if wanted not in topics:
            raise DatasetError(f"topic '{wanted}' ({flag}) not found; the bag has: {_listing(reader)}", path)
        if topics[wanted].msgtype not in types:
            raise DatasetError(f"topic '{wanted}' ({flag}) holds {topics[wanted].msgtype}, not {what} messages "
                               f"({' or '.join(types)})", path)
        if not topics[wanted].msgcount:
            raise DatasetError(f"topic '{wanted}' ({flag}) has no messages", path)
        return wanted, []
    found = sorted(name for name, info in topics.items() if info.msgtype in types and info.msgcount)
    if not found:
        if not required:
            return None, []
        raise DatasetError(f"no {what} topic ({' or '.join(types)}) with messages; the bag has: "
                           f"{_listing(reader) or 'no topics'}", path)
    rank = lambda name: next((i for i, k in enumerate(PREFERRED[what]) if k in name.lower()), 99)  # noqa: E731
    chosen = min(found, key=lambda name: (rank(name), name))
    notes = []
    if len(found) > 1:
        notes.append(f"{path}: {len(found)} {what} topics ({', '.join(found)}): read {chosen} ({flag} picks another)")
    return chosen, notes


@dataclass(frozen=True)
class TopicMessages:
    """A topic read in stamp order: ``t_ns`` the stamps (the record times when ``by_log``),
    ``log_ns`` the record times, ``values`` what the parser made of each message."""

    t_ns: np.ndarray
    log_ns: np.ndarray
    values: list
    by_log: bool
    notes: list


def read_topic(reader, path: Path, topic: str, parse=None) -> TopicMessages:
    """Every message of ``topic`` in stamp order: ``parse(msg, where)`` gives each message's
    value (None: only the stamps are kept); repeated stamps keep the first message."""
    conns = [c for c in reader.connections if c.topic == topic]
    stamps, logs, values = [], [], []
    for i, (conn, log_ns, raw) in enumerate(reader.messages(connections=conns), 1):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as e:
            raise DatasetError(f"topic {topic}, message {i}: cannot be decoded ({e})", path) from None
        stamps.append(stamp_ns(msg))
        logs.append(log_ns)
        try:
            values.append(None if parse is None else parse(msg, f"topic {topic}, message {i}"))
        except DatasetError as e:  # the parser names the message; the bag is named here
            raise DatasetError(e.reason, path) from None
    stamps, logs = np.array(stamps, np.int64), np.array(logs, np.int64)
    t, valid, notes = _stamps(stamps, logs, path, topic)
    order, t, more = _order(t, valid, path, topic)
    return TopicMessages(t, logs[order], [values[k] for k in order], not np.any(stamps), notes + more)


def _stamps(stamps: np.ndarray, logs: np.ndarray, path: Path, topic: str
            ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(the times to use, which messages have one, notes): the header stamps; the record times
    when every stamp is zero (a driver that sets none); a message without a stamp among stamped
    ones is left out."""
    zero = stamps == 0
    if len(stamps) and zero.all():
        return logs, np.ones(len(stamps), bool), [f"{path}: topic {topic} has no header stamps (all zero): the bag's record "
                                    "times are used"]
    if zero.any():
        return stamps, ~zero, [f"{path}: topic {topic}: {int(zero.sum())} message(s) without a header stamp "
                               f"(0; the first is message {int(np.argmax(zero)) + 1}) left out"]
    return stamps, ~zero, []


def _order(t: np.ndarray, valid: np.ndarray, path: Path, topic: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(the valid messages' order by stamp without repeats, the sorted stamps, notes)."""
    idx = np.flatnonzero(valid)
    order = idx[np.argsort(t[idx], kind="stable")]
    ts = t[order]
    keep = np.ones(len(ts), bool)
    keep[1:] = np.diff(ts) > 0
    notes = []
    if np.any(order != idx):
        notes.append(f"{path}: topic {topic}: messages recorded out of stamp order were sorted by stamp")
    if not np.all(keep):
        notes.append(f"{path}: topic {topic}: {int(np.sum(~keep))} message(s) repeat an earlier stamp; "
                     "the first of each is kept")
    return order[keep], ts[keep], notes


def _vec(v) -> tuple[float, float, float]:
    return float(v.x), float(v.y), float(v.z)


def _imu_sample(msg, where: str) -> tuple:
    values = _vec(msg.angular_velocity) + _vec(msg.linear_acceleration)
    if not np.all(np.isfinite(values)):
        raise DatasetError(f"{where}: non-finite angular velocity or acceleration {values}")
    return values


def _pose_of(msg):
    """(position, quaternion xyzw, body velocity or None) of a ground-truth message."""
    if hasattr(msg, "transform"):
        return _vec(msg.transform.translation), msg.transform.rotation, None
    if hasattr(msg, "point"):
        return _vec(msg.point), None, None
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    twist = _vec(msg.twist.twist.linear) if hasattr(msg, "twist") else None
    return _vec(pose.position), pose.orientation, twist


def _gt_sample(msg, where: str) -> tuple:
    p, q, v_B = _pose_of(msg)
    q = None if q is None else (float(q.x), float(q.y), float(q.z), float(q.w))
    values = p + (q or ()) + (v_B or ())
    if not np.all(np.isfinite(values)):
        raise DatasetError(f"{where}: non-finite pose {values}")
    from .euroc import QUAT_NORM_TOL
    if q is not None and abs(np.linalg.norm(q) - 1) > QUAT_NORM_TOL:
        raise DatasetError(f"{where}: quaternion has norm {np.linalg.norm(q):.4f}, not 1")
    return p, q, v_B


def read_bag_ground_truth(reader, path: Path, topic: str) -> Trajectory:
    """The ground-truth topic as a Trajectory (poses in the bag's world frame, taken as the IMU's)."""
    from ..geometry import quat_xyzw_to_rot
    msgs = read_topic(reader, path, topic, _gt_sample)
    t, samples = msgs.t_ns, msgs.values
    p = np.array([s[0] for s in samples], float)
    R = v_W = None
    if samples[0][1] is not None:
        R = quat_xyzw_to_rot(np.array([s[1] for s in samples], float))
        if samples[0][2] is not None:
            v_W = np.einsum("nij,nj->ni", R, np.array([s[2] for s in samples], float))
    return Trajectory(t, p, R, v_W)


def read_ground_truth_bag(path: str | Path, topic: str | None = None) -> Trajectory:
    """Ground truth of a bag (``vigraph eval --gt RECORDING.bag``): ``topic``, or the one
    found from the message types (module docstring)."""
    path = Path(path)
    reader = open_bag(path)
    try:
        name, _ = find_topic(reader, path, topic, GT_TYPES, "ground-truth", "--gt-topic")
        return read_bag_ground_truth(reader, path, name)
    finally:
        reader.close()


class BagImages:
    """The images of one topic of a bag, frame by frame: ``gray(i, size)`` reads frame i's
    message (in order: from one open stream; out of order: from the bag's time index).

    log_ns / key_ns : per frame, the message's record time and its stamp (what identifies it;
    the record time when the topic has no stamps)."""

    def __init__(self, path: Path, topic: str, log_ns: np.ndarray, key_ns: np.ndarray, by_log: bool):
        self.path, self.topic = Path(path), topic
        self.log_ns, self.key_ns, self.by_log = log_ns, key_ns, by_log
        self._reader = self._stream = None
        self._next = -1

    def __getstate__(self):  # a process of a batch opens its own reader
        return self.__dict__ | {"_reader": None, "_stream": None, "_next": -1}

    def __len__(self) -> int:
        return len(self.key_ns)

    def close(self) -> None:
        """Close the bag (a later ``gray`` opens it again)."""
        if self._reader is not None:
            self._reader.close()
        self._reader = self._stream = None

    def _message(self, i: int):
        if self._reader is None:
            self._reader = open_bag(self.path)
            self._conns = [c for c in self._reader.connections if c.topic == self.topic]
        for attempt in range(2):
            if self._stream is None or self._next != i or attempt:
                self._stream = self._reader.messages(connections=self._conns, start=int(self.log_ns[i]))
            for conn, log_ns, raw in self._stream:
                msg = self._reader.deserialize(raw, conn.msgtype)
                if (log_ns if self.by_log else stamp_ns(msg)) == self.key_ns[i]:
                    self._next = i + 1
                    return msg, conn.msgtype
                if log_ns > self.log_ns[i] and attempt:
                    break
        self._stream = None
        raise DatasetError(f"topic {self.topic}: the message of frame {i} (stamp {self.key_ns[i]}) is gone", self.path)

    def gray(self, i: int, size: tuple[int, int] | None = None) -> np.ndarray:
        """Frame i's image as 8-bit grey (H, W); ``size`` = (width, height) it must have."""
        from .images import decode_ros_image
        msg, msgtype = self._message(i)
        return decode_ros_image(msg, msgtype, f"topic {self.topic}, frame {i}", self.path, size)


def _median_rate(t: np.ndarray) -> float:
    return 1e9 / float(np.median(np.diff(t))) if len(t) > 1 else 0.0


def _camchain_topic(calib, camera: str, path: Path) -> str:
    """The image topic of camchain section ``camera`` (Kalibr's ``rostopic``), or a DatasetError
    asking for --image-topic."""
    from .calibration import is_asl
    from .sensor_yaml import load_yaml
    doc = load_yaml(Path(calib), "camera calibration file") if calib is not None else {}
    sec = doc.get(camera) if not is_asl(doc) else None
    topic = sec.get("rostopic") if isinstance(sec, dict) else None
    if not isinstance(topic, str) or not topic:
        given = f"{calib} gives no {camera} rostopic" if calib is not None else "no --calib names its topic"
        raise DatasetError(f"which topic holds {camera}'s images? {given}: give --image-topic", path)
    return topic


def bag_calibration(path: Path, calib: str | Path | None, imu_calib: str | Path | None, imu_rate: float | None,
                    needs: tuple[str, ...] = NEEDS_ALL, camera_name: str = "cam0"):
    """The calibration of a bag (a bag holds none vigraph reads) from ``calib`` (a Kalibr
    camchain or an ASL cam0 sensor.yaml) and ``imu_calib`` (a Kalibr imu.yaml or an ASL imu0
    sensor.yaml), value by value (vigraph.io.calibration); an IMU rate the files do not give is
    ``imu_rate`` (the bag's measured one), a camera rate missing stays 0 (read_dataset measures it)."""
    parts = [camera_file(calib, camera=camera_name)] if calib is not None else []
    if imu_calib is not None:
        parts.append(imu_file(imu_calib))
    camera = (f"{calib} gives no intrinsics, and a bag holds no camera calibration: the camchain must give the whole "
              f"camera (intrinsics, resolution, distortion, as Kalibr's camchain-imucam.yaml does), or --calib an ASL "
              f"cam0/sensor.yaml" if calib is not None else
              f"a bag holds no calibration vigraph reads: give --calib (a Kalibr camchain.yaml with intrinsics and "
              f"resolution, or an ASL cam0/sensor.yaml) for {path}")
    return resolve(parts, needs, imu_rate, None, hints={
        "camera": camera,
        "imu_noise": f"a bag holds no IMU noise: give --imu-calib (a Kalibr imu.yaml or an ASL imu0/sensor.yaml), "
                     f"or a camchain with the IMU noise keys, for {path}"})


def bag_source(path: str | Path, image_topic: str | None = None, imu_topic: str | None = None,
               gt_topic: str | None = None, calib: str | Path | None = None, imu_calib: str | Path | None = None,
               needs: tuple[str, ...] = NEEDS_ALL, camera: str = "cam0"):
    """A bag as a :class:`vigraph.io.dataset.Dataset` (the folder source's type: the same
    pipeline runs on both; vigraph.io.dataset.read_dataset checks and warns); images stay in
    the bag (:class:`BagImages`). Topics, times and calibration: module docstring; ``needs``
    the calibration values that must be determined. ``camera``: the camchain's section read
    (cam0, cam1, ...); a camera other than cam0 takes its images from ``image_topic``, else from
    the section's ``rostopic``."""
    from .streams import Dataset, condition_imu, coverage_notes, frame_spacing_notes
    path = Path(path)
    if camera != "cam0" and image_topic is None:
        image_topic = _camchain_topic(calib, camera, path)
    reader = open_bag(path)
    try:
        img_name, notes = find_topic(reader, path, image_topic, IMAGE_TYPES, "image", "--image-topic")
        imu_name, more = find_topic(reader, path, imu_topic, IMU_TYPES, "IMU", "--imu-topic")
        gt_name, gt_notes = find_topic(reader, path, gt_topic, GT_TYPES, "ground-truth", "--gt-topic",
                                       required=False)
        notes += more + gt_notes
        imu_msgs = read_topic(reader, path, imu_name, _imu_sample)
        t, values = imu_msgs.t_ns, np.array(imu_msgs.values, float).reshape(-1, 6)
        cal = bag_calibration(path, calib, imu_calib, _median_rate(t), needs, camera)
        camera, noise, offset = cal.camera, cal.noise, cal.time_offset_s
        imu, more = condition_imu(t, values[:, :3], values[:, 3:], noise.rate_hz if noise else None,
                                  f"{path} topic {imu_name}", lambda row: f"message {row + 1} in stamp order")
        # the images' stamps only (the long pass, after the checks): the pixels stay in the bag
        frames = read_topic(reader, path, img_name)
        notes += imu_msgs.notes + more + frames.notes
        frame_t = frames.t_ns
        images = BagImages(path, img_name, frames.log_ns, frame_t, frames.by_log)
        if camera is not None and not camera.rate_hz and len(frame_t) > 1:
            import dataclasses
            camera = dataclasses.replace(camera, rate_hz=_median_rate(frame_t))
        where = f"{path} topic {img_name}"
        notes += frame_spacing_notes(where, frame_t) + coverage_notes(where, frame_t, imu.t_ns)
        gt = None if gt_name is None else read_bag_ground_truth(reader, path, gt_name)
    finally:
        reader.close()
    return Dataset(path, imu, noise, camera, frame_t, (), None, gt, gt_name or "", tuple(notes), offset,
                   tuple(cal.summary()), images, imu_source=f"{path} topic {imu_name}", frames_source=where)
