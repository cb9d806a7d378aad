"""Closed meshes and the hard shadow rays (diffphong/shadows.py): the triangles of a closed
mesh that face away from a light outside it need no test, for a segment that meets a closed
surface leaves it last through a triangle facing the light. Which meshes are closed is
checked on the host (`is_closed`), per face array, into the static `Shadows.closed`
(`with_closed`); which triangles a light needs, on the device or the host (`shadow_faces`).
Which closed meshes are convex (`is_convex`: no ray from a point of such a surface toward a
light in front of that point's triangle meets the surface again) is checked on the host too,
for concrete vertices, into the static `Shadows.convex`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_closed(faces) -> bool:
    """Whether the non-degenerate faces (F, 3) form closed surfaces, consistently oriented:
    each directed edge appears once and its reverse once (host, NumPy)."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if f.shape[0] < 4:
        return False
    a, b = f.reshape(-1), np.roll(f, -1, axis=1).reshape(-1)  # edges x->y, y->z, z->x
    n = int(f.max()) + 1
    edges, reverse = np.sort(a * n + b), np.sort(b * n + a)
    return bool(np.all(edges[1:] != edges[:-1]) and np.array_equal(edges, reverse))


#: the largest depth, relative to the mesh's size, at which a vertex may lie in front of the
#: plane of a face across an edge from it, for `is_convex`: float32 vertices tilt coplanar
#: triangles (a turned box's sides) by about 1e-7 of it, so folds that shallow count as flat
CONVEX_TOLERANCE = 1e-6
#: the cosine (between a triangle's outward normal and its direction to the light, at a
#: corner) above which a triangle of a convex mesh faces the light for `shadows.own_skip`: a
#: ray that leaves a face at a smaller angle might still meet a fold CONVEX_TOLERANCE deep
FRONT_COSINE = 1e-4


def is_convex(vertices, faces) -> bool:
    """Whether the non-degenerate faces (F, 3) over `vertices` (V, 3) bound one convex solid
    (host, NumPy float64, with trimesh's face adjacency): closed and consistently oriented
    (`is_closed`), one piece through shared edges, of Euler characteristic 2 (a sphere's:
    no handle, no vertex pinched), and convex at every edge (each face's far corner across an
    edge at most CONVEX_TOLERANCE of the mesh's size in front of the other face's plane,
    outward normals) and at every vertex (face angles summing to at most 2 pi). A closed,
    connected surface convex at every edge is the boundary of a convex body (Hadamard), so a
    segment from a point of one of its triangles to a light in front of that triangle meets
    it nowhere else."""
    import trimesh

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if v.ndim != 2 or v.shape[-1] != 3 or not np.all(np.isfinite(v)):
        return False
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if not is_closed(f) or f.max() >= v.shape[0]:
        return False
    used = np.unique(f)
    if used.size - f.shape[0] * 3 // 2 + f.shape[0] != 2:
        return False
    mesh = trimesh.Trimesh(v, f, process=False, validate=False)
    pieces = trimesh.graph.connected_components(mesh.face_adjacency,
                                                nodes=np.arange(f.shape[0]), min_len=1)
    tri = v[f]
    volume = np.sum(tri[:, 0] * np.cross(tri[:, 1], tri[:, 2]))
    if len(pieces) != 1 or not volume > 0 and not volume < 0:
        return False
    size = float(np.linalg.norm(v[used].max(0) - v[used].min(0)))
    # trimesh's projections: the far corner of one face of each adjacent pair on the other's
    # unit normal (by winding); outward is that normal times the sign of the volume
    depth = mesh.face_adjacency_projections * np.sign(volume)
    if depth.size == 0 or not np.all(np.isfinite(depth)) or \
            np.max(depth) > CONVEX_TOLERANCE * size:
        return False
    if np.min(mesh.area_faces) <= 1e-12 * size * size:  # a face without a plane to test
        return False
    angles = np.bincount(f.reshape(-1), weights=mesh.face_angles.reshape(-1),
                         minlength=v.shape[0])
    return bool(np.max(angles[used]) <= 2.0 * np.pi * (1.0 + 1e-9))


def shadow_faces(tri, light, closed_ranges, xp=jnp, front=False, convex_ranges=()):
    """Which triangles (world corners `tri` (F, 3, 3)) the hard shadow rays of a point light
    need to test: all but those of a closed object (`closed_ranges`: (start, end) of its
    faces, `is_closed`) that face away from a light outside it. A segment from any point to
    a light outside a closed surface that meets the surface leaves it last through a
    triangle facing the light, which stays. The light is outside where the winding number of
    the surface around it (the sum of its triangles' solid angles over 4 pi: 0 outside, +-1
    inside) is below 1/4; the surface's orientation is the sign of its volume; a triangle
    faces away where N . (light - corner) < -1e-6 |N| |light - corner|. For a convex object
    (one of `convex_ranges`, `is_convex`) the light is outside where some triangle faces it
    (N . (light - corner) > 1e-6 |N| |light - corner|): no solid angles. None for no range.
    With `front`, also which triangles of those objects face the light (N . (light -
    corner) > FRONT_COSINE |N| |light - corner|, outward N), for `shadows.own_skip`."""
    if not closed_ranges:
        return (None, None) if front else None
    pieces, fronts, at = [], [], 0
    for start, end in closed_ranges:
        if start > at:
            pieces.append(xp.ones(start - at, bool))
            fronts.append(xp.zeros(start - at, bool))
        t = tri[start:end] - light
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        det = xp.sum(a * xp.cross(b, c), -1)  # 6 x the signed volume of (light, a, b, c)
        la = xp.sqrt(xp.sum(a * a, -1))
        volume = xp.sum(det)
        normal = xp.cross(b - a, c - a)
        facing = -xp.sum(normal * a, -1) * xp.sign(volume)
        scale = xp.sqrt(xp.sum(normal * normal, -1)) * la
        if (start, end) in convex_ranges:  # in front of a triangle's plane: outside
            outside = xp.any(facing > 1e-6 * scale)
        else:
            lb, lc = (xp.sqrt(xp.sum(w * w, -1)) for w in (b, c))
            den = la * lb * lc + xp.sum(a * b, -1) * lc + xp.sum(a * c, -1) * lb \
                + xp.sum(b * c, -1) * la
            solid = xp.where(det != 0, 2.0 * xp.arctan2(det, den), 0.0)  # Van Oosterom-Strackee
            outside = xp.abs(xp.sum(solid) / (4.0 * np.pi)) < 0.25
        pieces.append(~(outside & (volume != 0) & (facing < -1e-6 * scale)))
        fronts.append((volume != 0) & (facing > FRONT_COSINE * scale))
        at = end
    if at < tri.shape[0]:
        pieces.append(xp.ones(tri.shape[0] - at, bool))
        fronts.append(xp.zeros(tri.shape[0] - at, bool))
    keep = xp.concatenate(pieces)
    return (keep, xp.concatenate(fronts)) if front else keep


def closed_ranges(scene, mask: int | None = None) -> tuple[tuple[int, int], ...]:
    """(start, end) among the scene's faces of each object that `Shadows.closed` (or `mask`)
    marks."""
    mask = scene.shadows.closed if mask is None else mask
    ranges, at = [], 0
    for i, obj in enumerate(scene.objects):
        n = obj.mesh.faces.shape[-2]
        if mask >> i & 1:
            ranges.append((at, at + n))
        at += n
    return tuple(ranges)


def convex_ranges(scene) -> tuple[tuple[int, int], ...]:
    """(start, end) among the scene's faces of each object that `Shadows.convex` marks."""
    return closed_ranges(scene, scene.shadows.convex)


def largest(ranges, count: int) -> tuple[tuple[int, int], ...]:
    """The `count` ranges of most faces among (start, end) `ranges` (the first on a tie)."""
    return tuple(sorted(ranges, key=lambda r: r[0] - r[1])[:count])


def _cached(cache, arrays, compute):
    """compute(), kept in `cache` by the identity of `arrays` where none of them can change
    (JAX arrays, read-only NumPy arrays), at most PADDED_MAX entries; computed each time
    otherwise."""
    import weakref

    from .caches import PADDED_MAX
    from .sizes import _immutable

    if not all(_immutable(a) for a in arrays):
        return compute()
    key = tuple(id(a) for a in arrays)
    hit = cache.get(key)
    if hit is None or any(r() is not a for r, a in zip(hit[0], arrays)):
        if len(cache) >= PADDED_MAX:
            cache.pop(next(iter(cache)))
        hit = cache[key] = (tuple(weakref.ref(a) for a in arrays), compute())
    return hit[1]


def _replaced(module, **fields):
    """`dataclasses.replace(module, **fields)` for static int fields, without running the
    Module's __init__ again (equinox's took 0.15 ms a call; every render of a scene with
    shadows sets its masks on a new canonical copy)."""
    import copy

    new = copy.copy(module)
    for name, value in fields.items():
        object.__setattr__(new, name, value)
    return new


def with_closed(scene, mask: int | None = None, convex: int | None = None):
    """`scene` with `Shadows.closed` set for hard shadows of concrete faces: bit i where
    object i's mesh is closed (`is_closed`, kept per face array in `caches.CLOSED`), and
    `Shadows.convex` where it is also convex (`is_convex`, for concrete vertices, kept per
    (vertex, face) arrays in `caches.CONVEX`); to `mask` and `convex` where given (`convex`
    defaults to the scene's, and only closed meshes are marked convex). Scenes without hard
    shadows, or with traced faces and no `mask`, are returned as they are."""
    from .caches import CLOSED, CONVEX

    if scene.shadows is None or scene.raster.mode == "soft":
        return scene
    if mask is not None:
        convex = scene.shadows.convex if convex is None else convex
        return _replaced(scene, shadows=_replaced(scene.shadows, closed=mask,
                                                  convex=convex & mask))
    faces = [o.mesh.faces for o in scene.objects]
    if any(isinstance(f, jax.core.Tracer) for f in faces):
        return scene
    closed = convex = 0
    for i, (obj, f) in enumerate(zip(scene.objects, faces)):
        if not _cached(CLOSED, (f,), lambda: is_closed(np.asarray(f))):
            continue
        closed |= 1 << i
        v = obj.mesh.vertices
        if not isinstance(v, jax.core.Tracer) and v.ndim == 2 and \
                _cached(CONVEX, (v, f), lambda: is_convex(np.asarray(v), np.asarray(f))):
            convex |= 1 << i
    if (closed, convex) == (scene.shadows.closed, scene.shadows.convex):
        return scene
    return _replaced(scene, shadows=_replaced(scene.shadows, closed=closed, convex=convex))
