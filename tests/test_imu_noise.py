"""The IMU noise measured from the readings (vigraph.imu_noise, docs/imu_noise.md) and what a
run uses (imu.noise: stated | estimated | auto)."""

import dataclasses

import numpy as np
import pytest

from vigraph.config import RunConfig, SimConfig, with_values
from vigraph.errors import VigraphWarning
from vigraph.frontends.sim import simulate
from vigraph.imu_noise import AUTO_RATIO, WARN_RATIO, NoiseEstimate, estimate_noise, noise_to_use
from vigraph.pipeline import run
from vigraph.types import ImuNoise

STATED = ImuNoise(gyro_noise_density=1.7e-4, accel_noise_density=2e-3, gyro_random_walk=2e-5,
                  accel_random_walk=3e-3, rate_hz=200.0)


@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_the_measured_densities_are_the_simulated_ones(scale):
    """Within 0.8-1.25 of the truth: each 1 s window's sigma is a median over ~600 samples x 3
    axes (relative sd ~3%), its 10th percentile sits ~1.3 sd low, and the circle's smooth
    motion adds a curvature term far below the noise (s'' h^2 / 4 ~ 1e-4 m/s^2)."""
    base = SimConfig(duration=20).imu
    imu = dataclasses.replace(base, gyro_noise_density=base.gyro_noise_density * scale,
                              accel_noise_density=base.accel_noise_density * scale)
    res = simulate("msckf-circle", dataclasses.replace(SimConfig(duration=20), imu=imu), seed=5)
    est = estimate_noise(res.imu)
    assert est.windows >= 19
    assert 0.8 < est.accel_noise_density / res.imu_noise.accel_noise_density < 1.25
    assert 0.8 < est.gyro_noise_density / res.imu_noise.gyro_noise_density < 1.25


def test_the_modes_and_the_warning():
    near = NoiseEstimate(accel_noise_density=2e-3 * 2, gyro_noise_density=1.7e-4 / 2, windows=10, accel_growth=1.0,
                         gyro_growth=1.0)
    used, summary, notes = noise_to_use(STATED, near, "auto")
    assert used == STATED and notes == [] and summary["used"]["from"] == {"accel_noise_density": "stated",
                                                                          "gyro_noise_density": "stated"}
    # 6x: warned, kept (auto switches at AUTO_RATIO); 20x below: switched
    far = NoiseEstimate(accel_noise_density=2e-3 / 6, gyro_noise_density=1.7e-4 * 20, windows=10, accel_growth=1.1,
                        gyro_growth=0.9)
    assert WARN_RATIO < 6 < AUTO_RATIO < 20
    used, summary, notes = noise_to_use(STATED, far, "auto")
    assert used.accel_noise_density == STATED.accel_noise_density and used.gyro_noise_density == far.gyro_noise_density
    assert used.gyro_random_walk == STATED.gyro_random_walk  # the walks are never measured
    assert len(notes) == 1 and "accel_noise_density" in notes[0] and "gyro_noise_density" in notes[0]
    assert noise_to_use(STATED, far, "stated")[0] == STATED
    assert len(noise_to_use(STATED, far, "stated")[2]) == 1  # the warning whatever the mode
    est = noise_to_use(STATED, far, "estimated")[0]
    assert (est.accel_noise_density, est.gyro_noise_density) == (far.accel_noise_density, far.gyro_noise_density)
    assert noise_to_use(STATED, None, "auto")[0] == STATED
    # readings that are not white (a filtered stream: the 4-sample means' density 8x the samples')
    # give a lower bound: 20x below the stated value it refutes nothing (a white one would
    # switch), 20x above it the density is at least the bound; "estimated" takes it as asked
    below = NoiseEstimate(accel_noise_density=2e-3, gyro_noise_density=1.7e-4 / 20, windows=10, accel_growth=1.0,
                          gyro_growth=1.0)
    assert noise_to_use(STATED, below, "auto")[0].gyro_noise_density == below.gyro_noise_density
    assert noise_to_use(STATED, dataclasses.replace(below, gyro_growth=8.0), "auto")[0] == STATED
    filtered = dataclasses.replace(far, gyro_growth=8.0)
    assert noise_to_use(STATED, filtered, "auto")[0].gyro_noise_density == far.gyro_noise_density
    assert noise_to_use(STATED, filtered, "auto")[1]["used"]["from"]["gyro_noise_density"] == "measured (a lower bound)"
    assert noise_to_use(STATED, filtered, "estimated")[0].gyro_noise_density == far.gyro_noise_density
    # a stated density beyond any real IMU's (the hand-held slice's published 0.183) with only a
    # lower bound measured (its filtered stream's 5.9e-4): the largest a real IMU has
    from vigraph.io.plausibility import PLAUSIBLE_NOISE
    big = dataclasses.replace(STATED, accel_noise_density=0.183)
    low = NoiseEstimate(accel_noise_density=5.9e-4, gyro_noise_density=1.7e-4, windows=20, accel_growth=12.0,
                        gyro_growth=1.0)
    used, summary, notes = noise_to_use(big, low, "auto")
    assert used.accel_noise_density == PLAUSIBLE_NOISE["accel_noise_density"][1]
    assert summary["used"]["from"]["accel_noise_density"] == "largest plausible"
    assert "not white" in notes[0] and "largest plausible" in notes[0]
    assert noise_to_use(big, low, "stated")[0] == big
    # a stated density 10x or more below even a lower bound cannot be: at least the bound
    tiny = dataclasses.replace(STATED, gyro_noise_density=1.7e-4 / 40)
    used, summary, _ = noise_to_use(tiny, dataclasses.replace(low, gyro_growth=8.0), "auto")
    assert used.gyro_noise_density == low.gyro_noise_density
    assert summary["used"]["from"]["gyro_noise_density"] == "measured (a lower bound)"


@pytest.mark.parametrize("block", [2, 4])
def test_whiteness_tells_a_filtered_stream(block):
    """White readings measure the same density from means of 4 samples (growth ~1); the same
    noise through a moving average of ``block`` samples (a device's low-pass) has neighbours
    that move together: its sample-to-sample level reads below the density, the 4-sample means'
    much less so, and the growth beyond WHITE_GROWTH gives it away."""
    from vigraph.imu_noise import WHITE_GROWTH
    from vigraph.types import ImuSamples
    rng = np.random.default_rng(4)
    n, dt = 20 * 200, 0.005
    t_ns = (np.arange(n) * dt * 1e9).astype(np.int64)
    sigma = 2e-3 / np.sqrt(dt)
    accel = np.array([0.0, 0.0, 9.81]) + sigma * rng.standard_normal((n, 3))
    gyro = 1.7e-4 / np.sqrt(dt) * rng.standard_normal((n, 3))
    white = estimate_noise(ImuSamples(t_ns, gyro, accel))
    assert white.white("accel_noise_density") and white.white("gyro_noise_density")
    assert 0.8 < white.accel_noise_density / 2e-3 < 1.25
    kernel = np.ones(block) / block
    smooth = lambda x: np.stack([np.convolve(x[:, i], kernel, mode="same") for i in range(3)], axis=1)  # noqa: E731
    filt = estimate_noise(ImuSamples(t_ns, smooth(gyro), smooth(accel)))
    assert not filt.white("accel_noise_density") and not filt.white("gyro_noise_density")
    assert filt.accel_growth > WHITE_GROWTH and filt.accel_noise_density < 0.8 * white.accel_noise_density


def test_a_run_reports_and_uses_the_measured_noise(circle_dataset_dir, tmp_path):
    """A stated noise 30x too large: one warning, summary.json imu_noise with the three, and
    imu.noise=auto runs on the measured densities."""
    d, sim = circle_dataset_dir
    n = sim.imu_noise
    (tmp_path / "imu.yaml").write_text(
        f"imu0:\n  accelerometer_noise_density: {30 * n.accel_noise_density}\n"
        f"  accelerometer_random_walk: {n.accel_random_walk}\n  gyroscope_noise_density: {30 * n.gyro_noise_density}\n"
        f"  gyroscope_random_walk: {n.gyro_random_walk}\n  update_rate: {n.rate_hz}\n")
    cfg = with_values(RunConfig(backend="imu-only", imu_calib=str(tmp_path / "imu.yaml")),
                      {"init.pixel_noise": sim.pixel_noise, "imu.noise": "auto"})
    with pytest.warns(VigraphWarning, match="differs from the noise measured"):
        r = run(d, cfg)
    s = r.summary["imu_noise"]
    assert s["stated"]["accel_noise_density"] == pytest.approx(30 * n.accel_noise_density)
    assert s["used"]["from"] == {"accel_noise_density": "measured", "gyro_noise_density": "measured"}
    for k in ("accel_noise_density", "gyro_noise_density"):
        assert s["used"][k] == s["estimated"][k]
        assert 0.5 < s["estimated"][k] / getattr(n, k) < 2.0
    assert np.isfinite(r.trajectory.p_W).all()
