"""A rendered dataset's images: every frame rendered (render.py), exposed (sensor.py), encoded
and written on its own, so the frames can be shared among worker processes.

Independence makes that exact: frame k's noise comes from its own stream (seeded by the
dataset's render seed and k), its gain from a walk drawn for all frames up front, its blur
steps from its own near depth (a coarse ray cast). The images are therefore the same for any
number of workers. A worker renders single-threaded (one ray-casting thread, one numba
thread): two such processes beat one process whose two-thread stages wait on each other
(measured in docs/images_e2e.md).
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Below this many frames the workers' start-up (an interpreter, the JIT cache, the textures)
# costs more than it saves.
MIN_FRAMES_FOR_WORKERS = 60


@dataclass(frozen=True)
class FrameJob:
    """Frame ``index``: its capture time [ns, IMU clock], stamp [ns, camera clock], log gain."""

    index: int
    capture_ns: int
    stamp_ns: int
    log_gain: float


class FrameWriter:
    """Renders, exposes and writes frames of one SimResult into ``out_dir`` (one per process).
    ``threads``: ray-casting and kernel threads (0: all cores); ``camera_index``: which camera
    of a rig (result.camera is that camera's; its sensor noise a stream of its own)."""

    def __init__(self, result, out_dir, threads: int = 0, camera_index: int = 0):
        from .render import Renderer, box_surfaces
        from .textures import make_textures
        if threads:
            import numba
            numba.set_num_threads(threads)
        cfg = result.config.camera
        seed = result.render_seed
        textures = make_textures(np.random.default_rng([seed, 1]), 8, cfg.texture, photo_dir=cfg.texture_dir)
        surfaces = box_surfaces(result.world, len(textures), np.random.default_rng([seed, 2]), cfg.aliased)
        self.renderer = Renderer(result.world, result.camera, textures, surfaces, cfg.texel_m, cfg.supersample,
                                 threads)
        self.result = result
        self.camera_index = camera_index
        self.out_dir = Path(out_dir)
        noisy = result.config.noise
        self.noisy = noisy
        self.exposure = cfg.exposure_ms * 1e-3 if noisy else 0.0
        self.line_delay = cfg.line_delay_us * 1e-6 if noisy else 0.0
        self.quality = cfg.jpeg_quality if noisy else 0

    def __call__(self, job: FrameJob) -> tuple[int, str]:
        """Write frame ``job``: returns (stamp [ns], file name)."""
        from .render import blur_steps, render_frame, row_poses
        from .sensor import encode_image, expose
        res, cfg = self.result, self.result.config.camera
        n = 1
        if self.exposure > 0:
            R, p = row_poses(res.motion, res.camera.T_B_C, np.array([job.capture_ns]))
            n = blur_steps(res.motion, res.camera, job.capture_ns, self.exposure,
                           self.renderer.near_depth(R[0], p[0]), cfg.blur_subframes)
        img, _ = render_frame(self.renderer, res.motion, job.capture_ns, self.exposure, n, self.line_delay,
                              depth=False)
        key = [res.render_seed, 3, job.index] + ([self.camera_index] if self.camera_index else [])
        rng = np.random.default_rng(key)
        data, ext = encode_image(expose(img, cfg, job.log_gain, rng, self.noisy), self.quality)
        name = f"{job.stamp_ns}.{ext}"
        (self.out_dir / name).write_bytes(data)
        return job.stamp_ns, name


_WORKER: FrameWriter | None = None


def _start_worker(result, out_dir, camera_index: int = 0) -> None:
    global _WORKER
    _WORKER = FrameWriter(result, out_dir, threads=1, camera_index=camera_index)


def _work(job: FrameJob) -> tuple[int, str]:
    return _WORKER(job)


def default_workers() -> int:
    """Worker processes for rendering: one per core, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


def render_images(result, out_dir, progress: bool = False, workers: int | None = None,
                  camera_index: int = 0) -> list[tuple[int, str]]:
    """Render, expose and write every frame of a SimResult whose config has camera.render into
    ``out_dir`` (cam0/data): <stamp>.png or .jpg, on ``workers`` processes (default: one per
    core; in this process for short sequences). ``camera_index`` k > 0: camera k of the rig
    (result.rig[k - 1]'s camera, the same scene and exposure, its own sensor noise). Returns
    [(stamp [ns], file name)] in order."""
    if camera_index:  # its camera, and its instants (an unsynchronised rig's later by its delay)
        import dataclasses

        from . import rig_delay_ns
        late = rig_delay_ns(result.config.camera, camera_index)
        result = dataclasses.replace(result, camera=result.rig[camera_index - 1][0],
                                     capture_t_ns=result.capture_t_ns + late, frame_t_ns=result.frame_t_ns + late)
    from .sensor import gain_walk

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = result.config.camera
    n = len(result.frame_t_ns)
    gains = gain_walk(n, cfg, np.random.default_rng([result.render_seed, 4]), result.config.noise)
    jobs = [FrameJob(k, int(result.capture_t_ns[k]), int(result.frame_t_ns[k]), float(gains[k])) for k in range(n)]
    workers = default_workers() if workers is None else max(1, int(workers))
    if workers == 1 or n < MIN_FRAMES_FOR_WORKERS:
        writer = FrameWriter(result, out_dir, camera_index=camera_index)
        it = jobs
        if progress:
            from ...progress import bar
            it = bar(jobs, desc="rendering" + (f" cam{camera_index}" if camera_index else ""))
        return [writer(job) for job in it]
    from ...process_pool import WorkerPool
    # spawn, not fork: the parent may already run open3d's and numba's thread pools; Ctrl-C
    # stops the workers with the command (vigraph/process_pool.py)
    with _main_not_reimported(), WorkerPool(workers, _start_worker, (result, out_dir, camera_index)) as pool:
        it = pool.map(_work, jobs, chunksize=8)
        if progress:
            from ...progress import bar
            it = bar(it, desc="rendering" + (f" cam{camera_index}" if camera_index else ""), total=n)
        return list(it)


@contextlib.contextmanager
def _main_not_reimported():
    """Spawned workers need nothing of the caller's script, but multiprocessing would run it
    again in each of them (a script without an ``if __name__ == "__main__"`` guard would
    simulate and render recursively): hide the main module's file while they start."""
    main = sys.modules.get("__main__")
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if main is not None and k in main.__dict__}
    try:
        if "__file__" in saved:
            del main.__dict__["__file__"]
        if "__spec__" in saved and not str(getattr(saved["__spec__"], "name", "")).startswith("vigraph."):
            main.__dict__["__spec__"] = None  # a module run with -m is re-imported by name
        yield
    finally:
        if main is not None:
            main.__dict__.update(saved)
