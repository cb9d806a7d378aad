"""Procedural triangle meshes for tests, examples and synthetic data.

Every function returns ``(vertices, faces)``: float64 (V, 3) world-space positions and int32
(F, 3) indices, wound counter-clockwise seen from outside, so that the face normal
``(v1 - v0) x (v2 - v0)`` points outward. Spheres and the blob are centred on the origin
with their poles on the y axis; the torus lies in the z = 0 plane around the z axis.
"""

from __future__ import annotations

import numpy as np
import trimesh

from diffphong.errors import DiffphongError

__all__ = ["blob", "cube", "icosphere", "plane", "torus", "uv_sphere"]


def _need(function: str, field: str, value, ok: bool, allowed: str) -> None:
    if not ok:
        raise DiffphongError(f"{function}: {field}: {value!r} is not allowed; {allowed}")


def _int_at_least(function: str, field: str, value, low: int) -> None:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= low
    _need(function, field, value, ok, f"an integer >= {low} is needed")


def _positive(function: str, field: str, value) -> None:
    _need(function, field, value, np.isfinite(value) and value > 0, "a finite number > 0 is needed")


def _mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    return vertices, np.ascontiguousarray(faces, dtype=np.int32)


def _quads(a, b, c, d) -> np.ndarray:
    """Split quads (a, b, c, d), counter-clockwise, into triangles (a, b, c) and (a, c, d)."""
    a, b, c, d = (np.ravel(x) for x in (a, b, c, d))
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def icosphere(subdivisions: int, radius: float = 1.0):
    """Subdivided icosahedron: 10 * 4**subdivisions + 2 vertices on the sphere of ``radius``."""
    _int_at_least("icosphere", "subdivisions", subdivisions, 0)
    _positive("icosphere", "radius", radius)
    sphere = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=1.0)
    # trimesh's faces already wind outward; the projection onto the sphere is redone here
    # so that every vertex has exactly the radius asked for.
    unit = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    return _mesh(radius * unit, sphere.faces)


def uv_sphere(n_lat: int, n_lon: int, radius: float = 1.0):
    """Latitude-longitude sphere: ``n_lat`` bands between the poles on the y axis,
    ``n_lon`` segments around; (n_lat - 1) * n_lon + 2 vertices, 2 * n_lon * (n_lat - 1) faces."""
    _int_at_least("uv_sphere", "n_lat", n_lat, 2)
    _int_at_least("uv_sphere", "n_lon", n_lon, 3)
    _positive("uv_sphere", "radius", radius)
    theta = np.pi * np.arange(1, n_lat) / n_lat  # polar angle of each inner ring
    phi = 2 * np.pi * np.arange(n_lon) / n_lon
    ring = np.stack(
        [np.outer(np.sin(theta), np.cos(phi)),
         np.repeat(np.cos(theta)[:, None], n_lon, 1),
         -np.outer(np.sin(theta), np.sin(phi))], axis=-1,
    ).reshape(-1, 3)
    vertices = radius * np.concatenate([[[0.0, 1.0, 0.0]], ring, [[0.0, -1.0, 0.0]]])
    north, south = 0, len(vertices) - 1
    index = 1 + np.arange((n_lat - 1) * n_lon).reshape(n_lat - 1, n_lon)
    nxt = np.roll(index, -1, axis=1)  # the next segment around, with wrap-around
    caps = [np.stack([np.full(n_lon, north), index[0], nxt[0]], 1),
            np.stack([np.full(n_lon, south), nxt[-1], index[-1]], 1)]
    bands = _quads(index[:-1], index[1:], nxt[1:], nxt[:-1])
    return _mesh(vertices, np.concatenate(caps + [bands]))


def torus(major: float = 1.0, minor: float = 0.35, n_major: int = 48, n_minor: int = 24):
    """Ring torus around the z axis: tube radius ``minor`` around the circle of radius
    ``major`` in the z = 0 plane; n_major * n_minor vertices, twice as many faces."""
    _positive("torus", "major", major)
    _positive("torus", "minor", minor)
    _need("torus", "minor", minor, minor < major, f"minor must be < major ({major})")
    _int_at_least("torus", "n_major", n_major, 3)
    _int_at_least("torus", "n_minor", n_minor, 3)
    u = 2 * np.pi * np.arange(n_major) / n_major  # around the z axis
    v = 2 * np.pi * np.arange(n_minor) / n_minor  # around the tube
    uu, vv = np.meshgrid(u, v, indexing="ij")
    rho = major + minor * np.cos(vv)
    vertices = np.stack([rho * np.cos(uu), rho * np.sin(uu), minor * np.sin(vv)], -1)
    index = np.arange(n_major * n_minor).reshape(n_major, n_minor)
    next_u, next_v = np.roll(index, -1, 0), np.roll(index, -1, 1)
    next_uv = np.roll(next_u, -1, 1)
    return _mesh(vertices.reshape(-1, 3), _quads(index, next_u, next_uv, next_v))


def cube(size: float = 2.0):
    """Axis-aligned cube of edge ``size`` centred on the origin: 8 shared vertices, 12 faces."""
    _positive("cube", "size", size)
    h = size / 2
    # vertex k has coordinates (+-h, +-h, +-h) with bit 0 -> x, bit 1 -> y, bit 2 -> z
    vertices = np.array([[(k & 1) * 2 - 1, (k >> 1 & 1) * 2 - 1, (k >> 2 & 1) * 2 - 1]
                         for k in range(8)], dtype=np.float64) * h
    quads = np.array([[0, 2, 3, 1], [4, 5, 7, 6],   # z = -h, z = +h
                      [0, 1, 5, 4], [2, 6, 7, 3],   # y = -h, y = +h
                      [0, 4, 6, 2], [1, 3, 7, 5]])  # x = -h, x = +h
    return _mesh(vertices, _quads(*quads.T))


def plane(size: float = 2.0, n: int = 1):
    """Square of edge ``size`` in the z = 0 plane, centred on the origin, facing +z:
    an n x n grid of quads, (n + 1)**2 vertices, 2 n**2 faces."""
    _positive("plane", "size", size)
    _int_at_least("plane", "n", n, 1)
    t = np.linspace(-size / 2, size / 2, n + 1)
    xx, yy = np.meshgrid(t, t, indexing="xy")  # row = y, column = x
    vertices = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
    index = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    # +x then +y is counter-clockwise seen from +z
    return _mesh(vertices, _quads(index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]))


def blob(subdivisions: int, amplitude: float = 0.15, frequency: float = 3, seed: int = 0):
    """Unit icosphere displaced along its normals by ``amplitude * f(direction)``, where f
    is a sum of four random plane waves of the given ``frequency`` with |f| <= 1, fixed by
    ``seed``. With amplitude < 1 every radius stays positive, so the surface stays star-shaped
    around the origin and every face keeps its outward winding."""
    _need("blob", "amplitude", amplitude, 0 <= amplitude < 1, "0 <= amplitude < 1 is needed")
    _positive("blob", "frequency", frequency)
    vertices, faces = icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(4, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    phases = rng.uniform(0, 2 * np.pi, size=4)
    weights = rng.uniform(0.5, 1.0, size=4)
    weights /= weights.sum()
    f = np.sin(frequency * vertices @ directions.T + phases) @ weights
    return _mesh(vertices * (1 + amplitude * f)[:, None], faces)
