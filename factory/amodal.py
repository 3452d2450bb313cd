"""Amodal silhouettes and BOP visibility of one object in one view (numba kernels).

The object alone is rasterised into a z-buffer over its projected bounding box on BOP's 3x
canvas (the image plus a width/height margin on every side). Rasterising is the same test as
casting the pixel's ray ``K^-1 [u, v, 1]`` against the object alone: a pixel belongs to a
triangle when its centre lies inside the triangle's projection, and the z-depth there is the
ray's hit on the triangle's plane (perspective-correct interpolation of 1/z), so it agrees with
the ray-cast silhouette up to ties on shared edges — at a small fraction of the cost, since
the object alone needs no BVH traversal per pixel. Triangles crossing the camera plane are
clipped at ``Z_CLIP``. Visibility is ``factory.gt.visible``.
"""
from __future__ import annotations

import numba
import numpy as np

from factory.gt import ray_length, visible

Z_CLIP = 1e-5  # metres: the near plane of the amodal pass; nothing closer is seen by a pixel ray


@numba.njit(cache=True)
def object_depth(vertices, faces, T_m2c, K, width, height):
    """The z-depth of the object alone over its projected box on the 3x canvas.

    vertices : (V, 3) float64 model frame; T_m2c : (4, 4); K : (3, 3) float64. The box is the
    bounding box of the projected vertices plus one pixel, clipped to the canvas (all of the
    canvas when a vertex lies behind the near plane). Returns (zbuf (box_h, box_w) float64,
    inf where the object does not cover the pixel, x_lo, y_lo); the box is empty (0, 0) when the
    object projects outside the canvas.
    """
    n_vertices = vertices.shape[0]
    cam = np.empty((n_vertices, 3))
    us, vs, izs = np.empty(n_vertices), np.empty(n_vertices), np.empty(n_vertices)
    all_front = True
    u_min = v_min = np.inf
    u_max = v_max = -np.inf
    for i in range(n_vertices):
        for c in range(3):
            cam[i, c] = T_m2c[c, 0] * vertices[i, 0] + T_m2c[c, 1] * vertices[i, 1] + T_m2c[c, 2] * vertices[i, 2] + T_m2c[c, 3]
        x, y, z = cam[i, 0], cam[i, 1], cam[i, 2]
        izs[i] = 1.0 / z if z >= Z_CLIP else 0.0
        all_front = all_front and z >= Z_CLIP
        us[i], vs[i] = _project(K, x, y, izs[i])
        u_min, u_max = min(u_min, us[i]), max(u_max, us[i])
        v_min, v_max = min(v_min, vs[i]), max(v_max, vs[i])
    x_lo, y_lo, x_hi, y_hi = -width, -height, 2 * width - 1, 2 * height - 1
    if all_front:
        x_lo, y_lo = max(x_lo, int(np.floor(u_min)) - 1), max(y_lo, int(np.floor(v_min)) - 1)
        x_hi, y_hi = min(x_hi, int(np.ceil(u_max)) + 1), min(y_hi, int(np.ceil(v_max)) + 1)
    zbuf = np.full((max(y_hi - y_lo + 1, 0), max(x_hi - x_lo + 1, 0)), np.inf)
    if zbuf.size == 0:
        return zbuf, x_lo, y_lo
    clipped = np.empty((4, 3))
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        front = (izs[a] > 0.0) + (izs[b] > 0.0) + (izs[c] > 0.0)
        if front == 3:
            _raster(us[a], vs[a], izs[a], us[b], vs[b], izs[b], us[c], vs[c], izs[c], x_lo, y_lo, zbuf)
        elif front > 0:
            n = _clip(cam[a], cam[b], cam[c], clipped)
            for t in range(n - 2):
                _raster_camera(clipped[0], clipped[t + 1], clipped[t + 2], K, x_lo, y_lo, zbuf)
    return zbuf, x_lo, y_lo


@numba.njit(cache=True, inline="always")
def _clip(p0, p1, p2, out):
    """The part of a camera-frame triangle with z >= Z_CLIP, as a fan of n corners in ``out``."""
    n = 0
    for c in range(3):
        p = p0 if c == 0 else (p1 if c == 1 else p2)
        q = p1 if c == 0 else (p2 if c == 1 else p0)
        if p[2] >= Z_CLIP:
            out[n] = p
            n += 1
        if (p[2] >= Z_CLIP) != (q[2] >= Z_CLIP):
            s = (Z_CLIP - p[2]) / (q[2] - p[2])
            out[n] = p + s * (q - p)
            out[n, 2] = Z_CLIP
            n += 1
    return n


@numba.njit(cache=True, inline="always")
def _project(K, x, y, inverse_z):
    """Pixel coordinates of the camera-frame point (x, y, 1 / inverse_z)."""
    return (K[0, 0] * x + K[0, 1] * y) * inverse_z + K[0, 2], K[1, 1] * y * inverse_z + K[1, 2]


@numba.njit(cache=True, inline="always")
def _raster_camera(a, b, c, K, x_lo, y_lo, zbuf):
    ia, ib, ic = 1.0 / a[2], 1.0 / b[2], 1.0 / c[2]
    ua, va = _project(K, a[0], a[1], ia)
    ub, vb = _project(K, b[0], b[1], ib)
    uc, vc = _project(K, c[0], c[1], ic)
    _raster(ua, va, ia, ub, vb, ib, uc, vc, ic, x_lo, y_lo, zbuf)


@numba.njit(cache=True, inline="always")
def _raster(ua, va, iza, ub, vb, izb, uc, vc, izc, x_lo, y_lo, zbuf):
    """Z-buffer one projected triangle (pixel coordinates, 1/z per corner) at the pixel centres it covers."""
    box_h, box_w = zbuf.shape
    x0 = max(np.ceil(min(ua, ub, uc)), x_lo)
    x1 = min(np.floor(max(ua, ub, uc)), x_lo + box_w - 1)
    y0 = max(np.ceil(min(va, vb, vc)), y_lo)
    y1 = min(np.floor(max(va, vb, vc)), y_lo + box_h - 1)
    if x0 > x1 or y0 > y1:
        return  # no pixel centre in reach (most triangles of a finely tessellated object)
    x0, x1, y0, y1 = int(x0), int(x1), int(y0), int(y1)
    area = (ub - ua) * (vc - va) - (vb - va) * (uc - ua)
    if area == 0.0 or not np.isfinite(area):
        return
    inv_area = 1.0 / area
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            wa = ((ub - x) * (vc - y) - (vb - y) * (uc - x)) * inv_area
            wb = ((uc - x) * (va - y) - (vc - y) * (ua - x)) * inv_area
            wc = 1.0 - wa - wb
            if wa < 0.0 or wb < 0.0 or wc < 0.0:
                continue
            z = 1.0 / (wa * iza + wb * izb + wc * izc)
            if z < zbuf[y - y_lo, x - x_lo]:
                zbuf[y - y_lo, x - x_lo] = z


@numba.njit(cache=True)
def silhouette_gt(Kinv, x_lo, y_lo, zbuf, depth, instance, k, delta, amodal_bits, visib_bits):
    """Silhouette, visible mask and BOP counts of instance ``k``.

    zbuf : (box_h, box_w) the object's own z-depth from ``object_depth``; pixels where the
    scene's ray hit the object count as silhouette too. ORs bit ``k - 1`` into
    ``amodal_bits`` / ``visib_bits`` at the in-image silhouette / visible pixels. Returns
    (px_count_all, px_count_valid, px_count_visib, silhouette corners (x0, y0, x1, y1), visible
    corners); x1 < x0 when empty.
    """
    height, width = depth.shape
    box_h, box_w = zbuf.shape
    bit = np.uint64(1) << np.uint64(k - 1)
    px_all = px_valid = px_visib = 0
    ax0, ay0, ax1, ay1 = 1 << 30, 1 << 30, -(1 << 30), -(1 << 30)
    vx0, vy0, vx1, vy1 = 1 << 30, 1 << 30, -(1 << 30), -(1 << 30)
    for j in range(box_h):
        y = y_lo + j
        for i in range(box_w):
            x = x_lo + i
            inside = 0 <= x < width and 0 <= y < height
            d_obj = zbuf[j, i]
            if inside and instance[y, x] == k:
                d_obj = depth[y, x]
            if d_obj == np.inf:
                continue
            px_all += 1
            ax0, ay0, ax1, ay1 = min(ax0, x), min(ay0, y), max(ax1, x), max(ay1, y)
            if not inside:
                continue
            amodal_bits[y, x] |= bit
            d_scene = np.float64(depth[y, x])
            if d_scene > 0:
                px_valid += 1
            if visible(d_obj, d_scene, ray_length(Kinv, x, y), delta):
                px_visib += 1
                visib_bits[y, x] |= bit
                vx0, vy0, vx1, vy1 = min(vx0, x), min(vy0, y), max(vx1, x), max(vy1, y)
    return px_all, px_valid, px_visib, (ax0, ay0, ax1, ay1), (vx0, vy0, vx1, vy1)
