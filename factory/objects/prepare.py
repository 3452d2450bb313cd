"""Cleaning of raw (often scanned) meshes into ``ObjectModel``s, with an honest report."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import trimesh

from factory.objects.model import ObjectModel

log = logging.getLogger(__name__)

MAX_EXTENT_M = 5.0
UNITS = ("m", "mm", "auto")


class MeshError(ValueError):
    """A mesh that cannot become an object model; the message names the file and the problem."""

    def __init__(self, source: str, problem: str):
        self.source = source
        self.problem = problem
        super().__init__(f"{source}: {problem}")


@dataclass
class MeshReport:
    """What preparation found and changed; holes and non-manifold edges are reported, not hidden."""

    source: str
    units: str = "m"
    merged_vertices: int = 0
    degenerate_faces: int = 0
    duplicate_faces: int = 0
    reoriented_faces: int = 0
    boundary_edges: int = 0
    nonmanifold_edges: int = 0
    components: int = 1
    dropped_components: int = 0
    unreferenced_vertices: int = 0
    watertight: bool = True
    center_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # metres subtracted to recentre
    notes: list[str] = field(default_factory=list)

    def issues(self) -> list[str]:
        """Human-readable findings that a user should know about (empty for a clean mesh)."""
        found = []
        if self.boundary_edges:
            found.append(f"{self.boundary_edges} boundary edges (holes)")
        if self.nonmanifold_edges:
            found.append(f"{self.nonmanifold_edges} non-manifold edges")
        if self.components > 1 and not self.dropped_components:
            found.append(f"{self.components} connected components")
        return found + self.notes


@dataclass(frozen=True)
class PrepareOptions:
    units: str = "auto"
    keep_largest_component: bool = False
    recenter: bool = True


def unit_scale(extent: float, units: str, source: str) -> tuple[float, str]:
    """Scale factor to metres for a mesh of the given largest extent in file units."""
    if units == "m":
        return 1.0, "m"
    if units == "mm":
        return 1e-3, "mm"
    if units != "auto":
        raise MeshError(source, f"unknown units '{units}' (use one of {list(UNITS)})")
    # Objects for pose estimation span about 1 cm to 2 m; a larger number is millimetres.
    guess = "mm" if extent > 3.0 else "m"
    log.info("%s: units=auto guessed '%s' from a largest extent of %.4g file units", source, guess, extent)
    return (1e-3 if guess == "mm" else 1.0), guess


def validate_arrays(vertices: np.ndarray, faces: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise MeshError(source, f"no vertices (got array of shape {vertices.shape})")
    if faces.size == 0:
        raise MeshError(source, "mesh has no faces (a point cloud cannot be an object model)")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(source, f"faces must be triangles, got array of shape {faces.shape}")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise MeshError(source, f"{int(bad.sum())} vertices are NaN or infinite (first at index {int(np.argmax(bad))})")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(source, f"face indices out of range [0, {len(vertices)})")
    return vertices, faces


def _corner_permutation(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """(F, 3) index k per new corner j such that ``new[f, j] == old[f, k]``."""
    return np.argmax(new[:, :, None] == old[:, None, :], axis=2)


def prepare_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    source: str,
    options: PrepareOptions = PrepareOptions(),
    corner_uv: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, MeshReport]:
    """Clean a raw triangle mesh.

    Merges duplicate vertices, drops degenerate and duplicate faces, makes the winding
    consistent and outward, optionally keeps the largest component, converts to metres and
    moves the origin to the bbox centre. Corner UVs and vertex colours follow every step.
    Returns ``(vertices, faces, corner_uv, vertex_colors, report)``.
    """
    vertices, faces = validate_arrays(vertices, faces, source)
    report = MeshReport(source=source)
    extent = float((vertices.max(0) - vertices.min(0)).max())
    scale, report.units = unit_scale(extent, options.units, source)
    vertices = vertices * scale
    extent *= scale
    if extent <= 1e-6:
        raise MeshError(source, f"zero extent ({extent:.3g} m): all vertices coincide")
    if extent > MAX_EXTENT_M:
        raise MeshError(source, f"absurd extent {extent:.3g} m (> {MAX_EXTENT_M} m); wrong units? set units=mm or m")
    if corner_uv is not None:
        corner_uv = np.asarray(corner_uv, dtype=np.float64).reshape(len(faces), 3, 2)
    if vertex_colors is not None:
        vertex_colors = np.asarray(vertex_colors)[:, :3].astype(np.uint8)

    # Merge vertices at the same position (to a tolerance relative to the object size).
    digits = max(0, int(np.ceil(-np.log10(extent * 1e-7))))
    rounded = np.round(vertices, digits)
    _, first, inverse = np.unique(rounded, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    report.merged_vertices = len(vertices) - len(first)
    order = np.argsort(first)  # keep the first-seen order of vertices
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vertices = vertices[first[order]]
    if vertex_colors is not None:
        vertex_colors = vertex_colors[first[order]]
    faces = rank[inverse[faces]]

    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    degenerate |= area2 <= (extent * 1e-9) ** 2
    report.degenerate_faces = int(degenerate.sum())
    keep = ~degenerate
    _, unique_index = np.unique(np.sort(faces[keep], axis=1), axis=0, return_index=True)
    unique_mask = np.zeros(int(keep.sum()), dtype=bool)
    unique_mask[unique_index] = True
    report.duplicate_faces = int((~unique_mask).sum())
    keep_index = np.flatnonzero(keep)[np.sort(unique_index)]
    faces = faces[keep_index]
    if corner_uv is not None:
        corner_uv = corner_uv[keep_index]
    if len(faces) == 0:
        raise MeshError(source, "no faces left after removing degenerate and duplicate faces")

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    components = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1)
    report.components = len(components)
    if options.keep_largest_component and len(components) > 1:
        largest = max(components, key=len)
        report.dropped_components = len(components) - 1
        keep_faces = np.sort(largest)
        faces = faces[keep_faces]
        if corner_uv is not None:
            corner_uv = corner_uv[keep_faces]
        mesh = trimesh.Trimesh(vertices, faces, process=False)

    before = mesh.faces.copy()
    trimesh.repair.fix_normals(mesh, multibody=True)
    after = np.asarray(mesh.faces)
    if after.shape != before.shape or not np.array_equal(np.sort(after, 1), np.sort(before, 1)):
        raise MeshError(source, "internal: normal repair reordered faces")
    perm = _corner_permutation(before, after)
    changed = (perm != np.arange(3)).any(axis=1)
    report.reoriented_faces = int(changed.sum())
    faces = after.astype(np.int64)
    if corner_uv is not None and changed.any():
        corner_uv = np.take_along_axis(corner_uv, perm[:, :, None], axis=1)

    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    report.unreferenced_vertices = int((~used).sum())
    if not used.all():
        remap = np.cumsum(used) - 1
        vertices = vertices[used]
        if vertex_colors is not None:
            vertex_colors = vertex_colors[used]
        faces = remap[faces]

    edges = np.sort(trimesh.Trimesh(vertices, faces, process=False).edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    report.boundary_edges = int((counts == 1).sum())
    report.nonmanifold_edges = int((counts > 2).sum())
    report.watertight = report.boundary_edges == 0 and report.nonmanifold_edges == 0
    if options.recenter:
        report.center_offset = (vertices.min(0) + vertices.max(0)) / 2.0
        vertices = vertices - report.center_offset
    return vertices, faces, corner_uv, vertex_colors, report


def model_from_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    obj_id: int,
    name: str,
    source: str,
    options: PrepareOptions = PrepareOptions(),
    corner_uv: np.ndarray | None = None,
    texture: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
    symmetries_discrete: np.ndarray | None = None,
    symmetries_continuous: tuple = (),
) -> tuple[ObjectModel, MeshReport]:
    """``prepare_mesh`` and wrap the result as an ``ObjectModel``."""
    v, f, uv, colors, report = prepare_mesh(
        vertices, faces, source=source, options=options, corner_uv=corner_uv, vertex_colors=vertex_colors)
    if not report.watertight:
        log.warning("%s: %s", source, "; ".join(report.issues()))
    shift = np.eye(4)
    shift[:3, 3] = -report.center_offset
    discrete = np.zeros((0, 4, 4)) if symmetries_discrete is None else np.asarray(symmetries_discrete, float)
    discrete = shift @ discrete @ np.linalg.inv(shift)  # the same symmetry, in the recentred frame
    continuous = tuple({"axis": np.asarray(s["axis"], float), "offset": np.asarray(s["offset"], float) - report.center_offset}
                       for s in symmetries_continuous)
    model = ObjectModel(
        obj_id=obj_id, name=name, vertices=v, faces=f, corner_uv=uv,
        texture=None if uv is None else texture, vertex_colors=colors,
        symmetries_discrete=discrete, symmetries_continuous=continuous, source=source)
    return model, report
