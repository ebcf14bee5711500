"""The flaws of real sensors, for the simulator: when frames and IMU samples are taken, and how
an image becomes 8-bit pixels. Every flaw is a config key that defaults to the clean sensor.

Clocks. Frame k is captured at t_k = t0 + k / rate + j_k (IMU clock), j_k ~ N(0, jitter^2)
(irregular spacing; kept increasing), frames dropped at random with ``frame_drop_rate``; it is
stamped t_k - time_offset_s (Kalibr's convention t_imu = t_cam + timeshift_cam_imu: the image
stamped t_cam was taken at IMU time t_cam + shift). IMU sample intervals are 1/rate times
(1 + e), e ~ N(0, rate_jitter^2) clipped to [-0.5, 0.5]; with ``duplicate_rate`` a sample is
followed 1 us later by a near-duplicate (as merged accelerometer/gyro streams of consumer
devices report one sensor's new reading beside the other's old one).

Pixels. The rendered irradiance E in [0, 1] times the frame's gain g_k (exposure/gain changes:
log g is a random walk of ``gain_jitter`` per frame, held within +-0.5) gives electrons
N = g_k E full_well; shot noise (Poisson, as N(N, N)) and read noise N(0, read_noise^2)
[electrons] are added; DN = round(255 N / full_well), clipped to [0, 255]. Then optionally
JPEG compression at ``jpeg_quality``.
"""

from __future__ import annotations

import numpy as np

from ...config import CameraSimConfig, ImuSimConfig

# A near-duplicate IMU stamp follows its sample by this much [ns].
DUPLICATE_DT_NS = 1000


def frame_capture_times(t0_ns: int, duration: float, rate_hz: float, cfg: CameraSimConfig,
                        rng: np.random.Generator, noisy: bool = True) -> np.ndarray:
    """Capture times [ns, IMU clock] of the frames in [t0, t0 + duration] (module docstring)."""
    period = int(round(1e9 / rate_hz))
    n = int(np.floor(duration * 1e9 / period + 1e-9)) + 1
    t = t0_ns + period * np.arange(n, dtype=np.int64)
    if noisy and cfg.frame_jitter_ms > 0:
        j = np.clip(rng.normal(0.0, cfg.frame_jitter_ms * 1e6, n), -0.4 * period, 0.4 * period)
        j[0] = 0.0
        t = t + np.round(j).astype(np.int64)
        t = np.minimum(t, t0_ns + int(duration * 1e9))
    if noisy and cfg.frame_drop_rate > 0:
        keep = rng.random(n) >= cfg.frame_drop_rate
        keep[0] = True
        t = t[keep]
    return np.unique(t)


def imu_sample_times(t0_ns: int, duration: float, rate_hz: float, cfg: ImuSimConfig,
                     rng: np.random.Generator, noisy: bool = True) -> np.ndarray:
    """IMU sample times [ns] covering [t0, t0 + duration] (module docstring)."""
    period = int(round(1e9 / rate_hz))
    n = int(np.floor(duration * 1e9 / period + 1e-9)) + 1
    if not (noisy and (cfg.rate_jitter > 0 or cfg.duplicate_rate > 0)):
        return t0_ns + period * np.arange(n, dtype=np.int64)
    h = period * (1.0 + np.clip(rng.normal(0.0, cfg.rate_jitter, n - 1), -0.5, 0.5))
    t = t0_ns + np.concatenate([[0], np.round(np.cumsum(h)).astype(np.int64)])
    end = t0_ns + int(round(duration * 1e9))
    t = t[t < end]
    t = np.append(t, end)  # the last sample at the end, as the clean grid has
    if cfg.duplicate_rate > 0:
        dup = rng.random(len(t) - 1) < cfg.duplicate_rate
        t = np.sort(np.concatenate([t, t[:-1][dup] + DUPLICATE_DT_NS]))
    return np.unique(t)


def gain_walk(n: int, cfg: CameraSimConfig, rng: np.random.Generator, noisy: bool = True) -> np.ndarray:
    """log g_k of frames 0..n-1: a random walk of ``gain_jitter`` per frame, held within
    +-0.5 (exposure/gain changes; zeros for a clean camera)."""
    if not (noisy and cfg.gain_jitter > 0):
        return np.zeros(n)
    out = np.empty(n)
    g = 0.0
    for k, step in enumerate(rng.normal(0.0, cfg.gain_jitter, n)):
        g = float(np.clip(g + step, -0.5, 0.5))
        out[k] = g
    return out


def expose(irradiance: np.ndarray, cfg: CameraSimConfig, log_gain: float, rng: np.random.Generator,
           noisy: bool = True) -> np.ndarray:
    """uint8 (H, W) of one frame from its irradiance (module docstring): the gain, shot and
    read noise (from ``rng``), quantisation."""
    img = irradiance.astype(np.float32)
    if noisy and log_gain != 0.0:
        img = img * np.float32(np.exp(log_gain))
    if noisy and cfg.full_well_e > 0:
        e = np.clip(img, 0.0, None) * np.float32(cfg.full_well_e)
        noise = np.sqrt(e) * rng.standard_normal(e.shape, dtype=np.float32)
        if cfg.read_noise_e > 0:
            noise += np.float32(cfg.read_noise_e) * rng.standard_normal(e.shape, dtype=np.float32)
        img = (e + noise) / np.float32(cfg.full_well_e)
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def encode_image(img: np.ndarray, jpeg_quality: int = 0) -> tuple[bytes, str]:
    """(file bytes, extension): PNG (lossless) or JPEG at ``jpeg_quality`` (1-100)."""
    import cv2

    if jpeg_quality > 0:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        ext = "jpg"
    else:
        ok, buf = cv2.imencode(".png", img)
        ext = "png"
    if not ok:
        raise RuntimeError("OpenCV could not encode the image")
    return buf.tobytes(), ext
