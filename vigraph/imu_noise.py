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
reads white noise when the recording has such a stretch and is an upper bound otherwise.

Whiteness: for white noise the density is the same at every tau - the means of k samples have
sigma_d / sqrt(k) at k dt, N = sigma_d sqrt(dt) again (the Allan deviation's -1/2 slope). A
stream low-passed or interpolated inside the device (consumer IMUs, merged streams) has
neighbours that move together: its sample-to-sample level is far below its density and the
density from WHITE_BLOCK-sample means comes out higher (``*_growth``). Such a measurement is
only a lower bound: ``imu.noise: auto`` takes it only for a stated value far below it
(:func:`_auto_source`). The random walks need hours of data (the Allan deviation at long tau)
and are not estimated; the back-end's normalised IMU residuals were tried and do not measure
the noise (docs/imu_noise.md, limits).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .errors import VigraphError
from .io.plausibility import PLAUSIBLE_NOISE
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
# Whiteness (module docstring): the density measured from the means of WHITE_BLOCK samples is
# the same for white noise (white simulated readings: 0.93-1.15), grows for readings filtered
# or interpolated inside the device (the real hand-held slice's: 12x, 7.7x) and shrinks for
# vibration above the means' band (EuRoC's rotors: 0.48 on the accelerometer); outside
# [1 / WHITE_GROWTH, WHITE_GROWTH] the sample-to-sample level is not the white-noise density.
WHITE_BLOCK = 4
WHITE_GROWTH = 1.5


@dataclass(frozen=True)
class NoiseEstimate:
    """The white-noise densities measured from the readings (module docstring): accel
    [m/s^2/sqrt(Hz)], gyro [rad/s/sqrt(Hz)], from ``windows`` windows of WINDOW_S; ``*_growth``
    the density from WHITE_BLOCK-sample means over it (1 for white noise)."""

    accel_noise_density: float
    gyro_noise_density: float
    windows: int
    accel_growth: float = float("nan")
    gyro_growth: float = float("nan")

    def white(self, density: str) -> bool:
        """Whether the readings behind ``density`` (a name of DENSITIES) are white at their
        rate: the density from WHITE_BLOCK-sample means within a factor WHITE_GROWTH of it."""
        g = self.accel_growth if density == "accel_noise_density" else self.gyro_growth
        return bool(np.isfinite(g)) and 1 / WHITE_GROWTH <= g <= WHITE_GROWTH


def _window_sigmas(t: np.ndarray, x: np.ndarray, edges: np.ndarray, min_samples: int) -> np.ndarray:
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
        if m.sum() >= min_samples:
            out.append(1.4826 * np.median(z[m]))
    return np.array(out)


def _density(t: np.ndarray, x: np.ndarray, block: int = 1) -> tuple[float, int] | None:
    """(the white-noise density of ``x`` at times ``t`` [s] from the means of ``block``
    consecutive samples (module docstring; 1 = the samples themselves), the windows it comes
    from), or None."""
    n = len(t) // block * block
    tb = t[:n].reshape(-1, block).mean(axis=1)
    xb = np.asarray(x, float)[:n].reshape(-1, block, 3).mean(axis=1)
    edges = np.arange(0.0, tb[-1] + WINDOW_S, WINDOW_S)
    s = _window_sigmas(tb, xb, edges, MIN_WINDOW_SAMPLES // block)
    if len(s) == 0:
        return None
    return float(np.quantile(s, QUANTILE) * np.sqrt(np.median(np.diff(tb)))), len(s)


def estimate_noise(imu: ImuSamples) -> NoiseEstimate | None:
    """The white-noise densities of ``imu`` (module docstring) and their whiteness; None when
    the data is shorter than one window of MIN_WINDOW_SAMPLES samples."""
    t = (imu.t_ns - imu.t_ns[0]) * 1e-9
    if len(t) < MIN_WINDOW_SAMPLES + 2:
        return None
    dens, growth, windows = {}, {}, 0
    for name, x in (("accel_noise_density", imu.accel), ("gyro_noise_density", imu.gyro)):
        got = _density(t, x)
        if got is None:
            return None
        dens[name], windows = got
        wide = _density(t, x, WHITE_BLOCK)
        growth[name] = wide[0] / dens[name] if wide is not None and dens[name] > 0 else float("nan")
    return NoiseEstimate(dens["accel_noise_density"], dens["gyro_noise_density"], windows,
                         growth["accel_noise_density"], growth["gyro_noise_density"])


# A stated density this close (either way) to sqrt(rate) x the measured one, for both sensors
# alike, is a per-sample sigma given as a density (sigma_d = N sqrt(rate)). Densities inflated
# by hand (OpenVINS's configs advise x5-x10) read up to HAND_INFLATION x the measurement (x10
# with the estimator up to 17% low, as on a few seconds of data): judged only where
# sqrt(rate) / SIGMA_AS_DENSITY_TOL is above that (rates from ~190 Hz), so no inflation is
# taken for a unit error.
SIGMA_AS_DENSITY_TOL = 1.15
HAND_INFLATION = 12.0


def sigma_as_density_error(stated: ImuNoise, estimate: NoiseEstimate | None) -> str | None:
    """Why the stated densities are per-sample (discrete) sigmas: both are sqrt(rate) x the
    measured density, to within SIGMA_AS_DENSITY_TOL and alike, at a rate where no hand
    inflation reads so (HAND_INFLATION); None otherwise."""
    root = float(np.sqrt(stated.rate_hz))
    if estimate is None or root / SIGMA_AS_DENSITY_TOL <= HAND_INFLATION:
        return None
    if min(getattr(estimate, k) for k in DENSITIES) <= 0:
        return None
    if not all(estimate.white(k) for k in DENSITIES):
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


def _auto_source(stated: float, estimate: NoiseEstimate, k: str) -> str:
    """What imu.noise=auto takes for the density ``k``: 'measured' when the stated value is
    AUTO_RATIO or more from a white measurement; 'measured (a lower bound)' when it is AUTO_RATIO
    or more below a measurement that is only a lower bound (readings not white: the density is
    at least that); 'largest plausible' when the stated value is above what any real IMU has
    (plausibility.PLAUSIBLE_NOISE: a value no sensor has is no evidence, and the largest a real
    one has is the widest honest value) and the measurement does not refute it; else 'stated'."""
    measured = getattr(estimate, k)
    if estimate.white(k) and max(stated / measured, measured / stated) >= AUTO_RATIO:
        return "measured"
    if measured >= AUTO_RATIO * stated:
        return "measured (a lower bound)"
    if stated > PLAUSIBLE_NOISE[k][1] >= measured:
        return "largest plausible"
    return "stated"


def _ratio(stated: float, measured: float) -> float:
    """stated / measured; 1 when both are 0 (noise-free readings stated as such), inf when only
    the measured is."""
    if measured > 0:
        return stated / measured
    return 1.0 if stated == 0 else float("inf")


def noise_to_use(stated: ImuNoise, estimate: NoiseEstimate | None, mode: str) -> tuple[ImuNoise, dict, list[str]]:
    """(the noise a run uses, summary.json's imu_noise, warnings) for ``mode`` (imu.noise):
    'stated' the calibration's; 'estimated' the estimate's densities (the random walks
    stated); 'auto' per density :func:`_auto_source`. A density
    WARN_RATIO or more from its estimate gets one warning, saying what is used."""
    summary = {"stated": {k: getattr(stated, k) for k in (*DENSITIES, "accel_random_walk", "gyro_random_walk")},
               "estimated": None if estimate is None else {
                   **{k: getattr(estimate, k) for k in DENSITIES},
                   "white": {k: estimate.white(k) for k in DENSITIES},
                   "growth": {k: getattr(estimate, k.split("_")[0] + "_growth") for k in DENSITIES}},
               "mode": mode}
    if estimate is None:
        if mode == "estimated":
            raise VigraphError("imu.noise: estimated needs at least one second of IMU data to measure it from")
        summary["used"] = {**summary["stated"], "from": "stated (too little IMU data to measure it)"}
        return stated, summary, []
    if mode == "stated":
        source = dict.fromkeys(DENSITIES, "stated")
    elif mode == "estimated":
        source = dict.fromkeys(DENSITIES, "measured")
    else:
        source = {k: _auto_source(getattr(stated, k), estimate, k) for k in DENSITIES}
    value = {"stated": lambda k: getattr(stated, k), "measured": lambda k: getattr(estimate, k),
             "measured (a lower bound)": lambda k: getattr(estimate, k),
             "largest plausible": lambda k: PLAUSIBLE_NOISE[k][1]}
    used = dataclasses.replace(stated, **{k: value[source[k]](k) for k in DENSITIES})
    ratio = {k: _ratio(getattr(stated, k), getattr(estimate, k)) for k in DENSITIES}
    far = [k for k, r in ratio.items() if r == 0 or max(r, 1 / r) >= WARN_RATIO]  # a noise of 0 is infinitely far
    warnings = []
    if far:
        warnings.append("stated IMU noise differs from the noise measured in the readings: " + "; ".join(
            f"{k} {getattr(stated, k):.3g} stated, {getattr(estimate, k):.3g} measured ({ratio[k]:.3g}x"
            f"{'' if estimate.white(k) else ', readings not white: a lower bound'}; {getattr(used, k):.3g} used, "
            f"{source[k]})" for k in far) + f" (imu.noise: {mode})")
    summary["used"] = {**{k: getattr(used, k) for k in summary["stated"]}, "from": source}
    return used, summary, warnings
