"""EuRoC/ASL reader: the real V1_01 slice loads; every kind of bad input gets a DatasetError
naming the file (and line), never a traceback from numpy."""

import shutil

import numpy as np
import pytest

from tests.conftest import shared_path
from vigraph.errors import DatasetError, VigraphWarning
from vigraph.io.dataset import read_dataset, read_ground_truth
from vigraph.io.euroc import read_imu_csv


@pytest.fixture
def ds_dir(circle_dataset_dir, tmp_path):
    src, _ = circle_dataset_dir
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst


def replace_line(path, lineno, text):
    lines = path.read_text().splitlines()
    lines[lineno - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_real_v1_01_loads():
    root = shared_path("euroc", "V1_01_easy")
    with pytest.warns(VigraphWarning, match=r"the frames cover 4.70 s of the IMU's 145.6 s"):
        ds = read_dataset(root)  # the shared copy holds 95 of the sequence's frames
    assert len(ds.imu) == 29120
    assert ds.imu_noise.gyro_noise_density == pytest.approx(1.6968e-4)
    assert ds.camera.distortion == "radtan" and ds.camera.width == 752
    assert ds.camera.T_B_C[0, 3] == pytest.approx(-0.0216401454975)
    assert len(ds.frame_t_ns) == 95 and ds.n_missing_images == 0
    assert ds.gt_source == "state_groundtruth_estimate0"
    gt = ds.ground_truth
    assert gt.v_W is not None and gt.b_a is not None
    # EuRoC's quaternion is w,x,y,z: the first row's R must map body x (IMU x) near world -z..+z
    assert np.isclose(np.linalg.det(gt.R_W_B[0]), 1.0)
    img = ds.image(0)
    assert img.shape == (480, 752) and img.dtype == np.uint8


def test_real_ground_truth_files_load():
    for name in ["V2_01_easy.txt", "V2_01_easy.csv", "MH_04_difficult.csv"]:
        gt = read_ground_truth(shared_path("euroc", "groundtruth", name))
        assert len(gt) > 10000 and gt.has_orientation
    tum = read_ground_truth(shared_path("euroc", "groundtruth", "V2_01_easy.txt"))
    csv = read_ground_truth(shared_path("euroc", "groundtruth", "V2_01_easy.csv"))
    # the same trajectory in two formats: TUM seconds carry microseconds
    assert abs(int(tum.t_ns[0]) - int(csv.t_ns[0])) < 1000
    np.testing.assert_allclose(tum.p_W[:100], csv.p_W[:100], atol=1e-6)
    np.testing.assert_allclose(tum.R_W_B[:100], csv.R_W_B[:100], atol=1e-5)
    kimera = read_ground_truth(shared_path("reference_estimates", "euroc", "kimera_V1_01_easy.csv"))
    assert kimera.v_W is not None  # header without '#', quaternion x,y,z,w


def test_simulated_dataset_loads_with_truth(circle_dataset_dir):
    root, res = circle_dataset_dir
    ds = read_dataset(root)
    assert ds.warnings == ()
    np.testing.assert_array_equal(ds.imu.t_ns, res.imu.t_ns)
    np.testing.assert_allclose(ds.imu.accel, res.imu.accel, rtol=1e-14)
    np.testing.assert_allclose(ds.ground_truth.v_W, res.ground_truth.v_W, atol=1e-13)
    np.testing.assert_allclose(ds.ground_truth.R_W_B, res.ground_truth.R_W_B, atol=1e-13)
    np.testing.assert_allclose(ds.ground_truth.b_a, res.ground_truth.b_a, atol=1e-14)
    np.testing.assert_allclose(ds.camera.T_B_C, res.camera.T_B_C, atol=1e-15)
    assert ds.tracks.n_observations == res.tracks.n_observations
    np.testing.assert_allclose(ds.tracks.uv, res.tracks.uv, atol=1e-9)


def test_missing_folder_and_files(tmp_path, ds_dir):
    with pytest.raises(DatasetError, match="not found") as e:
        read_dataset(tmp_path / "nope")
    assert "nope" in str(e.value)
    (ds_dir / "mav0" / "imu0" / "data.csv").unlink()
    with pytest.raises(DatasetError, match=r"imu0/data\.csv: IMU data file not found"):
        read_dataset(ds_dir)
    shutil.rmtree(ds_dir / "mav0" / "cam0")
    with pytest.raises(DatasetError, match="cam0"):
        read_dataset(ds_dir)
    with pytest.raises(DatasetError, match="no mav0"):
        read_dataset(tmp_path)


@pytest.mark.parametrize("row, message", [
    ("1600000000000000000,0.1,0.2", "expected 7 columns, got 3"),
    ("1600000000000000000,0.1,0.2,0.3,abc,0.5,0.6", r"column 5 \('abc'\) is not a number"),
    ("1.60000000000001E+018,0.1,0.2,0.3,0.4,0.5,0.6", "scientific notation.*lost the nanoseconds"),
    ("1600000000.005,0.1,0.2,0.3,0.4,0.5,0.6", "not integer nanoseconds"),
    ("1600000000005000000,nan,0.2,0.3,0.4,0.5,0.6", "NaN/Inf"),
    ("1600000000005000000,0.1,0.2,inf,0.4,0.5,0.6", "NaN/Inf"),
])
def test_malformed_imu_row_names_file_and_line(ds_dir, row, message):
    csv = ds_dir / "mav0" / "imu0" / "data.csv"
    replace_line(csv, 3, row)
    with pytest.raises(DatasetError, match=message) as e:
        read_dataset(ds_dir)
    assert e.value.path == csv and e.value.line == 3
    assert str(e.value).startswith(f"{csv}:3: ")


def test_duplicate_and_decreasing_timestamps(ds_dir):
    """A repeated IMU stamp is merged with a warning as a sample 0.4 ms later is (issue 44: it
    was an error); a decreasing one is an error naming its line."""
    csv = ds_dir / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    dup = lines[:]
    dup[5] = lines[4]
    csv.write_text("\n".join(dup) + "\n")
    ds = read_dataset(ds_dir)
    merged = [n for n in ds.warnings if "near-duplicate" in n]
    assert len(merged) == 1 and "1 near-duplicate" in merged[0] and "line 6" in merged[0]
    assert len(ds.imu) == len([x for x in lines if x.strip() and not x.startswith("#")]) - 1
    dec = lines[:]
    dec[5], dec[6] = lines[6], lines[5]
    csv.write_text("\n".join(dec) + "\n")
    with pytest.raises(DatasetError, match="earlier than") as e:
        read_dataset(ds_dir)
    assert e.value.line == 7


def test_camera_csv_errors(ds_dir):
    csv = ds_dir / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[4] = lines[3]
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="duplicate timestamp") as e:
        read_dataset(ds_dir)
    assert e.value.line == 5
    replace_line(csv, 5, "1.6E+018,x.png")
    with pytest.raises(DatasetError, match="scientific notation"):
        read_dataset(ds_dir)


def test_imu_gap_warns_with_lines(tmp_path):
    csv = tmp_path / "data.csv"
    rows = ["#timestamp [ns],wx,wy,wz,ax,ay,az"]
    t = [i * 5_000_000 for i in range(10)] + [100_000_000 + i * 5_000_000 for i in range(5)]
    rows += [f"{x},0,0,0,0,0,9.81" for x in t]
    csv.write_text("\n".join(rows) + "\n")
    _, notes = read_imu_csv(csv, 200.0)
    assert len(notes) == 1 and "1 IMU gap" in notes[0] and "line 12" in notes[0] and "55.0 ms" in notes[0]


def test_gap_warning_surfaces_through_read_dataset(ds_dir):
    csv = ds_dir / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    del lines[20:30]
    csv.write_text("\n".join(lines) + "\n")
    with pytest.warns(VigraphWarning, match="IMU gap"):
        ds = read_dataset(ds_dir)
    assert any("gap" in w for w in ds.warnings)


def test_missing_images_are_skipped_and_counted(ds_dir):
    img_dir = ds_dir / "mav0" / "cam0" / "data"
    img_dir.mkdir()
    import cv2
    csv_lines = (ds_dir / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:]
    names = [ln.split(",")[1] for ln in csv_lines]
    for n in names[:-3]:
        cv2.imwrite(str(img_dir / n), np.zeros((480, 752), np.uint8))
    with pytest.warns(VigraphWarning, match="3 of"):
        ds = read_dataset(ds_dir)
    assert ds.n_missing_images == 3 and ds.image_paths[-1] is None
    assert ds.image(0).shape == (480, 752)
    with pytest.raises(DatasetError, match="missing"):
        ds.image(len(names) - 1)
    cv2.imwrite(str(img_dir / names[0]), np.zeros((10, 10), np.uint8))
    with pytest.raises(DatasetError, match="10x10"):
        ds.image(0)
    (img_dir / names[1]).write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="cannot be decoded"):
        ds.image(1)


@pytest.mark.parametrize("sensor, key", [
    ("imu0", "gyroscope_noise_density"), ("imu0", "T_BS"),
    ("cam0", "intrinsics"), ("cam0", "resolution"), ("cam0", "T_BS"),
])
def test_sensor_yaml_missing_key(ds_dir, sensor, key):
    yml = ds_dir / "mav0" / sensor / "sensor.yaml"
    text = yml.read_text().splitlines()
    out, skip = [], False
    for ln in text:
        if ln.startswith(key + ":"):
            skip = True
            continue
        if skip and ln.startswith("  "):
            continue
        skip = False
        out.append(ln)
    yml.write_text("\n".join(out) + "\n")
    with pytest.raises(DatasetError, match=f"missing key '{key}'") as e:
        read_dataset(ds_dir)
    assert e.value.path == yml


def test_sensor_yaml_bad_values(ds_dir):
    yml = ds_dir / "mav0" / "cam0" / "sensor.yaml"
    yml.write_text(yml.read_text().replace("radial-tangential", "division"))
    with pytest.raises(DatasetError, match="distortion_model 'division'"):
        read_dataset(ds_dir)
    yml.write_text("T_BS: [1, 2\n")
    with pytest.raises(DatasetError, match="invalid YAML"):
        read_dataset(ds_dir)


def test_vicon_ground_truth_is_moved_into_imu_frame(ds_dir):
    """vicon0/data.csv holds the marker pose; its sensor.yaml T_BS moves it to the IMU."""
    from vigraph.io.euroc import read_state_csv
    mav0 = ds_dir / "mav0"
    truth = read_state_csv(mav0 / "state_groundtruth_estimate0" / "data.csv")
    shutil.rmtree(mav0 / "state_groundtruth_estimate0")
    (mav0 / "vicon0").mkdir()
    t_bs = np.array([0.1, -0.05, 0.2])  # marker at t_bs in the body (= IMU) frame, no rotation
    from vigraph.geometry import rot_to_quat_wxyz
    q = rot_to_quat_wxyz(truth.R_W_B)
    p_marker = truth.p_W + np.einsum("nij,j->ni", truth.R_W_B, t_bs)
    with open(mav0 / "vicon0" / "data.csv", "w") as fh:
        fh.write("#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z\n")
        for t, p, qq in zip(truth.t_ns, p_marker, q):
            fh.write(f"{t}," + ",".join(repr(float(x)) for x in (*p, *qq)) + "\n")
    (mav0 / "vicon0" / "sensor.yaml").write_text(
        "T_BS:\n  cols: 4\n  rows: 4\n  data: [1,0,0,0.1, 0,1,0,-0.05, 0,0,1,0.2, 0,0,0,1]\n")
    ds = read_dataset(ds_dir)
    assert ds.gt_source == "vicon0"
    np.testing.assert_allclose(ds.ground_truth.p_W, truth.p_W, atol=1e-12)


def test_near_duplicate_imu_samples_are_merged_with_one_warning(tmp_path):
    """Merged accelerometer/gyro streams: a sample 1 us after another is merged into it (the
    later one kept), one summary line for all of them; irregular sampling is said once."""
    csv = tmp_path / "data.csv"
    rng = np.random.default_rng(0)
    t = np.cumsum(np.r_[0, rng.uniform(3.5e6, 6.5e6, 99)]).astype(np.int64)
    t = np.sort(np.r_[t, t[10:40:3] + 1000])
    rows = ["#timestamp [ns],wx,wy,wz,ax,ay,az"] + [f"{x},0,0,{k},0,0,9.81" for k, x in enumerate(t)]
    csv.write_text("\n".join(rows) + "\n")
    imu, notes = read_imu_csv(csv, 200.0)
    assert len(imu) == 100 and np.all(np.diff(imu.t_ns) > 1e6)
    merged = [n for n in notes if "near-duplicate" in n]
    assert len(merged) == 1 and "10 near-duplicate" in merged[0] and "line 13" in merged[0]
    assert imu.gyro[11, 2] == 12  # the later of the pair (row 12, 0-based) is kept
    assert sum("irregular" in n for n in notes) == 1
