"""Closed-form visual-inertial initialisation (Martinelli, INRIA RR-7530; Martinelli, Troiani,
Renzaglia, IROS 2011), with gyro-bias estimation (Kaiser et al., RA-L 2017).

Entry points: :func:`make_window` (the observations of a window), :func:`initialize` (raises
InitError) / :func:`try_initialize` (returns a status), :func:`run_windows` (a sequence),
:func:`first_initialization` (the first window of a range that passes),
:func:`static_initialization` (a start at rest, from the IMU), :func:`start_of_sequence`
(either, and the camera-IMU offset: what a run starts from).
Equations and their numbers: docs/closed_form.md.
"""

from .driver import (INIT_CSV_COLUMNS, InitSearch, first_initialization, run_windows, window_frames,
                     window_starts, write_init_csv)
from .initializer import initialize, roll_pitch, try_initialize
from .static import start_of_sequence, static_initialization
from .window import Window, make_window

__all__ = ["INIT_CSV_COLUMNS", "InitSearch", "Window", "first_initialization", "initialize", "make_window", "roll_pitch",
           "run_windows", "start_of_sequence", "static_initialization", "try_initialize", "window_frames", "window_starts", "write_init_csv"]
