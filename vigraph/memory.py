"""The process's memory, for the run's report (summary.json ``memory_mb``, the smoother's
per-keyframe series)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import resource
import sys
import threading
from contextlib import contextmanager


def rss_mb() -> float:
    """The current resident set size [MB] (Linux /proc; elsewhere the peak)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * resource.getpagesize() / 2 ** 20
    except OSError:
        return peak_rss_mb()


def peak_rss_mb() -> float:
    """The peak resident set size of this process so far [MB]: Linux's VmHWM, the high-water
    mark of this process's own memory. Not ru_maxrss there: it carries over an exec, so a
    spawned worker's would start at its parent's RSS when forked (a 30-minute batch's workers
    reported their parent's 1.4 GB). Elsewhere ru_maxrss (kB on Linux, bytes on macOS)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2 ** 20 if sys.platform == "darwin" else peak / 1024


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
# what a process's own dynamic thresholds reach (glibc's cap on the mmap threshold, 32 MiB on
# 64-bit systems) and a trim threshold to match
_ROOMY_MMAP, _ROOMY_TRIM = 32 << 20, 64 << 20


def _glibc():
    """glibc as a ctypes library, or None (another C library or system)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


_roomy_lock = threading.Lock()
_roomy_depth = 0  # holders of the roomy thresholds in this process (roomy_enter / roomy_exit)


def roomy_enter() -> None:
    """Take the thresholds glibc's dynamic rule reaches, in a process whose environment fixed
    them: a Dask worker's nanny starts it with MALLOC_TRIM_THRESHOLD_=65536
    (distributed.nanny.pre-spawn-environ), and a threshold set that way turns off glibc's dynamic
    mmap threshold, so every block over 128 KiB is mapped and unmapped afresh (page faults on
    each: a split-batch segment's tasks 1.3-1.5x slower there, docs/long_recording.md "On
    Dask"). Counted: the first holder sets them, the last :func:`roomy_exit` gives the
    environment's back. Elsewhere (no such variable, not glibc) nothing changes."""
    global _roomy_depth
    with _roomy_lock:
        _roomy_depth += 1
        libc = _environment_glibc() if _roomy_depth == 1 else None
        if libc is not None:
            libc.mallopt(_M_MMAP_THRESHOLD, _ROOMY_MMAP)
            libc.mallopt(_M_TRIM_THRESHOLD, _ROOMY_TRIM)


def roomy_exit() -> None:
    """One holder less; after the last, the environment's thresholds again and the free memory
    trimmed, as the process's owner asked."""
    global _roomy_depth
    with _roomy_lock:
        _roomy_depth = max(0, _roomy_depth - 1)
        libc = _environment_glibc() if _roomy_depth == 0 else None
        if libc is not None:
            trim = os.environ.get("MALLOC_TRIM_THRESHOLD_")
            if trim is not None:
                libc.mallopt(_M_TRIM_THRESHOLD, int(trim))
            libc.mallopt(_M_MMAP_THRESHOLD, int(os.environ.get("MALLOC_MMAP_THRESHOLD_", 128 << 10)))
            libc.malloc_trim(0)


def _environment_glibc():
    """glibc, when the environment fixed its thresholds (else None: nothing to undo)."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ and "MALLOC_MMAP_THRESHOLD_" not in os.environ:
        return None
    return _glibc()


@contextmanager
def roomy_allocator():
    """The work inside with the thresholds of :func:`roomy_enter` (nested: the outermost
    decides)."""
    roomy_enter()
    try:
        yield
    finally:
        roomy_exit()
