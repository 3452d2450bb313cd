"""The object type every stage shares: a triangle mesh in metres, in the BOP object frame."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError

from factory.raycast import interpolate, sample_texture


@dataclass(frozen=True)
class ModelInfo:
    """BOP ``models_info`` entry, in metres: diameter, bbox minimum and size per axis."""

    diameter: float
    min: np.ndarray  # (3,) float64
    size: np.ndarray  # (3,) float64

    def to_bop(self) -> dict:
        """The ``models_info.json`` record in millimetres (symmetries added by the writer)."""
        mn, sz = self.min * 1000.0, self.size * 1000.0
        return {
            "diameter": float(self.diameter * 1000.0),
            "min_x": float(mn[0]), "min_y": float(mn[1]), "min_z": float(mn[2]),
            "size_x": float(sz[0]), "size_y": float(sz[1]), "size_z": float(sz[2]),
        }


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A prepared object model.

    vertices : (V, 3) float64, metres, object frame (origin at the bbox centre, z up).
    faces : (F, 3) int64, counter-clockwise seen from outside.
    corner_uv : (F, 3, 2) float64 or None; texture coordinates per face corner, so a UV seam
        never splits the geometry (vertex i is one point of the surface).
    texture : (H, W, 3) uint8 RGB or None; image row 0 is v = 1 (OpenGL convention).
    vertex_colors : (V, 3) uint8 or None; used where there is no texture.
    symmetries_discrete : (K, 4, 4) float64, metres; ``T`` with ``model(T p) == model(p)``.
    symmetries_continuous : ({"axis": (3,), "offset": (3,) metres}, ...).
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    corner_uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: tuple = ()
    source: str = ""

    def __post_init__(self):
        for name in ("vertices", "faces", "corner_uv", "texture", "vertex_colors"):
            value = getattr(self, name)
            if value is not None:
                value.setflags(write=False)

    @property
    def has_texture(self) -> bool:
        return self.corner_uv is not None and self.texture is not None

    @cached_property
    def trimesh(self) -> trimesh.Trimesh:
        """The geometry as a trimesh (no visuals); cached, treat as read-only."""
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float64 unit normals, area-weighted over incident faces."""
        return np.asarray(self.trimesh.vertex_normals, dtype=np.float64)

    @cached_property
    def info(self) -> ModelInfo:
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return ModelInfo(diameter=diameter(self.vertices), min=lo, size=hi - lo)

    @property
    def volume(self) -> float:
        return float(self.trimesh.volume)

    @property
    def is_watertight(self) -> bool:
        return bool(self.trimesh.is_watertight)

    def albedo_at(self, prim: np.ndarray, bary: np.ndarray, default: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) float32 surface colour in [0, 1] at hits (triangle ``prim``, barycentrics ``bary``):
        the texture through corner UVs, else interpolated vertex colours, else ``default`` (grey)."""
        if self.has_texture:
            return sample_texture(self.texture, interpolate(self.corner_uv, prim, bary))
        if self.vertex_colors is not None:
            corners = self.vertex_colors[self.faces[prim]].astype(np.float32) * np.float32(1.0 / 255.0)
            return np.einsum("nk,nkc->nc", bary.astype(np.float32), corners)
        color = np.full(3, 0.7, np.float32) if default is None else np.asarray(default, np.float32)
        return np.broadcast_to(color, (len(prim), 3)).copy()

    def with_vertices(self, vertices: np.ndarray) -> ObjectModel:
        """The same object (topology, UVs, texture) with other vertex positions."""
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"{self.name}: expected vertices of shape {self.vertices.shape}, got {vertices.shape}")
        return replace(self, vertices=np.array(vertices, dtype=np.float64))

    def with_id(self, obj_id: int) -> ObjectModel:
        return replace(self, obj_id=obj_id)


def diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices, exact.

    The farthest pair lies on the convex hull. A farthest-point walk gives a lower bound D0; a
    pair can only beat it if both points lie at least ``D0 - r_max`` from the bbox centre, so
    only those are compared pairwise (milliseconds instead of seconds on dense smooth meshes).
    """
    points = np.asarray(vertices, dtype=np.float64)
    if len(points) < 2:
        return 0.0
    try:
        points = points[ConvexHull(points).vertices]
    except (QhullError, ValueError):
        pass  # flat or tiny point sets: all points stay candidates
    anchor = points[0]
    best = 0.0
    for _ in range(4):
        dist = np.linalg.norm(points - anchor, axis=1)
        far = int(np.argmax(dist))
        best = max(best, float(dist[far]))
        anchor = points[far]
    centre = (points.min(0) + points.max(0)) / 2.0
    radius = np.linalg.norm(points - centre, axis=1)
    candidates = points[radius >= best - radius.max() - 1e-12]
    block = 1024
    for start in range(0, len(candidates), block):
        chunk = candidates[start:start + block]
        d2 = ((chunk[:, None, :] - candidates[None, :, :]) ** 2).sum(-1)
        best = max(best, float(np.sqrt(d2.max())))
    return best
