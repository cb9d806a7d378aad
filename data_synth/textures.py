"""Procedural textures and texture coordinates for synthetic textured scenes.

- `checkers(size, squares, a, b)`: a checkerboard of `squares` x `squares` cells.
- `smooth_noise(size, seed, ...)`: a smooth random colour field (a sum of random sinusoids
  that tile around u, so the sphere's seam is invisible), in [low, high].
- `sphere_uv(vertices, faces)`: latitude-longitude texture coordinates per face corner of a
  sphere centred at the origin with its poles on the y axis (`meshes.uv_sphere`), the seam
  split so that no face spans it, each pole corner given its face's mean u.
"""

from __future__ import annotations

import numpy as np


def checkers(size: int, squares: int = 8, a=(0.8, 0.25, 0.1), b=(0.1, 0.35, 0.8)) -> np.ndarray:
    """(size, size, 3) linear texels, cells of size / squares texels alternating a and b."""
    cell = (np.arange(size) * squares) // size
    odd = (cell[:, None] + cell[None, :]) % 2 == 1
    return np.where(odd[..., None], np.asarray(a, np.float64), np.asarray(b, np.float64))


def smooth_noise(size: int, seed: int = 0, waves: int = 6, low: float = 0.1,
                 high: float = 0.9) -> np.ndarray:
    """(size, size, 3) linear texels: per channel a sum of `waves` random sinusoids of low
    frequency (whole periods around u), scaled to [low, high]."""
    rng = np.random.default_rng(seed)
    u = (np.arange(size) + 0.5) / size
    v = 1.0 - (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(u, v)
    out = np.zeros((size, size, 3))
    for c in range(3):
        for _ in range(waves):
            ku, kv = rng.integers(1, 4), rng.uniform(0.5, 3.0)
            phase = rng.uniform(0, 2 * np.pi, 2)
            out[..., c] += np.sin(2 * np.pi * ku * uu + phase[0]) * np.cos(np.pi * kv * vv + phase[1])
        span = out[..., c].max() - out[..., c].min()
        out[..., c] = low + (high - low) * (out[..., c] - out[..., c].min()) / max(span, 1e-12)
    return out


def sphere_uv(vertices, faces) -> np.ndarray:
    """(F, 3, 2) texture coordinates per face corner: u = longitude / (2 pi), v = 1 - polar
    angle / pi (v = 1 at the north pole, +y)."""
    vertices = np.asarray(vertices, np.float64)
    corners = vertices[np.asarray(faces)]                              # (F, 3, 3)
    radius = np.linalg.norm(corners, axis=-1)
    polar = np.arccos(np.clip(corners[..., 1] / radius, -1.0, 1.0))
    u = np.mod(np.arctan2(-corners[..., 2], corners[..., 0]), 2 * np.pi) / (2 * np.pi)
    pole = np.hypot(corners[..., 0], corners[..., 2]) <= 1e-9 * radius
    # the seam: a face whose corners span more than half a turn wraps around u = 1
    rest = np.where(pole, np.nan, u)
    wraps = (np.nanmax(rest, axis=1) - np.nanmin(rest, axis=1)) > 0.5
    u = np.where(wraps[:, None] & (u < 0.5) & ~pole, u + 1.0, u)
    mean_u = np.nanmean(np.where(pole, np.nan, u), axis=1)
    u = np.where(pole, mean_u[:, None], u)
    return np.stack([u, 1.0 - polar / np.pi], -1)
