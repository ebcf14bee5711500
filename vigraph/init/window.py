"""The observations of one initialisation window: bearings of the features seen in it.

A window is a list of camera frames (indices into FeatureTracks.frame_t_ns). A feature takes
part when it is observed in at least ``min_track_length`` of them (two views give its depth;
more make it useful); the ``max_features`` longest such tracks are kept. Pixels are
un-projected to unit bearings in the camera frame, so every camera model enters the same way.

A rig (issue 45; docs/closed_form.md "A rig of cameras"): camera k's observations enter in the
first camera's frame C0. Its point p_Ck = R_CkC0 (p_C0 - c_k), c_k = p_C0Ck its centre in C0,
and a tangent u of its bearing b gives u^T p_Ck = 0 <=> (R_C0Ck u)^T (p_C0 - c_k) = 0: the
bearing rotated into C0, b' = R_C0Ck b, with its tangents, and the constant u'^T c_k on the
right-hand side of its rows (linear_system.build_rows). So every equation keeps the first
camera's form; an observation's ``obs_center`` is c_k (0 for the first camera).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..camera import unproject
from ..geometry import tangent_basis
from ..inertial import readings_at
from ..rolling_shutter import row_times_s
from ..types import CameraModel, FeatureTracks, ImuSamples


@dataclass(frozen=True, eq=False)
class Window:
    """frame_t_ns (n,); feature_ids (N_f,); per observation (sorted by feature, then frame):
    obs_feature (m,) index into feature_ids, obs_frame (m,) index into frame_t_ns,
    bearing (m, 3) unit vectors in the camera frame; T_B_C (4, 4); pixel_sigma_rad: the
    angular sigma of one observation."""

    frame_t_ns: np.ndarray
    feature_ids: np.ndarray
    obs_feature: np.ndarray
    obs_frame: np.ndarray
    bearing: np.ndarray
    T_B_C: np.ndarray
    pixel_sigma_rad: float
    # rolling shutter (docs/closed_form.md "Rolling shutter"): each observation's row delay
    # after its frame's time [s] (m,), and the IMU's raw reading [gyro, accel] (m, 6) halfway
    # through it; None for a global shutter
    obs_dt: np.ndarray | None = None
    obs_imu: np.ndarray | None = None
    # a rig: each observation's camera (m,) (0 the first) and that camera's centre in the first
    # camera's frame (m, 3) [m] (module docstring); None for one camera
    obs_camera: np.ndarray | None = None
    obs_center: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        """Frames in the window."""
        return len(self.frame_t_ns)

    @property
    def n_features(self) -> int:
        """Features in the window."""
        return len(self.feature_ids)

    @property
    def feature_starts(self) -> np.ndarray:
        """Start index of each feature's observations (for np.add.reduceat)."""
        return np.searchsorted(self.obs_feature, np.arange(self.n_features))

    @cached_property
    def directions(self) -> np.ndarray:
        """U3 (m, 3, 3): the two tangents of every measured bearing and the bearing itself
        (computed once per window: the refinement's rows at every gyro bias use them)."""
        return np.concatenate([tangent_basis(self.bearing), self.bearing[:, None, :]], axis=1)

    def subset(self, keep: np.ndarray) -> "Window":
        """The window restricted to the features where ``keep`` (N_f,) is true."""
        new_index = np.cumsum(keep) - 1
        m = keep[self.obs_feature]
        return self.observations(m, self.feature_ids[keep], new_index[self.obs_feature[m]])

    def observations(self, m: np.ndarray, feature_ids: np.ndarray, obs_feature: np.ndarray) -> "Window":
        """The window with the observations where ``m`` (m,) is true, of the features
        ``feature_ids`` (``obs_feature``: each kept observation's index into them)."""
        def pick(a):
            return None if a is None else a[m]
        return Window(self.frame_t_ns, feature_ids, obs_feature, self.obs_frame[m], self.bearing[m], self.T_B_C,
                      self.pixel_sigma_rad, pick(self.obs_dt), pick(self.obs_imu), pick(self.obs_camera),
                      pick(self.obs_center))

    @property
    def first_camera(self) -> np.ndarray:
        """(m,) bool: the observations of the first camera (all of them without a rig)."""
        return np.ones(len(self.obs_frame), bool) if self.obs_camera is None else self.obs_camera == 0


def make_window(tracks: FeatureTracks, camera: CameraModel, frames: np.ndarray,
                pixel_noise_px: float, min_track_length: int = 3,
                max_features: int | None = None, imu: ImuSamples | None = None, rig: tuple = ()) -> Window:
    """Collect the observations of ``frames`` (indices into tracks.frame_t_ns). With a rolling
    shutter (camera.readout_s > 0) and ``imu``: each observation's row delay and the IMU's
    reading halfway through it (Window.obs_dt, obs_imu). ``rig``: the other cameras of a rig,
    (CameraModel, FeatureTracks on these frames) each: their observations too, in the first
    camera's frame (module docstring); a feature's count is over every camera's."""
    if not pixel_noise_px > 0:
        from ..errors import ConfigError
        raise ConfigError(f"pixel_noise must be > 0 px (it weights the equations), got {pixel_noise_px}")
    frames = np.asarray(frames, dtype=np.int64)
    if rig:
        return _rig_window(tracks, camera, frames, pixel_noise_px, min_track_length, max_features, imu, rig)
    tid, fr, uv = tracks.in_frames(frames)
    ids = _chosen_features(tid, min_track_length, max_features)
    keep = np.isin(tid, ids)
    tid, fr, uv = tid[keep], fr[keep], uv[keep]
    order = np.lexsort((fr, tid))
    tid, fr, uv = tid[order], fr[order], uv[order]
    feat = np.searchsorted(ids, tid)
    bearing = unproject(camera, uv) if len(uv) else np.zeros((0, 3))
    f = 0.5 * (camera.fx + camera.fy)
    frame_t_ns = tracks.frame_t_ns[frames]
    obs_dt = obs_imu = None
    if camera.readout_s > 0 and imu is not None and len(uv):
        obs_dt = row_times_s(camera, uv)
        obs_imu = _halfway_readings(imu, frame_t_ns, fr, obs_dt)
    return Window(frame_t_ns, ids, feat, fr, bearing, camera.T_B_C, float(pixel_noise_px) / f, obs_dt, obs_imu)


def _chosen_features(tid: np.ndarray, min_track_length: int, max_features: int | None) -> np.ndarray:
    """The feature ids (sorted) a window keeps of its observations' ids ``tid``: those observed
    at least max(2, ``min_track_length``) times, the ``max_features`` most observed of them."""
    ids, counts = np.unique(tid, return_counts=True)
    good = counts >= max(2, min_track_length)
    ids, counts = ids[good], counts[good]
    if max_features is not None and len(ids) > max_features:
        order = np.lexsort((ids, -counts))[:max_features]
        ids = np.sort(ids[order])
    return ids


def _halfway_readings(imu: ImuSamples, frame_t_ns: np.ndarray, fr: np.ndarray, obs_dt: np.ndarray) -> np.ndarray:
    """The IMU's raw reading (m, 6) halfway through each observation's row delay (Window.obs_imu)."""
    return readings_at(imu, frame_t_ns[fr] + np.round(0.5e9 * obs_dt).astype(np.int64))


def _rig_window(tracks: FeatureTracks, camera: CameraModel, frames: np.ndarray, pixel_noise_px: float,
                min_track_length: int, max_features: int | None, imu: ImuSamples | None, rig: tuple) -> Window:
    """make_window over every camera of a rig (module docstring): the observations sorted by
    feature, frame and camera; the features and their selection as make_window's, counted
    over all the cameras' observations."""
    cams = [camera] + [cam for cam, _ in rig]
    parts = [tracks.in_frames(frames)] + [tr.in_frames(frames) for _, tr in rig]
    tid = np.concatenate([p[0] for p in parts])
    fr = np.concatenate([p[1] for p in parts])
    uv = np.concatenate([p[2] for p in parts]).reshape(-1, 2)
    k = np.concatenate([np.full(len(p[0]), i, np.int64) for i, p in enumerate(parts)])
    ids = _chosen_features(tid, min_track_length, max_features)
    keep = np.isin(tid, ids)
    tid, fr, uv, k = tid[keep], fr[keep], uv[keep], k[keep]
    order = np.lexsort((k, fr, tid))
    tid, fr, uv, k = tid[order], fr[order], uv[order], k[order]
    T0_inv = np.linalg.inv(camera.T_B_C)
    bearing = np.zeros((len(uv), 3))
    center = np.zeros((len(uv), 3))
    obs_dt = np.zeros(len(uv)) if any(c.readout_s > 0 for c in cams) and imu is not None else None
    for i, cam in enumerate(cams):
        sel = k == i
        if not sel.any():
            continue
        if i == 0:
            bearing[sel] = unproject(cam, uv[sel])
        else:
            T_0k = T0_inv @ cam.T_B_C  # camera i in the first camera's frame
            bearing[sel] = unproject(cam, uv[sel]) @ T_0k[:3, :3].T
            center[sel] = T_0k[:3, 3]
        if obs_dt is not None and cam.readout_s > 0:
            obs_dt[sel] = row_times_s(cam, uv[sel])
    frame_t_ns = tracks.frame_t_ns[frames]
    obs_imu = _halfway_readings(imu, frame_t_ns, fr, obs_dt) if obs_dt is not None and len(uv) else None
    f = 0.5 * (camera.fx + camera.fy)
    return Window(frame_t_ns, ids, np.searchsorted(ids, tid), fr, bearing, camera.T_B_C, float(pixel_noise_px) / f,
                  obs_dt, obs_imu, k, center)
