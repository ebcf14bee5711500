"""Loop closure, offline: revisits recognised, landmarks re-identified (issue 43;
docs/loop_closure.md).

After the back-end's run (the odometry: no loops), on its estimate:
1. place recognition over the keyframes (places.py): upright ORB at the tracked features, a
   vocabulary learnt from the recording, tf-idf bags, every place scored against every earlier
   one, candidates kept when neighbouring places agree;
2. geometric verification (verify.py): descriptor matches, fundamental-matrix RANSAC, PnP RANSAC
   against the match's landmarks in the estimate, a drift gate; the loop's relative pose
   T_match_query with its covariance;
3. pairwise consistency (consistency.py, after PCM): loops of neighbouring queries must agree
   through the odometry; the greedy largest consistent set is kept;
4. the accepted loops' inlier tracks merged (merge.py): one id for one point across the visits.

The back-ends that take the merged tracks solve again on them (pipeline.close_loops); every run
with loops writes loops.csv and summary.json ``loops``. Nothing here imports gtsam.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..types import FeatureTracks, Trajectory
from .consistency import inconsistent
from .merge import merged
from .places import Vocabulary, candidates, describe, place_frames
from .verify import Loop, Poses, verify


@dataclass
class LoopSearch:
    """What :func:`find_loops` found: every verified candidate (accepted or not), the place
    keyframes' count, the tracks with the accepted loops' landmarks merged, the merge's counts
    and the wall time of each step [s]."""

    loops: list = field(default_factory=list)
    places: int = 0
    candidates: int = 0
    tracks: FeatureTracks | None = None
    merge: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    why_none: str = ""
    applied: str = ""  # how the run used them (pipeline.close_loops)
    pose_graph: dict = field(default_factory=dict)  # its errors and iterations, when one was solved

    @property
    def accepted(self) -> list:
        """The accepted loops."""
        return [lp for lp in self.loops if lp.accepted]

    def summary(self) -> dict:
        """summary.json ``loops``."""
        rejected = Counter(_reason_kind(lp.reason) for lp in self.loops if not lp.accepted)
        return {"places": self.places, "candidates": self.candidates, "verified": len(self.loops),
                "accepted": len(self.accepted), "rejected": dict(rejected),
                "landmarks_merged": self.merge.get("joined", 0),
                "merges_refused_shared_frame": self.merge.get("refused_shared_frame", 0),
                **({"none_because": self.why_none} if self.why_none else {}),
                **({"pose_graph": self.pose_graph} if self.pose_graph else {}),
                "applied": self.applied,
                "wall_time_s": self.timings}


def _reason_kind(reason: str) -> str:
    """A rejection's step: its reason before the colon ('PnP inliers: 12' -> 'PnP inliers')."""
    return reason.split(":", 1)[0]


def find_loops(image_of, tracks: FeatureTracks, camera, trajectory: Trajectory, cfg, merge: bool = True) -> LoopSearch:
    """Loops of the recording (module docstring) on ``trajectory`` (a row per frame of
    ``tracks``, on the tracks' clock); ``image_of(f)`` gives frame f's grayscale image or None;
    ``cfg`` the ``loops`` config section; ``merge``: step 4 (only a back-end that solves again on
    merged tracks needs it: 0.7 s of the 3-minute circle's 5 s of loops)."""
    out = LoopSearch(tracks=tracks)
    t = time.perf_counter()
    poses = Poses(tracks.frame_t_ns, trajectory, camera.T_B_C)
    counts = tracks.features_per_frame()
    counts = np.where(poses.row >= 0, counts, 0)
    frames = place_frames(tracks.frame_t_ns, counts, cfg.every_s, cfg.min_inliers)
    places = describe(image_of, tracks, frames)
    out.places = len(places)
    out.timings["describe_s"] = time.perf_counter() - t
    if len(places) < 2:
        out.why_none = "no images" if len(frames) and not len(places) else "fewer than 2 places"
        return out
    t = time.perf_counter()
    vocab = Vocabulary.learn(list(places.descriptors), cfg.vocabulary_words)
    bags = vocab.bags(list(places.descriptors))
    t_s = (tracks.frame_t_ns[places.frames] - tracks.frame_t_ns[0]) * 1e-9
    cands = candidates(bags, t_s, cfg.exclude_recent_s, cfg.min_score, cfg.candidates_per_query, cfg.consistency_s)
    cands += injected(cands, t_s, cfg)
    out.candidates = len(cands)
    out.timings["recognise_s"] = time.perf_counter() - t
    t = time.perf_counter()
    out.loops = [verify(q, m, s, places, tracks, poses, camera, cfg) for q, m, s in cands]
    out.timings["verify_s"] = time.perf_counter() - t
    t = time.perf_counter()
    accepted = out.accepted
    for k, why in inconsistent(accepted, poses, tracks.frame_t_ns, cfg).items():
        accepted[k].accepted, accepted[k].reason = False, why
    out.timings["consistency_s"] = time.perf_counter() - t
    if merge:
        t = time.perf_counter()
        pairs = [lp.pairs for lp in out.accepted]
        out.tracks, out.merge = merged(tracks, np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64))
        out.timings["merge_s"] = time.perf_counter() - t
    return out


def injected(cands: list, t_s: np.ndarray, cfg) -> list:
    """``loops.inject_wrong`` x len(cands) wrong candidates (robustness tests): a candidate's
    query with a random place at least ``exclude_recent_s`` before it (seed 0). On a sequence
    that revisits, one may by chance be a true revisit: the benchmark scores every accepted
    loop against the ground truth."""
    n = int(round(cfg.inject_wrong * len(cands)))
    if n == 0:
        return []
    rng = np.random.default_rng(0)
    out = []
    for i in rng.choice(len(cands), n, replace=n > len(cands)):
        q = cands[i][0]
        older = np.flatnonzero(t_s <= t_s[q] - cfg.exclude_recent_s)
        out.append((q, int(rng.choice(older)), 0.0))
    return out


__all__ = ["Loop", "LoopSearch", "find_loops", "injected"]
