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


def test_the_roomy_allocator_sets_and_gives_back_a_workers_thresholds(monkeypatch):
    """memory.roomy_allocator: under a Dask nanny's MALLOC_TRIM_THRESHOLD_ the work inside gets
    the thresholds glibc's dynamic rule reaches, and after it the worker's own again and a trim;
    without such a variable it leaves the allocator alone."""
    import vigraph.memory as mem

    calls = []

    class FakeLibc:
        def mallopt(self, param, value):
            calls.append(("mallopt", param, value))
            return 1

        def malloc_trim(self, pad):
            calls.append(("trim", pad))
            return 1

    monkeypatch.setattr(mem, "_glibc", lambda: FakeLibc())
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_", raising=False)
    with mem.roomy_allocator():
        pass
    assert calls == []
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    with mem.roomy_allocator():
        inside = list(calls)
    assert inside == [("mallopt", -3, 32 << 20), ("mallopt", -1, 64 << 20)]
    assert calls[2:] == [("mallopt", -1, 65536), ("mallopt", -3, 128 << 10), ("trim", 0)]
    calls.clear()
    with mem.roomy_allocator():  # nested (a kept segment's tasks): the outermost decides
        with mem.roomy_allocator():
            pass
        assert len(calls) == 2
    assert len(calls) == 5 and calls[-1] == ("trim", 0)
    calls.clear()
    try:  # given back when the work fails too
        with mem.roomy_allocator():
            raise KeyError("x")
    except KeyError:
        pass
    assert calls[-1] == ("trim", 0)


def test_the_roomy_allocator_runs_work_on_this_machine(monkeypatch):
    """On the real C library (whatever it is), work inside runs and gives its result."""
    from vigraph.memory import roomy_allocator
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    with roomy_allocator():
        x = [bytearray(1 << 20) for _ in range(8)]
    assert sum(len(b) for b in x) == 8 << 20
