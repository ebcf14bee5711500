"""Plausibility of a recording at load: the units and values a user's own files get wrong.

Each check names the file and the likely cause in one line, before any work:

- errors (the data cannot be right as given): IMU or camera stamps that are not nanoseconds
  (their implied rate, read as ns, is no sensor's: microseconds give a 200 Hz IMU at
  200 kHz), an accelerometer in g (median |a| ~ 1 where a stationary or hand-held sensor
  reads |g|), accelerometer and gyroscope columns swapped, a gyroscope in deg/s
  (:func:`gyro_unit_error`), images of another size than the calibration's;
- warnings (possible, but far from any IMU): noise densities and random walks outside
  :data:`PLAUSIBLE_NOISE`, the span from a navigation-grade to a consumer MEMS device.
"""

from __future__ import annotations

import numpy as np

from ..types import ImuNoise, ImuSamples

# Sample rates of real sensors [Hz]: a stream whose stamps imply a rate outside is not in ns.
IMU_RATES_HZ = (10.0, 10_000.0)
CAMERA_RATES_HZ = (0.05, 1_000.0)
_UNITS = (("microseconds", 1e3), ("milliseconds", 1e6), ("seconds", 1e9))

# median |specific force| / |g| outside this range: not an accelerometer in m/s^2 on this planet
# (a hand-held or flying sensor's median stays near 1; racing drones reach ~2)
ACCEL_G_RATIO = (0.5, 3.0)
# p99.9 |omega| above this [rad/s] is beyond a MEMS gyroscope's range (2000 deg/s)
GYRO_MAX_RAD_S = 35.0

# Continuous-time noise a real IMU has: (low, high), navigation grade to consumer MEMS.
PLAUSIBLE_NOISE = {
    "gyro_noise_density": (1e-7, 1e-2, "gyroscope_noise_density", "rad/s/sqrt(Hz)"),
    "accel_noise_density": (5e-6, 2e-2, "accelerometer_noise_density", "m/s^2/sqrt(Hz)"),
    "gyro_random_walk": (1e-8, 1e-2, "gyroscope_random_walk", "rad/s^2/sqrt(Hz)"),
    "accel_random_walk": (1e-7, 1e-1, "accelerometer_random_walk", "m/s^3/sqrt(Hz)"),
}


def stamp_unit_error(t_ns: np.ndarray, rates: tuple[float, float], what: str) -> str | None:
    """Why stamps ``t_ns`` of a sensor whose real rate lies in ``rates`` are not nanoseconds
    (the unit they are in when one gives a plausible rate), or None."""
    if len(t_ns) < 3:
        return None
    step = float(np.median(np.diff(np.asarray(t_ns, np.int64))))
    if step <= 0:
        return None
    rate = 1e9 / step
    if rates[0] <= rate <= rates[1]:
        return None
    if rate > rates[1]:
        for unit, factor in _UNITS:
            if rates[0] <= 1e9 / (step * factor) <= rates[1]:
                return (f"the {what} stamps step by {step:.0f} (median): {rate:,.0f} Hz as nanoseconds, "
                        f"{1e9 / (step * factor):.0f} Hz as {unit} - the stamps are in {unit}; vigraph needs "
                        f"integer nanoseconds (multiply them by {factor:.0f})")
        return (f"the {what} stamps step by {step:.0f} (median), {rate:,.0f} Hz as nanoseconds: no "
                f"{what} samples that fast; the stamps must be integer nanoseconds")
    return (f"the {what} stamps step by {step:.0f} ns (median), {rate:.3g} Hz: no {what} samples that "
            f"slowly; the stamps must be integer nanoseconds")


def accel_unit_error(imu: ImuSamples, gravity: float) -> str | None:
    """Why the accelerometer is not in m/s^2 on a planet of |g| = ``gravity`` (in g; gyroscope
    and accelerometer columns swapped; something else), or None."""
    if len(imu.t_ns) < 10:
        return None
    a = float(np.median(np.linalg.norm(imu.accel, axis=1)))
    w = float(np.median(np.linalg.norm(imu.gyro, axis=1)))
    r = a / gravity
    if ACCEL_G_RATIO[0] <= r <= ACCEL_G_RATIO[1]:
        return None
    if ACCEL_G_RATIO[0] <= w / gravity <= ACCEL_G_RATIO[1]:
        return (f"the gyroscope columns read a median |w| of {w:.2f} and the accelerometer's {a:.3g}: the "
                f"two are swapped (the columns are w_x w_y w_z [rad/s], then a_x a_y a_z [m/s^2])")
    if abs(a - 1.0) < 0.3:
        return (f"the accelerometer reads a median |a| of {a:.3f}, where a sensor on Earth reads |g| = "
                f"{gravity:g} m/s^2: it is in g; vigraph needs m/s^2 (multiply by {gravity:g})")
    return (f"the accelerometer reads a median |a| of {a:.3g} m/s^2, far from |g| = {gravity:g}: wrong units "
            f"or wrong columns (if the recording is not on Earth, set the run's gravity)")


def gyro_unit_error(imu: ImuSamples, pair_s: float = 2.0, mean_s: float = 0.2, max_pairs: int = 400) -> str | None:
    """Why the gyroscope is in deg/s, or None.

    Beyond a MEMS gyroscope's range (GYRO_MAX_RAD_S) it cannot be rad/s. Below it the
    accelerometer decides: over pairs of instants ``pair_s`` apart, the direction of its
    ``mean_s`` means (gravity, for a sensor that is not thrust-driven) must turn as the gyro's
    integrated rotation says. The readings in deg/s, read as rad/s, predict 57x the turn; scaled
    by pi/180 they predict it. Deg/s is concluded only when the scaled rotation explains the
    turns clearly better than no rotation at all and than the rotation as given (a drone's
    accelerometer, which follows its thrust, explains nothing either way: no conclusion)."""
    from ..inertial import integrate_rotations
    n = len(imu.t_ns)
    if n < 50:
        return None
    mags = np.linalg.norm(imu.gyro, axis=1)
    top = float(np.percentile(mags, 99.9))
    if top > GYRO_MAX_RAD_S:
        return (f"the gyroscope reads up to {top:.0f} rad/s (99.9th percentile), beyond any MEMS gyroscope's "
                f"range ({GYRO_MAX_RAD_S:.0f} rad/s = 2000 deg/s): it is in deg/s; vigraph needs rad/s "
                f"(multiply by pi/180)")
    t = (imu.t_ns - imu.t_ns[0]) * 1e-9
    if t[-1] < pair_s + 2 * mean_s:
        return None
    h = np.diff(t)
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(imu.accel, axis=0)])
    starts = np.linspace(mean_s, t[-1] - pair_s - mean_s, min(max_pairs, int((t[-1] - pair_s) / (pair_s / 4)) + 1))

    def direction(tc):
        lo, hi = np.searchsorted(t, tc - mean_s / 2), np.searchsorted(t, tc + mean_s / 2)
        hi = np.maximum(hi, lo + 1)
        m = (csum[hi] - csum[lo]) / (hi - lo)[:, None]
        return m / np.linalg.norm(m, axis=1, keepdims=True)

    ua, ub = direction(starts), direction(starts + pair_s)
    ia, ib = np.searchsorted(t, starts), np.searchsorted(t, starts + pair_s)
    turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", ua, ub), -1, 1)))
    sel = turn > 2.0  # pairs whose gravity direction turned
    if sel.sum() < 5:
        return None
    err = {}
    for scale in (1.0, np.pi / 180):
        w = imu.gyro * scale
        R, _ = integrate_rotations(np.eye(3), w, 0.5 * (w[1:] + w[:-1]), h)
        R_ab = np.einsum("nji,njk->nik", R[ia], R[ib])                   # B_a <- B_b
        pred = np.einsum("nji,nj->ni", R_ab, ua)                          # u_a seen from B_b
        err[scale] = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", pred, ub), -1, 1)))[sel]
    e_none, e_rad, e_deg = float(np.median(turn[sel])), float(np.median(err[1.0])), float(np.median(err[np.pi / 180]))
    if e_deg < 0.7 * e_none and e_deg < 0.3 * e_rad:
        return (f"the gyroscope is in deg/s: scaled by pi/180 its rotation explains how the accelerometer's "
                f"gravity direction turns ({e_deg:.1f} deg median error over {int(sel.sum())} pairs {pair_s:g} s "
                f"apart; {e_rad:.1f} deg as rad/s, {e_none:.1f} deg without rotation); vigraph needs rad/s "
                f"(multiply by pi/180)")
    return None


def noise_warnings(noise: ImuNoise) -> list[str]:
    """One sentence per noise value outside PLAUSIBLE_NOISE (0, a declared noise-free
    simulation's, is not questioned), with the likely cause."""
    out = []
    for field, (lo, hi, key, unit) in PLAUSIBLE_NOISE.items():
        v = getattr(noise, field)
        if v == 0 or lo <= v <= hi:
            continue
        far = v / hi if v > hi else lo / v
        cause = ("a per-sample sigma or a variance instead of a density, a value inflated by hand for a "
                 "filter, or other units (deg, g, micro-g)") if v > hi else "a variance instead of a sigma, or other units"
        times = f"{far:.1f}" if far < 10 else f"{far:.0f}"
        out.append(f"{key} {v:.3g} {unit} is {times}x {'above' if v > hi else 'below'} what real IMUs have "
                   f"({lo:g} to {hi:g}, navigation grade to consumer MEMS): {cause}?")
    return out


def image_size_error(shape: tuple[int, ...], width: int, height: int) -> str | None:
    """Why an image of ``shape`` (H, W[, C]) is not the calibration's width x height, or None."""
    h, w = int(shape[0]), int(shape[1])
    if (w, h) == (width, height):
        return None
    hint = " (rotated: width and height swapped)" if (h, w) == (width, height) else (
        f" (scaled by {w / width:g}: the calibration is for another resolution)" if abs(w / width - h / height) < 1e-3 else "")
    return f"the images are {w}x{h}, but the camera's calibration is for {width}x{height}{hint}"


def check_recording(imu: ImuSamples, frame_t: np.ndarray, noise: ImuNoise | None, gravity: float, imu_where,
                    frame_where, noise_where) -> list[str]:
    """Every check of the module on a loaded recording: the first error raises a DatasetError
    naming its file (``imu_where``: the IMU data, ``frame_where``: the frame list); the
    noise's warnings (if it has one) come back as notes naming ``noise_where``."""
    from ..errors import DatasetError
    for why, where in ((stamp_unit_error(imu.t_ns, IMU_RATES_HZ, "IMU"), imu_where),
                       (stamp_unit_error(frame_t, CAMERA_RATES_HZ, "camera"), frame_where),
                       (accel_unit_error(imu, gravity), imu_where), (gyro_unit_error(imu), imu_where)):
        if why:
            raise DatasetError(why, where)
    return [] if noise is None else [f"{noise_where}: {w}" for w in noise_warnings(noise)]
