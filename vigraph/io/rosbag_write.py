"""A loaded dataset written as a ROS bag (``vigraph to-bag``): the camera, IMU and ground truth
as a recording holds them, for systems that read bags (OpenVINS, Kimera, VINS-Fusion) and for
the bag reader's tests (vigraph.io.rosbag reads it back to the folder's values exactly).

Topics ``/cam0/image_raw`` (sensor_msgs/Image mono8, or CompressedImage PNG: lossless),
``/imu0`` (sensor_msgs/Imu, orientation unknown: covariance -1) and ``/vicon/body`` (the
ground truth of the IMU: PoseStamped, TransformStamped or nav_msgs/Odometry with the twist in
the body frame); header stamp = record time = the sample's time. ROS 1: one .bag file; ROS 2:
a bag folder (sqlite3 or MCAP storage), rosbag2 version 9. Images are read one at a time."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..geometry import rot_to_quat_xyzw
from .outputs import check_output, register_path


def _time(ts, t_ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9))


def _header(ts, ros: int, t_ns: int, frame: str):
    H = ts.types["std_msgs/msg/Header"]
    if ros == 1:
        return H(seq=0, stamp=_time(ts, t_ns), frame_id=frame)
    return H(stamp=_time(ts, t_ns), frame_id=frame)


def _image_msg(ts, ros, t_ns, img: np.ndarray, compressed: bool, encoding: str = "mono8"):
    if compressed:
        from .images import encode_png
        buf = encode_png(img)
        return "sensor_msgs/msg/CompressedImage", ts.types["sensor_msgs/msg/CompressedImage"](
            header=_header(ts, ros, t_ns, "cam0"), format="mono8; png compressed", data=np.frombuffer(buf, np.uint8))
    data = img
    if encoding == "rgb8":
        data = np.repeat(img[:, :, None], 3, axis=2)
    elif encoding == "mono16":
        data = (img.astype(np.uint16) << 8).astype("<u2")
    raw = np.ascontiguousarray(data).view(np.uint8).ravel()
    step = raw.size // img.shape[0]
    return "sensor_msgs/msg/Image", ts.types["sensor_msgs/msg/Image"](
        header=_header(ts, ros, t_ns, "cam0"), height=img.shape[0], width=img.shape[1], encoding=encoding,
        is_bigendian=0, step=step, data=raw)


def _imu_msg(ts, ros, t_ns, w, a):
    V, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    return "sensor_msgs/msg/Imu", ts.types["sensor_msgs/msg/Imu"](
        header=_header(ts, ros, t_ns, "imu0"), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.full(9, -1.0), angular_velocity=V(x=w[0], y=w[1], z=w[2]),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=a[0], y=a[1], z=a[2]),
        linear_acceleration_covariance=np.zeros(9))


def _gt_msg(ts, ros, kind, t_ns, p, q, v_B):
    T = ts.types
    P, Q, V = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    quat = Q(x=q[0], y=q[1], z=q[2], w=q[3])
    header = _header(ts, ros, t_ns, "world")
    if kind == "pose":
        return "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](
            header=header, pose=T["geometry_msgs/msg/Pose"](position=P(x=p[0], y=p[1], z=p[2]), orientation=quat))
    if kind == "transform":
        return "geometry_msgs/msg/TransformStamped", T["geometry_msgs/msg/TransformStamped"](
            header=header, child_frame_id="imu0", transform=T["geometry_msgs/msg/Transform"](
                translation=V(x=p[0], y=p[1], z=p[2]), rotation=quat))
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](position=P(x=p[0], y=p[1], z=p[2]), orientation=quat),
        covariance=np.zeros(36))
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=V(x=v_B[0], y=v_B[1], z=v_B[2]), angular=V(x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    return "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](header=header, child_frame_id="imu0", pose=pose,
                                                              twist=twist)


GT_KINDS = ("pose", "transform", "odometry")


def write_bag(ds, out: Path, ros: int = 1, compressed: bool = False, gt: str | None = "pose",
              storage: str = "sqlite3", encoding: str = "mono8", frames: slice = slice(None),
              topics: dict | None = None, zero_image_stamps: bool = False, gt_quat_xyzw=None,
              chunk_compression: str | None = None, overwrite: bool = False) -> Path:
    """Write the loaded dataset ``ds`` (its frames ``frames``, the whole IMU and ground truth)
    to ``out``: a ROS 1 .bag, or a ROS 2 bag folder (``storage`` sqlite3 or mcap); ``gt`` one
    of GT_KINDS or None; ``encoding`` of raw images mono8, rgb8 or mono16 (the grey replicated /
    shifted: the reader gives the same grey back); ``topics`` renames image / imu / gt;
    ``zero_image_stamps`` leaves the image stamps 0 (as some drivers do; record times stay);
    ``gt_quat_xyzw``: the ground truth's quaternions as its file has them (else from its
    rotations: equal to them only to rounding); ``chunk_compression`` of a ROS 1 bag: None, 'bz2'
    or 'lz4' (as ``rosbag record --bz2 / --lz4`` writes). Written beside ``out`` and moved onto it;
    an existing ``out`` is replaced only with ``overwrite`` and only when it is a bag this function
    wrote (vigraph.io.outputs), never the dataset's own folder."""
    from rosbags.typesys import Stores, get_typestore
    out = check_output(out, "to-bag", overwrite, [ds.root], kind="file")
    topics = {"image": "/cam0/image_raw", "imu": "/imu0", "gt": "/vicon/body"} | (topics or {})
    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    serialize = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    if ros == 1:
        from rosbags.rosbag1 import Writer
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    tmp = work / out.name  # a ROS 2 bag names its storage file after its folder
    conns = {}

    def put(topic, t_ns, msgtype, msg, log_ns=None):
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        writer.write(conns[topic], int(t_ns if log_ns is None else log_ns), serialize(msg, msgtype))

    try:
        writer = Writer(tmp) if ros == 1 else Writer(tmp, version=9, storage_plugin=(
            StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3))
        if ros == 1 and chunk_compression:
            writer.set_compression(Writer.CompressionFormat[chunk_compression.upper()])
        with writer:
            for i in range(len(ds.imu.t_ns)):
                put(topics["imu"], ds.imu.t_ns[i], *_imu_msg(ts, ros, int(ds.imu.t_ns[i]), ds.imu.gyro[i], ds.imu.accel[i]))
            for f in range(len(ds.frame_t_ns))[frames]:
                if not ds.has_image(f):
                    continue
                t = int(ds.frame_t_ns[f])
                put(topics["image"], t, *_image_msg(ts, ros, 0 if zero_image_stamps else t, ds.image(f), compressed,
                                                    encoding), log_ns=t)
            g = ds.ground_truth
            if gt and g is not None and g.R_W_B is not None:
                q = rot_to_quat_xyzw(g.R_W_B) if gt_quat_xyzw is None else gt_quat_xyzw
                v_B = np.einsum("nji,nj->ni", g.R_W_B, g.v_W) if g.v_W is not None else np.zeros((len(g), 3))
                for i in range(len(g)):
                    put(topics["gt"], g.t_ns[i], *_gt_msg(ts, ros, gt, int(g.t_ns[i]), g.p_W[i], q[i], v_B[i]))
        check_output(out, "to-bag", overwrite, kind="file")  # nobody put anything there meanwhile
        if out.exists():  # moved aside, removed only once the new bag is in place
            old = work / f"{out.name}.old"
            out.replace(old)
        tmp.replace(out)
        register_path(out, "to-bag")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out
