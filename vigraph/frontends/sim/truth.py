"""The truth behind a rendered dataset's feature tracks: where each tracked pixel really is.

A track's first observation (frame k0, raw pixel z0) defines its 3-D point: the ray of z0 from
the camera's true pose at that pixel's capture time (the frame's capture time, plus the row's
line delay with a rolling shutter), cast against the world, X = p + t_hit R r(z0). Every later
observation (frame k, pixel z) is compared with X projected from the true pose at its own
capture time: e = |z - project(X)| [px]. A tracker that drifts, or jumps to another point,
shows it in e; an observation with e above a threshold (a few pixels) is an outlier.
"""

from __future__ import annotations

import numpy as np

from ...camera import project, unproject
from ...types import FeatureTracks
from .render import row_poses
from .world import Occluder


def tracking_errors(result, tracks: FeatureTracks) -> np.ndarray:
    """(M,) reprojection error [px] of every observation of ``tracks`` (rows ordered as the
    tracks' observations) against the rendered truth of SimResult ``result`` (module
    docstring); 0 for first observations, NaN where the first ray hits nothing."""
    cam = result.camera
    cfg = result.config.camera
    delay_ns = cfg.line_delay_us * 1e3 if result.config.noise else 0.0
    frame_index = {int(t): k for k, t in enumerate(result.frame_t_ns)}
    cap = np.array([result.capture_t_ns[frame_index[int(t)]] for t in tracks.frame_t_ns], np.int64)
    t_obs = cap[tracks.frame_idx] + np.round(tracks.uv[:, 1] * delay_ns).astype(np.int64)
    R, p = row_poses(result.motion, cam.T_B_C, t_obs)
    order = np.lexsort((tracks.frame_idx, tracks.track_id))
    tid = tracks.track_id[order]
    first = np.r_[True, tid[1:] != tid[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(tid)), 0))  # index of each track's first row
    f_rows = order[first]
    rays_W = np.einsum("nij,nj->ni", R[f_rows], unproject(cam, tracks.uv[f_rows]))
    dist = Occluder(result.world).distances(p[f_rows], rays_W)
    X_first = p[f_rows] + dist[:, None] * rays_W
    X = np.empty((len(tid), 3))
    X[first] = X_first
    X = X[start]                                   # every row: its track's point
    p_C = np.einsum("nji,nj->ni", R[order], X - p[order])
    err = np.full(len(tid), np.nan)
    ok = np.isfinite(p_C).all(1) & (p_C[:, 2] > 1e-3)
    err[ok] = np.linalg.norm(project(cam, p_C[ok]) - tracks.uv[order][ok], axis=1)
    err[first] = 0.0
    out = np.empty_like(err)
    out[order] = err
    return out
