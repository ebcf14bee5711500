"""The KLT tracker in a process of its own, its tracks read while they are made.

`vigraph run` on images used to track every frame, then initialise, then estimate: on the
752x480 rendering of V2_02 the tracker's 7 s and the MSCKF's 4.7 s added up (issue 27;
docs/architecture.md, "Tracking while estimating"). Here the tracker (klt.each_frame, the same
code and the same tracks as klt.track_dataset) runs in a child process with one OpenCV thread
and sends each frame's tracks through a pipe as it finishes it. ``StreamedTracks`` answers
FeatureTracks' reads: ``at_frame`` and ``in_frames`` (the only reads the initialisation and the
MSCKF make) wait until the frames they ask for are tracked; any other read (the whole arrays)
waits for the last frame. So every stage computes on exactly the tracks it would have been
given whole - the results are the same to the last bit - and the estimate follows the tracker
a frame behind.

The child is forked (Linux; elsewhere the run tracks first): it has the loaded dataset
already, and starts at once. OpenCV is set to one thread in the parent for the fork (and set
back after it): a child forked with OpenCV's worker threads alive has only their bookkeeping,
and cv2.setNumThreads(1) there waits for ever to join them; the child then runs OpenCV on its
one thread, the parent's estimate having the other core. (A fresh interpreter instead costs
~1 s of start-up and 1.5 CPU-seconds: 2 s of a 10 s run on two cores.) The child ignores
SIGINT (a terminal's Ctrl-C is the parent's, which stops it: process_pool), uses one BLAS
thread and ends when its pipe closes.

A rig's cameras known by their images (vigraph/rig.py ``ImageCamera``) are matched in the
child too, frame by frame as the first camera's tracks come (frontends/stereo.FrameMatcher,
the matches rig.matched_rig would make): each frame's message carries them, and
:meth:`StreamedTracks.camera` gives camera k's view of the same stream.

A thread of the parent drains the pipe into memory (the child never waits for the parent); the
child's warnings (unreadable images) are given again by the parent, in its main thread, at its
next read; an error in the child (a bad image folder, a failure) is raised at the parent's next
read of a frame it did not reach, as track_dataset would have raised it.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback
import warnings

import numpy as np

from ..config import KltConfig
from ..errors import DatasetError, VigraphError
from ..process_pool import TERMINATE_GRACE_S, start_process, stop_process
from ..types import FeatureTracks
from .klt import KltStats, KltTracker, each_frame

# A read waiting for more frames than this shows a progress bar (with progress on), refreshed
# every BAR_REFRESH_S seconds.
BAR_AFTER_FRAMES = 100
BAR_REFRESH_S = 0.25


def can_stream() -> bool:
    """Tracking can run beside the estimate: fork is the way to start processes here (Linux),
    there is a second core, and this process may have children (a daemonic worker may not)."""
    import multiprocessing as mp
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return sys.platform.startswith("linux") and cores >= 2 and not mp.current_process().daemon


def stream_dataset(ds, cfg: KltConfig | None = None, progress: bool = False, matched: tuple = ()
                   ) -> "StreamedTracks":
    """Start tracking ``ds``'s images (klt.track_dataset's tracks) in a child process; close the
    result (or use it as a context manager) to stop the child early. ``progress``: a read that
    waits for more than BAR_AFTER_FRAMES frames shows a "tracking" bar on a terminal.
    ``matched``: a rig's ImageCameras, whose matches the child makes too (module docstring)."""
    if not ds.has_images:
        raise DatasetError("no images to track (cam0/data/ is missing or empty)", ds.root)
    return StreamedTracks(_Receiver(ds, cfg, progress, matched), np.asarray(ds.frame_t_ns, np.int64))


def _track_into(conn, ds, cfg: KltConfig | None, parent_end=None, matched: tuple = ()) -> None:
    """The child: every frame's (ids, uv) sent as it is tracked, with the rig's ``matched``
    cameras' matches, then the tracker's stats. ``parent_end``: the pipe's reading end, which
    the fork copied: closed first, so that a parent gone (killed) breaks the pipe instead of
    leaving this child blocked in a write for ever (issue 44: after `kill PID` the tracker
    stayed, blocked)."""
    if parent_end is not None:
        parent_end.close()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            tr = KltTracker(ds.camera, cfg, ds.imu)
            matchers = []
            if matched:
                from .stereo import FrameMatcher
                matchers = [FrameMatcher(ds, e.source, e.camera, e.partner, cfg or KltConfig()) for e in matched]
            for f, ids, pts in each_frame(ds, tr, range(len(ds.frame_t_ns))):
                ids, pts = np.asarray(ids, np.int64), np.asarray(pts, float)
                conn.send(("frame", f, ids, pts, [m(f, ids, pts) for m in matchers]))
                while caught:
                    w = caught.pop(0)
                    conn.send(("warning", w.category, str(w.message)))
            conn.send(("done", tr.stats))
        except (BrokenPipeError, ConnectionResetError):  # the parent stopped reading: it is done
            return
        except DatasetError as e:
            conn.send(("dataset_error", e.reason, e.path, e.line))
        except VigraphError as e:
            conn.send(("error", type(e), str(e)))
        except BaseException:  # a failure: its traceback, raised in the parent
            conn.send(("error", RuntimeError, "the tracking process failed:\n" + traceback.format_exc()))
    conn.close()


class _Receiver:
    """The child process and what it has sent so far (filled by a thread of the parent)."""

    def __init__(self, ds, cfg: KltConfig | None, progress: bool = False, matched: tuple = ()):
        import multiprocessing as mp

        import cv2
        self.n = len(ds.frame_t_ns)
        self.progress = progress
        self.frames: list[tuple[np.ndarray, np.ndarray]] = []
        # a rig's matched cameras: their (ids, uv) per frame of the first camera, as ``frames``
        self.cameras: list[list[tuple[np.ndarray, np.ndarray]]] = [self.frames] + [[] for _ in matched]
        self.stats: KltStats | None = None
        self.error: BaseException | None = None
        self.warnings: list = []
        self.waited_s = 0.0
        self.started = time.perf_counter()
        self.tracking_s: float | None = None
        self._whole: dict[int, FeatureTracks] = {}
        self.cond = threading.Condition()
        reader, writer = mp.get_context("fork").Pipe(duplex=False)
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # OpenCV's workers stopped before the fork (module docstring)
        try:
            with warnings.catch_warnings():  # (Python 3.12+ warns of any fork beside threads: BLAS's too)
                warnings.filterwarnings("ignore", r".*use of fork\(\) may lead to deadlocks", DeprecationWarning)
                self.process = start_process(_track_into, (writer, ds, cfg, reader, tuple(matched)),
                                             context="fork", blas_threads=1)
        finally:
            cv2.setNumThreads(threads)
        writer.close()
        self.reader = reader
        self.thread = threading.Thread(target=self._drain, name="vigraph-tracks", daemon=True)
        self.thread.start()

    def _drain(self) -> None:
        while True:
            try:
                msg = self.reader.recv()
            except (EOFError, OSError):
                msg = ("ended",)
            with self.cond:
                kind = msg[0]
                if kind == "frame":
                    _, f, ids, uv, rig = msg
                    # the matched cameras first: a read's fast path (wait) sees the frame when the
                    # first camera's list has it, without the lock
                    for k, (i_k, uv_k) in reversed(list(enumerate([(ids, uv), *rig]))):
                        order = np.argsort(i_k, kind="stable")  # at_frame's order: ids sorted
                        self.cameras[k].append((i_k[order], uv_k[order].reshape(-1, 2)))
                elif kind == "warning":
                    self.warnings.append(msg[1:])
                elif kind == "done":
                    self.stats = msg[1]
                    self.tracking_s = time.perf_counter() - self.started
                elif kind == "dataset_error":
                    self.error = DatasetError(msg[1], msg[2], msg[3])
                elif kind == "error":
                    self.error = msg[1](msg[2])
                elif self.stats is None and self.error is None:  # the pipe closed early
                    self.process.join(TERMINATE_GRACE_S)
                    code = self.process.exitcode
                    self.error = VigraphError(f"the tracking process ended before the last frame "
                                              f"(exit code {code}, after {len(self.frames)} of {self.n} frames)")
                self.cond.notify_all()
                if kind in ("done", "dataset_error", "error", "ended"):
                    return

    def wait(self, frame: int) -> None:
        """Until frame ``frame`` is tracked (the child's warnings given again here; its error raised)."""
        if frame < len(self.frames) and not self.warnings:
            return
        started = time.perf_counter()
        shown = None  # a bar for a long wait (a read of the whole arrays: a batch smoother's)
        if self.progress and frame - len(self.frames) > BAR_AFTER_FRAMES:
            from ..progress import counter
            shown = counter("tracking", self.n, len(self.frames))
        with self.cond:
            while frame >= len(self.frames) and self.error is None and self.stats is None:
                self.cond.wait(None if shown is None else BAR_REFRESH_S)
                if shown is not None:
                    shown.n = len(self.frames)
                    shown.refresh()
            pending, self.warnings = self.warnings, []
        if shown is not None:
            shown.close()
        self.waited_s += time.perf_counter() - started
        for category, message in pending:
            warnings.warn(message, category, stacklevel=3)
        if frame >= len(self.frames):
            if self.error is not None:
                raise self.error
            raise IndexError(f"frame {frame} of {self.n}")

    def whole(self, frame_t_ns: np.ndarray, camera: int = 0) -> FeatureTracks:
        """Every frame's tracks (of the rig's matched ``camera``) as one FeatureTracks at the
        dataset's frame times (built once, when the last frame is tracked)."""
        if camera not in self._whole:
            self.wait(self.n - 1)
            frames = self.cameras[camera]
            fi = np.concatenate([np.full(len(ids), f, np.int64) for f, (ids, _) in enumerate(frames)])
            self._whole[camera] = FeatureTracks(frame_t_ns, fi, np.concatenate([ids for ids, _ in frames]),
                                                np.concatenate([uv for _, uv in frames]).reshape(-1, 2))
        return self._whole[camera]

    def finish(self) -> KltStats:
        """The tracker's stats, once it has sent them (after its last frame)."""
        self.wait(self.n - 1)
        with self.cond:
            while self.stats is None and self.error is None:
                self.cond.wait()
        if self.stats is None:
            raise self.error
        return self.stats

    def close(self) -> None:
        """Stop the child (if still tracking) and the thread."""
        stop_process(self.process)
        self.thread.join(TERMINATE_GRACE_S)
        self.reader.close()


class StreamedTracks:
    """FeatureTracks' reads over the tracks a child process is making (module docstring):
    ``frame_t_ns`` (every frame's time, known before tracking), ``at_frame`` and ``in_frames``
    as soon as their frames are tracked, everything else once all are."""

    def __init__(self, receiver: _Receiver, frame_t_ns: np.ndarray, offset_ns: int = 0, camera: int = 0):
        self._r = receiver
        self.frame_t_ns = frame_t_ns + offset_ns
        self.frame_t_ns.setflags(write=False)
        self._offset_ns = offset_ns
        self._base_t_ns = frame_t_ns
        self._camera = camera  # 0: the tracked camera's; k: the rig's k-th matched camera's
        self._whole: FeatureTracks | None = None

    def camera(self, k: int) -> "StreamedTracks":
        """The rig's k-th matched camera's observations (stream_dataset's ``matched``, from 1) on
        this stream's frames and clock: as this view, each frame once it is tracked and matched."""
        return StreamedTracks(self._r, self._base_t_ns, self._offset_ns, k)

    @property
    def n_frames(self) -> int:
        """Number of camera frames."""
        return len(self.frame_t_ns)

    def at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(track ids (k,), uv (k, 2)) observed in frame i, ids sorted (once it is tracked)."""
        i = int(i)
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} of {self.n_frames}")
        self._r.wait(i)
        return self._r.cameras[self._camera][i]

    def in_frames(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """FeatureTracks.in_frames, once the last of ``frames`` is tracked."""
        frames = np.asarray(frames, dtype=np.int64)
        if len(frames) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
        self._r.wait(int(frames.max()))
        order = np.argsort(frames, kind="stable")  # stored order: by frame
        got = [self._r.cameras[self._camera][int(frames[k])] for k in order]
        tid = np.concatenate([ids for ids, _ in got])
        pos = np.concatenate([np.full(len(ids), k) for k, (ids, _) in zip(order, got)]).astype(np.int64)
        uv = np.concatenate([uv for _, uv in got]).reshape(-1, 2)
        return tid, pos, uv

    def complete(self) -> FeatureTracks:
        """All the tracks (once the last frame is tracked), on this view's clock."""
        if self._whole is None:
            self._whole = self._r.whole(self._base_t_ns, self._camera).shifted(self._offset_ns * 1e-9)
        return self._whole

    @property
    def stats(self) -> KltStats:
        """The tracker's KltStats (once it has finished)."""
        return self._r.finish()

    @property
    def waited_s(self) -> float:
        """Seconds the parent's reads have waited for the tracker so far."""
        return self._r.waited_s

    @property
    def tracking_s(self) -> float | None:
        """Wall seconds from the child's start to its stats (None until they came)."""
        return self._r.tracking_s

    def shifted(self, offset_s: float) -> "StreamedTracks":
        """FeatureTracks.shifted: the same stream, its frame times moved by ``offset_s`` [s]."""
        if offset_s == 0:
            return self
        return StreamedTracks(self._r, self._base_t_ns, self._offset_ns + int(round(offset_s * 1e9)), self._camera)

    def close(self) -> None:
        """Stop the tracker if it is still running."""
        self._r.close()

    def __enter__(self) -> "StreamedTracks":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # the reads of whole arrays: once every frame is tracked
    @property
    def frame_idx(self) -> np.ndarray:
        """FeatureTracks.frame_idx (once all frames are tracked)."""
        return self.complete().frame_idx

    @property
    def track_id(self) -> np.ndarray:
        """FeatureTracks.track_id (once all frames are tracked)."""
        return self.complete().track_id

    @property
    def uv(self) -> np.ndarray:
        """FeatureTracks.uv (once all frames are tracked)."""
        return self.complete().uv

    @property
    def n_observations(self) -> int:
        """FeatureTracks.n_observations (once all frames are tracked)."""
        return self.complete().n_observations

    @property
    def track_ids(self) -> np.ndarray:
        """FeatureTracks.track_ids (once all frames are tracked)."""
        return self.complete().track_ids

    def track(self, track_id: int) -> tuple[np.ndarray, np.ndarray]:
        """FeatureTracks.track (once all frames are tracked)."""
        return self.complete().track(track_id)

    def track_lengths(self) -> np.ndarray:
        """FeatureTracks.track_lengths (once all frames are tracked)."""
        return self.complete().track_lengths()

    def features_per_frame(self) -> np.ndarray:
        """FeatureTracks.features_per_frame (once all frames are tracked)."""
        return self.complete().features_per_frame()

