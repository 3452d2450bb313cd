"""A thin adapter over Embree (embreex): build a BVH once, cast many rays, interpolate with barycentrics.

Embree works in float32; callers that need more precision recompute hit points in float64
from the returned triangle and barycentric coordinates (``p = (1-u-v) v0 + u v1 + v v2``).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh


@dataclass(frozen=True)
class Hits:
    """First hits of N rays. ``geom`` is -1 where the ray missed.

    geom, prim : (N,) int32 mesh index (order given to ``RayScene``) and triangle index in it.
    u, v : (N,) float64 barycentrics of corners 1 and 2; t : (N,) float64 ray parameter.
    """

    geom: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    t: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.geom >= 0

    def barycentric(self) -> np.ndarray:
        """(N, 3) weights of the three triangle corners."""
        return np.stack([1.0 - self.u - self.v, self.u, self.v], axis=1)


class RayScene:
    """Embree scene over a list of triangle meshes (vertices (V, 3), faces (F, 3)), in one frame."""

    def __init__(self, meshes: Sequence[tuple[np.ndarray, np.ndarray]]):
        self._scene = rtcore_scene.EmbreeScene()
        self._keep = []  # embree reads the buffers in place; keep them alive with the scene
        for vertices, faces in meshes:
            v = np.ascontiguousarray(vertices, dtype=np.float32)
            f = np.ascontiguousarray(faces, dtype=np.int32)
            self._keep.append((v, f))
            TriangleMesh(self._scene, v, f)
        self.n_meshes = len(self._keep)

    def first_hits(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Closest hit along each ray (origins, directions: (N, 3); directions need not be unit)."""
        if len(origins) == 0 or self.n_meshes == 0:
            n = len(origins)
            return Hits(np.full(n, -1, np.int32), np.full(n, -1, np.int32), np.zeros(n), np.zeros(n), np.full(n, np.inf))
        out = self._scene.run(np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(directions, np.float32), output=1)
        geom = out["geomID"].astype(np.int32)
        t = np.where(geom >= 0, out["tfar"].astype(np.float64), np.inf)
        return Hits(geom=geom, prim=out["primID"].astype(np.int32), u=out["u"].astype(np.float64),
                    v=out["v"].astype(np.float64), t=t)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, t_max: np.ndarray | float) -> np.ndarray:
        """(N,) bool: something lies on the ray between t = 0 and ``t_max``."""
        if len(origins) == 0 or self.n_meshes == 0:
            return np.zeros(len(origins), dtype=bool)
        dists = np.broadcast_to(np.asarray(t_max, np.float32), (len(origins),)).copy()
        out = self._scene.run(np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(directions, np.float32),
                              dists=dists, query="OCCLUDED")
        return out >= 0


def interpolate(corner_values: np.ndarray, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-corner values (F, 3, C) at hits (prim (N,), bary (N, 3))."""
    return np.einsum("nk,nkc->nc", bary, corner_values[prim])


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (N, 2) UVs (v = 1 at image row 0, wrapping) -> (N, 3) float64 in [0, 1]."""
    h, w = texture.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, x1 = np.mod(x0, w), np.mod(x0 + 1, w)
    y0, y1 = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    tex = texture.astype(np.float64) / 255.0
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bottom = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return top * (1 - fy) + bottom * fy
