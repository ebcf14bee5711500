"""Shared fixtures: a seeded rng, the shared real data folder, small simulated datasets."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

# The register of file outputs (vigraph.io.outputs) of this test session, not the user's;
# removed when the session ends (a session's folder was left in the system's temporary folder).
os.environ["VIGRAPH_STATE_DIR"] = _STATE_DIR = tempfile.mkdtemp(prefix="vigraph-test-state-")
atexit.register(shutil.rmtree, _STATE_DIR, True)

SHARED = Path(os.environ.get("VIGRAPH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with a reason when it is absent."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} (../shared/data is absent on a user's clone)")
    return p


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def circle_noise_free():
    from vigraph.config import SimConfig
    from vigraph.frontends.sim import simulate
    return simulate("msckf-circle", SimConfig(duration=10.0, noise=False), seed=3)


@pytest.fixture(scope="session")
def circle_dataset_dir(tmp_path_factory):
    """A small noisy msckf-circle dataset written to disk (ASL layout)."""
    from vigraph.config import SimConfig
    from vigraph.frontends.sim import simulate, write_dataset
    out = tmp_path_factory.mktemp("sim") / "circle"
    res = simulate("msckf-circle", SimConfig(duration=5.0), seed=7)
    write_dataset(res, out)
    return out, res


@pytest.fixture(scope="session")
def rendered_circle(tmp_path_factory):
    """A rendered msckf-circle dataset (6 s, 121 JPEG frames at quality 90, no tracks.csv), made
    once through the CLI; a test that changes it works on a copy."""
    from vigraph.cli import main
    out = tmp_path_factory.mktemp("rendered") / "circle"
    assert main(["simulate", "--scenario", "msckf-circle", "--duration", "6", "--render", "--out", str(out),
                 "--set", "camera.jpeg_quality=90"]) == 0
    return out
