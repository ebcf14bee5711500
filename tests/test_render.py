"""The rendering simulator against geometry: a checker corner lands where the camera model
projects it, rolling-shutter rows are at their own times, blur grows with speed; the sensor's
flaws (noise, clocks, IMU stamps) and the rendered dataset through `vigraph run`."""

import json

import numpy as np
import pytest

from vigraph.camera import project
from vigraph.config import SimConfig, with_values
from vigraph.frontends.sim import simulate
from vigraph.frontends.sim.calibrations import camera_model
from vigraph.frontends.sim.render import Renderer, Surfaces, box_surfaces, render_frame
from vigraph.frontends.sim.sensor import expose, frame_capture_times, gain_walk, imu_sample_times
from vigraph.frontends.sim.textures import checker_texture, make_textures
from vigraph.frontends.sim.world import World

# The bar for a rendered checker corner against its projection.
CORNER_PX = 0.3


def wall_scene(texture_size=1024, squares=8, texel=0.004):
    """A 6 m room whose faces all carry one checker texture at offset 0 (texture coordinates
    = world coordinates / texel along the face's axes)."""
    world = World(np.zeros((0, 3)), ((np.array([-3.0, -3.0, -3.0]), np.array([3.0, 3.0, 3.0])),))
    surf = box_surfaces(world, 1, np.random.default_rng(0))
    F = len(surf.origin)
    surf = Surfaces(surf.vertices, surf.triangles, surf.tri_face, surf.origin, surf.u, surf.v, surf.normal,
                    np.zeros(F, int), np.zeros((F, 2)), np.ones(F))
    return world, surf, checker_texture(texture_size, squares)[None], texel


@pytest.mark.parametrize("model", ["euroc", "tumvi"])
def test_checker_corners_are_where_the_camera_model_projects_them(model):
    import cv2
    world, surf, tex, texel = wall_scene()
    cam = camera_model(model, 20.0)
    r = Renderer(world, cam, tex, surf, texel)
    # the camera 2 m in front of the wall x = 3 (looking along +x, slightly turned)
    from vigraph.geometry import so3_exp
    R_W_C = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]) @ so3_exp([0.05, -0.08, 0.03])
    p_W_C = np.array([1.0, 0.13, -0.07])
    img, depth = r.irradiance(R_W_C, p_W_C)
    q = 1024 // 8 * texel  # one square [m]
    # the wall x = 3: its texture axes are world y and z from the room's min corner (-3, -3)
    ys, zs = np.meshgrid(np.arange(-3.0, 3.0 + 1e-9, q), np.arange(-3.0, 3.0 + 1e-9, q))
    P = np.stack([np.full(ys.size, 3.0), ys.ravel(), zs.ravel()], 1)
    ray = P - p_W_C
    # corners seen within 60 deg of the wall's normal (at grazing incidence a fisheye squeezes
    # a square into a few pixels and the corner detector, not the renderer, is what fails)
    P = P[ray[:, 0] / np.linalg.norm(ray, axis=1) > 0.5]
    p_C = (P - p_W_C) @ R_W_C
    uv = project(cam, p_C[p_C[:, 2] > 0.3])
    inside = (uv[:, 0] > 20) & (uv[:, 0] < cam.width - 20) & (uv[:, 1] > 20) & (uv[:, 1] < cam.height - 20)
    uv = uv[inside]
    assert len(uv) >= 8
    gray = np.ascontiguousarray(img, np.float32)
    found = cv2.cornerSubPix(gray, uv.astype(np.float32).reshape(-1, 1, 2).copy(), (5, 5), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)).reshape(-1, 2)
    err = np.linalg.norm(found - uv, axis=1)
    assert np.median(err) < CORNER_PX / 3 and err.max() < CORNER_PX, err


def test_rolling_shutter_rows_are_at_their_own_times():
    sim = simulate("msckf-circle", SimConfig(duration=1.0), seed=1)
    r = Renderer(sim.world, sim.camera, make_textures(np.random.default_rng(0), 2, size=256),
                 box_surfaces(sim.world, 2, np.random.default_rng(1)))
    t = int(sim.frame_t_ns[5])
    delay = 40e-6
    rs, _ = render_frame(r, sim.motion, t, line_delay_s=delay)
    gs0, _ = render_frame(r, sim.motion, t)
    for row in (0, 100, 300, 479):
        gs, _ = render_frame(r, sim.motion, t + int(round(row * delay * 1e9)))
        np.testing.assert_allclose(rs[row], gs[row], atol=1e-6)
    assert np.abs(rs[400] - gs0[400]).mean() > 0.01  # a late row is not the stamp's


def test_motion_blur_grows_with_speed():
    def sharpness(speed, exposure):
        cfg = with_values(SimConfig(duration=1.0), {"circle.speed": speed, "circle.wobble_deg": 0.0})
        sim = simulate("msckf-circle", cfg, seed=1)
        r = Renderer(sim.world, sim.camera, make_textures(np.random.default_rng(0), 2, size=512),
                     box_surfaces(sim.world, 2, np.random.default_rng(1)))
        img, _ = render_frame(r, sim.motion, int(sim.frame_t_ns[10]), exposure, 8)
        return np.mean(np.abs(np.diff(img, axis=1)))
    sharp = sharpness(1.0, 0.0)
    slow, fast = sharpness(1.0, 0.01), sharpness(3.0, 0.01)
    assert fast < slow < sharp


def test_image_sensor_noise_matches_the_photon_model():
    cfg = with_values(SimConfig(), {"camera.full_well_e": 4000.0, "camera.read_noise_e": 10.0}).camera
    img = expose(np.full((200, 200), 0.5, np.float32), cfg, 0.0, np.random.default_rng(0)).astype(float)
    expected = np.sqrt(0.5 * 4000 + 10 ** 2) / 4000 * 255
    assert abs(img.std() - expected) < 0.1 * expected and abs(img.mean() - 127.5) < 1
    clean = expose(np.full((4, 4), 0.5, np.float32), SimConfig().camera, 0.0, np.random.default_rng(0))
    assert np.all(clean == 128)
    walk = gain_walk(500, with_values(SimConfig(), {"camera.gain_jitter": 0.05}).camera, np.random.default_rng(1))
    assert np.all(np.abs(walk) <= 0.5) and walk.std() > 0.05 and np.all(gain_walk(5, cfg, None) == 0)


def test_clocks_jitter_drops_offset_and_imu_duplicates():
    cam = with_values(SimConfig(), {"camera.frame_jitter_ms": 2.0, "camera.frame_drop_rate": 0.1}).camera
    t = frame_capture_times(0, 60.0, 20.0, cam, np.random.default_rng(0))
    d = np.diff(t) * 1e-9
    assert 0.85 * 1200 < len(t) < 0.95 * 1200 and np.all(d > 0)
    assert np.std(d[d < 0.075]) > 1e-3  # irregular spacing
    imu = with_values(SimConfig(), {"imu.rate_jitter": 0.05, "imu.duplicate_rate": 0.02}).imu
    ti = imu_sample_times(0, 10.0, 200.0, imu, np.random.default_rng(0))
    di = np.diff(ti)
    assert np.all(di > 0) and 20 < np.sum(di == 1000) < 60
    sim = simulate("msckf-circle", with_values(SimConfig(duration=2.0), {"camera.time_offset_s": 0.015}), seed=1)
    np.testing.assert_array_equal(sim.capture_t_ns - sim.frame_t_ns, 15_000_000)
    assert sim.tracks.frame_t_ns[0] == sim.frame_t_ns[0]


@pytest.mark.slow  # 75 s: two renderings of 65 frames
def test_images_do_not_depend_on_the_number_of_workers(tmp_path):
    from vigraph.frontends.sim.images import render_images
    cfg = with_values(SimConfig(duration=3.2), {"preset": "realistic", "camera.exposure_ms": 6.0})
    sim = simulate("msckf-circle", cfg, seed=4)
    one = render_images(sim, tmp_path / "a", workers=1)
    two = render_images(sim, tmp_path / "b", workers=2)
    assert one == two and len(one) >= 60
    for _, name in one[::20]:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_rendered_dataset_runs_from_images(tmp_path, rendered_circle):
    """`vigraph simulate --render` writes images (no tracks.csv) that `vigraph run` tracks."""
    from vigraph.cli import main
    out = rendered_circle
    cam0 = out / "mav0" / "cam0"
    assert not (cam0 / "tracks.csv").exists() and (out / "mav0" / "scene.ply").exists()
    files = sorted((cam0 / "data").iterdir())
    assert len(files) == 121 and files[0].suffix == ".jpg"
    assert main(["run", str(out), "--backend", "msckf", "--out", str(tmp_path / "r")]) == 0
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["features"]["source"] == "KLT tracker" and s["features"]["features_per_frame"] > 100
    from vigraph.eval import evaluate
    from vigraph.io.dataset import read_dataset
    from vigraph.io.states import read_states
    ev = evaluate(read_states(tmp_path / "r" / "states.csv"), read_dataset(out).ground_truth, "posyaw")
    assert ev.metrics["ate_pct_of_distance"] < 1.0


def _interrupt(tmp_path, wait_for, twice: bool):
    """`vigraph simulate --render` on worker processes, Ctrl-C'd (SIGINT to its process group, as
    a terminal sends it) once ``wait_for()`` holds: (exit code, stderr, live processes left in the
    group, what is left in tmp_path)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    p = subprocess.Popen([sys.executable, "-m", "vigraph.cli", "simulate", "--scenario", "msckf-circle",
                          "--duration", "4", "--render", "--out", str(tmp_path / "X")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         # as from a terminal: a test run started in the background (`pytest &`, a CI
                         # script) has SIGINT ignored, and a child would inherit that
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not wait_for() and p.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGINT)
    if twice:
        time.sleep(0.2)
        with contextlib_suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    live = []
    for _ in range(100):  # the workers' exit is immediate; zombies awaiting their reaper are not alive
        out = subprocess.run(["ps", "-o", "stat=", "-g", str(p.pid)], capture_output=True, text=True).stdout
        live = [s for s in out.split() if not s.startswith("Z")]
        if not live:
            break
        time.sleep(0.05)
    return p.returncode, err, live, sorted(x.name for x in tmp_path.iterdir())


def contextlib_suppress(*exc):
    import contextlib
    return contextlib.suppress(*exc)


@pytest.mark.parametrize("when, twice", [("early", False), ("rendering", True)])
def test_ctrl_c_while_rendering_stops_everything(tmp_path, when, twice):
    """Ctrl-C (once, or twice) during `simulate --render`: one line, exit 130, no worker left,
    no output folder (not even the half-written one beside it)."""
    import time
    start = time.time()

    def ready():
        if when == "early":
            return time.time() - start > 1.0
        return any(tmp_path.glob(".X.*/mav0/cam0/data/*.png"))  # the workers write frames

    code, err, live, left = _interrupt(tmp_path, ready, twice)
    assert (code, err) == (130, "vigraph: interrupted\n")
    assert live == [] and left == []


def test_an_aliased_world_shows_two_boxes_alike_and_draws_as_without():
    """camera.aliased: every face the same texture from its corner, so two boxes of one size in
    different places look the same from the same relative pose (perceptual aliasing for the
    loop closure's tests); the random draws are those of the world without it."""
    from vigraph.frontends.sim.textures import make_textures
    lo_a, lo_b = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 30.0])  # (each out of the other's view)
    world = World(np.zeros((0, 3)), tuple((lo, lo + [1.0, 1.0, 1.0]) for lo in (lo_a, lo_b)))
    plain = box_surfaces(world, 4, np.random.default_rng(3))
    aliased = box_surfaces(world, 4, np.random.default_rng(3), aliased=True)
    assert len(set(plain.texture.tolist())) > 1 and set(aliased.texture.tolist()) == {0}
    assert np.array_equal(plain.vertices, aliased.vertices) and np.array_equal(plain.origin, aliased.origin)
    cam = camera_model("euroc", 20.0)
    tex = make_textures(np.random.default_rng(0), 4, size=256)
    R_W_C = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # looking along +x
    seen = {}
    for name, surf in (("plain", plain), ("aliased", aliased)):
        r = Renderer(world, cam, tex, surf, 0.004)
        seen[name] = [r.irradiance(R_W_C, lo + [-1.5, 0.5, 0.5])[0] for lo in (lo_a, lo_b)]
    a, b = seen["aliased"]
    assert np.std(a) > 0.02 and np.abs(a - b).max() < 1e-3
    a, b = seen["plain"]
    assert np.abs(a - b).mean() > 0.01
