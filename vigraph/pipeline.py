"""run(dataset, config) -> RunResult: frontend -> closed-form init -> back-end -> outputs.

1. Features: cam0/tracks.csv, or the KLT tracker on the images when there is none.
2. Initialisation: from the IMU at rest when the sequence starts at rest (``init.standstill``,
   vigraph.init.static), else the closed form on successive windows from t0 (stride
   ``init.stride``) until one passes its guards (vigraph.init.first_initialization); none
   within ``init_search_s`` is an error that says why (the reasons of the windows tried).
3. The back-end registered as ``config.backend`` (vigraph.backends), from the initialisation
   window's first frame, with its own config section (BackendInput -> BackendOutput). With
   ``camera.estimate_time_offset`` a back-end that does not estimate the offset itself
   (graph-msckf; the MSCKF keeps it in its state, the smoothers in their graph) starts from
   the MSCKF's estimate (:func:`refine_time_offset`).
4. The run directory (docs/architecture.md): trajectory.tum, states.csv, init.json,
   summary.json, config.yaml, each written atomically.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .backends import BackendInput, get_backend
from .backends.seed import Seed, error_state, extrinsics_variances, seed_from_init, without_yaw
from .geometry import adjoint, se3, se3_inverse, so3_exp
from .config import RunConfig, dump_yaml, to_dict
from .errors import DatasetError, VigraphError, VigraphWarning
from .divergence import divergence
from .imu_gaps import GapPlan, blind_stretches, plan
from .imu_noise import estimate_noise, noise_to_use, sigma_as_density_error
from .init.extrinsic_check import inverted_extrinsics_error
from .init import InitSearch, first_initialization, start_of_sequence
from .init.driver import solve_start
from .io.atomic import write_json_atomic, write_text_atomic
from .io.outputs import check_output
from .io.dataset import Dataset, read_dataset
from .io.rosbag import topics_of
from .io.states import write_states
from .io.tum import write_tum
from .memory import peak_rss_mb, rss_mb
from .types import INIT_COV_LABELS, FeatureTracks, InitResult, Trajectory


@dataclass(frozen=True, eq=False)
class RunResult:
    """One run: the ``trajectory`` (world-from-body, one row per camera frame from the
    back-end's first frame; a run split at gaps holds each segment's rows, each in its own world
    frame: summary ``segments``), the closed form's ``init`` (the first segment's), the
    ``summary`` (as summary.json), the run directory ``out_dir`` (None if not written), the
    back-end's ``keyframes`` (frame indices) and the effective ``config``."""

    trajectory: Trajectory
    init: InitResult
    summary: dict
    out_dir: Path | None
    keyframes: np.ndarray | None = None
    config: RunConfig | None = None  # the effective configuration (the clock decided), as config.yaml
    odometry: Trajectory | None = None  # with loops: the back-end's estimate without them
    loops: tuple | None = None  # with loops: (t_query_ns, t_match_ns, vigraph.loops.Loop) of every verified candidate


def _time_range(ds: Dataset, tracks: FeatureTracks, cfg: RunConfig) -> tuple[int, int]:
    """(first, last) frame indices of [t0, t0 + duration] that the IMU covers (with the margin
    of the time-offset search when the offset is estimated: a frame shifted by it stays covered)."""
    margin = int(cfg.camera.time_offset_search_s * 1e9) if cfg.camera.estimate_time_offset else 0
    t_start = max(int(ds.imu.t_ns[0]) + margin, int(tracks.frame_t_ns[0]))
    first = int(np.searchsorted(tracks.frame_t_ns, t_start + int(round(cfg.t0 * 1e9))))
    if first >= tracks.n_frames:
        raise VigraphError(f"--t0 {cfg.t0} s is after the last frame")
    if cfg.duration > 0:
        last = int(np.searchsorted(tracks.frame_t_ns, tracks.frame_t_ns[first] + int(cfg.duration * 1e9),
                                   side="right")) - 1
    else:
        last = tracks.n_frames - 1
    # the IMU must cover every processed frame
    last = _last_covered(tracks, ds.imu, last)
    return first, last


def backend_input(ds: Dataset, cfg: RunConfig, tracks: FeatureTracks | None = None, first: int | None = None,
                  last: int | None = None, progress=None) -> tuple[BackendInput, InitSearch]:
    """Initialise on ``ds`` (its tracks unless ``tracks`` are given; frames [first, last],
    default the config's time range) and build the input of the back-end ``cfg.backend``:
    (BackendInput, the InitSearch that found the seed). What :func:`run` does before the
    back-end, for scripts that drive a back-end themselves (with the offset estimated, run
    also refines it: :func:`refine_time_offset`)."""
    tracks = ds.tracks if tracks is None else tracks
    if tracks is None:
        raise VigraphError(f"{ds.root}: no tracks (track the images first)")
    if first is None or last is None:
        first, last = _time_range(ds, tracks, cfg)
    span = cfg.camera.time_offset_search_s if cfg.camera.estimate_time_offset else 0.0
    search = start_of_sequence(ds.imu, tracks, ds.camera, ds.imu_noise, cfg.init, first, last,
                               cfg.init_search_s, cfg.gravity, span, cfg.init_search_wall_s,
                               progress=progress is not None, rig=ds.rig)
    return input_from(ds, cfg, tracks, search, last, progress), search


def input_from(ds: Dataset, cfg: RunConfig, tracks: FeatureTracks, search: InitSearch, last: int,
               progress=None) -> BackendInput:
    """The input of the back-end ``cfg.backend`` seeded by the initialisation ``search``, to
    frame ``last``."""
    spec = get_backend(cfg.backend)
    # the back-end works on the clock the initialisation found (t_imu = t_cam + offset), on the
    # frames the IMU still covers there
    tracks = tracks.shifted(search.time_offset_s)
    last = _last_covered(tracks, ds.imu, last)
    inp = BackendInput(ds.imu, ds.imu_noise, ds.camera, tracks, seed_from_init(search.result), search.frame, last,
                       cfg.gravity,
                       getattr(cfg, spec.section) if spec.section else None,
                       {name: getattr(cfg, name) for name in spec.reads}, progress,
                       seed_at=lambda tr, camera, first, end: seed_between(ds, cfg, tr, camera, first, end),
                       rig=tuple((cam, tr.shifted(search.time_offset_s)) for cam, tr in ds.rig))
    return inp


def with_rig(ds: Dataset, source, cfg: RunConfig) -> Dataset:
    """``ds`` (the first camera's) with the rig's other cameras of ``cfg.cameras`` (with the
    default, every camera the recording has: rig.recording_cameras, a camera that cannot join
    left out) read from ``source`` and paired with its frames (vigraph/rig.py); what pairing
    left out warned about."""
    import warnings

    from .errors import VigraphWarning
    from .rig import PAIR_TOLERANCE, on_one_timeline, read_rig, recording_cameras
    # (a bag's --image-topic is the first camera's: the others take their camchain section's rostopic)
    topics = {k: v for k, v in topics_of(cfg).items() if k != "image_topic"}
    names = recording_cameras(source, cfg.calib) if cfg.every_camera else tuple(cfg.cameras[1:])
    own = ds.tracks is not None  # the first camera's tracks known: an unpaired frame is one of its own
    rig, notes, kept = read_rig(source, names, ds.frame_t_ns, cfg.calib, cfg.imu_calib, topics, cfg.gravity,
                                optional=cfg.every_camera, first_has_images=ds.has_images, own_frames=own)
    if own:
        rig, first, added = on_one_timeline(rig, ds.tracks)
        notes += [f"{kept[k]}: {n} of its frames have no partner among the first camera's (stamps within "
                  f"{PAIR_TOLERANCE:g} of a frame interval): each is a frame of its own" for k, n in added.items() if n]
        ds = dataclasses.replace(ds, tracks=first)
    for n in notes:
        warnings.warn(n, VigraphWarning, stacklevel=2)
    return dataclasses.replace(ds, rig=rig, rig_names=kept, warnings=tuple(ds.warnings) + tuple(notes))


def seed_between(ds: Dataset, cfg: RunConfig, tracks: FeatureTracks, camera, first: int, last: int) -> tuple | None:
    """(frame, seed) of the first initialisation in frames [first, last] of ``tracks`` with
    ``camera`` (the back-end's: on the run's clock, no offset searched), or None when no window
    there passes (BackendInput.seed_at)."""
    span_s = (int(tracks.frame_t_ns[last]) - int(tracks.frame_t_ns[first])) * 1e-9
    try:
        search = start_of_sequence(ds.imu, tracks, camera, ds.imu_noise, cfg.init, first, last, span_s,
                                   cfg.gravity, 0.0, cfg.init_search_wall_s)
    except VigraphError:
        return None
    return search.frame, seed_from_init(search.result)


def extrinsics_sensitivity(inp: BackendInput, cfg: RunConfig, init: InitResult) -> Seed:
    """The seed with its ``ext_jacobian``: how the closed form's answer moves with the camera-IMU
    extrinsics it was given, for a back-end that estimates them (Seed.with_extrinsics). The
    window is solved again with R_BC turned, and p_BC moved, by one prior sigma along each body
    axis (a secant over the range the prior allows), each against the same window solved at the
    given extrinsics. These solves keep to the features the closed form used, without its outlier
    search (which would cost a second each and could pick other inliers). A start at rest does
    not use the camera (J = 0); a window that no longer passes leaves J unknown (None: the
    back-end widens the seed instead)."""
    seed = inp.seed
    tr = inp.tracks
    keep = np.isin(tr.track_id, init.feature_ids)
    tracks = FeatureTracks(tr.frame_t_ns, tr.frame_idx[keep], tr.track_id[keep], tr.uv[keep])
    icfg = dataclasses.replace(cfg.init, robust=False)

    def solve(T):
        r = solve_again(inp, cfg, dataclasses.replace(inp.camera, T_B_C=T), tracks, icfg)
        return seed_from_init(r).state if r.ok else None

    base = solve(inp.camera.T_B_C)
    if base is None:
        return seed
    steps = np.sqrt(extrinsics_variances(*cfg.camera.extrinsics_sigmas))
    J = np.zeros((15, 6))
    for i, step in enumerate(steps):
        T = inp.camera.T_B_C.copy()
        if i < 3:
            T[:3, :3] = so3_exp(step * np.eye(3)[i]) @ T[:3, :3]
        else:
            T[i - 3, 3] += step
        moved = solve(T)
        if moved is None:
            return seed
        J[:, i] = error_state(base, moved) / step
    return dataclasses.replace(seed, ext_jacobian=without_yaw(J, seed.state.v_W))


def solve_again(inp: BackendInput, cfg: RunConfig, camera=None, tracks: FeatureTracks | None = None,
                init_cfg=None) -> InitResult:
    """The closed form on the seed's window (``inp.first_frame``) again, with another camera,
    tracks or init config than the input's (a rig's other cameras moved to the clock of
    ``tracks`` with them)."""
    rig = inp.rig
    if tracks is not None and rig:
        shift = (int(tracks.frame_t_ns[0]) - int(inp.tracks.frame_t_ns[0])) * 1e-9
        rig = tuple((cam, tr.shifted(shift)) for cam, tr in rig)
    return solve_start(inp.imu, inp.tracks if tracks is None else tracks, inp.camera if camera is None else camera,
                       inp.noise, cfg.init if init_cfg is None else init_cfg, inp.first_frame, cfg.gravity, rig=rig)


def _last_covered(tracks: FeatureTracks, imu, last: int) -> int:
    """``last``, or the last frame the IMU still covers if that comes first."""
    return min(last, int(np.searchsorted(tracks.frame_t_ns, imu.t_ns[-1], side="right")) - 1)


# The MSCKF's offset is taken when its sigma is below this [s] (else the initialisation's stays).
REFINE_MAX_SIGMA_S = 0.5e-3


def refine_time_offset(inp: BackendInput, cfg: RunConfig, init: InitResult | None = None
                       ) -> tuple[BackendInput, dict, InitResult | None]:
    """The initialisation's offset refined by an MSCKF pass with the offset in its state (Li &
    Mourikis 2014; cfg.msckf, at the back-end's pixel noise): a smoother needs the offset to a
    tenth of a millisecond (0.6 ms left by the closed form's search doubled a batch ATE in
    docs/time_offset.md), which the filter's state reaches and one window's search does not. The
    frame times move by the filter's correction when its sigma is below REFINE_MAX_SIGMA_S and it
    stays within the search span, and the closed form ``init`` is solved again on its window at
    the refined clock (a seed from a clock off by a millisecond costs iSAM2 up to 2x its ATE;
    a start at rest, or a window that no longer passes, moves with its frame: by well under a
    millisecond, less than the prior's sigma). Returns (the input, the summary's entries, the
    initialisation the seed comes from)."""
    camera = dataclasses.replace(cfg.camera, estimate_time_offset=True)
    try:
        out = msckf_pass(inp, cfg, camera)
    except VigraphError as e:
        return inp, {"refinement": f"not refined: the MSCKF pass failed ({e})"}, init
    td = out.stats.summary().get("time_offset_s", {})
    info = {"refined_by_msckf": td.get("backend_correction"), "refined_sigma": td.get("backend_sigma")}
    corr = determined_correction(td, cfg)
    if corr is None:
        return inp, {**info, "refined_by_msckf": None, "refinement": "not refined: the MSCKF's offset is not determined"}, init
    moved = clock_moved(inp, corr)
    again = None
    if init is not None and init.branch != "standstill":
        again = solve_again(inp, cfg, tracks=moved.tracks)
    if again is not None and again.ok:
        moved, init = dataclasses.replace(moved, seed=seed_from_init(again)), again
        info["seed"] = "the closed form solved again at the refined offset"
    else:
        info["seed"] = "moved with its frame"
    return moved, info, init


def determined_correction(td: dict, cfg: RunConfig) -> float | None:
    """An MSCKF pass's clock correction (its stats' ``time_offset_s``) when it is determined: its
    sigma below REFINE_MAX_SIGMA_S and the correction within the search span; else None."""
    corr, sigma = td.get("backend_correction"), td.get("backend_sigma")
    if corr is None or sigma is None or sigma > REFINE_MAX_SIGMA_S or abs(corr) > cfg.camera.time_offset_search_s:
        return None
    return corr


def clock_moved(inp: BackendInput, corr: float) -> BackendInput:
    """``inp`` with every camera's frame times moved by ``corr`` [s] (the first camera's tracks
    and the rig's), the last frame the IMU still covers, and the seed moved with its frame."""
    tracks = inp.tracks.shifted(corr)
    seed = dataclasses.replace(inp.seed, state=dataclasses.replace(
        inp.seed.state, t_ns=int(tracks.frame_t_ns[inp.first_frame])))
    return dataclasses.replace(inp, tracks=tracks, rig=tuple((cam, tr.shifted(corr)) for cam, tr in inp.rig),
                               seed=seed, last_frame=_last_covered(tracks, inp.imu, inp.last_frame))


def msckf_pass(inp: BackendInput, cfg: RunConfig, camera, **changes):
    """The MSCKF (cfg.msckf at the back-end's pixel noise) on ``inp`` with the camera section
    ``camera``, for a calibration pass (``changes``: of the input, e.g. last_frame): one
    pass, whatever msckf.extrinsics_two_pass says (the run's back-end's)."""
    mcfg = dataclasses.replace(cfg.msckf, extrinsics_two_pass=False)
    px = getattr(inp.config, "pixel_noise", None)
    if px is not None:
        mcfg = dataclasses.replace(mcfg, pixel_noise=px)
    return get_backend("msckf").run(dataclasses.replace(inp, config=mcfg, sections={"camera": camera}, progress=None,
                                                        observer=None, **changes))


# MSCKF passes of camera.estimate_intrinsics: the second starts from the first's intrinsics
# and a seed solved at them, so it linearises where the first ended (circle seed 6, the smoother
# after it: 0.032 m after one pass, the true calibration's 0.023 m).
INTRINSICS_PASSES = 2


def calibrate_intrinsics(inp: BackendInput, cfg: RunConfig, init: InitResult
                         ) -> tuple[BackendInput, dict | None, InitResult]:
    """``camera.estimate_intrinsics`` (docs/camera_model.md "Intrinsics online"): MSCKF passes
    over the run with every camera's intrinsics in its state (INTRINSICS_PASSES, each from the
    last one's intrinsics, its seed solved again at them); the run then goes on from the last -
    its seed solved again with them (the closed form took the given ones: with fx 1% off the
    seed's scale and velocity are off, and a one-pass MSCKF carried that: 0.26 m against 0.03 m on
    the circle) and the back-end given the cameras as the passes estimated them (the smoothers'
    smart factors hold a camera's calibration fixed). Returns (the input, summary.json's
    ``intrinsics_pass`` or None, the init the seed comes from)."""
    c = cfg.camera
    readout = c.estimate_readout and any(cam.readout_s > 0 for cam in [inp.camera] + [cam for cam, _ in inp.rig])
    if not (c.estimate_intrinsics or readout) or cfg.backend == "imu-only":
        return inp, None, init
    from .camera import intrinsics_vector, with_intrinsics
    # a readout and a clock offset both move a frame's rows in time (the offset all alike, the
    # readout by row): with the clock estimated the passes estimate it too - the automatic
    # clock's window search alone took half of a readout given 30% long as an offset (-2.5 ms on
    # the V1_03 replay) and the readout then came out 23% off
    joint = bool(readout and c.estimate_time_offset)
    plain = dataclasses.replace(c, estimate_extrinsics=False, estimate_time_offset=joint)
    sections = dict(inp.sections)
    if "camera" in sections:  # the back-end takes them as given now
        sections["camera"] = dataclasses.replace(sections["camera"], estimate_intrinsics=False, estimate_readout=False)
    out, info = inp, {"passes": 0, "seed": "as solved (at rest: the seed does not use the camera)"}
    first = [inp.camera] + [cam for cam, _ in inp.rig]  # the calibration given
    for _ in range(INTRINSICS_PASSES):
        try:
            stats = msckf_pass(out, cfg, plain).stats.summary()
        except VigraphError as e:
            if info["passes"] == 0:
                warnings.warn(f"camera.estimate_intrinsics / estimate_readout: the calibration pass failed ({e}); "
                              f"the calibration's values are used", VigraphWarning, stacklevel=2)
                return inp, {"failed": str(e)}, init
            break
        corr = determined_correction(stats.get("time_offset_s", {}), cfg) if joint else None
        if corr is not None:
            out = clock_moved(out, corr)
            info["clock_s"] = info.get("clock_s", 0.0) + corr
        cams = [out.camera] + [cam for cam, _ in out.rig]
        found = stats.get("intrinsics") or []
        cams = [with_intrinsics(g, np.array(e["value"]) - intrinsics_vector(g)) for g, e in zip(cams, found)] + \
            cams[len(found):]
        for e in stats.get("readout") or []:
            cams[e["camera"]] = dataclasses.replace(cams[e["camera"]], readout_s=e["value"])
        out = dataclasses.replace(out, camera=cams[0], rig=tuple((cam, tr) for cam, (_, tr) in zip(cams[1:], out.rig)),
                                  sections=sections)
        if found:
            info["cameras"] = [{**e, "change": (np.array(e["value"]) - intrinsics_vector(g)).tolist()}
                               for e, g in zip(found, first)]
        if stats.get("readout"):
            info["readout"] = [{**e, "change": e["value"] - first[e["camera"]].readout_s} for e in stats["readout"]]
        info["passes"] += 1
        if init.branch != "standstill":
            again = solve_again(out, cfg)
            info["seed"] = "the closed form solved again at this calibration" if again.ok else (
                f"as solved before: the window fails at this calibration ({again.status})")
            if again.ok:
                out, init = dataclasses.replace(out, seed=seed_from_init(again)), again
    return out, info, init


def calibrate_seed(inp: BackendInput, cfg: RunConfig, init: InitResult) -> tuple[BackendInput, dict | None, InitResult]:
    """For a back-end that estimates the extrinsics (docs/camera_model.md): the closed form took
    them as given, and a seed solved with extrinsics 1 deg off has its velocity 3-5 of its
    sigmas off; started there, the filter was 5-10 sigma off on the circle (NEES 20 / 58) with
    the extrinsics recovered. So the seed is solved again with the extrinsics an MSCKF pass over
    the first ``camera.extrinsics_warmup_s`` found (itself seeded with the seed's sensitivity to
    the extrinsics, :func:`extrinsics_sensitivity`). The back-end still starts at the
    calibration's extrinsics with their prior; only the seed changes (its error no longer
    follows theirs). Where the pass is off or fails, or does not determine the rotation to a
    third of its prior, the seed carries that sensitivity instead. At rest the seed does not use
    the camera. Returns (the input, summary.json's ``extrinsics_warmup`` or None, the init the
    seed comes from)."""
    c = cfg.camera
    if not c.estimate_extrinsics or not get_backend(cfg.backend).estimates_extrinsics:
        return inp, None, init
    if init.branch == "standstill":
        return dataclasses.replace(inp, seed=dataclasses.replace(inp.seed, ext_jacobian=np.zeros((15, 6)))), None, init
    sensitive = dataclasses.replace(inp, seed=extrinsics_sensitivity(inp, cfg, init))
    info = {"seed": "widened by its sensitivity to the extrinsics (no warm-up pass)"}
    if insensitive(sensitive.seed, c):
        return sensitive, {"seed": "as solved: the extrinsics' prior moves it by less than its own sigmas"}, init
    if c.extrinsics_warmup_s > 0:
        info = warmup_extrinsics(sensitive, cfg)
        if "T_B_C" in info and info.get("sigma_ok"):
            camera = dataclasses.replace(inp.camera, T_B_C=np.array(info["T_B_C"]))
            again = solve_again(inp, cfg, camera=camera)
            if again.ok:
                # its error now follows what the pass left of the extrinsics' error (its sigmas,
                # through the same sensitivity), not the given extrinsics' error
                J = sensitive.seed.ext_jacobian
                seed = seed_from_init(again)
                if J is not None:
                    S = np.diag(np.r_[np.radians(info["sigma_rot_deg"]), info["sigma_pos_m"]] ** 2)
                    seed = seed.with_added(J @ S @ J.T)
                seed = dataclasses.replace(seed, ext_jacobian=np.zeros((15, 6)))
                info["seed"] = "the closed form solved again at these extrinsics"
                return dataclasses.replace(inp, seed=seed), info, again
            info["seed"] = f"widened by its sensitivity: the window fails at these extrinsics ({again.status})"
    return sensitive, info, init


def insensitive(seed: Seed, camera) -> bool:
    """The extrinsics' prior moves the seed by less than half its own sigma in every component
    (the sensitivity J S J^T against the seed's covariance): no warm-up pass is needed."""
    if seed.ext_jacobian is None:
        return False
    own = np.diag(seed.error_covariance())
    widened = np.diag(seed.with_extrinsics(*camera.extrinsics_sigmas)[0])
    return bool(np.all(widened - own <= 0.25 * own))


def warmup_extrinsics(inp: BackendInput, cfg: RunConfig) -> dict:
    """The extrinsics an MSCKF pass over the first ``camera.extrinsics_warmup_s`` of ``inp``
    estimates (summary.json ``extrinsics_warmup``; ``sigma_ok``: the rotation determined to a
    third of its prior)."""
    c = cfg.camera
    t = inp.tracks.frame_t_ns
    last = min(inp.last_frame, int(np.searchsorted(t, t[inp.first_frame] + c.extrinsics_warmup_s * 1e9, "right")) - 1)
    info = {"span_s": float((t[last] - t[inp.first_frame]) * 1e-9)}
    try:
        ext = msckf_pass(inp, cfg, dataclasses.replace(c, estimate_time_offset=False), last_frame=last
                         ).stats.summary().get("extrinsics")
    except VigraphError as e:
        return {**info, "seed": f"widened by its sensitivity: the warm-up pass failed ({e})"}
    ok = max(ext["sigma_rot_deg"]) <= c.extrinsics_sigma_deg / 3
    info.update(T_B_C=ext["T_B_C"], sigma_rot_deg=ext["sigma_rot_deg"], sigma_pos_m=ext["sigma_pos_m"],
                change_deg=ext["change_deg"], change_m=ext["change_m"], sigma_ok=bool(ok))
    if not ok:
        info["seed"] = "widened by its sensitivity: the warm-up did not determine the extrinsics"
    return info


def time_offset_summary(applied: float, search: InitSearch, cfg: RunConfig, backend: dict,
                        refined: dict | None = None) -> dict:
    """summary.json's time_offset_s [s] (t_imu = t_cam + offset): the offset applied to the frame
    times, the initialisation's estimate on top of it, the MSCKF pass's refinement (``refined``,
    :func:`refine_time_offset`), the back-end's correction (the MSCKF's state) and the total."""
    init = search.time_offset_s if cfg.camera.estimate_time_offset else None
    refined = refined or {}
    total = applied + (init or 0.0) + (refined.get("refined_by_msckf") or 0.0) + backend.get("backend_correction", 0.0)
    return {"applied": applied, "estimated_by_init": init, **refined, **backend, "total": total}


def estimated_calibration(cfg: RunConfig, stats: dict, clock: dict, search: InitSearch, passes: dict | None = None,
                          names: tuple = ()) -> dict:
    """summary.json's ``estimated_calibration``: every calibration value the run estimated, the
    same for every back-end (issue 45) - per camera its ``extrinsics`` (T_B_C row-major, 1-sigma
    rotation [deg] and translation [m] per axis, the change from the given calibration), and the
    ``time_offset_s`` (t_imu = t_cam + offset: the total applied to the frames and estimated,
    its 1-sigma: the back-end's, else the initialisation's); the calibration passes' (``passes``:
    :func:`calibrate_intrinsics`'s) per camera of ``names`` (the first camera's, then the rig's)
    ``intrinsics`` and ``readout_s``. Empty when nothing was estimated.
    (The back-ends' own records stay in backend_stats: the MSCKF's ``extrinsics``, the
    smoothers' ``calibration``.)"""
    out: dict = {}
    ext = stats.get("extrinsics") or (stats.get("calibration") or {}).get("extrinsics")
    if cfg.camera.estimate_extrinsics and ext:
        keys = ("T_B_C", "sigma_rot_deg", "sigma_pos_m", "change_deg", "change_m")
        out[cfg.first_camera] = {"extrinsics": {k: ext[k] for k in keys if k in ext}}
    if clock.get("estimated_by_init") is not None or "backend_correction" in clock:
        sigma = clock.get("backend_sigma")
        if sigma is None and np.isfinite(search.time_offset_sigma_s):
            sigma = float(search.time_offset_sigma_s)
        out["time_offset_s"] = {"value": float(clock["total"]), "sigma": sigma}
    for name, found in zip(names, (passes or {}).get("cameras", [])):
        out.setdefault(name, {})["intrinsics"] = found
    for e in (passes or {}).get("readout", []):
        out.setdefault(names[e["camera"]], {})["readout_s"] = {k: e[k] for k in ("value", "sigma", "change")}
    return out


def clock_auto(cfg: RunConfig) -> bool:
    """The automatic clock (``camera.estimate_time_offset`` None, the default): unless
    ``camera.time_offset_s`` fixes the offset, it is tested on the initialisation's window
    (:func:`probe_clock`) and estimated when it is told apart from 0 (:func:`decide_clock`)."""
    return cfg.camera.estimate_time_offset is None and cfg.camera.time_offset_s is None


def with_estimate(cfg: RunConfig, estimate: bool) -> RunConfig:
    """``cfg`` with ``camera.estimate_time_offset`` set."""
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, estimate_time_offset=estimate))


def probe_clock(ds: Dataset, tracks: FeatureTracks, cfg: RunConfig, search: InitSearch, last: int) -> InitSearch | None:
    """The automatic clock's test: the offset searched over +-``camera.time_offset_search_s``
    (driver.search_time_offset, with its 1-sigma from the residual's curvature) on the closed-form
    windows from the run's initialisation window on (after a start at rest: from the rest's
    end) whose frames the IMU covers at every offset searched; None when none passes."""
    start = probe_start(ds, tracks, cfg, search)
    known = search.result if start == search.frame and search.result.branch != "standstill" else None
    try:
        return first_initialization(ds.imu, tracks, ds.camera, ds.imu_noise, cfg.init, start, last,
                                    cfg.init_search_s, cfg.gravity, cfg.camera.time_offset_search_s,
                                    cfg.init_search_wall_s, offset_auto=True, at_first=known, rig=ds.rig)
    except VigraphError:
        return None


def probe_start(ds: Dataset, tracks: FeatureTracks, cfg: RunConfig, search: InitSearch) -> int:
    """The first window the clock's test (:func:`probe_clock`) tries: the initialisation's
    (after a start at rest, the rest's end), or the first the search span lets it."""
    start = search.frame
    if search.result.branch == "standstill":
        start += len(search.result.frame_t_ns) - 1
    covered = int(np.searchsorted(tracks.frame_t_ns, int(ds.imu.t_ns[0]) + int(cfg.camera.time_offset_search_s * 1e9)))
    return max(start, covered)  # the first frame the IMU covers at every offset searched


def decide_clock(cfg: RunConfig, probe: InitSearch | None) -> tuple[RunConfig, str]:
    """The run's clock: ``cfg`` with ``camera.estimate_time_offset`` decided, and the decision in
    words (summary.json time_offset_s.mode). ``probe``: the automatic clock's test
    (:func:`probe_clock`). An offset told apart from 0 (OFFSET_SIGNIFICANT_SIGMAS) is estimated
    (the search, the MSCKF pass's refinement, the MSCKF's state); one that is not leaves the run
    exactly as with the offset fixed at 0 - estimating a clock that is right costs a smoother
    up to 1.25x its ATE (docs/time_offset.md); one that no window determines is estimated."""
    cam = cfg.camera
    if cam.estimate_time_offset is not None:
        return cfg, ("estimated (camera.estimate_time_offset: true)" if cam.estimate_time_offset
                     else "not estimated (camera.estimate_time_offset: false)")
    if cam.time_offset_s is not None:
        return with_estimate(cfg, False), "not estimated: camera.time_offset_s fixes it"
    if probe is None:
        return with_estimate(cfg, True), ("automatic: no closed-form window to test it on (a start at rest with no "
                                          "window passing after it): estimated by the back-end")
    d, sigma = probe.offset_found_s, probe.time_offset_sigma_s
    if probe.offset_significant is False:
        return with_estimate(cfg, False), (f"automatic: {d * 1e3:.2f} +- {sigma * 1e3:.2f} ms on the initialisation "
                                           f"window is not told apart from 0: the clocks are taken as synchronised")
    if probe.offset_significant:
        return with_estimate(cfg, True), (f"automatic: {d * 1e3:.2f} +- {sigma * 1e3:.2f} ms found on the "
                                          f"initialisation window: estimated")
    return with_estimate(cfg, True), ("automatic: not determined on the initialisation windows (too little image "
                                      "motion): estimated by the back-end")


def noise_of_run(ds: Dataset, cfg: RunConfig) -> tuple[Dataset, dict]:
    """``ds`` with the IMU noise the run uses (``imu.noise``: stated, measured from the readings
    or auto; vigraph.imu_noise) and summary.json's imu_noise; a stated density far from the
    measured one is one warning (also in the dataset's warnings); densities that are per-sample
    sigmas (sqrt(rate) x the measured ones) are refused unless ``imu.check_units`` is off."""
    estimate = estimate_noise(ds.imu)
    why = sigma_as_density_error(ds.imu_noise, estimate) if cfg.imu.check_units else None
    if why:
        raise DatasetError(why, ds.source_of("imu_noise") or ds.root)
    noise, summary, notes = noise_to_use(ds.imu_noise, estimate, cfg.imu.noise)
    for n in notes:
        warnings.warn(n, VigraphWarning, stacklevel=2)
    return dataclasses.replace(ds, imu_noise=noise, warnings=tuple(ds.warnings) + tuple(notes)), summary


def check_extrinsics(ds: Dataset, tracks: FeatureTracks) -> None:
    """Refuse a calibration whose camera-IMU rotation is inverted (the camera's rotations match
    the gyroscope's through its inverse: vigraph.init.extrinsic_check), naming the file that
    gave it."""
    why = inverted_extrinsics_error(ds.imu, tracks, ds.camera, lambda: _is_asl_file(ds.source_of("T_B_C")))
    if why:
        raise DatasetError(why, ds.source_of("T_B_C") or ds.root)


def _is_asl_file(source) -> bool | None:
    """Whether the calibration file ``source`` (Dataset.source_of: 'FILE' or 'FILE (with T_BS of
    FILE2)') is an ASL sensor.yaml (T_BS) rather than a Kalibr file (None: no file, or
    unreadable)."""
    from .io.calibration import is_asl
    from .io.sensor_yaml import load_yaml
    try:
        return is_asl(load_yaml(Path(source.split(" (", 1)[0]), "calibration file")) if source else None
    except (DatasetError, OSError, TypeError):
        return None


def with_readout(ds: Dataset, cfg: RunConfig) -> Dataset:
    """The dataset with the configuration's rolling-shutter readout (``camera.readout_s``, when
    set) in its camera, and summary.json's calibration saying so."""
    if cfg.camera.readout_s is None or ds.camera is None:
        return ds
    cal = tuple(line for line in ds.calibration if not line.startswith("readout_s: "))
    return dataclasses.replace(ds, camera=dataclasses.replace(ds.camera, readout_s=float(cfg.camera.readout_s)),
                               calibration=cal + ("readout_s: configuration camera.readout_s",))


def camera_time_offset(ds: Dataset, cfg: RunConfig) -> float:
    """The camera-IMU offset to apply [s]: the config's, else the calibration's, else 0."""
    if cfg.camera.time_offset_s is not None:
        return float(cfg.camera.time_offset_s)
    return float(ds.time_offset_s or 0.0)


def run(dataset: str | Path | Dataset, cfg: RunConfig | None = None, out_dir: str | Path | None = None,
        overwrite: bool = False, progress: bool = False, viz: str | None = None) -> RunResult:
    """The pipeline on a dataset (an ASL folder, a ROS bag or a loaded Dataset) with ``cfg``
    (default RunConfig()); writes the run directory ``out_dir`` if given (an existing non-empty
    one only with ``overwrite``); ``progress`` shows bars on a terminal; ``viz`` logs the run to
    Rerun: 'rerun' (a spawned viewer) or an .rrd file (vigraph.viz.rerun_log), each stage when
    it is done."""
    cfg = cfg or RunConfig()
    if viz is None:
        return _run(dataset, cfg, out_dir, overwrite, progress, None)
    from .viz.rerun_log import RerunLog, check_target
    check_target(viz, overwrite, inputs=_inputs(dataset, cfg))
    log = RerunLog(viz, name=Path(str(out_dir or getattr(dataset, "root", dataset))).name, live=cfg.viz.live)
    try:
        result = _run(dataset, cfg, out_dir, overwrite, progress, log)
    except BaseException:
        log.close(ok=False)
        raise
    log.close()
    return result


def _inputs(dataset, cfg: RunConfig) -> list:
    """What a run reads: its dataset and calibration files (an output never replaces them)."""
    root = dataset.root if isinstance(dataset, Dataset) else dataset
    return [root, cfg.calib, cfg.imu_calib]


def _run(dataset, cfg: RunConfig, out_dir, overwrite: bool, progress: bool, log) -> RunResult:
    spec = get_backend(cfg.backend)
    timings = {}
    t = started = time.perf_counter()
    ds = dataset if isinstance(dataset, Dataset) else read_dataset(dataset, calib=cfg.calib,
                                                                   imu_calib=cfg.imu_calib, topics=topics_of(cfg),
                                                                   gravity=cfg.gravity, camera=cfg.first_camera)
    if not ds.rig and (len(cfg.cameras) > 1 or (cfg.every_camera and cfg.backend != "imu-only")):
        ds = with_rig(ds, ds.root, cfg)
    offset = camera_time_offset(ds, cfg)
    ds = with_readout(ds.shifted(offset), cfg)  # every frame time on the IMU clock from here on
    ds, imu_noise = noise_of_run(ds, cfg)
    ds, gaps = bridged(ds, cfg)
    if log is not None:
        log.dataset(ds)
    out = check_output(out_dir, "run", overwrite, _inputs(dataset, cfg)) if out_dir is not None else None
    tracks = ds.tracks
    klt_stats = None
    if tracks is not None and cfg.klt != type(cfg.klt)():
        # the KLT does not run on pre-tracked features: a klt key set has no effect (issue 44)
        default = dataclasses.asdict(type(cfg.klt)())
        changed = sorted(k for k, v in dataclasses.asdict(cfg.klt).items() if v != default[k])
        warnings.warn(f"klt.{', klt.'.join(changed)} has no effect: the dataset's cam0/tracks.csv is used, "
                      f"the images are not tracked", VigraphWarning, stacklevel=2)
    from .rig import ImageCamera, OwnImageCamera, matched_rig, own_tracked
    matched = tuple(e for e in ds.rig if isinstance(e, ImageCamera))  # the rig's cameras known by images
    # an unsynchronised camera, tracked on its own, puts frames of its own on the timeline: the
    # first camera's frames are then not the stream's
    own = any(isinstance(e, OwnImageCamera) for e in ds.rig)
    if tracks is None and cfg.klt.stream and not own:
        from .frontends.track_stream import can_stream, stream_dataset
        stream = stream_dataset(ds, cfg.klt, progress, matched) if can_stream() else None
        if stream is not None:  # no tracks.csv: tracked (and matched) in a process of its own while estimating
            if matched:  # each image camera's matches: its view of the stream
                views = iter(range(1, len(matched) + 1))
                ds = dataclasses.replace(ds, rig=tuple((e.camera, stream.camera(next(views)))
                                                       if isinstance(e, ImageCamera) else e for e in ds.rig))
            with stream:
                timings["load_s"] = time.perf_counter() - t
                try:
                    return _segments(ds, gaps, cfg, spec, stream, None, offset, imu_noise, timings, out, progress,
                                     log, started)
                except Exception:  # the checks a whole set of tracks passes first come first
                    check_extrinsics(ds, stream.complete())
                    raise
    if tracks is None:  # no tracks.csv: track the images
        from .frontends.klt import track_dataset
        tracks, klt_stats = track_dataset(ds, cfg.klt, progress=progress)
    if matched:
        ds = dataclasses.replace(ds, rig=matched_rig(ds, tracks, ds.rig, cfg.klt, progress))
    if own:
        rig, tracks, notes = own_tracked(ds.rig, tracks, offset, cfg.klt, progress)
        for n in notes:
            warnings.warn(n, VigraphWarning, stacklevel=2)
        ds = dataclasses.replace(ds, rig=rig, tracks=tracks if ds.tracks is not None else None,
                                 warnings=tuple(ds.warnings) + tuple(notes))
    check_extrinsics(ds, tracks)
    timings["load_s"] = time.perf_counter() - t
    return _segments(ds, gaps, cfg, spec, tracks, klt_stats, offset, imu_noise, timings, out, progress, log, started)


def bridged(ds: Dataset, cfg: RunConfig) -> tuple[Dataset, GapPlan]:
    """The dataset with the IMU stretches that were not measured (gaps, clipped readings) that
    the run bridges filled in, and the plan of what is done with each (vigraph.imu_gaps.plan;
    one warning each). A complete stream comes back unchanged."""
    gaps = plan(ds.imu, ds.frame_t_ns, cfg.imu.max_gap_s, cfg.camera.max_gap_s)
    for n in gaps.notes:
        warnings.warn(n, VigraphWarning, stacklevel=2)
    return dataclasses.replace(ds, imu=gaps.imu, warnings=tuple(ds.warnings) + gaps.notes), gaps


def _segments(ds: Dataset, gaps: GapPlan, cfg: RunConfig, spec, tracks, klt_stats, offset: float, imu_noise: dict,
              timings: dict, out: Path | None, progress: bool, log, started: float) -> RunResult:
    """The run over each segment the gaps leave (vigraph.imu_gaps.plan: one unless a gap the run
    cannot bridge splits it), each initialised on its own, joined into one run (summary.json
    ``segments``, ``gaps`` and ``streams``) and written."""
    extra = {"gaps": list(gaps.report), "streams": gaps.streams}
    if len(gaps.segments) == 1:
        result = _estimate(ds, cfg, spec, tracks, klt_stats, offset, imu_noise, timings, progress, log, started, extra)
    else:
        parts, failed = [], []
        for k, (t0, t1) in enumerate(gaps.segments):
            part = dataclasses.replace(ds, imu=ds.imu.slice_time(t0, t1))
            try:
                parts.append(_estimate(part, cfg, spec, tracks, klt_stats, offset, imu_noise, dict(timings), progress,
                                       log, started, extra))
            except VigraphError as e:  # a segment that does not initialise is said, the others stand
                failed.append({"from_s": _from_first(ds, t0), "to_s": _from_first(ds, t1), "error": str(e)})
        if not parts:
            raise VigraphError(f"no segment of the run could be estimated (the IMU's gaps split it in "
                               f"{len(gaps.segments)}): {failed[0]['error']}")
        result = joined(parts, failed, ds)
    if out is not None:
        write_run(out, dataclasses.replace(result, out_dir=out), result.config)
        result = dataclasses.replace(result, out_dir=out)
    return result


def _from_first(ds: Dataset, t_ns: int) -> float:
    """``t_ns`` [s] from the data's first frame."""
    return round((int(t_ns) - int(ds.frame_t_ns[0])) * 1e-9, 3)


# summary.json entries that add up over the segments of a run split at gaps
_SUMMED = ("frames_processed", "frames_in_range", "camera_updates", "init_windows_tried", "failures_recovered",
           "sequence_s")


def joined(parts: list[RunResult], failed: list[dict], ds: Dataset) -> RunResult:
    """One run from the runs of its segments: the trajectories' rows one after the other (each
    segment in its own world frame, its own gauge), the first segment's initialisation and
    summary with the counts summed and ``segments`` saying each one's span, initialisation and
    failures (and those that could not be estimated)."""
    trajs = [p.trajectory for p in parts]

    def cat(name):
        vals = [getattr(t, name) for t in trajs]
        return None if any(v is None for v in vals) else np.concatenate(vals)
    covs = [t.cov for t in trajs]
    k = next((c.shape[1] for c in covs if c is not None), None)  # a segment without any: NaN rows
    cov = None if k is None else np.concatenate([c if c is not None else np.full((len(t), k, k), np.nan)
                                                 for c, t in zip(covs, trajs)])
    traj = Trajectory(cat("t_ns"), cat("p_W"), cat("R_W_B"), cat("v_W"), cat("b_g"), cat("b_a"), cov)
    summary = dict(parts[0].summary)
    for k in _SUMMED:
        summary[k] = type(summary[k])(sum(p.summary[k] for p in parts))
    summary["segments"] = [{"from_s": _from_first(ds, p.trajectory.t_ns[0]), "to_s": _from_first(ds, p.trajectory.t_ns[-1]),
                            "first_frame_t_ns": int(p.trajectory.t_ns[0]), "last_frame_t_ns": int(p.trajectory.t_ns[-1]),
                            "frames": int(len(p.trajectory)), "init_at_s": p.summary["init_at_s"],
                            "init_branch": p.init.branch, "failures_recovered": p.summary["failures_recovered"],
                            "backend_s": p.summary["wall_time_s"]["backend_s"]} for p in parts]
    summary["segments_not_estimated"] = failed
    gaps = {(g["t_s"], g["kind"]): g for p in parts for g in p.summary.get("gaps", [])}  # (each segment's blind frames)
    summary["gaps"] = sorted(gaps.values(), key=lambda g: g["t_s"])
    summary["covariance_gaps"] = [c for p in parts for c in p.summary.get("covariance_gaps", [])]
    diverged = [p.summary["divergence"] for p in parts if p.summary.get("divergence")]
    summary["divergence"] = diverged[0] if diverged else None
    summary["diverged_at_s"] = diverged[0]["at_s"] if diverged else None
    keyframes = [p.keyframes for p in parts if p.keyframes is not None]
    odometry = None
    if all(p.odometry is not None for p in parts):
        odometry = Trajectory(*(np.concatenate([getattr(p.odometry, k) for p in parts])
                                for k in ("t_ns", "p_W", "R_W_B")))
    loops = None if all(p.loops is None for p in parts) else tuple(x for p in parts for x in (p.loops or ()))
    return RunResult(traj, parts[0].init, summary, None, np.concatenate(keyframes) if keyframes else None,
                     parts[0].config, odometry, loops)


def _estimate(ds: Dataset, cfg: RunConfig, spec, tracks, klt_stats, offset: float, imu_noise: dict, timings: dict,
              progress: bool, log, started: float, extra: dict) -> RunResult:
    """The run from its tracks on (a FeatureTracks, or the StreamedTracks of a tracker still
    running: vigraph.frontends.track_stream): initialisation, back-end, summary (with ``extra``'s
    entries)."""
    memory = {"load": _memory()}
    bar = None
    if progress:
        from .progress import bar as make_bar
        bar = lambda it: make_bar(it, desc=f"{cfg.backend}")  # noqa: E731
    t = time.perf_counter()
    cfg, clock, probe, inp, search, (first, last) = _initialise(ds, cfg, tracks, bar)
    init = search.result
    timings["init_s"] = time.perf_counter() - t
    waited_init = getattr(tracks, "waited_s", None)  # streamed: the initialisation's wait for frames
    memory["init"] = _memory()
    refined = None
    if cfg.camera.estimate_time_offset and spec.offset_pass:
        t = time.perf_counter()
        inp, refined, init = refine_time_offset(inp, cfg, init)
        timings["offset_refinement_s"] = time.perf_counter() - t
    t = time.perf_counter()
    inp, intrinsics, init = calibrate_intrinsics(inp, cfg, init)
    if intrinsics is not None:
        timings["intrinsics_pass_s"] = time.perf_counter() - t
        if intrinsics.get("clock_s"):  # the passes moved the clock: part of the total (time_offset_summary)
            refined = dict(refined or {})
            refined["refined_by_msckf"] = (refined.get("refined_by_msckf") or 0.0) + intrinsics["clock_s"]
    t = time.perf_counter()
    inp, warmup, init = calibrate_seed(inp, cfg, init)
    if warmup is not None:
        timings["seed_calibration_s"] = time.perf_counter() - t
    if log is not None:
        log.init(init)  # the one the seed comes from (solved again at a refined offset or extrinsics)
        if log.live:
            inp = dataclasses.replace(inp, observer=log.live_state)
    t = time.perf_counter()
    out_b = spec.run(inp)
    timings["backend_s"] = time.perf_counter() - t
    memory["backend"] = _memory()
    streamed = None
    if klt_stats is None and not isinstance(tracks, FeatureTracks):  # tracked while estimating
        waited = tracks.waited_s - waited_init
        check_extrinsics(ds, tracks.complete())
        klt_stats = tracks.stats
        streamed = {"tracking_s": tracks.tracking_s, "waited_s": {"init": waited_init, "backend": waited}}
        tracks = tracks.complete()
        inp = dataclasses.replace(inp, tracks=inp.tracks.complete())
    odometry, loops = None, None
    if cfg.loops.enabled:
        t = time.perf_counter()
        out_b, odometry, loops = close_loops(ds, inp, out_b, spec, cfg)
        timings["loops_s"] = time.perf_counter() - t
    if log is not None:
        t = time.perf_counter()
        edges = [(int(inp.tracks.frame_t_ns[lp.query]), int(inp.tracks.frame_t_ns[lp.match])) for lp in loops.accepted] if loops else []
        log.result(ds, inp.tracks, out_b, inp.first_frame, init, cfg.viz.jpeg_quality, cfg.viz.image_every,
                   odometry=odometry, loops=edges)
        timings["viz_s"] = time.perf_counter() - t
    traj = out_b.trajectory
    start = int(tracks.frame_t_ns[0])  # the data's first frame (the times below count from it)
    t = time.perf_counter()
    diverged = divergence(traj, inp.imu, cfg.gravity, start)
    timings["divergence_check_s"] = time.perf_counter() - t
    summary = _run_summary(ds, cfg, spec, inp, out_b, init, search, probe, clock, offset, refined, warmup,
                           (first, last), start, diverged, timings, started, memory, imu_noise, klt_stats, streamed,
                           intrinsics)
    if loops is not None:
        summary["loops"] = loops.summary()
    summary.update(extra)
    blind = blind_stretches(tracks.frame_t_ns, tracks.frame_idx, inp.first_frame, inp.last_frame, start)
    for b in blind:
        warnings.warn(f"{b['kind']} for {b['length_s'] * 1e3:.0f} ms at {b['t_s']:.2f} s: {b['done']}", VigraphWarning,
                      stacklevel=2)
    summary["gaps"] = sorted(list(summary.get("gaps", [])) + blind, key=lambda g: g["t_s"])
    t_f = inp.tracks.frame_t_ns
    return RunResult(traj, init, summary, None, out_b.keyframes, cfg, odometry,
                     None if loops is None else tuple((int(t_f[lp.query]), int(t_f[lp.match]), lp) for lp in loops.loops))


def _initialise(ds: Dataset, cfg: RunConfig, tracks, bar):
    """The initialisation and the back-end's input. With the automatic clock: initialised as with
    the offset fixed at 0, then tested; estimated (initialised again, searching it) only when the
    test tells it apart from 0. Returns (the configuration the clock decided, the clock's mode,
    the test's search (None without it), the BackendInput, the initialisation's search, the
    frame range (first, last))."""
    probe = None
    auto = clock_auto(cfg)
    if auto:
        first, last = _time_range(ds, tracks, with_estimate(cfg, False))
        inp, search = backend_input(ds, with_estimate(cfg, False), tracks, first, last, bar)
        probe = probe_clock(ds, tracks, cfg, search, last)
    cfg, clock = decide_clock(cfg, probe)
    if not auto or cfg.camera.estimate_time_offset:
        first, last = _time_range(ds, tracks, cfg)
        # after a closed-form start the windows before the one that passed at 0 fail again: the
        # estimating initialisation starts at that one (or the first the search span lets it)
        closed = probe is not None and search.result.branch != "standstill"
        start = max(first, search.frame if closed else first)
        shared = 0  # windows of the first search the estimating one did not solve again
        if closed and start == probe_start(ds, tracks, cfg, search):
            # the clock's test searched the offset on these windows, as this would: its result
            # (its first window being the first search's last)
            est, shared = probe, int(start == search.frame)
            inp = input_from(ds, cfg, tracks, est, last, bar)
        else:
            inp, est = backend_input(ds, cfg, tracks, start, last, bar)
        if start > first:  # the windows solved in all
            est = dataclasses.replace(est, tried=search.tried + est.tried - shared,
                                      reasons=dict(Counter(search.reasons) + Counter(est.reasons)))
        search = est
    return cfg, clock, probe, inp, search, (first, last)


def _run_summary(ds: Dataset, cfg: RunConfig, spec, inp, out_b, init, search, probe, clock: str, offset: float,
                 refined, warmup, frame_range, start: int, diverged, timings: dict, started: float, memory: dict,
                 imu_noise: dict, klt_stats, streamed, passes: dict | None = None) -> dict:
    """summary.json's entries of a run (docs/architecture.md "Run folder"): what ran, on what
    frames, the initialisation, the clock, times, memory, the back-end's stats and the features'
    source (``passes``: the calibration passes', calibrate_intrinsics); ``start`` the data's first frame [ns], the times count from it."""
    traj = out_b.trajectory
    first, last = frame_range
    duration = (traj.t_ns[-1] - traj.t_ns[0]) * 1e-9 if len(traj) > 1 else 0.0
    clock_summary = {"mode": clock, **time_offset_summary(offset, search, cfg, out_b.stats.summary().get("time_offset_s", {}),
                                                          refined),
                     **({} if probe is None else {"tested": probe.offset_found_s,  # NaN -> null in the file
                                                  "tested_sigma": probe.time_offset_sigma_s})}
    return {
        "vigraph": __version__, "dataset": str(ds.root), "backend": cfg.backend, **spec.settings(inp.config),
        "cameras": 1 + len(inp.rig),  # the first camera and the rig's others (cameras: the config's)
        "frames_processed": int(len(traj)), "frames_in_range": int(last - first + 1),
        "first_frame_t_ns": int(traj.t_ns[0]), "init_frame_t_ns": int(init.t0_ns),
        "requested_from_s": float(cfg.t0), "estimated_from_s": (int(traj.t_ns[0]) - start) * 1e-9,
        "init_at_s": (int(init.t0_ns) - start) * 1e-9, "camera_updates": out_b.stats.camera_updates,
        "init_windows_tried": search.tried, "init_failures": dict(search.reasons),
        "time_offset_s": clock_summary,
        "estimated_calibration": estimated_calibration(
            cfg, out_b.stats.summary(), clock_summary, search, passes,
            (cfg.first_camera, *(ds.rig_names or [f"camera{k}" for k in range(1, len(inp.rig) + 1)]))),
        **({} if passes is None else {"intrinsics_pass": passes}),
        "calibration": dict(line.split(": ", 1) for line in ds.calibration),
        **({} if warmup is None else {"extrinsics_warmup": warmup}),
        "sequence_s": float(duration), "wall_time_s": timings,
        "pipeline_s": time.perf_counter() - started,
        "peak_rss_mb": peak_rss_mb(), "memory_mb": memory,
        "realtime_factor": float(duration / timings["backend_s"]) if timings["backend_s"] > 0 else None,
        "failures_recovered": int(out_b.stats.failures_recovered),
        "diverged_at_s": None if diverged is None else diverged["at_s"], "divergence": diverged,
        "covariance_gaps": covariance_gaps(traj, start, getattr(out_b.stats, "covariance_gaps", ())),
        "backend_stats": out_b.stats.summary(), "dataset_warnings": list(ds.warnings), "imu_noise": imu_noise,
        "features": "cam0/tracks.csv" if klt_stats is None else {
            "source": "KLT tracker", "missing_images": klt_stats.missing_images,
            "bad_images": klt_stats.bad_images,
            "features_per_frame": float(np.mean(klt_stats.features_per_frame)) if klt_stats.features_per_frame else 0.0,
            "rss_mb_by_frame": klt_stats.rss_mb_by_frame,
            "streamed": streamed},
    }


def corrected(traj: Trajectory, edges: list):
    """The trajectory through the loops' pose graph (backends/smoother/pose_graph.py)."""
    from .backends.smoother.pose_graph import corrected as through_pose_graph
    return through_pose_graph(traj, edges)


def _pose_graph_edges(loops: list, tracks: FeatureTracks, traj: Trajectory) -> list:
    """The loops as pose-graph edges between the trajectory's rows: (query row, matched row,
    T_match_query, covariance)."""
    from .loops.verify import frame_rows
    rows = frame_rows(tracks.frame_t_ns, traj.t_ns)  # an accepted loop's frames have rows
    return [(int(rows[lp.query]), int(rows[lp.match]), lp.T_match_query, lp.cov) for lp in loops]


def _loops_how(cfg: RunConfig, span_s: float) -> str:
    """How a run of ``span_s`` seconds applies its loops (close_loops): 'merged' (the batch, up
    to ``loops.batch_whole_max_s``: its loop-closed solve is of the whole graph at once, whose
    memory grows with the run), 'factors' (iSAM2), 'pose graph...' (the other back-ends, and a
    longer batch) or why not ('not applied: ...', ``loops.pose_graph`` off)."""
    smoother = cfg.backend == "smoother"
    if smoother and cfg.smoother.mode == "batch" and span_s <= cfg.loops.batch_whole_max_s:
        return "merged"
    if smoother and cfg.smoother.mode == "isam2":
        return "factors"
    why = ""
    if smoother and cfg.smoother.mode == "batch":
        why = (f" ({span_s:.0f} s: the batch's solve on merged landmarks is for runs up to "
               f"loops.batch_whole_max_s = {cfg.loops.batch_whole_max_s:g} s)")
    if not cfg.loops.pose_graph:
        return f"not applied: the {cfg.backend} back-end takes no loops into its estimate (loops.pose_graph){why}"
    return "pose graph" + why


def image_rows(t_ds: np.ndarray, t_tr: np.ndarray) -> np.ndarray:
    """The dataset frame holding each track frame's image (-1: none): the same frames when the
    two differ by one constant (the tracks moved onto the clock the run found: the real
    hand-held slice's images were all missed by exact times), else those at the same time."""
    t_ds, t_tr = np.asarray(t_ds, np.int64), np.asarray(t_tr, np.int64)
    if len(t_ds) == len(t_tr) and len(t_ds) and np.ptp(t_tr - t_ds) == 0:
        return np.arange(len(t_tr))
    if not len(t_ds):
        return np.full(len(t_tr), -1)
    rows = np.minimum(np.searchsorted(t_ds, t_tr), len(t_ds) - 1)
    return np.where(t_ds[rows] == t_tr, rows, -1)


def close_loops(ds: Dataset, inp: BackendInput, out_b, spec, cfg: RunConfig):
    """Loop closure on the back-end's estimate (vigraph.loops): (the output with the loops
    applied, the odometry's trajectory, the LoopSearch with ``applied`` saying how, as
    :func:`_loops_how` chooses). The batch solves again on the merged tracks, started from its
    odometry through the loops' pose graph (summary.json ``loops.pose_graph``); iSAM2 runs again with each
    loop's relative pose as a factor from the keyframe of its query on (:func:`keyframe_loops`); with
    ``loops.pose_graph`` the other back-ends' estimates go through a pose graph with the loops'
    relative poses (backends/smoother/pose_graph.py), else they are kept."""
    from .loops import find_loops
    rows = image_rows(ds.frame_t_ns, inp.tracks.frame_t_ns)

    def image_of(f: int):
        r = int(rows[f])
        if r < 0 or not ds.has_image(r):
            return None
        try:
            return ds.image(r)
        except DatasetError:
            return None
    odometry = out_b.trajectory
    how = _loops_how(cfg, (odometry.t_ns[-1] - odometry.t_ns[0]) * 1e-9 if len(odometry) else 0.0)
    search = find_loops(image_of, inp.tracks, inp.camera, odometry, cfg.loops, merge=how == "merged")

    def through_loops():  # the odometry through the accepted loops' pose graph
        return corrected(odometry, _pose_graph_edges(search.accepted, inp.tracks, odometry))
    t = time.perf_counter()
    if not search.accepted:
        search.applied = "no loop accepted"
    elif how == "merged":
        # a merged track ties distant segments: no chain to split the batch along; and the whole
        # loop-closed graph's marginals are beyond reach (its cliques span the visits). Started
        # from the odometry through the loops' pose graph: from the odometry itself, whose
        # drift the merged landmarks contradict, Levenberg-Marquardt stopped at its 50
        # iterations on the 10-minute circle (0.235 -> 0.172 m)
        start, search.pose_graph = through_loops()
        section = dataclasses.replace(inp.config, covariances=False, batch_segment_s=0.0,
                                      **_loop_closed_keyframes(cfg.loops.batch_keyframe_interval_s))
        out_b = spec.run(dataclasses.replace(inp, tracks=search.tracks, start=start, observer=None, config=section))
        search.applied = "merged landmarks, solved again"
    elif how == "factors":
        # each loop's relative pose enters when the run reaches its query: re-identified
        # landmarks there touch the first visit's keyframes at every update of the revisit (the
        # 3-minute circle's second pass ran past 10 minutes; docs/loop_closure.md)
        edges = keyframe_loops(search.accepted, out_b.keyframes, inp.tracks.frame_t_ns, odometry)
        section = dataclasses.replace(inp.config, covariances=False)
        out_b = spec.run(dataclasses.replace(inp, loops=tuple(edges), observer=None, config=section))
        search.applied = "relative-pose factors, solved again"
    elif how.startswith("pose graph"):
        fixed, search.pose_graph = through_loops()
        out_b = dataclasses.replace(out_b, trajectory=fixed)
        search.applied = "pose graph after the back-end" + how[len("pose graph"):]
    else:
        search.applied = how
    if search.accepted and not how.startswith("not applied"):
        search.timings["solve_s"] = time.perf_counter() - t
    if out_b.trajectory is not odometry and odometry.cov is not None and np.array_equal(out_b.trajectory.t_ns, odometry.t_ns):
        # the odometry's covariances, without the loops' information: conservative bounds
        out_b = dataclasses.replace(out_b, trajectory=dataclasses.replace(out_b.trajectory, cov=odometry.cov))
    return out_b, odometry, search


def _loop_closed_keyframes(interval_s: float) -> dict:
    """The loop-closed batch's keyframe policy (``loops.batch_keyframe_interval_s``; 0: the
    odometry batch's). Merged landmarks tie every visit of a place into one clique: solved on
    every frame, its elimination took 140 s per iteration on the 3-minute circle, on a keyframe
    every 0.2 s 4 s, the ATE the same (docs/loop_closure.md)."""
    if interval_s <= 0:
        return {}
    return {"batch_keyframe": "time", "keyframe_interval_s": float(interval_s)}


def keyframe_loops(loops: list, keyframes: np.ndarray, t_frames: np.ndarray, traj: Trajectory) -> list:
    """The loops as BackendInput.loops between keyframes: each loop's query and matched frames
    moved to their nearest keyframes, T_match_query composed with the estimate's own relative
    poses over the few frames between (T_km_kq = T_km_m T_m_q T_q_kq; odometry over a frame or
    two adds nothing the loop's covariance would notice). Loops whose two keyframes coincide
    or that fall outside the trajectory are left out."""
    from .loops.verify import frame_rows
    kf = np.asarray(keyframes, np.int64)
    rows = frame_rows(t_frames, traj.t_ns)

    def row(f):
        return int(rows[f]) if rows[f] >= 0 else len(traj.t_ns)  # none: left out below

    def T_W(f):
        return se3(traj.R_W_B[row(f)], traj.p_W[row(f)])

    def nearest(f):
        return int(kf[np.argmin(np.abs(t_frames[kf] - t_frames[f]))])
    out = []
    for lp in loops:
        q, m = nearest(lp.query), nearest(lp.match)
        if q == m or max(row(lp.query), row(q), row(lp.match), row(m)) >= len(traj.t_ns):
            continue
        T, cov = lp.T_match_query, lp.cov
        if m != lp.match:
            T = se3_inverse(T_W(m)) @ T_W(lp.match) @ T
        if q != lp.query:
            B = se3_inverse(T_W(lp.query)) @ T_W(q)  # T_q_kq: T Exp(xi) B = T B Exp(Ad(B^-1) xi)
            A = adjoint(se3_inverse(B))
            T, cov = T @ B, A @ cov @ A.T
        out.append((q, m, T, cov))
    return out


def covariance_gaps(traj: Trajectory, t_first_ns: int, why: tuple = ()) -> list:
    """summary.json's ``covariance_gaps``: each stretch of rows without a covariance in a
    trajectory that has them elsewhere (a keyframe whose marginal was refused loses only its own
    rows), from / to [s] from the first frame, its rows, and why (the back-end's reasons for the
    keyframes in it: BackendStats covariance_gaps)."""
    if traj.cov is None:
        return []
    miss = ~traj.has_cov
    out, k = [], 0
    while k < len(miss):
        if not miss[k]:
            k += 1
            continue
        e = k
        while e + 1 < len(miss) and miss[e + 1]:
            e += 1
        a, b = (int(traj.t_ns[k]) - t_first_ns) * 1e-9, (int(traj.t_ns[e]) - t_first_ns) * 1e-9
        reasons = sorted({w["why"] for w in why if a - 1e-6 <= w["t_s"] <= b + 1e-6})
        out.append({"from_s": round(a, 3), "to_s": round(b, 3), "rows": int(e - k + 1),
                    "why": "; ".join(reasons) or "its keyframes' marginal covariances could not be computed"})
        k = e + 1
    return out


def init_json(init: InitResult) -> dict:
    """init.json: what the closed form found (status, window, v_B0, g_B0, biases, covariance
    over INIT_COV_LABELS, timings)."""
    def arr(a):
        return [None if not np.isfinite(x) else float(x) for x in np.ravel(a)]
    return {"status": init.status, "message": init.message, "branch": init.branch,
            "window": {"t0_ns": init.t0_ns, "frames": len(init.frame_t_ns), "duration_s": init.window_s,
                       "frame_t_ns": [int(x) for x in init.frame_t_ns]},
            "v_B0": arr(init.v_B0), "g_B0": arr(init.g_B0), "roll_rad": init.roll, "pitch_rad": init.pitch,
            "b_a": arr(init.b_a), "b_g": arr(init.b_g), "g_norm": init.g_norm,
            "n_features": int(len(init.feature_ids)), "residual": init.residual, "rank": init.rank,
            "condition": init.condition, "cov_labels": list(INIT_COV_LABELS),
            "cov": [arr(r) for r in init.cov], "notes": list(init.notes),
            "timings_ms": {k: float(v) for k, v in init.timings_ms.items()}}


def _memory() -> dict:
    """The process's resident memory now and its peak so far [MB], after a stage."""
    return {"rss": round(rss_mb(), 1), "peak_rss": round(peak_rss_mb(), 1)}


def write_run(out: Path, result: RunResult, cfg: RunConfig) -> None:
    """The run directory: trajectory.tum, states.csv, init.json, summary.json, config.yaml,
    built beside ``out`` and moved in complete: an existing folder (run() refuses one that is not
    empty unless told to overwrite) is replaced as a whole, so nothing of it (an error.txt of a
    failed attempt, plots) stays behind."""
    from .io.atomic import atomic_directory
    with atomic_directory(out, "run", overwrite=True) as tmp:
        write_tum(tmp / "trajectory.tum", result.trajectory)
        write_states(tmp / "states.csv", result.trajectory)
        write_json_atomic(tmp / "init.json", init_json(result.init))
        write_json_atomic(tmp / "summary.json", result.summary | {"config": to_dict(cfg)})
        write_text_atomic(tmp / "config.yaml", dump_yaml(cfg))
        if result.odometry is not None:  # loops: the estimate without them beside it
            write_tum(tmp / "trajectory_odometry.tum", result.odometry)
        if result.loops is not None:
            from .io.loops_csv import write_loops
            write_loops(tmp / "loops.csv", result.loops)
