"""Typed failures and warnings: the one exception tree of vigraph.

Every error a user can cause derives from :class:`VigraphError`; the CLI turns it into one
line ``vigraph: error: ...`` and exit code 2. ``DatasetError`` names the file and line,
``ConfigError`` the key, ``InitError`` the reason a window cannot determine the state,
``EvalError`` why two trajectories cannot be compared, ``ImuError`` the IMU span missing.
"""

from __future__ import annotations

from pathlib import Path


class VigraphError(Exception):
    """Base class of user-facing errors (bad input, undeterminable state)."""


class DatasetError(VigraphError):
    """A dataset file or folder is missing or malformed.

    Parameters
    ----------
    message : what is wrong.
    path : the offending file or folder, if known.
    line : 1-based line number inside ``path``, if known.
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        self.reason = message
        where = ""
        if self.path is not None:
            where = f"{self.path}:{line}: " if line is not None else f"{self.path}: "
        super().__init__(where + message)


class ConfigError(VigraphError):
    """A configuration key or value is invalid."""


class EvalError(VigraphError):
    """Evaluation inputs that cannot be compared (no overlap in time, too few poses, ...)."""


class ImuError(VigraphError):
    """The IMU data does not cover the time span a computation needs (or has too few samples
    to interpolate there)."""


# Why a window cannot determine the state (InitError.reason, InitResult.status).
INIT_REASONS = {
    "too_few_frames": "fewer frames than Theorem 1 of RR-7530 requires",
    "too_few_features": "not enough features with two or more observations",
    "no_imu": "the IMU data does not cover the window",
    "imu_gap": "the window holds IMU readings that were not measured (a gap or a clipped sensor)",
    "no_excitation": "(nearly) constant acceleration: the scale is unobservable",
    "rank_deficient": "the linear system does not determine the unknowns",
    "degenerate_geometry": "features and camera poses are (nearly) coplanar",
    "cheirality": "the solution puts features behind the camera",
    "ill_conditioned": "the estimate is too uncertain to be used",
    "no_fit": "the solution does not explain the measurements",
    "ambiguous": "two solutions satisfy every constraint",
}


# What to do about each reason when no window initialises (the run's error message).
INIT_HINTS = {
    "cheirality": "the tracks do not fit the IMU: check the extrinsics (the direction of T_BS / T_cam_imu), "
                  "the camera-IMU time offset (camera.time_offset_s, or camera.estimate_time_offset=true) and "
                  "the IMU noise units; `vigraph init DATASET --plot DIR` shows the residuals per window",
    "no_excitation": "no window with enough acceleration: the sequence starts at rest or moves at constant "
                     "velocity, and the scale is unobservable until it accelerates (a longer init_search_s "
                     "lets the search reach the motion)",
    "ill_conditioned": "too little motion or parallax per window: longer windows (init.frame_step), more features "
                       "(init.max_features), or a pixel noise (init.pixel_noise) closer to the tracker's",
    "too_few_features": "too few tracks span a window: look at the tracker's output (`vigraph track DATASET "
                        "--viz DIR`)",
    "rank_deficient": "the motion does not excite every unknown (planar or rotation-only motion): longer windows",
    "degenerate_geometry": "features and camera poses are (nearly) coplanar: a scene with depth",
    "ambiguous": "two solutions fit every window: longer windows (init.frame_step)",
    "no_imu": "the IMU does not cover the camera frames: check that both clocks are ns of one epoch and the "
              "camera-IMU time offset (camera.time_offset_s)",
    "too_few_frames": "windows shorter than Theorem 1 of RR-7530 allows: more frames (init.frames)",
    "imu_gap": "the IMU stream has gaps or clipped readings where the windows lie (summary.json gaps): a "
               "window after them (a longer init_search_s), or a recording without them",
}
INIT_HINTS["no_fit"] = INIT_HINTS["cheirality"]


class InitError(VigraphError):
    """The initialiser cannot determine the state from a window.

    ``reason`` is one of the short codes in :data:`INIT_REASONS`; ``message`` explains;
    ``residual``: the weighted RMS residual of the solution refused, when there was one.
    """

    def __init__(self, reason: str, message: str, residual: float = float("nan")):
        self.reason = reason
        self.detail = message
        self.residual = residual
        super().__init__(f"{reason}: {message}")


class VigraphWarning(UserWarning):
    """Something suspicious in the input that does not stop processing (e.g. IMU gaps)."""


def show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """warnings.showwarning for the CLI and its worker processes: a VigraphWarning as one line
    ``vigraph: warning: ...`` on stderr (no source file, line or code: it is about the input),
    any other warning as Python prints it."""
    import sys
    import warnings
    if issubclass(category, VigraphWarning):
        print(f"vigraph: warning: {message}", file=sys.stderr)
    else:
        print(warnings.formatwarning(message, category, filename, lineno, line), file=sys.stderr, end="")


def yaml_problem(e: Exception) -> tuple:
    """(1-based line or None, the problem in one line) of a yaml.YAMLError: PyYAML's message
    spans several lines (the context, a caret drawing), a user's error is one."""
    mark = getattr(e, "problem_mark", None)
    line = mark.line + 1 if mark is not None else None
    problem = getattr(e, "problem", None) or (str(e).splitlines() or ["unreadable"])[0]
    return line, problem
