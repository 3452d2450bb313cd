"""Seeded procedural images: product labels for the household objects, and surface patterns
(checker, stripes, blocks, noise) for floors, walls and distractors.

All images are (H, W, 3) uint8 RGB; row 0 is the top of the image (v = 1).
"""
from __future__ import annotations

import cv2
import numpy as np

PATTERNS = ("checker", "stripes", "blocks", "noise", "plain")


def _color(rng: np.random.Generator, lo: int = 0, hi: int = 256) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(lo, hi, size=3))


def smooth_noise(shape: tuple[int, int], *, rng: np.random.Generator, octaves: int = 4) -> np.ndarray:
    """(H, W) float32 in [0, 1]: sum of upsampled random grids (value noise)."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    weight = 1.0
    for octave in range(octaves):
        cells = 4 * 2 ** octave
        grid = rng.random((cells, cells)).astype(np.float32)
        out += weight * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        weight *= 0.5
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def pattern_texture(kind: str, *, rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A tileable-looking surface pattern of the given kind (one of ``PATTERNS``)."""
    a, b = np.array(_color(rng), np.float32), np.array(_color(rng), np.float32)
    yy, xx = np.mgrid[0:size, 0:size]
    if kind == "checker":
        cells = int(rng.integers(4, 16))
        mask = ((xx * cells // size) + (yy * cells // size)) % 2
        img = np.where(mask[..., None] == 1, a, b)
    elif kind == "stripes":
        angle = rng.uniform(0, np.pi)
        period = rng.uniform(size / 24, size / 4)
        phase = (xx * np.cos(angle) + yy * np.sin(angle)) / period
        img = np.where((np.floor(phase) % 2)[..., None] == 1, a, b)
    elif kind == "blocks":
        img = np.empty((size, size, 3), np.float32)
        img[:] = a
        for _ in range(int(rng.integers(8, 30))):
            x0, y0 = rng.integers(0, size, 2)
            w, h = rng.integers(size // 16, size // 3, 2)
            img[y0:y0 + h, x0:x0 + w] = _color(rng)
    elif kind == "noise":
        t = smooth_noise((size, size), rng=rng)[..., None]
        img = a * t + b * (1 - t)
    elif kind == "plain":
        img = np.empty((size, size, 3), np.float32)
        img[:] = a
    else:
        raise ValueError(f"unknown texture pattern '{kind}' (use one of {list(PATTERNS)})")
    grain = smooth_noise((size, size), rng=rng, octaves=3)[..., None]
    return np.clip(img * (0.85 + 0.3 * grain), 0, 255).astype(np.uint8)


def label_texture(title: str, *, rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A product label in the UV atlas of ``factory.objects.shapes``: the side panel fills the
    top three quarters, the caps the bottom quarter.

    Front and back differ on purpose (logo and title in front; barcode, nutrition table and a
    different tint at the back; a seam stripe between them; unlike caps), so no rotation of the
    object looks the same: a pose estimator trained on it faces no hidden symmetry.
    """
    base = np.array(_color(rng, 40, 230), np.float32)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = base.astype(np.uint8)
    side_h = int(size * 0.75)
    half = size // 2
    img[:side_h, half:] = np.clip(base * 0.6 + np.array(_color(rng), np.float32) * 0.4, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(2, 4))):  # bands around the front only
        y0 = int(rng.integers(0, side_h - 20))
        cv2.rectangle(img, (0, y0), (half, y0 + int(rng.integers(6, 30))), _color(rng), -1)
    for _ in range(int(rng.integers(3, 6))):  # blocks anywhere on the side
        x0, y0 = int(rng.integers(0, size - 40)), int(rng.integers(0, side_h - 40))
        cv2.rectangle(img, (x0, y0), (x0 + int(rng.integers(15, 70)), y0 + int(rng.integers(15, 70))), _color(rng), -1)
    ink = (255, 255, 255) if base.mean() < 128 else (10, 10, 10)
    # front: logo disc and the title
    cx = size // 4
    cv2.circle(img, (cx, side_h // 3), int(rng.integers(25, 50)), _color(rng), -1)
    scale = min(1.6, 0.9 * half / (24 * max(len(title), 1)))
    (tw, th), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_DUPLEX, scale, 2)
    cv2.putText(img, title, (cx - tw // 2, int(side_h * 0.62) + th // 2), cv2.FONT_HERSHEY_DUPLEX, scale, ink, 2, cv2.LINE_AA)
    cv2.putText(img, f"{int(rng.integers(100, 999))}g", (cx - 20, int(side_h * 0.85)), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                ink, 1, cv2.LINE_AA)
    # back: a nutrition table high up and a barcode low down
    x0, y0 = half + size // 16, side_h // 10
    table_w, rows = size // 4, 6
    cv2.rectangle(img, (x0, y0), (x0 + table_w, y0 + rows * 14), (250, 250, 250), -1)
    for r in range(rows + 1):
        cv2.line(img, (x0, y0 + r * 14), (x0 + table_w, y0 + r * 14), (20, 20, 20), 1)
    cv2.putText(img, title[:8].lower(), (x0, y0 + rows * 14 + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, ink, 1, cv2.LINE_AA)
    bx, by = half + size // 5, int(side_h * 0.7)
    cv2.rectangle(img, (bx - 6, by - 6), (bx + 86, by + 46), (255, 255, 255), -1)
    x = bx
    for width in rng.integers(1, 4, size=30):
        cv2.rectangle(img, (x, by), (x + int(width) - 1, by + 40), (0, 0, 0), -1)
        x += int(width) + int(rng.integers(1, 3))
    cv2.rectangle(img, (half - 6, 0), (half + 6, side_h), _color(rng), -1)  # seam stripes
    cv2.rectangle(img, (0, 0), (10, side_h), _color(rng), -1)
    # caps: a pattern underneath, a plain lid with a mark on top (atlas: bottom [0, .25]^2, top [.5, .75] x [0, .25])
    cap = size - side_h
    img[side_h:, : size // 2] = pattern_texture("checker", rng=rng, size=size)[:cap, : size // 2]
    img[side_h:, size // 2:] = np.array(_color(rng), np.uint8)
    cv2.circle(img, (int(size * 0.56), side_h + cap // 3), cap // 6, _color(rng), -1)
    return img
