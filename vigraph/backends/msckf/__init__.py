"""The multi-state-constraint Kalman filter of Mourikis & Roumeliotis (ICRA 2007), numpy/scipy
only (no gtsam): propagation.py (eq. 7-13), measurement.py (eq. 18-30, appendix 34-40),
state.py (the covariance form of the uncertainty: eq. 12, 14-16, 31-33), filter.py (the loop:
augmentation, update triggers section 3.5). Registered as the ``msckf`` back-end; importing
this package loads none of the filter (filter.py is imported when the back-end runs)."""

from ..base import BackendInput, BackendOutput, register_backend


@register_backend("msckf", section="msckf", reads=("camera",), offset_pass=False, estimates_extrinsics=True,
                  describe=lambda c: {"fej": c.fej, "fej_measurement": c.fej_measurement},
                  help="the MSCKF (EKF, covariance form)")
def run(inp: BackendInput) -> BackendOutput:
    """The ``msckf`` back-end (filter.run_msckf)."""
    from .filter import run_msckf
    return run_msckf(inp)
