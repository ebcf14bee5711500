"""Initialisation from a start at rest (docs/closed_form.md, "Starts at rest").

A sequence that starts standing still gives the closed form nothing (no excitation, no
parallax) until the vehicle moves; every EuRoC sequence stands for its first seconds. At rest
the IMU alone determines the state that matters:

    a_m = R_W_B^T (0 - g_W) + b_a + n_a   ->   g_B0 = b_a - mean(a_m), scaled to |g|,
    w_m = b_g + n_g                        ->   b_g = mean(w_m),
    v_B0 = 0,

with b_a at its prior (b_a and the tilt enter a_m together: at rest they cannot be told apart,
so the tilt inherits the prior's sigma, about sigma_ba / |g| rad). Rest is declared over the
first ``standstill_s`` seconds when the IMU's 0.1 s means do not move (vigraph.standstill.
imu_still, biases unknown) and, where there are tracks, the image does not either (median track
displacement below ``standstill_disparity_px``, scaled by the image width / 752); the interval
then grows while both hold and the newest quarter second's mean readings stay where the
rest's were (the start of a motion moves the means before their spread grows). The covariance over [v_B0, g_B0, b_a, b_g]:

    Cov(v) = sigma_v^2 I,  Cov(b_a) = sigma_ba^2 I,  Cov(g) = P (Sigma_a + sigma_ba^2 I) P,
    Cov(g, b_a) = sigma_ba^2 P,  Cov(b_g) = Sigma_w,

P = I - g g^T / |g|^2 (the magnitude is known), Sigma_a and Sigma_w the covariances of the mean
specific force and rate (the spread of their 0.1 s means over the number of bins: vibration
included), and in Cov(b_g) also the slowest turn the rest tests cannot see (the disparity
threshold over the rest's length, in radians per second): it reads as gyro bias. The back-ends start from it at the first frame and hold it with zero-velocity
updates / factors until the motion begins.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..config import STANDARD_GRAVITY, InitConfig
from ..camera import REFERENCE_WIDTH_PX
from ..standstill import REST_MIN_TRACKS, bin_means, imu_still, mean_variation
from ..errors import VigraphError
from ..rig import rig_only_frames
from ..types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, InitResult
from .driver import InitSearch, first_initialization
from .initializer import roll_pitch, roll_pitch_jacobian

# The rest interval grows in steps of this many seconds.
GROW_STEP_S = 0.25
# The rest ends when the last step's mean moves this many of its sigmas, and more than these
# floors [m/s^2, rad/s], off the rest's mean (_moved_off).
CHANGE_SIGMAS = 4.0
CHANGE_FLOOR = (0.02, 0.002)
# Bins over which the spread of the means is measured [s] (as vigraph.standstill's).
BIN_S = 0.1


class TrackDisparity:
    """The image's motion from frame ``first`` on: per frame, the median displacement [px] of
    its tracks from where each was first seen since ``first``, computed once per frame as the
    rest grows (the rest test asks for ever longer intervals). ``enough`` is False once a
    frame has fewer than REST_MIN_TRACKS tracks: the image cannot tell, the IMU decides. The
    frames of ``skip`` (a rig's frames of their own, rig.rig_only_frames) are passed over."""

    def __init__(self, tracks: FeatureTracks, first: int, skip: np.ndarray | None = None):
        self.tracks, self.next, self.skip = tracks, first, skip
        self.seen: dict[int, np.ndarray] = {}
        self.worst = 0.0  # the largest median so far
        self.enough = True

    def worst_until(self, last: int) -> float:
        """The largest per-frame median displacement [px] over frames [first, last]."""
        while self.next <= last and self.enough:
            ids, uv = self.tracks.at_frame(self.next)
            self.next += 1
            if self.skip is not None and self.skip[self.next - 1]:
                continue
            if len(ids) < REST_MIN_TRACKS:
                self.enough = False
                break
            q = np.array([self.seen.setdefault(tid, p) for tid, p in zip(ids.tolist(), uv)])
            self.worst = max(self.worst, float(np.median(np.hypot(*(uv - q).T))))
        return self.worst


def rest_interval(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, cfg: InitConfig,
                  first: int, last: int, rig: tuple = ()) -> tuple[int, bool] | None:
    """(the last frame of the rest that starts at frame ``first``, whether the tracks were
    enough to judge it; module docstring), or None if the sequence does not start at rest for
    ``standstill_s`` seconds. ``rig``: the rig's other cameras (the first camera's image judges)."""
    t = tracks.frame_t_ns
    disparity = cfg.standstill_disparity_px * max(camera.width, camera.height) / REFERENCE_WIDTH_PX
    image = TrackDisparity(tracks, first, rig_only_frames(tracks, rig))

    def still(k: int) -> bool:
        if imu.gaps and imu.gap_overlap(int(t[first]), int(t[k])):  # filled-in readings say nothing
            return False
        if not imu_still(imu, int(t[first]), int(t[k]), cfg.standstill_accel, cfg.standstill_gyro):
            return False
        if k > first and _moved_off(imu, int(t[first]), int(t[k]) - int(GROW_STEP_S * 1e9), int(t[k])):
            return False
        return image.worst_until(k) < disparity  # (frames after the tracks ran out: the IMU alone)

    k = int(np.searchsorted(t, t[first] + int(cfg.standstill_s * 1e9)))
    if k > last or not still(k):
        return None
    step = max(1, int(np.searchsorted(t, t[k] + int(GROW_STEP_S * 1e9))) - k)
    while k + step <= last and still(k + step):
        k += step
    while k + 1 <= last and still(k + 1):  # the last frames one by one
        k += 1
    return k, image.enough


def _moved_off(imu: ImuSamples, t0: int, t_split: int, t1: int) -> bool:
    """The mean reading over (t_split, t1] left the rest's mean over [t0, t_split]: by more than
    CHANGE_SIGMAS of its own sigma (from the spread of the rest's BIN_S means) and more than
    the floors CHANGE_FLOOR (m/s^2, rad/s). The start of a motion changes the means long before
    their spread over the whole interval grows (imu_still)."""
    a = slice(int(np.searchsorted(imu.t_ns, t0)), int(np.searchsorted(imu.t_ns, t_split, side="right")))
    b = slice(a.stop, int(np.searchsorted(imu.t_ns, t1, side="right")))
    if b.stop - b.start < 2 or a.stop - a.start < 2:
        return False
    n_bins = max((t1 - t_split) / (BIN_S * 1e9), 1.0)
    for x, floor in ((imu.accel, CHANGE_FLOOR[0]), (imu.gyro, CHANGE_FLOOR[1])):
        sigma = mean_variation(imu.t_ns[a], x[a]) / np.sqrt(n_bins)
        if np.linalg.norm(x[b].mean(0) - x[a].mean(0)) > max(CHANGE_SIGMAS * sigma, floor):
            return True
    return False


def static_initialization(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, cfg: InitConfig,
                          first: int, last: int, gravity: float = STANDARD_GRAVITY, rig: tuple = ()
                          ) -> InitSearch | None:
    """The InitSearch of a start at rest at frame ``first`` (module docstring), or None when the
    sequence does not start at rest. Its InitResult has branch 'standstill', the rest's frames as
    its window, no features."""
    started = time.perf_counter()
    rest = rest_interval(imu, tracks, camera, cfg, first, last, rig)
    if rest is None:
        return None
    end, image_judged = rest
    t = tracks.frame_t_ns
    m = slice(int(np.searchsorted(imu.t_ns, t[first])), int(np.searchsorted(imu.t_ns, t[end], side="right")))
    ts, acc, gyr = imu.t_ns[m], imu.accel[m], imu.gyro[m]
    b_a = np.asarray(cfg.accel_bias_prior, float)
    f = acc.mean(0) - b_a
    g = -gravity * f / np.linalg.norm(f)
    b_g = gyr.mean(0)
    P = np.eye(3) - np.outer(g, g) / gravity ** 2
    s_ba2 = cfg.accel_bias_prior_sigma ** 2
    cov = np.zeros((12, 12))  # [v_B0, g_B0, b_a, b_g]
    cov[0:3, 0:3] = np.eye(3) * cfg.standstill_velocity_sigma ** 2
    cov[3:6, 3:6] = P @ (_mean_covariance(ts, acc) * (gravity / np.linalg.norm(f)) ** 2 + s_ba2 * np.eye(3)) @ P
    cov[3:6, 6:9] = s_ba2 * P
    cov[6:9, 3:6] = s_ba2 * P
    cov[6:9, 6:9] = s_ba2 * np.eye(3)
    # a slow turn below what the rest tests resolve reads as gyro bias: the image bounds it by
    # the disparity threshold over the rest's length (with fewer tracks, the IMU's threshold)
    rest_s = max((t[end] - t[first]) * 1e-9, 1e-3)
    disparity_rad = cfg.standstill_disparity_px / REFERENCE_WIDTH_PX * camera.width / camera.fx
    turn = disparity_rad / rest_s if image_judged else cfg.standstill_gyro
    cov[9:12, 9:12] = _mean_covariance(ts, gyr) + np.eye(3) * turn ** 2
    K = np.zeros((11, 12))  # to INIT_COV_LABELS: [v, roll, pitch, b_a, b_g]
    K[0:3, 0:3] = np.eye(3)
    K[3:5, 3:6] = roll_pitch_jacobian(g)
    K[5:11, 6:12] = np.eye(6)
    roll, pitch = roll_pitch(g)
    note = (f"standstill: at rest for {rest_s:.2f} s from the first frame; gravity from the mean "
            f"specific force, b_g the mean rate, zero velocity, b_a at its prior")
    res = InitResult("ok", t[first:end + 1], np.zeros(3), g, roll, pitch, b_a, b_g, gravity,
                     cov=K @ cov @ K.T, cov_g=cov[3:6, 3:6], cov_state=cov, branch="standstill",
                     notes=(note,), timings_ms={"total": (time.perf_counter() - started) * 1e3})
    return InitSearch(res, first, 0)


def _mean_covariance(t_ns: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Covariance (3, 3) of the mean of ``x`` (n, 3): the spread of its BIN_S means over their
    number (correlated vibration included), at least the white-noise value cov(x) / n."""
    means = bin_means(t_ns, x, BIN_S)
    white = np.cov(x.T) / len(x)
    if len(means) < 2:
        return white
    binned = np.cov(means.T) / len(means)
    return binned if np.trace(binned) > np.trace(white) else white


def start_of_sequence(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel, noise: ImuNoise,
                      cfg: InitConfig, first: int, last: int, search_s: float,
                      gravity: float = STANDARD_GRAVITY, offset_span_s: float = 0.0,
                      max_wall_s: float = float("inf"), progress: bool = False, rig: tuple = ()) -> InitSearch:
    """The state a run starts from: at rest from the IMU (``cfg.standstill`` and the sequence
    starts at rest), else the first closed-form window that passes (driver.first_initialization,
    with its arguments). The camera-IMU offset (``offset_span_s`` > 0) needs motion: after a
    rest it is searched on the first closed-form window after the rest, and the rest's frames
    move to the clock it gives; none passing leaves it at 0, said in the result's notes. ``rig``:
    a rig's other cameras for the closed form's windows (driver.run_windows)."""
    search = static_initialization(imu, tracks, camera, cfg, first, last, gravity, rig) if cfg.standstill else None
    if search is None:
        return first_initialization(imu, tracks, camera, noise, cfg, first, last, search_s, gravity,
                                    offset_span_s, max_wall_s, progress, rig=rig)
    if offset_span_s <= 0:
        return search
    rest_end = first + len(search.result.frame_t_ns) - 1
    try:
        moving = first_initialization(imu, tracks, camera, noise, cfg, rest_end, last, search_s, gravity,
                                      offset_span_s, max_wall_s, rig=rig)
    except VigraphError as e:
        note = f"time offset not estimated (no closed-form window after the rest: {e})"
        return dataclasses.replace(search, result=dataclasses.replace(search.result, notes=search.result.notes + (note,)))
    shift = int(round(moving.time_offset_s * 1e9))
    rest = dataclasses.replace(search.result, frame_t_ns=search.result.frame_t_ns + shift)
    return dataclasses.replace(search, result=rest, time_offset_s=moving.time_offset_s,
                               offset_curve=moving.offset_curve)
