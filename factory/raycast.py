"""A thin adapter over Embree (embreex): build a BVH once, cast many rays, interpolate with barycentrics.

Embree works in float32; callers that need more precision recompute hit points in float64
from the returned triangle and barycentric coordinates (``p = (1-u-v) v0 + u v1 + v v2``).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh


@dataclass(frozen=True)
class Hits:
    """First hits of N rays. ``geom`` is -1 where the ray missed.

    geom, prim : (N,) int32 mesh index (order given to ``RayScene``) and triangle index in it.
    u, v : (N,) float32 barycentrics of corners 1 and 2; t : (N,) float32 ray parameter (inf on a miss).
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
        """(N, 3) float32 weights of the three triangle corners."""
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
            return Hits(np.full(n, -1, np.int32), np.full(n, -1, np.int32), np.zeros(n, np.float32),
                        np.zeros(n, np.float32), np.full(n, np.inf, np.float32))
        out = self._scene.run(np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(directions, np.float32), output=1)
        geom = out["geomID"]
        t = out["tfar"]
        t[geom < 0] = np.inf
        return Hits(geom=geom, prim=out["primID"], u=out["u"], v=out["v"], t=t)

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
    corners = corner_values[prim]
    return bary[:, 0:1] * corners[:, 0] + bary[:, 1:2] * corners[:, 1] + bary[:, 2:3] * corners[:, 2]


REMAP_ROW = 4096


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (N, 2) UVs (v = 1 at image row 0, u wrapping) -> (N, 3) float32 in [0, 1].

    Uses OpenCV's remap (vectorised, wraps at the border); it takes maps of at most 32k columns,
    so the N lookups are laid out in rows of ``REMAP_ROW``.
    """
    h, w = texture.shape[:2]
    n = len(uv)
    rows = max(1, -(-n // REMAP_ROW))
    map_x = np.zeros(rows * REMAP_ROW, np.float32)
    map_y = np.zeros(rows * REMAP_ROW, np.float32)
    map_x[:n] = np.mod(uv[:, 0], 1.0) * w - 0.5
    map_y[:n] = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    out = cv2.remap(np.ascontiguousarray(texture[..., :3]), map_x.reshape(rows, REMAP_ROW), map_y.reshape(rows, REMAP_ROW),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n].astype(np.float32) * np.float32(1.0 / 255.0)
