"""Left-to-right matching of a rig's features (issue 45, item 3): the features one camera tracks,
found in another camera's image of the same instant.

For each feature u0 of camera a (raw pixels):
1. seed: its ray put at ``depth_m`` (a nominal depth) and projected into camera b through the
   calibration, T_Cb_Ca = inv(T_B_Cb) T_B_Ca - the disparity a far point has, so Lucas-Kanade
   starts near any point's match and its pyramid covers the rest;
2. pyramidal Lucas-Kanade from image a to image b (cv2.calcOpticalFlowPyrLK from the seed);
   a camera b of another size, focal length or distortion model is matched in its virtual view
   (camera a's model at b's pose, :func:`virtual_view`), the match taken back to b's pixels;
3. back-check: tracking the match back from b to a must land within ``back_check_px`` of u0
   (0.5 px, as VINS-Fusion's), scaled like the tracker's thresholds for the image's size;
4. epipolar gate: the match's ray b1 must lie within ``epipolar_px`` (over the focal length) of
   the epipolar plane of u0's ray b0, the plane holding b0 and the baseline (normal E b0, with
   E = [t]x R of T_Cb_Ca), and the two rays must meet in front of both cameras (a positive
   depth along each from their midpoint triangulation).

A match is the same feature: the caller gives it the same track id in camera b (a stereo
feature is one id seen by several cameras).
"""

from __future__ import annotations

import numpy as np

from ..camera import REFERENCE_WIDTH_PX, in_image, project, unproject
from ..geometry import cross, skew
from ..types import CameraModel, FeatureTracks

# Where the seed puts every feature [m]: the far side of a room - near points are found by the
# pyramid's coarse levels (their disparity is larger, up to f b / 0.5 m = 100 px at EuRoC's).
NOMINAL_DEPTH_M = 4.0


def relative_pose(cam_a: CameraModel, cam_b: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of T_Cb_Ca: a point p_a in camera a is R p_a + t in camera b."""
    T = np.linalg.inv(cam_b.T_B_C) @ cam_a.T_B_C
    return T[:3, :3], T[:3, 3]


def stereo_match(img_a: np.ndarray, img_b: np.ndarray, uv_a: np.ndarray, cam_a: CameraModel,
                 cam_b: CameraModel, win_size: int = 15, pyramid_levels: int = 3, back_check_px: float = 0.5,
                 epipolar_px: float = 1.0, depth_m: float = NOMINAL_DEPTH_M, border_px: float = 8.0,
                 view=None) -> tuple[np.ndarray, np.ndarray]:
    """(matched (k,) bool, uv_b (k, 2) raw pixels in camera b; rows not matched hold NaN) of the
    features ``uv_a`` (k, 2) of camera a (module docstring). ``win_size``, ``pyramid_levels``,
    ``back_check_px``, ``epipolar_px`` and ``border_px`` are for a 752-pixel-wide image and scale
    with it, as the tracker's (KltConfig). ``view``: :func:`virtual_view`'s for the two cameras
    (None: computed here)."""
    import cv2
    uv_a = np.asarray(uv_a, float).reshape(-1, 2)
    k = len(uv_a)
    out = np.full((k, 2), np.nan)
    if k == 0:
        return np.zeros(0, bool), out
    R, t = relative_pose(cam_a, cam_b)
    rays_a = unproject(cam_a, uv_a)
    seed_C = (rays_a * depth_m) @ R.T + t
    # a camera b of another size, focal length or distortion model is matched in its virtual view
    # (as camera a would see from b's pose: Lucas-Kanade takes two images of one size and patches
    # of one scale), its matches taken back through the two models
    view = virtual_view(cam_a, cam_b) if view is None else view
    seen_by = cam_b if view is False else cam_a  # the model of the image matched in
    front = seed_C[:, 2] > 1e-6 if seen_by.distortion != "equidistant" else np.ones(k, bool)
    seed = np.where(front[:, None], project(seen_by, np.where(front[:, None], seed_C, [0.0, 0.0, 1.0])), uv_a)
    scale = max(cam_a.width, cam_a.height) / REFERENCE_WIDTH_PX
    odd = int(round(win_size * scale)) | 1
    levels = pyramid_levels + int(np.ceil(np.log2(max(scale, 1.0))))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    if view is not False:
        img_b = cv2.remap(img_b, view[0], view[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    p_a = uv_a.astype(np.float32).reshape(-1, 1, 2)
    p_b, st, _ = cv2.calcOpticalFlowPyrLK(img_a, img_b, p_a, seed.astype(np.float32).reshape(-1, 1, 2),
                                          winSize=(odd, odd), maxLevel=levels, criteria=crit,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(img_b, img_a, p_b, p_a.copy(), winSize=(odd, odd), maxLevel=1,
                                            criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p_b, back = p_b.reshape(-1, 2).astype(float), back.reshape(-1, 2).astype(float)
    if view is not False:
        p_b = project(cam_b, unproject(cam_a, p_b))
    ok = st.ravel().astype(bool) & st2.ravel().astype(bool) & in_image(cam_b, p_b, border_px * scale / 2)
    ok &= np.linalg.norm(back - uv_a, axis=1) < back_check_px * scale
    if ok.any():
        idx = np.flatnonzero(ok)
        ok[idx] = _epipolar_ok(rays_a[idx], unproject(cam_b, p_b[idx]), R, t,
                               epipolar_px / (0.5 * (cam_b.fx + cam_b.fy)))
    out[ok] = p_b[ok]
    return ok, out


# Cameras whose focal lengths differ by less than this share are matched image to image
# (EuRoC's two: 0.2%); beyond it, or of another size or distortion model, in a virtual view.
SAME_SCALE = 0.1


def virtual_view(cam_a: CameraModel, cam_b: CameraModel):
    """False when camera b's image can be matched against camera a's as it is (the same size and
    distortion model, focal lengths within SAME_SCALE), else the cv2.remap maps (x, y; a's
    size, float32) of b's virtual view: camera a's model at b's pose, pixel u of it sampled at
    b's pixel project(b, unproject(a, u)) (rays b cannot see sampled off its image: black)."""
    f_ratio = (cam_b.fx + cam_b.fy) / (cam_a.fx + cam_a.fy)
    if ((cam_a.width, cam_a.height) == (cam_b.width, cam_b.height) and cam_a.distortion == cam_b.distortion
            and abs(f_ratio - 1.0) < SAME_SCALE):
        return False
    u, v = np.meshgrid(np.arange(cam_a.width, dtype=float), np.arange(cam_a.height, dtype=float))
    rays = unproject(cam_a, np.stack([u.ravel(), v.ravel()], axis=1))
    if cam_b.distortion != "equidistant":
        rays = np.where(rays[:, 2:] > 1e-6, rays, np.nan)  # behind a pinhole: nothing
    uv_b = project(cam_b, rays)
    uv_b = np.where(np.isfinite(uv_b), uv_b, -1e4).astype(np.float32)
    return uv_b[:, 0].reshape(u.shape), uv_b[:, 1].reshape(u.shape)


def _epipolar_ok(b_a: np.ndarray, b_b: np.ndarray, R: np.ndarray, t: np.ndarray, tol_rad: float) -> np.ndarray:
    """The pairs of unit rays (camera a's, camera b's) within ``tol_rad`` of each other's
    epipolar plane and meeting in front of both cameras (module docstring, step 4)."""
    b_ab = b_a @ R.T  # camera a's rays in camera b's axes
    n = b_ab @ skew(t).T  # E b_a = t x (R b_a): the epipolar plane's normal
    n_norm = np.linalg.norm(n, axis=1)
    off = np.abs(np.sum(n * b_b, axis=1)) / np.maximum(n_norm, 1e-12)
    # midpoint triangulation: depths s_a, s_b with s_a b_ab + t ~ s_b b_b (camera b's frame)
    c = np.sum(b_ab * b_b, axis=1)
    denom = np.maximum(1.0 - c ** 2, 1e-12)
    tb, ta = b_b @ t, b_ab @ t
    s_a = (c * tb - ta) / denom
    s_b = (tb - c * ta) / denom
    parallel = np.linalg.norm(cross(b_ab, b_b), axis=1) < tol_rad  # a point at infinity: depth not told
    return (off < tol_rad) & (parallel | ((s_a > 0) & (s_b > 0)))


class FrameMatcher:
    """The first camera's features of one frame found in another camera's paired image
    (:func:`stereo_match` with the tracker's KltConfig ``klt``: window, pyramid, border, the
    RANSAC threshold as the epipolar one, CLAHE): ``first`` the first camera's Dataset,
    ``other`` the other camera's, ``cam_b`` its camera, ``partner[f]`` its frame paired with
    frame f (-1 none). Shared by :func:`matched_tracks` and the tracker's stream
    (frontends/track_stream.py), so both give the same matches."""

    def __init__(self, first, other, cam_b: CameraModel, partner: np.ndarray, klt):
        import cv2
        clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)) if klt.clahe else None
        self.prep = (lambda img: clahe.apply(img)) if clahe is not None else (lambda img: img)
        self.first, self.other, self.cam_b, self.partner, self.klt = first, other, cam_b, partner, klt
        self.view = virtual_view(first.camera, cam_b)  # once per pair of cameras

    def __call__(self, f: int, ids: np.ndarray, uv: np.ndarray, image=None) -> tuple[np.ndarray, np.ndarray]:
        """(ids, uv in the other camera) of frame ``f``'s features ``ids`` at ``uv`` that are
        matched (none without a partner frame or an image); ``image``: frame f's first-camera
        image when the caller has it."""
        none = (np.zeros(0, np.int64), np.zeros((0, 2)))
        if self.partner[f] < 0 or not len(ids):
            return none
        a = self.first.image(f) if image is None else image
        b = self.other.image(int(self.partner[f]))
        if a is None or b is None:
            return none
        k = self.klt
        ok, uv_b = stereo_match(self.prep(a), self.prep(b), uv, self.first.camera, self.cam_b, k.win_size,
                                k.pyramid_levels, epipolar_px=k.ransac_threshold_px, border_px=k.border_px,
                                view=self.view)
        return np.asarray(ids, np.int64)[ok], uv_b[ok]


def matched_tracks(first, tracks: FeatureTracks, other, cam_b: CameraModel, partner: np.ndarray, klt,
                   progress: bool = False, name: str = "") -> FeatureTracks:
    """The first camera's ``tracks`` found in another camera's images (vigraph/rig.py): for each
    frame f of ``first`` (its Dataset) with observations and a partner frame ``partner[f]`` of
    ``other`` (that camera's Dataset, camera ``cam_b``), :class:`FrameMatcher`'s matches under
    the same ids, on the first camera's frames."""
    match = FrameMatcher(first, other, cam_b, partner, klt)
    frames = [f for f in range(tracks.n_frames) if partner[f] >= 0 and len(tracks.at_frame(f)[0])]
    if progress:
        from ..progress import bar
        frames = bar(frames, desc=f"matching {name}".strip())
    obs_f, obs_id, obs_uv = [], [], []
    for f in frames:
        ids, uv = match(f, *tracks.at_frame(f))
        obs_f.append(np.full(len(ids), f, np.int64))
        obs_id.append(ids)
        obs_uv.append(uv)
    if not obs_f:
        return FeatureTracks(tracks.frame_t_ns, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    return FeatureTracks(tracks.frame_t_ns, np.concatenate(obs_f), np.concatenate(obs_id).astype(np.int64),
                         np.concatenate(obs_uv).reshape(-1, 2))
