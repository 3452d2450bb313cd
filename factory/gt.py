"""BOP ground truth from masks and depths, exactly as ``notes/bop-format.md`` defines it.

bbox: ``[x, y, w, h]`` with ``w = x_max - x_min`` (no +1), ``[-1, -1, -1, -1]`` when empty.
Visibility: a silhouette pixel is visible when ``d_obj - d_scene <= delta`` (distances from the
camera centre, not z) or the scene depth is missing there.
"""
from __future__ import annotations

import numpy as np

EMPTY_BBOX = (-1, -1, -1, -1)


def bbox_of(ys: np.ndarray, xs: np.ndarray) -> tuple[int, int, int, int]:
    """BOP bbox of pixel coordinates (may be negative for an uncropped silhouette)."""
    if len(xs) == 0:
        return EMPTY_BBOX
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    return (x0, y0, x1 - x0, y1 - y0)


def bbox_from_mask(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return bbox_of(ys, xs)


def ray_lengths(K: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Length of ``K^-1 [x, y, 1]``: multiplies z-depth into distance from the camera centre."""
    Kinv = np.linalg.inv(K)
    rays = np.einsum("ck,kn->cn", Kinv, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64))
    return np.sqrt(np.einsum("cn,cn->n", rays, rays))


def visible_pixels(ys: np.ndarray, xs: np.ndarray, depth_obj: np.ndarray, depth_scene: np.ndarray, K: np.ndarray,
                   delta: float) -> np.ndarray:
    """BOP's visibility test at silhouette pixels (ys, xs): z-depths of the object alone and of
    the scene there (metres, 0 = missing) -> (N,) bool visible."""
    scale = ray_lengths(K, ys, xs)
    return (depth_obj * scale - depth_scene * scale <= delta) | (depth_scene <= 0)


def visib_fraction(px_count_visib: int, px_count_all: int) -> float:
    return float(px_count_visib) / float(px_count_all) if px_count_all > 0 else 0.0
