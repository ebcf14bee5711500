"""The cameras of a recording (issue 45): any camera of a rig read by name, a camchain's chain
checked, and a camera the data lacks refused in one line."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from vigraph.cli import main
from vigraph.errors import ConfigError, DatasetError
from vigraph.geometry import so3_exp
from vigraph.io.calibration import camera_file
from vigraph.io.dataset import read_dataset

# Two cameras 11 cm apart along the IMU's y axis, the second turned 1 deg about its optical axis.
T_IMU_CAM0 = np.array([[0.0, -1.0, 0.0, -0.02], [1.0, 0.0, 0.0, -0.065], [0.0, 0.0, 1.0, 0.01], [0, 0, 0, 1.0]])
T_IMU_CAM1 = T_IMU_CAM0.copy()
T_IMU_CAM1[:3, :3] = T_IMU_CAM0[:3, :3] @ so3_exp(np.radians([0.0, 0.0, 1.0]))
T_IMU_CAM1[:3, 3] = [-0.02, 0.045, 0.01]
SECTION = """{name}:
  camera_model: pinhole
  intrinsics: [{fx}, 401.0, 320.5, 240.5]
  distortion_model: radtan
  distortion_coeffs: [0.01, -0.002, 0.0003, 0.0001]
  resolution: [640, 480]
  T_cam_imu:
{rows}
  rostopic: /{name}/image_raw
"""


def _rows(T: np.ndarray) -> str:
    return "\n".join(f"  - [{', '.join(f'{x:.12f}' for x in r)}]" for r in T)


def rig_camchain(tmp_path, T_cn_cnm1: np.ndarray | None = None):
    """A camchain of cam0 and cam1 (fx 400 and 410); cam1 with ``T_cn_cnm1`` if given."""
    text = SECTION.format(name="cam0", fx=400.0, rows=_rows(np.linalg.inv(T_IMU_CAM0)))
    text += SECTION.format(name="cam1", fx=410.0, rows=_rows(np.linalg.inv(T_IMU_CAM1)))
    if T_cn_cnm1 is not None:
        text += "  T_cn_cnm1:\n" + _rows(T_cn_cnm1) + "\n"
    p = tmp_path / "camchain.yaml"
    p.write_text(text)
    return p


def chain() -> np.ndarray:
    """cam1 from cam0, as Kalibr writes T_cn_cnm1."""
    return np.linalg.inv(T_IMU_CAM1) @ T_IMU_CAM0


def test_a_camchain_gives_each_camera_its_own_section(tmp_path):
    p = rig_camchain(tmp_path, chain())
    for name, fx, T in (("cam0", 400.0, T_IMU_CAM0), ("cam1", 410.0, T_IMU_CAM1)):
        parts = camera_file(p, camera=name)
        assert parts.camera[2] == fx
        np.testing.assert_allclose(parts.T_B_C, T, atol=1e-9)
    with pytest.raises(DatasetError, match=r"no 'cam2' section \(the file holds cam0, cam1\)"):
        camera_file(p, camera="cam2")


@pytest.mark.parametrize("error,expect", [
    ((np.zeros(3), np.array([0.002, 0.0, 0.0])), r"by 2\.0 mm / 0\.00 deg"),
    ((np.radians([0.0, 0.2, 0.0]), np.zeros(3)), r"by [0-9.]+ mm / 0\.20 deg"),
])
def test_a_chain_that_disagrees_with_its_cameras_is_refused_at_its_line(tmp_path, error, expect):
    """1 mm / 0.1 deg is the bar (Kalibr writes both from one estimate); the error names
    T_cn_cnm1's line."""
    d = np.eye(4)
    d[:3, :3], d[:3, 3] = so3_exp(error[0]), error[1]
    p = rig_camchain(tmp_path, chain() @ d)
    line = p.read_text().splitlines().index("  T_cn_cnm1:") + 1
    with pytest.raises(DatasetError, match=expect) as e:
        camera_file(p, camera="cam0")  # the file is refused whichever camera is read
    assert str(e.value).startswith(f"{p}:{line}: cam1's T_cn_cnm1 disagrees")
    small = np.eye(4)
    small[:3, 3] = [0.0005, 0, 0]  # within the bar
    camera_file(rig_camchain(tmp_path, chain() @ small), camera="cam1")


def test_a_chain_written_the_wrong_way_round_is_named(tmp_path):
    p = rig_camchain(tmp_path, np.linalg.inv(chain()))
    with pytest.raises(DatasetError, match="it is the inverse, T_cnm1_cn"):
        camera_file(p, camera="cam1")


@pytest.fixture(scope="module")
def two_camera_folder(circle_dataset_dir, tmp_path_factory):
    """The small circle with cam1 a copy of cam0 (the same calibration and tracks)."""
    d = tmp_path_factory.mktemp("rig") / "ds"
    shutil.copytree(circle_dataset_dir[0], d)
    shutil.copytree(d / "mav0" / "cam0", d / "mav0" / "cam1")
    return d


def test_a_run_on_cam1_reads_cam1(two_camera_folder, tmp_path):
    """--camera cam1 reads mav0/cam1 (its sensor.yaml, stamps and tracks): on a copy of cam0 the
    trajectory is cam0's to the last bit; the summary names the camera's files."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", str(two_camera_folder), "--backend", "msckf", "--out", str(a)]) == 0
    assert main(["run", str(two_camera_folder), "--backend", "msckf", "--camera", "cam1", "--out", str(b)]) == 0
    assert (a / "trajectory.tum").read_bytes() == (b / "trajectory.tum").read_bytes()
    assert "mav0/cam1/sensor.yaml" in (b / "summary.json").read_text()
    ds = read_dataset(two_camera_folder, camera="cam1", warn=False)
    assert ds.frames_source.endswith("cam1/data.csv")


@pytest.mark.parametrize("args,expect", [
    (["--camera", "cam2"], r"folder 'cam2' not found \(the data has cam0, cam1\)"),
    (["--camera", "left"], r"cameras: 'left' is not a camera's name"),
    (["--set", "cameras=[cam0,cam1]"], r"a rig of 2; the back-ends take one camera so far"),
])
def test_a_camera_the_data_lacks_is_one_line_and_exit_2(two_camera_folder, tmp_path, capsys, args, expect):
    code = main(["run", str(two_camera_folder), "--out", str(tmp_path / "r"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert re.search(expect, err[0]), err[0]
    assert not (tmp_path / "r").exists()


def test_the_cameras_key_is_checked_as_the_config_reads_it():
    from vigraph.config import RunConfig, apply_overrides
    assert apply_overrides(RunConfig(), ["cameras=cam1"]).cameras == ("cam1",)
    assert RunConfig().cameras == ("cam0",)
    with pytest.raises(ConfigError, match="name at least one camera"):
        apply_overrides(RunConfig(), ["cameras=[]"])
