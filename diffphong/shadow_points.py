"""The shadow rays' side of the light's view (diffphong/shadows.py): each point's tile
(`point_tiles`), what both shadow loops need of a point (`points_setup`: its direction and
distance, its tile's run of triangles and, for soft shadows, how many of them are nearer
than it, `nearer`),
and the points ordered by that work (`by_work`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .raster import _sort_pairs
from .shadow_binning import (CHUNK, GRID, _in_face_frame, _major_face, _tile,
                             bin_faces, grid_for, in_frame, light_frame)


def point_tiles(q: Array, grid: int = GRID) -> Array:
    """The tile of each direction q (N, 3) from the light: its cube face and the tile of
    (u, v) on it."""
    face = _major_face(q, jnp)
    x, y, z = _in_face_frame(q, face, jnp)
    safe = jnp.where(z > 0, z, 1.0)
    ok = jnp.ones(z.shape, bool)
    tile = lambda w: _tile(jnp.clip(w / safe, -1, 1), ok, jnp, grid)
    return (face * grid + tile(y)) * grid + tile(x)


#: pixels per side of the image blocks that `by_work` orders as one (16 pixels a block)
BLOCK_SIDE = 4


def image_blocks(shape: tuple[int, ...], side: int = BLOCK_SIDE):
    """The layout (height, width, points a pixel, side) of the `side` x `side` pixel blocks of
    an image-shaped array of points (H, W, ...: flattened in C order) that `by_work` orders
    as one (`block_indices`); None where the shape is not an image's (fewer than two axes)."""
    if len(shape) < 2:
        return None
    return int(shape[0]), int(shape[1]), int(np.prod(shape[2:], dtype=np.int64)), side


def block_indices(blocks, xp=jnp):
    """The flat indices of the points of each block of `blocks` (`image_blocks`), (blocks,
    side * side * points a pixel), row after row of blocks; n (the number of points) where a
    block runs past the image's edge. Computed, not stored (a large image's table would be a
    constant of its program)."""
    h, w, rest, side = blocks
    rows, cols = -(-h // side), -(-w // side)
    size = side * side * rest
    k = xp.arange(rows * cols * size, dtype=np.int32).reshape(rows * cols, size)
    block, within = k // size, k % size
    i = block // cols * side + within // (side * rest)
    j = block % cols * side + within // rest % side
    inside = (i < h) & (j < w)
    return xp.where(inside, (i * w + j) * rest + within % rest, h * w * rest).astype(np.int32)


def by_work(counts: Array, chunk: int = CHUNK, blocks: tuple | None = None):
    """Points ordered by their count of candidates, busiest first, padded to whole chunks
    of `chunk`, and each chunk's largest count (0 for the chunks with nothing to test, which
    come last). Given `blocks` (`image_blocks`), whole blocks are ordered by their largest
    count instead (a sort of a sixteenth as many keys: neighbouring pixels see the light
    through neighbouring tiles, so a block's counts are alike; the padding of a block at the
    image's edge is point 0 with a count of 0)."""
    n = counts.shape[0]
    if blocks is None:
        top = (1 << max(1, 30 - int(n - 1).bit_length())) - 1  # the sort key packs both
        _, order = _sort_pairs(top - jnp.minimum(counts, top), jnp.arange(n, dtype=jnp.int32),
                               top, n - 1)
        work = counts[order]
    else:
        table = block_indices(blocks)
        counts_ext = jnp.concatenate([counts, jnp.zeros((1,), counts.dtype)])
        top = (1 << max(1, 30 - int(table.shape[0] - 1).bit_length())) - 1
        busiest = jnp.max(counts_ext[table], 1)
        _, block_order = _sort_pairs(top - jnp.minimum(busiest, top),
                                     jnp.arange(table.shape[0], dtype=jnp.int32),
                                     top, table.shape[0] - 1)
        order = table[block_order].reshape(-1)
        work = counts_ext[order]
        order = jnp.where(order < n, order, 0)
    chunks = -(-order.shape[0] // chunk)
    pad = chunks * chunk - order.shape[0]
    order = jnp.concatenate([order, jnp.zeros((pad,), jnp.int32)])
    work = jnp.concatenate([work, jnp.zeros((pad,), counts.dtype)])
    return order, work, jnp.max(work.reshape(chunks, chunk), 1)


def points_setup(points, valid, light_position, tri, bias, margin, caps, soft, upto=None,
                 keep=None, groups=()):
    """What both loops need: the bins, each point's direction q and distance d from the
    light, its tile's start, the distance within which a triangle may shade it, which points
    are tested at all, each point's count of candidates: for soft shadows its tile's
    triangles nearer than that distance (`nearer`), or than `upto` (per point, at most that
    distance) where given, for the loop tests no others; for hard ones all its tile's (bins
    in the mesh's order, `bin_faces`, which counts `groups` in every tile); each point's
    tile; and the cube map's orientation, in which points and
    triangles are binned (q and d are the world's): for soft shadows `light_frame`, whose
    face centre holds a compact scene; for hard ones (None) the world's axes, whose tiles
    are narrower off a face's centre: turned, the hard ball on the ground at 256x256 took
    13.3 against 11.3 ms (`hard_occluded`, side by side). Only the triangles `keep` keeps
    are binned, where given."""
    capacity, wide_capacity = caps
    dirs = tri - light_position
    frame = light_frame(dirs) if soft else None
    turn = (lambda x: x) if frame is None else (lambda x: in_frame(x, frame))  # noqa: E731
    bins = bin_faces(turn(dirs), margin, capacity, wide_capacity, soft, keep=keep,
                     groups=groups)
    q = points - light_position
    d = jnp.sqrt(jnp.sum(q * q, -1))
    tile = point_tiles(turn(q), grid_for(tri.shape[0], soft))
    limit = (d - bias) * (1.0 + 1e-5) + 1e-30  # rounding of the bounds: never too few
    first = bins.start[tile]
    valid = valid & (d > 2 * bias)
    counts = jnp.where(valid, bins.count[tile], 0)
    if soft:
        counts = nearer(bins, first, counts, limit if upto is None else upto(d, limit), capacity)
    return bins, q, d, first, limit, valid, counts, tile, frame


def nearer(bins, first, counts, limit, capacity):
    """Per point, how many of its tile's triangles (a run of `counts` from `first`, bounds
    ascending) have a distance bound below `limit`: a branchless binary search in the run,
    one power of two a step, from the largest below the longest run."""
    top = jnp.maximum(jnp.max(counts, initial=0), 1).astype(jnp.int32)

    def step(state):
        k, lo = state
        probe = lo + jnp.left_shift(jnp.int32(1), k)
        below = bins.bound[jnp.minimum(first + probe - 1, capacity - 1)] < limit
        return k - 1, jnp.where((probe <= counts) & below, probe, lo)

    _, lo = jax.lax.while_loop(lambda s: s[0] >= 0, step,
                               (31 - jax.lax.clz(top), jnp.zeros_like(counts)))
    return lo
