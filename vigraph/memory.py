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
    """The peak resident set size of this process so far [MB] (ru_maxrss: kB on Linux, bytes
    on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2 ** 20 if sys.platform == "darwin" else peak / 1024
