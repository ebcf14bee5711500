"""Kalibr calibration input (vigraph.io.kalibr) and unsynchronised clocks: the camera-IMU time
offset applied from a calibration, estimated by the initialisation's search and by the MSCKF's
state (docs/architecture.md, docs/closed_form.md)."""

import numpy as np
import pytest

from vigraph.cli import main
from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.errors import DatasetError
from vigraph.frontends.sim import simulate, write_dataset
from vigraph.init.driver import OFFSET_SIGNIFICANT_SIGMAS
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run

T_CAM_IMU = np.array([[0.0, -1.0, 0.0, 0.02], [1.0, 0.0, 0.0, -0.01], [0.0, 0.0, 1.0, 0.005], [0, 0, 0, 1.0]])
CAMCHAIN = """cam0:
  camera_model: pinhole
  intrinsics: [400.0, 401.0, 320.5, 240.5]
  distortion_model: {model}
  distortion_coeffs: [0.01, -0.002, 0.0003, 0.0001]
  resolution: [640, 480]
  T_cam_imu:
{rows}
  timeshift_cam_imu: 0.0125
"""
IMU_YAML = """imu0:
  accelerometer_noise_density: 0.0031
  accelerometer_random_walk: 0.0002
  gyroscope_noise_density: 0.00021
  gyroscope_random_walk: 0.000011
  update_rate: 200.0
"""


@pytest.fixture(scope="module")
def offset_dataset(tmp_path_factory):
    """A replay-like circle whose camera clock lags the IMU by 15 ms (t_imu = t_cam + 0.015)."""
    sim = simulate("msckf-circle", with_values(SimConfig(duration=12.0), {"camera.time_offset_s": 0.015}), seed=4)
    d = tmp_path_factory.mktemp("offset") / "ds"
    write_dataset(sim, d)
    return sim, d


def camchain(tmp_path, model="radtan", T=T_CAM_IMU):
    rows = "\n".join(f"  - [{', '.join(f'{x:.6f}' for x in r)}]" for r in T)
    p = tmp_path / "camchain.yaml"
    p.write_text(CAMCHAIN.format(model=model, rows=rows))
    return p


@pytest.mark.parametrize("model,expect", [("radtan", "radtan"), ("equidistant", "equidistant")])
def test_camchain_gives_camera_extrinsics_and_clock(circle_dataset_dir, tmp_path, model, expect):
    ds = read_dataset(circle_dataset_dir[0], calib=camchain(tmp_path, model))
    cam = ds.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (640, 480, 400.0, 401.0, 320.5, 240.5)
    assert cam.distortion == expect
    np.testing.assert_allclose(cam.T_B_C, np.linalg.inv(T_CAM_IMU), atol=1e-6)  # T_B_C = T_cam_imu^-1
    assert ds.time_offset_s == pytest.approx(0.0125)


def test_imu_yaml_gives_the_noise(circle_dataset_dir, tmp_path):
    (tmp_path / "imu.yaml").write_text(IMU_YAML)
    ds = read_dataset(circle_dataset_dir[0], calib=camchain(tmp_path), imu_calib=tmp_path / "imu.yaml")
    n = ds.imu_noise
    assert (n.accel_noise_density, n.gyro_noise_density, n.accel_random_walk, n.gyro_random_walk) == \
        (0.0031, 0.00021, 0.0002, 0.000011)


def test_bad_calibration_is_one_line_with_the_file(circle_dataset_dir, tmp_path, capsys):
    bad = camchain(tmp_path, "fov")
    with pytest.raises(DatasetError, match="distortion_model 'fov'"):
        read_dataset(circle_dataset_dir[0], calib=bad)
    code = main(["init", str(circle_dataset_dir[0]), "--calib", str(bad), "--out", str(tmp_path / "i.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "camchain.yaml" in err[0]


def test_a_misspelt_camchain_key_is_named(circle_dataset_dir, tmp_path):
    """'intrinsic:' for 'intrinsics:': the key and its likely meaning named (it said 'no camera
    calibration'; issue 44); Kalibr's own other keys (rostopic, cam_overlaps) pass."""
    p = camchain(tmp_path)
    p.write_text(p.read_text().replace("intrinsics:", "intrinsic:") + "  rostopic: /cam0/image_raw\n  cam_overlaps: []\n")
    with pytest.raises(DatasetError, match=r"unknown key 'intrinsic' in cam0 \(did you mean 'intrinsics'\?\)"):
        read_dataset(circle_dataset_dir[0], calib=p)
    ok = camchain(tmp_path)
    ok.write_text(ok.read_text() + "  rostopic: /cam0/image_raw\n  cam_overlaps: []\n")
    assert read_dataset(circle_dataset_dir[0], calib=ok).camera.fx == 400.0


def test_init_search_recovers_a_15_ms_offset(offset_dataset):
    sim, d = offset_dataset
    cfg = with_values(RunConfig(backend="imu-only"), {"init.pixel_noise": sim.pixel_noise,
                                                      "camera.estimate_time_offset": True})
    r = run(d, cfg)
    off = r.summary["time_offset_s"]
    assert abs(off["estimated_by_init"] - 0.015) < 1e-3  # the issue's bar: 1 ms
    assert off["total"] == pytest.approx(off["estimated_by_init"])


def test_msckf_estimates_the_offset_online(offset_dataset):
    sim, d = offset_dataset
    cfg = with_values(RunConfig(backend="msckf"), {"init.pixel_noise": sim.pixel_noise, "msckf.pixel_noise": sim.pixel_noise,
                                                   "camera.estimate_time_offset": True})
    off = run(d, cfg).summary["time_offset_s"]
    assert abs(off["total"] - 0.015) < 1e-3
    assert off["backend_sigma"] < 1e-3


def test_a_calibrations_offset_is_applied_to_the_frames(offset_dataset, tmp_path):
    sim, d = offset_dataset
    cc = tmp_path / "camchain.yaml"
    rows = "\n".join(f"  - [{', '.join(f'{x:.9f}' for x in r)}]" for r in np.linalg.inv(sim.camera.T_B_C))
    c = sim.camera
    cc.write_text(CAMCHAIN.format(model="radtan", rows=rows)
                  .replace("[400.0, 401.0, 320.5, 240.5]", f"[{c.fx}, {c.fy}, {c.cx}, {c.cy}]")
                  .replace("[0.01, -0.002, 0.0003, 0.0001]", "[" + ", ".join(map(str, c.coeffs)) + "]")
                  .replace("[640, 480]", f"[{c.width}, {c.height}]")
                  .replace("0.0125", "0.015").replace("radtan", c.distortion))
    cfg = with_values(RunConfig(backend="imu-only", calib=str(cc)), {"init.pixel_noise": sim.pixel_noise})
    r = run(d, cfg)
    assert r.summary["time_offset_s"]["applied"] == pytest.approx(0.015)
    frames = read_dataset(d).tracks.frame_t_ns
    assert np.all(np.isin(r.trajectory.t_ns - 15_000_000, frames))  # every pose at its frame + 15 ms


def test_irregular_frame_spacing_is_one_warning(tmp_path):
    sim = simulate("msckf-circle", with_values(SimConfig(duration=3.0), {"camera.frame_drop_rate": 0.2,
                                                                         "camera.frame_jitter_ms": 10.0}), seed=2)
    write_dataset(sim, tmp_path / "ds")
    with pytest.warns(Warning) as caught:
        read_dataset(tmp_path / "ds")
    frames = [str(w.message) for w in caught if "frame spacing" in str(w.message)]
    assert len(frames) == 1 and "cam0/data.csv" in frames[0] and "its own time" in frames[0]


def test_msckf_ends_where_the_offset_puts_frames_after_the_imu(offset_dataset):
    """A frame whose capture time on the IMU clock (frame time + the filter's offset) is after
    the IMU's last sample ends the trajectory there (it was an ImuError at the stream's end)."""
    from vigraph.backends.base import BackendInput
    from vigraph.backends.msckf.filter import run_filter
    from vigraph.io.dataset import read_dataset
    from vigraph.pipeline import backend_input
    sim, d = offset_dataset
    cfg = with_values(RunConfig(backend="msckf"), {"init.pixel_noise": sim.pixel_noise,
                                                   "msckf.pixel_noise": sim.pixel_noise})
    inp, _ = backend_input(read_dataset(d), cfg)
    t = inp.tracks.frame_t_ns
    imu = inp.imu.slice_time(int(inp.imu.t_ns[0]), int(t[inp.last_frame - 1]) + 1_000_000)  # 1 ms after the last-but-one
    cut = BackendInput(imu, inp.noise, inp.camera, inp.tracks, inp.seed, inp.first_frame, inp.last_frame, inp.gravity,
                       config=inp.config, sections=inp.sections)
    out = run_filter(cut, cut.config, time_offset_sigma=0.005)
    # the filter estimates the whole 15 ms here: the last two frames fall after the IMU's end
    assert inp.last_frame - 3 <= out.keyframes[-1] < inp.last_frame
    assert len(out.trajectory) == out.keyframes[-1] - inp.first_frame + 1
    assert out.trajectory.t_ns[-1] <= imu.t_ns[-1]  # capture times on the IMU clock


def _estimating_offset(sim, backend: str) -> RunConfig:
    """``backend`` estimating the camera-IMU offset, with the simulation's pixel noise."""
    return with_values(RunConfig(backend=backend), {"init.pixel_noise": sim.pixel_noise,
                                                    "msckf.pixel_noise": sim.pixel_noise,
                                                    "smoother.pixel_noise": sim.pixel_noise,
                                                    "camera.estimate_time_offset": True})


def test_the_smoother_estimates_the_offset_in_its_graph(offset_dataset):
    """The smoother holds the offset as a variable of its graph (smoother/calibration.py), on top
    of the initialisation's estimate: to a few tenths of a millisecond, without an MSCKF pass."""
    sim, d = offset_dataset
    r = run(d, _estimating_offset(sim, "smoother"))
    off = r.summary["time_offset_s"]
    assert "refined_by_msckf" not in off and "offset_refinement_s" not in r.summary["wall_time_s"]
    assert off["backend_sigma"] < 5e-4
    assert off["total"] == pytest.approx(off["estimated_by_init"] + off["backend_correction"])
    assert abs(off["total"] - 0.015) < 2e-4
    assert r.init.t0_ns == r.trajectory.t_ns[0]


def test_graph_msckf_starts_from_the_msckf_refined_offset(offset_dataset):
    """A back-end without the offset in its state gets the MSCKF's estimate on top of the
    initialisation's (pipeline.refine_time_offset): to a few tenths of a millisecond."""
    sim, d = offset_dataset
    r = run(d, _estimating_offset(sim, "graph-msckf"))
    off = r.summary["time_offset_s"]
    assert off["refined_by_msckf"] is not None and off["refined_sigma"] < 5e-4
    assert off["total"] == pytest.approx(off["estimated_by_init"] + off["refined_by_msckf"])
    assert abs(off["total"] - 0.015) < 2e-4
    assert "offset_refinement_s" in r.summary["wall_time_s"]
    assert off["seed"] == "the closed form solved again at the refined offset"


def test_the_default_run_finds_an_unsynchronised_clock(offset_dataset):
    """camera.estimate_time_offset unset (the default): a 15 ms offset is told apart from 0 on
    the initialisation window and estimated, as if the flag had been given."""
    sim, d = offset_dataset
    cfg = with_values(RunConfig(backend="msckf"), {"init.pixel_noise": sim.pixel_noise,
                                                   "msckf.pixel_noise": sim.pixel_noise})
    off = run(d, cfg).summary["time_offset_s"]
    assert off["mode"].startswith("automatic:") and off["mode"].endswith("estimated")
    # the test's sigma: the offset is many of them from 0
    assert abs(off["tested"] - 0.015) < 3 * off["tested_sigma"] + 1e-3
    assert off["tested"] > OFFSET_SIGNIFICANT_SIGMAS * off["tested_sigma"]
    assert abs(off["total"] - 0.015) < 1e-3


def test_the_default_run_on_synchronised_clocks_is_the_fixed_run(circle_dataset_dir):
    """On synchronised data the default's test does not tell the offset apart from 0, and the
    run is then the run with the offset fixed at 0, pose for pose (estimating a right clock
    costs a smoother accuracy: docs/time_offset.md)."""
    d, sim = circle_dataset_dir
    cfg = with_values(RunConfig(backend="msckf"), {"init.pixel_noise": sim.pixel_noise,
                                                   "msckf.pixel_noise": sim.pixel_noise})
    auto = run(d, cfg)
    fixed = run(d, with_values(cfg, {"camera.time_offset_s": 0.0}))
    off = auto.summary["time_offset_s"]
    assert "taken as synchronised" in off["mode"], off["mode"]
    assert abs(off["tested"]) < OFFSET_SIGNIFICANT_SIGMAS * off["tested_sigma"]
    assert fixed.summary["time_offset_s"]["mode"] == "not estimated: camera.time_offset_s fixes it"
    np.testing.assert_array_equal(auto.trajectory.t_ns, fixed.trajectory.t_ns)
    np.testing.assert_array_equal(auto.trajectory.p_W, fixed.trajectory.p_W)


def test_a_window_failing_at_its_offset_keeps_its_solution_at_zero(offset_dataset, monkeypatch):
    # an edge window whose solve at the offset found fails (no_fit on the real hand-held slice)
    # must hand on its passing solution at 0, not the failed one (a NaN seed crashed the run)
    import dataclasses

    import vigraph.init.driver as D
    sim, _ = offset_dataset
    cfg = RunConfig().init
    real = D.search_time_offset

    def failing(*a, **k):
        d, r, curve, determined, sigma = real(*a, **k)
        return d, dataclasses.replace(r, status="no_fit"), curve, False, sigma

    monkeypatch.setattr(D, "search_time_offset", failing)
    s = D.first_initialization(sim.imu, sim.tracks, sim.camera, sim.imu_noise, cfg, 0,
                               sim.tracks.n_frames - 1, 10.0, offset_span_s=0.05)
    assert s.result.ok and np.all(np.isfinite(s.result.v_B0))
    assert s.time_offset_s == 0.0
