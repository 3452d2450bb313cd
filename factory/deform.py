"""Deformation variants with exact correspondence (thesis §4.2).

From one object model this stage prepares a *canonical model* once per run (merged, evenly
subdivided, optionally Loop-smoothed, largest component kept; UVs carried through every
step) and then produces any number of deformed *variants* that only move its vertices:
vertex ``i`` of every variant is vertex ``i`` of the canonical model, and all variants share
``canonical.model.faces``. A variant is a bone-chain bend (Eqs. 4.3-4.7) of the canonical
surface after optional distorted-noise displacement and dents.

Frames and units: everything is in metres in the canonical model's object frame (the frame of
the input ``ObjectModel``; nothing is re-centred). The chain runs along the longest bounding-box
axis through the bbox centre; the joint frame at the *middle* of the chain is held fixed
(position and orientation), so both halves bend away from it and a variant stays about the
canonical origin. Angles are radians inside, degrees only in configs.

Bend axes: deflection axis "x" turns the chain towards the first bbox axis after the chain
axis (cyclically: chain z -> x, chain x -> y, chain y -> z), axis "y" towards the second. The
end-to-end turn of a two-axis chain is |(sum b_x, sum b_y)|.

Pure computation: no file I/O; randomness only from the ``rng`` arguments (``make_variant``
derives them from the run seed and the unit ids, never from order or worker). Results are
bit-identical for the same inputs on the same software stack and CPU instruction set (all
reductions run in a fixed order, single-threaded; numpy's SIMD builds of sin/cos/exp could
differ in the last bit between CPU families).
"""
import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import List, Optional

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import gaussian_filter1d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from factory.config import require, require_choice, require_range
from factory.noise import distorted_noise, permutation_table
from factory.objects.model import ObjectModel
from factory.raycast import RayScene
from factory.rng import derive_rng

STAGE = "deform"
SUBDIVIDE_REFERENCES = ("extent", "longest_edge")
AXES = ("longest", "x", "y", "z")
CELLS_PER_BONE = 64  # integration grid of the bend: cells per bone along the chain axis
NORMAL_SMOOTHING_PASSES = 8
DENT_MAX_THICKNESS_FRACTION = 0.4
MERGE_MAX_VOLUME_CHANGE = 0.01


# --------------------------------------------------------------------------------------------
# Config schemas (Hydra group ``deform``; conf/deform/{none,light,medium,heavy}.yaml)
# --------------------------------------------------------------------------------------------

def _require_int_range(value, key: str, *, low: int) -> None:
    require_range(value, key, low=low)
    require(all(float(v).is_integer() for v in value), key, f"expected whole numbers, got {list(value)}")


@dataclass
class TopologyConfig:
    """How the canonical mesh is prepared from an object model (once per object and run).

    merge_fraction: vertices closer than this fraction of the longest input edge are merged
        (0 disables merging).
    subdivide_divisor: edges longer than ``reference / divisor`` are split at their midpoints
        until none remains (0 disables). ``subdivide_reference`` is ``extent`` (the largest
        bounding-box side, the ``max_i v_i`` of Eq. 4.1) or ``longest_edge`` (§4.2.1's wording;
        on an evenly tessellated mesh it splits every edge two or three times, ~50x vertices).
    loop: one level of Loop subdivision afterwards (the thesis' subsurf level 1; 4x faces).
    keep_largest_component: drop every connected component but the one with most vertices.
    max_vertices: refuse to build a canonical mesh larger than this (a clear error, not a hang).
    """

    merge_fraction: float = 0.01
    subdivide_divisor: float = 7.0
    subdivide_reference: str = "extent"
    loop: bool = True
    keep_largest_component: bool = True
    max_vertices: int = 500_000

    def __post_init__(self):
        require(0.0 <= self.merge_fraction < 0.5, "merge_fraction", f"must be in [0, 0.5), got {self.merge_fraction}")
        require(self.subdivide_divisor == 0 or self.subdivide_divisor >= 1.0, "subdivide_divisor",
                f"must be 0 (off) or at least 1, got {self.subdivide_divisor}")
        require_choice(self.subdivide_reference, "subdivide_reference", SUBDIVIDE_REFERENCES)
        require(self.max_vertices >= 4, "max_vertices", f"must be at least 4, got {self.max_vertices}")


@dataclass
class BendConfig:
    """The bone chain of Eqs. 4.3-4.7 (angles in degrees here, radians in ``BoneChain``).

    n_bones: [min, max] number of equal bones ``n_S`` (inclusive).
    goal_deg: [min, max] of the goal ``g_x``, ``g_y`` (Eq. 4.4); the chain's summed deflection.
    limit_deg: [min, max] of the per-bone limit ``b_limit`` (Eq. 4.7), raised per Eq. 4.6.
    tolerance_deg: the summed deflections lie within ``g +- tolerance`` (Eq. 4.5).
    single_axis_prob: probability that one axis is zeroed (a single-direction bend).
    axis: chain axis, ``longest`` bounding-box side or ``x``/``y``/``z``.
    smoothing: width (standard deviation, in bone lengths) of the Gaussian that blends the
        bones' rotations along the axis, i.e. how far each skinning weight overlaps its
        neighbours; 0 gives piecewise-constant curvature (every bone a circular arc).
    """

    n_bones: List[int] = field(default_factory=lambda: [5, 14])
    goal_deg: List[float] = field(default_factory=lambda: [-270.0, 270.0])
    limit_deg: List[float] = field(default_factory=lambda: [30.0, 50.0])
    tolerance_deg: float = 5.0
    single_axis_prob: float = 0.2
    axis: str = "longest"
    smoothing: float = 1.0

    def __post_init__(self):
        _require_int_range(self.n_bones, "n_bones", low=1)
        require(int(self.n_bones[1]) <= 1000, "n_bones", f"max {self.n_bones[1]} is above the allowed 1000")
        require_range(self.goal_deg, "goal_deg", low=-720.0, high=720.0)
        require_range(self.limit_deg, "limit_deg", low=0.0, high=180.0)
        require(0.0 <= self.tolerance_deg <= 90.0, "tolerance_deg", f"must be in [0, 90], got {self.tolerance_deg}")
        require(0.0 <= self.single_axis_prob <= 1.0, "single_axis_prob",
                f"must be in [0, 1], got {self.single_axis_prob}")
        require_choice(self.axis, "axis", AXES)
        require(0.0 <= self.smoothing <= 10.0, "smoothing", f"must be in [0, 10] bone lengths, got {self.smoothing}")


@dataclass
class NoiseConfig:
    """Distorted fractal noise displacing vertices along their canonical normals (§4.2.1).

    strength: peak displacement as a fraction of the object diameter (0 disables).
    scale: feature size of the first octave as a fraction of the diameter (Blender's
        ``noise_scale``); distortion: how far the warp field pushes the lookup, in noise cells.
    octaves: fractal octaves (doubling frequency, halving amplitude).
    region: ``None`` everywhere, else the radius (fraction of the diameter) of a ball around a
        random surface vertex outside which the displacement fades to zero.
    """

    strength: float = 0.0
    scale: float = 0.7
    distortion: float = 0.7
    octaves: int = 3
    region: Optional[float] = None

    def __post_init__(self):
        require(0.0 <= self.strength <= 0.2, "strength", f"must be in [0, 0.2] of the diameter, got {self.strength}")
        require(self.scale > 0.0, "scale", f"must be positive, got {self.scale}")
        require(self.distortion >= 0.0, "distortion", f"must be non-negative, got {self.distortion}")
        require(1 <= self.octaves <= 8, "octaves", f"must be in [1, 8], got {self.octaves}")
        require(self.region is None or self.region > 0.0, "region", f"must be positive or null, got {self.region}")


@dataclass
class DentConfig:
    """Local dents: a patch pushed in along the normal at its centre (a crushed can).

    count: [min, max] dents per variant; radius: [min, max] as a fraction of the diameter;
    depth: [min, max] as a fraction of the dent's radius (its steepness).
    """

    count: List[int] = field(default_factory=lambda: [0, 0])
    radius: List[float] = field(default_factory=lambda: [0.05, 0.15])
    depth: List[float] = field(default_factory=lambda: [0.1, 0.3])

    def __post_init__(self):
        _require_int_range(self.count, "count", low=0)
        require_range(self.radius, "radius", low=1e-4, high=1.0)
        require_range(self.depth, "depth", low=0.0, high=1.0)


@dataclass
class QualityLimits:
    """Bounds a variant must meet, else ``make_variant`` redraws it with the next attempt."""

    volume_ratio: List[float] = field(default_factory=lambda: [0.85, 1.15])
    max_edge_strain: float = 1.0
    max_mean_edge_strain: float = 0.2
    max_flipped_fraction: float = 0.0
    require_watertight: bool = True
    max_bbox_growth: float = 1.3

    def __post_init__(self):
        require_range(self.volume_ratio, "volume_ratio", low=0.0)
        require(self.max_edge_strain >= 0.0, "max_edge_strain", f"must be non-negative, got {self.max_edge_strain}")
        require(self.max_mean_edge_strain >= 0.0, "max_mean_edge_strain",
                f"must be non-negative, got {self.max_mean_edge_strain}")
        require(0.0 <= self.max_flipped_fraction <= 1.0, "max_flipped_fraction",
                f"must be in [0, 1], got {self.max_flipped_fraction}")
        require(self.max_bbox_growth > 0.0, "max_bbox_growth", f"must be positive, got {self.max_bbox_growth}")

    def excess(self, stats: "VariantStats") -> dict:
        """``{limit name: relative amount by which it is exceeded}`` for every violated limit."""
        out = {}
        lo, hi = float(self.volume_ratio[0]), float(self.volume_ratio[1])
        if stats.volume_ratio < lo:
            out["volume_ratio"] = (lo - stats.volume_ratio) / max(lo, 1e-9)
        elif stats.volume_ratio > hi:
            out["volume_ratio"] = (stats.volume_ratio - hi) / hi
        if stats.edge_strain_max > self.max_edge_strain:
            out["edge_strain_max"] = (stats.edge_strain_max - self.max_edge_strain) / max(self.max_edge_strain, 1e-9)
        if stats.edge_strain_mean > self.max_mean_edge_strain:
            out["edge_strain_mean"] = ((stats.edge_strain_mean - self.max_mean_edge_strain)
                                       / max(self.max_mean_edge_strain, 1e-9))
        if stats.flipped_fraction > self.max_flipped_fraction:
            out["flipped_fraction"] = 1.0 + 100.0 * (stats.flipped_fraction - self.max_flipped_fraction)
        if self.require_watertight and not stats.watertight:
            out["watertight"] = 10.0
        if stats.bbox_growth > self.max_bbox_growth:
            out["bbox_growth"] = (stats.bbox_growth - self.max_bbox_growth) / self.max_bbox_growth
        return out


@dataclass
class DeformConfig:
    """The ``deform`` stage: canonical topology, bend, surface detail, quality and redraws.

    preset: a label (``none``, ``light``, ``medium``, ``heavy`` from conf/deform/, or ``custom``).
    max_attempts: draws per variant before ``make_variant`` gives up and returns the best one
        marked ``passed=False``.
    """

    preset: str = "custom"
    topology: TopologyConfig = field(default_factory=TopologyConfig)
    bend: BendConfig = field(default_factory=BendConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    dent: DentConfig = field(default_factory=DentConfig)
    limits: QualityLimits = field(default_factory=QualityLimits)
    max_attempts: int = 8

    def __post_init__(self):
        require(bool(self.preset), "preset", "must be a non-empty label")
        require(1 <= self.max_attempts <= 1000, "max_attempts", f"must be in [1, 1000], got {self.max_attempts}")


# --------------------------------------------------------------------------------------------
# Canonical model
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TopologyReport:
    """What canonical preparation did to one object."""

    input_vertices: int
    input_faces: int
    merged_vertices: int
    dropped_components: int
    dropped_vertices: int
    split_threshold: float  # metres; edges longer than this were split (inf: subdivision off)
    split_passes: int
    split_edges: int
    flipped_edges: int  # Delaunay flips inside split input faces
    loop: bool
    vertices: int
    faces: int
    watertight: bool
    notes: tuple = ()

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["notes"] = list(self.notes)
        data["split_threshold"] = None if math.isinf(self.split_threshold) else float(self.split_threshold)
        return data


@dataclass(frozen=True, eq=False)
class CanonicalModel:
    """The prepared canonical mesh of one object for a whole run.

    model : ObjectModel with the input's obj_id, name, texture and symmetries, in the input's
        frame; its ``vertices`` (V, 3) float64 metres are the canonical coordinates.
    xyz_color : (V, 3) float64 in [0, 1], Eq. 4.2: ``(x - min) / (max - min)`` per axis over the
        canonical vertices (0 on an axis without extent). Exact floats; the PLY colour is this * 255.
    report : what preparation changed.
    """

    model: ObjectModel
    xyz_color: np.ndarray
    report: TopologyReport

    def __post_init__(self):
        self.xyz_color.setflags(write=False)

    @property
    def obj_id(self) -> int:
        return self.model.obj_id

    @property
    def xyz_color_u8(self) -> np.ndarray:
        """(V, 3) uint8: Eq. 4.2 scaled to [0, 255] and rounded (the thesis' 8-bit colouring)."""
        return np.round(self.xyz_color * 255.0).astype(np.uint8)

    @cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) int64 unique undirected edges, smaller index first."""
        return _unique_edges(self.model.faces)[0]

    @cached_property
    def edge_ends(self) -> tuple:
        """``edges[:, 0]`` and ``edges[:, 1]`` as contiguous (E,) arrays."""
        return np.ascontiguousarray(self.edges[:, 0]), np.ascontiguousarray(self.edges[:, 1])

    @cached_property
    def edge_lengths(self) -> np.ndarray:
        """(E,) float64 metres, canonical length of each of ``edges``."""
        v = self.model.vertices
        return np.linalg.norm(v[self.edges[:, 0]] - v[self.edges[:, 1]], axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float64 unit outward normals of the canonical faces."""
        n = _face_cross(self.model.vertices, self.model.faces)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float64 unit area-weighted vertex normals."""
        return self.model.vertex_normals

    @cached_property
    def displacement_normals(self) -> np.ndarray:
        """(V, 3) float64 vertex normals averaged over their neighbourhood (``NORMAL_SMOOTHING_PASSES``
        passes over the edge graph) and not renormalised: length about 1 on smooth surface, less
        on sharp edges and near 0 across thin folds and crimps, whose two sides would otherwise
        be pushed through each other. The direction of noise displacement and dent facing."""
        n_v = len(self.model.vertices)
        e = self.edges
        both = np.concatenate([e[:, 0], e[:, 1]])
        other = np.concatenate([e[:, 1], e[:, 0]])
        degree = np.bincount(both, minlength=n_v).astype(np.float64)
        average = coo_matrix((1.0 / degree[both], (both, other)), shape=(n_v, n_v)).tocsr()
        normals = np.array(self.vertex_normals)
        for _ in range(NORMAL_SMOOTHING_PASSES):
            normals = 0.5 * normals + 0.5 * (average @ normals)
        return normals

    @cached_property
    def thickness(self) -> np.ndarray:
        """(V,) float64 metres: distance from each vertex, inwards along minus its normal, to the
        next surface (the local wall-to-wall thickness); the diameter where the ray escapes."""
        v, n, d, faces = self.model.vertices, self.vertex_normals, self.diameter, self.model.faces
        origins = v - 1e-4 * d * n
        hits = RayScene([(v, faces)]).first_hits(origins, -n)
        # Embree reports t in float32; recompute it in float64 on the triangle it found, so the
        # value does not depend on the CPU's Embree code path.
        prim = np.where(hits.hit, hits.prim, 0)
        corner = v[faces[prim, 0]]
        normal = _face_cross(v, faces[prim])
        denom = np.einsum("ij,ij->i", normal, -n)
        t = np.einsum("ij,ij->i", normal, corner - origins) / np.where(denom != 0, denom, 1.0)
        return np.where(hits.hit & (denom != 0), np.abs(t) + 1e-4 * d, d)

    @cached_property
    def volume(self) -> float:
        return _signed_volume(self.model.vertices, self.model.faces)

    @cached_property
    def bbox(self) -> np.ndarray:
        """(2, 3) float64 metres: min and max corner of the canonical vertices."""
        v = self.model.vertices
        return np.stack([v.min(0), v.max(0)])

    @property
    def diameter(self) -> float:
        return self.model.info.diameter

    @cached_property
    def watertight(self) -> bool:
        return self.model.is_watertight


def _unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) and, per face edge j = (corner j, corner j+1), its index (F, 3)."""
    a = faces
    b = np.roll(faces, -1, axis=1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = int(faces.max()) + 1 if faces.size else 1
    key = lo.astype(np.int64) * n + hi
    uniq, inverse = np.unique(key.reshape(-1), return_inverse=True)
    return np.stack([uniq // n, uniq % n], axis=1), inverse.reshape(faces.shape)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (faster than ``np.cross`` for this shape)."""
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=1)


def _face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) cross products ``(v1 - v0) x (v2 - v0)``: twice the area times the unit normal."""
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return _cross(v1 - v0, v2 - v0)


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (m^3) of a closed, outward-wound mesh: sum of v0 . (v1 - v0) x (v2 - v0) / 6."""
    v0 = vertices[faces[:, 0]]
    return float(np.einsum("ij,ij->", v0, _face_cross(vertices, faces))) / 6.0


def _is_closed_manifold(faces: np.ndarray) -> bool:
    """Every undirected edge used by exactly two faces, in opposite directions."""
    edges, inverse = _unique_edges(faces)
    counts = np.bincount(inverse.reshape(-1), minlength=len(edges))
    if not (counts == 2).all():
        return False
    directed = faces.astype(np.int64) * (int(faces.max()) + 1) + np.roll(faces, -1, axis=1)
    return len(np.unique(directed)) == directed.size


def _merge_close(vertices, faces, corner_uv, colors, radius):
    """Merge vertex clusters closer than ``radius`` (cluster = connected pairs) into their mean.

    Faces that collapse are dropped, as are duplicate faces; corner UVs stay with their faces.
    Returns (vertices, faces, corner_uv, colors, merged count).
    """
    pairs = cKDTree(vertices).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return vertices, faces, corner_uv, colors, 0
    n = len(vertices)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    # Relabel clusters in order of their first (lowest-index) vertex, so vertex order is kept.
    first = np.full(labels.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    label = rank[labels]
    count = np.bincount(label)
    merged_v = np.stack([np.bincount(label, weights=vertices[:, k]) for k in range(3)], axis=1) / count[:, None]
    merged_c = None
    if colors is not None:
        merged_c = np.stack([np.bincount(label, weights=colors[:, k]) for k in range(colors.shape[1])], 1) / count[:, None]
    f = label[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    uv = None if corner_uv is None else corner_uv[keep]
    _, first_face = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    first_face = np.sort(first_face)
    f = f[first_face]
    if uv is not None:
        uv = uv[first_face]
    return merged_v, f, uv, merged_c, n - len(count)


def _drop_unreferenced(vertices, faces, colors):
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    if used.all():
        return vertices, faces, colors, 0
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces], None if colors is None else colors[used], int((~used).sum())


def _largest_component(vertices, faces, corner_uv, colors):
    """Keep the connected component with most vertices. Returns (..., dropped components, dropped vertices)."""
    n = len(vertices)
    edges = _unique_edges(faces)[0]
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    n_comp, labels = connected_components(graph, directed=False)
    used = np.zeros(n, dtype=bool)
    used[faces.reshape(-1)] = True
    sizes = np.bincount(labels[used], minlength=n_comp)
    n_used_comp = int((sizes > 0).sum())
    if n_used_comp <= 1:
        return vertices, faces, corner_uv, colors, 0, 0
    keep_faces = labels[faces[:, 0]] == int(np.argmax(sizes))
    faces = faces[keep_faces]
    corner_uv = None if corner_uv is None else corner_uv[keep_faces]
    vertices, faces, colors, dropped = _drop_unreferenced(vertices, faces, colors)
    return vertices, faces, corner_uv, colors, n_used_comp - 1, dropped


# Split patterns in a face rolled so its marked edges come first. Slots 0-2 are the corners
# a, b, c; slots 3-5 the midpoints of edges ab, bc, ca. Winding is kept (counter-clockwise).
_ONE = np.array([[0, 3, 2], [3, 1, 2]])
_TWO_DIAG_A = np.array([[3, 1, 4], [0, 3, 4], [0, 4, 2]])  # quad a-m_ab-m_bc-c cut along a-m_bc
_TWO_DIAG_M = np.array([[3, 1, 4], [0, 3, 2], [3, 4, 2]])  # ... cut along m_ab-c
_THREE = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]])


def _split_edges(vertices, faces, corner_uv, colors, edges, face_edge, marked):
    """Split the ``marked`` edges (E,) bool at their midpoints, conformingly (red-green).

    New vertices are appended in edge order; faces with 1, 2 or 3 split edges become 2, 3 or 4
    faces (with 2, the quad is cut along its shorter diagonal), listed in the order of their
    parent face. Corner UVs of a new corner are the mean of that face's UVs at the edge's ends,
    so UV seams stay exactly where they were. Returns (vertices, faces, corner_uv, colors,
    parent (F',) index of each new face's face before the split).
    """
    n_v = len(vertices)
    new_index = np.full(len(edges), -1, dtype=np.int64)
    new_index[marked] = n_v + np.arange(int(marked.sum()))
    mids = 0.5 * (vertices[edges[marked, 0]] + vertices[edges[marked, 1]])
    vertices = np.concatenate([vertices, mids])
    if colors is not None:
        colors = np.concatenate([colors, 0.5 * (colors[edges[marked, 0]] + colors[edges[marked, 1]])])
    mid = new_index[face_edge]  # (F, 3) midpoint of face edge j, or -1
    is_marked = mid >= 0
    count = is_marked.sum(axis=1)
    first_marked = np.argmax(is_marked, axis=1)
    first_unmarked = np.argmax(~is_marked, axis=1)
    roll = np.where(count == 1, first_marked, np.where(count == 2, (first_unmarked + 1) % 3, 0))
    idx = (roll[:, None] + np.arange(3)) % 3
    f = np.take_along_axis(faces, idx, axis=1)
    m = np.take_along_axis(mid, idx, axis=1)
    slots_v = np.concatenate([f, m], axis=1)  # (F, 6)
    slots_uv = None
    if corner_uv is not None:
        uv = np.take_along_axis(corner_uv, idx[:, :, None], axis=1)
        slots_uv = np.concatenate([uv, 0.5 * (uv + np.roll(uv, -1, axis=1))], axis=1)  # (F, 6, 2)

    pieces_faces, pieces_uv, pieces_parent = [], [], []

    def emit(select: np.ndarray, pattern: np.ndarray) -> None:
        rows = np.flatnonzero(select)
        if len(rows) == 0:
            return
        pieces_faces.append(slots_v[rows][:, pattern].reshape(-1, 3))
        pieces_parent.append(np.repeat(rows, len(pattern)))
        if slots_uv is not None:
            pieces_uv.append(slots_uv[rows][:, pattern].reshape(-1, 3, 2))

    emit(count == 0, np.array([[0, 1, 2]]))
    emit(count == 1, _ONE)
    if (count == 2).any():
        diag_a = np.linalg.norm(vertices[slots_v[:, 0]] - vertices[np.maximum(slots_v[:, 4], 0)], axis=1)
        diag_m = np.linalg.norm(vertices[np.maximum(slots_v[:, 3], 0)] - vertices[slots_v[:, 2]], axis=1)
        emit((count == 2) & (diag_a <= diag_m), _TWO_DIAG_A)
        emit((count == 2) & (diag_a > diag_m), _TWO_DIAG_M)
    emit(count == 3, _THREE)
    parent = np.concatenate(pieces_parent)
    order = np.argsort(parent, kind="stable")
    faces = np.concatenate(pieces_faces)[order]
    corner_uv = None if slots_uv is None else np.concatenate(pieces_uv)[order]
    return vertices, faces, corner_uv, colors, parent[order]


def _flip_to_delaunay(vertices, faces, corner_uv, origin, *, max_passes: int = 20):
    """Flip edges inside one input face (``origin`` (F,) is each face's input face) whose opposite
    angles sum to more than pi, so the slivers that edge splitting leaves become better shaped.
    Both faces lie in the plane of the same input triangle and their UVs are affine over it,
    so a flip changes neither the surface nor the texture mapping. Vertices are untouched.
    Returns (faces, corner_uv, flips)."""
    faces = faces.copy()
    corner_uv = None if corner_uv is None else corner_uv.copy()
    flips = 0
    for _ in range(max_passes):
        edges, face_edge = _unique_edges(faces)
        n_e = len(edges)
        flat = face_edge.reshape(-1)
        counts = np.bincount(flat, minlength=n_e)
        order = np.argsort(flat, kind="stable")
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        interior = np.flatnonzero(counts == 2)
        first, second = order[start[interior]], order[start[interior] + 1]  # flat corner-edge slots
        f1, j1 = np.divmod(first, 3)
        f2, j2 = np.divmod(second, 3)
        a, b = faces[f1, j1], faces[f1, (j1 + 1) % 3]
        o1, o2 = faces[f1, (j1 + 2) % 3], faces[f2, (j2 + 2) % 3]
        ok = (faces[f2, j2] == b) & (origin[f1] == origin[f2])
        normal = _face_cross(vertices, faces)

        def angle_at(apex, p, q):
            u, v = vertices[p] - vertices[apex], vertices[q] - vertices[apex]
            return np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), np.einsum("ij,ij->i", u, v))

        ok &= angle_at(o1, a, b) + angle_at(o2, a, b) > np.pi + 1e-9
        new_a, new_b = np.minimum(o1, o2), np.maximum(o1, o2)
        n = len(vertices)
        ok &= ~np.isin(new_a * n + new_b, edges[:, 0] * n + edges[:, 1])
        ok &= o1 != o2
        new1 = np.stack([a, o2, o1], axis=1)
        new2 = np.stack([o2, b, o1], axis=1)
        keep_side = (np.einsum("ij,ij->i", _face_cross(vertices, new1), normal[f1]) > 0) & (
            np.einsum("ij,ij->i", _face_cross(vertices, new2), normal[f1]) > 0)
        ok &= keep_side
        candidates = np.flatnonzero(ok)
        if len(candidates) == 0:
            break
        # One flip per face and pass: keep a candidate only if it is the first to claim both faces.
        touched = np.concatenate([f1[candidates], f2[candidates]])
        _, first_claim = np.unique(touched, return_index=True)
        claimed = np.zeros(len(touched), dtype=bool)
        claimed[first_claim] = True
        chosen = candidates[claimed[: len(candidates)] & claimed[len(candidates):]]
        if len(chosen) == 0:
            break
        c1, c2 = f1[chosen], f2[chosen]
        if corner_uv is not None:
            uv_a = corner_uv[c1, j1[chosen]]
            uv_b = corner_uv[c1, (j1[chosen] + 1) % 3]
            uv_o1 = corner_uv[c1, (j1[chosen] + 2) % 3]
            uv_o2 = corner_uv[c2, (j2[chosen] + 2) % 3]
            corner_uv[c1] = np.stack([uv_a, uv_o2, uv_o1], axis=1)
            corner_uv[c2] = np.stack([uv_o2, uv_b, uv_o1], axis=1)
        faces[c1] = new1[chosen]
        faces[c2] = new2[chosen]
        flips += len(chosen)
    return faces, corner_uv, flips


def _loop_positions(vertices, faces, edges, face_edge):
    """Positions after one Loop step: (V,) smoothed old vertices then (E,) edge points, in the
    order ``_split_edges`` appends them. Boundary / non-manifold edges are creases (midpoints);
    a vertex on exactly two crease edges follows the boundary rule, on more it stays put."""
    n_v, n_e = len(vertices), len(edges)
    flat_edge = face_edge.reshape(-1)
    opposite = np.roll(faces, -2, axis=1).reshape(-1)  # corner j+2 is opposite face edge j
    incidence = np.bincount(flat_edge, minlength=n_e)
    interior = incidence == 2
    opp_sum = np.stack([np.bincount(flat_edge, weights=vertices[opposite, k], minlength=n_e) for k in range(3)], 1)
    ends = vertices[edges[:, 0]] + vertices[edges[:, 1]]
    odd = np.where(interior[:, None], 0.375 * ends + 0.125 * opp_sum, 0.5 * ends)

    both = np.concatenate([edges[:, 0], edges[:, 1]])
    other = np.concatenate([edges[:, 1], edges[:, 0]])
    valence = np.bincount(both, minlength=n_v)
    neighbour_sum = np.stack([np.bincount(both, weights=vertices[other, k], minlength=n_v) for k in range(3)], 1)
    crease = np.concatenate([~interior, ~interior])
    crease_count = np.bincount(both[crease], minlength=n_v)
    crease_sum = np.stack([np.bincount(both[crease], weights=vertices[other[crease], k], minlength=n_v)
                           for k in range(3)], 1)
    n = np.maximum(valence, 1).astype(np.float64)
    beta = (0.625 - (0.375 + 0.25 * np.cos(2.0 * np.pi / n)) ** 2) / n
    even = (1.0 - n * beta)[:, None] * vertices + beta[:, None] * neighbour_sum
    boundary = 0.75 * vertices + 0.125 * crease_sum
    even = np.where((crease_count == 2)[:, None], boundary, np.where((crease_count > 2)[:, None], vertices, even))
    return np.concatenate([even, odd])


def xyz_color(vertices: np.ndarray) -> np.ndarray:
    """(V, 3) float64 Eq. 4.2 colour of canonical ``vertices``: per-axis ``(x - min) / (max - min)``."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    span = hi - lo
    safe = np.where(span > 0, span, 1.0)
    return np.where(span > 0, (vertices - lo) / safe, 0.0)


def canonical_model(model: ObjectModel, cfg: TopologyConfig) -> CanonicalModel:
    """Prepare the canonical mesh of ``model`` for a run: merge close vertices, keep the largest
    component, split long edges until none is left, optionally one Loop level.

    Corner UVs and vertex colours follow every step; obj_id, name, texture and symmetries are
    kept, and the frame is the input's. A watertight input stays watertight (a merge that would
    open it is skipped and noted in the report). Raises ``ValueError`` naming the object when
    the result would exceed ``cfg.max_vertices``.
    """
    vertices = np.array(model.vertices, dtype=np.float64)
    faces = np.array(model.faces, dtype=np.int64)
    corner_uv = None if model.corner_uv is None else np.array(model.corner_uv, dtype=np.float64)
    colors = None if model.vertex_colors is None else model.vertex_colors.astype(np.float64)
    notes = []
    was_closed = _is_closed_manifold(faces)
    edges, _ = _unique_edges(faces)
    longest = float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).max())

    merged = 0
    if cfg.merge_fraction > 0:
        candidate = _merge_close(vertices, faces, corner_uv, colors, cfg.merge_fraction * longest)
        volume = _signed_volume(vertices, faces)
        if candidate[4] and was_closed and not _is_closed_manifold(candidate[1]):
            notes.append(f"merge of {candidate[4]} vertices skipped: it would have opened the closed surface")
        elif candidate[4] and was_closed and abs(_signed_volume(candidate[0], candidate[1]) - volume) > (
                MERGE_MAX_VOLUME_CHANGE * abs(volume)):
            notes.append(f"merge of {candidate[4]} vertices skipped: it would have changed the volume by more "
                         f"than {MERGE_MAX_VOLUME_CHANGE:.0%} (walls thinner than the merge distance)")
        else:
            vertices, faces, corner_uv, colors, merged = candidate
            if merged and not was_closed and _is_closed_manifold(faces):
                notes.append("merging closed the surface")
                was_closed = True
    vertices, faces, colors, _ = _drop_unreferenced(vertices, faces, colors)
    dropped_components = dropped_vertices = 0
    if cfg.keep_largest_component:
        vertices, faces, corner_uv, colors, dropped_components, dropped_vertices = _largest_component(
            vertices, faces, corner_uv, colors)

    threshold = math.inf
    if cfg.subdivide_divisor > 0:
        reference = float((vertices.max(0) - vertices.min(0)).max()) if cfg.subdivide_reference == "extent" else longest
        threshold = reference / cfg.subdivide_divisor
    passes = split = 0
    origin = np.arange(len(faces))
    while True:
        edges, face_edge = _unique_edges(faces)
        length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
        marked = length > threshold
        n_marked = int(marked.sum())
        if n_marked == 0:
            break
        if len(vertices) + n_marked > cfg.max_vertices:
            raise ValueError(f"{model.name}: subdividing edges longer than {threshold * 1000:.3g} mm exceeds "
                             f"topology.max_vertices={cfg.max_vertices}; raise it or lower topology.subdivide_divisor")
        vertices, faces, corner_uv, colors, parent = _split_edges(vertices, faces, corner_uv, colors, edges,
                                                                  face_edge, marked)
        origin = origin[parent]
        passes += 1
        split += n_marked
    flips = 0
    if passes:
        faces, corner_uv, flips = _flip_to_delaunay(vertices, faces, corner_uv, origin)
    if cfg.loop:
        edges, face_edge = _unique_edges(faces)
        if len(vertices) + len(edges) > cfg.max_vertices:
            raise ValueError(f"{model.name}: Loop subdivision to {len(vertices) + len(edges)} vertices exceeds "
                             f"topology.max_vertices={cfg.max_vertices}")
        positions = _loop_positions(vertices, faces, edges, face_edge)
        _, faces, corner_uv, colors, _ = _split_edges(vertices, faces, corner_uv, colors, edges, face_edge,
                                                      np.ones(len(edges), dtype=bool))
        vertices = positions
    closed = _is_closed_manifold(faces)
    if was_closed and not closed:
        raise RuntimeError(f"{model.name}: internal error, canonical preparation opened a closed surface")
    out_colors = None if colors is None else np.clip(np.round(colors), 0, 255).astype(np.uint8)
    prepared = (dataclasses.replace(model, vertices=vertices, faces=faces, corner_uv=corner_uv,
                                              vertex_colors=out_colors))
    report = TopologyReport(
        input_vertices=len(model.vertices), input_faces=len(model.faces), merged_vertices=int(merged),
        dropped_components=int(dropped_components), dropped_vertices=int(dropped_vertices),
        split_threshold=float(threshold), split_passes=passes, split_edges=int(split), flipped_edges=int(flips), loop=bool(cfg.loop),
        vertices=len(vertices), faces=len(faces), watertight=bool(closed), notes=tuple(notes))
    return CanonicalModel(model=prepared, xyz_color=xyz_color(vertices), report=report)


# --------------------------------------------------------------------------------------------
# Bone chain (Eqs. 4.3-4.7)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BoneChain:
    """One drawn skeleton. Axis 0 ("x") bends the chain towards the first axis perpendicular to
    it, axis 1 ("y") towards the second (see ``ChainFrame``).

    n_bones : n_S. goal : (2,) float64 radians, g_x and g_y. limits : (2,) float64 radians,
    b_limit per axis after Eq. 4.6. deflections : (n_bones, 2) float64 radians, b_i (Eq. 4.3).
    single_axis : True when one axis was zeroed (its goal, limit and deflections are 0).
    """

    n_bones: int
    goal: np.ndarray
    limits: np.ndarray
    deflections: np.ndarray
    single_axis: bool

    @property
    def total(self) -> np.ndarray:
        """(2,) float64 radians: summed deflection per axis, the chain's end-to-end bend (Eq. 4.5)."""
        return self.deflections.sum(axis=0)

    @property
    def is_straight(self) -> bool:
        return not np.any(self.deflections)

    def to_dict(self) -> dict:
        return {"n_bones": int(self.n_bones), "single_axis": bool(self.single_axis),
                "goal_deg": np.degrees(self.goal).tolist(), "limit_deg": np.degrees(self.limits).tolist(),
                "total_deg": np.degrees(self.total).tolist(), "deflections_deg": np.degrees(self.deflections).tolist()}


def _deflections_to_sum(target: float, limit: float, n: int, *, rng: np.random.Generator) -> np.ndarray:
    """(n,) values in [-limit, limit] summing to ``target`` (needs |target| <= n * limit): uniform
    draws, then the residual spread over the bones in proportion to their room towards it."""
    b = rng.uniform(-limit, limit, size=n)
    if limit <= 0.0:
        return np.zeros(n)
    residual = target - b.sum()
    room = (limit - b) if residual > 0 else (b + limit)
    total_room = room.sum()
    if total_room > 0:
        b = b + residual * room / total_room
    return np.clip(b, -limit, limit)


def draw_chain(cfg: BendConfig, *, rng: np.random.Generator) -> BoneChain:
    """Draw a bone chain satisfying Eqs. 4.5-4.7.

    n_S uniform in ``cfg.n_bones``; per axis a goal g uniform in ``goal_deg`` and a limit
    b_limit uniform in ``limit_deg``; where the goal is out of reach (n_S * b_limit < |g|) the
    limit is raised to |g| / n_S + 10 deg (Eq. 4.6). Deflections satisfy |b_i| <= b_limit
    (Eq. 4.7) and sum to a value within +-tolerance of g (Eq. 4.5). With probability
    ``single_axis_prob`` one axis (x or y, equally likely) is zeroed entirely.
    """
    n = int(rng.integers(int(cfg.n_bones[0]), int(cfg.n_bones[1]) + 1))
    single = bool(rng.random() < cfg.single_axis_prob)
    zeroed = int(rng.integers(0, 2))
    goal = np.radians(rng.uniform(cfg.goal_deg[0], cfg.goal_deg[1], size=2))
    limit = np.radians(rng.uniform(cfg.limit_deg[0], cfg.limit_deg[1], size=2))
    tolerance = math.radians(cfg.tolerance_deg)
    offset = rng.uniform(-tolerance, tolerance, size=2)
    raised = np.abs(goal) / n + math.radians(10.0)
    limit = np.where(n * limit < np.abs(goal), raised, limit)
    deflections = np.zeros((n, 2))
    for axis in range(2):
        target = float(np.clip(goal[axis] + offset[axis], -n * limit[axis], n * limit[axis]))
        deflections[:, axis] = _deflections_to_sum(target, float(limit[axis]), n, rng=rng)
    if single:
        goal[zeroed] = limit[zeroed] = 0.0
        deflections[:, zeroed] = 0.0
    return BoneChain(n_bones=n, goal=goal, limits=limit, deflections=deflections, single_axis=single)


@dataclass(frozen=True)
class ChainFrame:
    """Where the chain lies, in the canonical frame: along unit ``axis`` through ``origin``
    (the bbox centre), from ``s_min`` to ``s_max`` metres; ``perpendicular`` (2, 3) are the
    directions that bend axes x and y move towards (right-handed: perp0 x perp1 = axis)."""

    axis: np.ndarray
    perpendicular: np.ndarray
    origin: np.ndarray
    s_min: float
    s_max: float


def chain_frame(canonical: CanonicalModel, axis: str = "longest") -> ChainFrame:
    """The chain of ``canonical``: along its longest bbox side (or the named axis)."""
    lo, hi = canonical.bbox
    k = int(np.argmax(hi - lo)) if axis == "longest" else "xyz".index(axis)
    eye = np.eye(3)
    origin = (lo + hi) / 2.0
    return ChainFrame(axis=eye[k], perpendicular=np.stack([eye[(k + 1) % 3], eye[(k + 2) % 3]]), origin=origin,
                      s_min=float(lo[k] - origin[k]), s_max=float(hi[k] - origin[k]))


def rotate(vectors: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """(N, 3) ``vectors`` rotated by (N, 3) rotation vectors (Rodrigues, radians), vectorised."""
    angle = np.linalg.norm(rotvec, axis=1, keepdims=True)
    unit = rotvec / np.where(angle > 0, angle, 1.0)
    cos, sin = np.cos(angle), np.sin(angle)
    along = np.einsum("ij,ij->i", unit, vectors)[:, None]
    return vectors * cos + _cross(unit, vectors) * sin + unit * (along * (1.0 - cos))


def bend_vertices(points: np.ndarray, chain: BoneChain, frame: ChainFrame, *,
                  smoothing: float) -> tuple[np.ndarray, np.ndarray]:
    """Skin ``points`` (N, 3) to the chain and pose it; returns (bent points (N, 3), rotation
    vector of each point's frame (N, 3)), metres and radians, canonical frame.

    The chain splits [s_min, s_max] into n_S equal bones. Bone i turns the chain by b_i over its
    own length; every point carries a blend of the bones' rotations with weights that ramp
    smoothly along the axis (the bones' indicator functions blurred by a Gaussian of
    ``smoothing`` bone lengths, boundary-reflected so the end-to-end turn is still sum(b_i)).
    A point at axis coordinate s and offset r from the axis goes to C(s) + R(s) r, where R(s)
    is the blended rotation and C(s) the posed centreline, integrated from the tangents R(s) a
    so the axis keeps its length and nothing tears: the map is C1 along the axis. The middle
    of the chain is the fixed anchor (R = I, C = its rest position). Points beyond the chain's
    ends (after noise) continue rigidly with the end frame.
    """
    tables = _bend_tables(chain, frame, smoothing)
    a, (e1, e2) = frame.axis, frame.perpendicular
    s_nodes, theta, centre, tangents = tables.s_nodes, tables.theta, tables.centre, tables.tangents
    rel = points - frame.origin
    s = rel @ a
    radial = rel - s[:, None] * a
    t = np.clip(s, frame.s_min, frame.s_max)
    theta_p = np.stack([np.interp(t, s_nodes, theta[:, k]) for k in range(2)], axis=1)
    omega = theta_p[:, :1] * e2 - theta_p[:, 1:] * e1
    centre_p = np.stack([np.interp(t, s_nodes, centre[:, k]) for k in range(3)], axis=1)
    beyond = s - t
    if np.any(beyond):
        end_tangent = np.where((beyond > 0)[:, None], tangents[-1], tangents[0])
        centre_p += beyond[:, None] * end_tangent
    return centre_p + rotate(radial, omega), omega


@dataclass(frozen=True)
class _BendTables:
    """The posed chain sampled on CELLS_PER_BONE cells per bone: node positions along the axis
    ``s_nodes`` (M+1,), tangent angles ``theta`` (M+1, 2) rad, per-cell curvature (M, 2) rad/m,
    centreline ``centre`` and unit ``tangents`` (M+1, 3)."""

    s_nodes: np.ndarray
    theta: np.ndarray
    curvature: np.ndarray
    centre: np.ndarray
    tangents: np.ndarray


def _bend_tables(chain: BoneChain, frame: ChainFrame, smoothing: float) -> _BendTables:
    a, (e1, e2) = frame.axis, frame.perpendicular
    n = chain.n_bones
    length = frame.s_max - frame.s_min
    cells = CELLS_PER_BONE * n
    h = length / cells
    curvature = chain.deflections[np.arange(cells) // CELLS_PER_BONE] / (length / n)  # (cells, 2) rad/m
    if smoothing > 0:
        sigma = min(smoothing * CELLS_PER_BONE, cells / 4.0)
        curvature = gaussian_filter1d(curvature, sigma, axis=0, mode="reflect")
    theta = np.concatenate([np.zeros((1, 2)), np.cumsum(curvature * h, axis=0)])  # (cells + 1, 2)
    mid = cells // 2
    theta -= theta[mid]
    s_nodes = frame.s_min + h * np.arange(cells + 1)
    omega_nodes = theta[:, :1] * e2 - theta[:, 1:] * e1
    tangents = rotate(np.broadcast_to(a, omega_nodes.shape), omega_nodes)
    centre = cumulative_trapezoid(tangents, s_nodes, axis=0, initial=0.0)
    centre += frame.origin + s_nodes[mid] * a - centre[mid]
    return _BendTables(s_nodes=s_nodes, theta=theta, curvature=curvature, centre=centre, tangents=tangents)


def axial_stretch(points: np.ndarray, chain: BoneChain, frame: ChainFrame, *, smoothing: float) -> np.ndarray:
    """(N,) float64: how much the bend stretches material along the axis at ``points`` (N, 3),
    ``1 - k_x r_x - k_y r_y`` with the local curvature k (rad/m) and the offset r from the axis
    towards each bend direction (the Jacobian of ``bend_vertices`` along the axis). Below 0 the
    inner side of the bend folds through itself; 1 is unstretched."""
    tables = _bend_tables(chain, frame, smoothing)
    rel = points - frame.origin
    cells = len(tables.curvature)
    h = (frame.s_max - frame.s_min) / cells
    cell = np.clip(((rel @ frame.axis - frame.s_min) / h).astype(np.int64), 0, cells - 1)
    k = tables.curvature[cell]
    return 1.0 - k[:, 0] * (rel @ frame.perpendicular[0]) - k[:, 1] * (rel @ frame.perpendicular[1])


# --------------------------------------------------------------------------------------------
# Surface detail
# --------------------------------------------------------------------------------------------

def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def noise_offsets(canonical: CanonicalModel, cfg: NoiseConfig, *, rng: np.random.Generator) -> Optional[np.ndarray]:
    """(V, 3) float64 metres: distorted fractal noise evaluated at the canonical positions (in
    units of ``scale * diameter``, randomly shifted) times ``strength * diameter``, along
    ``canonical.displacement_normals`` (smoothed, so thin folds stay closed); None when
    ``cfg.strength`` is 0. Peak |offset| <= strength * diameter. Draws: table, shift, region."""
    if cfg.strength <= 0:
        return None
    perm = permutation_table(rng=rng)
    shift = rng.uniform(0.0, 256.0, size=3)
    d = canonical.diameter
    points = canonical.model.vertices / (cfg.scale * d) + shift
    amount = distorted_noise(points, perm, distortion=cfg.distortion, octaves=cfg.octaves)
    if cfg.region is not None:
        centre = canonical.model.vertices[int(rng.integers(len(canonical.model.vertices)))]
        dist = np.linalg.norm(canonical.model.vertices - centre, axis=1) / (cfg.region * d)
        amount = amount * _smoothstep(2.0 * (1.0 - dist))
    return (cfg.strength * d * np.clip(amount, -1.0, 1.0))[:, None] * canonical.displacement_normals


def dent_offsets(canonical: CanonicalModel, cfg: DentConfig, *, rng: np.random.Generator) -> Optional[np.ndarray]:
    """(V, 3) float64 metres: dents, each a patch pushed in along minus the (smoothed) normal at a
    random centre vertex with a smooth ``(1 - (d/R)^2)^2`` profile of radius R. The push fades on
    surface that faces away from the dent (the far side of a thin object stays), and the depth is
    capped at ``DENT_MAX_THICKNESS_FRACTION`` of the thinnest wall under the patch, so a dent
    never pushes one side through the other. None when no dent is drawn."""
    count = int(rng.integers(int(cfg.count[0]), int(cfg.count[1]) + 1))
    if count == 0:
        return None
    v, normals, d = canonical.model.vertices, canonical.displacement_normals, canonical.diameter
    total = np.zeros_like(v)
    for _ in range(count):
        centre_index = int(rng.integers(len(v)))
        radius = rng.uniform(cfg.radius[0], cfg.radius[1]) * d
        depth = rng.uniform(cfg.depth[0], cfg.depth[1]) * radius
        c = v[centre_index]
        n_c = normals[centre_index] / max(float(np.linalg.norm(normals[centre_index])), 1e-9)
        t = np.linalg.norm(v - c, axis=1) / radius
        weight = np.clip(1.0 - t * t, 0.0, None) ** 2 * _smoothstep(2.0 * (normals @ n_c))
        under = weight > 0.05
        if under.any():
            depth = min(depth, DENT_MAX_THICKNESS_FRACTION * float(canonical.thickness[under].min()))
        total -= (depth * weight)[:, None] * n_c
    return total


# --------------------------------------------------------------------------------------------
# Variants and their quality
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class VariantStats:
    """Quality of one variant against its canonical model, plus where it came from.

    volume_ratio: enclosed volume / canonical volume. edge_strain_mean/max: of |l / l0 - 1| over
    the unique edges. flipped_fraction: faces whose normal points against the canonical normal
    carried along by the bend (a fold-over). watertight: the canonical surface was closed and no
    face collapsed to zero area (topology is shared, so only collapse can open it;
    self-intersections are not detected). bbox_growth: bbox diagonal / canonical bbox diagonal.
    bend_deg: (2,) summed deflection of the chain per axis.
    Seed info: obj_id, run_seed, variant_index, attempt (the one returned, counted from 0),
    attempts (draws made), passed (met the quality limits), violations (limits missed).
    """

    volume_ratio: float
    edge_strain_mean: float
    edge_strain_max: float
    flipped_fraction: float
    watertight: bool
    bbox_growth: float
    bend_deg: tuple = (0.0, 0.0)
    n_bones: int = 0
    obj_id: int = -1
    preset: str = ""
    run_seed: Optional[int] = None
    variant_index: Optional[int] = None
    attempt: int = 0
    attempts: int = 1
    passed: bool = True
    violations: tuple = ()

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["bend_deg"] = [float(b) for b in self.bend_deg]
        data["violations"] = list(self.violations)
        return data


@dataclass(frozen=True, eq=False)
class Variant:
    """One deformed variant: ``vertices`` (V, 3) float64 metres in the canonical model's frame
    (vertex i corresponds to canonical vertex i; faces are ``canonical.model.faces``), its
    ``stats`` and the ``chain`` that bent it."""

    vertices: np.ndarray
    stats: VariantStats
    chain: BoneChain

    def __post_init__(self):
        self.vertices.setflags(write=False)

    def model(self, canonical: CanonicalModel) -> ObjectModel:
        """The variant as an ObjectModel (canonical topology, UVs and texture, these vertices)."""
        return canonical.model.with_vertices(self.vertices)


def xyz_colored(canonical: CanonicalModel, vertices: Optional[np.ndarray] = None) -> ObjectModel:
    """The canonical model (or a variant's ``vertices`` (V, 3)) coloured per vertex with Eq. 4.2
    (uint8, no texture): what a renderer's xyz map shows, for previews."""
    positions = canonical.model.vertices if vertices is None else np.asarray(vertices, np.float64)
    return (dataclasses.replace(canonical.model, vertices=positions, corner_uv=None, texture=None,
                                          vertex_colors=canonical.xyz_color_u8))


def variant_stats(canonical: CanonicalModel, vertices: np.ndarray, rotvec: Optional[np.ndarray] = None) -> VariantStats:
    """Quality numbers of deformed ``vertices`` (V, 3); ``rotvec`` (V, 3) is the bend's frame
    rotation per vertex (None: no bend), used to tell a fold-over from a turned surface."""
    faces = canonical.model.faces
    columns = np.ascontiguousarray(vertices.T)  # (3, V): 1-D gathers are the fast ones
    e0, e1 = canonical.edge_ends
    dx, dy, dz = (c[e0] - c[e1] for c in columns)
    strain = np.abs(np.sqrt(dx * dx + dy * dy + dz * dz) / canonical.edge_lengths - 1.0)
    v0 = vertices[faces[:, 0]]
    cross = _cross(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0)
    expected = canonical.face_normals
    if rotvec is not None:
        expected = rotate(expected, rotvec[faces[:, 0]])
    flipped = np.einsum("ij,ij->i", cross, expected) < 0
    collapsed = np.einsum("ij,ij->i", cross, cross) <= (1e-12 * canonical.diameter ** 2) ** 2
    volume = float(np.einsum("ij,ij->", v0, cross)) / 6.0  # as _signed_volume, reusing the cross products
    size = columns.max(axis=1) - columns.min(axis=1)
    rest = canonical.bbox[1] - canonical.bbox[0]
    return VariantStats(
        volume_ratio=volume / canonical.volume if canonical.volume else float("nan"),
        edge_strain_mean=float(strain.mean()), edge_strain_max=float(strain.max()),
        flipped_fraction=float(flipped.mean()), watertight=bool(canonical.watertight and not collapsed.any()),
        bbox_growth=float(np.linalg.norm(size) / np.linalg.norm(rest)), obj_id=canonical.obj_id)


def _deform(canonical: CanonicalModel, cfg: DeformConfig, rng: np.random.Generator,
            reject_folds: bool) -> tuple[Optional[Variant], float]:
    """``deform``, or (None, score) as soon as the drawn chain alone would fold the canonical
    surface (some vertex with ``axial_stretch <= 0``) when ``reject_folds``; score estimates the
    excess as ``QualityLimits.excess`` would (1 + 100 x the folded share of vertices)."""
    chain = draw_chain(cfg.bend, rng=rng)
    frame = None
    if not chain.is_straight:
        frame = chain_frame(canonical, cfg.bend.axis)
        if reject_folds:
            stretch = axial_stretch(canonical.model.vertices, chain, frame, smoothing=cfg.bend.smoothing)
            if stretch.min() <= 0.0:
                return None, 1.0 + 100.0 * float(np.mean(stretch <= 0.0))
    points = canonical.model.vertices
    for offsets in (noise_offsets(canonical, cfg.noise, rng=rng), dent_offsets(canonical, cfg.dent, rng=rng)):
        if offsets is not None:
            points = points + offsets
    rotvec = None
    if frame is not None:
        points, rotvec = bend_vertices(points, chain, frame, smoothing=cfg.bend.smoothing)
    points = np.array(points, dtype=np.float64)
    stats = variant_stats(canonical, points, rotvec)
    stats = dataclasses.replace(stats, bend_deg=tuple(float(x) for x in np.degrees(chain.total)),
                                n_bones=chain.n_bones, preset=cfg.preset)
    return Variant(vertices=points, stats=stats, chain=chain), 0.0


def deform(canonical: CanonicalModel, cfg: DeformConfig, *, rng: np.random.Generator) -> Variant:
    """One variant of ``canonical``: noise and dents displace the canonical surface, then the
    drawn bone chain bends it. Stages with zero magnitude are skipped, so the ``none`` preset
    returns the canonical vertices exactly. Draw order: chain, noise, dents."""
    return _deform(canonical, cfg, rng, reject_folds=False)[0]


def make_variant(canonical: CanonicalModel, cfg: DeformConfig, *, run_seed: int, variant_index: int) -> Variant:
    """Variant ``variant_index`` of ``canonical`` in run ``run_seed``, bit-identical in any process
    or order: attempt k draws from ``derive_rng(run_seed, "deform", obj_id, variant_index, k)``
    and is ``deform(canonical, cfg, rng=that generator)``.

    Attempts continue while the variant breaks ``cfg.limits``, up to ``cfg.max_attempts``. With
    ``max_flipped_fraction == 0`` an attempt whose chain alone folds the canonical surface
    (``axial_stretch <= 0`` somewhere) is dropped before noise, dents and stats are computed
    (the cheap test that makes heavy presets affordable). When no attempt passes, the one with
    the smallest total excess over the limits is returned (computed in full), with
    ``stats.passed = False`` and its ``violations`` listed: a caller filters; nothing is raised,
    so one stubborn object does not stop a run.
    """
    reject_folds = cfg.limits.max_flipped_fraction == 0.0
    best, best_score, best_attempt = None, math.inf, 0
    for attempt in range(cfg.max_attempts):
        variant, score = _deform(canonical, cfg, derive_rng(run_seed, STAGE, canonical.obj_id, variant_index, attempt),
                                 reject_folds)
        if variant is not None:
            score = sum(cfg.limits.excess(variant.stats).values())
        if score < best_score:
            best, best_score, best_attempt = variant, score, attempt
        if variant is not None and score == 0.0:
            break
    if best is None:
        best = deform(canonical, cfg, rng=derive_rng(run_seed, STAGE, canonical.obj_id, variant_index, best_attempt))
    excess = cfg.limits.excess(best.stats)
    stats = dataclasses.replace(best.stats, run_seed=int(run_seed), variant_index=int(variant_index),
                                attempt=best_attempt, attempts=attempt + 1, passed=not excess,
                                violations=tuple(sorted(excess)))
    return Variant(vertices=best.vertices, stats=stats, chain=best.chain)
