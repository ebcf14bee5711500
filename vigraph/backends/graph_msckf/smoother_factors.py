"""``graph_msckf.factors: smoother`` - the smoother's graph used as a filter.

The same keyframes, priors, CombinedImuFactor and smart projection factors as vigraph's
iSAM2 and fixed-lag smoothers (vigraph.backends.smoother.linear gives them linearised, so this
module imports no gtsam), each linearised ONCE at the current estimate; a smart factor's
linearisation IS the Schur complement of its landmark. Per keyframe j: the CombinedImuFactor
from j-1 (at the first, the seed's joint prior), linearised at the prediction; at rest a
zero-velocity factor; tracks that ended, and those seen by the oldest pose when the window of
``window`` poses is full, as smart factors; the window solved once (one Gauss-Newton step of
the linear factors = the Kalman update); velocity and bias of j-1 marginalised, and the oldest
pose when the window is exceeded (docs/graph_msckf.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass


from ...config import GraphMsckfConfig, SmootherConfig
from ...errors import ConfigError
from ...rig import StillSeen, rig_only_frames
from ..base import BackendInput, BackendOutput, BackendStats
from ...standstill import at_rest
from .info_window import InfoWindow


@dataclass(frozen=True)
class GraphMsckfStats(BackendStats):
    """graph-msckf's report: keyframes, smart factors used and degenerate, the window size,
    the factor source and the zero-velocity factors added."""

    keyframes: int = 0
    smart_factors: int = 0
    degenerate_factors: int = 0
    window: int = 0
    factors: str = "smoother"
    zero_velocity_updates: int = 0


def run_with_smoother_factors(inp: BackendInput, gcfg: GraphMsckfConfig, cfg: SmootherConfig) -> BackendOutput:
    """The loop of the module docstring from ``inp.first_frame`` to ``inp.last_frame``."""
    from ..smoother.linear import LinearizedKeyframes

    if gcfg.window < max(2, cfg.min_observations):
        raise ConfigError(f"graph_msckf.window {gcfg.window} must be at least smoother.min_observations "
                          f"({cfg.min_observations}): a track needs that many poses in the window")
    lin = LinearizedKeyframes(inp.imu, inp.noise, inp.camera, inp.tracks, inp.gravity, cfg, inp.rig)
    t = inp.tracks.frame_t_ns
    kfs = lin.keyframes(inp.first_frame, inp.last_frame)
    win = InfoWindow()
    obs: dict[int, list] = {}
    poses: list[int] = []          # keyframes whose pose is in the window, oldest first
    update_ms = []
    n_smart = n_degenerate = n_zupt = 0
    first_camera: dict = {}
    first_j = 0  # the newest keyframe the first camera took (a rig's frame of its own it did not)
    alone = rig_only_frames(inp.tracks, inp.rig)
    still_seen = StillSeen()
    alone_poses: set[int] = set()  # the window's keyframes of a rig's frames of their own
    for j in inp.each(range(len(kfs))):
        started = time.perf_counter()
        f = int(kfs[j])
        ids, z = lin.observations(f)
        here_alone = alone is not None and bool(alone[f])
        # the previous keyframe's first-camera pixels of the tracks still open (on a rig a
        # track's last measurement may be another camera's)
        previous = ({tid: o[-1][1][:2] for tid, o in obs.items() if o[-1][0] == j - 1} if not inp.rig else
                    {tid: px for tid, px in first_camera.items() if tid in obs and obs[tid][-1][0] >= first_j})
        zupt = gcfg.zupt and j > 0 and not here_alone and at_rest(
            inp.imu, int(t[kfs[first_j]]), int(t[f]), *lin.bias(), inp.gravity,
            previous, ids, z, gcfg.zupt_disparity_px)
        n_zupt += int(bool(zupt))
        factors = lin.add_keyframe(j, kfs, inp.seed, gcfg.zupt_sigma if zupt else None)
        for key, dim in lin.variables(j):
            win.add_variable(key, dim)
        poses.append(j)
        if here_alone:
            alone_poses.add(j)
        else:
            first_camera, first_j = dict(zip(ids.tolist(), z)), j
        all_ids, all_z = lin.measurements(f, ids, z)
        for tid, zz in zip(all_ids.tolist(), all_z):
            obs.setdefault(tid, []).append((j, zz))
        seen = still_seen(set(all_ids.tolist()), here_alone)
        # the window is counted in the first camera's keyframes (a rig's frames of their own on top)
        leaving = poses[0] if len(poses) - len(alone_poses) > gcfg.window else None
        use = [tid for tid, o in obs.items() if tid not in seen or (leaving is not None and o[0][0] == leaving)]
        for tid in use:
            o = obs.pop(tid)
            if len(o) >= cfg.min_observations:
                n_smart += 1
                lf = lin.smart(o)
                if lf is None:
                    n_degenerate += 1
                else:
                    factors.append(lf)
        win.add_jacobians(factors)  # one re-triangularisation per keyframe
        keys = [key for key, _ in lin.variables(j)]
        # the trailing block's covariance is cheap
        lin.retract(j, win.solve(), win.covariance(keys)[:9, :9] if cfg.covariances else None)
        # the previous keyframe's velocity and bias, and the pose leaving the window, go now
        # that this keyframe's factors (the IMU factor involves them) are in and solved
        gone = [key for key, _ in lin.variables(j - 1)[1:]] if j > 0 else []
        if leaving is not None:
            gone.append(lin.variables(leaving)[0][0])
            poses.pop(0)
            alone_poses.discard(leaving)
        win.marginalize(gone)
        update_ms.append((time.perf_counter() - started) * 1e3)
    stats = GraphMsckfStats(update_ms=tuple(update_ms), keyframes=int(len(kfs)), smart_factors=n_smart,
                            degenerate_factors=n_degenerate, window=gcfg.window, factors="smoother",
                            zero_velocity_updates=n_zupt, camera_updates=n_smart - n_degenerate)
    return BackendOutput(lin.trajectory(kfs), kfs, stats)
