"""vigraph.memory: a process's peak RSS is its own (summary.json peak_rss_mb, the batch
workers' batch_worker_peak_rss_mb; docs/long_recording.md "Memory of the split batch")."""

import multiprocessing as mp
import sys

import numpy as np
import pytest

from vigraph.memory import peak_rss_mb, rss_mb


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="ru_maxrss carries over an exec on Linux")
def test_a_spawned_workers_peak_is_not_its_parents():
    held = np.ones(300 * 2 ** 20 // 8)  # 300 MB, resident (written)
    assert rss_mb() > 300
    with mp.get_context("spawn").Pool(1) as pool:
        child = pool.apply(peak_rss_mb)
    # the child is a fresh interpreter that imported vigraph.memory: far below the 300 MB its
    # parent held when it was forked (ru_maxrss would report at least that)
    assert child < 200, child
    assert peak_rss_mb() >= rss_mb() - 1 and held.sum() > 0
