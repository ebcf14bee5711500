"""Frozen data types passed between stages (frontend -> init -> backend -> eval).

numpy only. Every type validates itself on construction (shapes, finite values, strictly
increasing int64 nanosecond time) and stores read-only arrays, so a stage can never mutate
what another stage handed it. Frames and units follow docs/architecture.md: world W (z up), body B = IMU,
camera C, ``T_A_B`` maps B coordinates into A, time in int64 ns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Optional

import numpy as np

DISTORTION_MODELS = ("none", "radtan", "equidistant")
# Coefficient count per distortion model: radtan k1 k2 p1 p2 [k3]; equidistant k1..k4.
_N_COEFFS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}
# Tolerance on R^T R - I for a matrix to count as a rotation (file values carry ~1e-9).
ROTATION_TOL = 1e-6


def _frozen_array(value, name: str, dtype=float, shape: tuple | None = None,
                  finite: bool = True) -> np.ndarray:
    """Copy to a read-only array, checking shape (None entries = any length) and finiteness."""
    arr = np.array(value, dtype=dtype, copy=True)
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}: non-finite value at index {tuple(int(i) for i in bad)}")
    arr.setflags(write=False)
    return arr


def _time_array(value, name: str, strictly_increasing: bool = True) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{name}: timestamps must be integer nanoseconds, got dtype {arr.dtype}")
    arr = _frozen_array(arr, name, dtype=np.int64, shape=(None,))
    if strictly_increasing and arr.size > 1:
        d = np.diff(arr)
        if np.any(d <= 0):
            i = int(np.argmax(d <= 0)) + 1
            raise ValueError(f"{name}: not strictly increasing at index {i} "
                             f"({arr[i - 1]} then {arr[i]})")
    return arr


def _check_rotations(R: np.ndarray, name: str) -> None:
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(initial=0.0)
    if err > ROTATION_TOL:
        raise ValueError(f"{name}: not a rotation (|R^T R - I| = {err:.2e})")
    if R.size and np.any(np.linalg.det(R) < 0):
        raise ValueError(f"{name}: reflection (det < 0)")


def _set(obj, name, value):
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, eq=False)
class ImuGap:
    """A stretch (t0_ns, t1_ns) [ns] of an IMU stream whose readings were not measured (a gap
    in the stream, or a sensor clipped at its range) and were filled in (vigraph/imu_gaps.py),
    with the 1-sigma of the true readings' departure from the fill over it: ``accel_sigma``
    [m/s^2], ``gyro_sigma`` [rad/s]. The back-ends integrate across it with the noise density
    raised to sqrt(density^2 + sigma^2 T) (T its length): the uncertainty of readings nobody
    measured."""

    t0_ns: int
    t1_ns: int
    accel_sigma: float
    gyro_sigma: float

    def __post_init__(self):
        _set(self, "t0_ns", int(self.t0_ns))
        _set(self, "t1_ns", int(self.t1_ns))
        if self.t1_ns <= self.t0_ns:
            raise ValueError(f"ImuGap: t1_ns {self.t1_ns} must follow t0_ns {self.t0_ns}")
        for name in ("accel_sigma", "gyro_sigma"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"ImuGap.{name}: must be finite and >= 0, got {v}")
            _set(self, name, v)

    @property
    def length_s(self) -> float:
        """Its length [s]."""
        return (self.t1_ns - self.t0_ns) * 1e-9


@dataclass(frozen=True, eq=False)
class ImuSamples:
    """IMU readings in the body frame B.

    t_ns : (N,) int64 strictly increasing [ns]; gyro : (N, 3) [rad/s]; accel : (N, 3) specific
    force [m/s^2] (at rest it reads +g upwards); gaps : the stretches whose readings were filled
    in, not measured (:class:`ImuGap`, in time order; none for a complete stream).
    """

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gaps: tuple = ()

    def __post_init__(self):
        _set(self, "t_ns", _time_array(self.t_ns, "ImuSamples.t_ns"))
        n = len(self.t_ns)
        _set(self, "gyro", _frozen_array(self.gyro, "ImuSamples.gyro", shape=(n, 3)))
        _set(self, "accel", _frozen_array(self.accel, "ImuSamples.accel", shape=(n, 3)))
        gaps = tuple(self.gaps)
        if any(not isinstance(g, ImuGap) for g in gaps):
            raise ValueError("ImuSamples.gaps: ImuGap entries expected")
        if any(a.t1_ns > b.t0_ns for a, b in zip(gaps, gaps[1:])):
            raise ValueError("ImuSamples.gaps: overlapping or out of order")
        _set(self, "gaps", gaps)

    def __len__(self) -> int:
        return len(self.t_ns)

    def slice_time(self, t0_ns: int, t1_ns: int) -> "ImuSamples":
        """Samples with t0_ns <= t <= t1_ns (a new object), with the gaps that overlap them."""
        m = (self.t_ns >= t0_ns) & (self.t_ns <= t1_ns)
        return ImuSamples(self.t_ns[m], self.gyro[m], self.accel[m],
                          tuple(g for g in self.gaps if g.t1_ns > t0_ns and g.t0_ns < t1_ns))

    def gap_overlap(self, t0_ns: int, t1_ns: int) -> list[tuple["ImuGap", float]]:
        """[(gap, seconds of it inside [t0_ns, t1_ns])] for the gaps that overlap the interval."""
        out = []
        for g in self.gaps:
            ov = min(g.t1_ns, t1_ns) - max(g.t0_ns, t0_ns)
            if ov > 0:
                out.append((g, ov * 1e-9))
        return out


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise (as in sensor.yaml).

    gyro_noise_density [rad/s/sqrt(Hz)], accel_noise_density [m/s^2/sqrt(Hz)],
    gyro_random_walk [rad/s^2/sqrt(Hz)], accel_random_walk [m/s^3/sqrt(Hz)], rate_hz [Hz].
    A discrete sample's sigma is density / sqrt(dt) = density * sqrt(rate).
    """

    gyro_noise_density: float
    accel_noise_density: float
    gyro_random_walk: float
    accel_random_walk: float
    rate_hz: float

    def __post_init__(self):
        for name in ("gyro_noise_density", "accel_noise_density", "gyro_random_walk",
                     "accel_random_walk", "rate_hz"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"ImuNoise.{name}: must be finite and >= 0, got {v}")
            _set(self, name, v)
        if self.rate_hz <= 0:
            raise ValueError("ImuNoise.rate_hz: must be > 0")

    @property
    def gyro_sigma_discrete(self) -> float:
        """Per-sample gyro white-noise sigma [rad/s]."""
        return self.gyro_noise_density * np.sqrt(self.rate_hz)

    @property
    def accel_sigma_discrete(self) -> float:
        """Per-sample accelerometer white-noise sigma [m/s^2]."""
        return self.accel_noise_density * np.sqrt(self.rate_hz)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated camera: pinhole + distortion, and its pose in the body frame.

    width, height : image size [px]; fx, fy, cx, cy : pinhole intrinsics [px];
    distortion : 'none' | 'radtan' (k1 k2 p1 p2 [k3], EuRoC) | 'equidistant' (k1..k4, TUM-VI /
    Kalibr); coeffs : the coefficients; T_B_C : (4, 4) camera-to-body transform (EuRoC's T_BS);
    rate_hz : nominal frame rate (0 if unknown); readout_s : the rolling shutter's readout, the
    time from the first row's capture to the last's [s] (0 = global shutter; row v of a frame
    stamped t is captured at t + v * readout_s / (height - 1), Kalibr's line delay per row).
    Projection functions live in vigraph.camera.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: str = "none"
    coeffs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    T_B_C: np.ndarray = field(default_factory=lambda: np.eye(4))
    rate_hz: float = 0.0
    readout_s: float = 0.0

    def __post_init__(self):
        if self.distortion not in DISTORTION_MODELS:
            raise ValueError(f"CameraModel.distortion: {self.distortion!r} is not one of "
                             f"{', '.join(DISTORTION_MODELS)}")
        for name in ("width", "height"):
            v = int(getattr(self, name))
            if v <= 0:
                raise ValueError(f"CameraModel.{name}: must be > 0")
            _set(self, name, v)
        for name in ("fx", "fy", "cx", "cy", "rate_hz", "readout_s"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"CameraModel.{name}: non-finite")
            _set(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError("CameraModel: focal lengths must be > 0")
        if self.readout_s < 0:
            raise ValueError("CameraModel.readout_s: must be >= 0")
        coeffs = _frozen_array(self.coeffs, "CameraModel.coeffs", shape=(None,))
        if len(coeffs) not in _N_COEFFS[self.distortion]:
            raise ValueError(f"CameraModel.coeffs: {self.distortion} takes "
                             f"{' or '.join(map(str, _N_COEFFS[self.distortion]))} coefficients, "
                             f"got {len(coeffs)}")
        _set(self, "coeffs", coeffs)
        T = _frozen_array(self.T_B_C, "CameraModel.T_B_C", shape=(4, 4))
        _check_rotations(T[:3, :3], "CameraModel.T_B_C")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("CameraModel.T_B_C: last row must be [0, 0, 0, 1]")
        _set(self, "T_B_C", T)

    @property
    def line_delay_s(self) -> float:
        """The rolling shutter's delay from one row to the next [s] (0: global shutter)."""
        return self.readout_s / max(self.height - 1, 1)

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


@dataclass(frozen=True, eq=False)
class FeatureTracks:
    """2-D feature tracks over camera frames (the cam0/tracks.csv contract).

    frame_t_ns : (F,) int64 strictly increasing camera frame times [ns].
    frame_idx : (M,) int index into frame_t_ns of each observation.
    track_id : (M,) int64 track id (never reused: one id = one physical feature).
    uv : (M, 2) RAW (distorted) pixel coordinates [px].
    Observations are stored sorted by (frame, track id); each (frame, track) pair occurs once.
    """

    frame_t_ns: np.ndarray
    frame_idx: np.ndarray
    track_id: np.ndarray
    uv: np.ndarray

    def __post_init__(self):
        _set(self, "frame_t_ns", _time_array(self.frame_t_ns, "FeatureTracks.frame_t_ns"))
        fi = np.asarray(self.frame_idx)
        tid = np.asarray(self.track_id)
        if fi.size and fi.dtype.kind not in "iu":
            raise ValueError("FeatureTracks.frame_idx: must be integers")
        if tid.size and tid.dtype.kind not in "iu":
            raise ValueError("FeatureTracks.track_id: must be integers")
        fi = fi.astype(np.int64).reshape(-1)
        tid = tid.astype(np.int64).reshape(-1)
        m = len(fi)
        if len(tid) != m:
            raise ValueError("FeatureTracks: frame_idx and track_id differ in length")
        uv = np.asarray(self.uv, dtype=float).reshape(-1, 2) if m == 0 else self.uv
        uv = _frozen_array(uv, "FeatureTracks.uv", shape=(m, 2))
        if m and (fi.min() < 0 or fi.max() >= len(self.frame_t_ns)):
            raise ValueError("FeatureTracks.frame_idx: out of range")
        if m and tid.min() < 0:
            raise ValueError("FeatureTracks.track_id: must be >= 0")
        order = np.lexsort((tid, fi))
        fi, tid, uv = fi[order], tid[order], uv[order]
        if m > 1:
            dup = (np.diff(fi) == 0) & (np.diff(tid) == 0)
            if np.any(dup):
                i = int(np.argmax(dup))
                raise ValueError(f"FeatureTracks: track {tid[i]} observed twice in frame {fi[i]}")
        for name, arr in (("frame_idx", fi), ("track_id", tid), ("uv", uv)):
            arr = np.array(arr)
            arr.setflags(write=False)
            _set(self, name, arr)

    @property
    def n_frames(self) -> int:
        """Number of camera frames."""
        return len(self.frame_t_ns)

    @property
    def n_observations(self) -> int:
        """Number of observations (all tracks, all frames)."""
        return len(self.frame_idx)

    @cached_property
    def _frame_bounds(self) -> np.ndarray:
        return np.searchsorted(self.frame_idx, np.arange(self.n_frames + 1))

    @cached_property
    def _track_order(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        order = np.lexsort((self.frame_idx, self.track_id))
        ids, starts = np.unique(self.track_id[order], return_index=True)
        return order, ids, np.append(starts, len(order))

    @property
    def track_ids(self) -> np.ndarray:
        """(T,) sorted unique track ids."""
        return self._track_order[1]

    def at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(track_ids (k,), uv (k, 2)) observed in frame i, ids sorted."""
        a, b = self._frame_bounds[i], self._frame_bounds[i + 1]
        return self.track_id[a:b], self.uv[a:b]

    def in_frames(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(track ids (m,), position of each observation's frame in ``frames`` (m,), uv (m, 2))
        of the observations in ``frames`` (distinct frame indices), in stored order (by frame,
        then id). With at_frame, the only reads the initialisation's windows and rest test and
        the MSCKF make: a source that tracks while they run (vigraph.frontends.track_stream)
        answers them as soon as the frames asked for are tracked."""
        frames = np.asarray(frames, dtype=np.int64)
        pos = np.full(self.n_frames, -1, np.int64)
        pos[frames] = np.arange(len(frames))
        sel = pos[self.frame_idx] >= 0
        return self.track_id[sel], pos[self.frame_idx[sel]], self.uv[sel]

    def track(self, track_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(frame indices (k,), uv (k, 2)) of one track, in time order."""
        order, ids, starts = self._track_order
        j = np.searchsorted(ids, track_id)
        if j >= len(ids) or ids[j] != track_id:
            raise KeyError(f"no track {track_id}")
        sel = order[starts[j]:starts[j + 1]]
        return self.frame_idx[sel], self.uv[sel]

    def track_lengths(self) -> np.ndarray:
        """(T,) number of observations of each track, aligned with track_ids."""
        return np.diff(self._track_order[2])

    def features_per_frame(self) -> np.ndarray:
        """(F,) number of observations in each frame."""
        return np.diff(self._frame_bounds)

    def shifted(self, offset_s: float) -> "FeatureTracks":
        """The tracks with their frame times moved by ``offset_s`` [s] (onto another clock:
        t_imu = t_cam + offset)."""
        if offset_s == 0:
            return self
        return FeatureTracks(self.frame_t_ns + int(round(offset_s * 1e9)), self.frame_idx, self.track_id, self.uv)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A world-from-body trajectory (an estimate or ground truth).

    t_ns : (N,) int64 strictly increasing [ns]; p_W : (N, 3) body position in W [m];
    R_W_B : (N, 3, 3) body-to-world rotation, or None for position-only ground truth (leica0);
    v_W : (N, 3) velocity in W [m/s]; b_g : (N, 3) [rad/s]; b_a : (N, 3) [m/s^2];
    cov : (N, k, k), k = 6 for [rotation, position] or 9 for [rotation, position, velocity]; a
    row of NaN where that pose has none (:attr:`has_cov`)
    (rotation as a right-perturbation R = R_hat Exp(dtheta), in radians).
    """

    t_ns: np.ndarray
    p_W: np.ndarray
    R_W_B: Optional[np.ndarray] = None
    v_W: Optional[np.ndarray] = None
    b_g: Optional[np.ndarray] = None
    b_a: Optional[np.ndarray] = None
    cov: Optional[np.ndarray] = None

    def __post_init__(self):
        _set(self, "t_ns", _time_array(self.t_ns, "Trajectory.t_ns"))
        n = len(self.t_ns)
        _set(self, "p_W", _frozen_array(self.p_W, "Trajectory.p_W", shape=(n, 3)))
        if self.R_W_B is not None:
            R = _frozen_array(self.R_W_B, "Trajectory.R_W_B", shape=(n, 3, 3))
            _check_rotations(R, "Trajectory.R_W_B")
            _set(self, "R_W_B", R)
        for name in ("v_W", "b_g", "b_a"):
            if getattr(self, name) is not None:
                _set(self, name, _frozen_array(getattr(self, name), f"Trajectory.{name}",
                                               shape=(n, 3)))
        if self.cov is not None:
            cov = _frozen_array(self.cov, "Trajectory.cov", shape=(n, None, None), finite=False)
            if cov.shape[1] not in (6, 9) or cov.shape[1] != cov.shape[2]:
                raise ValueError(f"Trajectory.cov: expected (N, 6, 6) or (N, 9, 9), got {cov.shape}")
            finite = np.isfinite(cov).reshape(n, -1)
            partial = np.flatnonzero(finite.any(axis=1) & ~finite.all(axis=1))
            if len(partial) or np.any(np.isinf(cov)):
                bad = int(partial[0]) if len(partial) else int(np.argwhere(np.isinf(cov))[0][0])
                raise ValueError(f"Trajectory.cov: row {bad} is neither a covariance nor all NaN (no covariance)")
            _set(self, "cov", cov)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def has_cov(self) -> np.ndarray:
        """(N,) bool: the rows that have a covariance."""
        if self.cov is None:
            return np.zeros(len(self), bool)
        return np.isfinite(self.cov[:, 0, 0])

    @property
    def has_orientation(self) -> bool:
        """True if the trajectory has orientations (leica0 ground truth has none)."""
        return self.R_W_B is not None

    def select(self, mask_or_index) -> "Trajectory":
        """A sub-trajectory (boolean mask or integer index array)."""
        def pick(a):
            return None if a is None else a[mask_or_index]
        return Trajectory(self.t_ns[mask_or_index], self.p_W[mask_or_index], pick(self.R_W_B),
                          pick(self.v_W), pick(self.b_g), pick(self.b_a), pick(self.cov))

    def path_length(self) -> float:
        """Total distance travelled [m]."""
        return float(np.linalg.norm(np.diff(self.p_W, axis=0), axis=1).sum())


@dataclass(frozen=True, eq=False)
class NavState:
    """The navigation state at one instant: pose, velocity and IMU biases (body = IMU)."""

    t_ns: int
    R_W_B: np.ndarray
    p_W: np.ndarray
    v_W: np.ndarray
    b_g: np.ndarray = field(default_factory=lambda: np.zeros(3))
    b_a: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        _set(self, "t_ns", int(self.t_ns))
        R = _frozen_array(self.R_W_B, "NavState.R_W_B", shape=(3, 3))
        _check_rotations(R, "NavState.R_W_B")
        _set(self, "R_W_B", R)
        for name in ("p_W", "v_W", "b_g", "b_a"):
            _set(self, name, _frozen_array(getattr(self, name), f"NavState.{name}", shape=(3,)))


# Order of InitResult.cov: velocity v_B0 (3), roll, pitch (2), accel bias (3), gyro bias (3).
INIT_COV_LABELS = ("vx", "vy", "vz", "roll", "pitch", "bax", "bay", "baz", "bgx", "bgy", "bgz")


@dataclass(frozen=True, eq=False)
class InitResult:
    """What the closed-form initialiser found over one window.

    status : 'ok' or an InitError reason (see vigraph.errors.INIT_REASONS).
    frame_t_ns : (n,) the window's frames; t0_ns = frame_t_ns[0] defines B0 (body at t0).
    v_B0 [m/s], g_B0 [m/s^2] : velocity and gravity in B0; roll, pitch [rad] of B0 with
    respect to gravity (ZYX convention: g_B0 = |g| [sin p, -sin r cos p, -cos r cos p]);
    b_a [m/s^2], b_g [rad/s] : IMU biases; g_norm : |g_B0| (estimated in branch a).
    feature_ids (N_f,), F0 (N_f, 3) feature positions in B0 [m], depth (N_f,) [m] along the
    first camera's optical axis (NaN if not seen in the first frame), depth_sigma (N_f,).
    cov (11, 11) over INIT_COV_LABELS (pixel and IMU noise; held parameters get their prior
    sigma); cov_g (3, 3) of g_B0; cov_state (12, 12) the joint covariance over
    [v_B0, g_B0, b_a, b_g] (with their correlations; g_B0's has rank 2). branch : 'a' (g unknown), 'b' (rank deficient, null-space
    quadratic), 'c' (|g| constrained least squares), with '+d' when refined on the gravity
    manifold (and the gyro bias). residual : weighted RMS of the bearing equations (about 1
    when the noise model holds); rank, condition : of the scaled reduced system.
    notes : what was held or noticed; alternatives : other solutions (v_B0, g_B0) that also
    satisfy all constraints; timings_ms : preintegration, solve, refine, covariance, total.
    """

    status: str
    frame_t_ns: np.ndarray
    v_B0: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    g_B0: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    roll: float = float("nan")
    pitch: float = float("nan")
    b_a: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    b_g: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    g_norm: float = float("nan")
    feature_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    F0: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    depth: np.ndarray = field(default_factory=lambda: np.zeros(0))
    depth_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cov: np.ndarray = field(default_factory=lambda: np.full((11, 11), np.nan))
    cov_g: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    cov_state: np.ndarray = field(default_factory=lambda: np.full((12, 12), np.nan))
    branch: str = ""
    residual: float = float("nan")
    rank: int = 0
    condition: float = float("nan")
    message: str = ""
    notes: tuple = ()
    alternatives: tuple = ()
    timings_ms: dict = field(default_factory=dict)

    def __post_init__(self):
        _set(self, "frame_t_ns", _time_array(self.frame_t_ns, "InitResult.frame_t_ns"))
        for name in ("v_B0", "g_B0", "b_a", "b_g", "F0", "depth", "depth_sigma", "cov", "cov_g",
                     "cov_state"):
            _set(self, name, _frozen_array(getattr(self, name), f"InitResult.{name}", finite=False))
        _set(self, "feature_ids", _frozen_array(self.feature_ids, "InitResult.feature_ids",
                                                dtype=np.int64, finite=False))

    @property
    def ok(self) -> bool:
        """True if the window determined the state."""
        return self.status == "ok"

    @property
    def t0_ns(self) -> int:
        """Time [ns] of the window's first frame (the time of B0)."""
        return int(self.frame_t_ns[0])

    @property
    def window_s(self) -> float:
        """Length of the window [s]."""
        return float(self.frame_t_ns[-1] - self.frame_t_ns[0]) * 1e-9
