"""Simulated IMU readings from a SplineMotion.

    gyro_k  = omega_B(t_k) + b_g(t_k) + n_g,   n_g ~ N(0, sigma_g^2 I), sigma_g = density_g / sqrt(dt)
    accel_k = R_W_B(t_k)^T (a_W(t_k) - g_W) + b_a(t_k) + n_a
    b_(k+1) = b_k + sigma_rw sqrt(dt) w_k,  w_k ~ N(0, I)          (bias random walk)

with the continuous-time densities of sensor.yaml (docs/architecture.md: discrete sigma =
density / sqrt(dt)).
"""

from __future__ import annotations

import numpy as np

from ...types import ImuNoise, ImuSamples
from .motion import SplineMotion


def simulate_imu(motion: SplineMotion, t_ns: np.ndarray, noise: ImuNoise, b_g0, b_a0,
                 gravity: float, rng: np.random.Generator, noisy: bool = True
                 ) -> tuple[ImuSamples, np.ndarray, np.ndarray]:
    """IMU samples at t_ns and the true biases (N, 3) each, gyro then accel."""
    t = motion.t_rel(t_ns)
    n = len(t)
    g_W = np.array([0.0, 0.0, -gravity])
    omega = motion.angular_velocity_body(t)
    force = motion.specific_force_body(t, g_W)
    b_g = np.broadcast_to(np.asarray(b_g0, float), (n, 3)).copy()
    b_a = np.broadcast_to(np.asarray(b_a0, float), (n, 3)).copy()
    if noisy:
        dt = np.diff(t, prepend=t[0])[:, None]
        b_g += np.cumsum(noise.gyro_random_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), 0)
        b_a += np.cumsum(noise.accel_random_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), 0)
        gyro = omega + b_g + noise.gyro_sigma_discrete * rng.standard_normal((n, 3))
        accel = force + b_a + noise.accel_sigma_discrete * rng.standard_normal((n, 3))
    else:
        gyro = omega + b_g
        accel = force + b_a
    return ImuSamples(np.asarray(t_ns, np.int64), gyro, accel), b_g, b_a
