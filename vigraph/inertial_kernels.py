"""The IMU layer's sequential kernel (numba): the chain of rotation steps R_(k+1) = R_k S_k
of vigraph.inertial.integrate_rotations. In numpy it is a Python loop of 3x3 products (about
1 ms for a 2 s window at 200 Hz, a fifth of the closed-form initialisation's time on real
hand-held data, docs/closed_form.md "Measured"); compiled it is a few microseconds. One
implementation: integrate_rotations calls it, nothing keeps a numpy copy."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def chain_rotations(R0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """R (G, 3, 3) with R[0] = R0 (3, 3) and R[k + 1] = R[k] @ steps[k] (steps (G-1, 3, 3))."""
    G = steps.shape[0] + 1
    R = np.empty((G, 3, 3))
    R[0] = R0
    for k in range(G - 1):
        for i in range(3):
            for j in range(3):
                R[k + 1, i, j] = (R[k, i, 0] * steps[k, 0, j] + R[k, i, 1] * steps[k, 1, j]
                                  + R[k, i, 2] * steps[k, 2, j])
    return R
