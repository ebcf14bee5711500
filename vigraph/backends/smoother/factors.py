"""GTSAM factors of the smoother: IMU preintegration (CombinedImuFactor), smart projection
factors, priors, and the per-frame trajectory between keyframes. vigraph.backends.smoother is
the only package that imports gtsam (docs/architecture.md).

IMU: PreintegrationCombinedParams.MakeSharedU(g) (z up), continuous-time covariances
density^2 I (docs/architecture.md), bias random walks random_walk^2 I. The readings are integrated
with midpoint values (the cubic through the neighbouring samples, as in vigraph.init), which
makes GTSAM's constant-reading step second-order accurate on real, instantaneous samples.

Vision: SmartProjectionPoseFactorCal3DS2 on raw pixels for radial-tangential cameras, and
SmartProjectionPoseFactorCal3_S2 on undistorted pixels (f x + c with the camera's f, c) for the
other models; body_P_sensor = T_B_C; ZERO_ON_DEGENERACY, a landmark distance threshold and
dynamic outlier rejection.

Rolling shutter (camera.readout_s > 0; vigraph/rolling_shutter.py, docs/camera_model.md): an
observation measures the camera at its row's time, which is the keyframe's body pose composed
with the body's motion over the row's delay (from the gyro and the keyframe's state when the
observation enters) and T_B_C: a per-observation body_P_sensor. The smart factors are then
SmartProjectionRigFactor over a rig of one camera per observation (the same smart factor,
the landmark eliminated as before; a measurement is [pixel, R_B_S (9), p_B_S (3)]), the
explicit landmarks' GenericProjectionFactor takes the observation's body_P_sensor.

A rig of cameras (issue 45, vigraph/rig.py): SmartProjectionRigFactor over the rig's cameras
(body_P_sensor T_B_Ci each), an observation [pixel, camera index] (3,), added to its track's
factor in place as a single camera's is; a track seen by two cameras at one keyframe is two
observations of its factor (the baseline fixes its depth). All cameras' pixels are undistorted
through their own models and expressed in the first camera's pinhole (Cal3_S2 with its f, c):
one calibration for the whole CameraSet. With a rolling shutter on the first camera every
observation is [pixel, R_B_S, p_B_S] instead (the rig of one camera per observation above).
"""

from __future__ import annotations

import dataclasses

import numpy as np

import gtsam

from gtsam.symbol_shorthand import B, V, X

from ...camera import undistort_points
from ...config import SmootherConfig
from ...geometry import skew, so3_exp
from ...inertial import interp_readings, readings_at
from ...rolling_shutter import body_motion, row_times_s
from ...types import CameraModel, FeatureTracks, ImuNoise, ImuSamples, Trajectory
from ..seed import Seed
from ...standstill import at_rest
from .calibration import C, CameraCalibration


# Priors of a restart after a failure (relative to the last good state; incremental.py): also the
# least information a bias has, which sets the bias random walks' floor below.
RESTART_SIGMAS = dict(rot=0.01, pos=0.05, vel=0.1, ba=0.05, bg=0.005)
# GTSAM's Cholesky (4.3) takes a frontal block as indeterminate when a pivot keeps less than
# 2^-24 of its diagonal (R_ii^2 < 2^-24 A_ii). A bias B(j) tied to B(j+1) by a random walk of
# information 1 / (rw^2 dt) and known otherwise only to its prior sigma keeps the pivot
# 1 / sigma^2 of a diagonal ~1 / (rw^2 dt): it passes while rw >= 2^-12 sigma / sqrt(dt).
# The floor keeps a factor 2 of margin (2^-11) down to dt = 50 ms (a 20 Hz camera's frames as
# keyframes). On a real device stating gyroscope_random_walk 2.6e-6 every restart failed again
# (57 restarts on 20 s; docs/smoother.md "Bias random-walk floor").
BIAS_WALK_MARGIN = 2.0 ** -11
BIAS_WALK_MIN_DT_S = 0.05


def bias_walk_floor() -> dict:
    """The least gyro_random_walk [rad/s^2/sqrt(Hz)] and accel_random_walk [m/s^3/sqrt(Hz)]
    the smoother uses (above): 1.1e-5 and 1.1e-4 (EuRoC's ADIS16448: 1.9e-5 and 3e-3)."""
    scale = BIAS_WALK_MARGIN / np.sqrt(BIAS_WALK_MIN_DT_S)
    return dict(gyro_random_walk=RESTART_SIGMAS["bg"] * scale, accel_random_walk=RESTART_SIGMAS["ba"] * scale)


def bias_walks(noise: ImuNoise) -> tuple[dict, dict]:
    """(the random walks used, {name: (stated, used)} for those raised to bias_walk_floor)."""
    used, raised = {}, {}
    for name, floor in bias_walk_floor().items():
        stated = float(getattr(noise, name))
        used[name] = max(stated, floor)
        if used[name] > stated:
            raised[name] = (stated, used[name])
    return used, raised


# The same test bounds how far a keyframe's position may be from determined (the gauge: a
# visual-inertial graph fixes position and yaw only through its first prior). Two keyframes
# tied by an IMU factor of position sigma s_tie in one frontal block keep the second's pivot at
# its absolute information 1 / s_abs^2 of a diagonal ~1 / s_tie^2: it fails once
# s_abs > 2^12 s_tie (0.2 m with EuRoC's accelerometer at 0.1 s keyframes). iSAM2 keeps the
# position uncertainty of its horizon's boundary, fixed-lag that of the oldest keyframe its
# window keeps, below GAUGE_MARGIN of that (incremental.py, IncrementalSmoother._gauge_anchor).
GAUGE_MARGIN = 0.25
# The information [1/rad^2, 1/m^2] of the gauge anchor's free directions (rotation, and the
# position directions already below the cap): ~nothing, for a positive-definite noise model.
GAUGE_FREE_INFO = 1e-6


def gauge_cap_m(noise: ImuNoise, integration_sigma: float, dt: float) -> float:
    """The position sigma [m] the incremental smoothers let their oldest kept keyframe reach (above):
    GAUGE_MARGIN of 2^12 times the IMU factor's position sigma over ``dt`` [s],
    sqrt(integration_sigma^2 dt + accel_noise_density^2 dt^3 / 3)."""
    tie = np.sqrt(integration_sigma ** 2 * dt + noise.accel_noise_density ** 2 * dt ** 3 / 3.0)
    return GAUGE_MARGIN * 2.0 ** 12 * float(tie)


def imu_params(noise: ImuNoise, gravity: float, integration_sigma: float):
    """PreintegrationCombinedParams (z up, |g| = gravity [m/s^2]) with the continuous-time
    noise densities and bias random walks of ``noise`` (the walks at least
    :func:`bias_walk_floor`) and an integration sigma [per sqrt(s)]."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity)
    I3 = np.eye(3)
    walks, _ = bias_walks(noise)
    p.setGyroscopeCovariance(noise.gyro_noise_density ** 2 * I3)
    p.setAccelerometerCovariance(noise.accel_noise_density ** 2 * I3)
    p.setBiasOmegaCovariance(walks["gyro_random_walk"] ** 2 * I3)
    p.setBiasAccCovariance(walks["accel_random_walk"] ** 2 * I3)
    p.setIntegrationCovariance(integration_sigma ** 2 * I3)
    return p


class ImuStream:
    """Preintegration between arbitrary times from the IMU samples: each sample interval is
    split into ``substeps`` equal steps, each integrated with the reading at its midpoint (the
    cubic through the nearby samples) and the acceleration turned to the step's midpoint
    attitude, so GTSAM's constant-reading step becomes a midpoint rule."""

    def __init__(self, imu: ImuSamples, params, substeps: int = 2, noise: ImuNoise | None = None,
                 gravity: float | None = None, integration_sigma: float | None = None):
        self.imu = imu
        self.params = params
        self.substeps = max(1, int(substeps))
        self._y = np.hstack([imu.gyro, imu.accel])
        self._gap_args = (noise, gravity, integration_sigma)  # for the params across a gap

    def params_for(self, t0: int, t1: int):
        """The preintegration's params from t0 to t1 [ns]: the stream's, or across readings that
        were filled in (ImuSamples.gaps) the same with the gyro and accelerometer densities
        raised by what nobody measured (vigraph.imu_gaps.raised_density): the IMU factor across
        a gap carries that uncertainty, and vision carries the estimate across."""
        gaps = self.imu.gap_overlap(t0, t1) if self.imu.gaps else []
        noise, gravity, sigma = self._gap_args
        if not gaps or noise is None:
            return self.params
        from ...imu_gaps import raised_density
        L = (t1 - t0) * 1e-9
        raised = dataclasses.replace(noise, gyro_noise_density=raised_density(noise.gyro_noise_density, gaps, L, "gyro"),
                                     accel_noise_density=raised_density(noise.accel_noise_density, gaps, L, "accel"))
        return imu_params(raised, gravity, sigma)

    def preintegrate(self, t0: int, t1: int, bias) -> "gtsam.PreintegratedCombinedMeasurements":
        """The readings from t0 to t1 [ns] preintegrated at ``bias`` (a ConstantBias)."""
        imu = self.imu
        inside = (imu.t_ns > t0) & (imu.t_ns < t1)
        grid = np.concatenate([[t0], imu.t_ns[inside], [t1]])
        lo = max(0, int(np.searchsorted(imu.t_ns, t0)) - 3)
        hi = min(len(imu), int(np.searchsorted(imu.t_ns, t1, side="right")) + 3)
        m = self.substeps
        frac = (np.arange(m) + 0.5) / m
        mid = (grid[:-1, None] + np.round(np.diff(grid)[:, None] * frac).astype(np.int64)).reshape(-1)
        y = interp_readings(imu.t_ns[lo:hi], self._y[lo:hi], mid)
        dt = np.repeat(np.diff(grid) * 1e-9 / m, m)
        # GTSAM rotates a step's acceleration with the rotation at the START of the step (first
        # order); turning the reading by half the step's (bias-corrected) rotation makes it the
        # midpoint rotation, i.e. a second-order step
        w = y[:, :3] - bias.gyroscope()
        a = y[:, 3:] - bias.accelerometer()
        a_mid = np.einsum("nij,nj->ni", so3_exp(0.5 * w * dt[:, None]), a) + bias.accelerometer()
        pim = gtsam.PreintegratedCombinedMeasurements(self.params_for(t0, t1), bias)
        for k in range(len(dt)):
            if dt[k] > 0:
                pim.integrateMeasurement(a_mid[k], y[k, :3], dt[k])
        return pim


# The share of one inlier observation's errors inside the gate at the solution: the 2-dof
# chi-square bound, sigma sqrt(-2 ln(1 - p)) (docs/smoother.md "iSAM2's final estimate").
INLIER_PROB = 0.999


def _smart_params(cfg: SmootherConfig, outlier_px: float):
    """The smart factors' settings, dynamic outlier rejection at ``outlier_px``."""
    p = gtsam.SmartProjectionParams()
    p.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
    p.setLinearizationMode(gtsam.LinearizationMode.HESSIAN)
    p.setLandmarkDistanceThreshold(cfg.landmark_distance_threshold)
    p.setDynamicOutlierRejectionThreshold(outlier_px)
    p.setRankTolerance(cfg.rank_tolerance)
    return p


def inlier_bound_px(cfg: SmootherConfig) -> float:
    """The INLIER_PROB bound [px] of one observation's reprojection error at ``pixel_noise``."""
    return cfg.pixel_noise * float(np.sqrt(-2.0 * np.log1p(-INLIER_PROB)))


class Projection:
    """Builds smart factors and converts raw pixels for them (the camera ``cam``; noise and
    smart-factor settings from ``cfg``)."""

    def __init__(self, cam: CameraModel, cfg: SmootherConfig, on_camera: bool = False, rig: bool = False):
        self.cam = cam
        self.on_camera = on_camera  # the factors act on camera poses C(j) (calibration.py)
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_noise)
        # the bundle adjustment's projections: quadratic inside the inlier bound, linear beyond
        # (Huber), so that a few mis-tracked observations do not carry the solution (the real
        # hand-held slice: 5 of 8169 beyond 10 px at the least-squares optimum, one 2563 px,
        # held 99.97% of the cost); 'none' the least squares of before
        self.ba_noise = self.noise if cfg.batch_loss == "none" else gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(inlier_bound_px(cfg) / cfg.pixel_noise), self.noise)
        self.params = _smart_params(cfg, cfg.outlier_threshold)
        self.gate = _smart_params(cfg, inlier_bound_px(cfg))  # the gate at the solution
        self.body_P_sensor = gtsam.Pose3() if on_camera else gtsam.Pose3(cam.T_B_C)
        self._C_P_B = gtsam.Pose3(cam.T_B_C).inverse()
        self.rig_sensors: list = []  # a rig's cameras in the variable's frame (set_rig)
        c = list(cam.coeffs) + [0.0] * (5 - len(cam.coeffs))
        if cam.distortion == "radtan" and c[4] == 0.0 and not rig:
            self.K = gtsam.Cal3DS2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy, c[0], c[1], c[2], c[3])
            self._cls = gtsam.SmartProjectionPoseFactorCal3DS2
            self._rig = (gtsam.SmartProjectionRigFactorPinholePoseCal3DS2, gtsam.CameraSetPinholePoseCal3DS2,
                         gtsam.PinholePoseCal3DS2)
            self.raw = True
        else:  # equidistant, pinhole, radtan with k3 (Cal3DS2 has no k3), a rig: undistorted pixels
            self.K = gtsam.Cal3_S2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy)
            self._cls = gtsam.SmartProjectionPoseFactorCal3_S2
            self._rig = (gtsam.SmartProjectionRigFactorPinholePoseCal3_S2, gtsam.CameraSetPinholePoseCal3_S2,
                         gtsam.PinholePoseCal3_S2)
            self.raw = False

    def pixels(self, uv: np.ndarray, cam: CameraModel | None = None) -> np.ndarray:
        """What the factors measure: raw pixels (Cal3DS2) or undistorted pixels (Cal3_S2); of a
        rig's camera ``cam``, undistorted through its model into this camera's pinhole."""
        if self.raw:
            return np.asarray(uv, float)
        xy = undistort_points(cam or self.cam, uv)
        return xy * [self.cam.fx, self.cam.fy] + [self.cam.cx, self.cam.cy]

    def set_rig(self, cameras) -> None:
        """The rig's cameras (CameraModel each, this camera first): observations [pixel, index]
        (module docstring)."""
        self.rig_sensors = [self._C_P_B.compose(gtsam.Pose3(c.T_B_C)) if self.on_camera else gtsam.Pose3(c.T_B_C)
                            for c in cameras]

    def factor(self, obs, gated: bool = False):
        """A smart factor from [(key, measurement)]: a pixel (2,), a rig's [pixel, camera index]
        (3,), or with a rolling shutter [pixel, R_B_S, p_B_S] (14,) (a rig of one camera per
        observation, module docstring); ``gated``: its outlier rejection at the gate of the
        solution (inlier_bound_px)."""
        params = self.gate if gated else self.params
        if len(obs[0][1]) > 2:
            fixed = len(obs[0][1]) == 3  # the rig's cameras, or one camera per observation
            factor_cls, rig_cls, camera_cls = self._rig
            rig = rig_cls()
            for pose in self.rig_sensors if fixed else (self.sensor(z) for _, z in obs):
                rig.push_back(camera_cls(pose, self.K))
            f = factor_cls(self.noise, rig, params)
            for i, (key, z) in enumerate(obs):
                f.add(np.array([z[0], z[1]], float), key, int(z[2]) if fixed else i)
            return f
        f = self._cls(self.noise, self.K, self.body_P_sensor, params)
        for key, z in obs:
            f.add(gtsam.Point2(float(z[0]), float(z[1])), key)
        return f

    def landmark_factors(self, obs, landmark_key):
        """The same observations [(key, measurement)] as projection factors on an explicit
        landmark variable (the batch's bundle adjustment), each with its body_P_sensor and the
        Huber loss of ``batch_loss`` at the inlier bound (inlier_bound_px)."""
        cls = gtsam.GenericProjectionFactorCal3DS2 if self.raw else gtsam.GenericProjectionFactorCal3_S2
        return [cls(np.asarray(z[:2], float), self.ba_noise, key, landmark_key, self.K, False, False,
                    self.sensor(z) if len(z) > 2 else self.body_P_sensor) for key, z in obs]

    def sensor(self, z: np.ndarray):
        """The pose of a rolling-shutter measurement's camera in the variable's frame: its
        body_P_sensor (sensor_pose), or on a camera pose C(j) the camera's own motion to the row,
        T_C_B body_P_sensor (T_C_B from the calibration: the motion is a few mm); of a rig's
        [pixel, index], that camera's."""
        if len(z) == 3:
            return self.rig_sensors[int(z[2])]
        return self._C_P_B.compose(sensor_pose(z)) if self.on_camera else sensor_pose(z)


def _frames_between(tracks: FeatureTracks, first: int, last: int) -> FeatureTracks:
    """``tracks`` with only frames [first, last]'s observations (the frame indices kept)."""
    m = (tracks.frame_idx >= first) & (tracks.frame_idx <= last)
    return FeatureTracks(tracks.frame_t_ns, tracks.frame_idx[m], tracks.track_id[m], tracks.uv[m])


def sensor_pose(z: np.ndarray):
    """The body_P_sensor (Pose3) of a rolling-shutter measurement [pixel, R_B_S (9), p_B_S (3)]."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(z[2:11], float).reshape(3, 3)), np.asarray(z[11:14], float))


def joint_prior(keys: list, values, cov: np.ndarray):
    """One Gaussian prior on several variables at once - ``keys`` (Pose3, Vector or ConstantBias
    variables) at their ``values`` - with the joint covariance ``cov`` over their GTSAM tangents
    in that order (a Pose3's [rotation, translation], body frame): what a restarted solver is
    told of a keyframe from the marginal of the graph it replaces (incremental.py, a restart keeps
    the correlations the separate priors would drop). Error per block: Log(x0^-1 x) for a
    pose (Jacobian LogmapDerivative), x - x0 for the others (identity)."""
    kinds, means, dims = [], [], []
    for k in keys:
        ch = chr(gtsam.Symbol(k).chr())
        if ch in "xce":
            kinds.append("pose"), means.append(values.atPose3(k)), dims.append(6)
        elif ch == "b":
            kinds.append("bias"), means.append(values.atConstantBias(k).vector()), dims.append(6)
        else:
            v = np.asarray(values.atVector(k), float)
            kinds.append("vector"), means.append(v), dims.append(len(v))
    ends = np.cumsum(dims)
    n = int(ends[-1])

    def error(this, vals, H):
        e = np.zeros(n)
        logs = []
        for i, (k, kind, m) in enumerate(zip(keys, kinds, means)):
            lo = ends[i] - dims[i]
            if kind == "pose":
                logs.append(gtsam.Pose3.Logmap(m.between(vals.atPose3(k))))
                e[lo:ends[i]] = logs[-1]
            elif kind == "bias":
                e[lo:ends[i]] = vals.atConstantBias(k).vector() - m
            else:
                e[lo:ends[i]] = np.asarray(vals.atVector(k), float) - m
        if H is not None:
            p = 0
            for i, kind in enumerate(kinds):
                lo = ends[i] - dims[i]
                block = np.zeros((n, dims[i]))
                if kind == "pose":
                    block[lo:ends[i]] = gtsam.Pose3.LogmapDerivative(logs[p])
                    p += 1
                else:
                    block[lo:ends[i]] = np.eye(dims[i])
                H[i] = block
        return e

    return gtsam.CustomFactor(gaussian(cov), list(keys), error)


def bias(b_a, b_g):
    """gtsam ConstantBias from b_a [m/s^2] and b_g [rad/s]."""
    return gtsam.imuBias.ConstantBias(np.asarray(b_a, float), np.asarray(b_g, float))


def pose(R, p):
    """gtsam Pose3 from R_W_B (3, 3) and p_W (3,) [m]."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R, float)), np.asarray(p, float))


def gaussian(cov: np.ndarray):
    """A Gaussian noise model with covariance ``cov`` (symmetrised)."""
    cov = 0.5 * (cov + cov.T)
    return gtsam.noiseModel.Gaussian.Covariance(cov)


# A loop edge's Huber threshold on its whitened error (GTSAM's robust noise): one its
# neighbours disagree with is down-weighted, not obeyed (docs/loop_closure.md).
LOOP_HUBER_K = 1.345


def loop_factor(key_match: int, key_query: int, T_match_query: np.ndarray, cov: np.ndarray):
    """A loop closure as a BetweenFactorPose3 from the matched pose to the query's:
    T_match_query with its covariance ([rotation, translation] in the query's body frame, the
    factor's own tangent space) under a Huber loss (LOOP_HUBER_K)."""
    huber = gtsam.noiseModel.mEstimator.Huber.Create(LOOP_HUBER_K)
    noise = gtsam.noiseModel.Robust.Create(huber, gaussian(np.asarray(cov, float)))
    return gtsam.BetweenFactorPose3(key_match, key_query, gtsam.Pose3(np.asarray(T_match_query, float)), noise)


def world_covariance(C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A 9x9 covariance in GTSAM's tangents [rotation (body), translation (body), velocity] ->
    the outputs' [rotation (body), position (world), velocity (world)]: p = t + R dt."""
    T = np.eye(9)
    T[3:6, 3:6] = R
    return T @ C @ T.T


def keyframe_covariance(solver, j: int, nav) -> np.ndarray:
    """9x9 [rotation (body), position (world), velocity (world)] marginal covariance of
    keyframe j from an iSAM2, fixed-lag smoother or Marginals ``solver`` (pose and velocity
    marginals; their cross-covariance is not available from iSAM2 and is left zero)."""
    C = np.zeros((9, 9))
    C[:6, :6] = solver.marginalCovariance(X(j))
    C[6:, 6:] = solver.marginalCovariance(V(j))
    return world_covariance(C, nav.pose().rotation().matrix())


# Keyframes per joint-marginal query of the batch's covariances: GTSAM's marginal of one key
# walks the Bayes tree to its root (2.1 ms a key on a 15 s segment); a joint marginal of 20
# keyframes' X and V costs the same as 2 single ones (4x faster per keyframe; 100 at once: 3x
# slower than 20) and gives the pose-velocity cross-covariance too.
JOINT_MARGINAL_KEYFRAMES = 20


def marginals(gfg, values):
    """The marginals of a linear graph ``gfg`` (linearised at ``values``): GTSAM's Marginals
    (COLAMD); if its Cholesky test takes the system as undetermined (an ordering-dependent
    verdict on a long run's gauge: docs/smoother.md "The gauge at iSAM2's horizon"), a Bayes
    tree of the keyframes eliminated oldest first (else newest first), which answers the same
    queries; GTSAM's first error if none passes."""
    try:
        return gtsam.Marginals(gfg, values)
    except RuntimeError as e:
        failed = e
    timed = sorted(gfg.keys(), key=_time_order)
    for order in (timed, timed[::-1]):
        try:
            return gfg.eliminateMultifrontal(gtsam.Ordering(order))
        except RuntimeError:
            pass
    raise failed


# Smart factors summed into one HessianFactor per run of keyframes this long (:func:`linearize`):
# the batch's longest smart factor (batch_max_factor_keyframes), so a sum couples no keyframes
# farther apart than one factor does already, and the elimination's cliques stay as they were.
SUMMED_SPAN_KEYFRAMES = 60

_SMART = tuple(c for n, c in vars(gtsam).items() if n.startswith("SmartProjection") and isinstance(c, type)
               and issubclass(c, gtsam.NonlinearFactor))


def linearize(graph, values, span: int = SUMMED_SPAN_KEYFRAMES):
    """``graph`` linearised at ``values``, the same Gaussian in far less memory: its smart
    factors in runs (graph order) whose keyframes lie within ``span``, each run summed into one
    HessianFactor on the union of its keys (a sum of quadratics is one quadratic). A smart
    factor linearises to a dense Hessian on all its poses, (6 L)^2 numbers for L keyframes, and
    neighbouring tracks share most of theirs: a 30 s segment's covariance graph took 566 MB as
    one factor per track and 70 MB summed (docs/long_recording.md "Memory of the split batch")."""
    rest, gfg = gtsam.NonlinearFactorGraph(), gtsam.GaussianFactorGraph()
    run, lo, hi = gtsam.NonlinearFactorGraph(), 0, 0

    def flush():
        if run.size():
            lin = run.linearize(values)
            gfg.push_back(gtsam.HessianFactor(lin) if lin.size() > 1 else lin.at(0))

    for i in range(graph.size()):
        f = graph.at(i)
        js = [keyframe_of(k) for k in f.keys()] if isinstance(f, _SMART) else [None]
        if None in js:
            rest.add(f)
            continue
        a, b = min(js), max(js)
        if run.size() and max(b, hi) - min(a, lo) > span:
            flush()
            run = gtsam.NonlinearFactorGraph()
        lo, hi = (min(a, lo), max(b, hi)) if run.size() else (a, b)
        run.add(f)
    flush()
    gfg.push_back(rest.linearize(values))
    return gfg


def keyframe_of(key: int) -> int | None:
    """The keyframe index of a per-keyframe key (X, V, B, or the camera pose C), None for the
    others (the calibration's)."""
    sym = gtsam.Symbol(key)
    return sym.index() if chr(sym.chr()) in "xvbc" else None


def _time_order(key: int) -> tuple:
    j = keyframe_of(key)
    return (0, j, gtsam.Symbol(key).chr()) if j is not None else (1, 0, gtsam.Symbol(key).chr())


def joint_covariances(marginals, js, missing: dict | None = None) -> dict:
    """Keyframe j -> 9x9 GTSAM-tangent [pose (6), velocity (3)] joint marginal covariance, for the
    keyframes ``js`` of a Marginals (or a GaussianBayesTree: :func:`marginals`), in joint
    queries of JOINT_MARGINAL_KEYFRAMES. With ``missing`` (a dict) a refused query is asked again
    keyframe by keyframe and a keyframe refused alone is left out (``missing[j]``: why), so one
    bad query costs only its own keyframes; without, the refusal is raised."""
    js = list(js)
    out = {}
    for i in range(0, len(js), JOINT_MARGINAL_KEYFRAMES):
        chunk = js[i:i + JOINT_MARGINAL_KEYFRAMES]
        try:
            J = marginals.jointMarginalCovariance([k for j in chunk for k in (X(j), V(j))])
        except (RuntimeError, IndexError, ValueError) as e:
            if missing is None:
                raise
            if len(chunk) == 1:
                missing[chunk[0]] = " ".join(str(e).split())[:200]
                continue
            for j in chunk:
                out.update(joint_covariances(marginals, [j], missing))
            continue
        for j in chunk:
            C = np.zeros((9, 9))
            C[:6, :6], C[6:, 6:] = J.at(X(j), X(j)), J.at(V(j), V(j))
            C[:6, 6:] = J.at(X(j), V(j))
            C[6:, :6] = C[:6, 6:].T
            out[j] = C
    return out


# The least inlier points a keyframe's pose from vision needs (KeyframeFactors.resection).
RESECTION_MIN_POINTS = 8

# Seconds of IMU readings kept either side of a stretch's frames (KeyframeFactors.between):
# preintegration interpolates at the frame times from the samples around them.
IMU_MARGIN_S = 1.0


class KeyframeFactors:
    """The smoother's factors on keyframe states X(j) (Pose3), V(j) (world velocity), B(j)
    (ConstantBias): preintegration, priors, smart factors, and the trajectory at every camera
    frame from the keyframe estimates. Shared by the smoothers and graph-msckf."""

    def __init__(self, imu: ImuSamples, noise: ImuNoise, camera: CameraModel, tracks: FeatureTracks,
                 gravity: float, cfg: SmootherConfig, calib: CameraCalibration | None = None, rig: tuple = ()):
        self._args = (imu, noise, camera, tracks, gravity, cfg, calib)
        self.rig = tuple(rig)  # the other cameras: (CameraModel, FeatureTracks on these frames)
        self.imu = imu
        self.tracks = tracks
        self.cfg = cfg
        self.params = imu_params(noise, gravity, cfg.integration_sigma)
        self.bias_walks_raised = bias_walks(noise)[1]  # {name: (stated, used)}
        self.gauge_cap_m = gauge_cap_m(noise, cfg.integration_sigma, cfg.keyframe_interval_s)
        self.stream = ImuStream(imu, self.params, cfg.imu_substeps, noise, gravity, cfg.integration_sigma)
        self.calib = calib  # the camera's calibration as variables (calibration.py), or None
        self.proj = Projection(camera, cfg, on_camera=calib is not None, rig=bool(self.rig))
        if self.rig:
            self.proj.set_rig([camera] + [cam for cam, _ in self.rig])

    def __reduce__(self):  # to a worker process: rebuilt there from its inputs (no GTSAM objects)
        return KeyframeFactors, self._args + (self.rig,)

    def frames_only(self) -> "KeyframeFactors":
        """These factors with the tracks' frame times but none of their observations: what a
        batch worker needs (the batch's problem carries its observations as flat arrays), at a
        fraction of the bytes (a 30-minute recording's observations are 135 MB)."""
        imu, noise, camera, tracks, gravity, cfg, calib = self._args
        empty = FeatureTracks(tracks.frame_t_ns, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
        return KeyframeFactors(imu, noise, camera, empty, gravity, cfg, calib, tuple((c, empty) for c, _ in self.rig))

    def between(self, first: int, last: int) -> "KeyframeFactors":
        """These factors with only camera frames [first, last]'s observations and the IMU's
        readings around them (IMU_MARGIN_S): what a worker running that stretch needs (the
        frame indices stay the whole sequence's)."""
        imu, noise, camera, tracks, gravity, cfg, calib = self._args
        margin = int(IMU_MARGIN_S * 1e9)
        near = imu.slice_time(int(tracks.frame_t_ns[first]) - margin, int(tracks.frame_t_ns[last]) + margin)
        return KeyframeFactors(near, noise, camera, _frames_between(tracks, first, last), gravity, cfg, calib,
                               tuple((c, _frames_between(tr, first, last)) for c, tr in self.rig))

    def observations(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(track ids, measured pixels) of a camera frame (raw or undistorted: Projection)."""
        ids, uv = self.tracks.at_frame(frame)
        return ids, self.proj.pixels(uv) if len(uv) else uv

    def rig_observations(self, frame: int, ids: np.ndarray, z: np.ndarray, nav=None, b=None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Camera frame ``frame``'s measurements from every camera of the rig: the first's
        (``ids`` at ``z``: :meth:`with_rows` of its :meth:`observations`) and the other cameras',
        in the form of :meth:`_on_camera` (module docstring), as (track ids, measurements); the
        first camera's alone without a rig. When a camera of the rig has a rolling shutter,
        every measurement is [pixel, R_B_S, p_B_S]: a rolling-shutter camera's at its rows'
        poses from the keyframe's state (nav: NavState, b: ConstantBias), the others' fixed."""
        if not self.rig:
            return ids, z
        rows = self.rig_rows
        if rows and z.shape[1] == 2:  # a global-shutter first camera among rolling-shutter ones
            z = self._on_camera(self.proj.cam, 0, z, True)
        all_ids, all_z = [ids], [z if rows else self._on_camera(self.proj.cam, 0, z, False)]
        for k, (cam, tracks) in enumerate(self.rig, 1):
            other, uv = tracks.at_frame(frame)
            if len(other):
                all_ids.append(other)
                zk = self.proj.pixels(uv, cam)
                all_z.append(self._row_poses(cam, frame, uv, zk, nav, b) if rows and cam.readout_s > 0
                             else self._on_camera(cam, k, zk, rows))
        return np.concatenate(all_ids), np.vstack(all_z)

    @property
    def rig_rows(self) -> bool:
        """Whether a camera of the rig has a rolling shutter (its measurements then carry poses)."""
        return any(c.readout_s > 0 for c in [self.proj.cam] + [cam for cam, _ in self.rig])

    @staticmethod
    def _on_camera(cam: CameraModel, k: int, z: np.ndarray, rows: bool) -> np.ndarray:
        """Pixels ``z`` (n, 2) as measurements of the rig's camera ``k`` (``cam``): [pixel, k]
        (n, 3), or with ``rows`` [pixel, R_B_C, p_B_C] (n, 14)."""
        z = np.asarray(z, float).reshape(-1, 2)
        n = len(z)
        if not rows:
            return np.hstack([z, np.full((n, 1), float(k))])
        return np.hstack([z, np.tile(cam.T_B_C[:3, :3].reshape(1, 9), (n, 1)), np.tile(cam.T_B_C[:3, 3], (n, 1))])

    def with_rows(self, frame: int, z: np.ndarray, nav, b) -> np.ndarray:
        """The measurements of camera frame ``frame`` (its :meth:`observations` pixels ``z``):
        ``z`` itself for a global shutter; with a rolling shutter each pixel with the camera's
        pose in the body frame at its row's time, [pixel, R_B_S (9), p_B_S (3)] (n, 14), from
        the keyframe's state (nav: NavState, b: ConstantBias) at the frame (module docstring)."""
        cam = self.proj.cam
        if cam.readout_s == 0 or not len(z):
            return z
        _, uv = self.tracks.at_frame(frame)
        return self._row_poses(cam, frame, uv, z, nav, b)

    def _row_poses(self, cam: CameraModel, frame: int, uv: np.ndarray, z: np.ndarray, nav, b) -> np.ndarray:
        """[z, R_B_S, p_B_S] (n, 14): camera ``cam``'s pose in the body frame at the time of each
        raw pixel ``uv``'s row (frame ``frame``, from the keyframe's state nav, b)."""
        R = nav.pose().rotation().matrix()
        dR, dp = body_motion(self.imu, int(self.tracks.frame_t_ns[frame]), row_times_s(cam, uv), R,
                             nav.velocity(), b.gyroscope(), b.accelerometer(), np.asarray(self.params.n_gravity))
        R_BC, p_BC = cam.T_B_C[:3, :3], cam.T_B_C[:3, 3]
        return np.hstack([z, (dR @ R_BC).reshape(-1, 9), dR @ p_BC + dp])

    def imu_factor(self, j: int, frame0: int, frame1: int, b) -> tuple:
        """(CombinedImuFactor from keyframe j-1 to j, its preintegration at bias b) for the
        readings between camera frames frame0 and frame1."""
        t = self.tracks.frame_t_ns
        pim = self.stream.preintegrate(int(t[frame0]), int(t[frame1]), b)
        return gtsam.CombinedImuFactor(X(j - 1), V(j - 1), X(j), V(j), B(j - 1), B(j), pim), pim

    def priors(self, graph, j: int, seed: Seed, state, b, with_extrinsics: bool = False) -> None:
        """Separate priors on X(j), V(j), B(j) at (state: a NavState, b) with the seed's
        covariances (the position's turned into GTSAM's body-frame translation perturbation).
        ``with_extrinsics`` (and E estimated): one joint prior on them and E instead
        (CameraCalibration.seed_prior; calib.start then adds none on E)."""
        if with_extrinsics and self.calib is not None and self.calib.extrinsics is not None:
            graph.add(self.calib.seed_prior(seed, (X(j), V(j), B(j)), state.pose(), state.velocity(), b))
            return
        cov = np.zeros((6, 6))
        cov[:3, :3] = seed.cov_rot
        R = state.pose().rotation().matrix()
        cov[3:, 3:] = R.T @ seed.cov_pos @ R  # GTSAM's translation perturbation is body-frame
        graph.add(gtsam.PriorFactorPose3(X(j), state.pose(), gaussian(cov)))
        graph.add(gtsam.PriorFactorVector(V(j), state.velocity(), gaussian(seed.cov_vel)))
        bc = np.zeros((6, 6))
        bc[:3, :3] = seed.cov_ba
        bc[3:, 3:] = seed.cov_bg
        graph.add(gtsam.PriorFactorConstantBias(B(j), b, gaussian(bc)))

    def zero_velocity(self, j: int, sigma: float):
        """v_W(j) = 0 with ``sigma`` [m/s] (a keyframe at rest)."""
        return gtsam.PriorFactorVector(V(j), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sigma))

    def at_rest(self, frame0: int, frame1: int, b, prev: dict, ids: np.ndarray, z: np.ndarray) -> bool:
        """The vehicle stood still between camera frames frame0 and frame1 (vigraph.standstill:
        the IMU, bias-corrected with b, reads rest and the tracks ``ids`` at ``z`` moved less than
        ``zupt_disparity_px`` from ``prev`` (track id -> pixel at frame0))."""
        t = self.tracks.frame_t_ns
        return at_rest(self.imu, int(t[frame0]), int(t[frame1]), b.gyroscope(), b.accelerometer(),
                       float(np.linalg.norm(self.params.n_gravity)), prev, ids, z, self.cfg.zupt_disparity_px)

    def pose_key(self, k: int) -> int:
        """The variable a vision factor of keyframe k acts on: its camera pose C(k) when the
        calibration is estimated, else its body pose X(k)."""
        return C(k) if self.calib is not None else X(k)

    def smart_factor(self, obs, gated: bool = False):
        """A smart projection factor from [(keyframe index, pixel (2,))] (``gated``:
        Projection.factor)."""
        return self.proj.factor([(self.pose_key(k), p) for k, p in obs], gated)

    def camera(self, graph, values, j: int, frame: int, nav, b, E, td: float) -> None:
        """Keyframe j's camera pose C(j) (when the calibration is estimated): its value from the
        body's (nav) and the estimates E, t_d, and its tie (calibration.py) with the keyframe's
        twist [w_B, v_B] (the gyro's at the frame minus b, the body-frame velocity)."""
        w = readings_at(self.imu, self.tracks.frame_t_ns[frame:frame + 1])[0, :3] - b.gyroscope()
        tau = np.r_[w, nav.pose().rotation().matrix().T @ nav.velocity()]
        values.insert(C(j), CameraCalibration.camera_value(nav.pose(), E, td, tau))
        graph.add(self.calib.tie(j, X(j), tau))

    def resection(self, pose0, points: np.ndarray, z: np.ndarray):
        """The body pose (Pose3) that projects the world points ``points`` (n, 3) onto the
        measured pixels ``z`` (n, 2: :meth:`observations`' raw or undistorted) through the
        camera, by Levenberg-Marquardt from ``pose0`` with a Huber loss at the outlier threshold:
        a keyframe's pose from vision where the IMU measured nothing (incremental.py: the
        prediction across a gap). None when fewer than RESECTION_MIN_POINTS points are inliers of
        the result or it does not converge."""
        if len(points) < RESECTION_MIN_POINTS:
            return None
        from gtsam.symbol_shorthand import L
        proj = self.proj
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.outlier_threshold),
                                               proj.noise)
        cls = gtsam.GenericProjectionFactorCal3DS2 if proj.raw else gtsam.GenericProjectionFactorCal3_S2
        B_P_C = gtsam.Pose3(proj.cam.T_B_C)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        fixed = gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
        for i, (p, uv) in enumerate(zip(points, z)):
            graph.add(cls(np.asarray(uv[:2], float), noise, X(0), L(i), proj.K, False, False, B_P_C))
            graph.add(gtsam.PriorFactorPoint3(L(i), np.asarray(p, float), fixed))
            values.insert(L(i), np.asarray(p, float))
        values.insert(X(0), pose0)
        try:
            out = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
        except RuntimeError:
            return None
        pose = out.atPose3(X(0))
        cam = gtsam.PinholeCameraCal3DS2(pose.compose(B_P_C), proj.K) if proj.raw else \
            gtsam.PinholeCameraCal3_S2(pose.compose(B_P_C), proj.K)
        inliers = 0
        for p, uv in zip(points, z):
            try:
                inliers += np.linalg.norm(cam.project(np.asarray(p, float)) - uv[:2]) < self.cfg.outlier_threshold
            except RuntimeError:  # behind the camera
                pass
        return pose if inliers >= RESECTION_MIN_POINTS else None

    def triangulate(self, obs, values):
        """The smart factor's triangulation of [(keyframe index, pixel)] at ``values`` (a Point3;
        the start of the batch's explicit landmark), or None when that is degenerate, behind a
        camera, beyond the landmark distance threshold or an outlier by the smart factors' test
        (the track then gets no factor, as a smart factor would give none there)."""
        p = self.smart_factor(obs).point(values)
        return p.get() if p.valid() else None

    def trajectory(self, keyframes: np.ndarray, states: dict, covs: dict) -> Trajectory:
        """One row per camera frame from the first estimated keyframe: the keyframe estimates
        (states: keyframe index -> (NavState, ConstantBias)), and for the frames between them
        the IMU prediction from the previous keyframe. Covariances (covs: keyframe index ->
        9x9) are propagated to those frames with the prediction's Jacobian and the
        preintegration noise (the bias uncertainty left out):
        dth_f = dR^T dth_j + n_th, dp_f = dp_j + dt dv_j - R_j [dp]x dth_j + R_j n_p,
        dv_f = dv_j - R_j [dv]x dth_j + R_j n_v (body-frame rotation errors); the rows of a
        keyframe without one (its marginal refused) get NaN, the others keep theirs."""
        t = self.tracks.frame_t_ns
        rows_t, P, R, Vs, bg, ba, C = [], [], [], [], [], [], []
        have_cov = len(covs) > 0
        none = np.full((9, 9), np.nan)
        js = sorted(states)
        for a, j in enumerate(js):
            nav, b = states[j]
            end = int(keyframes[js[a + 1]]) if a + 1 < len(js) else int(keyframes[j]) + 1
            for f in range(int(keyframes[j]), end):
                if f == keyframes[j]:
                    n, cov = nav, covs.get(j, none)
                else:
                    pim = self.stream.preintegrate(int(t[keyframes[j]]), int(t[f]), b)
                    n = pim.predict(nav, b)
                    cov = _predicted_covariance(covs[j], nav, pim) if j in covs else none
                rows_t.append(t[f])
                P.append(n.pose().translation())
                R.append(n.pose().rotation().matrix())
                Vs.append(n.velocity())
                ba.append(b.accelerometer())
                bg.append(b.gyroscope())
                if have_cov:
                    C.append(cov)
        return Trajectory(np.array(rows_t, dtype=np.int64), np.array(P), np.array(R), np.array(Vs),
                          np.array(bg), np.array(ba), np.array(C) if have_cov else None)


def _predicted_covariance(C: np.ndarray, nav, pim) -> np.ndarray:
    """The 9x9 output covariance of pim.predict(nav) from the keyframe's C (docstring of
    KeyframeFactors.trajectory); pim.preintMeasCov is ordered [rotation, position, velocity, ...]."""
    R = nav.pose().rotation().matrix()
    A = np.eye(9)
    A[0:3, 0:3] = pim.deltaRij().matrix().T
    A[3:6, 0:3] = -R @ skew(pim.deltaPij())
    A[3:6, 6:9] = pim.deltaTij() * np.eye(3)
    A[6:9, 0:3] = -R @ skew(pim.deltaVij())
    G = np.eye(9)
    G[3:6, 3:6] = R
    G[6:9, 6:9] = R
    out = A @ C @ A.T + G @ pim.preintMeasCov()[:9, :9] @ G.T
    return 0.5 * (out + out.T)
