"""The simulator's scenarios: a motion, a world of landmarks and a camera.

- ``seed-random``: Martinelli RR-7530 section 8.1 Monte Carlo motion.
- ``msckf-circle``: Mourikis & Roumeliotis ICRA 2007 section 4.1 (a circle in a room).
- ``replay:<file>``: a real ground-truth trajectory (EuRoC csv/TUM/ASL folder) through a
  smoothing spline, with landmarks on the walls of a room around it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from ...config import SimConfig
from ...errors import ConfigError, DatasetError
from ...geometry import so3_exp
from ...types import CameraModel
from .calibrations import camera_model
from .motion import SplineMotion, rotations_to_quats
from .world import World, sample_on_box

# Synthetic scenarios start at this epoch (2020-09-13T12:26:40Z), as real logs would.
SYNTHETIC_T0_NS = 1_600_000_000_000_000_000
# Extra motion before/after the simulated interval so spline ends do not shape the data [s].
# Sampling of a warped (rest-first) trajectory before it is interpolated again [s].
REST_SAMPLE_S = 0.01
MOTION_MARGIN_S = 1.0
# Martinelli's draws are made at 100 Hz; the band-limited process keeps their spectral density.
PAPER_DRAW_RATE_HZ = 100.0
SCENARIOS = ("seed-random", "msckf-circle", "replay:<ground-truth file>")


@dataclass(frozen=True, eq=False)
class Scenario:
    """A scenario to simulate: its name, the body motion, the world of landmarks, the camera model,
    the pixel noise [px] and maximum range [m] of the tracks, the start time [ns], the duration
    [s] and notes for the user."""
    name: str
    motion: SplineMotion
    world: World
    camera: CameraModel
    pixel_noise: float
    max_range: float
    t_start_ns: int
    duration: float
    notes: tuple = field(default_factory=tuple)


def _camera(cfg: SimConfig, default_model: str, default_rate: float) -> CameraModel:
    return camera_model(cfg.camera.model or default_model, cfg.camera.rate_hz or default_rate)


def _sampled_motion(t0_ns: int, t: np.ndarray, p: np.ndarray, R: np.ndarray) -> SplineMotion:
    return SplineMotion.interpolate(t0_ns, t, p, rotations_to_quats(R), degree=5)


def _white_bspline(rng, t_lo: float, t_hi: float, rate_hz: float, mean: float,
                   psd_sigma: float, psd_rate_hz: float, antiderivatives: int) -> BSpline:
    """A smooth random vector process: a cubic B-spline with knots at ``rate_hz`` whose
    control points are Gaussian, scaled so that its low-frequency power spectral density equals
    that of N(mean, psd_sigma^2) drawn at ``psd_rate_hz`` (sigma_c = sigma sqrt(rate/psd_rate);
    a B-spline of unit-sum basis functions has low-frequency PSD sigma_c^2 / rate); then
    integrated ``antiderivatives`` times (each integral is 0 at the first knot)."""
    dt = 1.0 / rate_hz
    n_int = int(np.ceil((t_hi - t_lo) / dt))
    knots = t_lo + dt * np.arange(-3, n_int + 4)
    sigma_c = psd_sigma * np.sqrt(rate_hz / psd_rate_hz)
    c = rng.normal(mean, sigma_c, (len(knots) - 4, 3))
    spline = BSpline(knots, c, 3)
    return spline.antiderivative(antiderivatives) if antiderivatives else spline


def _add_linear(spline: BSpline, offset: np.ndarray, slope: np.ndarray, t_ref: float) -> BSpline:
    """spline(t) + offset + slope (t - t_ref), exactly (a linear function's B-spline
    coefficients are its values at the Greville abscissae)."""
    k = spline.k
    n = len(spline.t) - k - 1  # scipy may carry unused trailing coefficients
    g = np.array([spline.t[i + 1:i + k + 1].mean() for i in range(n)])
    c = spline.c[:n] + offset + np.outer(g - t_ref, slope)
    return BSpline(spline.t, c, k)


def seed_random(cfg: SimConfig, rng: np.random.Generator) -> Scenario:
    """Martinelli RR-7530 section 8.1: random linear acceleration (world frame, mean mu_a per
    axis, sigma_a) and angular speed (body, sigma_w) "at 100 Hz", initial velocity v0 per axis.

    White draws at 100 Hz cannot be sampled faithfully by a 200 Hz IMU (their power reaches the
    IMU's Nyquist band), so the processes are band-limited: cubic B-splines with knots at
    ``motion_rate_hz`` (10 Hz) with the SAME low-frequency power spectral density as the
    paper's 100 Hz draws (which is what shapes the trajectory over a window of seconds).
    Position is the exact double integral (a quintic B-spline) from p = 0, v = v0 at t = 0;
    orientation is R0 Exp(phi(t)) with phi the integral of the angular-speed process.
    """
    sc = cfg.seed_random
    t_lo, t_hi = -MOTION_MARGIN_S, cfg.duration + MOTION_MARGIN_S
    acc = _white_bspline(rng, t_lo, t_hi, sc.motion_rate_hz, sc.mu_a, sc.sigma_a,
                         PAPER_DRAW_RATE_HZ, antiderivatives=2)
    pos = _add_linear(acc, -acc(0.0), np.full(3, sc.v0) - acc(0.0, 1), 0.0)
    phi = _white_bspline(rng, t_lo, t_hi, sc.motion_rate_hz, 0.0, np.deg2rad(sc.sigma_w_deg),
                         PAPER_DRAW_RATE_HZ, antiderivatives=1)
    R0 = _random_rotation(rng) if sc.random_attitude else np.eye(3)
    dt = 0.005
    t = np.arange(t_lo, t_hi + dt / 2, dt)
    R = R0 @ so3_exp(phi(t) - phi(0.0))
    quat = make_interp_spline(t, rotations_to_quats(R), k=5)
    motion = SplineMotion(SYNTHETIC_T0_NS, float(t[-1]), pos, quat)
    camera = _camera(cfg, "ideal", sc.camera_rate_hz)
    # features uniform in a box in front of the camera at t = 0
    R_W_C0 = motion.rotation(0.0) @ camera.T_B_C[:3, :3]
    p_W_C0 = motion.position(0.0) + motion.rotation(0.0) @ camera.T_B_C[:3, 3]
    centre = p_W_C0 + R_W_C0 @ np.array([0.0, 0.0, 0.5 + sc.box_size / 2])
    landmarks = centre + rng.uniform(-sc.box_size / 2, sc.box_size / 2, (sc.n_landmarks, 3))
    noise = cfg.camera.pixel_noise
    if noise is None:
        noise = camera.fx * np.tan(np.deg2rad(sc.bearing_noise_deg))
    return Scenario("seed-random", motion, World(landmarks), camera, float(noise),
                    cfg.camera.max_range or sc.range, SYNTHETIC_T0_NS, cfg.duration)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    from ...geometry import quat_wxyz_to_rot
    return quat_wxyz_to_rot(q)


def msckf_circle(cfg: SimConfig, rng: np.random.Generator) -> Scenario:
    """A circle of radius r at speed s in a square room, the camera looking outwards at the
    walls (optical axis radial, image rows vertical), with a vertical oscillation
    z = h + A sin(2 theta) and a small attitude wobble."""
    cc = cfg.circle
    camera = _camera(cfg, "euroc", 20.0)
    omega = cc.speed / cc.radius
    dt = 0.01
    t = np.arange(-MOTION_MARGIN_S, cfg.duration + MOTION_MARGIN_S + dt / 2, dt)
    th = omega * t
    p = np.stack([cc.radius * np.cos(th), cc.radius * np.sin(th),
                  cc.height + cc.vertical_amplitude * np.sin(2 * th)], 1)
    # camera axes in W: z outward, y down, x = y cross z
    cz = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1)
    cy = np.broadcast_to([0.0, 0.0, -1.0], cz.shape)
    cx = np.cross(cy, cz)
    R_W_C = np.stack([cx, cy, cz], axis=2)
    wob = np.deg2rad(cc.wobble_deg) * np.stack(
        [np.sin(2.3 * th), np.sin(1.7 * th + 1.0), np.sin(3.1 * th + 2.0)], 1)
    R_W_C = R_W_C @ so3_exp(wob)
    R_W_B = R_W_C @ camera.T_B_C[:3, :3].T
    # body position such that the camera centre follows the circle
    p_B = p - np.einsum("nij,j->ni", R_W_B, camera.T_B_C[:3, 3])
    motion = _sampled_motion(SYNTHETIC_T0_NS, t, p_B, R_W_B)
    half = cc.room_size / 2
    lo, hi = np.array([-half, -half, 0.0]), np.array([half, half, cc.room_height])
    boxes = [(lo, hi)]
    pts = [sample_on_box(rng, cc.n_landmarks, lo, hi, floor=False, ceiling=False)]
    if cc.pillar_size > 0:
        a = cc.pillar_size / 2
        cxy = np.array([cc.pillar_x, cc.pillar_y])
        plo = np.r_[cxy - a, 0.0]
        phi = np.r_[cxy + a, cc.room_height]
        boxes.append((plo, phi))
        n_p = max(1, int(cc.n_landmarks * (4 * cc.pillar_size) / (4 * cc.room_size)))
        pts.append(sample_on_box(rng, n_p, plo, phi, floor=False, ceiling=False))
    noise = 0.5 if cfg.camera.pixel_noise is None else cfg.camera.pixel_noise
    return Scenario("msckf-circle", motion, World(np.vstack(pts), tuple(boxes)), camera,
                    float(noise), cfg.camera.max_range or 2.0 * cc.room_size,
                    SYNTHETIC_T0_NS, cfg.duration)


def replay(path: str, cfg: SimConfig, rng: np.random.Generator) -> Scenario:
    """A real trajectory through a least-squares quintic spline (knots every
    ``replay.knot_spacing`` s), which removes the motion-capture jitter that would otherwise
    be differentiated twice into the accelerometer."""
    from ...io.dataset import read_ground_truth

    rc = cfg.replay
    gt = read_ground_truth(Path(path))
    if gt.R_W_B is None:
        raise DatasetError("replay needs orientations; this ground truth is position-only", path)
    t_all = (gt.t_ns - gt.t_ns[0]).astype(float) * 1e-9
    notes = []
    if rc.t0 < 0 or rc.t0 >= t_all[-1]:
        raise ConfigError(f"replay.t0 = {rc.t0} s is outside the ground truth (0 to {t_all[-1]:.1f} s)")
    t_start = rc.t0
    duration = cfg.duration
    looped = rc.loop and t_start + duration > t_all[-1]
    if t_start + duration > t_all[-1] and not looped:
        duration = float(t_all[-1] - t_start)
        notes.append(f"the ground truth ends after {duration:.2f} s of replay; duration shortened")
    span = t_all[-1] - t_start if looped else duration
    sel = (t_all >= t_start - MOTION_MARGIN_S) & (t_all <= t_start + span + MOTION_MARGIN_S)
    motion = SplineMotion.fit(int(gt.t_ns[0]), t_all[sel], gt.p_W[sel],
                              rotations_to_quats(gt.R_W_B[sel]), rc.knot_spacing, rc.degree)
    t_start_ns = int(gt.t_ns[0]) + int(round(t_start * 1e9))
    if looped:
        leg = min(span, motion.t_end - t_start)
        if leg <= 2 * rc.ramp_s:
            raise ConfigError(f"replay.loop: {leg:.1f} s of ground truth from replay.t0 is too short to turn "
                              f"back in (replay.ramp_s = {rc.ramp_s} s)")
        motion = forth_and_back(motion, t_start, leg, duration, rc.ramp_s, t_start_ns)
        t_start = 0.0
        notes.append(f"the {leg:.1f} s of ground truth replayed forth and back to {duration:g} s")
    duration = min(duration, motion.t_end - t_start)
    if rc.slow_s > 0:
        motion = slowed_start(motion, t_start, duration, rc.slow_s, rc.slow_rate, rc.ramp_s, t_start_ns)
        t_start = 0.0
        notes.append(f"the first {rc.slow_s:g} s played at {rc.slow_rate:g}x speed, rising to 1x over {rc.ramp_s:g} s")
    if rc.rest_s > 0:
        motion = start_at_rest(motion, t_start, duration, rc.rest_s, rc.ramp_s, t_start_ns)
        duration, t_start_ns = motion.t_end, motion.t0_ns
        notes.append(f"at rest for the first {rc.rest_s:g} s, easing into the motion over {rc.ramp_s:g} s")
    camera = _camera(cfg, "euroc", 20.0)
    p = gt.p_W[sel]
    lo = p.min(0) - rc.room_margin
    hi = p.max(0) + rc.room_margin
    size = hi - lo
    area = 2 * (size[0] * size[1] + size[1] * size[2] + size[0] * size[2])
    n = max(100, int(rc.landmark_density * area))
    landmarks = sample_on_box(rng, n, lo, hi)
    noise = 0.5 if cfg.camera.pixel_noise is None else cfg.camera.pixel_noise
    return Scenario(f"replay:{path}", motion, World(landmarks, ((lo, hi),)), camera, float(noise),
                    cfg.camera.max_range or float(np.linalg.norm(size)), t_start_ns, duration,
                    tuple(notes))


def rest_warp(u: np.ndarray, rest_s: float, ramp_s: float) -> np.ndarray:
    """Trajectory time [s] at sim time u [s]: 0 during the rest, then a ramp whose rate
    tau'(s) = 3 x^2 - 2 x^3 (x = s / ramp_s) rises smoothly from 0 to 1, then tau' = 1."""
    s = np.asarray(u, float) - rest_s
    x = np.clip(s / ramp_s, 0.0, 1.0)
    ramp = ramp_s * (x ** 3 - 0.5 * x ** 4)
    return np.where(s <= 0, 0.0, np.where(s < ramp_s, ramp, 0.5 * ramp_s + (s - ramp_s)))


def start_at_rest(motion: SplineMotion, t_start: float, duration: float, rest_s: float, ramp_s: float,
                  t_start_ns: int) -> SplineMotion:
    """``motion`` from ``t_start`` [s] for ``duration`` [s], preceded by ``rest_s`` seconds at
    its first pose and eased in by :func:`rest_warp`; the new motion starts (t = 0) at
    ``t_start_ns`` and lasts as long as the warp needs to replay the whole ``duration``."""
    total = rest_s + ramp_s / 2 + duration
    u = np.linspace(0.0, total, int(np.ceil(total / REST_SAMPLE_S)) + 1)
    tau = t_start + np.minimum(rest_warp(u, rest_s, ramp_s), duration)
    return SplineMotion.interpolate(t_start_ns, u, motion.position(tau), motion.quaternion(tau))


def slowed_start(motion: SplineMotion, t_start: float, duration: float, slow_s: float, rate: float, ramp_s: float,
                 t_start_ns: int) -> SplineMotion:
    """``motion`` from ``t_start`` [s] played for ``duration`` [s] of simulation time, the first
    ``slow_s`` at ``rate`` times its speed and then rising to 1x by a smoothstep over ``ramp_s``
    (a weakly exciting start: accelerations scale by rate^2, turn rates by rate; the time
    rate's continuous ramp keeps the acceleration continuous). The new motion starts (t = 0) at
    ``t_start_ns``."""
    du = REST_SAMPLE_S
    u = np.arange(0.0, duration + du / 2, du)
    x = np.clip((u - slow_s) / max(ramp_s, 1e-9), 0.0, 1.0)
    f = rate + (1.0 - rate) * x * x * (3 - 2 * x)
    tau = t_start + np.r_[0.0, np.cumsum(0.5 * (f[1:] + f[:-1]) * du)]
    return SplineMotion.interpolate(t_start_ns, u, motion.position(tau), motion.quaternion(tau))


def forth_and_back(motion: SplineMotion, t_start: float, leg: float, duration: float, ramp_s: float,
                   t_start_ns: int) -> SplineMotion:
    """``motion`` over [t_start, t_start + leg] [s] played forth, back, forth ... for ``duration``
    [s]. The time rate is 0 at each turn and rises to +-1 (falls back to 0) by a smoothstep over
    ``ramp_s / 2``: the vehicle starts from rest, slows to a stop at each end and turns back, its
    acceleration continuous. A rate-1 stretch plus two half-ramps (mean rate 5/8 each) covers the
    leg, so turns are P = leg + 3/8 ramp_s apart. The new motion starts (t = 0) at
    ``t_start_ns``."""
    du = REST_SAMPLE_S
    u = np.arange(0.0, duration + MOTION_MARGIN_S + du / 2, du)
    half = ramp_s / 2
    P = leg + 0.375 * ramp_s
    k, r = np.divmod(u, P)
    smooth = lambda x: x * x * (3 - 2 * x)  # noqa: E731
    f = np.ones_like(u)
    start, end = r < half, r > P - half
    f[start] = 2 * smooth(0.5 + r[start] / ramp_s) - 1
    f[end] = 1 - 2 * smooth((r[end] - (P - half)) / ramp_s)
    rate = np.where(k % 2 == 0, f, -f)
    tau = np.r_[0.0, np.cumsum(0.5 * (rate[1:] + rate[:-1]) * du)]
    tau = t_start + np.clip(tau, 0.0, leg)
    return SplineMotion.interpolate(t_start_ns, u, motion.position(tau), motion.quaternion(tau))


def with_boxes(sc: Scenario, cfg: SimConfig, rng: np.random.Generator) -> Scenario:
    """A replayed room with ``replay.render_boxes`` boxes on its floor (0.4-1.6 m wide,
    0.5-2.5 m high), each at least ``replay.box_clearance`` from every point of the trajectory,
    with landmarks on their faces at the room's density; other scenarios unchanged."""
    if not sc.name.startswith("replay:") or cfg.replay.render_boxes <= 0 or not sc.world.boxes:
        return sc
    rc = cfg.replay
    lo, hi = (np.asarray(x, float) for x in sc.world.boxes[0])
    path = sc.motion.position(np.linspace(0.0, sc.duration, max(2, int(sc.duration * 20))))
    boxes, pts = [], [sc.world.landmarks]
    for _ in range(50 * rc.render_boxes):
        if len(boxes) == rc.render_boxes:
            break
        size = np.r_[rng.uniform(0.4, 1.6, 2), rng.uniform(0.5, 2.5)]
        c = rng.uniform(lo[:2] + size[:2] / 2, hi[:2] - size[:2] / 2)
        blo = np.r_[c - size[:2] / 2, lo[2]]
        bhi = np.r_[c + size[:2] / 2, min(lo[2] + size[2], hi[2] - 0.1)]
        gap = np.linalg.norm(np.maximum(np.maximum(blo - path, path - bhi), 0.0), axis=1)
        if gap.min() < rc.box_clearance or any(np.all(blo < b[1]) and np.all(bhi > b[0]) for b in boxes):
            continue
        boxes.append((blo, bhi))
        area = 2 * ((bhi - blo)[0] + (bhi - blo)[1]) * (bhi - blo)[2] + (bhi - blo)[0] * (bhi - blo)[1]
        pts.append(sample_on_box(rng, max(4, int(rc.landmark_density * area)), blo, bhi, floor=False))
    world = World(np.vstack(pts), tuple(sc.world.boxes) + tuple(boxes))
    return dataclasses.replace(sc, world=world)


def build_scenario(name: str, cfg: SimConfig, rng: np.random.Generator) -> Scenario:
    """Dispatch on the scenario name (see SCENARIOS)."""
    if cfg.duration <= 0:
        raise ConfigError(f"duration must be > 0, got {cfg.duration}")
    if name == "seed-random":
        return seed_random(cfg, rng)
    if name == "msckf-circle":
        return msckf_circle(cfg, rng)
    if name.startswith("replay:"):
        path = name[len("replay:"):]
        if not path:
            raise ConfigError("replay: needs a ground-truth file, e.g. replay:groundtruth/V2_01_easy.txt")
        return replay(path, cfg, rng)
    raise ConfigError(f"unknown scenario {name!r} (one of {', '.join(SCENARIOS)})")
