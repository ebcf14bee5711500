"""Arrays as the compiled kernels (numba) take them."""

from __future__ import annotations

import numpy as np


def kernel_array(a, dtype=float) -> np.ndarray:
    """``a`` as a C-contiguous, writable array of ``dtype`` (a copy only when it is not one):
    numba compiles a kernel once per argument type, and a read-only or strided view is another
    type - a second compile of ~0.5-1 s on a first run (issue 44 item 2)."""
    return np.require(a, dtype, ("C", "W"))
