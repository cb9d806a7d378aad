"""Closed meshes and the hard shadow rays (diffphong/shadows.py): the triangles of a closed
mesh that face away from a light outside it need no test, for a segment that meets a closed
surface leaves it last through a triangle facing the light. Which meshes are closed is
checked on the host (`is_closed`), per face array, into the static `Shadows.closed`
(`with_closed`); which triangles a light needs, on the device or the host (`shadow_faces`)."""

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


def shadow_faces(tri, light, closed_ranges, xp=jnp):
    """Which triangles (world corners `tri` (F, 3, 3)) the hard shadow rays of a point light
    need to test: all but those of a closed object (`closed_ranges`: (start, end) of its
    faces, `is_closed`) that face away from a light outside it. A segment from any point to
    a light outside a closed surface that meets the surface leaves it last through a
    triangle facing the light, which stays. The light is outside where the winding number of
    the surface around it (the sum of its triangles' solid angles over 4 pi: 0 outside, +-1
    inside) is below 1/4; the surface's orientation is the sign of its volume; a triangle
    faces away where N . (light - corner) < -1e-6 |N| |light - corner|. None for no range."""
    if not closed_ranges:
        return None
    pieces, at = [], 0
    for start, end in closed_ranges:
        if start > at:
            pieces.append(xp.ones(start - at, bool))
        t = tri[start:end] - light
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        det = xp.sum(a * xp.cross(b, c), -1)  # 6 x the signed volume of (light, a, b, c)
        la, lb, lc = (xp.sqrt(xp.sum(w * w, -1)) for w in (a, b, c))
        den = la * lb * lc + xp.sum(a * b, -1) * lc + xp.sum(a * c, -1) * lb \
            + xp.sum(b * c, -1) * la
        solid = xp.where(det != 0, 2.0 * xp.arctan2(det, den), 0.0)  # Van Oosterom-Strackee
        outside = xp.abs(xp.sum(solid) / (4.0 * np.pi)) < 0.25
        volume = xp.sum(det)
        normal = xp.cross(b - a, c - a)
        facing = -xp.sum(normal * a, -1) * xp.sign(volume)
        scale = xp.sqrt(xp.sum(normal * normal, -1)) * la
        pieces.append(~(outside & (volume != 0) & (facing < -1e-6 * scale)))
        at = end
    if at < tri.shape[0]:
        pieces.append(xp.ones(tri.shape[0] - at, bool))
    return xp.concatenate(pieces)


def closed_ranges(scene) -> tuple[tuple[int, int], ...]:
    """(start, end) among the scene's faces of each object that `Shadows.closed` marks."""
    ranges, at = [], 0
    for i, obj in enumerate(scene.objects):
        n = obj.mesh.faces.shape[-2]
        if scene.shadows.closed >> i & 1:
            ranges.append((at, at + n))
        at += n
    return tuple(ranges)


def with_closed(scene, mask: int | None = None):
    """`scene` with `Shadows.closed` set for hard shadows of concrete faces: bit i where
    object i's mesh is closed (`is_closed`, kept per face array in `caches.CLOSED`), or to
    `mask` where given. Scenes without hard shadows, or with traced faces and no `mask`,
    are returned as they are."""
    import dataclasses
    import weakref

    from .caches import CLOSED, PADDED_MAX
    from .sizes import _immutable

    if scene.shadows is None or scene.raster.mode == "soft":
        return scene
    if mask is not None:
        return dataclasses.replace(scene, shadows=dataclasses.replace(scene.shadows,
                                                                      closed=mask))
    faces = [o.mesh.faces for o in scene.objects]
    if any(isinstance(f, jax.core.Tracer) for f in faces):
        return scene
    mask = 0
    for i, f in enumerate(faces):
        if not _immutable(f):  # an array that may change: checked each time
            mask |= int(is_closed(np.asarray(f))) << i
            continue
        hit = CLOSED.get(id(f))
        if hit is None or hit[0]() is not f:
            if len(CLOSED) >= PADDED_MAX:
                CLOSED.pop(next(iter(CLOSED)))
            hit = CLOSED[id(f)] = (weakref.ref(f), is_closed(np.asarray(f)))
        mask |= int(hit[1]) << i
    if mask == scene.shadows.closed:
        return scene
    return dataclasses.replace(scene, shadows=dataclasses.replace(scene.shadows, closed=mask))
