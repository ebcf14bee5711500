"""Is the calibration's camera-IMU rotation the right way round? (an inverted T_cam_imu)

A Kalibr camchain gives T_cam_imu (IMU -> camera) and an ASL sensor.yaml T_BS (sensor -> body);
a file holding the inverse (T_imu_cam under the name T_cam_imu, a body-to-sensor T_BS) gives
R_B_C^T for R_B_C. The camera's own rotations tell the two apart: between frames i and j the
gyroscope's R_Bi_Bj predicts the camera's

    R_Ci_Cj = R_B_C^T R_Bi_Bj R_B_C,

and the bearings of the features both frames see measure it (Kneip & Lynen's eigen-solver,
gyro_bias.relative_rotation). Pairs of frames PAIR_GAP_S apart are measured, from each
hypothesis's prediction (the solver is local) keeping the solution of the lower epipolar
cost; the median angle between that measurement and each hypothesis's prediction decides. A
rotation close to its own inverse (R_B_C near the identity: most consumer devices) predicts
nearly the same either way and is not judged - there an inverted file costs little.
"""

from __future__ import annotations

import numpy as np

from ..camera import unproject
from ..geometry import cross, so3_log
from ..types import CameraModel, FeatureTracks, ImuSamples
from .gyro_bias import MIN_COMMON, relative_rotation
from .preintegration import preintegrate

# Frames this far apart [s] make a pair (the gyro bias drifts a pair's rotation by ~0.1 deg).
PAIR_GAP_S = 0.3
MAX_PAIRS = 30
# A pair is judged when the two hypotheses predict rotations this far apart [deg].
MIN_SEPARATION_DEG = 2.0
MIN_PAIRS = 5
# Inverted when its median error is below INVERTED_RATIO x the given one's and the given one's
# is above MIN_ERROR_DEG (a few tenths of a degree come from noise, bias and clock offsets).
INVERTED_RATIO = 0.3
MIN_ERROR_DEG = 1.5


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def _epipolar_cost(b0: np.ndarray, bk: np.ndarray, R: np.ndarray) -> float:
    n = cross(b0, bk @ R.T)
    return float(np.linalg.eigvalsh(n.T @ n)[0])


def rotation_errors(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel) -> tuple[float, float, int] | None:
    """(median error of the given R_B_C [deg], of its inverse [deg], pairs judged), or None
    when fewer than MIN_PAIRS pairs of frames are judged (module docstring)."""
    t = tracks.frame_t_ns
    inside = np.flatnonzero((t >= imu.t_ns[0]) & (t <= imu.t_ns[-1]))
    if len(inside) < 2:
        return None
    t_in = t[inside]
    gap = int(PAIR_GAP_S * 1e9)
    starts = inside[np.searchsorted(t_in, t_in + gap) < len(t_in)]
    if len(starts) == 0:
        return None
    starts = starts[np.unique(np.linspace(0, len(starts) - 1, min(MAX_PAIRS, len(starts))).astype(int))]
    ends = inside[np.minimum(np.searchsorted(t_in, t[starts] + gap), len(t_in) - 1)]
    if imu.gaps:  # a pair across readings that were filled in says nothing of the extrinsics
        measured = np.array([not imu.gap_overlap(int(t[i]), int(t[j])) for i, j in zip(starts, ends)], bool)
        starts, ends = starts[measured], ends[measured]
        if len(starts) == 0:
            return None
    frames = np.unique(np.concatenate([starts, ends]))
    pre = preintegrate(imu, t[frames], np.zeros(3))
    at = {int(f): k for k, f in enumerate(frames)}
    R_BC = camera.T_B_C[:3, :3]
    hyp = (R_BC, R_BC.T)
    errors = []
    for i, j in zip(starts, ends):
        R_B = pre.R[at[int(i)]].T @ pre.R[at[int(j)]]
        pred = [R.T @ R_B @ R for R in hyp]
        if _angle_deg(pred[0].T @ pred[1]) < MIN_SEPARATION_DEG:
            continue
        oi, oj = tracks.frame_idx == i, tracks.frame_idx == j
        common, ii, jj = np.intersect1d(tracks.track_id[oi], tracks.track_id[oj], return_indices=True)
        if len(common) < MIN_COMMON:
            continue
        b0 = unproject(camera, tracks.uv[oi][ii])
        bk = unproject(camera, tracks.uv[oj][jj])
        sols = [relative_rotation(b0, bk, P) for P in pred]
        vis = min(sols, key=lambda R: _epipolar_cost(b0, bk, R))
        errors.append([_angle_deg(P.T @ vis) for P in pred])
    if len(errors) < MIN_PAIRS:
        return None
    e = np.median(np.array(errors), axis=0)
    return float(e[0]), float(e[1]), len(errors)


def _which_inverted(asl: bool | None) -> str:
    """The inverted transform in the words of the file's own format."""
    if asl:
        return "its T_BS holds the body-to-camera transform where ASL's camera-to-body (sensor to body) belongs"
    if asl is False:
        return "the file holds T_imu_cam where Kalibr's T_cam_imu belongs"
    return "the file holds T_imu_cam where T_cam_imu belongs (or, in an ASL sensor.yaml, a body-to-sensor T_BS)"


def inverted_extrinsics_error(imu: ImuSamples, tracks: FeatureTracks, camera: CameraModel,
                              asl=None) -> str | None:
    """Why the calibration's R_B_C is inverted (one sentence), or None when the data does not
    say so (module docstring); ``asl``: whether the file that gave it is an ASL sensor.yaml (its
    T_BS named), a Kalibr file (its T_cam_imu) or not known (None: both), or a callable giving
    that, asked only when the rotation is inverted (it may read the file)."""
    r = rotation_errors(imu, tracks, camera)
    if r is None:
        return None
    given, inverted, n = r
    if given > MIN_ERROR_DEG and inverted < INVERTED_RATIO * given:
        return (f"the camera-IMU extrinsics are inverted: the camera's rotations between {n} pairs of frames "
                f"match the gyroscope's through the inverse of the given rotation ({inverted:.2f} deg median "
                f"error, {given:.1f} deg as given) - {_which_inverted(asl() if callable(asl) else asl)}; invert it")
    return None
