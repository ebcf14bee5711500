"""A diverged estimate is named (vigraph/divergence.py): the headline, summary.json
``divergence`` / ``diverged_at_s``, an exit code of its own, and a batch counting it failed."""

import dataclasses
import json

import numpy as np
import pytest

from vigraph.backends import register_backend
from vigraph.backends.imu_only import run_imu_only
from vigraph.cli import EXIT_DIVERGED, main
from vigraph.config import SimConfig
from vigraph.divergence import DV_MAX_M_S, JUMP_MAX_M, SIGMA_POS_MAX_M, divergence
from vigraph.frontends.sim import simulate, write_dataset


@pytest.fixture(scope="module")
def truth():
    """A noise-free 10 s circle: its ground truth holds against its own IMU exactly."""
    return simulate("msckf-circle", SimConfig(duration=10.0, noise=False), seed=2)


def at_row(traj, k, **arrays):
    return dataclasses.replace(traj, **arrays) if arrays else traj


def test_the_truth_holds_against_its_readings(truth):
    gt = truth.ground_truth
    assert divergence(gt, truth.imu, 9.81, int(gt.t_ns[0])) is None


def test_a_jump_is_named_where_it_happens(truth):
    gt = truth.ground_truth
    k = len(gt) // 2
    p = gt.p_W.copy()
    p[k:] += [2 * JUMP_MAX_M, 0.0, 0.0]  # the rest of the path moved: one step jumps
    d = divergence(dataclasses.replace(gt, p_W=p), truth.imu, 9.81, int(gt.t_ns[0]))
    assert d is not None and "jumps" in d["why"]
    assert d["at_s"] == pytest.approx((gt.t_ns[k] - gt.t_ns[0]) * 1e-9, abs=1e-6)


def test_a_velocity_the_readings_do_not_allow_is_named(truth):
    """A velocity drifting away from what the IMU integrates to (and the position with it, so no
    single step jumps): named once the drift exceeds the bound within a second."""
    gt = truth.ground_truth
    s = (gt.t_ns - gt.t_ns[0]) * 1e-9
    ramp = np.clip(s - 5.0, 0.0, None)[:, None] * [2 * DV_MAX_M_S, 0.0, 0.0]  # m/s, from 5 s
    v = gt.v_W + ramp
    p = gt.p_W + np.clip(s - 5.0, 0.0, None)[:, None] ** 2 / 2 * [2 * DV_MAX_M_S, 0.0, 0.0]
    d = divergence(dataclasses.replace(gt, v_W=v, p_W=p), truth.imu, 9.81, int(gt.t_ns[0]))
    assert d is not None and "velocity changes" in d["why"]
    assert 5.4 < d["at_s"] < 6.1  # 2x the bound per second: crossed half a second in


def test_a_covariance_that_explodes_or_collapses_is_named(truth):
    gt = truth.ground_truth
    cov = np.tile(np.diag([1e-4] * 3 + [1e-2] * 3 + [1e-3] * 3)[None], (len(gt), 1, 1))
    assert divergence(dataclasses.replace(gt, cov=cov), truth.imu, 9.81, int(gt.t_ns[0])) is None
    big = cov.copy()
    big[100:, 3, 3] = (2 * SIGMA_POS_MAX_M) ** 2
    d = divergence(dataclasses.replace(gt, cov=big), truth.imu, 9.81, int(gt.t_ns[0]))
    assert "explodes" in d["why"] and d["at_s"] == pytest.approx((gt.t_ns[100] - gt.t_ns[0]) * 1e-9)
    small = cov.copy()
    small[50:, 6:9, 6:9] = np.eye(3) * 1e-14
    assert "collapses" in divergence(dataclasses.replace(gt, cov=small), truth.imu, 9.81, int(gt.t_ns[0]))["why"]


def _diverging(inp):
    """(tests) dead reckoning that jumps half-way."""
    out = run_imu_only(inp)
    p = out.trajectory.p_W.copy()
    p[len(p) // 2:] += [5.0, 0.0, 0.0]
    return dataclasses.replace(out, trajectory=dataclasses.replace(out.trajectory, p_W=p))


@pytest.fixture
def diverging_backend(monkeypatch):
    """The back-end 'test-diverging' registered for one test (the registry's names are the CLI's
    choices: no other test sees it)."""
    from vigraph.backends import base
    base._load_builtins()
    monkeypatch.setattr(base, "_REGISTRY", dict(base._REGISTRY))
    register_backend("test-diverging", offset_pass=False, help="(tests) dead reckoning that jumps")(_diverging)


def test_a_diverged_run_exits_with_its_own_code(tmp_path, capsys, diverging_backend):
    res = simulate("msckf-circle", SimConfig(duration=6.0), seed=4)
    ds = tmp_path / "ds"
    write_dataset(res, ds)
    out = tmp_path / "run"
    assert main(["run", str(ds), "--backend", "test-diverging", "--out", str(out)]) == EXIT_DIVERGED
    said = capsys.readouterr()
    assert "DIVERGED at" in said.out and said.err.strip().splitlines()[-1].startswith("vigraph: diverged:")
    s = json.loads((out / "summary.json").read_text())
    assert s["diverged_at_s"] == s["divergence"]["at_s"] and "jumps 5.00 m" in s["divergence"]["why"]
    assert main(["run", str(ds), "--backend", "imu-only", "--out", str(tmp_path / "ok")]) == 0
    assert json.loads((tmp_path / "ok" / "summary.json").read_text())["diverged_at_s"] is None
    # a batch counts it failed
    matrix = tmp_path / "m.yaml"
    matrix.write_text(f"datasets:\n  - name: circle\n    path: {ds}\nbackends:\n  - name: bad\n    backend: test-diverging\n"
                      f"  - name: dr\n    backend: imu-only\n")
    assert main(["batch", str(matrix), "--out", str(tmp_path / "b"), "--workers", "1"]) == 1
    said = capsys.readouterr().out
    assert "1/2 runs finished" in said and "diverged at" in said
