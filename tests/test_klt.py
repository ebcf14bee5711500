"""KLT tracker: a synthetic textured plane with known homographies, the real V1_01 images,
missing and corrupt images, the track command."""

import shutil

import numpy as np

from tests.conftest import shared_path
from vigraph.config import KltConfig
from vigraph.frontends.klt import KltTracker, track_dataset
from vigraph.geometry import so3_exp
from vigraph.types import CameraModel

# The bar on the synthetic scene: median error below 0.3 px.
MEDIAN_ERR_PX = 0.3
# A tracked point further than this from its true position has switched identity.
SWAP_PX = 3.0


def textured_plane_sequence(rng, n=40):
    """Images of a random-texture plane z = 4 m seen by a moving camera (homographies)."""
    import cv2
    W, H = 752, 480
    cam = CameraModel(W, H, 460.0, 460.0, 376.0, 240.0, "none", [])
    K = cam.K
    tex = cv2.GaussianBlur((rng.random((1200, 1600)) * 255).astype(np.uint8), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    # texture pixel (u, v) <-> plane point ((u - 800) * 0.005, (v - 600) * 0.005, 4)
    S = np.array([[0.005, 0, -800 * 0.005], [0, 0.005, -600 * 0.005], [0, 0, 1.0]])
    poses, imgs = [], []
    for k in range(n):
        R = so3_exp([0.01 * np.sin(k / 5), 0.015 * k / n, 0.02 * np.cos(k / 7)])
        t = np.array([0.3 * k / n, 0.1 * np.sin(k / 6), 0.05 * k / n])
        # camera k sees X_c = R^T (X - t); plane points X = (x, y, 4)
        A = R.T @ np.column_stack([np.eye(3)[:, 0], np.eye(3)[:, 1], np.array([0, 0, 4.0]) - t])
        Hk = K @ A @ S  # texture pixel -> image pixel
        imgs.append(cv2.warpPerspective(tex, Hk, (W, H), flags=cv2.INTER_LINEAR))
        poses.append(Hk)
    return cam, imgs, poses


def plane_tracking_errors(cam, imgs, Hs):
    """Per-observation pixel error of the tracker against the plane's homographies (each track
    mapped back to texture coordinates through its first frame), and the identity swaps."""
    tr = KltTracker(cam, KltConfig(max_features=120))
    first, errs, swaps = {}, [], 0
    for k, img in enumerate(imgs):
        ids, uv = tr.step(k * 50_000_000, img)
        for tid, p in zip(ids.tolist(), uv):
            if tid not in first:
                q = np.linalg.solve(Hs[k], np.r_[p, 1.0])
                first[tid] = q / q[2]
                continue
            truth = Hs[k] @ first[tid]
            e = np.linalg.norm(p - truth[:2] / truth[2])
            errs.append(e)
            swaps += e > SWAP_PX
    return np.array(errs), int(swaps)


def test_synthetic_plane_tracks_follow_the_truth(rng):
    errs, swaps = plane_tracking_errors(*textured_plane_sequence(rng))
    assert len(errs) > 2000
    assert np.median(errs) < MEDIAN_ERR_PX, np.median(errs)
    assert swaps == 0


def test_real_v1_01_tracks_stay_put():
    ds_root = shared_path("euroc", "V1_01_easy")
    from vigraph.io.dataset import read_dataset
    ds = read_dataset(ds_root, warn=False)  # (its short camera coverage: tests/test_io_euroc.py)
    tracks, st = track_dataset(ds)
    # the first frame's corners above the quality floor (119), kept: nothing is lost, so
    # nothing is detected again (klt.detect_below)
    assert np.mean(st.features_per_frame) > 110
    assert np.median(tracks.track_lengths()) > 50
    # the vehicle is nearly still (about 2 cm of travel): tracks stay within a couple of pixels
    d = [np.linalg.norm(uv[-1] - uv[0]) for uv in (tracks.track(t)[1] for t in tracks.track_ids) if len(uv) >= 10]
    assert np.median(d) < 2.5


def test_missing_and_corrupt_images_are_skipped_and_counted(tmp_path):
    src = shared_path("euroc", "V1_01_easy")
    dst = tmp_path / "v1"
    shutil.copytree(src, dst)
    imgs = sorted((dst / "mav0" / "cam0" / "data").iterdir())
    imgs[10].unlink()
    imgs[20].write_bytes(b"garbage")
    from vigraph.io.dataset import read_dataset
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = read_dataset(dst)
    tracks, st = track_dataset(ds)
    assert st.missing_images == 1 and st.bad_images == 1 and st.frames_skipped == 2
    assert tracks.features_per_frame()[10] == 0 and tracks.features_per_frame()[11] > 100


def test_track_command_writes_the_contract(tmp_path):
    src = shared_path("euroc", "V1_01_easy")
    from vigraph.cli import main
    out = tmp_path / "tracks.csv"
    assert main(["track", str(src), "--out", str(out), "--viz", str(tmp_path / "viz"), "--viz-every", "40"]) == 0
    assert out.read_text().splitlines()[0] == "#timestamp [ns],track_id,u [px],v [px]"
    from vigraph.io.tracks import read_tracks
    tr = read_tracks(out)
    assert tr.n_frames == 95
    assert len(list((tmp_path / "viz").glob("*.png"))) == 3


def test_gyro_prediction_keeps_tracks_through_fast_rotation(rng):
    """A 40 deg/s turn: with the gyro prediction the tracks survive; without it most are lost."""
    import cv2
    from vigraph.types import ImuSamples
    W, H = 752, 480
    cam = CameraModel(W, H, 460.0, 460.0, 376.0, 240.0, "none", [])
    tex = cv2.GaussianBlur((rng.random((2400, 3200)) * 255).astype(np.uint8), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    S = np.array([[0.005, 0, -1600 * 0.005], [0, 0.005, -1200 * 0.005], [0, 0, 1.0]])
    rate = np.deg2rad(40.0)
    t_ns = np.arange(0, 2_000_000_000, 5_000_000)
    imu = ImuSamples(t_ns, np.tile([0.0, rate, 0.0], (len(t_ns), 1)), np.tile([0, 0, 9.81], (len(t_ns), 1)))
    imgs, times = [], []
    for k in range(30):
        t = k * 50_000_000
        R = so3_exp([0, rate * t * 1e-9, 0])  # body = camera here
        A = R.T @ np.column_stack([[1, 0, 0], [0, 1, 0], [0, 0, 4.0]])
        imgs.append(cv2.warpPerspective(tex, cam.K @ A @ S, (W, H)))
        times.append(t)
    survived = {}
    for use in (True, False):
        tr = KltTracker(cam, KltConfig(max_features=100, pyramid_levels=1, win_size=11,
                                       gyro_prediction=use), imu)
        for t, img in zip(times, imgs):
            tr.step(t, img)
        survived[use] = tr.stats.tracked
    assert survived[True] > 2 * survived[False]
