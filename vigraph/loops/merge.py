"""Re-identified landmarks: the tracks of two visits of one place made one (docs/loop_closure.md
"Into the estimate").

Every accepted loop's inlier pairs (query track, matched track) are unions in a union-find over
track ids; each set becomes the id of its oldest track (ids grow with time: the first visit's
id survives). Two tracks are joined only if no frame holds both (one physical point seen twice
in one image would be two points, or a wrong match): a pair that would put one id twice in a
frame is left apart and counted. The result is a FeatureTracks under the same contract (one id =
one physical point), whose tracks now have gaps: the bundle adjustment's smart factor of a
merged track spans both visits.
"""

from __future__ import annotations

import numpy as np

from ..types import FeatureTracks


def merged(tracks: FeatureTracks, pairs: np.ndarray) -> tuple[FeatureTracks, dict]:
    """``tracks`` with the (a, b) id ``pairs`` joined (module docstring): (the new tracks,
    {"pairs": asked, "joined": tracks made part of another, "refused_shared_frame": left
    apart})."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    parent: dict[int, int] = {}
    frames: dict[int, set] = {}

    def root(a: int) -> int:
        while parent.get(a, a) != a:
            parent[a] = parent.get(parent[a], parent[a])
            a = parent[a]
        return a

    def frames_of(a: int) -> set:
        if a not in frames:
            frames[a] = set(tracks.track(a)[0].tolist())
        return frames[a]

    joined = refused = 0
    for a, b in pairs.tolist():
        ra, rb = root(a), root(b)
        if ra == rb:
            continue
        fa, fb = frames_of(ra), frames_of(rb)
        if fa & fb:
            refused += 1
            continue
        keep, gone = (ra, rb) if ra < rb else (rb, ra)
        parent[gone] = keep
        frames[keep] = fa | fb
        joined += 1
    stats = {"pairs": int(len(pairs)), "joined": joined, "refused_shared_frame": refused}
    if not joined:
        return tracks, stats
    ids = np.array(tracks.track_id)
    uniq, inv = np.unique(ids, return_inverse=True)
    new = np.array([root(int(t)) for t in uniq], dtype=np.int64)
    return FeatureTracks(tracks.frame_t_ns, tracks.frame_idx, new[inv], tracks.uv), stats
