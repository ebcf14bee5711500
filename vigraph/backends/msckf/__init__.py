"""The multi-state-constraint Kalman filter of Mourikis & Roumeliotis (ICRA 2007), numpy/scipy
only (no gtsam): propagation.py (eq. 7-13), measurement.py (eq. 18-30, appendix 34-40),
filter.py (augmentation eq. 14-16, update triggers section 3.5, Joseph update eq. 31-33)."""

from .filter import Msckf, MsckfConfig, run_msckf

__all__ = ["Msckf", "MsckfConfig", "run_msckf"]
