"""The ``smoother`` back-end (docs/smoother.md): :func:`run_smoother` runs the strategy of
``smoother.mode`` - iSAM2 (isam2.py), fixed-lag (fixed_lag.py) or batch (batch_smoother.py),
the first two on the shared loop of incremental.py - and returns its trajectory; each strategy
returns a SmootherResult (results.py)."""

from __future__ import annotations

import warnings

from ...config import SmootherConfig
from ...errors import VigraphWarning
from ..base import BackendInput, BackendOutput
from ..seed import naive_seed
from .batch_smoother import BatchSmoother
from .calibration import CameraCalibration
from .factors import KeyframeFactors
from .fixed_lag import FixedLagSmoother
from .isam2 import Isam2Smoother


STRATEGIES = {"isam2": Isam2Smoother, "fixed-lag": FixedLagSmoother, "batch": BatchSmoother}


def run_smoother(inp: BackendInput) -> BackendOutput:
    """The ``smoother`` back-end: the strategy of ``inp.config.mode`` from ``inp.first_frame``
    (batch: from frame 0) to ``inp.last_frame``; one state per camera frame. With
    ``use_init_priors: false`` the closed-form seed is replaced by :func:`naive_seed`."""
    cfg: SmootherConfig = inp.config
    seed = inp.seed if cfg.use_init_priors else naive_seed(inp.seed.state.t_ns)
    calib = calibration_of(inp)
    factors = KeyframeFactors(inp.imu, inp.noise, inp.camera, inp.tracks, inp.gravity, cfg, calib, inp.rig)
    for name, (stated, used) in factors.bias_walks_raised.items():
        warnings.warn(f"{name} {stated:.2g} raised to {used:.2g} in the smoother: below it GTSAM's Cholesky "
                      "can take a bias as undetermined, and the updates fail (factors.bias_walk_floor)",
                      VigraphWarning, stacklevel=2)
    seed_at = (lambda a, b: inp.seed_at(inp.tracks, inp.camera, a, b)) if inp.seed_at and cfg.use_init_priors else None
    extra = {"seed_at": seed_at, "start": inp.start} if cfg.mode == "batch" else {}
    if cfg.mode == "isam2" and inp.loops:
        extra = {"loops": inp.loops}
    result = STRATEGIES[cfg.mode](factors, cfg, **extra).run(seed, inp.first_frame, inp.last_frame, inp.each,
                                                             inp.observe)
    traj = factors.trajectory(result.keyframes, result.states, result.covariances)
    return BackendOutput(traj, result.keyframes, result.stats, track_status=result.track_status)


def calibration_of(inp: BackendInput) -> CameraCalibration | None:
    """The camera calibration the smoother estimates in its graph (calibration.py), as the run's
    ``camera`` section asks: the extrinsics (``estimate_extrinsics``) and the time offset
    (``estimate_time_offset``, prior msckf.time_offset_sigma); None when neither."""
    camera = inp.sections.get("camera")
    ext = td = None
    if camera is not None and camera.estimate_extrinsics:
        ext = camera.extrinsics_sigmas
    if camera is not None and camera.estimate_time_offset:
        msckf = inp.sections.get("msckf")
        td = msckf.time_offset_sigma if msckf is not None else 0.005
    if ext is None and td is None:
        return None
    return CameraCalibration(inp.camera.T_B_C, ext, td)
