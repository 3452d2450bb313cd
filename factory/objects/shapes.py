"""Watertight, evenly tessellated lofts: a closed cross-section swept along z, capped at both ends.

One builder covers the household set: the cross-section may change along the height (a
circle that flattens into a crimp, a rectangle that narrows into a gable ridge), and the
caps close round sections with concentric rings and flat ones with a zipper strip.

UV atlas: the side fills v in [0.25, 1] (u = arc length around the section, v = height),
the bottom cap the square [0, 0.25]^2 and the top cap [0.5, 0.75] x [0, 0.25].
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

SIDE_V = (0.25, 1.0)
BOTTOM_CAP_UV = (0.0, 0.0, 0.25)  # u0, v0, size
TOP_CAP_UV = (0.5, 0.0, 0.25)
FLAT_RATIO = 6.0  # a section thinner than 1/FLAT_RATIO of its width is closed by a zipper


@dataclass(frozen=True)
class Section:
    """A superellipse ``|x/a|^p + |y/b|^p = 1`` centred at (cx, cy)."""

    a: float
    b: float
    p: float = 2.0
    cx: float = 0.0
    cy: float = 0.0


def section_points(section: Section, n: int, dense: int = 2048) -> np.ndarray:
    """(n, 2) points counter-clockwise from +x, equally spaced in arc length (n even keeps mirror symmetry)."""
    t = np.linspace(0.0, 2.0 * np.pi, dense, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    e = 2.0 / section.p
    x = section.a * np.sign(c) * np.abs(c) ** e
    y = section.b * np.sign(s) * np.abs(s) ** e
    closed = np.stack([np.append(x, x[0]), np.append(y, y[0])], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    targets = np.linspace(0.0, arc[-1], n, endpoint=False)
    return np.stack([np.interp(targets, arc, closed[:, 0]) + section.cx,
                     np.interp(targets, arc, closed[:, 1]) + section.cy], axis=1)


def stitch(a: np.ndarray, ta: np.ndarray, b: np.ndarray, tb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate the band between closed loops ``a`` (lower/outer) and ``b`` (upper/inner).

    ``a``, ``b`` are vertex indices in loop order, ``ta``, ``tb`` their loop parameters in [0, 1).
    Returns faces (F, 3) and per-corner unwrapped parameters (F, 3) for UVs across the seam.
    Winding: outward for a side band and for a top cap (a outer, b inner, both CCW).
    """
    na, nb = len(a), len(b)
    if nb == 1:  # a fan to a single centre point
        fan = np.stack([a, np.roll(a, -1), np.full(na, b[0])], axis=1)
        fan_params = np.stack([ta, np.append(ta[1:], ta[0] + 1.0), np.zeros(na)], axis=1)
        return fan.astype(np.int64), fan_params
    pa = np.concatenate([ta, ta[:1] + 1.0])
    pb = np.concatenate([tb, tb[:1] + 1.0])
    faces, params = [], []
    i = j = 0
    while i < na or j < nb:
        advance_a = j >= nb or (i < na and pa[i + 1] <= pb[j + 1])
        if advance_a:
            faces.append((a[i], a[(i + 1) % na], b[j % nb]))
            params.append((pa[i], pa[i + 1], pb[j]))
            i += 1
        else:
            faces.append((a[i % na], b[(j + 1) % nb], b[j]))
            params.append((pa[i], pb[j + 1], pb[j]))
            j += 1
    return np.asarray(faces, np.int64), np.asarray(params, np.float64)


def loft(section_at: Callable[[float], Section], height: float, edge: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sweep ``section_at(s)`` (s in [0, 1] along z from 0 to ``height``) and cap both ends.

    Returns vertices (V, 3), faces (F, 3) and corner UVs (F, 3, 2).
    """
    sections = [section_at(s) for s in np.linspace(0.0, 1.0, 65)]
    perimeter = max(np.linalg.norm(np.diff(section_points(sec, 256), axis=0, append=section_points(sec, 256)[:1]), axis=1).sum()
                    for sec in sections)
    n_around = max(8, 2 * int(np.ceil(perimeter / edge / 2.0)))
    n_rings = max(2, int(np.ceil(height / edge)) + 1)
    s_values = np.linspace(0.0, 1.0, n_rings)
    t_around = np.arange(n_around) / n_around

    vertices, faces, uvs = [], [], []
    rings = []
    for k, s in enumerate(s_values):
        xy = section_points(section_at(float(s)), n_around)
        rings.append(np.arange(n_around) + k * n_around)
        vertices.append(np.column_stack([xy, np.full(n_around, s * height)]))
    vertices = np.concatenate(vertices)
    v_lo, v_hi = SIDE_V
    for k in range(n_rings - 1):
        f, p = stitch(rings[k], t_around, rings[k + 1], t_around)
        v_corner = np.where(np.isin(f, rings[k]), s_values[k], s_values[k + 1])
        faces.append(f)
        uvs.append(np.stack([p, v_lo + (v_hi - v_lo) * v_corner], axis=-1))
    next_index = len(vertices)
    extra = []
    for ring, at_top, atlas in ((rings[0], False, BOTTOM_CAP_UV), (rings[-1], True, TOP_CAP_UV)):
        cap_vertices, cap_faces = _cap(vertices, ring, t_around, edge, next_index)
        next_index += len(cap_vertices)
        extra.append(cap_vertices)
        all_vertices = np.concatenate([vertices] + extra)
        if not at_top:
            cap_faces = cap_faces[:, ::-1]
        xy = all_vertices[cap_faces][..., :2]
        lo, hi = vertices[ring, :2].min(0), vertices[ring, :2].max(0)
        span = max(float((hi - lo).max()), 1e-12)
        u0, v0, size = atlas
        uv = np.empty(xy.shape)
        uv[..., 0] = u0 + size * (xy[..., 0] - lo[0]) / span
        uv[..., 1] = v0 + size * (xy[..., 1] - lo[1]) / span
        faces.append(cap_faces)
        uvs.append(uv)
    vertices = np.concatenate([vertices] + extra)
    return vertices, np.concatenate(faces), np.concatenate(uvs)


def _cap(vertices: np.ndarray, ring: np.ndarray, t_ring: np.ndarray, edge: float,
         first_index: int) -> tuple[np.ndarray, np.ndarray]:
    """New vertices and faces (top-cap winding) closing the planar loop ``ring``."""
    loop = vertices[ring]
    z = loop[0, 2]
    centre = loop[:, :2].mean(axis=0)
    extent = loop[:, :2].max(0) - loop[:, :2].min(0)
    n = len(ring)
    if extent.min() * FLAT_RATIO < extent.max():
        # Zipper: pair each point with its mirror (loops are sampled symmetrically, n even).
        half = n // 2
        faces = []
        for j in range(half):
            p, q, r, s = ring[j], ring[j + 1], ring[(n - j - 1) % n], ring[(n - j) % n]
            if j == 0:
                faces.append((p, q, r))
            elif j == half - 1:
                faces.append((s, p, q))
            else:
                faces.append((p, q, r))
                faces.append((p, r, s))
        return np.zeros((0, 3)), np.asarray(faces, np.int64)
    inradius = 0.5 * float(extent.min())
    n_inner = max(1, int(round(inradius / edge)))
    new_vertices, faces = [], []
    outer, t_outer = ring, t_ring
    index = first_index
    for level in range(1, n_inner + 1):
        scale = 1.0 - level / (n_inner + 1)
        count = max(3, int(round(n * scale))) if level < n_inner + 1 else 1
        t_inner = np.arange(count) / count
        base = section_loop_resample(loop[:, :2], count)
        xy = centre + scale * (base - centre)
        inner = np.arange(count) + index
        index += count
        new_vertices.append(np.column_stack([xy, np.full(count, z)]))
        f, _ = stitch(outer, t_outer, inner, t_inner)
        faces.append(f)
        outer, t_outer = inner, t_inner
    new_vertices.append(np.array([[centre[0], centre[1], z]]))
    f, _ = stitch(outer, t_outer, np.array([index]), np.array([0.0]))
    faces.append(f)
    return np.concatenate(new_vertices), np.concatenate(faces)


def section_loop_resample(loop: np.ndarray, count: int) -> np.ndarray:
    """(count, 2) points on the closed polyline ``loop``, equally spaced in arc length from loop[0]."""
    closed = np.vstack([loop, loop[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    targets = np.linspace(0.0, arc[-1], count, endpoint=False)
    return np.stack([np.interp(targets, arc, closed[:, 0]), np.interp(targets, arc, closed[:, 1])], axis=1)
