"""Quick looks at meshes and frames: an orthographic textured view and a labelled contact sheet."""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from factory.objects.model import ObjectModel
from factory.raycast import RayScene


def view_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the object towards the viewer (z up)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def orthographic_view(model: ObjectModel, *, size: int = 256, azimuth_deg: float = 35.0,
                      elevation_deg: float = 25.0, background: float = 1.0) -> np.ndarray:
    """(size, size, 3) uint8: the model seen along a direction, textured, with a headlight."""
    towards_viewer = view_direction(azimuth_deg, elevation_deg)
    right = np.cross([0.0, 0.0, 1.0], towards_viewer)
    right /= np.linalg.norm(right)
    up = np.cross(towards_viewer, right)
    half = 0.55 * model.info.diameter
    coords = (np.arange(size) + 0.5) / size * 2 * half - half
    gx, gy = np.meshgrid(coords, -coords)
    origins = (gx.reshape(-1, 1) * right + gy.reshape(-1, 1) * up) + towards_viewer * 2 * model.info.diameter
    directions = np.broadcast_to(-towards_viewer, origins.shape)
    hits = RayScene([(model.vertices, model.faces)]).first_hits(origins, directions)
    image = np.full((size * size, 3), background)
    hit = hits.hit
    prim, bary = hits.prim[hit], hits.barycentric()[hit]
    normals = model.trimesh.face_normals[prim]
    shade = 0.35 + 0.65 * np.abs(normals @ towards_viewer)
    image[hit] = model.albedo_at(prim, bary) * shade[:, None]
    return (np.clip(image, 0, 1) * 255).astype(np.uint8).reshape(size, size, 3)


def contact_sheet(tiles: Sequence[np.ndarray], labels: Sequence[str], *, columns: int,
                  label_height: int = 22) -> np.ndarray:
    """Tiles (all of one size, uint8 RGB or gray) in a grid, each with a caption bar above it."""
    if not tiles:
        raise ValueError("contact_sheet needs at least one tile")
    tiles = [np.repeat(t[..., None], 3, axis=2) if t.ndim == 2 else t for t in tiles]
    th, tw = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * (th + label_height), columns * tw, 3), 255, np.uint8)
    for index, (tile, label) in enumerate(zip(tiles, labels)):
        r, c = divmod(index, columns)
        y, x = r * (th + label_height), c * tw
        sheet[y + label_height:y + label_height + th, x:x + tw] = tile
        cv2.putText(sheet, label[: max(1, tw // 8)], (x + 4, y + label_height - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return sheet
