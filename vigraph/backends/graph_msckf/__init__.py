"""The MSCKF as a factor graph (docs/graph_msckf.md): linear factors, landmarks and old
states marginalised, nothing ever relinearised, on a square-root information window
(info_window.py). Two factor sources (``graph_msckf.factors``):

* ``msckf`` - the EKF's own models and schedule, its uncertainty in information form
  (model.py, numpy only): equal to the EKF to 1e-8 (tests/test_graph_msckf.py);
* ``smoother`` - the smoother's keyframes and factors used as a filter (smoother_factors.py;
  the factors come linearised from vigraph.backends.smoother, the only gtsam user).

Registered as the ``graph-msckf`` back-end (section ``graph_msckf``; it reads ``smoother``
and ``msckf`` for the factors' settings)."""

from ..base import BackendInput, BackendOutput, register_backend


@register_backend("graph-msckf", section="graph_msckf", reads=("smoother", "msckf", "camera"),
                  describe=lambda c: {"factors": c.factors},
                  help="the MSCKF as a factor graph (graph_msckf.factors: smoother | msckf)")
def run(inp: BackendInput) -> BackendOutput:
    """The ``graph-msckf`` back-end: the factor source of ``inp.config.factors``, with BLAS on
    one thread as the MSCKF (its window's algebra is small: a contended thread pool made a 30 s
    run 3-4x slower on an idle machine and once 168 s against 2.9 s under load)."""
    from ..msckf.filter import single_blas_thread
    camera = inp.sections.get("camera")
    if camera is not None and camera.estimate_extrinsics:
        import warnings

        from ...errors import VigraphWarning
        warnings.warn("graph-msckf holds the camera-IMU extrinsics as given: camera.estimate_extrinsics is "
                      "estimated by the msckf and smoother back-ends (docs/camera_model.md)", VigraphWarning)
    with single_blas_thread():
        if inp.config.factors == "msckf":
            from .model import run_model
            return run_model(inp, inp.section("msckf"))
        from .smoother_factors import run_with_smoother_factors
        return run_with_smoother_factors(inp, inp.config, inp.section("smoother"))
