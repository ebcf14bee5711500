"""The split batch's warm start in parallel (docs/long_recording.md "The warm start in parallel").

The batch starts its Levenberg-Marquardt from an incremental run (fixed-lag by default). Run
serially it was the one part of a 30-minute split batch that a second worker did not shorten
(~300 s of 768 s). Here the warm-start keyframes are cut into ``chunks`` equal runs
b_0 = first < b_1 < ... < b_K = last, and chunk c > 0 starts WARM_OVERLAP_S before b_c:

- from its own closed-form initialisation (the back-end's ``seed_at``: the first window from
  there that passes its guards), so it needs nothing of chunk c-1 and the chunks run at once
  (chunk 0 here, with the progress bar and the live view; the others on worker processes);
- in its own world frame: the closed form fixes roll and pitch by gravity, but yaw and
  position are gauge (seed.py). Chunk c is mapped into chunk c-1's frame by the rotation about
  gravity and the translation that fit the two estimates of the keyframes both hold, leaving
  out the first half of the overlap (chunk c's own start-up):
  yaw = arg( sum_i exp(i psi_i) ), psi_i the yaw of R_prev,i R_c,i^T;
  t = mean_i( p_prev,i - R_z(yaw) p_c,i ); v -> R_z v, R -> R_z R, biases as they are.
- joined at b_c: the keyframes before it from chunk c-1, from b_c on from chunk c.

The result is only the bundle adjustment's starting point: its optimum does not depend on it
(the 30-minute circle: same ATE as the serial warm start, docs/long_recording.md).
"""

from __future__ import annotations

import numpy as np

import gtsam

from ...geometry import so3_exp
from .factors import bias, pose

# Seconds of data each chunk overlaps the one before (half to start up, half to align on).
WARM_OVERLAP_S = 10.0
# A chunk shorter than this [s] is not worth a process (the workers' start-up is seconds).
WARM_CHUNK_MIN_S = 60.0
# Keyframes the alignment needs at least; fewer and the warm start runs serially.
MIN_ALIGN_KEYFRAMES = 5


def chunk_count(t_ns: np.ndarray, keyframes: np.ndarray, workers: int) -> int:
    """How many chunks the warm start of ``keyframes`` (frame indices into the frame times
    ``t_ns``) is cut into on ``workers`` processes: one per worker, none under
    WARM_CHUNK_MIN_S."""
    span_s = (int(t_ns[keyframes[-1]]) - int(t_ns[keyframes[0]])) * 1e-9
    return int(max(1, min(workers, span_s // WARM_CHUNK_MIN_S)))


def boundaries(keyframes: np.ndarray, chunks: int) -> list[int]:
    """The frames b_1 .. b_{K-1} where chunk c takes over from chunk c-1 (equal keyframe counts)."""
    n = len(keyframes)
    return [int(keyframes[round(c * n / chunks)]) for c in range(1, chunks)]


def chunk_keyframes(keyframes: np.ndarray, start: int, end: int | None) -> np.ndarray:
    """A chunk's keyframes: its seed's frame ``start``, then the warm start's keyframes after it
    and before ``end`` (None: to the last)."""
    rest = keyframes[(keyframes > start) & ((keyframes < end) if end is not None else True)]
    return np.concatenate([[start], rest]).astype(np.int64)


def overlap_start(t_ns: np.ndarray, boundary: int) -> int:
    """The first frame a chunk that takes over at ``boundary`` may start from."""
    return int(np.searchsorted(t_ns, int(t_ns[boundary]) - int(WARM_OVERLAP_S * 1e9)))


def run_chunk(strategy, factors, cfg, seed, keyframes: np.ndarray) -> tuple[dict, dict]:
    """A chunk's incremental run (a worker's task; ``strategy``: the warm start's smoother
    class): (frame -> arrays (R, p, v, b_a, b_g), its counters to add to the run's)."""
    smoother = strategy(factors, cfg, covariances=False)
    est, _ = smoother.smooth(seed, keyframes)
    r = smoother.record
    counters = {"failures": r.failures, "restarts": r.restarts, "rebuilds": r.rebuilds, "zupts": r.zupts,
                "gauge_anchors": r.gauge_anchors, "messages": r.messages, "update_ms": r.update_ms}
    return {int(keyframes[j]): to_arrays(*x) for j, x in est.items()}, counters


def to_arrays(nav, b) -> tuple:
    """A keyframe's (NavState, ConstantBias) as numpy arrays (R, p, v, b_a, b_g)."""
    return (nav.pose().rotation().matrix(), nav.pose().translation(), nav.velocity(), b.accelerometer(),
            b.gyroscope())


def from_arrays(R, p, v, b_a, b_g) -> tuple:
    """:func:`to_arrays`' inverse: (NavState, ConstantBias)."""
    return gtsam.NavState(pose(R, p), v), bias(b_a, b_g)


def yaw_alignment(prev: dict, cur: dict, frames) -> tuple[np.ndarray, np.ndarray]:
    """(R_z, t) taking ``cur``'s estimates (frame -> arrays) onto ``prev``'s at ``frames``
    (module docstring)."""
    z = sum(np.exp(1j * _yaw(prev[f][0] @ cur[f][0].T)) for f in frames)
    Rz = so3_exp(np.array([0.0, 0.0, float(np.angle(z))]))
    t = np.mean([prev[f][1] - Rz @ cur[f][1] for f in frames], axis=0)
    return Rz, t


def aligned_on(frames, start: int, boundary: int, t_ns: np.ndarray) -> list:
    """The ``frames`` a chunk seeded at ``start`` that takes over at ``boundary`` is aligned on:
    those in the second half of its overlap."""
    half = int(t_ns[start]) + (int(t_ns[boundary]) - int(t_ns[start])) // 2
    return [int(f) for f in frames if half <= int(t_ns[f]) < int(t_ns[boundary])]


def alignable(keyframes: np.ndarray, start: int, boundary: int, t_ns: np.ndarray) -> bool:
    """Whether a chunk seeded at ``start`` shares MIN_ALIGN_KEYFRAMES keyframes to align on with
    the chunk before."""
    return len(aligned_on(keyframes[keyframes > start], start, boundary, t_ns)) >= MIN_ALIGN_KEYFRAMES


def join(prev: dict, cur: dict, boundary: int, t_ns: np.ndarray) -> dict:
    """``prev``'s keyframes before ``boundary`` and ``cur``'s from it on, mapped into
    ``prev``'s frame (module docstring; :func:`alignable` said they share enough keyframes)."""
    frames = aligned_on([f for f in cur if f in prev], min(cur), boundary, t_ns)
    Rz, t = yaw_alignment(prev, cur, frames)
    out = {f: x for f, x in prev.items() if f < boundary}
    for f, (R, p, v, b_a, b_g) in cur.items():
        if f >= boundary:
            out[f] = (Rz @ R, Rz @ p + t, Rz @ v, b_a, b_g)
    return out


def _yaw(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))
