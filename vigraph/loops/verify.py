"""Geometric verification of a place candidate (docs/loop_closure.md "Verification").

For a query place q and its candidate m (places.py):
1. Descriptors matched (Hamming, nearest neighbour, Lowe's ratio ``loops.ratio``).
2. The matches' undistorted pixels through a fundamental-matrix RANSAC (cv2.findFundamentalMat,
   ``loops.ransac_px``): matches no epipolar geometry explains are dropped.
3. m's tracks triangulated in the current estimate (the back-end's trajectory, row per frame):
   each track's rays from the frames within TRIANGULATION_WINDOW_S of m, the point nearest all of them (midpoint
   least squares: p = (sum_i P_i)^-1 sum_i P_i c_i, P_i = I - d_i d_i^T for ray d_i from centre
   c_i), kept with ``MIN_PARALLAX_DEG`` between its rays, in front of every camera and within
   ``loops.ransac_px`` of every observation.
4. PnP RANSAC (cv2.solvePnPRansac, refined by Levenberg-Marquardt on its inliers) of q's
   normalised image points against those world points: the query camera's pose T_W_Cq in the
   match's frame of the estimate. At least ``loops.min_inliers`` inliers.
5. The loop's relative pose, the query's body in the match's body frame,
   T_match_query = T_W_Bm^-1 T_W_Cq T_C_B, with its covariance sigma^2 (J^T J)^-1 from the
   inliers' reprojection Jacobian (J: d residual / d xi for T_W_Cq Exp(xi), xi = [rotation,
   translation] in the camera frame; sigma the inliers' RMS, at least the pixel floor) moved
   into the query's body frame by the adjoint of T_B_C. It leaves out the match's own pose and
   landmark uncertainty (both relative to the match's frame, where they are small).
6. A pose determined well enough: its rotation and translation sigmas (the root of the
   covariance's trace over each) within ``loops.max_rotation_sigma_deg`` and
   ``loops.max_translation_sigma_m``.
7. A drift gate: the pose the loop implies for the query may differ from the estimate's by at
   most ``loops.max_drift_pct`` of the path between the two visits (plus ``DRIFT_FLOOR_M``) in
   position and ``loops.max_drift_deg_per_m`` of it (plus ``DRIFT_FLOOR_DEG``) in rotation:
   odometry does not drift more (a visual-inertial estimate's roll and pitch are held by
   gravity, its yaw drifts by hundredths of a degree per metre), and an aliased place (the same
   texture elsewhere, a symmetric room's other wall) implies a jump of metres or a turn of tens
   of degrees (on a square room rendered with one texture: 90 deg, 4.2 m - within 5% of a
   path of 90 m).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import undistort_points
from ..geometry import adjoint, se3, se3_inverse, skew, so3_log

# Rays of a landmark must span this angle [deg] to triangulate it.
MIN_PARALLAX_DEG = 1.0
# Observations of a track used to triangulate it (evenly spaced over the track).
MAX_RAYS = 12
# The rays of a loop's landmarks: within this [s] of the matched frame, so that the points are
# in the frame of the estimate at that keyframe (T_match_query is relative to its pose; the
# odometry's drift along a 10 s track turned two loops' relative poses by 0.55 deg on the
# 3-minute circle).
TRIANGULATION_WINDOW_S = 1.0
# The pixel floor of the reprojection sigma of a loop's covariance [px].
SIGMA_FLOOR_PX = 0.3
# The drift gate's floors [m, deg] (the estimate's own noise, a short path between visits).
DRIFT_FLOOR_M = 0.1
DRIFT_FLOOR_DEG = 1.0
# At least this many descriptor matches before any geometry.
MIN_MATCHES = 12


@dataclass
class Loop:
    """One verified (or refused) candidate: the query and matched frames, the inliers, whether
    accepted and why not, T_match_query (4x4) and its 6x6 covariance ([rotation, translation],
    right perturbation), the implied correction [m] and [deg], and the matched (query track, match track)
    pairs among the inliers."""

    query: int
    match: int
    score: float
    inliers: int = 0
    accepted: bool = False
    reason: str = ""
    T_match_query: np.ndarray | None = None
    cov: np.ndarray | None = None
    correction_m: float = float("nan")
    correction_deg: float = float("nan")
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))


def frame_rows(frame_t_ns: np.ndarray, row_t_ns: np.ndarray) -> np.ndarray:
    """The trajectory row of each track frame (-1: none): the row nearest the frame's time,
    within half the frames' median spacing. Not the row at the same time: a back-end that
    estimates the clock offset online writes each row at its frame's capture time on the IMU
    clock (the MSCKF: frame time + td; on the real hand-held slice td went to -23 ms and 396
    of 400 frames found no row at their time, so no place)."""
    f = np.asarray(frame_t_ns, np.int64)
    r = np.asarray(row_t_ns, np.int64)
    if not len(r) or not len(f):
        return np.full(len(f), -1)
    tol = 0.5 * float(np.median(np.diff(f))) if len(f) > 1 else 0.0
    hi = np.clip(np.searchsorted(r, f), 1, len(r) - 1) if len(r) > 1 else np.zeros(len(f), int)
    lo = np.maximum(hi - 1, 0)
    near = np.where(np.abs(r[lo] - f) <= np.abs(r[hi] - f), lo, hi)
    ok = np.abs(r[near] - f) <= tol
    # one row for one frame: a second frame nearest the same row gets none
    rows = np.where(ok, near, -1)
    taken = rows >= 0
    dup = np.zeros(len(f), bool)
    dup[1:] = taken[1:] & (rows[1:] == rows[:-1])
    return np.where(dup, -1, rows)


class Poses:
    """The estimate's body poses by frame index (rows of a Trajectory at the tracks' frame times)."""

    def __init__(self, frame_t_ns: np.ndarray, traj, T_B_C: np.ndarray):
        self.row = frame_rows(frame_t_ns, traj.t_ns)
        self.R, self.p = traj.R_W_B, traj.p_W
        self.T_B_C = np.asarray(T_B_C, float)
        path = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(traj.p_W, axis=0), axis=1))]
        self.path = path
        self._landmarks: dict = {}  # frame -> {track id: point or None}

    def landmarks(self, track_ids, frame: int, make) -> None:
        """The landmarks of ``track_ids`` near ``frame`` in this estimate, those not yet made
        made by ``make(ids)`` ({id: point or None}) once (a place matched by several queries
        triangulates its tracks once)."""
        made = self._landmarks.setdefault(frame, {})
        todo = sorted({int(i) for i in track_ids} - made.keys())
        if todo:
            made.update(make(todo))

    def landmark_of(self, track_id: int, frame: int):
        """A landmark made by :meth:`landmarks` (None: not triangulated)."""
        return self._landmarks.get(frame, {}).get(int(track_id))

    def has(self, f: int) -> bool:
        """Whether frame f has an estimate."""
        return self.row[f] >= 0

    def T_W_B(self, f: int) -> np.ndarray:
        """Frame f's body pose (4x4)."""
        r = self.row[f]
        return se3(self.R[r], self.p[r])

    def T_W_C(self, f: int) -> np.ndarray:
        """Frame f's camera pose (4x4)."""
        return self.T_W_B(f) @ self.T_B_C

    def camera_poses(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_W_C (n, 3, 3), p_W_C (n, 3)) of frames that have an estimate."""
        r = self.row[frames]
        R = self.R[r]
        return R @ self.T_B_C[:3, :3], self.p[r] + R @ self.T_B_C[:3, 3]

    def path_between(self, f0: int, f1: int) -> float:
        """The estimate's path length [m] between frames f0 and f1."""
        return float(abs(self.path[self.row[f1]] - self.path[self.row[f0]]))


def match_descriptors(dq: np.ndarray, dm: np.ndarray, ratio: float) -> np.ndarray:
    """(k, 2) index pairs (query, match) passing the ratio test."""
    import cv2
    if len(dq) < 2 or len(dm) < 2:
        return np.zeros((0, 2), np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dq, dm, k=2)
    pairs = [(a.queryIdx, a.trainIdx) for a, *b in knn if b and a.distance < ratio * b[0].distance]
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def triangulate(tracks, poses: Poses, camera, track_id: int, tol: float, near: int | None = None) -> np.ndarray | None:
    """Track ``track_id``'s world point from its rays in the estimate (module docstring, step
    3), or None; ``tol`` the reprojection bound in normalised units; ``near``: only the rays
    within TRIANGULATION_WINDOW_S of that frame."""
    return triangulate_tracks(tracks, poses, camera, [track_id], tol, near)[int(track_id)]


def triangulate_tracks(tracks, poses: Poses, camera, track_ids, tol: float, near: int | None = None) -> dict:
    """:func:`triangulate` of every track in ``track_ids`` at once ({id: point or None}): the
    rays of all of them undistorted in one call and the midpoint solved as (T, 3, 3) systems
    (one Python pass per track cost 14 ms per candidate on the 3-minute circle, 80% of the
    verification)."""
    ids = [int(i) for i in track_ids]
    out: dict = {i: None for i in ids}
    t = tracks.frame_t_ns
    sel_f, sel_uv, owner = [], [], []
    for k, tid in enumerate(ids):
        frames, uv = tracks.track(tid)
        have = poses.row[frames] >= 0
        if near is not None:
            have &= np.abs(t[frames] - t[near]) <= TRIANGULATION_WINDOW_S * 1e9
        frames, uv = frames[have], uv[have]
        if len(frames) < 2:
            continue
        pick = np.unique(np.linspace(0, len(frames) - 1, min(MAX_RAYS, len(frames))).round().astype(int))
        sel_f.append(frames[pick])
        sel_uv.append(uv[pick])
        owner.append(np.full(len(pick), k))
    if not sel_f:
        return out
    frames, uv, owner = np.concatenate(sel_f), np.concatenate(sel_uv), np.concatenate(owner)
    xy = undistort_points(camera, uv)
    R_WC, p_WC = poses.camera_poses(frames)
    rays = np.c_[xy, np.ones(len(xy))]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    d = np.einsum("nij,nj->ni", R_WC, rays)
    # per track: padded (T, MAX_RAYS) slots for the parallax and reprojection checks
    tracks_k, first, count = np.unique(owner, return_index=True, return_counts=True)
    slot = np.arange(len(owner)) - np.repeat(first, count)
    T = len(tracks_k)
    D = np.zeros((T, MAX_RAYS, 3))
    D[np.repeat(np.arange(T), count), slot] = d
    mask = np.zeros((T, MAX_RAYS), bool)
    mask[np.repeat(np.arange(T), count), slot] = True
    cosang = np.einsum("tik,tjk->tij", D, D)
    cosang = np.where(mask[:, :, None] & mask[:, None, :], cosang, 1.0)
    parallax_ok = np.degrees(np.arccos(np.clip(cosang.min(axis=(1, 2)), -1.0, 1.0))) >= MIN_PARALLAX_DEG
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.add.reduceat(P, first, axis=0)
    b = np.add.reduceat(np.einsum("nij,nj->ni", P, p_WC), first, axis=0)
    finite = np.add.reduceat(np.isfinite(xy).all(axis=1).astype(int), first) == count
    solvable = np.abs(np.linalg.det(A)) > 1e-12
    X = np.full((T, 3), np.nan)
    good = parallax_ok & finite & solvable
    if good.any():
        X[good] = np.linalg.solve(A[good], b[good][:, :, None])[:, :, 0]
    q = np.einsum("nji,nj->ni", R_WC, X[np.repeat(np.arange(T), count)] - p_WC)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(q[:, :2] / q[:, 2:3] - xy, axis=1)
        bad = ~(q[:, 2] > 0) | ~(err <= tol)
    good &= np.add.reduceat(bad.astype(int), first) == 0
    for j in np.flatnonzero(good):
        out[ids[int(tracks_k[j])]] = X[j]
    return out


def _residuals(T_C_W: np.ndarray, P_W: np.ndarray, xy: np.ndarray) -> np.ndarray:
    q = P_W @ T_C_W[:3, :3].T + T_C_W[:3, 3]
    return (q[:, :2] / q[:, 2:3] - xy).reshape(-1)


def pose_covariance(T_W_C: np.ndarray, P_W: np.ndarray, xy: np.ndarray, sigma: float) -> np.ndarray:
    """sigma^2 (J^T J)^-1 of T_W_C Exp(xi), xi = [rotation, translation] in the camera frame
    (central differences)."""
    from ..geometry import so3_exp
    J = np.zeros((2 * len(P_W), 6))
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        out = []
        for s in (1.0, -1.0):
            D = se3(so3_exp(s * e[:3]), s * e[3:])
            out.append(_residuals(se3_inverse(T_W_C @ D), P_W, xy))
        J[:, k] = (out[0] - out[1]) / (2 * h)
    return sigma ** 2 * np.linalg.pinv(J.T @ J)


def verify(q_place: int, m_place: int, score: float, places, tracks, poses: Poses, camera, cfg) -> Loop:
    """The module docstring's steps for query place ``q_place`` and its candidate ``m_place``."""
    import cv2
    fq, fm = int(places.frames[q_place]), int(places.frames[m_place])
    loop = Loop(fq, fm, score)
    if not (poses.has(fq) and poses.has(fm)):
        loop.reason = "not estimated"
        return loop
    f_px = float(camera.fx)
    m = match_descriptors(places.descriptors[q_place], places.descriptors[m_place], cfg.ratio)
    xq = undistort_points(camera, places.uv[q_place][m[:, 0]])
    xm = undistort_points(camera, places.uv[m_place][m[:, 1]])
    fin = np.isfinite(xq).all(1) & np.isfinite(xm).all(1)
    m, xq, xm = m[fin], xq[fin], xm[fin]  # (a ray beyond 90 deg has no normalised point)
    if len(m) < MIN_MATCHES:
        loop.reason = f"descriptor matches: {len(m)}"
        return loop
    K = camera.K
    pq = xq * [camera.fx, camera.fy] + [K[0, 2], K[1, 2]]
    pm = xm * [camera.fx, camera.fy] + [K[0, 2], K[1, 2]]
    F, mask = cv2.findFundamentalMat(pm, pq, cv2.FM_RANSAC, cfg.ransac_px, 0.999)
    if F is None or mask is None or int(mask.sum()) < cfg.min_inliers:
        loop.inliers = 0 if mask is None else int(mask.sum())
        loop.reason = f"fundamental-matrix inliers: {loop.inliers}"
        return loop
    m, xq = m[mask.ravel() > 0], xq[mask.ravel() > 0]
    tol = cfg.ransac_px / f_px
    ids_m = places.track_ids[m_place][m[:, 1]]
    poses.landmarks(ids_m, fm, lambda todo: triangulate_tracks(tracks, poses, camera, todo, tol, fm))
    pts, keep = [], []
    for i, tid in enumerate(ids_m):
        p = poses.landmark_of(int(tid), fm)
        if p is not None:
            pts.append(p)
            keep.append(i)
    if len(keep) < cfg.min_inliers:
        loop.inliers = len(keep)
        loop.reason = f"landmarks in the match's estimate: {len(keep)}"
        return loop
    P_W, xy, m = np.asarray(pts, float), xq[keep], m[keep]
    ok, rvec, tvec, inl = cv2.solvePnPRansac(P_W, xy, np.eye(3), None, iterationsCount=200,
                                             reprojectionError=tol, confidence=0.999,
                                             flags=cv2.SOLVEPNP_EPNP)
    n_in = 0 if inl is None else len(inl)
    if not ok or n_in < cfg.min_inliers:
        loop.inliers = n_in
        loop.reason = f"PnP inliers: {n_in}"
        return loop
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(P_W[inl], xy[inl], np.eye(3), None, rvec, tvec)
    R_C_W, _ = cv2.Rodrigues(rvec)
    T_C_W = se3(R_C_W, tvec.ravel())
    r = _residuals(T_C_W, P_W[inl], xy[inl])
    inl = inl[np.linalg.norm(r.reshape(-1, 2), axis=1) <= tol]
    loop.inliers = len(inl)
    if len(inl) < cfg.min_inliers:
        loop.reason = f"PnP inliers: {len(inl)} after refinement"
        return loop
    T_W_Cq = se3_inverse(T_C_W)
    T_C_B = se3_inverse(poses.T_B_C)
    T_W_Bq = T_W_Cq @ T_C_B
    loop.T_match_query = se3_inverse(poses.T_W_B(fm)) @ T_W_Bq
    sigma = max(float(np.sqrt(np.mean(_residuals(T_C_W, P_W[inl], xy[inl]) ** 2))), SIGMA_FLOOR_PX / f_px)
    cov_C = pose_covariance(T_W_Cq, P_W[inl], xy[inl], sigma)
    A = adjoint(poses.T_B_C)  # T_W_Cq Exp(xi) T_C_B = T_W_Bq Exp(Ad(T_B_C) xi)
    loop.cov = A @ cov_C @ A.T
    loop.pairs = np.c_[places.track_ids[q_place][m[inl, 0]], places.track_ids[m_place][m[inl, 1]]].astype(np.int64)
    sd = np.sqrt(np.maximum(np.diag(loop.cov), 0.0))
    s_r, s_t = float(np.degrees(np.linalg.norm(sd[:3]))), float(np.linalg.norm(sd[3:]))
    if s_r > cfg.max_rotation_sigma_deg or s_t > cfg.max_translation_sigma_m:
        loop.reason = f"pose undetermined: sigma {s_r:.2f} deg {100 * s_t:.1f} cm"
        return loop
    loop.correction_m, loop.correction_deg, loop.reason = drift_gate(T_W_Bq, poses.T_W_B(fq),
                                                                     poses.path_between(fm, fq), cfg)
    loop.accepted = not loop.reason
    return loop


def drift_gate(T_W_B_loop: np.ndarray, T_W_B_odometry: np.ndarray, path_m: float, cfg) -> tuple:
    """Step 7 (module docstring): (the correction the loop implies [m], [deg], why it is refused
    or ''), ``path_m`` the estimate's path between the two visits."""
    dp = float(np.linalg.norm(T_W_B_loop[:3, 3] - T_W_B_odometry[:3, 3]))
    dr = float(np.degrees(np.linalg.norm(so3_log(T_W_B_loop[:3, :3].T @ T_W_B_odometry[:3, :3]))))
    allowed_m = DRIFT_FLOOR_M + cfg.max_drift_pct / 100.0 * path_m
    allowed_deg = DRIFT_FLOOR_DEG + cfg.max_drift_deg_per_m * path_m
    if dp > allowed_m:
        return dp, dr, f"drift: implies {dp:.2f} m, more than {allowed_m:.2f} m"
    if dr > allowed_deg:
        return dp, dr, f"drift: implies a turn of {dr:.1f} deg, more than {allowed_deg:.1f} deg"
    return dp, dr, ""
