"""The process's memory, for the run's report (summary.json ``memory_mb``, the smoother's
per-keyframe series)."""

from __future__ import annotations

import resource
import sys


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
