"""Calibration as the user has it (vigraph.io.calibration): any combination of files that
determines the sensors works, value by value, and says which file gave what."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml

from vigraph.cli import main
from vigraph.errors import DatasetError
from vigraph.io.dataset import read_dataset


@pytest.fixture
def folder(circle_dataset_dir, tmp_path):
    """A copy of the simulated dataset and its calibration as Kalibr files (camchain with
    intrinsics, imu.yaml), written beside it."""
    root, _ = circle_dataset_dir
    ds = tmp_path / "ds"
    shutil.copytree(root, ds)
    (ds / ".vigraph-output.json").unlink()
    ref = read_dataset(ds, warn=False)
    c, n = ref.camera, ref.imu_noise
    cam = {"cam0": {"camera_model": "pinhole", "intrinsics": [c.fx, c.fy, c.cx, c.cy],
                    "distortion_model": {"radtan": "radtan", "none": "none", "equidistant": "equidistant"}[c.distortion],
                    "distortion_coeffs": c.coeffs.tolist(), "resolution": [c.width, c.height],
                    "T_cam_imu": np.linalg.inv(c.T_B_C).tolist(), "timeshift_cam_imu": 0.0}}
    imu = {"imu0": {"gyroscope_noise_density": n.gyro_noise_density, "gyroscope_random_walk": n.gyro_random_walk,
                    "accelerometer_noise_density": n.accel_noise_density,
                    "accelerometer_random_walk": n.accel_random_walk, "update_rate": n.rate_hz}}
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(cam))
    (tmp_path / "imu.yaml").write_text(yaml.safe_dump(imu))
    return ds, ref, tmp_path / "camchain.yaml", tmp_path / "imu.yaml"


def _same_sensors(a, b):
    assert (a.camera.fx, a.camera.width, a.camera.distortion) == (b.camera.fx, b.camera.width, b.camera.distortion)
    np.testing.assert_allclose(a.camera.T_B_C, b.camera.T_B_C, atol=1e-12)
    assert a.imu_noise.accel_noise_density == b.imu_noise.accel_noise_density


def test_kalibr_files_over_a_folder_without_yaml_files(folder):
    ds, ref, camchain, imu = folder
    (ds / "mav0" / "cam0" / "sensor.yaml").unlink()
    (ds / "mav0" / "imu0" / "sensor.yaml").unlink()
    got = read_dataset(ds, calib=camchain, imu_calib=imu, warn=False)
    _same_sensors(got, ref)
    src = dict(line.split(": ", 1) for line in got.calibration)
    assert src["camera"] == str(camchain) and src["imu_noise"] == str(imu)
    # without them, one line says which value is missing and what could give it
    with pytest.raises(DatasetError, match=r"no camera calibration: .*cam0/sensor.yaml not found and no --calib"):
        read_dataset(ds, warn=False)
    with pytest.raises(DatasetError, match=r"no IMU noise: .*imu0/sensor.yaml not found, and neither --imu-calib"):
        read_dataset(ds, calib=camchain, warn=False)


def test_an_imu_yaml_alone_overrides_the_folders_noise(folder, tmp_path):
    ds, ref, _, imu = folder
    doc = yaml.safe_load(imu.read_text())
    doc["imu0"]["accelerometer_noise_density"] = 0.004
    imu.write_text(yaml.safe_dump(doc))
    got = read_dataset(ds, imu_calib=imu, warn=False)
    assert got.imu_noise.accel_noise_density == 0.004 and got.camera.fx == ref.camera.fx
    out = tmp_path / "r"
    assert main(["run", str(ds), "--backend", "imu-only", "--imu-calib", str(imu), "--out", str(out)]) == 0
    cal = json.loads((out / "summary.json").read_text())["calibration"]
    assert cal["imu_noise"] == str(imu.resolve()) and cal["camera"].endswith("cam0/sensor.yaml")


def test_a_camchain_without_intrinsics_keeps_the_folders_camera(folder):
    ds, ref, camchain, _ = folder
    doc = yaml.safe_load(camchain.read_text())
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.03]
    doc["cam0"] = {"T_cam_imu": np.linalg.inv(T).tolist(), "timeshift_cam_imu": 0.002}
    camchain.write_text(yaml.safe_dump(doc))
    got = read_dataset(ds, calib=camchain, warn=False)
    assert got.camera.fx == ref.camera.fx and got.time_offset_s == 0.002
    np.testing.assert_allclose(got.camera.T_B_C, T, atol=1e-12)
    src = dict(line.split(": ", 1) for line in got.calibration)
    assert src["camera"].endswith("cam0/sensor.yaml") and src["T_B_C"] == str(camchain)


def test_track_asks_for_no_imu_noise(folder, rendered_circle, tmp_path):
    """`vigraph track` on a bag with a camchain that carries no IMU noise (tracking uses the
    gyroscope's readings, not their noise)."""
    _, _, camchain, _ = folder
    bag = tmp_path / "rec.bag"
    assert main(["to-bag", str(rendered_circle), "--out", str(bag)]) == 0
    ref = read_dataset(rendered_circle, warn=False)
    c = ref.camera
    doc = {"cam0": {"camera_model": "pinhole", "intrinsics": [c.fx, c.fy, c.cx, c.cy], "distortion_model": "radtan",
                    "distortion_coeffs": c.coeffs.tolist(), "resolution": [c.width, c.height],
                    "T_cam_imu": np.linalg.inv(c.T_B_C).tolist()}}
    camchain.write_text(yaml.safe_dump(doc))
    assert main(["track", str(bag), "--calib", str(camchain), "--out", str(tmp_path / "t.csv")]) == 0
    with pytest.raises(DatasetError, match="a bag holds no IMU noise"):
        read_dataset(bag, calib=camchain, warn=False)  # a run needs it


def _error_line(capsys) -> str:
    """The command's one error line (stderr's warnings before it aside)."""
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("vigraph: error:")]
    assert len(err) == 1
    return err[0]


def test_an_inverted_camchain_is_one_line(folder, tmp_path, capsys):
    """A camchain holding T_imu_cam as T_cam_imu: the camera's rotations match the gyroscope's
    through the inverse (vigraph.init.extrinsic_check); both run and init say so, naming it."""
    ds, ref, camchain, _ = folder
    doc = yaml.safe_load(camchain.read_text())
    doc["cam0"]["T_cam_imu"] = ref.camera.T_B_C.tolist()  # the inverse of what belongs there
    camchain.write_text(yaml.safe_dump(doc))
    for argv in (["run", str(ds), "--out", str(tmp_path / "r")], ["init", str(ds), "--out", str(tmp_path / "i.csv")]):
        assert main([*argv, "--calib", str(camchain)]) == 2
        line = _error_line(capsys)
        assert str(camchain) in line and "extrinsics are inverted" in line and "invert it" in line
        assert "Kalibr's T_cam_imu" in line and "T_BS" not in line  # in the file's own words (issue 44)
    assert not (tmp_path / "r").exists() and not (tmp_path / "i.csv").exists()


def test_an_inverted_asl_t_bs_is_said_in_asl_words(folder, tmp_path, capsys):
    """cam0/sensor.yaml's T_BS inverted: the error names T_BS, not Kalibr's T_cam_imu (issue 44)."""
    import re
    ds, ref, _, _ = folder
    f = ds / "mav0" / "cam0" / "sensor.yaml"
    inv = np.linalg.inv(ref.camera.T_B_C)  # the body frame is the IMU's in the simulated set
    text = re.sub(r"(T_BS:.*?data:\s*)\[[^\]]*\]", lambda m: m.group(1) + "[" + ", ".join(f"{x:.12g}" for x in inv.ravel()) + "]",
                  f.read_text(), flags=re.S)
    f.write_text(text)
    assert main(["run", str(ds), "--out", str(tmp_path / "r")]) == 2
    line = _error_line(capsys)
    assert "extrinsics are inverted" in line and "T_BS" in line and "Kalibr" not in line


def test_the_extrinsic_check_passes_the_right_rotation(circle_dataset_dir):
    """The given rotation explains the camera's rotations to a fraction of a degree, its
    inverse by tens of degrees (the simulated camera is rotated 90 deg about the body's z)."""
    from vigraph.geometry import se3_inverse
    from vigraph.init.extrinsic_check import MIN_ERROR_DEG, inverted_extrinsics_error, rotation_errors
    _, res = circle_dataset_dir
    given, inverted, n = rotation_errors(res.imu, res.tracks, res.camera)
    assert given < MIN_ERROR_DEG / 3 and inverted > 10 and n >= 5
    assert inverted_extrinsics_error(res.imu, res.tracks, res.camera) is None
    import dataclasses
    flipped = dataclasses.replace(res.camera, T_B_C=se3_inverse(res.camera.T_B_C))
    assert "inverted" in inverted_extrinsics_error(res.imu, res.tracks, flipped)


def test_noise_given_as_per_sample_sigmas_is_one_line(folder, tmp_path, capsys):
    """Densities multiplied by sqrt(rate) (the discrete sigmas of a 200 Hz IMU given as
    densities): refused with the factor; ``imu.check_units=false`` runs them as given; x10 (a
    hand inflation) runs."""
    ds, ref, _, imu = folder
    doc = yaml.safe_load(imu.read_text())
    root = ref.imu_noise.rate_hz ** 0.5
    for k in ("accelerometer_noise_density", "gyroscope_noise_density"):
        doc["imu0"][k] *= root
    imu.write_text(yaml.safe_dump(doc))
    out = tmp_path / "r"
    assert main(["run", str(ds), "--backend", "imu-only", "--imu-calib", str(imu), "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert str(imu.resolve()) in line and "per-sample sigmas" in line and f"divide them by {root:.1f}" in line
    assert not out.exists()
    assert main(["run", str(ds), "--backend", "imu-only", "--imu-calib", str(imu), "--out", str(out),
                 "--set", "imu.check_units=false"]) == 0
    # densities inflated by hand (x10, as OpenVINS's configs advise at most) are not taken for sigmas
    for k in ("accelerometer_noise_density", "gyroscope_noise_density"):
        doc["imu0"][k] *= 10 / root
    imu.write_text(yaml.safe_dump(doc))
    assert main(["run", str(ds), "--backend", "imu-only", "--imu-calib", str(imu), "--out", str(tmp_path / "r3")]) == 0


def test_an_imu_yaml_with_a_missing_key_is_one_line(folder, tmp_path, capsys):
    ds, _, _, imu = folder
    doc = yaml.safe_load(imu.read_text())
    del doc["imu0"]["gyroscope_random_walk"]
    imu.write_text(yaml.safe_dump(doc))
    assert main(["run", str(ds), "--imu-calib", str(imu), "--out", str(tmp_path / "r")]) == 2
    line = _error_line(capsys)
    assert str(imu) in line and "missing key 'gyroscope_random_walk'" in line
