"""The IMU's white-noise densities measured from its own readings (docs/imu_noise.md).

A calibration file's noise densities are often off by 10-100x either way (a per-sample sigma
given as a density, values inflated by hand for a filter, Allan-variance numbers of another
unit). The readings themselves carry their white noise: with x_k = s(t_k) + n_k, n_k white of
per-sample sigma sigma_d, the residual of each sample from the line through its neighbours,

    r_k = x_k - (w_a x_(k-1) + w_b x_(k+1)),   w_a = (t_(k+1) - t_k) / (t_(k+1) - t_(k-1)), w_b = 1 - w_a,

has variance sigma_d^2 (1 + w_a^2 + w_b^2) plus the signal's curvature, s'' h_a h_b / 2 (h the
two intervals): Allan's shortest-tau difference (AVAR(tau_0) = sigma_d^2 for white noise) with
the signal's local line removed, so slow motion leaves it as rest does, and irregular stamps
(a merged consumer stream) are weighted as they are. sigma_d is taken per window of
WINDOW_S seconds as 1.4826 x the median absolute z_k = r_k / sqrt(1 + w_a^2 + w_b^2) over the
three axes (robust to spikes), and the density is sigma_d / sqrt(rate): N = sigma_d sqrt(dt).

Motion with content near the sampling rate (vibration, footsteps, rotor noise) adds to every
window: the QUANTILE-th quietest window is taken (a rest, or the smoothest stretch), which
reads white noise when the recording has such a stretch and is an upper bound otherwise. The
random walks need hours of data (the Allan deviation at long tau) and are not estimated; the
back-end's normalised IMU residuals are not used yet (docs/imu_noise.md, limits).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .errors import VigraphError
from .types import ImuNoise, ImuSamples

# Windows of this length [s] each give one sigma; the QUANTILE-th of them is the estimate.
WINDOW_S = 1.0
QUANTILE = 0.1
# Fewer samples than this in a window: no estimate from it.
MIN_WINDOW_SAMPLES = 50
# The stated and the estimated density differ by more than this: one warning; by more than
# AUTO_RATIO: imu.noise=auto uses the estimate.
WARN_RATIO = 5.0
AUTO_RATIO = 10.0
DENSITIES = ("accel_noise_density", "gyro_noise_density")


@dataclass(frozen=True)
class NoiseEstimate:
    """The white-noise densities measured from the readings (module docstring): accel
    [m/s^2/sqrt(Hz)], gyro [rad/s/sqrt(Hz)], from ``windows`` windows of WINDOW_S."""

    accel_noise_density: float
    gyro_noise_density: float
    windows: int


def _window_sigmas(t: np.ndarray, x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Per window [edges_i, edges_(i+1)): the robust per-sample sigma of ``x`` (N, 3)."""
    ta, tb = t[1:-1] - t[:-2], t[2:] - t[1:-1]
    span = ta + tb
    ok = (ta > 0) & (tb > 0)
    w_a = np.where(ok, tb / np.where(span > 0, span, 1.0), 0.5)
    w_b = 1.0 - w_a
    r = x[1:-1] - (w_a[:, None] * x[:-2] + w_b[:, None] * x[2:])
    z = np.abs(r / np.sqrt(1.0 + w_a ** 2 + w_b ** 2)[:, None])
    which = np.searchsorted(edges, t[1:-1], side="right") - 1
    out = []
    for i in range(len(edges) - 1):
        m = (which == i) & ok
        if m.sum() >= MIN_WINDOW_SAMPLES:
            out.append(1.4826 * np.median(z[m]))
    return np.array(out)


def estimate_noise(imu: ImuSamples) -> NoiseEstimate | None:
    """The white-noise densities of ``imu`` (module docstring); None when the data is shorter
    than one window of MIN_WINDOW_SAMPLES samples."""
    t = (imu.t_ns - imu.t_ns[0]) * 1e-9
    if len(t) < MIN_WINDOW_SAMPLES + 2:
        return None
    edges = np.arange(0.0, t[-1] + WINDOW_S, WINDOW_S)
    dt = float(np.median(np.diff(t)))
    dens = {}
    for name, x in (("accel_noise_density", imu.accel), ("gyro_noise_density", imu.gyro)):
        s = _window_sigmas(t, np.asarray(x, float), edges)
        if len(s) == 0:
            return None
        dens[name] = float(np.quantile(s, QUANTILE) * np.sqrt(dt))
    return NoiseEstimate(dens["accel_noise_density"], dens["gyro_noise_density"], len(s))


# A stated density this close (either way) to sqrt(rate) x the measured one, for both sensors
# alike, is a per-sample sigma given as a density (sigma_d = N sqrt(rate)); judged only when
# sqrt(rate) is itself far from 1 (>= MIN_SQRT_RATE: a hand-inflated x2-x3 is not it).
SIGMA_AS_DENSITY_TOL = 1.5
MIN_SQRT_RATE = 5.0


def sigma_as_density_error(stated: ImuNoise, estimate: NoiseEstimate | None) -> str | None:
    """Why the stated densities are per-sample (discrete) sigmas: both are sqrt(rate) x the
    measured density, to within SIGMA_AS_DENSITY_TOL and alike; None otherwise."""
    root = float(np.sqrt(stated.rate_hz))
    if estimate is None or root < MIN_SQRT_RATE or min(getattr(estimate, k) for k in DENSITIES) <= 0:
        return None
    ratio = [getattr(stated, k) / getattr(estimate, k) for k in DENSITIES]
    if not all(root / SIGMA_AS_DENSITY_TOL <= r <= root * SIGMA_AS_DENSITY_TOL for r in ratio):
        return None
    if max(ratio) / min(ratio) > SIGMA_AS_DENSITY_TOL:
        return None
    return (f"the IMU noise densities are per-sample sigmas, not densities: accelerometer {stated.accel_noise_density:.3g} "
            f"and gyroscope {stated.gyro_noise_density:.3g} are {ratio[0]:.1f}x and {ratio[1]:.1f}x the densities "
            f"measured in the readings ({estimate.accel_noise_density:.3g}, {estimate.gyro_noise_density:.3g}), i.e. "
            f"sqrt({stated.rate_hz:g} Hz) = {root:.1f}x: divide them by {root:.1f} (sigma_d = N sqrt(rate)), or "
            f"--set imu.check_units=false to use them as given")


def noise_to_use(stated: ImuNoise, estimate: NoiseEstimate | None, mode: str) -> tuple[ImuNoise, dict, list[str]]:
    """(the noise a run uses, summary.json's imu_noise, warnings) for ``mode`` (imu.noise):
    'stated' the calibration's; 'estimated' the estimate's densities (the random walks
    stated); 'auto' the stated density unless the estimate is AUTO_RATIO or more away either
    way. A density WARN_RATIO or more from its estimate gets one warning."""
    summary = {"stated": {k: getattr(stated, k) for k in (*DENSITIES, "accel_random_walk", "gyro_random_walk")},
               "estimated": None if estimate is None else {k: getattr(estimate, k) for k in DENSITIES},
               "mode": mode}
    if estimate is None:
        if mode == "estimated":
            raise VigraphError("imu.noise: estimated needs at least one second of IMU data to measure it from")
        summary["used"] = {**summary["stated"], "from": "stated (too little IMU data to measure it)"}
        return stated, summary, []
    ratio = {k: getattr(stated, k) / getattr(estimate, k) for k in DENSITIES}
    far = [k for k, r in ratio.items() if max(r, 1 / r) >= WARN_RATIO]
    warnings = []
    if far:
        warnings.append("stated IMU noise differs from the noise measured in the readings: " + "; ".join(
            f"{k} {getattr(stated, k):.3g} stated, {getattr(estimate, k):.3g} measured ({ratio[k]:.3g}x)"
            for k in far) + f" (imu.noise: {mode}" + (", the measured value used)" if mode != "stated" else ")"))
    if mode == "stated":
        use = []
    elif mode == "estimated":
        use = list(DENSITIES)
    else:
        use = [k for k, r in ratio.items() if max(r, 1 / r) >= AUTO_RATIO]
    used = dataclasses.replace(stated, **{k: getattr(estimate, k) for k in use})
    summary["used"] = {**{k: getattr(used, k) for k in summary["stated"]},
                       "from": {k: ("measured" if k in use else "stated") for k in DENSITIES}}
    return used, summary, warnings
