"""The renderer's per-ray kernels (numba): numpy spent ~150 ms per 752x480 frame on the
temporaries of a dozen per-pixel operations, the kernels ~10 ms (docs/images_e2e.md). One
implementation of each; the equations are in render.py's docstring."""

from __future__ import annotations

import numpy as np
from numba import config, njit, prange

# numba probes TBB first and warns about the older TBB open3d ships; its own work queue is as
# fast on two cores and never warns.
config.THREADING_LAYER = "workqueue"


@njit(parallel=True, cache=True)
def make_rays(rays_C, R, p, per_pose, out):
    """out[i] = (p_k, R_k rays_C[i]) as float32 (N, 6), pose k = i // per_pose (R (K, 3, 3),
    p (K, 3)): one pose for the whole image, or one per row (rolling shutter)."""
    n = rays_C.shape[0]
    for i in prange(n):
        k = i // per_pose
        for a in range(3):
            out[i, a] = p[k, a]
            out[i, 3 + a] = R[k, a, 0] * rays_C[i, 0] + R[k, a, 1] * rays_C[i, 1] + R[k, a, 2] * rays_C[i, 2]


@njit(cache=True, inline="always", fastmath=True)
def _bilinear(tex, base, size, k, tx, ty, level):
    scale = 1.0 / (1 << level)
    x = tx * scale - 0.5
    y = ty * scale - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    m = size - 1  # sizes are powers of two: & wraps negative indices too
    xi = int(x0) & m
    yi = int(y0) & m
    xj = (xi + 1) & m
    yj = (yi + 1) & m
    o = base + k * size * size
    a = np.float32(tex[o + yi * size + xi])
    b = np.float32(tex[o + yi * size + xj])
    c = np.float32(tex[o + yj * size + xi])
    d = np.float32(tex[o + yj * size + xj])
    top = a + fx * (b - a)
    bot = c + fx * (d - c)
    return (top + fy * (bot - top)) * np.float32(1.0 / 255.0)


@njit(parallel=True, cache=True, fastmath=True)
def shade(rays, t_hit, prim, miss, pixel_angle, tri_face, origin, u, v, normal, texture, offset, gain,
          texel, tex, level_base, level_size, out):
    """out[i] = the trilinearly filtered texture at ray i's hit (0 where it missed)."""
    n = rays.shape[0]
    top = level_base.shape[0] - 1
    inv_texel = 1.0 / texel
    for i in prange(n):
        if prim[i] == miss:
            out[i] = 0.0
            continue
        f = tri_face[prim[i]]
        t = t_hit[i]
        tx = offset[f, 0]
        ty = offset[f, 1]
        cos = 0.0
        for a in range(3):
            d = rays[i, 3 + a]
            rel = rays[i, a] + t * d - origin[f, a]
            tx += rel * u[f, a] * inv_texel
            ty += rel * v[f, a] * inv_texel
            cos += d * normal[f, a]
        cos = max(abs(cos), 0.05)
        footprint = t * pixel_angle[i] * inv_texel / cos
        level = min(np.log2(footprint), top) if footprint > 1.0 else 0.0
        l0 = int(level)
        frac = level - l0
        k = texture[f]
        val = _bilinear(tex, level_base[l0], level_size[l0], k, tx, ty, l0)
        if l0 < top and frac > 1e-3:
            val2 = _bilinear(tex, level_base[l0 + 1], level_size[l0 + 1], k, tx, ty, l0 + 1)
            val = val + frac * (val2 - val)
        out[i] = val * gain[f]
