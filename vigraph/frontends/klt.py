"""KLT feature tracker: camera images -> FeatureTracks (the cam0/tracks.csv contract).

Per frame:
1. optional CLAHE (exposure changes);
2. prediction of every feature from the gyro (rotation-only: the ray turned by R_C2_C1 from
   the integrated, bias-free gyro between the frames, re-projected with the camera model), which
   keeps tracks through fast rotation;
3. pyramidal Lucas-Kanade (cv2.calcOpticalFlowPyrLK, the prediction as the initial flow) and a
   forward-backward check (tracking back must land within ``fb_threshold_px``);
4. RANSAC (essential matrix from the points within 60 deg of the axis, every point judged by
   its rays' angles to their epipolar planes, threshold ``ransac_threshold_px`` over the focal
   length) removes tracks inconsistent with a rigid motion;
5. track lifetime: a track longer than ``max_track_length`` frames ends (a new id starts there);
6. detection (Shi-Tomasi, cv2.goodFeaturesToTrack) in the cells of a grid that hold fewer
   than their share of ``max_features``, away (``min_distance_px``) from existing tracks, on
   each cell's own pixels (one image's worth of work per frame), the corners reaching
   ``quality_level`` of the image's best.
Track ids are never reused. Missing images are skipped (the frame gets no observations and
tracking resumes from the last image); a corrupt or wrong-size image is skipped the same way and
counted (decided: one bad image should not stop a long sequence; the counts are reported).
"""

from __future__ import annotations

import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np

from ..camera import REFERENCE_WIDTH_PX, in_image, project, unproject
from ..config import KltConfig
from ..errors import DatasetError, VigraphWarning
from ..inertial import gyro_rotation
from ..memory import rss_mb
from ..types import CameraModel, FeatureTracks, ImuSamples

# Unreadable images are named one by one up to this many.
MAX_BAD_IMAGE_WARNINGS = 5
# Images decoded ahead of the tracker (track_dataset).
PREFETCH_FRAMES = 3


@dataclass
class KltStats:
    """What the tracker did: frames seen and skipped (missing, unreadable images), tracks kept
    and lost at each check (Lucas-Kanade, forward-backward, RANSAC), per-frame RANSAC inlier
    ratios, features per frame and milliseconds per frame; the process's resident memory [MB]
    every 1% of the frames and at the last (``rss_mb_by_frame``: [frame, MB] pairs), so a long
    image sequence shows that its images' share stays flat."""

    frames: int = 0
    frames_skipped: int = 0
    missing_images: int = 0
    bad_images: int = 0
    tracked: int = 0
    lost_lk: int = 0
    lost_fb: int = 0
    lost_ransac: int = 0
    ransac_inlier_ratios: list = field(default_factory=list)
    features_per_frame: list = field(default_factory=list)
    ms_per_frame: list = field(default_factory=list)
    rss_mb_by_frame: list = field(default_factory=list)


class _PointGrid:
    """Points in a hash grid of cell size d: is a point within d of any? (minimum distance)."""

    def __init__(self, pts: np.ndarray, d: float):
        self.d2 = d * d
        self.d = max(d, 1e-6)
        self.cells: dict = {}
        for p in pts:
            self.add((float(p[0]), float(p[1])))

    def add(self, p) -> None:
        """Insert a point (x, y)."""
        self.cells.setdefault((int(p[0] // self.d), int(p[1] // self.d)), []).append(p)

    def near(self, p) -> bool:
        """True if a point closer than d is stored."""
        cx, cy = int(p[0] // self.d), int(p[1] // self.d)
        for i in (cx - 1, cx, cx + 1):
            for j in (cy - 1, cy, cy + 1):
                for q in self.cells.get((i, j), ()):
                    if (q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2 < self.d2:
                        return True
        return False


class KltTracker:
    """The tracker's state between frames (the module docstring lists its steps). ``camera``:
    cam0's model (pixels are raw, distorted); ``cfg``: KltConfig; ``imu``: readings for the
    gyro prediction (optional). Feed frames in time order to :meth:`step`."""

    def __init__(self, camera: CameraModel, cfg: KltConfig | None = None, imu: ImuSamples | None = None):
        import cv2
        self.cv2 = cv2
        self.cam = camera
        self.cfg = cfg or KltConfig()
        self.imu = imu
        self.stats = KltStats()
        self._clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)) if self.cfg.clahe else None
        self._prev = None       # previous image
        self._rays = np.zeros((0, 3))  # the unit rays of _pts (each unprojected once)
        self._prev_t = None
        self._ids = np.zeros(0, np.int64)
        self._pts = np.zeros((0, 2), np.float32)
        self._age = np.zeros(0, int)
        self._next_id = 0
        self._after_detect = self.cfg.max_features  # tracks right after the last detection
        # the configuration's pixel sizes are for a 752-pixel-wide image: they scale with it
        self.scale = max(camera.width, camera.height) / REFERENCE_WIDTH_PX
        odd = int(round(self.cfg.win_size * self.scale)) | 1
        self.win = (odd, odd)
        # enough pyramid levels that the coarsest sees ~win/2 of the fastest expected motion
        self.levels = self.cfg.pyramid_levels + int(np.ceil(np.log2(max(self.scale, 1.0))))

    def _prepare(self, img: np.ndarray) -> np.ndarray:
        return self._clahe.apply(img) if self._clahe is not None else img

    def _predict(self, t0: int, t1: int, pts: np.ndarray, rays: np.ndarray) -> np.ndarray:
        """Where the points ``pts`` (their unit ``rays``) of frame t0 are at t1 after the gyro's
        rotation between them (the points themselves without it)."""
        if not (self.cfg.gyro_prediction and self.imu is not None and len(pts)):
            return pts.copy()
        if t0 < self.imu.t_ns[0] or t1 > self.imu.t_ns[-1]:
            return pts.copy()
        R_B = gyro_rotation(self.imu, t0, t1)
        R_BC = self.cam.T_B_C[:3, :3]
        R_C1_C0 = R_BC.T @ R_B.T @ R_BC  # maps rays of the old camera into the new one
        rays = rays @ R_C1_C0.T
        pred = project(self.cam, rays)
        ok = in_image(self.cam, pred) & np.all(np.isfinite(pred), axis=1)
        out = pts.astype(float).copy()
        out[ok] = pred[ok]
        return out.astype(np.float32)

    def _ransac(self, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
        """Inliers of a rigid motion between the two frames (the points' unit rays b0 in the
        first, b1 in the second). The essential matrix is found by
        RANSAC (cv2.findEssentialMat) on the normalised coordinates of the points within 60 deg
        of the optical axis (where the normalised plane is a fair metric), then every point is
        judged by the angle between its rays and their epipolar planes, ``ransac_threshold_px``
        over the focal length: rays far off the axis (a fisheye's rim) are judged on the
        sphere, not on a plane that stretches them without bound."""
        cv2 = self.cv2
        if len(b0) < 8:
            return np.ones(len(b0), bool)
        f = 0.5 * (self.cam.fx + self.cam.fy)
        thr = self.cfg.ransac_threshold_px * self.scale / f
        # nearly no motion: every point is an inlier of a pure rotation; skip the E estimate
        if np.median(np.linalg.norm(b1 - b0, axis=1)) * f < 0.5:
            return np.ones(len(b0), bool)
        core = (b0[:, 2] > 0.5) & (b1[:, 2] > 0.5)
        if core.sum() < 8:
            return np.ones(len(b0), bool)
        E, _ = cv2.findEssentialMat(b0[core, :2] / b0[core, 2:], b1[core, :2] / b1[core, 2:], focal=1.0,
                                    pp=(0.0, 0.0), method=cv2.RANSAC, prob=0.999, threshold=thr)
        if E is None or E.shape[0] < 3:
            return np.ones(len(b0), bool)
        E = E[:3]
        n1 = b0 @ E.T      # the epipolar plane of b0 in frame 1 (its normal)
        n0 = b1 @ E        # and of b1 in frame 0
        with np.errstate(invalid="ignore", divide="ignore"):
            err = np.maximum(np.abs(np.sum(b1 * n1, 1)) / np.linalg.norm(n1, axis=1),
                             np.abs(np.sum(b0 * n0, 1)) / np.linalg.norm(n0, axis=1))
        return np.nan_to_num(err, nan=np.inf) < thr

    def _detect(self, img: np.ndarray, n_wanted: int) -> np.ndarray:
        """New corners (k, 2) where the grid's cells hold fewer than their share, from one
        Shi-Tomasi response map of the (slightly smoothed) image: local maxima reaching
        ``quality_level`` of the image's best, the strongest first in each cell, at least
        ``min_distance_px`` from every track and from each other."""
        cv2 = self.cv2
        cfg = self.cfg
        h, w = img.shape
        sc = self.scale
        # the response on the pyramid level nearest a 752-pixel image (a larger image costs
        # no more), smoothed: JPEG blocks and sensor noise make "corners" that hold for a frame
        level = max(0, int(round(np.log2(sc))))
        small = img
        for _ in range(level):
            small = cv2.pyrDown(small)
        small = cv2.GaussianBlur(small, (0, 0), 1.0)
        resp = cv2.cornerMinEigenVal(small, 7, 3)
        peak = resp == cv2.dilate(resp, np.ones((3, 3), np.uint8))
        floor = cfg.quality_level * float(resp.max())
        b = max(1, int(round(cfg.border_px * sc / (1 << level))))
        peak[:b], peak[-b:], peak[:, :b], peak[:, -b:] = False, False, False, False
        ys, xs = np.nonzero(peak & (resp > floor))
        if len(xs) == 0:
            return np.zeros((0, 2), np.float32)
        strength = resp[ys, xs]
        if len(xs) > 30 * n_wanted:  # the strongest are enough to fill the cells
            top = np.argpartition(-strength, 30 * n_wanted)[:30 * n_wanted]
            ys, xs, strength = ys[top], xs[top], strength[top]
        f = float(1 << level)  # back to full-resolution pixel coordinates
        xs, ys = (xs + 0.5) * f - 0.5, (ys + 0.5) * f - 0.5
        min_d = cfg.min_distance_px * sc
        taken = [p for p in self._pts]  # existing tracks keep their neighbourhood
        per_cell = max(1, int(np.ceil(cfg.max_features / (cfg.grid_rows * cfg.grid_cols))))
        cell = (np.minimum((ys * cfg.grid_rows // h).astype(int), cfg.grid_rows - 1) * cfg.grid_cols
                + np.minimum((xs * cfg.grid_cols // w).astype(int), cfg.grid_cols - 1))
        counts = np.zeros(cfg.grid_rows * cfg.grid_cols, int)
        if len(self._pts):
            r = np.clip((self._pts[:, 1] * cfg.grid_rows / h).astype(int), 0, cfg.grid_rows - 1)
            c = np.clip((self._pts[:, 0] * cfg.grid_cols / w).astype(int), 0, cfg.grid_cols - 1)
            np.add.at(counts, r * cfg.grid_cols + c, 1)
        grid = _PointGrid(np.asarray(taken, float).reshape(-1, 2), min_d)
        new = []
        for k in np.argsort(-strength):
            ci = cell[k]
            if counts[ci] >= per_cell:
                continue
            p = (float(xs[k]), float(ys[k]))
            if grid.near(p):
                continue
            grid.add(p)
            counts[ci] += 1
            new.append(p)
            if len(new) >= n_wanted:
                break
        if not new:
            return np.zeros((0, 2), np.float32)
        # sub-pixel corner positions on the image LK will track
        pts = np.array(new, np.float32).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03)
        half = max(2, int(round(2 * sc)))
        out = cv2.cornerSubPix(img, pts.copy(), (half, half), (-1, -1), crit).reshape(-1, 2)
        moved = np.linalg.norm(out - pts.reshape(-1, 2), axis=1) > half  # a refinement that ran off
        out[moved] = pts.reshape(-1, 2)[moved]
        return out

    def step(self, t_ns: int, img: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Process one frame; returns (track ids, raw pixels) observed in it."""
        cv2 = self.cv2
        cfg = self.cfg
        started = time.perf_counter()
        self.stats.frames += 1
        if img is None:
            self.stats.frames_skipped += 1
            return np.zeros(0, np.int64), np.zeros((0, 2))
        img = self._prepare(img)
        if self._prev is not None and len(self._pts):
            pred = self._predict(self._prev_t, t_ns, self._pts, self._rays)
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
            lk = dict(winSize=self.win, maxLevel=self.levels, criteria=crit)
            # the backward pass starts at the forward result: no coarse pyramid levels needed
            lk_back = dict(winSize=self.win, maxLevel=1, criteria=crit)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev, img, self._pts.reshape(-1, 1, 2),
                                                 pred.reshape(-1, 1, 2).copy(),
                                                 flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
            p1 = p1.reshape(-1, 2)
            ok = st.ravel().astype(bool) & in_image(self.cam, p1, cfg.border_px * self.scale / 2)
            self.stats.lost_lk += int((~ok).sum())
            back, st2, _ = cv2.calcOpticalFlowPyrLK(img, self._prev, p1.reshape(-1, 1, 2),
                                                    self._pts.reshape(-1, 1, 2).copy(),
                                                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk_back)
            fb = np.linalg.norm(back.reshape(-1, 2) - self._pts, axis=1)
            # sized for the image and for the track's own motion (blur grows with it)
            fb_max = cfg.fb_threshold_px * self.scale + cfg.fb_motion_ratio * np.linalg.norm(p1 - self._pts, axis=1)
            fb_ok = st2.ravel().astype(bool) & (fb < fb_max)
            self.stats.lost_fb += int((ok & ~fb_ok).sum())
            ok &= fb_ok
            inl = np.zeros(len(ok), bool)
            rays = np.zeros((len(ok), 3))
            if ok.any():
                rays[ok] = unproject(self.cam, p1[ok].astype(float))
                inl[np.flatnonzero(ok)] = self._ransac(self._rays[ok], rays[ok])
                self.stats.ransac_inlier_ratios.append(float(inl.sum() / max(ok.sum(), 1)))
            self.stats.lost_ransac += int((ok & ~inl).sum())
            ok = inl & (self._age + 1 < cfg.max_track_length)
            self._ids, self._pts, self._age = self._ids[ok], p1[ok].astype(np.float32), self._age[ok] + 1
            self._rays = rays[ok]
            self.stats.tracked += int(ok.sum())
        # detect when enough tracks were lost since the last detection filled what the image had
        if len(self._pts) < cfg.detect_below * min(cfg.max_features, self._after_detect) or not len(self._pts):
            new = self._detect(img, cfg.max_features - len(self._pts))
            if len(new):
                ids = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
                self._next_id += len(new)
                self._ids = np.concatenate([self._ids, ids])
                self._pts = np.vstack([self._pts, new]).astype(np.float32)
                self._age = np.concatenate([self._age, np.zeros(len(new), int)])
                self._rays = np.vstack([self._rays, unproject(self.cam, self._pts[-len(new):].astype(float))])
            self._after_detect = len(self._pts)
        self._prev, self._prev_t = img, t_ns
        self.stats.features_per_frame.append(len(self._ids))
        self.stats.ms_per_frame.append((time.perf_counter() - started) * 1e3)
        return self._ids.copy(), self._pts.astype(float).copy()


def track_dataset(ds, cfg: KltConfig | None = None, progress: bool = False) -> tuple[FeatureTracks, KltStats]:
    """Track every frame of a loaded Dataset (vigraph.io.euroc.Dataset) with its images."""
    if not ds.has_images:
        raise DatasetError("no images to track (cam0/data/ is missing or empty)", ds.root)
    tr = KltTracker(ds.camera, cfg, ds.imu)
    frames = range(len(ds.frame_t_ns))
    if progress:
        from ..progress import bar
        frames = bar(frames, desc="tracking")
    fi, tid, uv = [], [], []
    for f, ids, pts in each_frame(ds, tr, frames):
        fi.append(np.full(len(ids), f))
        tid.append(ids)
        uv.append(pts)
    tracks = FeatureTracks(ds.frame_t_ns, np.concatenate(fi), np.concatenate(tid), np.vstack(uv))
    return tracks, tr.stats


def each_frame(ds, tr: KltTracker, frames: Iterable[int]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """(frame, track ids, uv) of each of ``frames`` (in order: all of the dataset's, as
    track_dataset) through the tracker ``tr``, whose stats count them."""
    # the next frames' images read and decoded by one worker thread while this one tracks
    # (OpenCV's decoder and tracker release the GIL: 2.8 s of decoding under 6.4 s of tracking
    # on the real hand-held slice); one worker keeps a bag reader to one thread, in order
    pool = ThreadPoolExecutor(max_workers=1)
    ahead: dict[int, object] = {}

    def prefetch(g: int) -> None:
        if g < len(ds.frame_t_ns) and g not in ahead and ds.has_image(g):
            ahead[g] = pool.submit(ds.image, g)

    n = len(ds.frame_t_ns)
    every = max(1, n // 100)
    try:
        for f in frames:
            for g in range(f, f + PREFETCH_FRAMES + 1):
                prefetch(g)
            ids, pts = _track_frame(tr, ds, f, ahead.pop(f, None))
            if f % every == 0 or f == n - 1:
                tr.stats.rss_mb_by_frame.append([f, round(rss_mb(), 1)])
            yield f, ids, pts
    finally:
        for fut in ahead.values():
            fut.cancel()
        pool.shutdown(wait=True)


def _track_frame(tr: "KltTracker", ds, f: int, image_future) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``f`` through the tracker: its image from ``image_future`` (None: no image)."""
    img = None
    if image_future is None:
        tr.stats.missing_images += 1
    else:
        try:
            img = image_future.result()
        except DatasetError as e:  # each one named (the first few), the frame skipped
            tr.stats.bad_images += 1
            if tr.stats.bad_images <= MAX_BAD_IMAGE_WARNINGS:
                more = " (further ones are counted in the run's summary)" \
                    if tr.stats.bad_images == MAX_BAD_IMAGE_WARNINGS else ""
                warnings.warn(f"{e}; frame {f} is skipped{more}", VigraphWarning, stacklevel=2)
    return tr.step(int(ds.frame_t_ns[f]), img)


def draw_tracks(img: np.ndarray, tracks: FeatureTracks, frame: int, trail: int = 10) -> np.ndarray:
    """A BGR image with each track's last ``trail`` positions drawn (colour by track id)."""
    import cv2
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    ids, uv = tracks.at_frame(frame)
    for tid, p in zip(ids.tolist(), uv):
        f, pts = tracks.track(tid)
        pts = pts[(f <= frame) & (f > frame - trail)]
        color = tuple(int(c) for c in np.random.default_rng(tid).integers(64, 256, 3))
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(out, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), color, 1, cv2.LINE_AA)
        cv2.circle(out, tuple(np.round(p).astype(int)), 3, color, 1, cv2.LINE_AA)
    cv2.putText(out, f"frame {frame}: {len(ids)} tracks", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 255, 255), 1, cv2.LINE_AA)
    return out
