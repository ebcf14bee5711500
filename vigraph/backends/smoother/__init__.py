"""GTSAM smoother seeded by the closed form: IMU preintegration (CombinedImuFactor) and smart
projection factors in iSAM2, an incremental fixed-lag smoother, or a batch Levenberg-Marquardt
solve (runner.py: the back-end; isam2.py, fixed_lag.py, batch_smoother.py: the strategies, the
first two on incremental.py's shared loop; factors.py: the factors; linear.py: the same
factors linearised once, for graph-msckf). This package is the only place in vigraph that imports
gtsam; importing it does not (the registration below loads runner.py when the back-end runs)."""

from ..base import BackendInput, BackendOutput, register_backend


@register_backend("smoother", section="smoother", reads=("camera", "msckf"), offset_pass=False, estimates_extrinsics=True,
                  describe=lambda c: {"mode": c.mode},
                  help="GTSAM smoother: iSAM2, fixed-lag or batch (smoother.mode)")
def run(inp: BackendInput) -> BackendOutput:
    """The ``smoother`` back-end (runner.run_smoother)."""
    from .runner import run_smoother
    return run_smoother(inp)
