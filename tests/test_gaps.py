"""IMU gaps and clipped readings bridged with an honest uncertainty, longer gaps split into
segments, streams that start or end apart named (vigraph/imu_gaps.py, docs/faults.md)."""

import json
import shutil

import numpy as np
import pytest

from tests.test_smoother import dataset
from vigraph.cli import main
from vigraph.config import RunConfig, with_values
from vigraph.eval import evaluate
from vigraph.imu_gaps import (CLIP_MIN_RUN, departure_sigma, filled, find_clipped, find_gaps, plan,
                              raised_density)
from vigraph.io.dataset import read_dataset
from vigraph.pipeline import run
from vigraph.types import ImuGap, ImuSamples


def stream(rate=200.0, seconds=10.0, rng=None):
    """A smooth IMU stream (sinusoids) at ``rate`` Hz."""
    t = np.arange(int(seconds * rate)) * int(1e9 / rate)
    s = t * 1e-9
    gyro = np.stack([0.5 * np.sin(1.3 * s), 0.3 * np.cos(0.7 * s), 0.2 * np.sin(2.1 * s)], 1)
    accel = np.stack([np.sin(0.9 * s), 0.5 * np.cos(1.7 * s), 9.81 + 0.3 * np.sin(1.1 * s)], 1)
    if rng is not None:
        gyro, accel = gyro + 1e-3 * rng.standard_normal(gyro.shape), accel + 1e-2 * rng.standard_normal(accel.shape)
    return ImuSamples(t, gyro, accel)


def without(imu: ImuSamples, t0_s: float, t1_s: float) -> ImuSamples:
    m = ~((imu.t_ns >= t0_s * 1e9) & (imu.t_ns < t1_s * 1e9))
    return ImuSamples(imu.t_ns[m], imu.gyro[m], imu.accel[m])


def test_a_gap_is_found_and_filled_on_the_nominal_grid(rng):
    imu = without(stream(rng=rng), 4.0, 4.5)
    gaps = find_gaps(imu)
    assert len(gaps) == 1 and gaps[0].kind == "gap" and abs(gaps[0].length_s - 0.505) < 1e-9
    full = filled(imu, gaps)
    assert len(full) == len(stream())  # every missing sample back, on the 5 ms grid
    np.testing.assert_array_equal(full.t_ns, stream().t_ns)
    g = full.gaps[0]
    assert (g.t0_ns, g.t1_ns) == (gaps[0].t0_ns, gaps[0].t1_ns)
    # the fill is the straight line between the samples either side
    i = np.searchsorted(full.t_ns, g.t0_ns)
    mid = full.gyro[i + 50]
    np.testing.assert_allclose(mid, full.gyro[i] + (full.gyro[i + 101] - full.gyro[i]) * 50 / 101, atol=1e-12)
    # its sigma: the readings' departure from such a line over 0.5 s (the sinusoids' curvature)
    assert 0.005 < g.gyro_sigma < 0.5 and 0.01 < g.accel_sigma < 1.0
    assert not find_gaps(stream(rng=rng)) and not find_clipped(stream(rng=rng))


def test_departure_sigma_grows_with_the_gap():
    """Over a longer stretch the readings depart further from a straight line: the fill's
    uncertainty grows with the gap."""
    imu = stream(seconds=30.0)
    short = departure_sigma(imu, int(10e9), int(10.1e9))
    long = departure_sigma(imu, int(10e9), int(12e9))
    assert long[0] > 5 * short[0] and long[1] > 5 * short[1]


def test_clipped_readings_are_found(rng):
    imu = stream(rng=rng)
    accel = imu.accel.copy()
    accel[:, 2] *= 2.5  # ~25 m/s^2, clipped at 4 g below
    top = 4 * 9.80665
    accel[:, 0] = np.where(np.arange(len(accel)) % 400 < 5, 50.0, accel[:, 0])  # 5-sample bursts beyond
    accel[:, 0] = np.clip(accel[:, 0], -top, top)
    clipped = find_clipped(ImuSamples(imu.t_ns, imu.gyro, accel))
    assert len(clipped) == len(range(0, len(accel), 400)) and all(c.kind == "clipped" for c in clipped)
    assert all(abs(c.length_s - (5 + 1) * 0.005) < 1e-9 for c in clipped[1:])
    # one sample at an extreme is real motion, not a plateau
    accel[:, 0] = imu.accel[:, 0]
    accel[::400, 0] = top
    assert CLIP_MIN_RUN > 1 and not find_clipped(ImuSamples(imu.t_ns, imu.gyro, accel))


def test_raised_density_adds_what_was_not_measured():
    """Over a stretch of length T with sigma s the density becomes sqrt(n^2 + s^2 T); an
    interval covering part of it spreads the same variance per second inside over its length."""
    g = ImuGap(0, int(2e9), accel_sigma=0.5, gyro_sigma=0.1)
    assert raised_density(0.002, [(g, 2.0)], 2.0, "accel") == pytest.approx(np.sqrt(0.002 ** 2 + 0.25 * 2.0))
    # a 0.1 s interval inside it: 0.1 s of the variance density, per its 0.1 s
    assert raised_density(0.002, [(g, 0.1)], 0.1, "gyro") == pytest.approx(np.sqrt(0.002 ** 2 + 0.01 * 2.0))


def test_plan_bridges_cuts_and_names_the_streams():
    imu = without(stream(seconds=30.0), 10.0, 10.5)
    imu = without(imu, 20.0, 25.0)
    frames = np.arange(0, int(30e9), int(50e6))
    p = plan(imu, frames, max_gap_s=3.0)
    kinds = [(r["kind"], r["done"].split(":")[0].split(" (")[0]) for r in p.report]
    assert kinds == [("IMU gap", "bridged"), ("IMU gap", "segment boundary")]
    assert len(p.segments) == 2 and len(p.imu.gaps) == 1
    # the camera missing across a short IMU gap: a segment boundary too
    holes = frames[(frames < 10e9) | (frames > 10.7e9)]
    p2 = plan(without(stream(seconds=30.0), 10.0, 10.5), holes, max_gap_s=3.0)
    assert "no camera frame across it" in p2.report[0]["done"] and len(p2.segments) == 2
    # frames missing, the IMU running: bridged by the IMU alone, up to camera.max_gap_s
    p3 = plan(stream(seconds=30.0), holes, max_gap_s=3.0, max_frame_gap_s=3.0)
    assert p3.report[0]["kind"] == "camera frames missing" and len(p3.segments) == 1
    long_hole = frames[(frames < 10e9) | (frames > 20e9)]
    p6 = plan(stream(seconds=30.0), long_hole, max_gap_s=3.0, max_frame_gap_s=3.0)
    assert p6.report[0]["done"].startswith("segment boundary (longer than camera.max_gap_s") and len(p6.segments) == 2
    # streams apart
    late = without(stream(seconds=30.0), 0.0, 5.0)
    p4 = plan(late, frames, max_gap_s=3.0)
    assert p4.streams["frames_without_imu"]["before"]["frames"] == 100
    assert any("the IMU starts 5.00 s after the first camera frame" in n for n in p4.notes)
    # a complete stream: nothing said, the same object back
    full = stream(seconds=30.0)
    p5 = plan(full, frames, max_gap_s=3.0)
    assert p5.imu is full and not p5.report and not p5.notes and len(p5.segments) == 1


def cut_imu(src, dst, t0_s: float, length_s: float):
    """A copy of dataset ``src`` with the IMU rows of [t0, t0 + length) deleted (a USB IMU
    dropping packets while the camera runs on)."""
    shutil.copytree(src, dst)
    path = dst / "mav0" / "imu0" / "data.csv"
    lines = path.read_text().splitlines()
    t_first = int(lines[1].split(",")[0])
    keep = [ln for ln in lines if ln.startswith("#")
            or not t0_s <= (int(ln.split(",")[0]) - t_first) * 1e-9 < t0_s + length_s]
    path.write_text("\n".join(keep) + "\n")
    return dst


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    from tests.conftest import shared_path
    gt = shared_path("euroc", "groundtruth", "V2_01_easy.txt")
    return dataset(tmp_path_factory.mktemp("gaps"), f"replay:{gt}", duration=20.0, seed=5)


def ate(r, res):
    return evaluate(r.trajectory, res.ground_truth, "posyaw", segments=[(s["first_frame_t_ns"], s["last_frame_t_ns"])
                                                                       for s in r.summary.get("segments", [])] or None
                    ).metrics["ate"]["translation"]["rmse"]


# The bar: an IMU gap of up to 2 s with the frames running costs at most 2x the clean ATE.
GAP_ATE_RATIO = 2.0
# Across a gap the smoothers' relative poses come from monocular vision alone (the IMU factor
# holds what nobody measured), whose scale drifts by about 1% over 2 s of tracks split into
# 15-keyframe smart factors; the path travelled in the gap then carries that share as error
# (0.74 m in 2 s here: 7 mm; the MSCKF's SLAM features hold the scale across, docs/faults.md).
GAP_SCALE_DRIFT = 0.015


@pytest.mark.parametrize("backend", ["msckf", "smoother"])
def test_imu_gaps_the_camera_covers_are_bridged(replay, tmp_path, backend):
    """0.5 s and 2 s of IMU rows deleted at 12 s (the camera running on: 12.6 m and 336 m of ATE
    before, exit 0): the gap is named in summary.json, the closed form keeps off it, and the
    back-end carries the estimate across on the frames - within 2x of the clean ATE."""
    ds, res = replay
    cfg = RunConfig(backend=backend)
    clean = ate(run(ds, cfg), res)
    gt = res.ground_truth
    for length in (0.5, 2.0):
        r = run(cut_imu(ds, tmp_path / f"gap{length}", 12.0, length), cfg)
        gaps = r.summary["gaps"]
        assert len(gaps) == 1 and gaps[0]["kind"] == "IMU gap" and gaps[0]["done"].startswith("bridged")
        assert abs(gaps[0]["length_s"] - length) < 0.01 and abs(gaps[0]["t_s"] - 12.0) < 0.05
        assert r.summary["failures_recovered"] == 0 and r.summary["divergence"] is None
        inside = (gt.t_ns >= gt.t_ns[0] + 12e9) & (gt.t_ns <= gt.t_ns[0] + (12 + length) * 1e9)
        drift = 0.0 if backend == "msckf" else GAP_SCALE_DRIFT * gt.select(inside).path_length()
        assert ate(r, res) < GAP_ATE_RATIO * clean + drift, (length, ate(r, res), clean)


def test_a_gap_too_long_to_bridge_splits_the_run(replay, tmp_path, capsys):
    """5 s of IMU missing: the run ends a segment there and initialises again after it; each
    segment in its own world frame, eval scoring each with its own alignment and all together."""
    ds, res = replay
    cut = cut_imu(ds, tmp_path / "gap5", 8.0, 5.0)
    out = tmp_path / "run"
    assert main(["run", str(cut), "--backend", "msckf", "--out", str(out)]) == 0
    said = capsys.readouterr()
    assert "in 2 segments" in said.out and "segment boundary" in said.err
    s = json.loads((out / "summary.json").read_text())
    assert [g["done"].split(" (")[0] for g in s["gaps"]] == ["segment boundary"]
    segs = s["segments"]
    assert len(segs) == 2 and segs[0]["to_s"] < 8.0 < 13.0 <= segs[1]["from_s"]
    assert s["frames_processed"] == sum(g["frames"] for g in segs)
    assert main(["eval", str(out), "--gt", str(cut), "--out", str(tmp_path / "ev")]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert len(m["segments"]) == 2
    clean = ate(run(ds, RunConfig(backend="msckf")), res)
    for seg in m["segments"]:
        assert seg["ate"]["translation"]["rmse"] < GAP_ATE_RATIO * clean + 0.01
    assert m["ate"]["translation"]["rmse"] < GAP_ATE_RATIO * clean + 0.01


def test_streams_that_end_apart_are_named(replay, tmp_path, capsys):
    """The IMU ending 8 s before the camera (it used to cut the rest silently), and starting 4 s
    after it (it used to blame the initialisation): a warning, summary.json streams, and the
    headline's reason."""
    ds, _ = replay
    early = cut_imu(ds, tmp_path / "early", 12.0, 100.0)
    assert main(["run", str(early), "--backend", "msckf", "--out", str(tmp_path / "r1")]) == 0
    said = capsys.readouterr()
    assert "the IMU ends 8.01 s before the last camera frame" in said.err  # (its last row: 11.995 s)
    assert "the last 8.0 s are not estimated (no IMU readings after that)" in said.out
    s = json.loads((tmp_path / "r1" / "summary.json").read_text())
    assert s["streams"]["frames_without_imu"]["after"]["frames"] == 161
    late = cut_imu(ds, tmp_path / "late", -1.0, 5.0)
    assert main(["run", str(late), "--backend", "msckf", "--out", str(tmp_path / "r2")]) == 0
    said = capsys.readouterr()
    assert "the IMU starts 4.00 s after the first camera frame" in said.err
    assert "no IMU readings for the first 4.0 s" in said.out


def test_clipped_readings_are_bridged(replay, tmp_path, monkeypatch):
    """A gyroscope clipped below the motion's rate: the plateaus found, bridged with their
    uncertainty, the closed form keeping off them, the estimate within 2x of the clean one. (The
    replay turns at under 1 rad/s, below any real gyroscope's range: the smallest range taken as
    clipping is lowered for the test; benchmarks/faults.py clips a fast stretch at 500 deg/s.)"""
    import vigraph.imu_gaps as ig
    monkeypatch.setattr(ig, "CLIP_MIN_RANGE", {"accel": 5.0, "gyro": 0.3})
    ds, res = replay
    clipped = tmp_path / "clipped"
    shutil.copytree(ds, clipped)
    path = clipped / "mav0" / "imu0" / "data.csv"
    gyro = read_dataset(ds, warn=False).imu.gyro
    axis = int(np.argmax(np.abs(gyro).max(axis=0)))
    top = float(np.percentile(np.abs(gyro[:, axis]), 99.0))  # the fastest 1% of one axis clipped
    lines = path.read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    for r in rows:
        r[1 + axis] = repr(float(np.clip(float(r[1 + axis]), -top, top)))
    path.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    r = run(clipped, RunConfig(backend="msckf"))
    gaps = r.summary["gaps"]
    assert gaps and all(g["kind"] == "IMU clipped at its range" and g["done"].startswith("bridged") for g in gaps)
    assert r.summary["divergence"] is None
    assert ate(r, res) < GAP_ATE_RATIO * ate(run(ds, RunConfig(backend="msckf")), res)


def test_blind_frames_are_named():
    """Frames that track (almost) nothing for longer than three frame intervals (a blackout)."""
    from vigraph.imu_gaps import BLIND_FEATURES, blind_stretches
    t = np.arange(100) * int(50e6)
    per_frame = np.full(100, 40)
    per_frame[30:70] = BLIND_FEATURES - 1  # 2 s dark
    per_frame[80] = 0  # one frame: not a stretch
    idx = np.repeat(np.arange(100), per_frame)
    out = blind_stretches(t, idx, 0, 99, 0)
    assert len(out) == 1 and out[0]["t_s"] == 1.5 and out[0]["length_s"] == 2.0
    assert out[0]["kind"].startswith("camera blind") and out[0]["done"].startswith("bridged by the IMU alone")
