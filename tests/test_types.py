import numpy as np
import pytest

from vigraph.types import FeatureTracks, ImuNoise, ImuSamples, NavState, Trajectory


def imu(n=5):
    return ImuSamples(np.arange(n, dtype=np.int64) * 5_000_000, np.zeros((n, 3)), np.ones((n, 3)))


def test_imu_validates_and_is_read_only():
    s = imu()
    with pytest.raises(ValueError):
        s.gyro[0, 0] = 1.0  # read-only arrays
    with pytest.raises(Exception):
        s.t_ns = np.zeros(5)  # frozen dataclass
    with pytest.raises(ValueError, match="shape"):
        ImuSamples(np.arange(3), np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        ImuSamples(np.arange(3), np.full((3, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="strictly increasing"):
        ImuSamples(np.array([0, 2, 2]), np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="integer nanoseconds"):
        ImuSamples(np.array([0.0, 1.0]), np.zeros((2, 3)), np.zeros((2, 3)))


def test_inputs_are_copied():
    g = np.zeros((5, 3))
    s = ImuSamples(np.arange(5), g, g)
    g[0, 0] = 7.0
    assert s.gyro[0, 0] == 0.0


def test_imu_slice_and_noise():
    s = imu(10).slice_time(10_000_000, 20_000_000)
    assert list(s.t_ns) == [10_000_000, 15_000_000, 20_000_000]
    n = ImuNoise(1e-4, 2e-3, 1e-5, 3e-3, 200.0)
    assert n.accel_sigma_discrete == pytest.approx(2e-3 * np.sqrt(200))
    with pytest.raises(ValueError):
        ImuNoise(-1, 0, 0, 0, 200)


def test_feature_tracks_access():
    frames = np.array([10, 20, 30], dtype=np.int64)
    tr = FeatureTracks(frames, [2, 0, 1, 0, 1], [5, 5, 5, 7, 7],
                       [[3, 3], [1, 1], [2, 2], [9, 9], [8, 8]])
    ids, uv = tr.at_frame(0)
    assert list(ids) == [5, 7] and uv.tolist() == [[1, 1], [9, 9]]
    f, uv = tr.track(5)
    assert list(f) == [0, 1, 2] and uv[:, 0].tolist() == [1, 2, 3]
    assert list(tr.track_ids) == [5, 7] and list(tr.track_lengths()) == [3, 2]
    assert list(tr.features_per_frame()) == [2, 2, 1]
    with pytest.raises(KeyError):
        tr.track(6)
    with pytest.raises(ValueError, match="twice"):
        FeatureTracks(frames, [0, 0], [1, 1], [[0, 0], [1, 1]])
    with pytest.raises(ValueError, match="out of range"):
        FeatureTracks(frames, [3], [1], [[0, 0]])
    empty = FeatureTracks(frames, [], [], np.zeros((0, 2)))
    assert empty.n_observations == 0 and list(empty.features_per_frame()) == [0, 0, 0]


def test_trajectory_validation_and_select():
    R = np.broadcast_to(np.eye(3), (3, 3, 3))
    tr = Trajectory(np.array([1, 2, 3]), np.zeros((3, 3)), R, v_W=np.ones((3, 3)))
    sub = tr.select(np.array([True, False, True]))
    assert list(sub.t_ns) == [1, 3] and sub.v_W.shape == (2, 3) and sub.b_g is None
    with pytest.raises(ValueError, match="rotation"):
        Trajectory(np.array([1]), np.zeros((1, 3)), 2 * np.eye(3)[None])
    with pytest.raises(ValueError, match="cov"):
        Trajectory(np.array([1]), np.zeros((1, 3)), cov=np.zeros((1, 4, 4)))
    pos_only = Trajectory(np.array([1, 2]), [[0, 0, 0], [3, 4, 0]])
    assert not pos_only.has_orientation and pos_only.path_length() == pytest.approx(5.0)


def test_navstate():
    s = NavState(5, np.eye(3), [1, 2, 3], [0, 0, 0])
    assert s.b_a.tolist() == [0, 0, 0]
    with pytest.raises(ValueError):
        NavState(5, np.eye(3), [1, 2], [0, 0, 0])
