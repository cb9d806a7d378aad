"""Clipping against the near and far planes, with fixed array shapes.

A triangle is clipped as a polygon (Sutherland-Hodgman) first against `depth >= near`, then
against `depth <= far`: at most 5 vertices, fanned into at most 3 triangles ("pieces"). Every
face therefore owns 3 piece slots, with a validity mask, so shapes never depend on the camera.
Each piece vertex carries its barycentric coordinates in the *original* face, so clipping
changes what is drawn but never how it is shaded. Differentiable in the vertex positions and
the camera (intersection points are linear in the vertices).

`clip_faces(..., xp=numpy)` runs the same steps in NumPy on the host: `render` counts the
binning needs of a scene that crosses a plane from exactly these pieces before it traces
(one compilation of a new structure, not a guess and a second one).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

PIECES_PER_FACE = 3


class Pieces(eqx.Module):
    """Clipped triangles: piece p = k * F + f is the k-th piece of face f.

    view: (P, 3, 3) view-space (x, y, depth) of the piece's vertices.
    bary: (P, 3, 3) row i = barycentric coordinates, in the original face, of piece vertex i.
    valid: (P,) the piece exists (the clipped polygon has enough vertices).
    face: (P,) index of the original face.
    """
    view: Float[Array, "P 3 3"]
    bary: Float[Array, "P 3 3"]
    valid: Bool[Array, " P"]
    face: Int[Array, " P"]


def _set_rows(xp, out, rows, slots, values, keep):
    """out[rows, slots] = values where `keep` (out: (F, S, C); rows, slots, keep: (F, M))."""
    if xp is np:
        out[rows[keep], slots[keep]] = values[keep]
        return out
    drop = out.shape[1]  # an out-of-range slot: scatters there are dropped
    return out.at[rows, xp.where(keep, slots, drop)].set(values, mode="drop")


def _clip_polygon(points: Array, count: Array, signed: Array, xp=jnp) -> tuple[Array, Array]:
    """Clips polygons (F, M, C) with `count` vertices to `signed >= 0` (signed: (F, M)).

    Edge i runs from vertex i to vertex (i + 1) mod count. Per edge: emit the start vertex if it
    is inside, then the crossing point if the edge crosses the plane. Returns (F, M + 1, C).
    """
    num, m, _ = points.shape
    i = xp.arange(m)
    nxt = xp.where(i[None, :] + 1 < count[:, None], i[None, :] + 1, 0)
    b = xp.take_along_axis(points, nxt[..., None], axis=1)
    db = xp.take_along_axis(signed, nxt, axis=1)
    da = signed
    edge = i[None, :] < count[:, None]
    a_in, b_in = da >= 0, db >= 0
    emit_a = edge & a_in
    emit_x = edge & (a_in != b_in)
    crossing_den = xp.where(emit_x, da - db, 1.0)
    t = xp.where(emit_x, da / crossing_den, 0.0)
    x = points + t[..., None] * (b - points)
    n_emit = emit_a.astype(xp.int32) + emit_x.astype(xp.int32)
    start = xp.cumsum(n_emit, axis=1) - n_emit
    rows = xp.broadcast_to(xp.arange(num)[:, None], (num, m))
    out = xp.zeros((num, m + 1, points.shape[2]), points.dtype)
    out = _set_rows(xp, out, rows, start, points, emit_a)
    out = _set_rows(xp, out, rows, start + emit_a, x, emit_x)
    return out, xp.sum(n_emit, axis=1)


def clip_faces(view_triangles: Float[Array, "F 3 3"], near: Array, far: Array, xp=jnp) -> Pieces:
    """Clips view-space triangles (x, y, depth) to near <= depth <= far (`xp`: jax.numpy, or
    numpy for the host's count of a concrete scene)."""
    num = view_triangles.shape[0]
    eye3 = xp.broadcast_to(xp.eye(3, dtype=view_triangles.dtype), (num, 3, 3))
    poly = xp.concatenate([view_triangles, eye3], axis=-1)  # (F, 3, 6)
    count = xp.full((num,), 3, xp.int32)
    poly, count = _clip_polygon(poly, count, poly[..., 2] - near, xp)
    poly, count = _clip_polygon(poly, count, far - poly[..., 2], xp)  # (F, 5, 6)
    fans = xp.array([[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    tris = poly[:, fans]  # (F, 3, 3, 6)
    valid = count[:, None] >= xp.arange(3)[None, :] + 3  # (F, 3)
    tris = xp.swapaxes(tris, 0, 1).reshape(PIECES_PER_FACE * num, 3, 6)
    valid = xp.swapaxes(valid, 0, 1).reshape(-1)
    # Pieces that do not exist hold zeros (depth 0): give them a harmless triangle at depth 1,
    # so that nothing downstream divides by their depth (a NaN there poisons gradients even
    # where the piece is masked out, e.g. when every face is behind the camera).
    harmless = xp.concatenate([xp.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]),
                               xp.eye(3)], axis=-1).astype(tris.dtype)
    tris = xp.where(valid[:, None, None], tris, harmless)
    face = xp.tile(xp.arange(num, dtype=xp.int32), PIECES_PER_FACE)
    return Pieces(view=tris[..., :3], bary=tris[..., 3:], valid=valid, face=face)


def unclipped_faces(view_triangles: Float[Array, "F 3 3"], near: Array,
                    far: Array) -> tuple[Pieces, Array]:
    """Each face as its own piece, for scenes where no face crosses the near or far plane.

    Faces wholly outside [near, far] are invalid; the second output counts the faces that
    cross a plane (which this shortcut would draw wrongly: the caller must then clip).
    """
    num = view_triangles.shape[0]
    depth = view_triangles[..., 2]
    lo, hi = jnp.min(depth, -1), jnp.max(depth, -1)
    inside = (lo >= near) & (hi <= far)
    outside = (hi < near) | (lo > far)
    crossing = jnp.sum(~inside & ~outside)
    # as in clip_faces: an undrawn face gets a harmless triangle at depth 1 (no division by
    # a depth <= 0 downstream, where a NaN would poison gradients through the masks)
    harmless = jnp.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]], view_triangles.dtype)
    view = jnp.where(inside[:, None, None], view_triangles, harmless)
    bary = jnp.broadcast_to(jnp.eye(3, dtype=view_triangles.dtype), (num, 3, 3))
    pieces = Pieces(view=view, bary=bary, valid=inside,
                    face=jnp.arange(num, dtype=jnp.int32))
    return pieces, crossing
