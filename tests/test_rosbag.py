"""ROS bags (vigraph.io.rosbag): bags written by rosbags' own writers from an ASL dataset read
back equal to the folder reader (images, IMU, frame times, ground truth), ROS 1 and ROS 2
(sqlite3 and MCAP), raw and compressed images; topics found or named; bad input in one line;
memory bounded; `vigraph run/init/track/eval` on a bag as on the folder."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from vigraph.cli import main
from vigraph.errors import DatasetError
from vigraph.io.dataset import read_dataset
from vigraph.io.images import decode_ros_image as decode_image
from vigraph.io.dataset import read_bag
from vigraph.io.rosbag import is_bag
from vigraph.io.rosbag_write import write_bag
from vigraph.io.table import read_table


def _asl_calib(root: Path) -> dict:
    mav0 = root / "mav0"
    return {"calib": mav0 / "cam0" / "sensor.yaml", "imu_calib": mav0 / "imu0" / "sensor.yaml"}


@pytest.fixture(scope="module")
def euroc():
    """The shared EuRoC V1_01 slice as the folder reader loads it, and its ground-truth
    quaternions as the file holds them (x, y, z, w)."""
    root = shared_path("euroc", "V1_01_easy")
    ds = read_dataset(root, warn=False)
    q_wxyz = read_table(root / "mav0" / "state_groundtruth_estimate0" / "data.csv", 17, allow_header=True).floats[:, 3:7]
    return root, ds, q_wxyz[:, [1, 2, 3, 0]]


def _short_imu(ds):
    """``ds`` with the IMU of its frames' span only (+1 s): V1_01's whole 145 s stream is 29,120
    messages to write and read for tests about the images and topics."""
    import dataclasses

    from vigraph.types import ImuSamples
    keep = ds.imu.t_ns <= ds.frame_t_ns[-1] + 10**9
    return dataclasses.replace(ds, imu=ImuSamples(ds.imu.t_ns[keep], ds.imu.gyro[keep], ds.imu.accel[keep]))


def _assert_same(bag, ds, velocity: bool):
    np.testing.assert_array_equal(bag.imu.t_ns, ds.imu.t_ns)
    np.testing.assert_array_equal(bag.imu.gyro, ds.imu.gyro)
    np.testing.assert_array_equal(bag.imu.accel, ds.imu.accel)
    np.testing.assert_array_equal(bag.frame_t_ns, ds.frame_t_ns)
    for i in range(len(ds.frame_t_ns)):
        np.testing.assert_array_equal(bag.image(i), ds.image(i))
    g, h = bag.ground_truth, ds.ground_truth
    np.testing.assert_array_equal(g.t_ns, h.t_ns)
    np.testing.assert_array_equal(g.p_W, h.p_W)
    np.testing.assert_array_equal(g.R_W_B, h.R_W_B)
    if velocity:  # Odometry's twist is in the body frame: R (R^T v) equals v to rounding
        np.testing.assert_allclose(g.v_W, h.v_W, atol=1e-12)
    else:
        assert g.v_W is None
    for name in ("fx", "fy", "cx", "cy", "width", "height", "distortion", "rate_hz"):
        assert getattr(bag.camera, name) == getattr(ds.camera, name)
    np.testing.assert_array_equal(bag.camera.coeffs, ds.camera.coeffs)
    np.testing.assert_array_equal(bag.camera.T_B_C, ds.camera.T_B_C)
    assert bag.imu_noise == ds.imu_noise


@pytest.mark.parametrize("ros, compressed, gt, storage", [
    (1, False, "pose", None), (1, True, "transform", "lz4"), (1, False, "odometry", "bz2"),
    (2, False, "odometry", "sqlite3"), (2, True, "pose", "mcap")])
def test_bag_round_trip_equals_the_folder_reader(euroc, tmp_path, ros, compressed, gt, storage):
    """storage: a ROS 1 bag's chunk compression, a ROS 2 bag's storage plugin."""
    root, ds, q = euroc
    out = write_bag(ds, tmp_path / ("rec.bag" if ros == 1 else "rec"), ros=ros, compressed=compressed, gt=gt,
                    storage=storage if ros == 2 else "sqlite3", chunk_compression=storage if ros == 1 else None,
                    gt_quat_xyzw=q)
    assert is_bag(out)
    bag = read_bag(out, warn=False, **_asl_calib(root))
    _assert_same(bag, ds, velocity=gt == "odometry")
    assert bag.gt_source == "/vicon/body" and not bag.n_missing_images and bag.has_images


def test_ros2_storage_file_and_encodings(euroc, tmp_path):
    """A bare .mcap file reads like its folder; rgb8 and mono16 images give the folder's grey."""
    root, ds, q = euroc
    for enc in ("rgb8", "mono16"):
        out = write_bag(ds, tmp_path / enc, ros=2, storage="mcap", encoding=enc, frames=slice(0, 5), gt=None)
        bag = read_bag(next(out.glob("*.mcap")), warn=False, **_asl_calib(root))
        assert bag.ground_truth is None and len(bag.frame_t_ns) == 5
        for i in range(5):
            np.testing.assert_array_equal(bag.image(i), ds.image(i))


def _peak_growth(fn) -> tuple[object, int]:
    """(fn(), the traced memory's peak above what was held before it) [bytes]."""
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    out = fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return out, peak - before


def test_images_are_streamed_in_bounded_memory(euroc, tmp_path):
    """Memory does not grow with the images of a bag: loading a bag of 95 frames peaks no
    higher than one of 10 (the IMU and the bag's index are the rest), and reading all 95
    images holds a few at a time."""
    root, ds, _ = euroc
    ds = _short_imu(ds)  # (the whole IMU took 25 s of deserialising under tracemalloc)
    one = ds.camera.width * ds.camera.height
    small, large = (write_bag(ds, tmp_path / f"{n}.bag", frames=slice(0, n), gt=None) for n in (10, 95))
    read_bag(small, warn=False, **_asl_calib(root))  # imports and compiled types out of the count
    _, peak_small = _peak_growth(lambda: read_bag(small, warn=False, **_asl_calib(root)))
    bag, peak_large = _peak_growth(lambda: read_bag(large, warn=False, **_asl_calib(root)))
    assert peak_large - peak_small < 3 * one, f"{(peak_large - peak_small) / one:.1f} images more for 85 more frames"
    bag.image(0)  # opens the bag's reader
    total, peak = _peak_growth(lambda: sum(int(bag.image(i)[0, 0] >= 0) for i in range(1, 95)))
    assert total == 94 and peak < 8 * one, f"peak {peak / one:.1f} images while reading {total}"
    for i in (50, 3, 94, 0):  # out of order: each frame by the bag's time index
        np.testing.assert_array_equal(bag.image(i), ds.image(i))


def test_topics_found_named_and_refused(euroc, tmp_path):
    root, ds, _ = euroc
    ds = _short_imu(ds)
    out = write_bag(ds, tmp_path / "rec.bag", frames=slice(0, 10), topics={"image": "/camera/left/image_raw"})
    bag = read_bag(out, warn=False, **_asl_calib(root))
    assert len(bag.frame_t_ns) == 10
    with pytest.raises(DatasetError, match=r"topic '/cam0/image_raw' \(--image-topic\) not found; the bag has: "
                                           r"/camera/left/image_raw \(sensor_msgs/msg/Image, 10\), /imu0"):
        read_bag(out, image_topic="/cam0/image_raw", **_asl_calib(root))
    with pytest.raises(DatasetError, match=r"topic '/imu0' \(--image-topic\) holds sensor_msgs/msg/Imu, not image"):
        read_bag(out, image_topic="/imu0", **_asl_calib(root))
    with pytest.raises(DatasetError, match="a bag holds no calibration vigraph reads: give --calib"):
        read_bag(out)
    with pytest.raises(DatasetError, match="a bag holds no IMU noise"):
        read_bag(out, calib=_asl_calib(root)["calib"])
    with pytest.raises(DatasetError, match="is for ROS bags; this is a dataset folder"):
        read_dataset(root, topics={"imu_topic": "/imu0"})


def test_two_image_topics_and_unset_stamps(euroc, tmp_path):
    """Of two camera topics cam0's is read with a note naming both; a driver's zero stamps
    fall back to the record times."""
    root, ds, _ = euroc
    ds = _short_imu(ds)
    out = write_bag(ds, tmp_path / "rec", ros=2, frames=slice(0, 6), gt=None, zero_image_stamps=True)
    bag = read_bag(out, warn=False, **_asl_calib(root))
    np.testing.assert_array_equal(bag.frame_t_ns, ds.frame_t_ns[:6])
    assert any("has no header stamps (all zero)" in n for n in bag.warnings)
    np.testing.assert_array_equal(bag.image(5), ds.image(5))
    two = write_bag(ds, tmp_path / "two.bag", frames=slice(0, 4), gt=None, topics={"image": "/cam1/image_raw"})
    _add_topic(two, ds, "/cam0/image_raw")
    bag = read_bag(two, warn=False, **_asl_calib(root))
    assert any("2 image topics (/cam0/image_raw, /cam1/image_raw): read /cam0/image_raw (--image-topic picks "
               "another)" in n for n in bag.warnings)
    assert len(read_bag(two, image_topic="/cam1/image_raw", warn=False, **_asl_calib(root)).frame_t_ns) == 4


def test_a_bags_second_camera_is_read_from_its_camchain_topic(euroc, tmp_path):
    """camera cam1 reads the camchain's cam1 section and its rostopic (issue 45); without a
    topic to take it from, one error asking for --image-topic."""
    import yaml
    root, ds, _ = euroc
    ds = _short_imu(ds)
    two = write_bag(ds, tmp_path / "two.bag", frames=slice(0, 4), gt=None, topics={"image": "/cam0/image_raw"})
    _add_topic(two, ds, "/cam1/image_raw")
    c = ds.camera
    section = {"camera_model": "pinhole", "intrinsics": [c.fx, c.fy, c.cx, c.cy], "distortion_model": "radtan",
               "distortion_coeffs": c.coeffs.tolist(), "resolution": [c.width, c.height],
               "T_cam_imu": np.linalg.inv(c.T_B_C).tolist()}
    chain = {"cam0": {**section, "rostopic": "/cam0/image_raw"},
             "cam1": {**section, "intrinsics": [c.fx + 1, c.fy, c.cx, c.cy], "rostopic": "/cam1/image_raw"}}
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(chain))
    imu = root / "mav0" / "imu0" / "sensor.yaml"
    cam1 = read_dataset(two, calib=tmp_path / "camchain.yaml", imu_calib=imu, camera="cam1", warn=False)
    assert len(cam1.frame_t_ns) == 3 and cam1.camera.fx == c.fx + 1 and "/cam1/image_raw" in cam1.frames_source
    del chain["cam1"]["rostopic"]
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(chain))
    with pytest.raises(DatasetError, match="which topic holds cam1's images.*gives no cam1 rostopic: give --image-topic"):
        read_dataset(two, calib=tmp_path / "camchain.yaml", imu_calib=imu, camera="cam1")
    picked = read_dataset(two, calib=tmp_path / "camchain.yaml", imu_calib=imu, camera="cam1", warn=False,
                          topics={"image_topic": "/cam1/image_raw"})
    assert len(picked.frame_t_ns) == 3


def _add_topic(bag_path: Path, ds, topic: str) -> None:
    """Rewrite a ROS 1 bag with a second camera topic of 3 frames."""
    from rosbags.rosbag1 import Reader, Writer
    tmp = bag_path.with_suffix(".tmp.bag")
    with Reader(bag_path) as r, Writer(tmp) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest) for c in r.connections}
        img = next(c for c in r.connections if c.msgtype.endswith("Image"))
        extra = w.add_connection(topic, img.msgtype, msgdef=img.msgdef.data, md5sum=img.digest)
        n = 0
        for c, t, raw in r.messages():
            w.write(conns[c.id], t, raw)
            if c.id == img.id and n < 3:
                w.write(extra, t, raw)
                n += 1
    tmp.replace(bag_path)


def test_kalibr_calibration_of_a_bag(euroc, tmp_path):
    """A Kalibr camchain + imu.yaml give the bag's camera and IMU noise (the ASL files' values
    written the Kalibr way) and its clock offset."""
    import yaml
    root, ds, _ = euroc
    out = write_bag(ds, tmp_path / "rec.bag", frames=slice(0, 3), gt=None)
    c, n = ds.camera, ds.imu_noise
    cam = {"cam0": {"camera_model": "pinhole", "intrinsics": [c.fx, c.fy, c.cx, c.cy],
                    "distortion_model": "radtan", "distortion_coeffs": c.coeffs.tolist(),
                    "resolution": [c.width, c.height], "T_cam_imu": np.linalg.inv(c.T_B_C).tolist(),
                    "timeshift_cam_imu": 0.004}}
    imu = {"imu0": {"gyroscope_noise_density": n.gyro_noise_density, "gyroscope_random_walk": n.gyro_random_walk,
                    "accelerometer_noise_density": n.accel_noise_density,
                    "accelerometer_random_walk": n.accel_random_walk}}
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(cam))
    (tmp_path / "imu.yaml").write_text(yaml.safe_dump(imu))
    bag = read_bag(out, calib=tmp_path / "camchain.yaml", imu_calib=tmp_path / "imu.yaml", warn=False)
    np.testing.assert_allclose(bag.camera.T_B_C, c.T_B_C, atol=1e-12)
    assert (bag.camera.fx, bag.camera.width, bag.camera.distortion) == (c.fx, c.width, c.distortion)
    assert bag.time_offset_s == 0.004 and bag.imu_noise.gyro_noise_density == n.gyro_noise_density
    assert bag.imu_noise.rate_hz == pytest.approx(200.0, rel=1e-3)  # no update_rate: the bag's own
    del cam["cam0"]["intrinsics"]
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(cam))
    with pytest.raises(DatasetError, match="camchain.yaml gives no intrinsics, and a bag holds no camera calibration: the camchain must give the whole camera"):
        read_bag(out, calib=tmp_path / "camchain.yaml", imu_calib=tmp_path / "imu.yaml")


def test_decode_image_bayer_and_bad_messages():
    import cv2
    from types import SimpleNamespace as NS
    rgb = np.random.default_rng(0).integers(0, 255, (8, 10, 3), dtype=np.uint8)
    bayer = np.zeros((8, 10), np.uint8)  # an RGGB mosaic of the image
    bayer[0::2, 0::2], bayer[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
    bayer[1::2, 0::2], bayer[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
    msg = NS(encoding="bayer_rggb8", height=8, width=10, step=10, is_bigendian=0, data=bayer.ravel())
    got = decode_image(msg, "sensor_msgs/msg/Image", "f", Path("b.bag"), (10, 8))
    np.testing.assert_array_equal(got, cv2.cvtColor(bayer, cv2.COLOR_BayerBG2GRAY))
    padded = NS(encoding="mono8", height=2, width=3, step=4, is_bigendian=0,
                data=np.array([1, 2, 3, 0, 4, 5, 6, 0], np.uint8))
    np.testing.assert_array_equal(decode_image(padded, "sensor_msgs/msg/Image", "f", Path("b"), None), [[1, 2, 3], [4, 5, 6]])
    big = NS(encoding="mono16", height=1, width=2, step=4, is_bigendian=1, data=np.array([1, 0, 2, 255], np.uint8))
    np.testing.assert_array_equal(decode_image(big, "sensor_msgs/msg/Image", "f", Path("b"), None), [[1, 2]])
    with pytest.raises(DatasetError, match=r"b.bag: topic /c, frame 3: image encoding 'yuv422' is not supported"):
        decode_image(NS(encoding="yuv422", height=1, width=1, step=2, is_bigendian=0, data=np.zeros(2, np.uint8)),
                     "sensor_msgs/msg/Image", "topic /c, frame 3", Path("b.bag"), None)
    with pytest.raises(DatasetError, match="needs 3 bytes a row, 2 rows; the message has step 3 and 4 bytes"):
        decode_image(NS(encoding="mono8", height=2, width=3, step=3, is_bigendian=0, data=np.zeros(4, np.uint8)),
                     "sensor_msgs/msg/Image", "f", Path("b"), None)
    with pytest.raises(DatasetError, match=r"compressed image \('jpeg'\) cannot be decoded"):
        decode_image(NS(format="jpeg", data=np.arange(20, dtype=np.uint8)), "sensor_msgs/msg/CompressedImage", "f",
                     Path("b"), None)
    with pytest.raises(DatasetError, match="image is 3x2, but the calibration says 752x480"):
        decode_image(padded, "sensor_msgs/msg/Image", "f", Path("b"), (752, 480))


def test_cli_on_a_bag_equals_the_folder(euroc, tmp_path, capsys):
    """`vigraph run` on the bag writes the folder's trajectory byte for byte; init, track and
    eval --gt BAG run; a damaged bag or a missing topic is one line, exit 2."""
    root, ds, q = euroc
    bag = write_bag(ds, tmp_path / "rec", ros=2, compressed=True, gt="pose", gt_quat_xyzw=q)
    cal = ["--calib", str(_asl_calib(root)["calib"]), "--imu-calib", str(_asl_calib(root)["imu_calib"])]
    assert main(["run", str(bag), *cal, "--backend", "msckf", "--out", str(tmp_path / "rb")]) == 0
    assert main(["run", str(root), "--backend", "msckf", "--out", str(tmp_path / "rf")]) == 0
    assert (tmp_path / "rb" / "trajectory.tum").read_bytes() == (tmp_path / "rf" / "trajectory.tum").read_bytes()
    s = json.loads((tmp_path / "rb" / "summary.json").read_text())
    assert s["dataset"] == str(bag) and s["features"]["source"] == "KLT tracker"
    assert main(["eval", str(tmp_path / "rb"), "--gt", str(bag), "--out", str(tmp_path / "ev")]) == 0
    assert main(["eval", str(tmp_path / "rf"), "--gt", str(root), "--out", str(tmp_path / "ef")]) == 0
    mb, mf = (json.loads((tmp_path / d / "metrics.json").read_text())["ate"] for d in ("ev", "ef"))
    assert mb == mf
    assert main(["track", str(bag), *cal[:2], "--out", str(tmp_path / "tracks.csv")]) == 0  # no IMU noise needed
    assert main(["init", str(bag), *cal, "--out", str(tmp_path / "init.csv"), "--frames", "6", "--stride", "20"]) == 0
    capsys.readouterr()
    assert main(["run", str(bag), *cal, "--imu-topic", "/imu", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "topic '/imu' (--imu-topic) not found; the bag has: /cam0/image_raw" in err
    broken = tmp_path / "broken.bag"
    broken.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    assert main(["run", str(broken), *cal, "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith(f"vigraph: error: {broken}: cannot read the bag")
    assert main(["run", str(tmp_path / "none.bag"), *cal, "--out", str(tmp_path / "z")]) == 2
    assert "none.bag: bag not found" in capsys.readouterr().err


def test_simulated_recording_through_a_bag(tmp_path, rendered_circle):
    """Without the shared data: a rendered simulation written by `vigraph to-bag` as a ROS 2
    MCAP bag with PNG images runs to the folder's trajectory byte for byte, and evaluates
    against the bag's ground truth as against the folder's."""
    sim = rendered_circle
    bag = tmp_path / "rec"
    assert main(["to-bag", str(sim), "--out", str(bag), "--storage", "mcap", "--compressed", "--gt", "odometry"]) == 0
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "rec.mcap"]
    # its own bag is replaced with --overwrite (the register of file outputs: vigraph.io.outputs)
    assert main(["to-bag", str(sim), "--out", str(bag), "--storage", "mcap", "--compressed", "--gt", "odometry",
                 "--overwrite"]) == 0
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "rec.mcap"]
    cal = ["--calib", str(sim / "mav0" / "cam0" / "sensor.yaml"), "--imu-calib", str(sim / "mav0" / "imu0" / "sensor.yaml")]
    assert main(["run", str(bag), *cal, "--backend", "msckf", "--out", str(tmp_path / "rb")]) == 0
    assert main(["run", str(sim), "--backend", "msckf", "--out", str(tmp_path / "rf")]) == 0
    assert (tmp_path / "rb" / "trajectory.tum").read_bytes() == (tmp_path / "rf" / "trajectory.tum").read_bytes()
    for d, gt in (("eb", bag), ("ef", sim)):
        assert main(["eval", str(tmp_path / "rb"), "--gt", str(gt), "--out", str(tmp_path / d)]) == 0
    mb, mf = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("eb", "ef"))
    # the bag's quaternions come from the rotations: the same ground truth to rounding
    assert mb["ate"]["translation"]["rmse"] == pytest.approx(mf["ate"]["translation"]["rmse"], rel=1e-9)
    assert mb["ate_pct_of_distance"] < 2.0


def test_to_bag_command(tmp_path, circle_dataset_dir, capsys):
    """`vigraph to-bag` writes a bag that reads back to the dataset; it refuses a tracks-only
    dataset and an existing --out, and leaves nothing half-written."""
    ds_dir, _ = circle_dataset_dir
    assert main(["to-bag", str(ds_dir), "--out", str(tmp_path / "x.bag")]) == 2
    assert "no images to write" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    (tmp_path / "x.bag").write_bytes(b"mine")
    assert main(["to-bag", str(ds_dir), "--out", str(tmp_path / "x.bag")]) == 2
    assert "already exists (--overwrite replaces a previous output" in capsys.readouterr().err
    assert main(["to-bag", str(ds_dir), "--out", str(tmp_path / "x.bag"), "--overwrite"]) == 2
    assert "was not written by `vigraph to-bag`" in capsys.readouterr().err
    assert (tmp_path / "x.bag").read_bytes() == b"mine"


def test_bad_imu_message_names_the_topic_and_message(euroc, tmp_path):
    import dataclasses
    from types import SimpleNamespace
    root, ds, _ = euroc
    gyro = ds.imu.gyro.copy()
    gyro[6, 1] = np.nan
    bad = dataclasses.replace(ds, imu=SimpleNamespace(t_ns=ds.imu.t_ns[:50], gyro=gyro[:50], accel=ds.imu.accel[:50]))
    out = write_bag(bad, tmp_path / "rec.bag", frames=slice(0, 2), gt=None)
    with pytest.raises(DatasetError, match=r"rec.bag: topic /imu0, message 7: non-finite angular velocity"):
        read_bag(out, **_asl_calib(root))


def test_stamp_order_repeats_and_unstamped_messages():
    """Messages sorted by stamp, a repeated stamp keeps the first, an unstamped message among
    stamped ones is left out, all unstamped falls back to the record times."""
    from vigraph.io.rosbag import _order, _stamps
    stamps, logs = np.array([10, 30, 20, 30, 0, 40]), np.array([1, 2, 3, 4, 5, 6])
    t, valid, notes = _stamps(stamps, logs, Path("b.bag"), "/imu0")
    order, ts, more = _order(t, valid, Path("b.bag"), "/imu0")
    assert order.tolist() == [0, 2, 1, 5] and ts.tolist() == [10, 20, 30, 40]
    assert "1 message(s) without a header stamp (0; the first is message 5) left out" in notes[0]
    assert "sorted by stamp" in more[0] and "1 message(s) repeat an earlier stamp" in more[1]
    t, valid, notes = _stamps(np.zeros(3, np.int64), logs[:3], Path("b.bag"), "/cam0")
    assert t.tolist() == [1, 2, 3] and valid.all() and "record times are used" in notes[0]
