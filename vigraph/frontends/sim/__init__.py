"""Simulator: deterministic per seed, producing datasets in exactly the ASL layout.

``simulate(scenario, config, seed)`` returns a :class:`SimResult` in memory;
``write_dataset(result, out)`` writes it as an ASL folder that :func:`vigraph.io.euroc.read_dataset`
loads like real data (with true velocity and biases in state_groundtruth_estimate0): feature
tracks (cam0/tracks.csv), or with ``camera.render`` rendered images (render.py) through a
sensor with the flaws of sensor.py.
"""

from __future__ import annotations

import dataclasses

import time
from dataclasses import dataclass, field

import numpy as np

from ...config import SimConfig
from ...types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from .camera import SimTracks, rig_camera, rig_tracks, simulate_tracks
from .imu import simulate_imu
from .motion import SplineMotion
from .scenarios import SCENARIOS, Scenario, build_scenario, with_boxes
from .sensor import frame_capture_times, imu_sample_times
from .world import World

__all__ = ["SCENARIOS", "SimResult", "simulate", "write_dataset", "imu_noise_of"]


@dataclass(frozen=True, eq=False)
class SimResult:
    """A simulated dataset with its full truth: the IMU readings, the camera's frame stamps
    ``frame_t_ns`` (camera clock: capture time minus ``time_offset_s``) and true capture times
    ``capture_t_ns`` (IMU clock), the simulated tracks with their landmarks, the ground truth,
    the world and motion; ``render_seed`` seeds the textures and the image sensor of a
    rendered dataset (the images are made by write_dataset); ``rig``: the other cameras of a
    rig (camera.cameras > 1), (CameraModel, FeatureTracks) each, cam1 first."""

    scenario: str
    seed: int
    config: SimConfig
    imu: ImuSamples
    imu_noise: ImuNoise
    camera: CameraModel
    frame_t_ns: np.ndarray
    tracks: FeatureTracks
    ground_truth: Trajectory
    world: World
    track_landmark: np.ndarray
    track_outlier: np.ndarray
    motion: SplineMotion
    pixel_noise: float
    gravity: float
    notes: tuple = field(default_factory=tuple)
    wall_time_s: float = 0.0
    capture_t_ns: np.ndarray | None = None
    time_offset_s: float = 0.0
    render_seed: int = 0
    rig: tuple = ()

    def summary(self) -> dict:
        """Numbers worth printing about the dataset."""
        tr = self.tracks
        lengths = tr.track_lengths()
        fpf = tr.features_per_frame()
        dur = (self.imu.t_ns[-1] - self.imu.t_ns[0]) * 1e-9
        return {
            "scenario": self.scenario,
            "seed": self.seed,
            "duration_s": round(float(dur), 3),
            "distance_m": round(self.ground_truth.path_length(), 3),
            "imu_samples": len(self.imu),
            "imu_rate_hz": self.imu_noise.rate_hz,
            "frames": int(len(self.frame_t_ns)),
            "landmarks": int(len(self.world.landmarks)),
            "tracks": int(len(lengths)),
            "outlier_tracks": int(self.track_outlier.sum()),
            "features_per_frame_mean": round(float(fpf.mean()), 1) if len(fpf) else 0.0,
            "features_per_frame_min": int(fpf.min()) if len(fpf) else 0,
            "track_length_median": float(np.median(lengths)) if len(lengths) else 0.0,
            "pixel_noise_px": self.pixel_noise,
            "max_speed_mps": round(float(np.linalg.norm(self.ground_truth.v_W, axis=1).max()), 3),
            "wall_time_s": round(self.wall_time_s, 3),
        }


def imu_noise_of(cfg: SimConfig) -> ImuNoise:
    """The continuous-time noise the simulated IMU uses (per-sample sigmas converted)."""
    ic = cfg.imu
    sq = np.sqrt(ic.rate_hz)
    return ImuNoise(
        gyro_noise_density=ic.gyro_sigma / sq if ic.gyro_sigma is not None else ic.gyro_noise_density,
        accel_noise_density=ic.accel_sigma / sq if ic.accel_sigma is not None else ic.accel_noise_density,
        gyro_random_walk=ic.gyro_random_walk, accel_random_walk=ic.accel_random_walk,
        rate_hz=ic.rate_hz)


def rig_delay_ns(cfg, k: int) -> int:
    """[ns] camera k of a rig captures after cam0 (CameraSimConfig.rig_offset_ms)."""
    return int(round(k * cfg.rig_offset_ms * 1e6))


def simulate(scenario: str, cfg: SimConfig | None = None, seed: int = 0) -> SimResult:
    """Simulate a scenario (see SCENARIOS). Same seed and config, same output."""
    cfg = cfg or SimConfig()
    started = time.perf_counter()
    # independent streams, so e.g. changing the IMU noise does not move the landmarks
    seqs = np.random.SeedSequence(seed).spawn(5 + cfg.camera.cameras - 1)  # the first 5 as without a rig
    rng_world, rng_imu, rng_cam, rng_clock = (np.random.default_rng(s) for s in seqs[:4])
    sc: Scenario = build_scenario(scenario, cfg, rng_world)
    render_seed = int(seqs[4].generate_state(1)[0])  # textures, furniture, image sensor
    if cfg.camera.render:  # furniture in a replayed room: depth for the parallax
        sc = with_boxes(sc, cfg, np.random.default_rng([render_seed, 0]))
    if cfg.camera.line_delay_us > 0 and cfg.noise:  # a rolling shutter (a real sensor's flaw)
        cam = sc.camera
        sc = dataclasses.replace(sc, camera=dataclasses.replace(
            cam, readout_s=cfg.camera.line_delay_us * 1e-6 * (cam.height - 1)))
    noise = imu_noise_of(cfg)
    imu_t = imu_sample_times(sc.t_start_ns, sc.duration, noise.rate_hz, cfg.imu, rng_clock, cfg.noise)
    imu, b_g, b_a = simulate_imu(sc.motion, imu_t, noise, cfg.imu.gyro_bias, cfg.imu.accel_bias,
                                 cfg.imu.gravity, rng_imu, noisy=cfg.noise)
    capture_t = frame_capture_times(sc.t_start_ns, sc.duration, sc.camera.rate_hz, cfg.camera, rng_clock,
                                    cfg.noise)
    st: SimTracks = simulate_tracks(sc.motion, sc.camera, sc.world, capture_t, cfg.camera,
                                    sc.pixel_noise, sc.max_range, rng_cam, noisy=cfg.noise)
    offset = cfg.camera.time_offset_s
    frame_t = capture_t - int(round(offset * 1e9))  # t_cam = t_imu - timeshift_cam_imu
    tracks = st.tracks if offset == 0 else FeatureTracks(frame_t, st.tracks.frame_idx, st.tracks.track_id,
                                                         st.tracks.uv)
    t = sc.motion.t_rel(imu_t)
    gt = Trajectory(imu_t, sc.motion.position(t), sc.motion.rotation(t), sc.motion.velocity(t),
                    b_g, b_a)
    rig = []
    like = sc.camera  # the rig's other cameras: cam0's model, or another's intrinsics at cam0's pose
    if cfg.camera.rig_model:
        from .calibrations import camera_model
        other = camera_model(cfg.camera.rig_model, sc.camera.rate_hz)
        like = dataclasses.replace(other, T_B_C=sc.camera.T_B_C, readout_s=sc.camera.readout_s)
    for k in range(1, cfg.camera.cameras):
        cam_k = rig_camera(like, k, cfg.camera.baseline_m, cfg.camera.rig_scale)
        late = rig_delay_ns(cfg.camera, k)  # an unsynchronised camera's frames (0: cam0's instants)
        tr = rig_tracks(sc.motion, cam_k, sc.world, capture_t + late, st, cfg.camera, sc.pixel_noise,
                        sc.max_range, np.random.default_rng(seqs[4 + k]), noisy=cfg.noise)
        rig.append((cam_k, tr if offset == 0 else FeatureTracks(frame_t + late, tr.frame_idx, tr.track_id, tr.uv)))
    return SimResult(sc.name, seed, cfg, imu, noise, sc.camera, frame_t, tracks, gt, sc.world,
                     st.track_landmark, st.track_outlier, sc.motion,
                     sc.pixel_noise if cfg.noise else 0.0, cfg.imu.gravity, sc.notes,
                     time.perf_counter() - started, capture_t, offset, render_seed, tuple(rig))


def write_dataset(result: SimResult, out, overwrite: bool = False, progress: bool = False, inputs=()):
    """Write the ASL layout (see writer.py); ``progress``: a bar while rendering images; an
    existing ``out`` only with ``overwrite`` when it is a previous simulation, never one of
    ``inputs`` (vigraph.io.outputs)."""
    from .writer import write_dataset as _write
    return _write(result, out, overwrite, progress, inputs)
