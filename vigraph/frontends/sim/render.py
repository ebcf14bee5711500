"""Rendered camera images of a simulated world (ray casting with open3d), with lens distortion,
mip-mapped textures, and the time structure of a real sensor (exposure, rolling shutter).

Geometry. Every pixel (u, v) of the camera model has its own unit ray r_C(u, v) =
unproject(u, v) (radtan or equidistant: the undistorted ray of that raw pixel), computed once;
at camera pose (R_W_C, p_W_C) the ray is p_W_C + t R_W_C r_C, cast against the world's
triangles (open3d RaycastingScene). A hit on face f at x_W gets the texture coordinates
s = (x_W - o_f) . u_f / texel + offset_f (and t likewise with v_f), in texels of the face's
periodic texture.

Filtering. A ray's footprint on the surface is about d * a_px / |cos(incidence)| metres
(d the hit distance, a_px the pixel's angular size from the neighbouring rays), i.e.
footprint / texel texels; the texture is sampled trilinearly between the two mip levels
around log2(footprint) (each bilinearly), which anti-aliases distant and grazing surfaces at
the cost of one ray per pixel (DESIGN of the simulator: casting 4x the rays for 2x2
supersampling costs 4x; ``supersample`` does it anyway, for tests).

Time. A frame stamped t (the IMU clock) exposes row r over [t_r - e/2, t_r + e/2] with
t_r = t + r * line_delay (rolling shutter; 0 = global shutter) and e the exposure time; with
motion blur the image is the mean of ``subframes`` renders spread over the exposure, each row
at its own pose. The pose of each (row, sub-frame) is the motion's at that time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...camera import unproject
from ...types import CameraModel
from .motion import SplineMotion
from .textures import mipmaps
from .world import World, box_mesh

MISS = np.uint32(0xFFFFFFFF)  # open3d's primitive id of a ray that hits nothing


@dataclass(frozen=True, eq=False)
class Surfaces:
    """The textured faces of a world: per triangle its face (tri_face (T,)), per face its
    origin, texture axes u and v (unit, in W), normal, texture index, texel offset (2,) and
    brightness gain."""

    vertices: np.ndarray
    triangles: np.ndarray
    tri_face: np.ndarray
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    texture: np.ndarray
    offset: np.ndarray
    gain: np.ndarray


def box_surfaces(world: World, n_textures: int, rng: np.random.Generator, aliased: bool = False) -> Surfaces:
    """The six faces of every box of the world (two triangles each), each with a random
    texture, offset and gain (0.55-1.0: surfaces of a room are not equally lit). ``aliased``:
    every face the first texture at one offset and gain instead (perceptual aliasing: a face's
    pattern starts at its corner, so boxes look alike and a wall repeats every texture period;
    the random draws are made as without, so the rest of the rendering is the same)."""
    verts, tris, tri_face = [], [], []
    origin, u, v, normal = [], [], [], []
    n_v = 0
    for lo, hi in world.boxes:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        bv, bt = box_mesh(lo, hi)
        for q in range(6):  # box_mesh's quads are triangles (2q, 2q+1)
            t = bt[2 * q]
            p0, p1, p2 = bv[t]
            n = np.cross(p1 - p0, p2 - p0)
            n /= np.linalg.norm(n)
            axis = int(np.argmax(np.abs(n)))
            a, b = [k for k in range(3) if k != axis]
            e = np.eye(3)
            origin.append(lo.copy())
            u.append(e[a])
            v.append(e[b])
            normal.append(n)
            tri_face += [len(origin) - 1, len(origin) - 1]
        verts.append(bv)
        tris.append(bt + n_v)
        n_v += len(bv)
    F = len(origin)
    texture, offset, gain = rng.integers(0, n_textures, F), rng.uniform(0, 4096, (F, 2)), rng.uniform(0.55, 1.0, F)
    if aliased:
        texture, offset, gain = np.zeros_like(texture), np.zeros_like(offset), np.full_like(gain, 0.8)
    return Surfaces(np.vstack(verts), np.vstack(tris), np.array(tri_face), np.array(origin), np.array(u),
                    np.array(v), np.array(normal), texture, offset, gain)


class Renderer:
    """Renders a world's textured surfaces as seen by ``camera`` (module docstring).
    ``textures`` (K, S, S) periodic in [0, 1]; ``texel_m`` the size of a texel on the
    surfaces [m]; ``supersample`` n: n x n rays per pixel (1: one ray, mip-mapping only)."""

    def __init__(self, world: World, camera: CameraModel, textures: np.ndarray, surfaces: Surfaces,
                 texel_m: float = 0.006, supersample: int = 1, threads: int = 0):
        from ..._open3d import open3d
        o3d = open3d()
        self.o3d = o3d
        self.threads = int(threads)  # ray-casting threads (0: all)
        self.cam = camera
        self.surf = surfaces
        self.texel = float(texel_m)
        levels = mipmaps(textures)
        # all levels in one flat array (the kernels index level l of texture k at
        # level_base[l] + k * size_l^2), 8 bits a texel as a camera's: a quarter of the memory
        # traffic of float32 for the kernel's random reads
        self.level_size = np.array([lv.shape[-1] for lv in levels], np.int64)
        self.level_base = np.concatenate([[0], np.cumsum([lv.size for lv in levels])[:-1]]).astype(np.int64)
        self.tex_flat = np.clip(np.rint(np.concatenate([lv.ravel() for lv in levels]) * 255), 0, 255).astype(np.uint8)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(surfaces.vertices.astype(np.float32)),
                            o3d.core.Tensor(surfaces.triangles.astype(np.uint32)))
        self.scene = scene
        W, H, n = camera.width, camera.height, max(1, int(supersample))
        self.n_sub = n
        uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        centre = unproject(camera, np.stack([uu.ravel(), vv.ravel()], 1)).reshape(H, W, 3)
        if n == 1:
            self.rays_C = centre.reshape(-1, 3)
        else:
            ox, oy = np.meshgrid((np.arange(n) + 0.5) / n - 0.5, (np.arange(n) + 0.5) / n - 0.5)
            # rays ordered (row, column, sub-sample): row r's rays are a contiguous block
            uv = np.stack([uu[:, :, None, None] + ox, vv[:, :, None, None] + oy], -1).reshape(-1, 2)
            self.rays_C = unproject(camera, uv)
        # a pixel's angular size: the angle to its neighbour in the row
        nb = np.concatenate([centre[:, 1:], centre[:, -2:-1]], axis=1)
        ang = np.arccos(np.clip(np.sum(nb * centre, 2), -1, 1)).ravel()
        self.pixel_angle = np.repeat(ang, n * n).astype(np.float32)
        self._rays = np.empty((len(self.rays_C), 6), np.float32)
        self._value = np.empty(len(self.rays_C), np.float32)

    def near_depth(self, R_W_C: np.ndarray, p_W_C: np.ndarray, grid: int = 16) -> float:
        """The 5th percentile [m] of the hit distances over a grid x grid/1.6 sample of the
        image's rays (what the nearest surfaces' image motion scales with), 1 m if none hits."""
        H, W = self.cam.height, self.cam.width
        n = self.n_sub
        rows = np.linspace(0, H - 1, max(2, int(grid / 1.6))).astype(int)
        cols = np.linspace(0, W - 1, grid).astype(int)
        idx = ((rows[:, None] * W + cols[None, :]) * n * n).ravel()
        d = self.rays_C[idx] @ np.asarray(R_W_C).T
        rays = np.hstack([np.broadcast_to(p_W_C, d.shape), d]).astype(np.float32)
        t = self.scene.cast_rays(self.o3d.core.Tensor(rays), nthreads=self.threads)["t_hit"].numpy()
        t = t[np.isfinite(t)]
        return float(np.percentile(t, 5)) if t.size else 1.0

    @property
    def rays_per_row(self) -> int:
        """Rays of one image row (width x supersample^2)."""
        return self.cam.width * self.n_sub ** 2

    def irradiance(self, R_W_C: np.ndarray, p_W_C: np.ndarray, depth: bool = True
                   ) -> tuple[np.ndarray, np.ndarray | None]:
        """(image (H, W) in [0, 1], depth (H, W) [m] along the ray, inf where nothing was hit,
        or None unless ``depth``) for one camera pose, or one pose per row (R_W_C (H, 3, 3),
        p_W_C (H, 3))."""
        from .render_kernels import make_rays, shade
        H, W, n = self.cam.height, self.cam.width, self.n_sub
        R = np.ascontiguousarray(np.reshape(R_W_C, (-1, 3, 3)), np.float64)
        p = np.ascontiguousarray(np.reshape(p_W_C, (-1, 3)), np.float64)
        per_pose = len(self.rays_C) if len(R) == 1 else self.rays_per_row
        rays, value = self._rays, self._value  # reused: fresh 10 MB a frame cost page faults
        make_rays(self.rays_C, R, p, per_pose, rays)
        hit = self.scene.cast_rays(self.o3d.core.Tensor.from_numpy(rays), nthreads=self.threads)
        t = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy()
        s = self.surf
        shade(rays, t, prim, MISS, self.pixel_angle, s.tri_face, s.origin, s.u, s.v, s.normal, s.texture,
              s.offset, s.gain, self.texel, self.tex_flat, self.level_base, self.level_size, value)
        img = value.reshape(H, W, n * n).mean(axis=2) if n > 1 else value.reshape(H, W).copy()
        if not depth:
            return img, None
        return img, np.where(prim != MISS, t, np.inf).reshape(H, W, n * n)[..., 0]


def row_poses(motion: SplineMotion, T_B_C: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_W_C (N, 3, 3), p_W_C (N, 3)) of the camera at times t_ns (N,) [ns]."""
    t = motion.t_rel(t_ns)
    R_W_B = motion.rotation(t)
    p_W_B = motion.position(t)
    return R_W_B @ T_B_C[:3, :3], p_W_B + R_W_B @ T_B_C[:3, 3]


def blur_steps(motion: SplineMotion, cam: CameraModel, t_ns: int, exposure_s: float, depth_m: float,
               max_steps: int) -> int:
    """Sub-frames a blurred frame needs: the image motion over the exposure [px] (rotation
    angle times the focal length plus translation times focal length over the near depth
    ``depth_m``) in steps of at most half a pixel, between 2 and ``max_steps``."""
    if exposure_s <= 0 or max_steps < 2:
        return 1
    half = int(round(exposure_s * 0.5e9))
    R, p = row_poses(motion, cam.T_B_C, np.array([t_ns - half, t_ns + half]))
    from ...geometry import so3_log
    f = max(cam.fx, cam.fy)
    px = np.linalg.norm(so3_log(R[0].T @ R[1])) * f + np.linalg.norm(p[1] - p[0]) * f / max(depth_m, 0.1)
    return int(np.clip(np.ceil(2.0 * px) + 1, 2, max_steps))


def render_frame(renderer: Renderer, motion: SplineMotion, t_ns: int, exposure_s: float = 0.0,
                 subframes: int = 1, line_delay_s: float = 0.0, depth: bool = True
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """(irradiance (H, W), depth (H, W) or None unless ``depth``) of the frame captured at t_ns
    [ns, IMU clock]: the mean of ``subframes`` renders spread evenly over the exposure (centred
    on each row's time), row r at t_ns + r * line_delay_s (module docstring). Depth is that of
    the middle sub-frame."""
    cam = renderer.cam
    H = cam.height
    n = max(1, int(subframes)) if exposure_s > 0 else 1
    offs = [0.0] if n == 1 else list((np.arange(n) / (n - 1) - 0.5) * exposure_s)
    rows = np.arange(H) * line_delay_s
    acc, out_depth = None, None
    for i, dt in enumerate(offs):
        if line_delay_s > 0:
            t_rows = t_ns + np.round((rows + dt) * 1e9).astype(np.int64)
            R, p = row_poses(motion, cam.T_B_C, t_rows)
        else:
            R, p = row_poses(motion, cam.T_B_C, np.array([t_ns + int(round(dt * 1e9))]))
            R, p = R[0], p[0]
        img, d = renderer.irradiance(R, p, depth and i == len(offs) // 2)
        acc = img if acc is None else acc + img
        if d is not None:
            out_depth = d
    return acc / len(offs), out_depth


def write_ply(path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """An ASCII PLY mesh (the rendered scene's geometry, in W [m])."""
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(f"ply\nformat ascii 1.0\ncomment vigraph simulator scene (world frame, metres)\n"
                 f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
                 f"element face {len(triangles)}\nproperty list uchar int vertex_indices\nend_header\n")
        fh.writelines(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in vertices)
        fh.writelines(f"3 {a} {b} {c}\n" for a, b, c in triangles)
