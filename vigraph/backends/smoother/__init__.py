"""GTSAM smoother seeded by the closed form: IMU preintegration (CombinedImuFactor) and smart
projection factors in iSAM2, an incremental fixed-lag smoother, or a batch Levenberg-Marquardt
solve. This subpackage is the only place in vigraph that imports gtsam."""

from __future__ import annotations

import time

import numpy as np

from ...config import SmootherConfig
from ...errors import VigraphError
from ...types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from ..seed import Seed
from .runner import Smoother, SmootherOutput, select_keyframes

MODES = ("isam2", "fixed-lag", "batch")


def run_smoother(imu: ImuSamples, noise: ImuNoise, camera: CameraModel, tracks: FeatureTracks,
                 seed: Seed, start_frame: int, last_frame: int, gravity: float,
                 cfg: SmootherConfig, progress=None) -> SmootherOutput:
    """Run from ``start_frame`` (whose time is the seed's) to ``last_frame``; in batch mode the
    frames from 0 are used too. Returns one state per camera frame."""
    if cfg.mode not in MODES:
        raise VigraphError(f"smoother.mode {cfg.mode!r} is not one of {', '.join(MODES)}")
    sm = Smoother(imu, noise, camera, tracks, gravity, cfg)
    first = 0 if cfg.mode == "batch" else start_frame
    kfs = select_keyframes(tracks, start_frame, last_frame, cfg)
    if cfg.mode == "batch" and start_frame > first:
        before = select_keyframes(tracks, first, start_frame, cfg)
        kfs = np.concatenate([before[:-1], kfs])
    j0 = int(np.searchsorted(kfs, start_frame))
    started = time.perf_counter()
    inc_cfg = cfg
    if cfg.mode == "batch":  # the warm start: iSAM2 without covariances
        import dataclasses
        inc_cfg = dataclasses.replace(cfg, mode="isam2", covariances=False)
        sm.cfg = inc_cfg
    out = sm.run(seed, kfs[j0:], progress)
    est = {j0 + j: v for j, v in out["est"].items()}
    covs = {j0 + j: v for j, v in out["covs"].items()}
    stats = dict(sm.stats)
    stats["incremental_s"] = time.perf_counter() - started
    if cfg.mode == "batch":
        sm.cfg = cfg
        t = time.perf_counter()
        b = sm.batch(seed, kfs, j0, out["est"])
        est, covs = b["est"], b["covs"]
        stats.update(batch_s=time.perf_counter() - t, batch_error_before=b["error_before"],
                     batch_error_after=b["error_after"])
    stats["keyframes"] = int(len(kfs))
    traj = _per_frame(sm, tracks, kfs, est, covs)
    return SmootherOutput(traj, kfs, stats)


def _per_frame(sm: Smoother, tracks: FeatureTracks, kfs, est, covs) -> Trajectory:
    """Keyframe estimates, and IMU predictions from the previous keyframe for the frames
    between them."""
    t = tracks.frame_t_ns
    rows_t, P, R, Vs, bg, ba, C = [], [], [], [], [], [], []
    have_cov = len(covs) == len(est) and len(covs) > 0
    js = sorted(est)
    for a, j in enumerate(js):
        nav, b = est[j]
        end = int(kfs[js[a + 1]]) if a + 1 < len(js) else int(kfs[j]) + 1
        for f in range(int(kfs[j]), end):
            if f == kfs[j]:
                n = nav
            else:
                n = sm.stream.preintegrate(int(t[kfs[j]]), int(t[f]), b).predict(nav, b)
            rows_t.append(t[f])
            P.append(n.pose().translation())
            R.append(n.pose().rotation().matrix())
            Vs.append(n.velocity())
            ba.append(b.accelerometer())
            bg.append(b.gyroscope())
            if have_cov:
                C.append(covs[j])
    return Trajectory(np.array(rows_t, dtype=np.int64), np.array(P), np.array(R), np.array(Vs),
                      np.array(bg), np.array(ba), np.array(C) if have_cov else None)
