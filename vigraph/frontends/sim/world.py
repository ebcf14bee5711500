"""Simulated worlds: landmarks on the surfaces of boxes (room walls, pillars) and the
visibility test against them (open3d RaycastingScene).

A box is given by its min and max corners; its six faces are its surfaces. A room's
landmarks lie on the inside of its walls (optionally floor and ceiling), a pillar's on its
outside faces. Occlusion: a landmark is hidden when the ray from the camera centre hits a
surface more than ``OCCLUSION_EPS`` before reaching it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# A hit this much (m, plus a relative part) before the landmark counts as occluding it:
# the landmark itself lies on a surface, so its own hit comes back at ~its distance.
OCCLUSION_EPS = 1e-3
OCCLUSION_REL = 1e-4


@dataclass(frozen=True, eq=False)
class World:
    """landmarks (L, 3) in W [m]; boxes: (min corner, max corner) pairs forming the mesh
    (empty = free space, no occlusion)."""

    landmarks: np.ndarray
    boxes: tuple = field(default_factory=tuple)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (V, 3), triangles (T, 3)) of all boxes."""
        verts, tris = [], []
        for lo, hi in self.boxes:
            v, t = box_mesh(np.asarray(lo, float), np.asarray(hi, float))
            tris.append(t + sum(len(x) for x in verts))
            verts.append(v)
        if not verts:
            return np.zeros((0, 3)), np.zeros((0, 3), int)
        return np.vstack(verts), np.vstack(tris)


def box_mesh(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """8 vertices and 12 triangles of an axis-aligned box."""
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = []
    for a, b, c, d in quads:
        tris += [(a, b, c), (a, c, d)]
    return v, np.array(tris)


def _faces(lo, hi, walls=True, floor=True, ceiling=True):
    """(axis, value, (a_lo, a_hi), (b_lo, b_hi), area) of the selected box faces."""
    out = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for value, is_low in ((lo[axis], True), (hi[axis], False)):
            if axis == 2 and ((is_low and not floor) or (not is_low and not ceiling)):
                continue
            if axis < 2 and not walls:
                continue
            r0 = (lo[others[0]], hi[others[0]])
            r1 = (lo[others[1]], hi[others[1]])
            out.append((axis, value, others, r0, r1, (r0[1] - r0[0]) * (r1[1] - r1[0])))
    return out


def sample_on_box(rng: np.random.Generator, n: int, lo, hi, walls=True, floor=True,
                  ceiling=True) -> np.ndarray:
    """n points uniformly (by area) on the chosen faces of a box."""
    faces = _faces(np.asarray(lo, float), np.asarray(hi, float), walls, floor, ceiling)
    areas = np.array([f[-1] for f in faces])
    which = rng.choice(len(faces), size=n, p=areas / areas.sum())
    pts = np.empty((n, 3))
    for k, (axis, value, others, r0, r1, _) in enumerate(faces):
        m = which == k
        cnt = int(m.sum())
        pts[m, axis] = value
        pts[m, others[0]] = rng.uniform(r0[0], r0[1], cnt)
        pts[m, others[1]] = rng.uniform(r1[0], r1[1], cnt)
    return pts


class Occluder:
    """Ray casting against a World's mesh; a no-op for free space."""

    def __init__(self, world: World):
        verts, tris = world.mesh()
        self._scene = None
        if len(tris):
            from ..._open3d import open3d
            o3d = open3d()
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                                o3d.core.Tensor(tris.astype(np.uint32)))
            self._scene = scene

    def distances(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance [m] along each unit ray (origins, directions (N, 3) in W) to the first
        surface, inf where none is hit (or the world is free space)."""
        if self._scene is None or len(origins) == 0:
            return np.full(len(origins), np.inf)
        from ..._open3d import open3d
        o3d = open3d()
        rays = np.hstack([origins, directions]).astype(np.float32)
        return self._scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)

    def visible(self, origin: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Boolean (N,): the segment origin -> point is not blocked by any surface."""
        if self._scene is None or len(points) == 0:
            return np.ones(len(points), bool)
        from ..._open3d import open3d
        o3d = open3d()
        d = points - origin
        dist = np.linalg.norm(d, axis=1)
        rays = np.hstack([np.broadcast_to(origin, d.shape), d / dist[:, None]]).astype(np.float32)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return hit >= dist - (OCCLUSION_EPS + OCCLUSION_REL * dist)
