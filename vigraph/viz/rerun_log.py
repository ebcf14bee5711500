"""A run logged to Rerun (``rerun-sdk``, the optional extra ``viz``): ``vigraph run ... --viz
rerun`` streams it to a spawned viewer, ``--viz out.rrd`` writes a file to open later with
``rerun out.rrd`` (the HTML report of ``vigraph compare`` stays the default view).

Entities (timeline ``time``: seconds from the dataset's first IMU sample, and ``frame``):

- ``world`` (z up): ``estimate/path`` and ``ground_truth/path`` (static line strips; the ground
  truth moved into the estimate's frame by the position + yaw alignment on the first pose, the
  estimator's own gauge), with loop closure ``odometry/path`` (the estimate without loops) and
  ``loops`` (an edge between the two poses of each accepted loop), ``estimate/body`` (the pose over time) with ``camera`` under it (the
  calibration's T_B_C and pinhole: its frustum in 3-D) and ``camera/image`` (the frame, JPEG)
  with ``camera/image/features`` (the tracks seen in it, coloured by what the back-end did with
  the track: green used in an update, red rejected by its tests, blue kept as a SLAM landmark,
  grey not reported: too short, still open at the end, or a back-end that does not say - the
  MSCKF and graph-msckf report their gate's verdicts, iSAM2 its smart factors' triangulation at
  the solution);
  ``estimate/uncertainty`` (the pose's 95% position ellipsoid over time), ``keyframes`` (static:
  each keyframe's 95% position ellipsoid, and its body axes in ``keyframes/axes``), ``estimate/window`` (the filter's window: the
  positions of the states it keeps after each frame, for back-ends that report it) and
  ``init_window`` (the closed-form initialisation's frames);
- ``init`` (a text document: what the closed form found);
- live (``--viz rerun``, or ``viz.live: true`` in a file): ``world/estimate/live`` and
  ``live_path``, each state as the back-end estimates it (a filter's every frame, a smoother's keyframes before smoothing moves
  them), so the run is watched while it goes;
- ``plots/velocity/*``, ``plots/speed`` (and the ground truth's), ``plots/gyro_bias/*``,
  ``plots/accel_bias/*``, ``plots/nees/*`` with the 95% single-pose bounds (against ground truth
  in the first-pose gauge, as the report's).

The 95% ellipsoid of a 3-D Gaussian has half-axes sqrt(chi2_3(0.95)) = 2.80 sigma along the
eigenvectors of the position covariance.
"""

from __future__ import annotations

import os
import sys
import uuid
from pathlib import Path

import numpy as np

from ..errors import ConfigError, VigraphError

# Colours of a feature by its track's status (RGB).
STATUS_COLORS = {"used": (40, 200, 60), "rejected": (230, 40, 40), "slam": (40, 120, 255), None: (160, 160, 160)}
ELLIPSOID_SIGMAS = float(np.sqrt(7.814727903251178))  # chi2.ppf(0.95, 3)
LIVE_PATH_EVERY = 10


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ConfigError("--viz needs rerun-sdk: the viz extra, pip install -e '.[viz]' in the source tree (or pip install rerun-sdk)") from None
    return rr


def check_target(target: str, overwrite: bool = False, inputs=()) -> None:
    """Refuse before any work: no rerun-sdk, an .rrd that exists (unless ``overwrite`` and it is
    a previous run's recording: vigraph.io.outputs), a target that is neither 'rerun' nor a file
    ending .rrd, or 'rerun' without a display."""
    _rerun()
    if target == "rerun":
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise ConfigError("--viz rerun: no display to open a viewer on (DISPLAY is unset); "
                              "--viz out.rrd writes a file to open with `rerun out.rrd`")
        return
    path = Path(target)
    if path.suffix != ".rrd":
        raise ConfigError(f"--viz {target}: 'rerun' (spawn the viewer) or a file name ending .rrd")
    from ..io.outputs import check_output
    check_output(path, "run", overwrite, inputs, kind="file", flag="--viz")
    if not path.parent.is_dir():
        raise ConfigError(f"--viz {target}: folder {path.parent} does not exist")


class RerunLog:
    """One run's recording: made, it spawns the viewer or starts the .rrd (written beside the
    target and moved onto it by ``close``, so an existing file is replaced only by a whole
    one); ``dataset`` / ``init`` / ``result`` log each stage when it is done, ``live_state``
    each state while the back-end runs (when ``live``, always for a viewer)."""

    def __init__(self, target: str, name: str = "vigraph", live: bool = False):
        rr = _rerun()
        self.rr, self.target = rr, target
        # a recording id of its own: two runs of one name in one viewer stay two recordings
        self.rec = rr.RecordingStream("vigraph", recording_id=f"{name}-{uuid.uuid4().hex[:8]}")
        self._tmp = None
        if target == "rerun":
            # the viewer ships beside this Python (rerun-sdk's `rerun`), which an unactivated
            # .venv leaves off PATH
            here = Path(sys.executable).parent
            if (here / "rerun").exists() and str(here) not in os.environ.get("PATH", "").split(os.pathsep):
                os.environ["PATH"] = f"{here}{os.pathsep}{os.environ.get('PATH', '')}"
            try:
                self.rec.spawn(default_blueprint=_blueprint())
            except Exception as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise VigraphError(f"--viz rerun: the viewer cannot be started ({first}); --viz out.rrd writes "
                                   "a file") from None
        else:
            path = Path(target)
            self._tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
            self.rec.save(str(self._tmp), default_blueprint=_blueprint())
        self.rec.send_recording_name(name)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.t0 = None
        self.live = live or target == "rerun"  # a viewer watches: the back-end's states as they come
        self._live_path: list = []

    def _time(self, t_ns) -> np.ndarray:
        return (np.asarray(t_ns, np.int64) - self.t0) * 1e-9

    def _series(self, path: str, t_ns, values, name: str, color) -> None:
        rr = self.rr
        self.rec.send_columns(path, indexes=[rr.TimeColumn("time", duration=self._time(t_ns))],
                              columns=rr.Scalars.columns(scalars=np.asarray(values, float)))
        self.rec.log(path, rr.SeriesLines(names=name, colors=[color]), static=True)

    def dataset(self, ds) -> None:
        """The dataset's clock origin and camera (the ground truth comes with the result, in
        the estimate's frame)."""
        self.t0 = int(ds.imu.t_ns[0])
        cam = ds.camera
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
        self.rec.log("world/estimate/body/camera", self.rr.Transform3D(translation=cam.T_B_C[:3, 3],
                                                                       mat3x3=cam.T_B_C[:3, :3]), static=True)
        self.rec.log("world/estimate/body/camera", self.rr.Pinhole(image_from_camera=K,
                                                                   resolution=[cam.width, cam.height]), static=True)

    def live_state(self, frame: int, t_ns: int, R_W_B: np.ndarray, p_W: np.ndarray) -> None:
        """A state as the back-end estimates it (BackendInput.observer): ``estimate/live`` and
        its path so far (re-sent every LIVE_PATH_EVERY states)."""
        rr = self.rr
        self.rec.set_time("time", duration=float(self._time(t_ns)))
        self.rec.set_time("frame", sequence=frame)
        self.rec.log("world/estimate/live", rr.Transform3D(translation=p_W, mat3x3=R_W_B))
        self._live_path.append(np.asarray(p_W, float))
        if len(self._live_path) % LIVE_PATH_EVERY == 1:
            self.rec.log("world/estimate/live_path", rr.LineStrips3D([np.array(self._live_path)], colors=[(255, 220, 0)]))

    def init(self, init) -> None:
        """The closed form's result as a text document."""
        lines = [f"# closed-form initialisation: {init.status}", "",
                 f"- branch {init.branch}, {len(init.frame_t_ns)} frames over {init.window_s:.2f} s, "
                 f"{len(init.feature_ids)} features",
                 f"- v_B0 {np.round(init.v_B0, 4).tolist()} m/s, roll {np.degrees(init.roll):.3f} deg, "
                 f"pitch {np.degrees(init.pitch):.3f} deg",
                 f"- b_a {np.round(init.b_a, 4).tolist()} m/s^2, b_g {np.round(init.b_g, 5).tolist()} rad/s"]
        if init.message:
            lines.append(f"- {init.message}")
        self.rec.log("init", self.rr.TextDocument("\n".join(lines), media_type=self.rr.MediaType.MARKDOWN), static=True)

    def result(self, ds, tracks, out_b, first_frame: int, init, jpeg_quality: int = 75, image_every: int = 1,
               odometry=None, loops=()) -> None:
        """The back-end's result: trajectory, keyframes, uncertainty, window, images with
        features, the initialisation window and the time series (module docstring); with loop
        closure, the odometry's path and each accepted loop (``loops``: (t_query_ns,
        t_match_ns)) as an edge between its two poses of the loop-closed estimate."""
        rr, rec = self.rr, self.rec
        traj = out_b.trajectory
        t = self._time(traj.t_ns)
        rec.log("world/estimate/path", rr.LineStrips3D([traj.p_W], colors=[(255, 160, 0)]), static=True)
        if odometry is not None:
            rec.log("world/odometry/path", rr.LineStrips3D([odometry.p_W], colors=[(160, 110, 40)]), static=True)
        if len(loops):
            ends = np.searchsorted(traj.t_ns, np.asarray(loops, np.int64)).clip(0, len(traj) - 1)
            rec.log("world/loops", rr.LineStrips3D(traj.p_W[ends], colors=[(230, 40, 200)], radii=0.005), static=True)
        rec.send_columns("world/estimate/body", indexes=[rr.TimeColumn("time", duration=t)],
                         columns=rr.Transform3D.columns(translation=traj.p_W, mat3x3=traj.R_W_B))
        half, quat = _ellipsoids(traj.cov)
        if half is not None:
            rec.send_columns("world/estimate/uncertainty", indexes=[rr.TimeColumn("time", duration=t)],
                             columns=rr.Ellipsoids3D.columns(centers=traj.p_W, half_sizes=half, quaternions=quat))
        rows = np.asarray(out_b.keyframes, int) - first_frame
        rows = rows[(rows >= 0) & (rows < len(traj))]
        keyframes = {"centers": traj.p_W[rows], "colors": [(255, 160, 0)]}
        if half is not None:
            keyframes |= {"half_sizes": half[rows], "quaternions": quat[rows]}
        rec.log("world/keyframes", rr.Ellipsoids3D(**keyframes) if half is not None else rr.Points3D(traj.p_W[rows]),
                static=True)
        # each keyframe's body axes (x red, y green, z blue), 5% of the trajectory's extent long
        scale = 0.05 * max(float(np.ptp(traj.p_W, axis=0).max()), 0.2)
        rec.log("world/keyframes/axes", rr.Arrows3D(
            origins=np.repeat(traj.p_W[rows], 3, axis=0), vectors=scale * np.swapaxes(traj.R_W_B[rows], 1, 2).reshape(-1, 3),
            colors=np.tile([(230, 40, 40), (40, 200, 60), (40, 90, 230)], (len(rows), 1))), static=True)
        init_rows = np.searchsorted(traj.t_ns, init.frame_t_ns)
        init_rows = init_rows[init_rows < len(traj)]
        rec.log("world/init_window", rr.Points3D(traj.p_W[init_rows], colors=[(200, 0, 200)], radii=0.02), static=True)
        self._frames(ds, tracks, out_b, first_frame, jpeg_quality, image_every)
        self._plots(traj)
        gt = ds.ground_truth
        if gt is not None:
            self._ground_truth(traj, gt)

    def _frames(self, ds, tracks, out_b, first_frame, jpeg_quality, image_every) -> None:
        rr, rec = self.rr, self.rec
        traj = out_b.trajectory
        status = out_b.track_status
        colors = {k: np.array(v, np.uint8) for k, v in STATUS_COLORS.items()}
        for row in range(len(traj)):
            frame = first_frame + row
            rec.set_time("time", duration=float(self._time(traj.t_ns[row])))
            rec.set_time("frame", sequence=frame)
            if out_b.windows:
                kept = np.asarray(out_b.windows[row], int)
                rec.log("world/estimate/window", rr.Points3D(traj.p_W[kept[kept < len(traj)]], colors=[(0, 200, 200)],
                                                             radii=0.015))
            if tracks is not None and frame < tracks.n_frames:
                ids, uv = tracks.at_frame(frame)
                col = np.array([colors[status.get(int(i))] for i in ids], np.uint8).reshape(-1, 3)
                rec.log("world/estimate/body/camera/image/features", rr.Points2D(uv, colors=col, radii=2.5))
            if row % image_every == 0 and ds.has_images and ds.has_image(frame):
                try:
                    img = ds.image(frame)
                except VigraphError:
                    continue  # the tracker skipped it as well
                image = rr.Image(img)
                rec.log("world/estimate/body/camera/image", image.compress(jpeg_quality=jpeg_quality)
                        if jpeg_quality else image)

    def _plots(self, traj) -> None:
        axes = ("x", "y", "z")
        rgb = ((220, 50, 50), (50, 170, 50), (50, 90, 220))
        for name, values in (("velocity", traj.v_W), ("gyro_bias", traj.b_g), ("accel_bias", traj.b_a)):
            if values is None:
                continue
            for k in range(3):
                self._series(f"plots/{name}/{axes[k]}", traj.t_ns, values[:, k], f"{name} {axes[k]}", rgb[k])
        if traj.v_W is not None:
            self._series("plots/speed/estimate", traj.t_ns, np.linalg.norm(traj.v_W, axis=1), "speed", (255, 160, 0))

    def _ground_truth(self, traj, gt) -> None:
        from ..errors import EvalError
        from ..eval.align import align, associate
        from ..eval.metrics import nees, nees_bounds
        try:
            e, g = associate(traj, gt)
        except EvalError:
            return  # no common times: nothing to show against
        if len(e) < 2 or g.R_W_B is None:
            return
        al = align(e, g, "posyaw", 1)
        # ground truth into the estimate's frame: p_est = R^T (p_gt - t) / s
        p = (gt.p_W - al.t) @ al.R / al.s
        self.rec.log("world/ground_truth/path", self.rr.LineStrips3D([p], colors=[(120, 120, 120)]), static=True)
        if g.v_W is not None:
            self._series("plots/speed/ground_truth", g.t_ns, np.linalg.norm(g.v_W, axis=1), "speed (ground truth)",
                         (120, 120, 120))
        if e.cov is not None:
            lo, hi = nees_bounds(3)
            for name, values in nees(al.apply(e), g).items():
                self._series(f"plots/nees/{name}", e.t_ns, values, f"NEES {name}", (255, 160, 0))
            for name, v in (("bound_low", lo), ("bound_high", hi)):
                self._series(f"plots/nees/{name}", e.t_ns[[0, -1]], [v, v], f"95% bound ({v:.2f})", (120, 120, 120))

    def close(self, ok: bool = True) -> None:
        """Finish the recording: the .rrd moved onto its target (removed when not ``ok``); a
        viewer that went away (or never opened: no X server) is a warning - the run's own
        outputs are complete."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            if self._tmp is None:
                import warnings

                from ..errors import VigraphWarning
                warnings.warn(f"--viz rerun: the viewer was not reached ({first}); nothing more was shown "
                              "(--viz out.rrd writes a file)", VigraphWarning, stacklevel=2)
                return
            self._tmp.unlink(missing_ok=True)
            raise VigraphError(f"--viz {self.target}: the recording could not be written ({first})") from None
        if self._tmp is not None:
            if ok:
                from ..io.outputs import register_path
                os.replace(self._tmp, self.target)
                register_path(self.target, "run")
            else:
                self._tmp.unlink(missing_ok=True)


def _blueprint():
    """The viewer's layout: the 3-D scene beside the camera's image (features by verdict), the
    time series in tabs and the initialisation's result."""
    import rerun.blueprint as rrb
    series = [rrb.TimeSeriesView(origin=f"plots/{k}", name=name) for k, name in (
        ("velocity", "velocity [m/s]"), ("speed", "speed [m/s]"), ("gyro_bias", "gyro bias [rad/s]"),
        ("accel_bias", "accelerometer bias [m/s^2]"), ("nees", "NEES (3 dof, 95% bounds)"))]
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="estimate and ground truth"),
        rrb.Vertical(rrb.Spatial2DView(origin="world/estimate/body/camera/image",
                                       name="camera: features used (green), rejected (red), SLAM (blue)"),
                     rrb.Tabs(*series), rrb.TextDocumentView(origin="init", name="initialisation"),
                     row_shares=[3, 3, 1]),
        column_shares=[3, 2]))


def _ellipsoids(cov):
    """(half-axes (N, 3), quaternions x, y, z, w (N, 4)) of the 95% position ellipsoids of the
    [rotation, position, ...] covariances, or (None, None)."""
    if cov is None:
        return None, None
    from ..geometry import rot_to_quat_xyzw
    P = cov[:, 3:6, 3:6]
    P = np.where(np.all(np.isfinite(P), axis=(1, 2))[:, None, None], 0.5 * (P + np.swapaxes(P, 1, 2)), 0.0)
    w, V = np.linalg.eigh(P)  # rows without a covariance: a point
    V[np.linalg.det(V) < 0, :, 2] *= -1  # a rotation, not a reflection
    return ELLIPSOID_SIGMAS * np.sqrt(np.clip(w, 0, None)), rot_to_quat_xyzw(V)
