"""The rolling shutter: each row of an image is captured at its own time, and each observation
is a measurement of the camera's pose at its row's time (docs/camera_model.md).

Row v (raw pixel row, continuous) of a frame stamped t is captured at t + dt, dt = v * l with
l = CameraModel.line_delay_s = readout_s / (height - 1) (Kalibr's line delay). Every back-end
keeps its state at the frame time and reaches the row's pose by the body's motion over dt
(dt <= the readout, ~10-30 ms), from the IMU and the state at the frame time:

    dR_B = Exp((w(t + dt/2) - b_g) dt)                      (the gyro's midpoint rule)
    dp_B = v_B dt + (a(t + dt/2) - b_a + R_W_B^T g_W) dt^2 / 2   (the body frame at t)

and in the camera frame at t (T_W_C(t + dt) = T_W_C(t) T_C(t)_C(t+dt), T_B_C = [R_BC, p_BC]):

    dR_C = R_BC^T dR_B R_BC,    dp_C = R_BC^T (dR_B p_BC + dp_B - p_BC).

The motion is a function of the state at t through v_B (and b_g, b_a, R_W_B): its errors move
a row's pose by sigma_v dt (1 cm/s over 15 ms: 0.15 mm, ~0.03 px at 2 m) and are left out of
the Jacobians, which act on the frame's pose as for a global shutter, evaluated at the row's
(Li & Mourikis 2014, "Vision-aided inertial navigation with rolling-shutter cameras", with the
velocity taken as known over the readout). The rotation, which dominates (1 rad/s over 15 ms
moves a 460 px-focal image by 7 px), is the gyro's, exact up to its noise.
"""

from __future__ import annotations

import numpy as np

from .geometry import so3_exp
from .inertial import readings_at
from .types import CameraModel, ImuSamples


def row_times_s(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(m,) the capture time of each observation's row after its frame's stamp [s] (zeros for a
    global shutter); rows outside the image clipped to its first and last."""
    if cam.readout_s == 0:
        return np.zeros(len(uv))
    return np.clip(np.asarray(uv, float)[:, 1], 0.0, cam.height - 1) * cam.line_delay_s


def body_motion(imu: ImuSamples, t_ns: int, dt: np.ndarray, R_W_B: np.ndarray, v_W: np.ndarray,
                b_g: np.ndarray, b_a: np.ndarray, g_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(dR_B (m, 3, 3), dp_B (m, 3)): the body's motion from t_ns over each dt (m,) [s] in the
    body frame at t_ns (module docstring)."""
    dt = np.asarray(dt, float)
    y = readings_at(imu, int(t_ns) + np.round(0.5 * dt * 1e9).astype(np.int64))
    dR = so3_exp((y[:, :3] - b_g) * dt[:, None])
    f = y[:, 3:] - b_a + R_W_B.T @ g_W
    dp = (R_W_B.T @ v_W)[None] * dt[:, None] + 0.5 * f * (dt * dt)[:, None]
    return dR, dp


def camera_motion(cam: CameraModel, dR_B: np.ndarray, dp_B: np.ndarray, R_BC: np.ndarray | None = None,
                  p_BC: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(dR_C (m, 3, 3), dp_C (m, 3)): the body's motion turned into the camera's, in the camera
    frame at the frame time (module docstring); the extrinsics (R_BC, p_BC) the camera's unless
    given (an estimate of them)."""
    R_BC = cam.T_B_C[:3, :3] if R_BC is None else R_BC
    p_BC = cam.T_B_C[:3, 3] if p_BC is None else p_BC
    dR_C = R_BC.T @ dR_B @ R_BC
    dp_C = ((dR_B @ p_BC) + dp_B - p_BC) @ R_BC
    return dR_C, dp_C


def row_poses(R_W_C: np.ndarray, p_W_C: np.ndarray, dR_C: np.ndarray, dp_C: np.ndarray):
    """The camera's pose at each row's time from its pose at the frame time (..., 3, 3),
    (..., 3) and the motion over the row's delay: (R_W_C dR_C, p_W_C + R_W_C dp_C)."""
    return R_W_C @ dR_C, p_W_C + (R_W_C @ dp_C[..., None])[..., 0]
