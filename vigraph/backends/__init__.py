"""Back-ends behind one interface (base.py): the GTSAM smoother (smoother/, the only package
that imports gtsam), the MSCKF (msckf/), the MSCKF as a factor graph (graph_msckf/) and IMU
dead reckoning (imu_only.py), each registered under its name."""

from .base import (BackendInput, BackendOutput, BackendSpec, BackendStats, backend_names,
                   get_backend, register_backend)

__all__ = ["BackendInput", "BackendOutput", "BackendSpec", "BackendStats", "backend_names",
           "get_backend", "register_backend"]
