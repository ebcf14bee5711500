"""Standstill detection shared by the back-ends' zero-velocity updates and factors.

At rest the features have no parallax and leave the IMU alone: a filter then drifts on the
IMU while the vehicle stands (OpenVINS' zero-velocity update answers the same problem). Rest
is declared when BOTH the IMU reads rest (:func:`imu_at_rest`) and the tracks do not move
(:func:`tracks_at_rest`).
"""

from __future__ import annotations

import numpy as np

from .types import ImuSamples

# Rest thresholds on the bias-corrected means over an interval.
REST_GYRO_RAD_S = 0.01
REST_ACCEL_M_S2 = 0.05
# Tracks needed to judge image motion.
REST_MIN_TRACKS = 10


def imu_at_rest(imu: ImuSamples, t0: int, t1: int, b_g, b_a, g: float) -> bool:
    """The IMU reads no rotation and only gravity over (t0, t1] [ns]: the bias-corrected
    (b_g [rad/s], b_a [m/s^2]) means within 0.01 rad/s of zero and 0.05 m/s^2 of |g|; never
    across readings that were filled in (ImuSamples.gaps)."""
    m = slice(int(np.searchsorted(imu.t_ns, t0, side="right")), int(np.searchsorted(imu.t_ns, t1, side="right")))
    if m.stop - m.start < 2 or (imu.gaps and imu.gap_overlap(t0, t1)):  # (filled-in readings say nothing)
        return False
    w = np.mean(imu.gyro[m], axis=0) - b_g
    a = np.mean(imu.accel[m], axis=0) - b_a
    return bool(np.linalg.norm(w) <= REST_GYRO_RAD_S and abs(np.linalg.norm(a) - g) <= REST_ACCEL_M_S2)


def at_rest(imu: ImuSamples, t0: int, t1: int, b_g, b_a, g: float, prev: dict, ids: np.ndarray,
            uv: np.ndarray, disparity_px: float) -> bool:
    """Both tests of the module docstring over (t0, t1]: the IMU reads rest and the tracks
    (``ids`` at ``uv`` now, ``prev`` track id -> pixel at t0) did not move."""
    return len(ids) >= REST_MIN_TRACKS and imu_at_rest(imu, t0, t1, b_g, b_a, g) and \
        tracks_at_rest(prev, ids, uv, disparity_px)


def tracks_at_rest(prev: dict, ids: np.ndarray, uv: np.ndarray, disparity_px: float) -> bool:
    """The tracks did not move: the median displacement [px] of the tracks ``ids`` at ``uv``
    (k, 2) from ``prev`` (track id -> pixel) is below ``disparity_px``, over at least 10 tracks."""
    d = [np.linalg.norm(p - prev[t]) for t, p in zip(ids.tolist(), uv) if t in prev]
    return len(d) >= REST_MIN_TRACKS and float(np.median(d)) < disparity_px


def bin_means(t_ns: np.ndarray, x: np.ndarray, bin_s: float = 0.1) -> np.ndarray:
    """The means (k, 3) of the samples ``x`` (n, 3) at ``t_ns`` over consecutive ``bin_s``
    bins (empty bins left out)."""
    b = ((t_ns - t_ns[0]) // int(bin_s * 1e9)).astype(np.int64)
    nb = int(b[-1]) + 1 if len(b) else 0
    counts = np.bincount(b, minlength=nb)
    sums = np.stack([np.bincount(b, weights=x[:, k], minlength=nb) for k in range(3)], 1)
    return sums[counts > 0] / counts[counts > 0, None]


def mean_variation(t_ns: np.ndarray, x: np.ndarray, bin_s: float = 0.1) -> float:
    """RMS variation (about their mean) of the ``bin_s`` means of the samples ``x`` (n, 3) at
    ``t_ns``: white noise and vibration average out, motion does not (0 with fewer than two
    bins)."""
    means = bin_means(t_ns, x, bin_s) if len(t_ns) else np.zeros((0, 3))
    if len(means) < 2:
        return 0.0
    return float(np.sqrt(np.mean(np.sum((means - means.mean(0)) ** 2, axis=1))))


def imu_still(imu: ImuSamples, t0: int, t1: int, accel_tol: float, gyro_tol: float) -> bool:
    """The IMU reads no motion over [t0, t1] [ns] without knowing its biases: the 0.1 s means
    of the accelerometer and the gyroscope vary by at most ``accel_tol`` [m/s^2] and
    ``gyro_tol`` [rad/s] (RMS), where a moving vehicle's specific force and rate change."""
    m = slice(int(np.searchsorted(imu.t_ns, t0)), int(np.searchsorted(imu.t_ns, t1, side="right")))
    if m.stop - m.start < 2:
        return False
    t = imu.t_ns[m]
    return (mean_variation(t, imu.accel[m]) <= accel_tol and mean_variation(t, imu.gyro[m]) <= gyro_tol)
