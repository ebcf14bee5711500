"""Checks at load that tell a user what is wrong with their files (vigraph.io.plausibility and
the readers): one line each, naming the file and the likely cause."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from tests.conftest import shared_path
from vigraph.cli import main
from vigraph.errors import DatasetError
from vigraph.io.dataset import read_dataset
from vigraph.io.plausibility import (CAMERA_RATES_HZ, IMU_RATES_HZ, accel_unit_error, gyro_unit_error,
                                     noise_warnings, stamp_unit_error)
from vigraph.types import ImuNoise


@pytest.fixture
def copy(circle_dataset_dir, tmp_path):
    root, _ = circle_dataset_dir
    dst = tmp_path / "ds"
    shutil.copytree(root, dst)
    (dst / ".vigraph-output.json").unlink()
    return dst


def _rewrite_imu(ds, fn):
    """imu0/data.csv with its rows (t, w, a) passed through ``fn``."""
    p = ds / "mav0" / "imu0" / "data.csv"
    lines = p.read_text().splitlines()
    rows = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    t = np.array([int(ln.split(",")[0]) for ln in lines[1:]], dtype=np.int64)
    t, w, a = fn(t, rows[:, 1:4], rows[:, 4:7])
    p.write_text(lines[0] + "\n" + "".join(f"{ti},{','.join(f'{x:.12g}' for x in (*wi, *ai))}\n"
                                           for ti, wi, ai in zip(t, w, a)))


@pytest.mark.parametrize("change, message", [
    (lambda t, w, a: (t, w, a / 9.81), "it is in g; vigraph needs m/s^2"),
    (lambda t, w, a: (t, np.degrees(w), a), "in deg/s"),
    (lambda t, w, a: (t // 1000, w, a), "the stamps are in microseconds"),
    (lambda t, w, a: (t, a, w), "the two are swapped"),
])
def test_imu_in_other_units_is_refused_at_load(copy, capsys, change, message):
    _rewrite_imu(copy, change)
    assert main(["run", str(copy), "--backend", "imu-only", "--out", str(copy.parent / "r")]) == 2
    err = capsys.readouterr().err
    assert "imu0/data.csv" in err and message in err and err.count("vigraph: error") == 1


def test_camera_stamps_in_microseconds(copy):
    p = copy / "mav0" / "cam0" / "data.csv"
    lines = p.read_text().splitlines()
    out = [lines[0]] + [f"{int(ln.split(',')[0]) // 1000},{ln.split(',')[1]}" for ln in lines[1:]]
    p.write_text("\n".join(out) + "\n")
    (copy / "mav0" / "cam0" / "tracks.csv").unlink()
    with pytest.raises(DatasetError, match=r"cam0/data.csv: the camera stamps .* in microseconds"):
        read_dataset(copy)


def test_unit_checks_on_real_recordings_pass_and_catch_deg_per_s():
    """The real hand-held slice (slow rotations: the range check alone would not see deg/s) and
    EuRoC: as recorded nothing is flagged; in deg/s the gyroscope is, from the accelerometer."""
    for name in (("real_handheld", "dmvio_room_70-90s"), ("euroc", "V1_01_easy")):
        ds = read_dataset(shared_path(*name), load_tracks=False, warn=False)
        imu = ds.imu
        assert gyro_unit_error(imu) is None and accel_unit_error(imu, 9.81) is None
        assert stamp_unit_error(imu.t_ns, IMU_RATES_HZ, "IMU") is None
        assert stamp_unit_error(ds.frame_t_ns, CAMERA_RATES_HZ, "camera") is None
        assert "deg/s" in gyro_unit_error(dataclasses.replace(imu, gyro=np.degrees(imu.gyro)))


def test_noise_values_far_from_any_imu_are_warned_about():
    assert noise_warnings(ImuNoise(1.7e-4, 2e-3, 1.9e-5, 3e-3, 200)) == []
    assert noise_warnings(ImuNoise(0, 0, 0, 0, 200)) == []  # a declared noise-free simulation
    w = noise_warnings(ImuNoise(1.7e-4, 2.0, 1.9e-5, 3e-3, 200))
    assert len(w) == 1 and "accelerometer_noise_density 2 m/s^2/sqrt(Hz) is 100x above" in w[0]


def test_image_size_other_than_the_calibration_is_refused(tmp_path, capsys):
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "1", "--render", "--out",
                 str(tmp_path / "ds")]) == 0
    assert "s to render and write" in capsys.readouterr().out  # the render's own time, not the simulation's
    yml = tmp_path / "ds" / "mav0" / "cam0" / "sensor.yaml"
    yml.write_text(yml.read_text().replace("resolution: [752, 480]", "resolution: [640, 480]"))
    with pytest.raises(DatasetError, match=r"the images are 752x480, but the camera's calibration is for 640x480"):
        read_dataset(tmp_path / "ds")


def test_truncated_image_is_named_and_skipped(tmp_path, capsys, rendered_circle):
    shutil.copytree(rendered_circle, tmp_path / "ds")
    img = sorted((tmp_path / "ds" / "mav0" / "cam0" / "data").glob("*.jpg"))[5]
    img.write_bytes(img.read_bytes()[: img.stat().st_size // 2])
    assert main(["track", str(tmp_path / "ds"), "--out", str(tmp_path / "t.csv")]) == 0
    err = capsys.readouterr().err
    assert f"{img}: truncated JPEG (no end-of-image marker" in err and "frame 5 is skipped" in err
    assert "Premature end of JPEG" not in err


def test_misspelt_camchain_section_is_refused(copy, tmp_path):
    bad = tmp_path / "camchain.yaml"
    bad.write_text("camera0:\n  T_cam_imu: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    with pytest.raises(DatasetError, match=r"camchain.yaml: no 'cam0' section \(the file holds 'camera0'\)"):
        read_dataset(copy, calib=bad)


def test_eval_says_what_share_of_the_estimate_the_ground_truth_covers(tmp_path, capsys):
    gt = tmp_path / "gt.tum"
    gt.write_text("".join(f"{t:.1f} {t} 0 0 0 0 0 1\n" for t in np.arange(3, 6, 0.1)))
    est = tmp_path / "est.tum"
    est.write_text("".join(f"{t:.1f} {t + 0.01} 0 0 0 0 0 1\n" for t in np.arange(0, 10, 0.1)))
    assert main(["eval", str(est), "--gt", str(gt), "--out", str(tmp_path / "e")]) == 0
    cap = capsys.readouterr()
    assert "only 30 of 100 estimated poses (30%) have ground truth" in cap.err
    assert "over 30 of 100 poses" in cap.out
    assert json.loads((tmp_path / "e" / "metrics.json").read_text())["poses_scored_share"] == pytest.approx(0.3)


def test_failed_initialisation_names_the_stated_imu_noise(copy, capsys):
    """The stated accelerometer noise 500x a datasheet's, used as stated (imu.noise=stated): no
    window passes, and the error says that this is why (the windows pass with a datasheet's
    noise), not 'longer windows'. By default (auto) the white measurement replaces it and the
    run goes through."""
    yml = copy / "mav0" / "imu0" / "sensor.yaml"
    text = yml.read_text()
    import re
    yml.write_text(re.sub(r"accelerometer_noise_density: .*", "accelerometer_noise_density: 1.0", text))
    assert main(["run", str(copy), "--backend", "msckf", "--out", str(copy.parent / "r"),
                 "--set", "init.standstill=false", "--set", "imu.noise=stated"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no window passed in the 5.0 s of data searched" in err
    assert "the stated IMU noise is the cause" in err and "accelerometer noise density 1 m/s^2/sqrt(Hz) is 500x" in err
    assert main(["run", str(copy), "--backend", "msckf", "--out", str(copy.parent / "r"),
                 "--set", "init.standstill=false"]) == 0
    s = json.loads((copy.parent / "r" / "summary.json").read_text())["imu_noise"]
    assert s["used"]["from"]["accel_noise_density"] == "measured"


def test_a_white_noise_stated_as_zero_is_refused_and_a_zero_random_walk_runs(copy, tmp_path, capsys):
    """imu0/sensor.yaml with gyroscope_noise_density 0 (no sensor's; every estimator weighs the
    IMU by its inverse): one line naming the file, exit 2, nothing written. A random walk of 0
    (a constant bias) is a statement a model can hold: graph-msckf's information form, which
    needs the process noise invertible, floors it (model.process_noise_root) and stays with the
    EKF, which takes it as given."""
    yml = copy / "mav0" / "imu0" / "sensor.yaml"
    text = yml.read_text()
    import re
    yml.write_text(re.sub(r"gyroscope_noise_density: .*", "gyroscope_noise_density: 0.0", text))
    code = main(["run", str(copy), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "imu0/sensor.yaml" in err[0] and "gyroscope_noise_density" in err[0], err
    assert not (tmp_path / "r").exists()
    yml.write_text(re.sub(r"(accelerometer|gyroscope)_random_walk: .*", r"\1_random_walk: 0.0", text))
    out = {}
    for name, args in (("ekf", ["--backend", "msckf"]),
                       ("info", ["--backend", "graph-msckf", "--set", "graph_msckf.factors=msckf"])):
        assert main(["run", str(copy), *args, "--set", "duration=6", "--out", str(tmp_path / name)]) == 0
        out[name] = np.loadtxt(tmp_path / name / "trajectory.tum")
    # the floor is a walk 1e6 times below the other noises: the two agree far below the noise
    np.testing.assert_allclose(out["info"][:, 1:4], out["ekf"][:, 1:4], atol=1e-5)
