"""Worker processes that stop with the command: Ctrl-C is the parent's alone.

A terminal's Ctrl-C (or ``timeout -s INT``) signals the whole process group. Workers of a plain
ProcessPoolExecutor each raise KeyboardInterrupt wherever they are (dozens of traceback lines),
and the parent's ``with`` block then waits for every queued job before it can exit (minutes) -
or for ever when a worker died holding the queue. Here:

- workers ignore SIGINT from their first instruction: it is blocked in the parent's thread
  while they are started (a blocked signal stays blocked across fork and exec; the
  initializer then ignores it and unblocks), so it is not lost for the parent either: another
  thread takes it, or it is delivered when the parent's thread unblocks it;
- when the block is left by an exception (KeyboardInterrupt among them) the pending jobs are
  cancelled and the workers terminated (SIGTERM, then SIGKILL after a grace period), with
  SIGINT ignored meanwhile so that a second Ctrl-C cannot interrupt the clean-up;
- the parent's KeyboardInterrupt then reaches the CLI, which prints one line and exits 130.

Each worker's BLAS gets its share of the cores (cores // workers threads, at least one):
OpenBLAS's own default, one thread per core in every process, spins threads against each other
(an initialisation window took 16 s instead of 0.6 s with 4 threads on 2 cores).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterator

# Seconds a terminated worker gets before it is killed.
TERMINATE_GRACE_S = 3.0

# multiprocessing's resource tracker (a process of its own, started with a pool's first lock)
# warns at exit about a lock that a pool stopped by a second Ctrl-C did not release, and then
# releases it: harmless, and not for the user's terminal, which gets one line on Ctrl-C (seen on
# a loaded machine: tests/test_render.py). The tracker takes this process's -W options.
QUIET_TRACKER = "ignore::UserWarning:multiprocessing.resource_tracker"
if QUIET_TRACKER not in sys.warnoptions:
    sys.warnoptions.append(QUIET_TRACKER)


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """SIGINT ignored in this block (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def sigint_blocked() -> Iterator[None]:
    """SIGINT blocked (held pending, not lost) for this thread in this block: the processes it
    starts are born with it blocked. Another thread of the process (BLAS's, open3d's) may still
    take the signal, and Python would raise KeyboardInterrupt here all the same - say between a
    worker's start and the pool's record of it, leaving a worker no one stops, waiting for ever
    on its queue: in the main thread the interrupt is held until the block is over."""
    held = []
    old_handler = None
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not None:
        old_handler = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)  # one pending is taken here, and held
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
            if held:
                signal.raise_signal(signal.SIGINT)  # now, to the handler it was meant for


def blas_share(processes: int) -> int:
    """BLAS threads for each of ``processes`` processes working at once on this machine's cores."""
    import os
    return max(1, (os.cpu_count() or 1) // max(1, processes))


# How often a worker checks that its parent is alive [s] (_exit_with_parent).
PARENT_CHECK_S = 0.5


def _exit_with_parent(parent: int) -> None:
    """End this worker when its parent ``parent`` (the pid that started it, given: one read here
    would be init's if the parent died while this process started) is gone - killed outright,
    SIGKILL: no clean-up of its own ran, and a pool's or a tracker's child would otherwise work
    on for nobody (issue 44 item 5): a daemon thread that sees the process re-parented. What the
    worker had half-written in the parent's temporary folder the next command to that output
    removes (io/atomic.py)."""
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_S)
        os._exit(1)
    threading.Thread(target=watch, name="vigraph-parent-watch", daemon=True).start()


def _watched(context: str) -> int | None:
    """The pid a new worker of ``context`` watches (this process: with fork and spawn its
    parent); None under forkserver, whose children are the server's."""
    return None if context == "forkserver" else os.getpid()


def _ignore_sigint_then(initializer: Callable | None, initargs: tuple, blas_threads: int,
                        parent: int | None) -> None:
    import warnings
    from .errors import show_warning
    if parent is not None:
        _exit_with_parent(parent)
    warnings.showwarning = show_warning  # one line, as the CLI's (a spawned child starts without it)
    for s in (signal.SIGTERM, signal.SIGHUP):  # a forked child has the parent's handler: it ends at once
        signal.signal(s, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending one is now discarded
    from threadpoolctl import threadpool_limits
    threadpool_limits(limits=blas_threads, user_api="blas")  # for the worker's life
    if initializer is not None:
        initializer(*initargs)


def _run_child(target: Callable, args: tuple, blas_threads: int, parent: int | None) -> None:
    _ignore_sigint_then(None, (), blas_threads, parent)
    target(*args)


def start_process(target: Callable, args: tuple = (), context: str = "spawn", blas_threads: int = 1) -> mp.Process:
    """One worker process running ``target(*args)``, started as a pool's workers are: SIGINT
    blocked while it starts and ignored in it, ``blas_threads`` BLAS threads. Stop it with
    :func:`stop_process`."""
    p = mp.get_context(context).Process(target=_run_child, args=(target, args, blas_threads, _watched(context)),
                                        daemon=True)
    with sigint_blocked():
        p.start()
    return p


def stop_process(p: mp.Process) -> None:
    """Stop a worker now (SIGTERM, then SIGKILL after TERMINATE_GRACE_S), SIGINT ignored meanwhile."""
    with sigint_ignored():
        if p.is_alive():
            p.terminate()
        p.join(TERMINATE_GRACE_S)
        if p.is_alive():
            p.kill()
            p.join(TERMINATE_GRACE_S)


class WorkerPool:
    """A ProcessPoolExecutor (``spawn`` by default) of ``workers`` processes that ignore SIGINT
    and share the cores' BLAS threads (with ``sharing`` processes in all: more when the parent
    works beside them);
    use it as a context manager: on an exception in the block it is torn down at once
    (:meth:`terminate`), else shut down after its jobs. ``map`` and ``submit`` start the workers
    with SIGINT blocked."""

    def __init__(self, workers: int, initializer: Callable | None = None, initargs: tuple = (),
                 context: str = "spawn", sharing: int | None = None):
        blas = blas_share(max(workers, sharing or 0))
        self.pool = ProcessPoolExecutor(workers, mp_context=mp.get_context(context),
                                        initializer=_ignore_sigint_then,
                                        initargs=(initializer, initargs, blas, _watched(context)))

    def submit(self, fn, *args, **kwargs):
        """ProcessPoolExecutor.submit, workers started with SIGINT blocked."""
        with sigint_blocked():  # a worker started now is born with SIGINT blocked
            return self.pool.submit(fn, *args, **kwargs)

    def map(self, fn, iterable, chunksize: int = 1):
        """ProcessPoolExecutor.map, workers started with SIGINT blocked."""
        with sigint_blocked():
            return self.pool.map(fn, iterable, chunksize=chunksize)

    def terminate(self) -> None:
        """Cancel what is pending and stop every worker now."""
        with sigint_ignored():
            procs = list((getattr(self.pool, "_processes", None) or {}).values())
            self.pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(TERMINATE_GRACE_S)
                if p.is_alive():
                    p.kill()
                    p.join(TERMINATE_GRACE_S)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.pool.shutdown(wait=True)
        else:
            self.terminate()
