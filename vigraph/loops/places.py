"""Place recognition over the keyframes, offline (docs/loop_closure.md "Recognition").

1. Place keyframes: one every ``loops.every_s`` of the frames with tracked features.
2. Their descriptors: upright ORB (cv2.ORB.compute at the tracked features themselves, the
   keypoint angle left unset, so no orientation is assigned: a camera that does not roll about
   its axis between visits matches better without it, as VINS-Mono's BRIEF) - each descriptor
   belongs to a track, which is what lets a verified loop merge the tracks of two visits.
3. A vocabulary learnt from the recording itself: k-means over the descriptors' bits
   (cv2.kmeans on a sample), each centre rounded back to bits, a descriptor's word the centre
   nearest in Hamming distance. No vocabulary is downloaded.
4. Each place keyframe is a bag of words, tf-idf weighted (Sivic & Zisserman 2003; DBoW2's
   L2 score): v_w = (n_w / n) log(N / N_w), L2-normalised, so s(a, b) = v_a . v_b in [0, 1].
5. Offline every place may be compared with every earlier one: S = V V^T. A query q's score
   with an earlier place m, more than ``exclude_recent_s`` before it, is normalised by its score
   with its neighbour places (DBoW2's normalised score, s(q, m) / s(q, q-1): how alike two views
   of one spot are in this recording, here; the places before and after it within
   ``consistency_s``, offline both are known - without one the query has no scale and is not
   scored); the ``candidates`` best above ``min_score`` are kept when a neighbouring query has
   a candidate within ``consistency_s`` of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ORB's patch: keypoints closer than this to the border get no descriptor.
ORB_PATCH_PX = 31
# Descriptors sampled to learn the vocabulary (k-means on bits costs O(samples x words)).
VOCABULARY_SAMPLES = 10000
# Descriptors given their words per matrix product (a 20,000 x 500 float32 block: 40 MB).
WORDS_BLOCK = 20_000
K_MEANS_ITERATIONS = 10


@dataclass(frozen=True)
class Places:
    """Place keyframes: their frames (P,), and for each the tracks it holds (ids, raw uv,
    32-byte ORB descriptors)."""

    frames: np.ndarray
    track_ids: tuple
    uv: tuple
    descriptors: tuple

    def __len__(self) -> int:
        return len(self.frames)


def place_frames(t_ns: np.ndarray, counts: np.ndarray, every_s: float, min_features: int) -> np.ndarray:
    """Frames (indices into ``t_ns``) one every ``every_s`` among those with ``min_features``
    or more tracked features (``counts`` per frame)."""
    out, next_ns = [], None
    step = int(round(every_s * 1e9))
    for f in np.flatnonzero(np.asarray(counts) >= min_features):
        if next_ns is None or t_ns[f] >= next_ns:
            out.append(int(f))
            next_ns = int(t_ns[f]) + step
    return np.asarray(out, dtype=np.int64)


def describe(image_of, tracks, frames: np.ndarray) -> Places:
    """Upright ORB descriptors at each of ``frames``' tracked features (``image_of(f)``: the
    frame's grayscale image, or None when it has none: the place then holds nothing)."""
    import cv2
    orb = cv2.ORB_create(edgeThreshold=ORB_PATCH_PX, patchSize=ORB_PATCH_PX)
    kept, ids_out, uv_out, desc_out = [], [], [], []
    for f in frames:
        img = image_of(int(f))
        ids, uv = tracks.at_frame(int(f))
        if img is None or len(ids) == 0:
            continue
        kps = [cv2.KeyPoint(float(u), float(v), ORB_PATCH_PX, -1, 0, 0, i) for i, (u, v) in enumerate(uv)]
        kps, desc = orb.compute(img, kps)
        if desc is None or len(kps) == 0:
            continue
        sel = np.array([k.class_id for k in kps], dtype=np.int64)
        kept.append(int(f))
        ids_out.append(np.asarray(ids)[sel])
        uv_out.append(np.asarray(uv)[sel])
        desc_out.append(np.asarray(desc, dtype=np.uint8))
    return Places(np.asarray(kept, dtype=np.int64), tuple(ids_out), tuple(uv_out), tuple(desc_out))


def bits(desc: np.ndarray) -> np.ndarray:
    """(n, 256) float32 0/1 of (n, 32) uint8 descriptors."""
    return np.unpackbits(np.asarray(desc, np.uint8), axis=1).astype(np.float32)


class Vocabulary:
    """Words learnt by k-means on the recording's own descriptors, with their idf."""

    def __init__(self, centres_bits: np.ndarray):
        self.centres = np.asarray(centres_bits, np.float32)  # (K, 256) of 0/1
        self._norm = self.centres.sum(1)
        self.idf = np.ones(len(self.centres))

    @classmethod
    def learn(cls, descriptors: list, words: int, seed: int = 0) -> "Vocabulary":
        """k-means (k-means++ start, a fixed seed: the same recording gives the same words) on
        up to VOCABULARY_SAMPLES of ``descriptors`` (a list of (n, 32) arrays)."""
        import cv2
        allx = np.concatenate([d for d in descriptors if len(d)]) if descriptors else np.zeros((0, 32), np.uint8)
        if len(allx) == 0:
            return cls(np.zeros((1, 256), np.float32))
        rng = np.random.default_rng(seed)
        sample = allx[rng.choice(len(allx), min(len(allx), VOCABULARY_SAMPLES), replace=False)]
        k = int(min(words, len(sample)))
        cv2.setRNGSeed(seed)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, K_MEANS_ITERATIONS, 1e-3)
        _, _, centres = cv2.kmeans(bits(sample), k, None, crit, 1, cv2.KMEANS_PP_CENTERS)
        return cls((centres > 0.5).astype(np.float32))

    def words_of(self, desc: np.ndarray) -> np.ndarray:
        """The word (nearest centre in Hamming distance) of each descriptor."""
        out = np.zeros(len(desc), np.int64)
        for a in range(0, len(desc), WORDS_BLOCK):  # blocks: a (block, K) distance matrix at a time
            x = bits(desc[a:a + WORDS_BLOCK])
            # |x - c|_1 = |x| + |c| - 2 x.c for 0/1 vectors: one matrix product
            d = x.sum(1, keepdims=True) + self._norm[None, :] - 2.0 * (x @ self.centres.T)
            out[a:a + WORDS_BLOCK] = np.argmin(d, axis=1)
        return out

    def bags(self, descriptors: list) -> np.ndarray:
        """(P, K) tf-idf bags, L2-normalised (rows of zeros for places without descriptors);
        sets the idf from these places."""
        K = len(self.centres)
        counts = np.zeros((len(descriptors), K))
        sizes = [len(d) for d in descriptors]
        if sum(sizes):  # every place's words in one matrix product (one per place: 1.2 s of 341)
            words = self.words_of(np.concatenate([d for d in descriptors if len(d)]))
            np.add.at(counts, (np.repeat(np.arange(len(descriptors)), sizes), words), 1.0)
        n_docs = max(1, int((counts.sum(1) > 0).sum()))
        df = (counts > 0).sum(0)
        self.idf = np.log(n_docs / np.maximum(df, 1))
        tf = counts / np.maximum(counts.sum(1, keepdims=True), 1.0)
        v = tf * self.idf[None, :]
        return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


def candidates(bags: np.ndarray, t_s: np.ndarray, exclude_recent_s: float, min_score: float, per_query: int,
               consistency_s: float) -> list[tuple[int, int, float]]:
    """[(query place, matched place, normalised score)] by the module docstring's steps 5: the
    best ``per_query`` earlier places of each query above ``min_score``, kept when the query
    before or after has a candidate within ``consistency_s`` of the same place."""
    P = len(bags)
    if P < 2:
        return []
    S = bags @ bags.T
    near = [[s for s in (q - 1, q + 1) if 0 <= s < P and abs(t_s[s] - t_s[q]) <= consistency_s] for q in range(P)]
    raw = []  # per query: [(m, normalised score)]
    for q in range(P):
        older = np.flatnonzero(t_s <= t_s[q] - exclude_recent_s)
        ref = max((S[q, s] for s in near[q]), default=0.0)  # no neighbour close in time: no scale
        if len(older) == 0 or ref <= 0:
            raw.append([])
            continue
        ns = S[q, older] / ref
        best = older[np.argsort(-ns)[:per_query]]
        raw.append([(int(m), float(S[q, m] / ref)) for m in best if S[q, m] / ref >= min_score])
    out = []
    for q in range(P):
        for m, score in raw[q]:
            agree = any(abs(t_s[m2] - t_s[m]) <= consistency_s for s in near[q] for m2, _ in raw[s])
            if agree:
                out.append((q, m, score))
    return out
