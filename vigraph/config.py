"""Configuration: one frozen dataclass per module, nested in a run configuration; YAML round trip.

YAML keys equal field names; unknown keys raise :class:`ConfigError`. Enumerations are
``Literal`` fields (and ``RunConfig.backend`` is checked against the back-end registry): a
value outside them is one error naming the key and the allowed values, raised when the YAML
or ``--set`` is read (and when a section is constructed in code), before any work starts.
``--set a.b=value`` overrides on the command line use the same dotted names; values are
parsed as YAML scalars (``true``, ``0.5``, ``[0.1, 0, 0]``). The sections are frozen: derive
a changed copy with :func:`with_values` (dotted keys) or ``dataclasses.replace``.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

import numpy as np
import yaml

from .errors import ConfigError, yaml_problem

# A 3-vector in a config file (a list of three numbers in YAML).
Vector3 = tuple[float, float, float]
# Standard gravity [m/s^2]: the default magnitude of g in the world frame (z up).
STANDARD_GRAVITY = 9.81


@dataclass(frozen=True)
class Range:
    """The values a number may take, given with its type: ``Annotated[float, Range(lo=0,
    lo_open=True)]`` (> 0). Every number is also finite; ``why`` says what the bound protects."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    why: str = ""

    def holds(self, x: float) -> bool:
        """True if ``x`` lies in the range."""
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def text(self) -> str:
        """The range in words: '> 0', 'in [0, 1]'."""
        if self.lo is not None and self.hi is not None:
            return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        return f"{'<' if self.hi_open else '<='} {self.hi:g}" if self.hi is not None else "finite"


def at_least(n: float, why: str = "") -> Range:
    """>= n."""
    return Range(lo=n, why=why)


def within(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False, why: str = "") -> Range:
    """In [lo, hi] (ends open as asked)."""
    return Range(lo, hi, lo_open, hi_open, why)


# The kinds of number most settings are.
Positive = Annotated[float, Range(lo=0.0, lo_open=True)]
NonNegative = Annotated[float, Range(lo=0.0)]
Fraction = Annotated[float, within(0.0, 1.0)]
Probability = Annotated[float, within(0.0, 1.0, True, True)]
Count = Annotated[int, at_least(1)]
NonNegativeCount = Annotated[int, at_least(0)]
Gravity = Annotated[float, within(0.0, 100.0, lo_open=True, why="|g| in m/s^2 (9.81 on Earth)")]


def _range_error(value: Any, tp: Any) -> str | None:
    """Why ``value`` is outside the range its (possibly Annotated / Optional) type ``tp``
    gives, or None. Every float (and every element of a vector) must be finite."""
    origin = typing.get_origin(tp)
    if origin is typing.Union:
        if value is None:
            return None
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
        origin = typing.get_origin(tp)
    ranges = []
    if origin is Annotated:
        tp, *meta = typing.get_args(tp)
        ranges = [m for m in meta if isinstance(m, Range)]
        origin = typing.get_origin(tp)
    values = value if origin is tuple and isinstance(value, (tuple, list)) else (value,)
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if not np.isfinite(v):
            return f"{v!r} is not a finite number"
        for r in ranges:
            if not r.holds(v):
                return f"{v!r} is not {r.text()}" + (f" ({r.why})" if r.why else "")
    return None


def _allowed(f: dataclasses.Field, tp: Any) -> tuple | None:
    """The values a field may take: its Literal members, or the ``choices`` callable in its
    metadata (e.g. the registered back-ends), else None (any value of its type)."""
    if typing.get_origin(tp) is Literal:
        return typing.get_args(tp)
    choices = f.metadata.get("choices")
    return tuple(choices()) if choices is not None else None


def allowed_values(cls, name: str) -> tuple | None:
    """The values field ``name`` of config class ``cls`` may take (None: any of its type)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return _allowed(f, typing.get_type_hints(cls)[name])


def _check_choice(value: Any, allowed: tuple | None, where: str) -> None:
    if allowed is not None and value not in allowed:
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(str, allowed))}")


class _Section:
    """Base of the config dataclasses: enumerated fields and the ranges of numbers (their
    ``Range``) are checked on construction; ``_check`` holds a section's checks across fields."""

    def __post_init__(self):
        hints = typing.get_type_hints(type(self))
        extras = typing.get_type_hints(type(self), include_extras=True)
        for f in dataclasses.fields(self):
            where = f"{type(self).__name__}.{f.name}"
            _check_choice(getattr(self, f.name), _allowed(f, hints[f.name]), where)
            why = _range_error(getattr(self, f.name), extras[f.name])
            if why:
                raise ConfigError(f"{where}: {why}")
        why = self._check()
        if why:
            raise ConfigError(f"{type(self).__name__}: {why}")

    def _check(self) -> str | None:
        """What is wrong across fields (None: nothing)."""
        return None


# --- simulator ----------------------------------------------------------------------------

@dataclass(frozen=True)
class ImuSimConfig(_Section):
    """Simulated IMU. Densities are continuous-time (sensor.yaml units); defaults are EuRoC's
    ADIS16448. ``gyro_sigma`` / ``accel_sigma`` [rad/s, m/s^2], when set, give the per-sample
    sigma instead (density = sigma / sqrt(rate)), as in Martinelli's Monte Carlo. Flaws of
    consumer IMUs (frontends/sim/sensor.py): ``rate_jitter`` (relative std of the sample
    intervals) and ``duplicate_rate`` (fraction of samples followed 1 us later by a
    near-duplicate, as merged accelerometer/gyro streams)."""

    rate_hz: Positive = 200.0
    gyro_noise_density: NonNegative = 1.6968e-4
    accel_noise_density: NonNegative = 2.0e-3
    gyro_random_walk: NonNegative = 1.9393e-5
    accel_random_walk: NonNegative = 3.0e-3
    gyro_sigma: Optional[NonNegative] = None
    accel_sigma: Optional[NonNegative] = None
    gyro_bias: Vector3 = (0.0, 0.0, 0.0)
    accel_bias: Vector3 = (0.0, 0.0, 0.0)
    gravity: Gravity = 9.81
    rate_jitter: Annotated[float, within(0.0, 1.0, hi_open=True)] = 0.0
    duplicate_rate: Fraction = 0.0


@dataclass(frozen=True)
class CameraSimConfig(_Section):
    """Simulated camera and tracker. ``model``: 'euroc' (EuRoC cam0, radial-tangential),
    'tumvi' (TUM-VI cam0, equidistant), 'pinhole' (EuRoC intrinsics, no distortion) or 'ideal'
    (EuRoC intrinsics, no distortion, the camera at the IMU looking along body z) or
    'handheld' (1280x720 pinhole of a RealSense-class device).
    ``pixel_noise`` [px] None = the scenario's default; ``track_max_length`` [frames] 0 =
    unlimited; ``dropout_prob`` = per-frame chance that a track is lost; ``outlier_rate`` =
    fraction of new tracks that are outliers (pixels drifting off the landmark);
    ``gross_outlier_rate`` = fraction of observations displaced by ``gross_outlier_px`` in a
    random direction (a mismatch of one frame: the track goes on at its true pixel after it).

    Rendered images (``render: true``; frontends/sim/render.py): cam0/data/<ns>.png (or .jpg)
    instead of tracks.csv (``render_tracks`` writes the simulated tracks.csv as well; the
    scene's triangles go to mav0/scene.ply); textures of ``texture`` kind (natural, noise,
    checker), every other one a photograph from ``texture_dir`` when given, ``texel_m`` metres
    per texel, ``supersample`` n x n rays per pixel. The flaws of a real camera
    (frontends/sim/sensor.py), each off by default: ``exposure_ms`` (motion blur: the mean of
    up to ``blur_subframes`` sub-frames over the exposure, as many as the image motion needs),
    ``line_delay_us`` (rolling shutter: row r at t + r * delay), ``time_offset_s`` (the
    camera-IMU offset timeshift_cam_imu: t_imu = t_cam + shift), ``frame_jitter_ms`` and
    ``frame_drop_rate`` (irregular and dropped frames), ``full_well_e`` and ``read_noise_e``
    (shot and read noise, electrons), ``gain_jitter`` (exposure/gain changes: std of the
    per-frame log-gain walk), ``jpeg_quality`` (0 = PNG). ``aliased``: every surface the same
    texture at the same offset and brightness (perceptual aliasing for loop closure's tests: the
    boxes look alike and a wall repeats every texture period).

    A rig (issue 45): ``cameras`` > 1 adds cam1, cam2, ... beside cam0, each ``baseline_m``
    further along cam0's x axis (right of it, looking the same way, EuRoC's 11 cm by default),
    with cam0's intrinsics and flaws, its frames at cam0's times (``rig_offset_ms`` later: camera
    k's k * rig_offset_ms, an unsynchronised rig on one clock) and its image ``rig_scale`` times
    cam0's in each direction (focal lengths and principal point with it: 0.5 gives a 376 x 240
    camera beside a 752 x 480 one), of the model ``rig_model`` if set (its intrinsics,
    distortion and resolution: a TUM-VI fisheye beside a EuRoC camera; None: cam0's); each sees
    cam0's features where it can (a stereo match: the
    same track id, its own pixel noise), written to camN/tracks.csv (or rendered to camN/data/)."""

    rate_hz: Optional[Positive] = None
    model: Literal["euroc", "tumvi", "pinhole", "ideal", "handheld"] = "euroc"
    pixel_noise: Optional[NonNegative] = None
    max_features: Count = 150
    min_depth: Positive = 0.2
    max_range: Optional[Positive] = None
    border_px: NonNegative = 2.0
    track_max_length: NonNegativeCount = 0
    dropout_prob: Fraction = 0.0
    outlier_rate: Fraction = 0.0
    outlier_step_px: NonNegative = 3.0
    gross_outlier_rate: Fraction = 0.0
    gross_outlier_px: NonNegative = 30.0
    occlusion: bool = True
    render: bool = False
    render_tracks: bool = False
    texture: Literal["natural", "noise", "checker"] = "natural"
    texture_dir: Optional[str] = None
    texel_m: Positive = 0.006
    supersample: Count = 1
    exposure_ms: NonNegative = 0.0
    blur_subframes: Count = 8
    line_delay_us: NonNegative = 0.0
    time_offset_s: float = 0.0
    frame_jitter_ms: NonNegative = 0.0
    frame_drop_rate: Annotated[float, within(0.0, 1.0, hi_open=True)] = 0.0
    full_well_e: NonNegative = 0.0
    read_noise_e: NonNegative = 0.0
    gain_jitter: NonNegative = 0.0
    jpeg_quality: Annotated[int, within(0, 100, why='0 = PNG, else the JPEG quality 1-100')] = 0
    aliased: bool = False
    cameras: Count = 1
    baseline_m: Positive = 0.11
    rig_offset_ms: NonNegative = 0.0
    rig_scale: Positive = 1.0
    rig_model: Optional[Literal["euroc", "tumvi", "pinhole", "handheld"]] = None


@dataclass(frozen=True)
class SeedRandomConfig(_Section):
    """Martinelli RR-7530 section 8.1: random acceleration (world frame, mean mu_a per axis,
    sigma_a) and angular speed (sigma_w) as drawn at 100 Hz, band-limited to knots at
    ``motion_rate_hz`` with the same spectral density (see scenarios.seed_random); initial
    velocity ``v0`` per axis; features uniform in a ``box_size`` cube in front of the camera,
    seen within ``range`` metres; a frame every 1/camera_rate_hz (0.3 s) with
    ``bearing_noise_deg`` of bearing noise."""

    mu_a: float = 0.3
    sigma_a: NonNegative = 1.0
    sigma_w_deg: NonNegative = 1.0
    v0: float = 0.3
    motion_rate_hz: Positive = 10.0
    box_size: Positive = 5.0
    range: Positive = 5.0
    n_landmarks: Count = 200
    camera_rate_hz: Positive = 1.0 / 0.3
    bearing_noise_deg: NonNegative = 1.0
    random_attitude: bool = True


@dataclass(frozen=True)
class CircleConfig(_Section):
    """The MSCKF paper's simulation (section 4.1): a circle of ``radius`` in a square room of
    ``room_size`` with ``n_landmarks`` features on the walls; speed [m/s]; the camera looks
    outwards; a small vertical oscillation and attitude wobble keep the motion exciting.
    An optional square pillar (``pillar_size`` > 0, centred at pillar_x, pillar_y) occludes."""

    radius: Positive = 3.0
    room_size: Positive = 12.0
    room_height: Positive = 5.0
    height: float = 1.5
    speed: Positive = 2.0
    vertical_amplitude: NonNegative = 0.3
    wobble_deg: NonNegative = 10.0
    n_landmarks: Count = 1000
    pillar_size: NonNegative = 0.0
    pillar_x: float = 4.5
    pillar_y: float = 0.0


@dataclass(frozen=True)
class ReplayConfig(_Section):
    """Replay of a real trajectory through a smooth spline. ``t0`` [s] from the start of the
    ground truth; ``knot_spacing`` [s] of the least-squares quintic spline (it smooths the
    motion-capture noise); landmarks on the walls, floor and ceiling of a room ``room_margin``
    metres around the trajectory, ``landmark_density`` per square metre. Rendered, the room
    also holds ``render_boxes`` boxes (furniture, pillars: depth for parallax) standing on the
    floor at least ``box_clearance`` metres from the trajectory. ``rest_s`` > 0: the vehicle
    stands at the first pose for that long, then eases into the trajectory over ``ramp_s``
    (a C2 time warp: speed and rate grow smoothly from zero), as a real sequence starts.
    ``loop``: a ``duration`` longer than the ground truth replays it forth and back (the
    vehicle slows to a stop over ``ramp_s`` at each end and turns back), for long recordings.
    ``slow_s`` > 0: the first ``slow_s`` seconds are played at ``slow_rate`` times the speed,
    rising to 1x over ``ramp_s`` (a weakly exciting start: accelerations scale by slow_rate^2)."""

    t0: NonNegative = 0.0
    rest_s: NonNegative = 0.0
    ramp_s: NonNegative = 2.0
    knot_spacing: Positive = 0.1
    degree: Annotated[int, within(3, 9, why='a spline of degree >= 3 has continuous acceleration')] = 5
    loop: bool = False
    room_margin: Positive = 2.5
    landmark_density: Positive = 4.0
    render_boxes: NonNegativeCount = 8
    box_clearance: NonNegative = 1.0
    slow_s: NonNegative = 0.0
    slow_rate: Annotated[float, within(0.01, 1.0, why='a time rate in (0, 1]: 1 is the motion as recorded')] = 0.3


@dataclass(frozen=True)
class SimConfig(_Section):
    """Everything the simulator needs; ``noise: false`` makes a noise-free dataset (no IMU
    noise or bias walk, no pixel noise, no outliers, no sensor flaws) with the nominal noise in
    sensor.yaml. A ``preset`` key where the config is read (YAML, ``--preset``, ``--set
    preset=...``, :func:`with_values`) expands to the values of SIM_PRESETS: 'clean' (the
    defaults) or 'realistic' (the flaws of a real global-shutter, hardware-synchronised camera
    and IMU, as EuRoC's); keys given beside it override them. The preset is not kept: the
    config (and a dataset's sim.yaml) holds the values it expanded to."""

    duration: Positive = 30.0
    noise: bool = True
    imu: ImuSimConfig = field(default_factory=ImuSimConfig)
    camera: CameraSimConfig = field(default_factory=CameraSimConfig)
    seed_random: SeedRandomConfig = field(default_factory=SeedRandomConfig)
    circle: CircleConfig = field(default_factory=CircleConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)


# The presets' values (dotted SimConfig keys). 'realistic': a global-shutter camera synchronised
# with its IMU (EuRoC's), with everything else a real one has: shot and read noise, exposure
# changes, motion blur over a 4 ms exposure, 1 ms frame jitter, 1% dropped frames, JPEG, and
# 2% IMU interval jitter. Rolling shutter, a clock offset and near-duplicate IMU stamps are
# the consumer devices' flaws: their own keys.
SIM_PRESETS = {
    "clean": {},
    "realistic": {"camera.render": True, "camera.full_well_e": 6000.0, "camera.read_noise_e": 8.0,
                  "camera.gain_jitter": 0.02, "camera.exposure_ms": 4.0, "camera.frame_jitter_ms": 1.0,
                  "camera.frame_drop_rate": 0.01, "camera.jpeg_quality": 92, "imu.rate_jitter": 0.02},
}


_PRESETS = {SimConfig: SIM_PRESETS}


# --- closed-form initialisation -------------------------------------------------------

@dataclass(frozen=True)
class InitConfig(_Section):
    """Closed-form initialisation (vigraph.init). Windows: ``frames`` camera frames taken every
    ``frame_step``-th frame; the sliding driver starts a window every ``stride`` frames; an
    ill-conditioned window is solved again with its frames every 2x .. (1 + ``grow_steps``)x
    ``frame_step`` (a longer span, the first that passes is taken; init.driver.solve_start).

    ``gravity_known`` (true: |g_B0| = the run's gravity magnitude is imposed, branches b/c;
    false: g_B0 is a free 3-vector, branch a; the magnitude itself is an argument of the
    initialiser, ``RunConfig.gravity`` in a run). ``pixel_noise`` [px] of the tracks sets the
    weights (1 / (sigma_angle * distance) per equation) and the covariance. Guards:
    ``min_accel_excitation`` [m/s^2] (RMS variation of the B0-frame specific force, 0.1 s
    averages), ``min_rotation_deg`` (below it b_a is held at its prior), ``max_gravity_sigma_deg``
    and ``max_depth_rel_sigma`` (weakly determined windows are refused), ``rank_tol``
    (relative eigenvalue of the scaled reduced system counted as zero: the structural zero
    of branch b sits at ~1e-8 from integration round-off, a weak real one at >= 1e-4),
    ``max_cheirality_violations`` (fraction of observations allowed behind the camera),
    ``max_residual`` (weighted RMS residual; ~1 when the noise model holds). Bias priors
    (mean, sigma) are the values (and uncertainty) of held biases and, with
    ``use_bias_priors``, regularise the estimated ones (a MAP estimate; off = the pure closed
    form, exact on noise-free data). ``refine: false`` returns the closed form itself (no
    Gauss-Newton on the gravity sphere, no gyro bias), as evaluated in RR-7530 section 8.
    ``linear_solver``: "lsq" the least-squares solution of the bearing equations (branches
    a/b/c); "ratio" the bias-free heteroscedastic total least squares of docs/closed_form.md
    ("Bias of the algebraic residual": a generalised eigenproblem, gravity free, its |g| the
    check; the re-weighting passes as for "lsq").
    Outliers (``robust``; init/robust.py, docs/closed_form.md): a solution leaving an
    observation beyond ``outlier_gate_sigma`` (or a feature beyond the ``gate_prob`` chi-square
    quantile), or a window failing no_fit / cheirality, is solved again from the inliers
    (within ``outlier_sigma``) of a RANSAC over subsets of ``ransac_features`` features
    (``ransac_min_iterations`` to ``ransac_iterations`` hypotheses, adaptive, and no new one
    after ``ransac_max_s`` seconds: a bound on a slow machine or a huge window).
    Starts at rest (``standstill``; init/static.py): when the first ``standstill_s`` seconds
    are at rest (the 0.1 s means of the accelerometer and gyroscope vary by at most
    ``standstill_accel`` m/s^2 and ``standstill_gyro`` rad/s, and the tracks move less than
    ``standstill_disparity_px``, given for a 752 px wide image and scaled with it), the state
    comes from the IMU at rest (zero velocity with sigma ``standstill_velocity_sigma`` m/s) at
    the first frame instead of the first closed-form window."""

    frames: Annotated[int, at_least(3, 'a window needs three frames at least (RR-7530, Theorem 1)')] = 10
    frame_step: Count = 4
    stride: Count = 10
    grow_steps: NonNegativeCount = 2
    min_track_length: Annotated[int, at_least(2, 'a track seen once constrains nothing')] = 3
    max_features: Count = 100
    gravity_known: bool = True
    estimate_accel_bias: bool = True
    estimate_gyro_bias: bool = True
    accel_bias_prior: Vector3 = (0.0, 0.0, 0.0)
    gyro_bias_prior: Vector3 = (0.0, 0.0, 0.0)
    accel_bias_prior_sigma: Positive = 0.2
    gyro_bias_prior_sigma: Positive = 0.1
    use_bias_priors: bool = True
    pixel_noise: Positive = 1.0
    min_accel_excitation: NonNegative = 0.1
    min_rotation_deg: NonNegative = 5.0
    max_gravity_sigma_deg: Positive = 3.0
    max_depth_rel_sigma: Positive = 0.5
    max_residual: Positive = 3.0
    rank_tol: Probability = 1e-6
    max_cheirality_violations: Fraction = 0.02
    max_iterations: NonNegativeCount = 10
    weight_by_distance: bool = True
    reweight_passes: NonNegativeCount = 3
    linear_solver: Literal["lsq", "ratio"] = "lsq"
    refine: bool = True
    standstill: bool = True
    standstill_s: Positive = 1.0
    standstill_accel: Positive = 0.3
    standstill_gyro: Positive = 0.02
    standstill_disparity_px: Positive = 2.0
    standstill_velocity_sigma: Positive = 0.01
    robust: bool = True
    outlier_gate_sigma: Positive = 6.0
    gate_prob: Probability = 0.999
    outlier_sigma: Positive = 4.0
    ransac_features: Annotated[int, at_least(2)] = 5
    ransac_iterations: Count = 100
    ransac_min_iterations: Count = 5
    ransac_max_s: Positive = 2.0

    def _check(self):
        if self.ransac_min_iterations > self.ransac_iterations:
            return (f"ransac_min_iterations ({self.ransac_min_iterations}) is more than ransac_iterations "
                    f"({self.ransac_iterations})")
        return None


# --- back-ends and the run ---------------------------------------------------------------

@dataclass(frozen=True)
class SmootherConfig(_Section):
    """GTSAM smoother (vigraph.backends.smoother). ``mode``: isam2 | fixed-lag | batch.
    Keyframes: ``keyframe`` 'every' (each frame), 'time' (at least ``keyframe_interval_s``
    apart) or 'parallax' (median track motion >= ``keyframe_parallax_px`` px since the last
    keyframe, or ``keyframe_interval_s`` at the latest). ``pixel_noise`` [px] of the
    projection factors; smart-factor settings: ``landmark_distance_threshold`` [m],
    ``outlier_threshold`` [px] (dynamic outlier rejection while the estimate converges: a
    factor any of whose reprojection errors exceeds it contributes nothing; iSAM2's final estimate
    gates at the 99.9% bound of the stated noise: docs/smoother.md "iSAM2's final estimate"),
    ``rank_tolerance``.
    ``min_observations``: keyframes a track needs before its factor enters the graph;
    ``max_factor_keyframes``: a longer track continues in a new smart factor (overlapping by one
    keyframe), which bounds the size of the dense Schur blocks and of the cliques (0 = never).
    ``lag_s``: the fixed-lag window; ``fixed_lag_relinearize_skip``: its relinearisation is
    considered every this many updates (iSAM2's ``relinearize_skip``; 1: every update, since a
    keyframe's factors are marginalised at their linearisation point: at 10 the real hand-held
    slice's fixed-lag diverged to a 14 m path and failed, docs/smoother.md "Fixed-lag's
    linearisation"). ``integration_sigma``: GTSAM's integration covariance
    (sigma per sqrt(s)), added to the preintegrated position's. 1e-4 (1e-9 m^2 over a 0.1 s
    keyframe interval, beside the EuRoC accelerometer's 1.3e-9): at 3e-4 iSAM2 had no restart
    on 5 minutes of the circle at 1 px (one at 1e-4), but on the real hand-held slice it fell
    into 77 restarts and a 67 m path (3.87 m at 1e-4): the cascade was the bias random walk's
    stiffness, now floored (docs/smoother.md "Bias random-walk floor"); 4 restarts remain there
    at 3e-4 (docs/long_recording.md). ``isam2_iterations``: extra iSAM2 updates per keyframe.
    ``isam2_final_iterations``: at the end, up to this many Gauss-Newton steps with every factor
    relinearised, the tracks then gated at the solution and the steps repeated without the
    outliers (0 = none of it; docs/smoother.md "iSAM2's final estimate").
    ``isam2_horizon_s``: iSAM2 marginalises the keyframes older than this [s] (every 30 s of
    data; their estimates and covariances final from then on), so that a long recording's
    memory and update time stop growing (0 = never; docs/long_recording.md "iSAM2's horizon").
    ``batch_max_iterations``: Levenberg-Marquardt iterations of the batch solve;
    ``batch_keyframe``: the batch's keyframe policy (default 'every': an offline solve uses
    every frame; its warm start keeps ``keyframe``); ``batch_warm_start``: the incremental run
    that gives the solve its start, 'fixed-lag' (flat memory, docs/long_recording.md) or
    'isam2' (its memory grows with the sequence); ``batch_landmarks``:
    'explicit' (every track one landmark variable with projection factors: the bundle
    adjustment, default; its covariances from smart factors of ``batch_max_factor_keyframes``
    keyframes at the solution) or 'smart' (smart factors of that length, whose degeneracy
    switches stopped Levenberg-Marquardt after one step; docs/smoother.md "Batch"); ``batch_loss``:
    the explicit landmarks' projections 'huber' (quadratic inside the 99.9% inlier bound of
    ``pixel_noise``, linear beyond: a mis-tracked observation does not carry the solution) or
    'none' (least squares, the batch before).
    ``batch_segment_s``: a sequence of four segments or more of this many seconds is solved by
    segments (in parallel and joined exactly, its covariances by segment, in the memory of a
    few segments: backends/smoother/segments.py, docs/long_recording.md "Split batch"; a
    shorter one, or 0, as one graph by GTSAM's Levenberg-Marquardt); on ``batch_workers`` local
    processes (0 = one per core) or the Dask scheduler at ``batch_dask`` (an address).
    ``covariances``: marginal covariances of the final states into states.csv.
    ``zupt``: at rest between keyframes (the IMU reads rest and the tracks move less than
    ``zupt_disparity_px``; vigraph.standstill) a zero-velocity factor of ``zupt_sigma`` m/s,
    as the filters have: without parallax the features leave the IMU alone, and after a long
    standstill iSAM2 met an indeterminate system on rendered MH_03 (docs/images_e2e.md).
    ``use_init_priors``: false replaces the closed-form seed by a naive one (identity rotation,
    zero velocity and biases, loose priors: backends.seed.naive_seed), to measure what the
    seeding buys (GTSAM's ImuFactor examples put their prior on the TRUE first state, which a
    real run does not have)."""

    mode: Literal["isam2", "fixed-lag", "batch"] = "isam2"
    keyframe: Literal["every", "time", "parallax"] = "time"
    keyframe_interval_s: Positive = 0.1
    keyframe_parallax_px: Positive = 10.0
    pixel_noise: Positive = 1.0
    landmark_distance_threshold: Positive = 50.0
    outlier_threshold: Positive = 10.0
    rank_tolerance: Positive = 1.0
    min_observations: Annotated[int, at_least(2, 'a landmark needs two keyframes to be triangulated')] = 3
    max_factor_keyframes: Annotated[int, Range(lo=0, why='0 = never split; else >= 2')] = 15
    batch_max_factor_keyframes: Annotated[int, Range(lo=0, why='0 = never split; else >= 2')] = 60
    batch_landmarks: Literal["explicit", "smart"] = "explicit"
    batch_loss: Literal["huber", "none"] = "huber"
    batch_keyframe: Literal["every", "time", "parallax"] = "every"
    batch_warm_start: Literal["fixed-lag", "isam2"] = "fixed-lag"
    batch_segment_s: NonNegative = 30.0
    batch_workers: NonNegativeCount = 0
    batch_dask: Optional[str] = None
    lag_s: Positive = 3.0
    fixed_lag_relinearize_skip: Count = 1
    integration_sigma: Positive = 1e-4
    imu_substeps: Count = 2
    isam2_iterations: NonNegativeCount = 0
    isam2_final_iterations: NonNegativeCount = 10
    isam2_horizon_s: NonNegative = 120.0
    relinearize_threshold: Positive = 0.01
    relinearize_skip: Count = 10
    rolling_shutter_relinearize_skip: Count = 1
    batch_max_iterations: Count = 50
    covariances: bool = True
    use_init_priors: bool = True
    zupt: bool = True
    zupt_disparity_px: Positive = 1.5
    zupt_sigma: Positive = 0.01

    def _check(self):
        for name in ("max_factor_keyframes", "batch_max_factor_keyframes"):
            if getattr(self, name) == 1:
                return f"{name}: 1 keyframe cannot hold a projection factor (0 = never split; else >= 2)"
        return None


@dataclass(frozen=True)
class MsckfConfig(_Section):
    """The MSCKF (vigraph.backends.msckf): ``n_max`` clones, ``pixel_noise`` [px],
    ``min_track_length``, the per-feature chi-square gate probability, first-estimates
    Jacobians (``fej``: in the propagation; with ``fej_measurement`` in the measurement
    Jacobians too, the residual at the current estimate as in OpenVINS; both off by default,
    docs/msckf_consistency.md), triangulated features beyond ``max_range`` [m] rejected, at most
    ``max_features_per_update`` tracks per update (the longest; 0 = all), a zero-velocity update
    (``zupt``, sigma ``zupt_sigma`` m/s) when the tracks move less than ``zupt_disparity_px``
    between frames and the IMU reads rest, and ``no_reuse``: a track used at a clone removal
    is not used again. With the run's ``camera.estimate_time_offset`` the camera-IMU time
    offset that remains after the initialisation's estimate is a state (prior sigma
    ``time_offset_sigma`` [s]). ``max_slam``: up to this many long tracks (seen by at least
    ``slam_min_track`` clones when a clone removal would use them, their position's largest
    sigma from the track below ``slam_max_rel_sigma`` of their distance) kept in the state as
    SLAM features, the hybrid filter of docs/hybrid_msckf.md (default 20, what measured best;
    0 = the pure MSCKF; graph-msckf with the msckf factors holds them as landmark variables of
    its window). ``slam_drift_px``: a SLAM feature's track drifts by this many pixels (1
    sigma) per frame, a random walk of the landmark (process noise of slam_drift_px x its
    distance / f metres per frame; 0 = a fixed landmark; docs/hybrid_msckf.md "The tracks'
    drift"). ``extrinsics_two_pass``: with the run's ``camera.estimate_extrinsics``, a first
    pass estimates the extrinsics over the whole recording and the run proper starts from them,
    held as a considered (Schmidt) state with the first pass's covariance (false: one pass from
    the given calibration; docs/camera_model.md "Extrinsics in two passes")."""

    n_max: Annotated[int, at_least(2, 'a feature needs two clones')] = 30
    pixel_noise: Positive = 1.0
    min_track_length: Annotated[int, at_least(2)] = 3
    chi2_prob: Annotated[float, within(0.0, 1.0, lo_open=True)] = 0.95
    fej: bool = False
    fej_measurement: bool = False
    max_slam: NonNegativeCount = 20
    slam_min_track: Annotated[int, at_least(2)] = 10
    slam_max_rel_sigma: Positive = 0.1
    slam_drift_px: NonNegative = 0.05
    max_range: Positive = 60.0
    max_features_per_update: NonNegativeCount = 60
    zupt: bool = True
    zupt_disparity_px: Positive = 1.5
    zupt_sigma: Positive = 0.01
    no_reuse: bool = False
    time_offset_sigma: Positive = 0.005
    extrinsics_two_pass: bool = True


@dataclass(frozen=True)
class GraphMsckfConfig(_Section):
    """The smoother's graph used as a filter (``backend: graph-msckf``,
    vigraph.backends.graph_msckf): linear factors, landmarks and old states
    marginalised, nothing relinearised. ``factors``: 'smoother' (the smoother's keyframes,
    priors, CombinedImuFactor and smart projection factors, settings from ``smoother``) or
    'msckf' (the MSCKF's propagation and measurement models on every frame with its triggers,
    settings from ``msckf``: the information form of the EKF). ``window``: keyframe poses kept in
    'smoother' mode (the oldest is marginalised, after its tracks are used, when exceeded).
    ``zupt``: at rest (the MSCKF's test: tracks moving less than ``zupt_disparity_px`` between
    keyframes, the IMU reading rest) a zero-velocity factor (sigma ``zupt_sigma`` m/s) - a filter
    without it drifts on the IMU alone while the vehicle stands, as the MSCKF did."""

    factors: Literal["smoother", "msckf"] = "smoother"
    window: Annotated[int, at_least(2)] = 30
    zupt: bool = True
    zupt_disparity_px: Positive = 1.5
    zupt_sigma: Positive = 0.01


def _backend_names() -> tuple[str, ...]:
    from .backends import backend_names  # the registry (light: no back-end is loaded)
    return backend_names()


# --- frontend ----------------------------------------------------------------------------

@dataclass(frozen=True)
class KltConfig(_Section):
    """The KLT tracker (vigraph.frontends.klt): at most ``max_features`` tracks, detected in a
    ``grid_rows`` x ``grid_cols`` grid at least ``min_distance_px`` apart (Shi-Tomasi
    ``quality_level``, ``border_px`` from the edge); pyramidal Lucas-Kanade with a
    ``win_size`` window over ``pyramid_levels`` levels, a forward-backward check of
    ``fb_threshold_px`` plus ``fb_motion_ratio`` of the track's motion in the frame,
    essential-matrix RANSAC at ``ransac_threshold_px``; tracks end after ``max_track_length``
    frames; ``clahe`` equalises exposure; ``gyro_prediction`` predicts each feature from the
    integrated gyro; new corners are detected when fewer than ``detect_below`` x
    ``max_features`` tracks remain (the response map costs as much for one corner as for a
    hundred). Pixel sizes are for a 752-pixel-wide image and scale with the image (the
    window, distances, thresholds; one pyramid level more per doubling). ``stream``: `vigraph
    run` tracks in a process of its own while it initialises and estimates (on Linux with two
    cores or more; the same tracks and results, vigraph.frontends.track_stream); off: tracking
    first, then the rest."""

    max_features: Annotated[int, at_least(1, 'at least one feature per frame')] = 150
    detect_below: Annotated[float, within(0.0, 1.0, lo_open=True)] = 0.9
    grid_rows: Count = 4
    grid_cols: Count = 5
    min_distance_px: Positive = 15.0
    quality_level: Probability = 0.005
    win_size: Annotated[int, at_least(3, 'the Lucas-Kanade window in pixels')] = 15
    pyramid_levels: NonNegativeCount = 3
    fb_threshold_px: Positive = 0.5
    fb_motion_ratio: NonNegative = 0.02
    ransac_threshold_px: Positive = 1.0
    max_track_length: Annotated[int, at_least(2)] = 200
    clahe: bool = False
    border_px: NonNegativeCount = 8
    gyro_prediction: bool = True
    stream: bool = True


@dataclass(frozen=True)
class CameraRunConfig(_Section):
    """The camera's clock: ``time_offset_s`` the camera-IMU offset timeshift_cam_imu [s]
    (Kalibr's sign: t_imu = t_cam + shift; None = the calibration file's, else 0), applied to
    every frame time before anything else; ``estimate_time_offset``: estimate what remains of
    it - the initialisation searches +-``time_offset_search_s`` around it on the closed form's
    residual, the MSCKF keeps it in its state (Li & Mourikis 2014), the smoothers in their
    graph (smoother/calibration.py, docs/camera_model.md); graph-msckf preintegrates at an MSCKF
    pass's estimate on top of the initialisation's (vigraph.pipeline.refine_time_offset;
    docs/time_offset.md). None (the default, auto): a run
    estimates it unless ``time_offset_s`` fixes the offset - a user's recording is rarely
    synchronised in hardware, and a wrong clock costs a filter 100x its error silently.
    ``max_gap_s``: frames missing up to this long [s] are bridged by the IMU alone (no vision
    there); a longer stretch ends a segment of the run, which initialises again after it (the IMU
    alone drifts: 10 s of it cost every back-end 5-40x its ATE, docs/faults.md).
    ``readout_s``: the rolling shutter's readout, first row to last [s] (None = the calibration's
    ``line_delay`` times height - 1, else 0: a global shutter); every back-end measures each
    observation at its row's time (vigraph.rolling_shutter, docs/camera_model.md).
    ``estimate_extrinsics``: the camera-IMU extrinsics T_B_C estimated online, as OpenVINS does:
    in the MSCKF's state and as a variable of the smoothers' graph, with a prior of
    ``extrinsics_sigma_deg`` / ``extrinsics_sigma_m`` per axis around the calibration's
    (summary.json backend_stats.extrinsics, or .calibration for the smoothers); observable under
    rotation about two or more axes (docs/camera_model.md). ``extrinsics_warmup_s``: the seed
    is solved again with the extrinsics an MSCKF pass over that much of the data found (a seed
    solved with extrinsics 1 deg off has its velocity several sigmas off, and no back-end
    recovers from that consistently; summary.json ``extrinsics_warmup``); 0: no pass, the seed
    widened by its sensitivity to the extrinsics instead. ``estimate_intrinsics``: every
    camera's fx, fy, cx, cy and distortion coefficients in the MSCKF's state (OpenVINS's
    calib_cam_intrinsics; docs/camera_model.md "Intrinsics online"), with prior sigmas
    ``intrinsics_sigma_px`` (fx, fy, cx, cy) and ``distortion_sigma`` (each coefficient);
    summary.json estimated_calibration.<camera>.intrinsics. ``estimate_readout``: every
    rolling-shutter camera's readout in the MSCKF's state (prior sigma ``readout_sigma_ms``;
    .<camera>.readout_s). Either runs MSCKF passes before the run, whose estimate every back-end
    then takes (docs/camera_model.md)."""

    time_offset_s: Optional[float] = None
    readout_s: Optional[NonNegative] = None
    estimate_extrinsics: bool = False
    extrinsics_sigma_deg: Positive = 1.0
    extrinsics_sigma_m: Positive = 0.02
    extrinsics_warmup_s: NonNegative = 5.0
    estimate_time_offset: Optional[bool] = None
    time_offset_search_s: Annotated[float, within(0.0, 1.0, lo_open=True)] = 0.05
    max_gap_s: Positive = 3.0
    estimate_intrinsics: bool = False
    intrinsics_sigma_px: Positive = 5.0
    distortion_sigma: Positive = 0.02
    estimate_readout: bool = False
    readout_sigma_ms: Positive = 10.0

    @property
    def extrinsics_sigmas(self) -> tuple[float, float]:
        """The extrinsics' prior sigmas per axis: (rotation [rad], translation [m])."""
        return float(np.radians(self.extrinsics_sigma_deg)), float(self.extrinsics_sigma_m)


@dataclass(frozen=True)
class ImuRunConfig(_Section):
    """The IMU noise a run uses (vigraph.imu_noise, docs/imu_noise.md): ``noise`` 'auto' (the
    default, per density: the measured value when a white measurement is 10x or more away from
    the stated one, or the stated one is 10x or more below a lower bound; the largest a real IMU
    has for a stated value beyond it; else the stated value), 'stated' (the calibration's) or
    'estimated' (the white-noise densities measured from the readings; the random walks stated). A density 5x or more from
    its measurement is warned about whatever the mode, and summary.json imu_noise gives both.
    ``check_units``: refuse densities that are per-sample sigmas (both sqrt(rate) x the measured
    ones, imu_noise.sigma_as_density_error); off for values inflated that much on purpose.
    ``max_gap_s``: an IMU gap (or clipped stretch) up to this long [s] that the camera's frames
    cover is bridged - its readings filled in with the uncertainty of what nobody measured,
    vision carrying the estimate across (vigraph/imu_gaps.py); a longer one, or one the frames do
    not cover, ends a segment of the run, which initialises again after it (docs/faults.md)."""

    noise: Literal["stated", "estimated", "auto"] = "auto"
    check_units: bool = True
    max_gap_s: Positive = 3.0


@dataclass(frozen=True)
class VizConfig(_Section):
    """What ``--viz`` logs to Rerun (vigraph.viz.rerun_log): every ``image_every``-th frame's
    image, JPEG-compressed at ``jpeg_quality`` (0 = uncompressed; 752x480 grey: ~40 KB a frame
    at 75 against 360 KB raw); ``live``: also log each state as the back-end estimates it (on
    for ``--viz rerun``; in a file it shows how the estimate came about before smoothing)."""

    image_every: Count = 1
    jpeg_quality: Annotated[int, within(0, 100, why='0 = raw, else the JPEG quality 1-100')] = 75
    live: bool = False


@dataclass(frozen=True)
class LoopsConfig(_Section):
    """Loop closure (vigraph.loops, docs/loop_closure.md): after the back-end, a place keyframe
    every ``every_s`` described by upright ORB at its tracked features, a vocabulary of
    ``vocabulary_words`` words learnt from the recording, each place's ``candidates_per_query``
    best earlier places (more than ``exclude_recent_s`` back) whose normalised score reaches
    ``min_score`` kept when a neighbouring place has a candidate within ``consistency_s``;
    verified by descriptor matches (Lowe's ``ratio``), a fundamental-matrix RANSAC and a PnP
    RANSAC at ``ransac_px`` against the match's landmarks, accepted with ``min_inliers`` inliers,
    the pose's sigmas within ``max_rotation_sigma_deg`` and ``max_translation_sigma_m`` (a
    quarter of 0.5 deg and 5 cm: the PnP pose's error was measured at up to 3.7 of its sigmas,
    its covariance leaving out the landmarks' error; docs/loop_closure.md) and a correction
    within ``max_drift_pct`` of the path between the visits in position and
    ``max_drift_deg_per_m`` of it (plus 1 deg) in rotation (an aliased place implies metres or
    tens of degrees). The batch solves again on the re-identified tracks as one graph (for
    runs up to ``batch_whole_max_s``: its memory grows with the run; a longer batch takes the
    pose graph) on a keyframe every ``batch_keyframe_interval_s`` (the frames between them
    predicted by the IMU, as the smoothers' are; 0 = the odometry batch's keyframes, every
    frame by default: on the 3-minute rendered circle 0.2 s took the solve from 295 s to 13 s,
    the ATE the same 2.1 mm), iSAM2 again with each loop's relative pose
    as a factor from its query on; ``pose_graph``: the other back-ends' estimates (the filters, fixed-lag) through a pose
    graph with the loops' relative poses (off: their loops are found and written, the estimate
    kept; on a 3-minute rendered circle it took the MSCKF from 0.099 to 0.009 m, on a 12 s one
    it cost 1.13x). On by default for every back-end; a dataset without images finds none
    (summary.json ``loops.none_because``). ``inject_wrong``: for robustness tests, this share
    of the candidates again as wrong ones (each query with a random earlier place, a fixed
    seed) before verification. ``enabled``: off gives the run without it, bit for bit."""

    enabled: bool = True
    every_s: Positive = 0.5
    exclude_recent_s: Positive = 10.0
    vocabulary_words: Annotated[int, at_least(16, 'words in the vocabulary')] = 500
    min_score: Annotated[float, within(0.0, 1.0, lo_open=True)] = 0.3
    candidates_per_query: Count = 3
    consistency_s: Positive = 2.0
    ratio: Annotated[float, within(0.0, 1.0, lo_open=True)] = 0.8
    ransac_px: Positive = 2.0
    min_inliers: Annotated[int, at_least(8, 'inliers: a fundamental matrix needs 8')] = 25
    max_rotation_sigma_deg: Positive = 0.125
    max_translation_sigma_m: Positive = 0.0125
    max_drift_pct: Positive = 5.0
    max_drift_deg_per_m: Positive = 0.1
    pose_graph: bool = True
    batch_whole_max_s: Positive = 600.0
    batch_keyframe_interval_s: NonNegative = 0.2
    inject_wrong: Fraction = 0.0


@dataclass(frozen=True)
class RunConfig(_Section):
    """One run of the pipeline: ``backend`` (a registered back-end: smoother, msckf,
    graph-msckf, imu-only, ...); the time range [t0, t0 + duration] (seconds from the
    dataset's start; duration 0 = to the end); ``init_search_s``: how long (of the data) to look
    for a window that initialises, ``init_search_wall_s`` how long to work at it; ``gravity`` [m/s^2]: |g| of the world (z up), used by the
    initialisation and every back-end; ``calib`` / ``imu_calib``: a Kalibr camchain.yaml / imu.yaml
    (or ASL sensor.yaml files) over the dataset's own, value by value (vigraph.io.calibration);
    ``image_topic`` / ``imu_topic`` / ``gt_topic``: the topics
    of a ROS bag to read (None = found from the bag's message types); ``cameras``: which of the
    recording's cameras the run uses (cam0, cam1, ...: an ASL folder's mav0/camN, a camchain's
    section camN; a bag's camera other than cam0 takes the camchain's rostopic or
    ``image_topic``): the first is the run's (its clock, frames and initialisation), the others
    join it as a rig (vigraph/rig.py: their tracks.csv or their images). Empty (the default):
    every camera the recording has, cam0 first (a folder's mav0/camN with a data.csv; a bag's
    camchain sections), a camera that cannot join the rig left out with a warning; ``[cam0]``
    the monocular run. One section per
    stage: ``camera`` (its clock), ``imu`` (the noise used), ``klt`` (the image tracker, when the dataset has no
    tracks.csv), ``init``, one per back-end, ``loops`` (loop closure) and ``viz`` (what ``--viz`` logs)."""

    backend: str = field(default="smoother", metadata={"choices": _backend_names})
    t0: Annotated[float, at_least(0.0, 'seconds from the start of the dataset')] = 0.0
    duration: Annotated[float, at_least(0.0, 'seconds to process; 0 = to the end')] = 0.0
    init_search_s: Positive = 30.0
    init_search_wall_s: Positive = 120.0
    gravity: Gravity = STANDARD_GRAVITY
    calib: Optional[str] = None
    imu_calib: Optional[str] = None
    image_topic: Optional[str] = None
    imu_topic: Optional[str] = None
    gt_topic: Optional[str] = None
    cameras: tuple[str, ...] = ()
    camera: CameraRunConfig = field(default_factory=CameraRunConfig)
    imu: ImuRunConfig = field(default_factory=ImuRunConfig)
    klt: KltConfig = field(default_factory=KltConfig)
    init: InitConfig = field(default_factory=InitConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    msckf: MsckfConfig = field(default_factory=MsckfConfig)
    graph_msckf: GraphMsckfConfig = field(default_factory=GraphMsckfConfig)
    loops: LoopsConfig = field(default_factory=LoopsConfig)
    viz: VizConfig = field(default_factory=VizConfig)

    @property
    def first_camera(self) -> str:
        """The run's camera (its clock, frames and initialisation): the first of ``cameras``."""
        return self.cameras[0] if self.cameras else "cam0"

    @property
    def every_camera(self) -> bool:
        """``cameras`` left empty: every camera the recording has joins the rig."""
        return not self.cameras

    def _check(self) -> str | None:
        bad = [c for c in self.cameras if not re.fullmatch(r"cam[0-9]+", c)]
        if bad:
            return f"cameras: {bad[0]!r} is not a camera's name (cam0, cam1, ...)"
        if len(set(self.cameras)) < len(self.cameras):
            return f"cameras: {', '.join(self.cameras)} names a camera twice"
        if len(self.cameras) > 1 and self.backend == "imu-only":
            return (f"cameras: a rig of {len(self.cameras)} ({', '.join(self.cameras)}) with --backend imu-only, "
                    f"which uses no camera: name one")
        return None


# --- generic dataclass <-> dict ---------------------------------------------------------

def to_dict(cfg: Any) -> dict:
    """Plain dict (YAML-ready: tuples become lists) of a config dataclass."""
    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x
    return plain(dataclasses.asdict(cfg))


def _coerce(value: Any, tp: Any, where: str, f: dataclasses.Field | None = None) -> Any:
    """``value`` (from YAML) as type ``tp``, or a ConfigError naming ``where``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Annotated:  # a number with its range (checked by from_dict)
        return _coerce(value, args[0], where, f)
    if origin is typing.Union:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where)
    if origin is Literal:
        _check_choice(value, args, where)
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(tp, value, where)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-5 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        if f is not None:
            _check_choice(value, _allowed(f, tp), where)
        return value
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:  # any length
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            value = [value]  # --set cameras=cam1
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(v, args[0], where) for v in value)
    if origin is tuple:
        n = len(args)
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ConfigError(f"{where}: expected a list of {n} numbers, got {value!r}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    return value


def _nest(flat: dict) -> dict:
    out: dict = {}
    for key, v in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _with_preset(cls, data: dict) -> dict:
    """``data`` (without its ``preset`` key) over the values of that preset (for classes that
    have presets)."""
    presets = _PRESETS.get(cls)
    if not presets or "preset" not in data:
        return data
    _check_choice(data["preset"], tuple(presets), "preset")
    rest = {k: v for k, v in data.items() if k != "preset"}
    return _merge(_nest(presets[data["preset"]]), rest)


def from_dict(cls, data: dict, where: str = "") -> Any:
    """Build config dataclass ``cls`` from a (partial) dict; unknown keys and values outside a
    field's allowed set raise ConfigError naming the dotted key. A ``preset`` (SimConfig)
    supplies the values the dict does not give."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping")
    data = _with_preset(cls, data)
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(repr((where + '.' if where else '') + str(k)) for k in unknown)}"
                          f" (known: {', '.join(sorted(fields))})")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k, fields[k]) for k, v in data.items()}
    for k, v in kwargs.items():
        why = _range_error(v, hints[k])
        if why:
            raise ConfigError(f"{where}.{k}: {why}" if where else f"{k}: {why}")
    try:
        return cls(**kwargs)
    except ConfigError as e:  # a check across fields: name the section as the file does
        raise ConfigError(str(e).replace(f"{cls.__name__}: ", f"{where}: " if where else "", 1)) from None


def with_values(cfg: Any, values: dict[str, Any]) -> Any:
    """A copy of ``cfg`` with dotted keys set, e.g. ``{"init.pixel_noise": 0.5}``; every value
    is coerced and checked as if read from YAML. Setting ``preset`` applies the preset's values
    first (the other keys given override them)."""
    data = to_dict(cfg)
    if "preset" in values and _PRESETS.get(type(cfg)):
        presets = _PRESETS[type(cfg)]
        _check_choice(values["preset"], tuple(presets), "preset")
        values = {**presets[values["preset"]], **{k: v for k, v in values.items() if k != "preset"}}
    for key, value in values.items():
        node = data
        parts = key.strip().split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"unknown key {key!r}")
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"unknown key {key!r} (known here: {', '.join(sorted(node))})")
        node[parts[-1]] = value
    return from_dict(type(cfg), data)


def apply_overrides(cfg: Any, overrides: list[str]) -> Any:
    """Apply ``key.sub=value`` strings (values parsed as YAML scalars) to a config: a new
    object is returned."""
    values = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        values[key.strip()] = value
    return with_values(cfg, values)


def load_yaml_config(cls, path: str | Path) -> Any:
    """Read a config dataclass from YAML (missing keys keep their defaults)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        line, problem = yaml_problem(e)
        raise ConfigError(f"{path}:{line}: invalid YAML: {problem}" if line else f"{path}: invalid YAML: {problem}") from None
    try:
        return from_dict(cls, data or {})
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def dump_yaml(cfg: Any) -> str:
    """The YAML text of a config (``load_yaml_config`` reads it back to an equal object)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
