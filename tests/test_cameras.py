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


def _rig_dataset(d, duration: float, seed: int, noise: bool = True, keys: dict | None = None,
                 scenario: str = "msckf-circle"):
    """A simulated rig of two cameras (and the SimConfig ``keys``) written to ``d``; returns ``d``."""
    from vigraph.config import SimConfig, with_values
    from vigraph.frontends.sim import simulate, write_dataset
    cfg = with_values(SimConfig(duration=duration, noise=noise), {"camera.cameras": 2, **(keys or {})})
    write_dataset(simulate(scenario, cfg, seed=seed), d)
    return d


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
    assert main(["run", str(two_camera_folder), "--backend", "msckf", "--camera", "cam0", "--out", str(a)]) == 0
    assert main(["run", str(two_camera_folder), "--backend", "msckf", "--camera", "cam1", "--out", str(b)]) == 0
    assert (a / "trajectory.tum").read_bytes() == (b / "trajectory.tum").read_bytes()
    assert "mav0/cam1/sensor.yaml" in (b / "summary.json").read_text()
    ds = read_dataset(two_camera_folder, camera="cam1", warn=False)
    assert ds.frames_source.endswith("cam1/data.csv")


def test_by_default_every_camera_joins_and_one_that_cannot_is_left_out(two_camera_folder, tmp_path, capsys):
    """cameras left at its default (every camera the recording has): the folder's cam1 joins
    the rig (summary.json ``cameras`` 2); ``--camera cam0`` is the monocular run; a cam1 that
    cannot join (tracks.csv and images removed) is left out with one warning, the run goes on
    monocular - where naming it (cameras=[cam0,cam1]) is an error."""
    import json
    assert main(["run", str(two_camera_folder), "--out", str(tmp_path / "all")]) == 0
    assert json.loads((tmp_path / "all" / "summary.json").read_text())["cameras"] == 2
    assert main(["run", str(two_camera_folder), "--camera", "cam0", "--out", str(tmp_path / "mono")]) == 0
    assert json.loads((tmp_path / "mono" / "summary.json").read_text())["cameras"] == 1
    bare = tmp_path / "bare"
    shutil.copytree(two_camera_folder, bare)
    (bare / "mav0" / "cam1" / "tracks.csv").unlink()
    shutil.rmtree(bare / "mav0" / "cam1" / "data", ignore_errors=True)
    capsys.readouterr()
    assert main(["run", str(bare), "--out", str(tmp_path / "left")]) == 0
    err = capsys.readouterr().err
    assert "cam1 left out of the rig: " in err and "neither tracks.csv nor images" in err, err
    summary = json.loads((tmp_path / "left" / "summary.json").read_text())
    assert summary["cameras"] == 1
    assert (tmp_path / "left" / "trajectory.tum").read_bytes() == (tmp_path / "mono" / "trajectory.tum").read_bytes()


@pytest.mark.parametrize("args,expect", [
    (["--camera", "cam2"], r"folder 'cam2' not found \(the data has cam0, cam1\)"),
    (["--camera", "left"], r"cameras: 'left' is not a camera's name"),
    (["--backend", "imu-only", "--set", "cameras=[cam0,cam1]"], r"a rig of 2 \(cam0, cam1\) with --backend imu-only, "
                                                               r"which uses no camera"),
    (["--set", "cameras=[cam1,cam1]"], r"names a camera twice"),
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
    assert RunConfig().cameras == () and RunConfig().every_camera and RunConfig().first_camera == "cam0"
    assert apply_overrides(RunConfig(), ["cameras=[]"]).every_camera  # [] is the default: every camera
    with pytest.raises(ConfigError, match="is not a camera's name"):
        apply_overrides(RunConfig(), ["cameras=[cam0,left]"])


def test_a_simulated_rig_sees_the_first_cameras_features_exactly(tmp_path):
    """camera.cameras=2: cam1 11 cm right of cam0; noise-free, each of its observations is its
    landmark projected through the calibration read back from cam1/sensor.yaml (to 1e-6 px),
    under cam0's track id; cam0, the IMU and the truth are those of the one-camera simulation."""
    from vigraph.camera import project
    from vigraph.config import SimConfig, with_values
    from vigraph.frontends.sim import simulate, write_dataset
    one = simulate("msckf-circle", SimConfig(duration=4.0, noise=False), seed=2)
    sim = simulate("msckf-circle", with_values(SimConfig(duration=4.0, noise=False), {"camera.cameras": 2}), seed=2)
    np.testing.assert_array_equal(sim.tracks.uv, one.tracks.uv)
    np.testing.assert_array_equal(sim.imu.accel, one.imu.accel)
    write_dataset(sim, tmp_path / "ds")
    cam1 = read_dataset(tmp_path / "ds", camera="cam1", warn=False)
    np.testing.assert_allclose(np.linalg.inv(sim.camera.T_B_C) @ cam1.camera.T_B_C[:, 3], [0.11, 0, 0, 1], atol=1e-12)
    gt, tr = sim.ground_truth, cam1.tracks
    assert 0.8 * tr.n_observations < sim.tracks.n_observations and tr.n_observations > 0
    for f in range(0, tr.n_frames, 7):
        ids, uv = tr.at_frame(f)
        assert set(ids) <= set(sim.tracks.at_frame(f)[0])
        i = int(np.searchsorted(gt.t_ns, tr.frame_t_ns[f]))
        p_B = (sim.world.landmarks[sim.track_landmark[ids]] - gt.p_W[i]) @ gt.R_W_B[i]
        p_C = (p_B - cam1.camera.T_B_C[:3, 3]) @ cam1.camera.T_B_C[:3, :3]
        np.testing.assert_allclose(project(cam1.camera, p_C), uv, atol=1e-6)


def test_simulate_writes_a_rig_each_camera_of_which_runs(tmp_path):
    """`vigraph simulate --cameras 2` writes cam1 beside cam0; a run on either camera alone
    follows the circle (ATE of cam1 measured 0.005-0.018 m on seeds 0-3, cam0 0.003-0.016)."""
    import json
    ds = tmp_path / "rig"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "12", "--cameras", "2", "--seed", "5",
                 "--out", str(ds)]) == 0
    assert (ds / "mav0" / "cam1" / "tracks.csv").is_file() and not (ds / "mav0" / "cam2").exists()
    ate = {}
    for cam in ("cam0", "cam1"):
        assert main(["run", str(ds), "--camera", cam, "--out", str(tmp_path / cam)]) == 0
        assert main(["eval", str(tmp_path / cam), "--gt", str(ds), "--out", str(tmp_path / f"e{cam}")]) == 0
        ate[cam] = json.loads((tmp_path / f"e{cam}" / "metrics.json").read_text())["ate"]["translation"]["rmse"]
    assert ate["cam1"] < 0.05 and ate["cam0"] < 0.05, ate


def test_a_rendered_rig_has_each_cameras_images(tmp_path, capsys):
    """--render --cameras 2: cam1/data holds a frame for every cam0 frame, of the same size,
    seen from 11 cm to the right (another image); a cam1 calibration of another size is refused."""
    import cv2
    ds = tmp_path / "rig"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "1", "--cameras", "2", "--render",
                 "--out", str(ds)]) == 0
    names = [line.split(",")[1] for line in (ds / "mav0" / "cam1" / "data.csv").read_text().splitlines()[1:]]
    assert names == [line.split(",")[1] for line in (ds / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:]]
    a = cv2.imread(str(ds / "mav0" / "cam0" / "data" / names[5]), cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(str(ds / "mav0" / "cam1" / "data" / names[5]), cv2.IMREAD_GRAYSCALE)
    assert a.shape == b.shape and np.mean(np.abs(a.astype(int) - b)) > 5
    # a cam1 calibration for another size than its images: one line, exit 2, before any work
    yml = ds / "mav0" / "cam1" / "sensor.yaml"
    yml.write_text(yml.read_text().replace("resolution: [752, 480]", "resolution: [640, 480]"))
    code = main(["run", str(ds), "--camera", "cam1", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "the images are 752x480, but the camera's calibration is for 640x480" in err[0]
    assert "cam1" in err[0] and not (tmp_path / "r").exists()


def test_every_back_end_reports_its_estimated_calibration_in_one_form(circle_dataset_dir, tmp_path):
    """summary.json estimated_calibration: the extrinsics per camera and the clock, the same keys
    for the MSCKF and the smoother; {} when the run estimated nothing."""
    import json
    forms = {}
    for backend in ("msckf", "smoother"):
        out = tmp_path / backend
        assert main(["run", str(circle_dataset_dir[0]), "--backend", backend, "--out", str(out),
                     "--set", "camera.estimate_extrinsics=true", "--set", "camera.estimate_time_offset=true"]) == 0
        est = json.loads((out / "summary.json").read_text())["estimated_calibration"]
        ext = est["cam0"]["extrinsics"]
        assert np.asarray(ext["T_B_C"]).shape == (4, 4) and min(ext["sigma_rot_deg"] + ext["sigma_pos_m"]) > 0
        assert est["time_offset_s"]["sigma"] > 0 and abs(est["time_offset_s"]["value"]) < 0.01
        forms[backend] = (sorted(est), sorted(ext), sorted(est["time_offset_s"]))
    assert forms["msckf"] == forms["smoother"]
    assert main(["run", str(circle_dataset_dir[0]), "--backend", "msckf", "--out", str(tmp_path / "plain"),
                 "--set", "camera.estimate_time_offset=false"]) == 0
    assert json.loads((tmp_path / "plain" / "summary.json").read_text())["estimated_calibration"] == {}


@pytest.fixture(scope="module")
def rendered_rig(tmp_path_factory):
    """A 3 s rendered msckf-circle with two cameras, without sensor flaws or noise, and the
    simulation behind it."""
    from vigraph.config import SimConfig, with_values
    from vigraph.frontends.sim import simulate, write_dataset
    sim = simulate("msckf-circle", with_values(SimConfig(duration=3.0, noise=False),
                                               {"camera.cameras": 2, "camera.render": True}), seed=3)
    out = tmp_path_factory.mktemp("rig") / "ds"
    write_dataset(sim, out)
    return sim, out


def test_stereo_matches_land_on_the_true_pixels_and_a_wrong_rig_is_refused(rendered_rig):
    """Corners of cam0 found in cam1 (frontends/stereo.py) against the truth (the point on the
    rendered surface at each corner, projected into cam1): most matched, to a fraction of a
    pixel; with cam1's calibration pitched by 2 deg the epipolar gate refuses nearly all."""
    import cv2

    from vigraph.camera import project, unproject
    from vigraph.frontends.klt import KltTracker
    from vigraph.frontends.sim.images import FrameWriter
    from vigraph.frontends.sim.render import render_frame
    from vigraph.frontends.stereo import relative_pose, stereo_match
    sim, ds = rendered_rig
    cam0, cam1 = sim.camera, sim.rig[0][0]
    k = 10
    name = f"{int(sim.frame_t_ns[k])}.png"
    img0 = cv2.imread(str(ds / "mav0" / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE)
    img1 = cv2.imread(str(ds / "mav0" / "cam1" / "data" / name), cv2.IMREAD_GRAYSCALE)
    uv0 = KltTracker(cam0)._detect(img0, 150).astype(float)
    _, depth = render_frame(FrameWriter(sim, ds).renderer, sim.motion, int(sim.capture_t_ns[k]), depth=True)
    px = np.round(uv0).astype(int)
    d = depth[px[:, 1], px[:, 0]]
    patch = np.stack([depth[np.clip(px[:, 1] + dy, 0, cam0.height - 1), np.clip(px[:, 0] + dx, 0, cam0.width - 1)]
                      for dy in (-2, 0, 2) for dx in (-2, 0, 2)])
    smooth = np.isfinite(d) & (np.ptp(patch, axis=0) < 0.02 * d)  # not on a depth edge
    R, t = relative_pose(cam0, cam1)
    truth = project(cam1, (unproject(cam0, uv0) * d[:, None]) @ R.T + t)
    ok, uv1 = stereo_match(img0, img1, uv0, cam0, cam1)
    assert len(uv0) > 80 and ok.mean() > 0.6, (len(uv0), ok.mean())
    err = np.linalg.norm(uv1[ok & smooth] - truth[ok & smooth], axis=1)
    assert np.median(err) < 0.2 and np.percentile(err, 90) < 0.6, (np.median(err), np.percentile(err, 90))
    pitched = np.eye(4)
    pitched[:3, :3] = so3_exp(np.radians([2.0, 0.0, 0.0]))
    import dataclasses
    wrong = dataclasses.replace(cam1, T_B_C=cam1.T_B_C @ pitched)
    assert stereo_match(img0, img1, uv0, cam0, wrong)[0].mean() < 0.1

    # cam1 of half the resolution (camera.rig_scale 0.5: 376 x 240), and a TUM-VI fisheye
    # (camera.rig_model tumvi: 512 x 512, equidistant, 0.42x the focal length), rendered at the
    # same instant: matched in their virtual views (stereo.virtual_view)
    import dataclasses

    from vigraph.frontends.sim.calibrations import camera_model
    from vigraph.frontends.sim.camera import rig_camera
    from vigraph.frontends.sim.images import FrameJob
    fisheye = dataclasses.replace(camera_model("tumvi", cam0.rate_hz), T_B_C=cam0.T_B_C)
    for other in (rig_camera(cam0, 1, sim.config.camera.baseline_m, 0.5),
                  rig_camera(fisheye, 1, sim.config.camera.baseline_m)):
        folder = ds.parent / f"other{other.width}"
        folder.mkdir(exist_ok=True)
        _, file = FrameWriter(dataclasses.replace(sim, camera=other), folder)(
            FrameJob(k, int(sim.capture_t_ns[k]), int(sim.frame_t_ns[k]), 0.0))
        img = cv2.imread(str(folder / file), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (other.height, other.width)
        ok, uv1 = stereo_match(img0, img, uv0, cam0, other)
        truth = project(other, (unproject(cam0, uv0) * d[:, None]) @ R.T + t)
        err = np.linalg.norm(uv1[ok & smooth] - truth[ok & smooth], axis=1)  # in its own pixels
        assert ok.mean() > 0.5 and np.median(err) < 0.2 and np.percentile(err, 90) < 0.6, (
            other.width, ok.mean(), np.median(err), np.percentile(err, 90))


@pytest.fixture(scope="module")
def noise_free_rig(tmp_path_factory):
    return _rig_dataset(tmp_path_factory.mktemp("nf") / "rig", 8.0, 2, noise=False)


def _rig_run(d, cameras, mode: str = "isam2", **keys):
    """The pipeline's run on ``d`` with ``cameras``: the smoother in ``mode``, or the back-end
    ``mode`` names (msckf, graph-msckf), and the run configuration's ``keys``."""
    from vigraph.config import RunConfig, with_values
    from vigraph.pipeline import run
    backend = {"backend": mode} if mode in ("msckf", "graph-msckf") else {"smoother.mode": mode}
    return run(d, with_values(RunConfig(), {"cameras": cameras, "camera.estimate_time_offset": False, **backend,
                                            **keys}))


def _se3_ate(d, cameras, mode: str = "isam2") -> float:
    from vigraph.eval import evaluate
    from vigraph.io.dataset import read_ground_truth
    r = _rig_run(d, cameras, mode)
    return evaluate(r.trajectory, read_ground_truth(d), "se3").metrics["ate"]["translation"]["rmse"]


def _cam1_moved(d, tmp_path, metres: float):
    """A copy of the rig ``d`` whose cam1 calibration says it is ``metres`` further along its x."""
    import dataclasses
    from vigraph.io.sensor_yaml import camera_yaml_text
    wrong = tmp_path / "wrong"
    shutil.copytree(d, wrong)
    cam1 = read_dataset(d, camera="cam1", warn=False).camera
    T = cam1.T_B_C.copy()
    T[:3, 3] += T[:3, :3] @ np.array([metres, 0.0, 0.0])
    (wrong / "mav0" / "cam1" / "sensor.yaml").write_text(camera_yaml_text(dataclasses.replace(cam1, T_B_C=T)))
    return wrong


def test_the_smoothers_on_a_stereo_rig_are_exact_without_noise_and_use_the_second_camera(noise_free_rig, tmp_path):
    """cameras=[cam0, cam1] (the smoother's iSAM2, fixed-lag and batch with rig factors):
    noise-free, the trajectory to 5e-5 m (mono and stereo measured 3.5e-6 and 4.4e-6 m: the IMU's integration); cam1's
    calibration moved 1 cm makes it a millimetre-level error, so cam1's observations are in the
    factors with their own extrinsics."""
    assert _se3_ate(noise_free_rig, ["cam0", "cam1"]) < 5e-5
    assert _se3_ate(_cam1_moved(noise_free_rig, tmp_path, 0.01), ["cam0", "cam1"]) > 1e-3
    assert _se3_ate(noise_free_rig, ["cam0", "cam1"], "fixed-lag") < 5e-5  # its factors enter complete
    assert _se3_ate(noise_free_rig, ["cam0", "cam1"], "batch") < 5e-5


@pytest.mark.parametrize("mode", ["msckf", "graph-msckf"])
def test_the_filters_on_a_stereo_rig_are_exact_without_noise_and_use_the_second_camera(noise_free_rig, tmp_path,
                                                                                       mode):
    """The MSCKF (its default, the hybrid) and graph-msckf (the smoother's factors as a filter)
    on cameras=[cam0, cam1]: noise-free, the trajectory to 5e-5 m (measured 5e-9 and 3e-6 m); cam1's
    calibration moved 1 cm is a millimetre-level error, so cam1's observations are in the
    updates with their own extrinsics."""
    assert _se3_ate(noise_free_rig, ["cam0", "cam1"], mode) < 5e-5
    assert _se3_ate(_cam1_moved(noise_free_rig, tmp_path, 0.01), ["cam0", "cam1"], mode) > 1e-3


@pytest.fixture(scope="module")
def noisy_rig(tmp_path_factory):
    return _rig_dataset(tmp_path_factory.mktemp("noisy") / "rig", 8.0, 3)


@pytest.mark.parametrize("max_slam", [0, 20])
def test_graph_msckf_equals_the_ekf_on_a_stereo_rig(noisy_rig, max_slam):
    """graph_msckf.factors=msckf (the information form on a factor-graph window) against the EKF,
    both on cam0 + cam1 with noise, the pure MSCKF and the hybrid: the same estimates to 1e-8
    (algebraically equal; the rounding of two factorisations apart)."""
    a = _rig_run(noisy_rig, ["cam0", "cam1"], "msckf", **{"msckf.max_slam": max_slam}).trajectory
    b = _rig_run(noisy_rig, ["cam0", "cam1"], "graph-msckf", **{"msckf.max_slam": max_slam,
                                                              "graph_msckf.factors": "msckf"}).trajectory
    np.testing.assert_allclose(b.p_W, a.p_W, atol=1e-8)
    np.testing.assert_allclose(b.v_W, a.v_W, atol=1e-8)
    np.testing.assert_allclose(b.b_a, a.b_a, atol=1e-8)
    mono = _rig_run(noisy_rig, ["cam0"], "msckf", **{"msckf.max_slam": max_slam}).trajectory
    assert np.abs(mono.p_W - a.p_W).max() > 1e-4  # the second camera changed the estimate


def test_a_rig_from_images_matches_cam0s_tracks_into_cam1(rendered_rig, tmp_path):
    """cameras=[cam0, cam1] on images alone: cam0 tracked, its features matched into cam1's
    images (rig.matched_rig), the rig run; the summary counts cam1's observations in the
    factors, and the trajectory follows the truth."""
    import json
    out = tmp_path / "r"
    assert main(["run", str(rendered_rig[1]), "--out", str(out), "--set", "cameras=[cam0,cam1]"]) == 0
    assert main(["eval", str(out), "--gt", str(rendered_rig[1]), "--out", str(tmp_path / "e")]) == 0
    ate = json.loads((tmp_path / "e" / "metrics.json").read_text())["ate"]["translation"]["rmse"]
    assert ate < 0.05, ate
    # the matches made in the tracker's stream (frontends/track_stream.py) are the serial pass's
    serial = tmp_path / "serial"
    assert main(["run", str(rendered_rig[1]), "--out", str(serial), "--set", "cameras=[cam0,cam1]",
                 "--set", "klt.stream=false"]) == 0
    assert (serial / "trajectory.tum").read_bytes() == (out / "trajectory.tum").read_bytes()


def test_a_rigs_camera_without_tracks_or_images_is_refused(rendered_rig, tmp_path, capsys):
    bare = tmp_path / "bare"
    shutil.copytree(rendered_rig[1], bare)
    shutil.rmtree(bare / "mav0" / "cam1" / "data")
    code = main(["run", str(bare), "--out", str(tmp_path / "r"), "--set", "cameras=[cam0,cam1]"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cam1 has neither tracks.csv nor images" in err[0], err


def test_frames_pair_by_stamp_within_a_tenth_of_a_frame_interval():
    """rig.paired_frames: the nearest first-camera frame within 0.1 of its interval (50 ms
    frames: 5 ms), else -1; rig.on_first_frames moves the observations and counts the frames
    left out."""
    from vigraph.rig import on_first_frames, paired_frames
    from vigraph.types import FeatureTracks
    t0 = np.arange(5, dtype=np.int64) * 50_000_000
    t1 = np.array([0, 50_000_000 + 4_000_000, 100_000_000 + 6_000_000, 150_000_000 - 1, 400_000_000], np.int64)
    np.testing.assert_array_equal(paired_frames(t0, t1), [0, 1, -1, 3, -1])
    tracks = FeatureTracks(t1, np.array([0, 1, 2, 4]), np.array([7, 7, 7, 8]), np.ones((4, 2)))
    moved, left_out = on_first_frames(t0, tracks)
    np.testing.assert_array_equal(moved.frame_t_ns, t0)
    np.testing.assert_array_equal(moved.frame_idx, [0, 1])
    assert left_out == 2
    twice = np.array([50_000_000 + 2_000_000, 50_000_000 - 1_000_000], np.int64)  # both near frame 1
    np.testing.assert_array_equal(paired_frames(t0, twice), [-1, 1])


@pytest.fixture(scope="module")
def rolling_shutter_rig(tmp_path_factory):
    return _rig_dataset(tmp_path_factory.mktemp("rs") / "rig", 8.0, 3, keys={"camera.line_delay_us": 40.0})


@pytest.mark.parametrize("mode", ["isam2", "msckf"])
def test_a_rig_of_rolling_shutter_cameras_models_each_cameras_rows(rolling_shutter_rig, tmp_path, mode):
    """Both cameras with a 19 ms readout (40 us a row): each observation of cam1 at its own
    row's pose (the smoother's [pixel, R_B_S, p_B_S] from cam1's extrinsics; the MSCKF's
    clone moved by T_C0_C1 and then cam1's row motion). With cam1's readout left out of its
    calibration the error grows tens of times (measured 20 s: 0.009 -> 0.66 m, 0.0065 -> 0.99 m),
    so cam1's rows are in the model; modelled, the run is at the noise's level."""
    modelled = _se3_ate(rolling_shutter_rig, ["cam0", "cam1"], mode)
    global_cam1 = tmp_path / "gs1"
    shutil.copytree(rolling_shutter_rig, global_cam1)
    yml = global_cam1 / "mav0" / "cam1" / "sensor.yaml"
    yml.write_text("".join(ln for ln in yml.read_text().splitlines(True) if not ln.startswith("line_delay")))
    from vigraph.eval import evaluate
    from vigraph.io.dataset import read_ground_truth
    ignored = evaluate(_rig_run(global_cam1, ["cam0", "cam1"], mode).trajectory, read_ground_truth(rolling_shutter_rig),
                       "se3").metrics["ate"]["translation"]["rmse"]
    assert modelled < 0.03, modelled
    assert ignored > 3 * modelled, (ignored, modelled)


def _init_errors(sim, result):
    """(velocity error [m/s], gravity direction error [deg]) of an InitResult against the truth."""
    gt = sim.ground_truth
    i = np.searchsorted(gt.t_ns, result.frame_t_ns[0])
    R = gt.R_W_B[i]
    v = np.linalg.norm(result.v_B0 - R.T @ gt.v_W[i])
    g = R.T @ np.array([0.0, 0.0, -1.0])
    return v, np.degrees(np.arccos(np.clip(result.g_B0 @ g / np.linalg.norm(result.g_B0), -1.0, 1.0)))


def test_the_closed_form_on_a_rig_is_exact_without_noise():
    """Every camera's observations in the closed form's window (window.make_window's rig: a
    camera's bearing rotated into cam0's frame, its centre on the rows' right-hand side):
    noise-free (IMU noise 1e-9) the velocity to 1e-6 m/s and gravity to 1e-4 deg, as mono."""
    from vigraph.config import InitConfig, SimConfig, with_values
    from vigraph.frontends.sim import simulate
    from vigraph.init.driver import solve_start
    exact = {"camera.pixel_noise": 0.0, "imu.gyro_noise_density": 1e-9, "imu.accel_noise_density": 1e-9,
             "imu.gyro_random_walk": 0.0, "imu.accel_random_walk": 0.0, "camera.cameras": 2}
    sim = simulate("msckf-circle", with_values(SimConfig(duration=4.0), exact), seed=2)
    for rig in ((), sim.rig):
        r = solve_start(sim.imu, sim.tracks, sim.camera, sim.imu_noise, InitConfig(), 10, rig=rig)
        assert r.ok, r.message
        v, g = _init_errors(sim, r)
        assert v < 1e-6 and g < 1e-4, (len(rig), v, g)


def test_a_stereo_start_needs_no_excitation(tmp_path):
    """A slow, nearly straight walk (0.4 m/s, +-0.2 rad of yaw: the acceleration varies by
    0.013 m/s^2 over the window): the monocular closed form refuses it (no_excitation: the scale
    is unobservable); with cam1 the baseline gives the scale and P_k - S_k = dt V0 + dt^2/2 g gives
    V0 and g (measured: 0.004 m/s and 1.0 deg with b_a estimated over 5 deg of rotation)."""
    from vigraph.config import InitConfig, SimConfig, with_values
    from vigraph.frontends.sim import simulate
    from vigraph.init.driver import solve_start
    t = np.arange(0, 14, 0.01)
    p = np.c_[0.4 * t, 0.1 * np.sin(0.3 * t), 1.0 + 0.05 * np.sin(0.2 * t)]
    yaw = 0.2 * np.sin(0.25 * t)
    q = np.c_[np.zeros_like(t), np.zeros_like(t), np.sin(yaw / 2), np.cos(yaw / 2)]
    np.savetxt(tmp_path / "gt.txt", np.c_[t + 100.0, p, q], fmt="%.9f")
    sim = simulate(f"replay:{tmp_path / 'gt.txt'}", with_values(SimConfig(duration=4.0), {"camera.cameras": 2}), seed=1)
    mono = solve_start(sim.imu, sim.tracks, sim.camera, sim.imu_noise, InitConfig(), 0)
    assert mono.status == "no_excitation", mono.status
    stereo = solve_start(sim.imu, sim.tracks, sim.camera, sim.imu_noise, InitConfig(), 0, rig=sim.rig)
    assert stereo.ok, stereo.message
    v, g = _init_errors(sim, stereo)
    assert v < 0.02 and g < 2.0, (v, g)


@pytest.fixture(scope="module")
def circle_30s(tmp_path_factory):
    from vigraph.config import SimConfig
    from vigraph.frontends.sim import simulate, write_dataset
    d = tmp_path_factory.mktemp("intr") / "ds"
    res = simulate("msckf-circle", SimConfig(duration=30.0), seed=3)
    write_dataset(res, d)
    return d, res


def _wrong_intrinsics(ds):
    import dataclasses
    cam = ds.camera
    return dataclasses.replace(ds, camera=dataclasses.replace(cam, fx=cam.fx * 1.01, fy=cam.fy * 0.99, cx=cam.cx + 3,
                                                              cy=cam.cy - 3))


def _intrinsics_run(data, res, out=None, **keys):
    from vigraph.config import RunConfig, with_values
    from vigraph.eval import evaluate
    from vigraph.pipeline import run
    r = run(data, with_values(RunConfig(), {"backend": "msckf", **keys}), out_dir=out)
    return evaluate(r.trajectory, res.ground_truth, "posyaw").metrics["ate"]["translation"]["rmse"], r


def test_intrinsics_given_wrong_are_recovered_online(circle_30s, tmp_path):
    """camera.estimate_intrinsics from a calibration with fx 1% long, fy 1% short, cx +3 px, cy
    -3 px (the issue's): the MSCKF passes recover them (measured on 30 s: 0.01-0.09% and
    0.00-0.17 px; the sigmas ~0.06% / 0.1-0.3 px, so the bounds are 3-4 of them); summary.json's
    estimated_calibration holds them per camera, with sigmas."""
    import json

    from vigraph.camera import intrinsics_vector
    d, res = circle_30s
    ds = read_dataset(d, warn=False)
    cam = ds.camera
    _, r = _intrinsics_run(_wrong_intrinsics(ds), res, tmp_path / "r", **{"camera.estimate_intrinsics": True})
    found = r.summary["estimated_calibration"]["cam0"]["intrinsics"]
    e = np.array(found["value"]) - intrinsics_vector(cam)
    assert abs(e[0] / cam.fx) < 0.002 and abs(e[1] / cam.fy) < 0.002, e
    assert np.all(np.abs(e[2:4]) < 0.6), e
    assert found["names"][:4] == ["fx", "fy", "cx", "cy"] and len(found["sigma"]) == len(found["value"])
    on_disk = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert on_disk["intrinsics_pass"]["passes"] == 2


@pytest.mark.slow
def test_the_run_from_recovered_intrinsics_is_near_the_true_calibrations(circle_30s):
    """The run from the intrinsics the passes found is near the true calibration's (1.02-1.08x
    measured on this circle) where the wrong one as given is 9x."""
    d, res = circle_30s
    ds = read_dataset(d, warn=False)
    true, _ = _intrinsics_run(ds, res)
    wrong, _ = _intrinsics_run(_wrong_intrinsics(ds), res)
    fixed, _ = _intrinsics_run(_wrong_intrinsics(ds), res, **{"camera.estimate_intrinsics": True})
    assert wrong > 3 * true, (wrong, true)
    assert fixed < 1.5 * true, (fixed, true)


def test_an_unsynchronised_rigs_frames_are_frames_of_their_own():
    """rig.with_unpaired: a frame of another camera that pairs with none of the first camera's
    is added to the timeline (only one with observations); two other cameras synchronised with
    each other share it; a synchronised rig's timeline is the first camera's."""
    from vigraph.rig import rig_only_frames, with_unpaired
    from vigraph.types import FeatureTracks
    ms = 1_000_000
    t0 = np.arange(4, dtype=np.int64) * 50 * ms
    first = FeatureTracks(t0, np.array([0, 1, 2, 3]), np.array([1, 1, 1, 1]), np.zeros((4, 2)))
    cam1 = FeatureTracks(t0 + 25 * ms, np.array([0, 1, 2]), np.array([1, 1, 2]), np.ones((3, 2)))  # frame 3 unseen
    cam2 = FeatureTracks(t0 + 25 * ms + 1000, np.array([0, 2]), np.array([1, 2]), np.ones((2, 2)))
    merged, (m1, m2), added = with_unpaired(first, [cam1, cam2])
    np.testing.assert_array_equal(merged.frame_t_ns, np.sort(np.r_[t0, t0[:3] + 25 * ms]))
    assert added == [3, 0]
    np.testing.assert_array_equal(merged.frame_idx, [0, 2, 4, 6])  # the first camera's frames moved
    np.testing.assert_array_equal(m1.frame_idx, [1, 3, 5])
    np.testing.assert_array_equal(m2.frame_idx, [1, 5])  # on cam1's added frames (within 5 ms)
    np.testing.assert_array_equal(np.flatnonzero(rig_only_frames(merged, ((None, m1), (None, m2)))), [1, 3, 5])
    synced = FeatureTracks(t0, np.array([0, 1]), np.array([1, 1]), np.ones((2, 2)))
    same, (moved,), added = with_unpaired(first, [synced])
    assert same is first and added == [0] and rig_only_frames(same, ((None, moved),)) is None

    class Stream:  # a tracker's stream (track_stream.StreamedTracks): its whole arrays wait for the tracker
        n_frames = 4

        @property
        def frame_idx(self):
            raise AssertionError("the whole stream was read (the run would wait for the tracker)")
    assert rig_only_frames(Stream(), ((None, Stream()),)) is None  # its matched cameras: the first's frames


@pytest.fixture(scope="module")
def unsynchronised_rig(tmp_path_factory):
    """The noise-free circle with cam1's frames 25 ms after cam0's (half a frame interval)."""
    return _rig_dataset(tmp_path_factory.mktemp("unsync") / "rig", 8.0, 2, noise=False,
                        keys={"camera.rig_offset_ms": 25.0})


def test_simulate_writes_an_unsynchronised_rig_at_its_own_stamps(unsynchronised_rig):
    t0 = read_dataset(unsynchronised_rig, camera="cam0", warn=False).frame_t_ns
    t1 = read_dataset(unsynchronised_rig, camera="cam1", warn=False).frame_t_ns
    np.testing.assert_array_equal(t1, t0 + 25_000_000)


@pytest.mark.parametrize("mode", ["isam2", "fixed-lag", "msckf", "graph-msckf"])
def test_every_back_end_uses_an_unsynchronised_cameras_frames_as_its_own(unsynchronised_rig, tmp_path, mode):
    """cam1's frames 25 ms after cam0's pair with none (rig.with_unpaired): each is a frame of
    its own, seen by cam1 only. Noise-free, the trajectory to 5e-5 m (measured 1e-5 m for the
    smoothers, 1e-9 m for the filters) with a pose at each of the 2x frames; cam1's calibration
    moved 1 cm is a millimetre-level error, so its frames are in the estimate at their own
    instants."""
    r = _rig_run(unsynchronised_rig, [], mode)
    assert len(r.trajectory.t_ns) > 1.9 * read_dataset(unsynchronised_rig, warn=False).tracks.n_frames - 10
    assert _se3_ate(unsynchronised_rig, [], mode) < 5e-5
    if mode in ("isam2", "msckf"):
        assert _se3_ate(_cam1_moved(unsynchronised_rig, tmp_path, 0.01), [], mode) > 1e-3


@pytest.mark.parametrize("mode", ["isam2", "msckf", "graph-msckf"])
def test_a_rest_is_seen_between_the_first_cameras_frames_of_an_unsynchronised_rig(tmp_path, mode):
    """A replay that stands still for 3 s: the zero-velocity tests compare the first camera's
    frames with each other, not with cam1's frames of their own between them (which once
    stopped every one of them): the unsynchronised rig's updates at least 0.8x the synchronised
    rig's (measured 31/31, 57/60 and 30/30)."""
    t = np.arange(0.0, 30.0, 0.01)
    yaw = 0.5 * t + np.pi / 2
    gt = np.c_[t + 1000.0, 1.5 * np.cos(0.5 * t), 1.5 * np.sin(0.5 * t), 1.2 + 0.2 * np.sin(0.9 * t),
               np.zeros((len(t), 2)), np.sin(yaw / 2), np.cos(yaw / 2)]
    np.savetxt(tmp_path / "gt.tum", gt, fmt="%.6f")
    counts = []
    for offset in (0.0, 25.0):
        d = _rig_dataset(tmp_path / f"rest{offset:g}", 8.0, 1, scenario=f"replay:{tmp_path / 'gt.tum'}",
                         keys={"replay.rest_s": 3.0, "camera.rig_offset_ms": offset})
        counts.append(_rig_run(d, [], mode).summary["backend_stats"]["zero_velocity_updates"])
    assert counts[0] > 10 and counts[1] >= 0.8 * counts[0], counts


@pytest.mark.parametrize("mode", ["isam2", "msckf"])
@pytest.mark.parametrize("keys,size", [({"camera.rig_scale": 0.5}, (376, 240)),
                                       ({"camera.rig_model": "tumvi"}, (512, 512))])
def test_a_rig_camera_of_another_resolution_or_model_is_exact_without_noise(tmp_path, mode, keys, size):
    """cam1 376 x 240 beside cam0's 752 x 480 (camera.rig_scale 0.5: focal lengths and principal
    point halved), or a TUM-VI fisheye (camera.rig_model tumvi: equidistant) beside EuRoC's
    radial-tangential cam0: each camera's pixels through its own model, the trajectory to 5e-5 m
    noise-free (measured 1e-5 m)."""
    d = _rig_dataset(tmp_path / "rig", 6.0, 2, noise=False, keys=keys)
    cam1 = read_dataset(d, camera="cam1", warn=False).camera
    assert (cam1.width, cam1.height) == size
    assert _se3_ate(d, [], mode) < 5e-5


@pytest.mark.slow
def test_an_unsynchronised_camera_known_by_its_images_is_tracked_on_its_own(tmp_path):
    """A rendered rig whose cam1 frames are 25 ms after cam0's (none pairs, no tracks.csv): cam1
    is tracked on its own (rig.own_tracked: its own features, ids after cam0's), each of its
    frames one of its own, a pose each; the MSCKF's estimate within 2 cm of the truth (noise-free
    images, 3 s; measured 1.1 cm, on cam0 alone 2.8 cm)."""
    d = _rig_dataset(tmp_path / "rig", 3.0, 3, noise=False, keys={"camera.render": True, "camera.rig_offset_ms": 25.0})
    with pytest.warns(Warning, match="cam1: none of its frames pairs with the first camera's: tracked on its own"):
        r = _rig_run(d, [], "msckf")
    n0 = len(read_dataset(d, warn=False).frame_t_ns)
    assert len(r.trajectory.t_ns) > 1.9 * n0 - 10 and r.summary["cameras"] == 2
    from vigraph.eval import evaluate
    from vigraph.io.dataset import read_ground_truth
    assert evaluate(r.trajectory, read_ground_truth(d), "se3").metrics["ate"]["translation"]["rmse"] < 0.02


def test_a_camera_whose_images_pair_with_none_joins_the_rig_with_its_own_tracks(rendered_rig, tmp_path):
    """cam1's data.csv stamped 25 ms late (the images of the rendered rig, their stamps moved):
    read_rig gives it as an OwnImageCamera, and own_tracked its own tracks on frames of their
    own, ids after the first camera's."""
    from vigraph.frontends.klt import track_dataset
    from vigraph.rig import OwnImageCamera, own_tracked, read_rig
    late = tmp_path / "late"
    shutil.copytree(rendered_rig[1], late)
    csv = late / "mav0" / "cam1" / "data.csv"
    rows = csv.read_text().splitlines()
    csv.write_text("\n".join([rows[0]] + [f"{int(r.split(',')[0]) + 25_000_000},{r.split(',')[1]}"
                                          for r in rows[1:]]) + "\n")
    first = read_dataset(late, warn=False)
    rig, _, kept = read_rig(late, ("cam1",), first.frame_t_ns)
    assert kept == ("cam1",) and isinstance(rig[0], OwnImageCamera)
    from vigraph.config import KltConfig
    tracks, _ = track_dataset(first, KltConfig())
    rig, merged, notes = own_tracked(rig, tracks, 0.0, KltConfig())
    cam1 = rig[0][1]
    assert merged.n_frames == 2 * len(first.frame_t_ns)
    assert cam1.n_observations > 1000 and cam1.track_id.min() > tracks.track_id.max() and "on its own" in notes[0]
    np.testing.assert_array_equal(np.unique(cam1.frame_idx) % 2, 1)  # every other frame: cam1's own
    # the first camera's tracks known up front (its tracks.csv): the rig read around the camera
    # tracked on its own (pipeline.with_rig once took its entry for a pair of tracks)
    from vigraph.config import RunConfig
    from vigraph.io.tracks import write_tracks
    from vigraph.pipeline import with_rig
    write_tracks(late / "mav0" / "cam0" / "tracks.csv", tracks)
    ds = with_rig(read_dataset(late, warn=False), late, RunConfig())
    assert isinstance(ds.rig[0], OwnImageCamera) and ds.tracks.n_frames == len(first.frame_t_ns)


def test_the_msckf_window_of_an_unsynchronised_rig_spans_the_first_cameras_frames(unsynchronised_rig):
    """msckf.n_max counts the first camera's frames: cam1's frames of their own come on top (up
    to 2 n_max clones on a rig at half a frame), so the window spans the same time as a
    synchronised rig's (at n_max clones in all, it was half: up to 1.57x the synchronised
    rig's ATE)."""
    from vigraph.backends.msckf.filter import Msckf
    from vigraph.camera import undistort_points
    from vigraph.config import MsckfConfig, RunConfig, with_values
    from vigraph.pipeline import backend_input, with_rig
    cfg = with_values(RunConfig(), {"backend": "msckf", "camera.estimate_time_offset": False})
    ds = with_rig(read_dataset(unsynchronised_rig, warn=False), unsynchronised_rig, cfg)
    inp, search = backend_input(ds, cfg)
    (cam1, tr1), = ds.rig
    f = Msckf(ds.imu, ds.imu_noise, ds.camera, 9.81, MsckfConfig(n_max=12), rig=(cam1,))
    f.start(inp.seed)
    f.augment()
    f.observe(*ds.tracks.at_frame(search.frame), rig_obs=((np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2))),))
    most = 0
    for fr in range(search.frame + 1, inp.last_frame + 1):
        ids1, uv1 = tr1.at_frame(fr)
        f.process_frame(int(ds.tracks.frame_t_ns[fr]), *ds.tracks.at_frame(fr),
                        rig_obs=((ids1, uv1, undistort_points(cam1, uv1)),))
        own = len(f.clones) - len(f._alone_cids)
        assert own <= 12
        most = max(most, len(f.clones))
    assert 22 <= most <= 25, most
