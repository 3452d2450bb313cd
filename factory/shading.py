"""Per-pixel shading kernels (numba): Lambert + Blinn-Phong under point lights, and shadow rays.

One fused loop per pass instead of ~20 numpy passes over (N, 3) arrays: the renderer's hot
path. Inputs are float32 arrays of the lit pixels (world-space points, unit normals).
"""
import numba
import numpy as np


@numba.njit(cache=True, fastmath=True)
def shadow_rays(points, normals, light, eps):
    """Rays from each point (stepped off along its normal) to the light, for points facing it.

    Returns (origins (M, 3), directions (M, 3) reaching the light at t = 1, index (M,) into points).
    """
    n = points.shape[0]
    origins = np.empty((n, 3), np.float32)
    directions = np.empty((n, 3), np.float32)
    index = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        dx = light[0] - points[i, 0]
        dy = light[1] - points[i, 1]
        dz = light[2] - points[i, 2]
        if dx * normals[i, 0] + dy * normals[i, 1] + dz * normals[i, 2] > 0.0:
            for c in range(3):
                origins[m, c] = points[i, c] + normals[i, c] * eps
            directions[m, 0] = dx
            directions[m, 1] = dy
            directions[m, 2] = dz
            index[m] = i
            m += 1
    return origins[:m], directions[:m], index[:m]


@numba.njit(cache=True, fastmath=True)
def shade(points, normals, albedo, specular, shininess, eye, light_positions, light_colors, lit_by, ambient):
    """(N, 3) float32 linear radiance.

    lit_by : (L, N) bool, pixel i receives light l (faces it and is not shadowed).
    Irradiance falls off as 1 / max(d, 0.1)^2 (lights are calibrated at 1 m).
    """
    n = points.shape[0]
    out = np.empty((n, 3), np.float32)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        vx, vy, vz = eye[0] - px, eye[1] - py, eye[2] - pz
        vn = np.sqrt(vx * vx + vy * vy + vz * vz) + 1e-12
        vx, vy, vz = vx / vn, vy / vn, vz / vn
        dr = dg = db = ambient
        sr = sg = sb = 0.0
        for l in range(light_positions.shape[0]):
            if not lit_by[l, i]:
                continue
            lx, ly, lz = light_positions[l, 0] - px, light_positions[l, 1] - py, light_positions[l, 2] - pz
            d = np.sqrt(lx * lx + ly * ly + lz * lz) + 1e-12
            lx, ly, lz = lx / d, ly / d, lz / d
            cos = nx * lx + ny * ly + nz * lz
            if cos <= 0.0:
                continue
            falloff = 1.0 / max(d, 0.1) ** 2
            cr, cg, cb = light_colors[l, 0] * falloff, light_colors[l, 1] * falloff, light_colors[l, 2] * falloff
            dr += cos * cr
            dg += cos * cg
            db += cos * cb
            hx, hy, hz = lx + vx, ly + vy, lz + vz
            hn = np.sqrt(hx * hx + hy * hy + hz * hz) + 1e-12
            blinn = (nx * hx + ny * hy + nz * hz) / hn
            if blinn > 0.0 and specular[i] > 0.0:
                s = specular[i] * blinn ** shininess[i]
                sr += s * cr
                sg += s * cg
                sb += s * cb
        out[i, 0] = albedo[i, 0] * dr + sr
        out[i, 1] = albedo[i, 1] * dg + sg
        out[i, 2] = albedo[i, 2] * db + sb
    return out


@numba.njit(cache=True, fastmath=True)
def blend_vertices(per_vertex, faces, prim, u, v):
    """(N, C) float32: per-vertex values interpolated at hits (triangle ``prim``, barycentrics u, v)."""
    n, c = prim.shape[0], per_vertex.shape[1]
    out = np.empty((n, c), np.float32)
    for i in range(n):
        f = prim[i]
        w1, w2 = u[i], v[i]
        w0 = 1.0 - w1 - w2
        a, b, d = faces[f, 0], faces[f, 1], faces[f, 2]
        for k in range(c):
            out[i, k] = w0 * per_vertex[a, k] + w1 * per_vertex[b, k] + w2 * per_vertex[d, k]
    return out


@numba.njit(cache=True, fastmath=True)
def blend_corners(per_corner, prim, u, v):
    """(N, C) float32: per-face-corner values (F, 3, C) interpolated at hits."""
    n, c = prim.shape[0], per_corner.shape[2]
    out = np.empty((n, c), np.float32)
    for i in range(n):
        f = prim[i]
        w1, w2 = u[i], v[i]
        w0 = 1.0 - w1 - w2
        for k in range(c):
            out[i, k] = w0 * per_corner[f, 0, k] + w1 * per_corner[f, 1, k] + w2 * per_corner[f, 2, k]
    return out


@numba.njit(cache=True, fastmath=True)
def facing_normals(normals, directions):
    """Unit normals turned to face the viewer (against the ray ``directions``), in place."""
    for i in range(normals.shape[0]):
        x, y, z = normals[i, 0], normals[i, 1], normals[i, 2]
        length = np.sqrt(x * x + y * y + z * z) + 1e-12
        if x * directions[i, 0] + y * directions[i, 1] + z * directions[i, 2] > 0.0:
            length = -length
        normals[i, 0], normals[i, 1], normals[i, 2] = x / length, y / length, z / length
    return normals
