"""Simulated feature tracking: which landmarks a camera sees, and tracks as a KLT tracker
would report them.

A landmark is visible in a frame when it is in front of the camera (depth > min_depth), within
range, projects inside the image (minus a border) by a projection that round-trips (radial
distortion folds far-off rays back into the image; those are refused), and the ray to it is
not blocked by a surface. Tracks continue while their landmark stays visible, up to a maximum
length, and end at random with ``dropout_prob`` per frame; free slots up to ``max_features``
are filled with new tracks on randomly chosen visible landmarks. A landmark that lost its
track is re-detected under a NEW id (ids are never reused). Outlier tracks drift away from
their landmark by a random walk of ``outlier_step_px`` per frame; a gross outlier is one
observation displaced by ``gross_outlier_px`` in a random direction (the rest of its track is
unaffected).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...camera import in_image, project, unproject
from ...config import CameraSimConfig
from ...types import CameraModel, FeatureTracks
from .motion import SplineMotion
from .world import Occluder, World

# A projection whose un-projection differs from the true ray by more than this [rad] is a
# fold of the distortion polynomial, not a real image point.
FOLD_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class SimTracks:
    """Tracks plus their truth: track_landmark (T,) landmark index of each track id
    0..T-1, track_outlier (T,) bool. (An id whose first observation left the image has no
    rows in the tracks; ids stay unique.)"""

    tracks: FeatureTracks
    track_landmark: np.ndarray
    track_outlier: np.ndarray


def camera_poses(motion: SplineMotion, cam: CameraModel, t_ns: np.ndarray):
    """(R_W_C (F, 3, 3), p_W_C (F, 3)) of the camera at t_ns."""
    t = motion.t_rel(t_ns)
    R_W_B = motion.rotation(t)
    p_W_B = motion.position(t)
    R_W_C = R_W_B @ cam.T_B_C[:3, :3]
    p_W_C = p_W_B + R_W_B @ cam.T_B_C[:3, 3]
    return R_W_C, p_W_C


def visible_landmarks(cam: CameraModel, R_W_C, p_W_C, landmarks, occluder: Occluder,
                      min_depth: float, max_range: float, border: float,
                      use_occlusion: bool = True):
    """(indices (k,), true pixels (k, 2)) of the landmarks visible from one camera pose."""
    d_W = landmarks - p_W_C
    dist = np.linalg.norm(d_W, axis=1)
    p_C = d_W @ R_W_C
    ok = (dist <= max_range) & (dist > 0)
    if cam.distortion != "equidistant":
        ok &= p_C[:, 2] > min_depth
    else:
        ok &= np.linalg.norm(p_C, axis=1) > min_depth
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return idx, np.zeros((0, 2))
    uv = project(cam, p_C[idx])
    good = in_image(cam, uv, border)
    if good.any():
        ray = p_C[idx[good]] / dist[idx[good], None]
        back = unproject(cam, uv[good])
        sin_err = np.linalg.norm(np.cross(ray, back), axis=1)
        good[np.flatnonzero(good)] = (sin_err < FOLD_TOL) & (np.sum(ray * back, axis=1) > 0)
    idx, uv = idx[good], uv[good]
    if use_occlusion and idx.size:
        vis = occluder.visible(p_W_C, landmarks[idx])
        idx, uv = idx[vis], uv[vis]
    return idx, uv


# Fixed-point steps for a rolling shutter's pixel (the row fixes the time, the time the row):
# each step shrinks the row's error by the image's speed times the line delay (~1e-2).
ROW_ITERATIONS = 4


def rolling_shutter_pixels(motion: SplineMotion, cam: CameraModel, t_ns: int, points: np.ndarray,
                           uv: np.ndarray) -> np.ndarray:
    """The pixels (k, 2) of world ``points`` (k, 3) seen by a rolling shutter (cam.readout_s) in
    the frame stamped t_ns: row v captured at t_ns + v * line delay, solved by fixed point from
    ``uv`` (the frame time's pixels)."""
    from ...rolling_shutter import row_times_s
    for _ in range(ROW_ITERATIONS):
        R, p = camera_poses(motion, cam, int(t_ns) + np.round(row_times_s(cam, uv) * 1e9).astype(np.int64))
        uv = project(cam, np.einsum("kji,kj->ki", R, points - p))
    return uv


def simulate_tracks(motion: SplineMotion, cam: CameraModel, world: World, frame_t_ns: np.ndarray,
                    cfg: CameraSimConfig, pixel_noise: float, max_range: float,
                    rng: np.random.Generator, noisy: bool = True) -> SimTracks:
    """Feature tracks over the frames (see the module docstring for the rules); with a rolling
    shutter (cam.readout_s > 0) each pixel is the point seen from the pose at its row's time
    (:func:`rolling_shutter_pixels`; visibility decided at the frame time)."""
    occluder = Occluder(world) if cfg.occlusion else None
    R_W_C, p_W_C = camera_poses(motion, cam, frame_t_ns)
    active: dict[int, list] = {}  # landmark -> [track id, length, outlier offset or None]
    track_landmark: list[int] = []
    track_outlier: list[bool] = []
    obs_f, obs_id, obs_uv = [], [], []
    outlier_rate = cfg.outlier_rate if noisy else 0.0
    sigma = pixel_noise if noisy else 0.0
    # gross outliers from their own stream: the same scenario with and without them has the
    # same pixel noise and the same tracks
    gross = cfg.gross_outlier_rate if noisy else 0.0
    gross_rng = rng.spawn(1)[0] if gross > 0 else None
    for f in range(len(frame_t_ns)):
        idx, uv = visible_landmarks(cam, R_W_C[f], p_W_C[f], world.landmarks, occluder,
                                    cfg.min_depth, max_range, cfg.border_px,
                                    use_occlusion=occluder is not None)
        if cam.readout_s > 0 and len(idx):
            uv = rolling_shutter_pixels(motion, cam, int(frame_t_ns[f]), world.landmarks[idx], uv)
            inside = in_image(cam, uv, cfg.border_px)
            idx, uv = idx[inside], uv[inside]
        true_uv = dict(zip(idx.tolist(), uv))
        ended = set()
        for lm in list(active):
            state = active[lm]
            if (lm not in true_uv
                    or (cfg.track_max_length and state[1] >= cfg.track_max_length)
                    or (noisy and cfg.dropout_prob > 0 and rng.random() < cfg.dropout_prob)):
                del active[lm]
                ended.add(lm)
        free = cfg.max_features - len(active)
        if free > 0:
            cand = np.array([lm for lm in idx.tolist() if lm not in active and lm not in ended],
                            dtype=int)
            if cand.size > free:
                cand = rng.choice(cand, size=free, replace=False)
            for lm in cand.tolist():
                is_out = bool(outlier_rate > 0 and rng.random() < outlier_rate)
                active[lm] = [len(track_landmark), 0, np.zeros(2) if is_out else None]
                track_landmark.append(lm)
                track_outlier.append(is_out)
        for lm in sorted(active, key=lambda k: active[k][0]):
            state = active[lm]
            z = true_uv[lm].copy()
            if state[2] is not None:
                if state[1] > 0:
                    state[2] = state[2] + rng.normal(0.0, cfg.outlier_step_px, 2)
                z = z + state[2]
            if sigma > 0:
                z = z + rng.normal(0.0, sigma, 2)
            if gross_rng is not None and gross_rng.random() < gross:
                a = gross_rng.uniform(0.0, 2 * np.pi)
                z_out = z + cfg.gross_outlier_px * np.array([np.cos(a), np.sin(a)])
                if in_image(cam, z_out[None])[0]:  # (one that left the image would end the track)
                    z = z_out
            if not in_image(cam, z[None])[0]:
                del active[lm]  # the tracker loses a feature that leaves the image
                continue
            state[1] += 1
            obs_f.append(f)
            obs_id.append(state[0])
            obs_uv.append(z)
    tracks = FeatureTracks(frame_t_ns, np.array(obs_f, dtype=np.int64),
                           np.array(obs_id, dtype=np.int64),
                           np.array(obs_uv, dtype=float).reshape(-1, 2))
    return SimTracks(tracks, np.array(track_landmark, dtype=np.int64),
                     np.array(track_outlier, dtype=bool))


def rig_camera(cam: CameraModel, k: int, baseline_m: float, scale: float = 1.0) -> CameraModel:
    """Camera k of a rig: ``cam`` moved k * ``baseline_m`` along its own x axis (to its right),
    looking the same way, with the same distortion and flaws; its image ``scale`` times cam's in
    each direction (the pinhole's focal lengths and principal point with it: the same field of
    view; 1 gives cam's intrinsics exactly)."""
    import dataclasses
    T_C0_Ck = np.eye(4)
    T_C0_Ck[0, 3] = k * baseline_m
    out = dataclasses.replace(cam, T_B_C=cam.T_B_C @ T_C0_Ck)
    if scale == 1.0:
        return out
    return dataclasses.replace(out, width=max(1, int(round(cam.width * scale))),
                               height=max(1, int(round(cam.height * scale))), fx=cam.fx * scale,
                               fy=cam.fy * scale, cx=cam.cx * scale, cy=cam.cy * scale)


def rig_tracks(motion: SplineMotion, cam: CameraModel, world: World, frame_t_ns: np.ndarray,
                   first: SimTracks, cfg: CameraSimConfig, pixel_noise: float, max_range: float,
                   rng: np.random.Generator, noisy: bool = True) -> FeatureTracks:
    """What a stereo matcher finds of the first camera's tracks in another camera ``cam`` of the
    rig (frames at the same times): every observation whose landmark ``cam`` sees (the rules of
    :func:`visible_landmarks`, a rolling shutter's rows as in :func:`simulate_tracks`) under the
    same track id, at its true pixel plus ``pixel_noise``; an outlier track has no match (a
    drifting feature fails a left-right back-check)."""
    occluder = Occluder(world) if cfg.occlusion else None
    R_W_C, p_W_C = camera_poses(motion, cam, frame_t_ns)
    sigma = pixel_noise if noisy else 0.0
    obs_f, obs_id, obs_uv = [], [], []
    for f in range(len(frame_t_ns)):
        ids, _ = first.tracks.at_frame(f)
        keep = ~first.track_outlier[ids]
        ids = ids[keep]
        if not len(ids):
            continue
        idx, uv = visible_landmarks(cam, R_W_C[f], p_W_C[f], world.landmarks, occluder, cfg.min_depth,
                                    max_range, cfg.border_px, use_occlusion=occluder is not None)
        if cam.readout_s > 0 and len(idx):
            uv = rolling_shutter_pixels(motion, cam, int(frame_t_ns[f]), world.landmarks[idx], uv)
        seen = dict(zip(idx.tolist(), uv))
        for i in ids.tolist():
            z = seen.get(int(first.track_landmark[i]))
            if z is None:
                continue
            if sigma > 0:
                z = z + rng.normal(0.0, sigma, 2)
            if in_image(cam, z[None], cfg.border_px)[0]:
                obs_f.append(f)
                obs_id.append(i)
                obs_uv.append(z)
    return FeatureTracks(frame_t_ns, np.array(obs_f, dtype=np.int64), np.array(obs_id, dtype=np.int64),
                         np.array(obs_uv, dtype=float).reshape(-1, 2))
