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

from dataclasses import replace

import numpy as np

import gtsam

from ...geometry import so3_log
from ..seed import JOINT_BA, JOINT_BG, JOINT_POS, JOINT_TH, JOINT_VEL, Seed, extrinsics_variances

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

    def __reduce__(self):  # to a worker process: rebuilt from its settings
        return CameraCalibration, (self.T_B_C.matrix(), self.extrinsics, self.time_offset)

    def keys(self) -> list[int]:
        """The calibration's variables: E and / or t_d, those estimated."""
        return [k for k, on in ((E_KEY, self.extrinsics), (TD_KEY, self.time_offset)) if on is not None]

    def start(self, graph, values, E=None, td: float = 0.0, e_prior: bool = True) -> None:
        """The estimated E and t_d with their priors (at the calibration's, or a restart's last
        estimates); a value not estimated is no variable (the tie holds it). ``e_prior`` False:
        E's prior is the seed's joint one (:meth:`seed_prior`), E starts at ``E``."""
        if self.extrinsics is not None:
            E = self.T_B_C if E is None else E
            values.insert(E_KEY, E)
            rot, pos = self.extrinsics
            if e_prior:
                graph.add(gtsam.PriorFactorPose3(E_KEY, E, gtsam.noiseModel.Diagonal.Variances(
                    extrinsics_variances(rot, pos))))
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

    def seed_prior(self, seed: Seed, keys: tuple, pose0, v0: np.ndarray, b0):
        """One prior on (X, V, B, E) = ``keys`` + E at the seed (pose0, v0, b0) and the
        calibration: the seed was solved with the extrinsics as given, so its error is
        correlated with theirs (Seed.with_extrinsics; the seed's own blocks as the separate priors
        have them). Covariance in GTSAM's tangents: Pose3 [body rotation, body translation],
        world velocity, bias [b_a, b_g], E's [camera-frame rotation, translation]
        (R_BC = Exp(dphi) R_BC_hat is E Exp(R_BC^T dphi))."""
        rot, pos = self.extrinsics
        P, cross = replace(seed, cov_joint=None).with_extrinsics(rot, pos)
        cov = np.zeros((21, 21))  # EKF layout [th_W, b_g, v, b_a, p_W, dphi, dp_BC]
        cov[:15, :15], cov[:15, 15:], cov[15:, :15] = P, cross, cross.T
        cov[15:, 15:] = np.diag(extrinsics_variances(rot, pos))
        R, R_BC = pose0.rotation().matrix(), self.T_B_C.rotation().matrix()
        T = np.zeros((21, 21))
        T[0:3, JOINT_TH], T[3:6, JOINT_POS], T[6:9, JOINT_VEL] = R.T, R.T, np.eye(3)
        T[9:12, JOINT_BA], T[12:15, JOINT_BG] = np.eye(3), np.eye(3)
        T[15:18, 15:18], T[18:21, 18:21] = R_BC.T, R_BC.T
        C_g = T @ cov @ T.T
        noise = gtsam.noiseModel.Gaussian.Covariance(0.5 * (C_g + C_g.T))
        X_key, V_key, B_key = keys
        v0, b0v, E0 = np.asarray(v0, float), b0.vector(), self.T_B_C

        def error(this, values, H):
            eX = gtsam.Pose3.Logmap(pose0.between(values.atPose3(X_key)))
            eE = gtsam.Pose3.Logmap(E0.between(values.atPose3(E_KEY)))
            e = np.r_[eX, values.atVector(V_key) - v0, values.atConstantBias(B_key).vector() - b0v, eE]
            if H is not None:
                H[0] = np.vstack([gtsam.Pose3.LogmapDerivative(eX), np.zeros((15, 6))])
                H[1] = np.zeros((21, 3))
                H[1][6:9] = np.eye(3)
                H[2] = np.zeros((21, 6))
                H[2][9:15] = np.eye(6)
                H[3] = np.vstack([np.zeros((15, 6)), gtsam.Pose3.LogmapDerivative(eE)])
            return e

        return gtsam.CustomFactor(noise, [X_key, V_key, B_key, E_KEY], error)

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
