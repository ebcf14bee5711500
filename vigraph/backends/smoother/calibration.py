"""The camera's calibration as variables of the smoothers' graph (docs/camera_model.md): the
extrinsics E = T_B_C (Pose3) and the camera-IMU time offset t_d (Vector1), when the run's
``camera`` section asks to estimate them.

The vision factors then act on a camera pose C(j) per keyframe instead of the body pose X(j)
(the smart factors' body_P_sensor is the identity, or with a rolling shutter each observation's
motion from the frame's time to its row's), tied to the body by one factor per keyframe:

    C(j) = X(j) D_j(t_d) E,    D_j(t_d) = Exp(tau_j t_d),  tau_j = [w_B, v_B] at keyframe j

(the frame stamped t was taken at t + t_d; over a few ms the body moves by its twist: the gyro's
rate and the body-frame velocity at the keyframe when the factor is made, taken as known as for
the rolling shutter). The tie's error e = Log(C^-1 X D E) with the right-perturbation Jacobians
(J = LogmapDerivative(e), Ad the adjoint):

    de/dX = J Ad((D E)^-1),  de/dE = J,  de/dC = -J Ad(A^-1) (A = C^-1 X D E),
    de/dt_d = J Ad(E^-1) tau,

and a sigma of TIE_SIGMA (a constraint in effect). E has a prior at the calibration's T_B_C with
``extrinsics_sigma_deg`` / ``_m`` per axis, t_d one at the offset already applied's remainder 0
with ``msckf.time_offset_sigma`` (the MSCKF's, so both estimate from the same prior).
"""

from __future__ import annotations

import numpy as np

import gtsam

from ...geometry import so3_log

# The tie C(j) = X(j) D E's sigma [rad, m]: far below anything a camera resolves (0.1 mm,
# 0.006 deg), and not so small that its information (1e8) breaks the solvers' conditioning.
TIE_SIGMA = 1e-4
E_KEY = gtsam.symbol("e", 0)
TD_KEY = gtsam.symbol("d", 0)


def C(j: int) -> int:
    """The camera pose variable of keyframe j."""
    return gtsam.symbol("c", j)


class CameraCalibration:
    """What the smoother estimates of the camera (module docstring): ``extrinsics`` (rad, m prior
    sigmas, or None: held at ``T_B_C``) and ``time_offset`` (prior sigma [s], or None: held at 0)."""

    def __init__(self, T_B_C: np.ndarray, extrinsics: tuple[float, float] | None, time_offset: float | None):
        self.T_B_C = gtsam.Pose3(np.asarray(T_B_C, float))
        self.extrinsics = extrinsics
        self.time_offset = time_offset
        self.tie_noise = gtsam.noiseModel.Isotropic.Sigma(6, TIE_SIGMA)

    def keys(self) -> list[int]:
        """The calibration's variables: E and / or t_d, those estimated."""
        return [k for k, on in ((E_KEY, self.extrinsics), (TD_KEY, self.time_offset)) if on is not None]

    def start(self, graph, values, E=None, td: float = 0.0) -> None:
        """The estimated E and t_d with their priors (at the calibration's, or a restart's last
        estimates); a value not estimated is no variable (the tie holds it)."""
        if self.extrinsics is not None:
            E = self.T_B_C if E is None else E
            values.insert(E_KEY, E)
            rot, pos = self.extrinsics
            sig = np.r_[np.full(3, rot), np.full(3, pos)]
            graph.add(gtsam.PriorFactorPose3(E_KEY, E, gtsam.noiseModel.Diagonal.Sigmas(sig)))
        if self.time_offset is not None:
            values.insert(TD_KEY, np.array([td]))
            graph.add(gtsam.PriorFactorVector(TD_KEY, np.array([td]),
                                              gtsam.noiseModel.Isotropic.Sigma(1, self.time_offset)))

    def tie(self, j: int, X_key: int, tau: np.ndarray):
        """The factor C(j) = X(j) D_j(t_d) E (module docstring) with the keyframe's twist tau (6,)."""
        tau = np.asarray(tau, float)
        c_key = C(j)
        est_E, est_td = self.extrinsics is not None, self.time_offset is not None
        keys = [X_key, c_key] + self.keys()

        def error(this, values, H):
            X, Cj = values.atPose3(X_key), values.atPose3(c_key)
            E = values.atPose3(E_KEY) if est_E else self.T_B_C
            D = gtsam.Pose3.Expmap(tau * float(values.atVector(TD_KEY)[0])) if est_td else gtsam.Pose3()
            DE = D.compose(E)
            A = Cj.inverse().compose(X.compose(DE))
            e = gtsam.Pose3.Logmap(A)
            if H is not None:
                J = gtsam.Pose3.LogmapDerivative(e)
                H[0] = J @ DE.inverse().AdjointMap()
                H[1] = -J @ A.inverse().AdjointMap()
                k = 2
                if est_E:
                    H[k] = J
                    k += 1
                if est_td:
                    H[k] = (J @ E.inverse().AdjointMap() @ tau).reshape(6, 1)
            return e

        return gtsam.CustomFactor(self.tie_noise, keys, error)

    @staticmethod
    def camera_value(body, E, td: float, tau: np.ndarray):
        """C(j)'s value from the body pose (Pose3), E and t_d."""
        return body.compose(gtsam.Pose3.Expmap(np.asarray(tau, float) * td)).compose(E)

    def summary(self, values, marginals=None) -> dict:
        """The estimates (and 1-sigmas when ``marginals`` has them): summary.json's
        backend_stats.calibration."""
        out = {}
        if self.extrinsics is not None:
            E = values.atPose3(E_KEY)
            dR = E.rotation().matrix() @ self.T_B_C.rotation().matrix().T
            out["extrinsics"] = {"T_B_C": E.matrix().tolist(),
                                 "change_deg": float(np.degrees(np.linalg.norm(so3_log(dR)))),
                                 "change_m": float(np.linalg.norm(E.translation() - self.T_B_C.translation()))}
        if self.time_offset is not None:
            out["time_offset_s"] = {"backend_correction": float(values.atVector(TD_KEY)[0])}
        if marginals is not None:
            try:
                if self.extrinsics is not None:
                    s = np.sqrt(np.diag(marginals.marginalCovariance(E_KEY)))
                    out["extrinsics"].update(sigma_rot_deg=np.degrees(s[:3]).tolist(), sigma_pos_m=s[3:].tolist())
                if self.time_offset is not None:
                    out["time_offset_s"]["backend_sigma"] = float(np.sqrt(marginals.marginalCovariance(TD_KEY)[0, 0]))
            except RuntimeError:
                pass
        return out
