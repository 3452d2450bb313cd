"""Smooth 3-D gradient noise, vectorised over points: Perlin's improved noise, a fractal sum of
octaves, and Blender's *distorted noise* (the lookup point is first pushed by a vector noise
field, which bends the blobs into the creased look of the thesis' displace modifier, §4.2.1).

Every function is deterministic given its permutation table, which callers draw with
``permutation_table(rng=...)``; nothing here draws random numbers itself.
"""
from __future__ import annotations

import numpy as np

# Perlin's improved-noise gradients: the 12 cube-edge directions, four repeated to fill 16.
GRADIENTS = np.array([
    [1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0],
    [1, 0, 1], [-1, 0, 1], [1, 0, -1], [-1, 0, -1],
    [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1],
    [1, 1, 0], [0, -1, 1], [-1, 1, 0], [0, -1, -1],
], dtype=np.float64)
_GX, _GY, _GZ = (np.ascontiguousarray(GRADIENTS[:, k], dtype=np.float32) for k in range(3))
LACUNARITY = 2.0
GAIN = 0.5


def permutation_table(*, rng: np.random.Generator) -> np.ndarray:
    """(512,) int64: a random permutation of 0..255, repeated twice (so ``perm[i + j]`` needs no wrap)."""
    p = rng.permutation(256).astype(np.int64)
    return np.concatenate([p, p])


def _fade(t: np.ndarray) -> np.ndarray:
    """Perlin's quintic 6t^5 - 15t^4 + 10t^3, in the dtype of ``t``."""
    return t * t * t * (t * (t * t.dtype.type(6.0) - t.dtype.type(15.0)) + t.dtype.type(10.0))


def gradient_noise(points: np.ndarray, perm: np.ndarray, channels: int = 1) -> np.ndarray:
    """Improved Perlin noise at ``points`` (N, 3) float64 (noise units: one lattice cell = 1).

    Returns (N,) float64 for one channel, else (N, channels) with up to 3 independent channels
    that share the lattice hashing (a cheap vector field). Values lie in about [-1, 1], are
    zero on lattice points and C2-smooth; the pattern repeats every 256 units. The lattice
    cell is found in float64; the interpolation runs in float32 (about 1e-6 relative error,
    twice as fast), which is deterministic like the rest.
    """
    if not 1 <= channels <= 3:
        raise ValueError(f"channels must be 1, 2 or 3, got {channels}")
    points = np.asarray(points, dtype=np.float64)
    cell = np.floor(points)
    frac = (points - cell).astype(np.float32)
    lattice = cell.astype(np.int64) & 255
    x = np.stack([lattice[:, 0], (lattice[:, 0] + 1) & 255])  # (2, N)
    y = np.stack([lattice[:, 1], (lattice[:, 1] + 1) & 255])
    z = np.stack([lattice[:, 2], (lattice[:, 2] + 1) & 255])
    hx = np.take(perm, x)  # (2, N)
    hxy = np.take(perm, hx[:, None, :] + y[None, :, :])  # (2, 2, N)
    corner_hash = np.take(perm, hxy[:, :, None, :] + z[None, None, :, :])  # (2, 2, 2, N), values 0..255
    fx, fy, fz = frac[:, 0], frac[:, 1], frac[:, 2]
    one = np.float32(1.0)
    dx = np.stack([fx, fx - one])[:, None, None, :]  # (2, 1, 1, N): offset from each corner
    dy = np.stack([fy, fy - one])[None, :, None, :]
    dz = np.stack([fz, fz - one])[None, None, :, :]
    u, v, w = _fade(fx), _fade(fy), _fade(fz)
    selectors = [corner_hash & 15, (corner_hash >> 4) & 15, np.take(perm, corner_hash) & 15][:channels]
    out = np.empty((len(points), channels))
    for channel, index in enumerate(selectors):
        dots = np.take(_GX, index) * dx + np.take(_GY, index) * dy + np.take(_GZ, index) * dz  # (2, 2, 2, N)
        along_x = dots[0] + u * (dots[1] - dots[0])  # (2, 2, N)
        along_y = along_x[0] + v * (along_x[1] - along_x[0])  # (2, N)
        out[:, channel] = along_y[0] + w * (along_y[1] - along_y[0])
    return out[:, 0] if channels == 1 else out


def fractal_noise(points: np.ndarray, perm: np.ndarray, octaves: int) -> np.ndarray:
    """(N,) float64: octaves of gradient noise at doubling frequency and halving amplitude,
    normalised by the total amplitude so the range stays about [-1, 1]."""
    if octaves < 1:
        raise ValueError(f"octaves must be at least 1, got {octaves}")
    total = np.zeros(len(points))
    amplitude, frequency, norm = 1.0, 1.0, 0.0
    for octave in range(octaves):
        shift = 17.31 * octave  # decorrelates the octaves, which share one table
        total += amplitude * gradient_noise(points * frequency + shift, perm)
        norm += amplitude
        amplitude *= GAIN
        frequency *= LACUNARITY
    return total / norm


def distorted_noise(points: np.ndarray, perm: np.ndarray, *, distortion: float, octaves: int) -> np.ndarray:
    """(N,) float64: ``fractal_noise(p + distortion * d(p))`` where ``d`` is a 3-channel gradient
    noise field (Blender's distorted-noise texture with a fractal basis)."""
    warp = gradient_noise(np.asarray(points, np.float64) + 101.7, perm, channels=3)
    return fractal_noise(points + distortion * warp, perm, octaves)
