"""Scan conversion and z-buffering: binned candidate selection, then differentiable Fragments.

Two passes, as in DESIGN.md:

1. *Selection* (integer work, no gradient): every drawable piece goes into the tiles (8 x 8
   pixels in hard mode, 4 x 4 in soft mode: `tile_for`) that its screen box (widened by the
   soft margin) touches, as (tile, piece) pairs packed into one int32 key; one sort gives each
   tile its candidate list; chunks of tiles, busiest first, test their candidates pixel by
   pixel and keep the nearest one (hard) or the `K` nearest whose coverage exceeds 1e-4
   (soft), by integer min/max on keys that pack depth and candidate slot. Capacities (pairs,
   candidates per tile) are static; the counts that would be needed are returned so that the
   caller can detect an overflow and retry, never dropping a face silently.
2. *Fragments* (differentiable): for the selected pieces only, barycentrics, depth and the
   signed distance to the boundary are recomputed from the geometry, so gradients reach the
   vertices and the camera while the memory of the backward pass is O(H W K).
"""

from __future__ import annotations

import functools
import math
import operator
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .camera import pixel_centres_screen, screen_to_pixel
from .numerics import safe_divide

#: tile side (pixels) of the binning stage in soft mode, and the default of `Capacities`
TILE = 4
#: tile side in hard mode: a quarter as many tiles, so a third fewer (tile, piece) pairs to
#: form and sort (18,836 -> 11,868 for 20,480 faces at 256x256), for twice the candidates
#: per tile (26 -> 54); the 256x256 hard frame 11-13% faster side by side than with 4 (16:
#: no faster than 4). Soft mode stays at 4: there every candidate is kept in a sorted list of
#: K, and 8 made its forward 10% slower (ad-hoc A/B scripts, 2026-12-16; in the git history of
#: BENCHMARKS.md).
HARD_TILE = 8
#: pixels whose candidate tests run together in one step of the selection loop (16384: the
#: 256x256 selection pass 5-12% faster than 4096 or 32768, hard and soft, measured side by side)
CHUNK_PIXELS = 16384
#: coverage below which a face takes no part in soft blending (SCENE_FORMAT.md)
COVERAGE_MIN = 1e-4
COVERAGE_LOGIT = math.log(1.0 / COVERAGE_MIN - 1.0)
#: pieces with a smaller screen-space area (in screen units squared) are degenerate: not drawn
MIN_AREA = 1e-14


def tile_for(soft: bool) -> int:
    """The binning tile side of a render mode."""
    return TILE if soft else HARD_TILE


class Capacities(NamedTuple):
    """Static capacities of the binning stage (rounded to powers of two to limit recompiles),
    the tile side, and whether any face may cross the near or far plane (if none does, each
    face is one piece and clipping is skipped; a crossing face is reported as an overflow).
    `shadow_pairs`, `shadow_wide` and `shadow_slots` are the shadow binning's (pairs,
    triangles not inside one cube face, soft (point, occluder) pairs: diffphong/shadows.py; 0
    without shadows; the soft search's nearer binnings get 1/4 and 1/8 of `shadow_wide`:
    `shadow_binning.SOFT_SHARES`), `shadow_near` the pairs of those nearer binnings (0:
    `shadow_pairs`)."""
    pairs: int
    per_tile: int
    tile: int = TILE
    clip: bool = True
    shadow_pairs: int = 0
    shadow_wide: int = 0
    shadow_slots: int = 0
    shadow_near: int = 0


class RasterStats(NamedTuple):
    """What the selection pass needed; compare with the Capacities it ran with. `crossing`
    counts faces that cross the near or far plane (they need `Capacities.clip`)."""
    pairs_needed: Array
    per_tile_needed: Array
    crossing: Array | int = 0
    shadow_pairs_needed: Array | int = 0
    shadow_wide_needed: Array | int = 0
    shadow_slots_needed: Array | int = 0
    shadow_near_needed: Array | int = 0

    def overflows(self, caps: Capacities) -> dict:
        """Per field of `caps` that the run may exceed, whether it did."""
        over = {"pairs": self.pairs_needed > caps.pairs,
                "per_tile": self.per_tile_needed > caps.per_tile}
        if not caps.clip:
            over["clip"] = self.crossing > 0
        if caps.shadow_pairs:
            over.update(shadow_pairs=self.shadow_pairs_needed > caps.shadow_pairs,
                        shadow_wide=self.shadow_wide_needed > caps.shadow_wide,
                        shadow_slots=self.shadow_slots_needed > caps.shadow_slots,
                        shadow_near=self.shadow_near_needed
                        > (caps.shadow_near or caps.shadow_pairs))
        return over

    def overflow(self, caps: Capacities) -> Array:
        return functools.reduce(operator.or_, self.overflows(caps).values())


class Fragments(eqx.Module):
    """Per pixel and candidate (H, W, K), nearest first.

    face: index of the original face (global over the scene's objects); no gradient.
    bary: perspective-correct barycentric coordinates in the original face (world space);
        carry gradients to vertices and camera.
    depth: view-space depth (-z) of the point; carries gradients.
    dist2: signed squared screen-space distance to the drawn triangle's boundary
        (+ inside, - outside); carries gradients (soft mode only, zero in hard mode).
    valid: a face is there; no gradient.
    """
    face: Int[Array, "H W K"]
    bary: Float[Array, "H W K 3"]
    depth: Float[Array, "H W K"]
    dist2: Float[Array, "H W K"]
    valid: Bool[Array, "H W K"]


def _cross2(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def triangle_area2(tri: Float[Array, "... 3 2"]) -> Array:
    """Twice the signed screen-space area; positive for counter-clockwise (front-facing)."""
    return _cross2(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])


# ----------------------------------------------------------------------------- selection


def _tile_counts(width: int, height: int, tile: int) -> tuple[int, int]:
    return -(-width // tile), -(-height // tile)


def _bin_pairs(screen, ok, width, height, margin, caps, tile):
    """(tile, piece) pairs, one per tile that a drawable piece's widened screen box touches."""
    ntx, nty = _tile_counts(width, height, tile)
    num_tiles = ntx * nty
    pix = screen_to_pixel(screen, width, height)  # (P, 3, 2): column, row
    margin_px = margin * height / 2.0
    lo = jnp.clip(jnp.min(pix, axis=1) - margin_px, -1.0, float(max(width, height)) + 1)
    hi = jnp.clip(jnp.max(pix, axis=1) + margin_px, -1.0, float(max(width, height)) + 1)
    c0 = jnp.maximum(jnp.ceil(lo[:, 0]), 0).astype(jnp.int32)
    r0 = jnp.maximum(jnp.ceil(lo[:, 1]), 0).astype(jnp.int32)
    c1 = jnp.minimum(jnp.floor(hi[:, 0]), width - 1).astype(jnp.int32)
    r1 = jnp.minimum(jnp.floor(hi[:, 1]), height - 1).astype(jnp.int32)
    drawn = ok & (c0 <= c1) & (r0 <= r1)
    tx0, tx1, ty0, ty1 = c0 // tile, c1 // tile, r0 // tile, r1 // tile
    span = jnp.maximum(tx1 - tx0 + 1, 1)
    count = jnp.where(drawn, span * (ty1 - ty0 + 1), 0)
    ends = jnp.cumsum(count)
    total = ends[-1]

    q = jnp.arange(caps.pairs, dtype=jnp.int32)
    # p = searchsorted(ends, q, side="right"), the number of ends <= q, as a cumulative
    # histogram: one scatter of P ones and a cumsum (XLA's CPU binary search is a loop)
    hist = jnp.zeros(caps.pairs + 1, jnp.int32).at[jnp.minimum(ends, caps.pairs)].add(1)
    p = jnp.minimum(jnp.cumsum(hist[:-1]), screen.shape[0] - 1).astype(jnp.int32)
    local = q - (ends[p] - count[p])
    tile_id = (ty0[p] + local // span[p]) * ntx + tx0[p] + local % span[p]
    tile_id = jnp.where(q < total, tile_id, num_tiles)  # unused slots sort after every tile
    return tile_id.astype(jnp.int32), p, total, num_tiles


def _sort_pairs(major: Array, minor: Array, major_max: int, minor_max: int):
    """Sorts by (major, minor). XLA's CPU sort of one int32 operand is several times faster
    than a sort with a payload, so both go into one key when their bits fit."""
    minor_bits = max(1, int(minor_max).bit_length())
    if int(major_max).bit_length() + minor_bits <= 31:
        key = jnp.sort((major << minor_bits) | minor)
        return key >> minor_bits, key & ((1 << minor_bits) - 1)
    return jax.lax.sort((major, minor), num_keys=2)


def _piece_rows(screen: Array, depth: Array, soft: bool, perspective: bool) -> Array:
    """Per piece, what the pixel test needs (screen space, no gradient): barycentrics as three
    affine functions of the pixel, the per-corner depth key, and for soft mode the corners
    and inverse squared edge lengths (for the distance to the boundary)."""
    a, b, c = screen[:, 0], screen[:, 1], screen[:, 2]
    area = triangle_area2(screen)
    area = jnp.where(jnp.abs(area) > 0, area, 1.0)
    cols = []
    for u, v in ((b, c), (c, a), (a, b)):  # weight of the corner opposite edge (u, v)
        e = v - u
        cols += [-e[:, 1] / area, e[:, 0] / area, (e[:, 1] * u[:, 0] - e[:, 0] * u[:, 1]) / area]
    zkey = 1.0 / jnp.maximum(depth, 1e-30) if perspective else depth
    cols += [zkey[:, 0], zkey[:, 1], zkey[:, 2]]
    if not soft:  # the key as corner 2's plus the weights of corners 0 and 1 (`_pixel_keys`)
        cols += [zkey[:, 0] - zkey[:, 2], zkey[:, 1] - zkey[:, 2]]
    if soft:
        for u, v in ((a, b), (b, c), (c, a)):
            e = v - u
            len2 = jnp.sum(e * e, -1)
            cols += [u[:, 0], u[:, 1], e[:, 0], e[:, 1],
                     jnp.where(len2 > 0, 1.0 / jnp.where(len2 > 0, len2, 1.0), 0.0)]
    return jnp.stack(cols, -1)


def _pixel_keys(r: Array, px: Array, py: Array, valid: Array, soft: bool, perspective: bool,
                thr2: Array) -> Array:
    """Depth keys (smaller = nearer; inf where not drawn) of pieces r (N, R) at pixels (N, TT)."""
    col = lambda i: r[:, i, None]
    w = [col(3 * i) * px + col(3 * i + 1) * py + col(3 * i + 2) for i in range(3)]
    inside = (w[0] >= 0) & (w[1] >= 0) & (w[2] >= 0)
    if soft:
        d2 = None
        for i in range(3):
            ux, uy, ex, ey, inv = (col(12 + 5 * i + j) for j in range(5))
            dx, dy = px - ux, py - uy
            t = jnp.clip((dx * ex + dy * ey) * inv, 0.0, 1.0)
            qx, qy = dx - t * ex, dy - t * ey
            e2 = qx * qx + qy * qy
            d2 = e2 if d2 is None else jnp.minimum(d2, e2)
        keep = inside | (d2 < thr2)
        w = [jnp.maximum(x, 0.0) for x in w]
        s = w[0] + w[1] + w[2]
        inv_s = 1.0 / jnp.where(s > 0, s, 1.0)
        w = [x * inv_s for x in w]
        z = w[0] * col(9) + w[1] * col(10) + w[2] * col(11)
    else:
        keep = inside
        # The weights (w0, w1, 1 - w0 - w1), which sum to 1, not the three affine functions:
        # at a sliver (tiny screen area, huge coefficients) those cancel in float32 and need
        # not sum to 1 (0.9957 at a grazing front face of an icosphere's outline), an error
        # relative to the depth itself that let a back face 7e-4 farther win. Summing to 1,
        # the key is that of a point of the face's plane, its error relative to the depth
        # range across the face. The same as dividing by the sum, without the division (and
        # one product fewer than before).
        z = col(11) + w[0] * col(12) + w[1] * col(13)
    if perspective:
        z = -z  # the largest sum of w / depth is the nearest point
    return jnp.where(keep & valid[:, None], z, jnp.inf)


def _packed_keys(z: Array, slot: Array, slot_bits: int) -> Array:
    """Depth keys z >= 0 as int32 that sort like the floats, with the candidate's slot in
    the low `slot_bits` bits: one integer carries both the order and the identity, so that
    keeping the k nearest is a chain of integer min/max (which vectorizes), and no two
    candidates tie. Keys closer than 2**(slot_bits - 23) relative (float32; 2**(slot_bits - 52)
    for float64) are ordered by slot. int32 for float32, int64 for float64 (under x64)."""
    key_dtype = jnp.int32 if z.dtype == jnp.float32 else jnp.int64
    bits = jax.lax.bitcast_convert_type(z, key_dtype)  # non-negative floats sort as integers
    mask = (1 << slot_bits) - 1
    return jnp.where(z < jnp.inf, (bits & ~mask) | slot.astype(key_dtype),
                     jnp.iinfo(key_dtype).max)


def _insert(buf: tuple, key: Array) -> tuple:
    """Inserts `key` into the per-pixel lists (k separate (N, TT) arrays, ascending)."""
    out = []
    for b in buf:
        out.append(jnp.minimum(b, key))
        key = jnp.maximum(b, key)
    return tuple(out)


def select_candidates(screen, depth, ok, width, height, margin, thr2, k, soft, perspective, caps):
    """Selection pass: piece ids (H, W, K), validity, and the capacities it needed.

    Pairs are grouped by tile; tiles are processed in chunks of about CHUNK_PIXELS pixels,
    the busiest first, and each chunk loops over its candidates only as far as its busiest
    tile needs, so the work follows the real candidate counts, not the capacity, and empty
    tiles cost nothing. Every pixel keeps its k nearest candidates, sorted, as it goes.
    """
    tile = caps.tile
    ntx, nty = _tile_counts(width, height, tile)
    num_pieces = screen.shape[0]
    tile_id, p, total, num_tiles = _bin_pairs(screen, ok, width, height, margin, caps, tile)
    tile_id, p = _sort_pairs(tile_id, p, num_tiles, num_pieces - 1)
    tiles = jnp.arange(num_tiles + 1, dtype=jnp.int32)
    # pairs per tile, and where each tile's run starts in the sorted list
    needed = jnp.zeros(num_tiles + 1, jnp.int32).at[tile_id].add(1)
    start = (jnp.cumsum(needed) - needed).astype(jnp.int32)
    needed = needed.at[num_tiles].set(0)  # the padding tile
    count = jnp.minimum(needed, caps.per_tile)
    # a tile's candidate j is p[start + j]: gathered where it is used (chunk by chunk in the
    # loop, and once per pixel at the end), not as a (tiles, per_tile) table (2-5% of the
    # 256x256 frame, hard and soft, side by side)
    rows = _piece_rows(screen, depth, soft, perspective)

    tt = tile * tile
    chunk = max(1, min(num_tiles, CHUNK_PIXELS // tt))
    num_chunks = -(-num_tiles // chunk)
    busiest, order = _sort_pairs(caps.per_tile - count[:num_tiles], tiles[:num_tiles],
                                 caps.per_tile, num_tiles)
    pad = num_chunks * chunk - num_tiles
    order = jnp.concatenate([order, jnp.full((pad,), num_tiles, jnp.int32)])
    chunk_max = jnp.concatenate([caps.per_tile - busiest, jnp.zeros((pad,), jnp.int32)])[::chunk]

    aspect = width / height
    lx = (jnp.arange(tt, dtype=jnp.int32) % tile)[None]
    ly = (jnp.arange(tt, dtype=jnp.int32) // tile)[None]
    dtype = screen.dtype
    slot_bits = max(1, int(caps.per_tile - 1).bit_length())
    key_dtype = jnp.int32 if dtype == jnp.float32 else jnp.int64  # float64 under x64
    none = jnp.iinfo(key_dtype).max
    # Keys are packed relative to the nearest corner key of each tile's candidates, so that
    # their precision follows the tile's depth range, not the distance to the camera.
    corner_keys = -rows[:, 9:12] if perspective else rows[:, 9:12]
    piece_min = jnp.min(corner_keys, axis=1)
    tile_base = jnp.full(num_tiles + 1, jnp.inf, dtype).at[tile_id].min(
        piece_min[p], indices_are_sorted=True)
    tile_base = jnp.where(tile_base < jnp.inf, tile_base, 0.0)

    def one_chunk(c, out):
        ids = jax.lax.dynamic_slice(order, (c * chunk,), (chunk,))
        cnt, first, base = count[ids], start[ids], tile_base[ids][:, None]
        column = (ids % ntx)[:, None] * tile + lx
        row = (ids // ntx)[:, None] * tile + ly
        px = (2.0 * (column.astype(dtype) + 0.5) / width - 1.0) * aspect
        py = 1.0 - 2.0 * (row.astype(dtype) + 0.5) / height

        def one_candidate(j, buf):
            piece = p[jnp.minimum(first + j, caps.pairs - 1)]
            z = _pixel_keys(rows[piece], px, py, j < cnt, soft, perspective, thr2)
            return _insert(buf, _packed_keys(jnp.maximum(z - base, 0.0), j, slot_bits))

        init = (jnp.full((chunk, tt), none, key_dtype),) * k
        buf = jax.lax.fori_loop(0, chunk_max[c], one_candidate, init)
        return out.at[c].set(jnp.stack(buf, -1))

    out = jnp.full((num_chunks, chunk, tt, k), none, key_dtype)
    _, out = jax.lax.while_loop(
        lambda s: (s[0] < num_chunks) & (chunk_max[jnp.minimum(s[0], num_chunks - 1)] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), out))
    keys = jnp.full((num_tiles + 1, tt, k), none, key_dtype).at[order].set(
        out.reshape(-1, tt, k))[:num_tiles]
    found = keys != none
    slots = (keys & ((1 << slot_bits) - 1)).astype(jnp.int32)
    ids = p[jnp.minimum(start[:num_tiles, None, None] + jnp.where(found, slots, 0), caps.pairs - 1)]
    ids = _untile(ids, nty, ntx, tile, k)[:height, :width]
    found = _untile(found, nty, ntx, tile, k)[:height, :width]
    return ids, found, RasterStats(total, jnp.max(needed))


def _untile(x: Array, nty: int, ntx: int, tile: int, k: int) -> Array:
    x = x.reshape(nty, ntx, tile, tile, k).transpose(0, 2, 1, 3, 4)
    return x.reshape(nty * tile, ntx * tile, k)


# ----------------------------------------------------------------------------- fragments


def rasterize_pieces(screen: Float[Array, "P 3 2"], depth: Float[Array, "P 3"],
                     bary: Float[Array, "P 3 3"] | None, face: Int[Array, " P"], ok: Bool[Array, " P"],
                     *, width: int, height: int, k: int, soft: bool, perspective: bool,
                     sigma: Array, caps: Capacities) -> tuple[Fragments, RasterStats]:
    """Fragments of drawable pieces (screen space, view depth, original-face barycentrics).

    `ok` marks pieces that may be drawn (exist, not culled, not degenerate). In hard mode
    k = 1 and `sigma` is unused. `bary` None: every piece is its whole face (no clipping).
    """
    thr2 = sigma * COVERAGE_LOGIT if soft else jnp.zeros((), screen.dtype)
    margin = jnp.sqrt(thr2) if soft else jnp.zeros((), screen.dtype)
    ids, found, stats = select_candidates(jax.lax.stop_gradient(screen), jax.lax.stop_gradient(depth), ok,
                                width, height, jax.lax.stop_gradient(margin),
                                jax.lax.stop_gradient(thr2), k, soft, perspective, caps)
    ids = jnp.where(found, ids, 0)
    xs, ys = pixel_centres_screen(width, height, screen.dtype)
    px, py = xs[None, :, None], ys[:, None, None]
    # One gather per column of the pieces' table, and every quantity as its own (H, W, K)
    # array: XLA's CPU backend vectorizes those, not a minor axis of 3. Gathering whole rows
    # and slicing them costs more: the transpose then rebuilds (H, W, K, 9) cotangent rows
    # in one fusion with the derivative arithmetic, a loop over the minor axis that does not
    # vectorize (49 ms of a 254 ms soft 256x256 forward+backward, BENCHMARKS.md); one
    # scatter-add of scalars per column is cheaper.
    num = screen.shape[0]
    parts = [screen.reshape(num, 6), depth] + ([] if bary is None else [bary.reshape(num, 9)])
    table = jnp.concatenate(parts, -1)
    c = [table[:, i][ids] for i in range(table.shape[1])]
    corners = [(c[0], c[1]), (c[2], c[3]), (c[4], c[5])]
    (ax, ay), (bx, by), (cx, cy) = corners
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    area = jnp.where(found & (jnp.abs(area) > 0), area, 1.0)
    w = [((vx - ux) * (py - uy) - (vy - uy) * (px - ux)) / area
         for (ux, uy), (vx, vy) in ((corners[1], corners[2]), (corners[2], corners[0]),
                                    (corners[0], corners[1]))]
    if soft:
        inside = (w[0] >= 0) & (w[1] >= 0) & (w[2] >= 0)
        d2 = None
        for i in range(3):
            (ux, uy), (vx, vy) = corners[i], corners[(i + 1) % 3]
            ex, ey = vx - ux, vy - uy
            t = jnp.clip(safe_divide((px - ux) * ex + (py - uy) * ey, ex * ex + ey * ey), 0.0, 1.0)
            e2 = (px - ux - t * ex) ** 2 + (py - uy - t * ey) ** 2
            d2 = e2 if d2 is None else jnp.minimum(d2, e2)
        dist2 = jnp.where(inside, d2, -d2)
        w = [jnp.maximum(x, 0.0) for x in w]
        s = w[0] + w[1] + w[2]
        s = jnp.where(s > 0, s, 1.0)
        w = [x / s for x in w]
    else:
        dist2 = jnp.zeros(ids.shape, screen.dtype)
        # Hard mode: at a sliver the screen-space barycentrics need not sum to 1 in float32
        # (as in `_pixel_keys`), which would scale the depth (and, orthographic, the point):
        # renormalised. Perspective: the corrected weights below are rescaled anyway, so
        # only the depth takes the sum (dividing all three weights first cost more).
        total = w[0] + w[1] + w[2]
        total = jnp.where(total != 0, total, 1.0)
        if not perspective:
            w = [x / total for x in w]
    if perspective:
        w = [x / zc for x, zc in zip(w, c[6:9])]
        s = w[0] + w[1] + w[2]
        s = jnp.where(s > 0, s, 1.0)
        w = [x / s for x in w]
        z = 1.0 / s if soft else total / s
    else:
        z = w[0] * c[6] + w[1] * c[7] + w[2] * c[8]
    if bary is None:  # each piece is its whole face
        orig = jnp.stack(w, -1)
    else:
        orig = jnp.stack([w[0] * c[9 + j] + w[1] * c[12 + j] + w[2] * c[15 + j]
                          for j in range(3)], -1)
    frags = Fragments(face=jnp.where(found, face[ids], 0), bary=orig, depth=z, dist2=dist2,
                      valid=found)
    return frags, stats


def default_capacities(num_pieces: int, k: int, clip: bool = True, tile: int = TILE) -> Capacities:
    """A first guess; the renderer retries with what the selection pass reports it needed."""
    return Capacities(pairs=_pow2(max(4096, num_pieces)), per_tile=_pow2(max(32, k)), tile=tile,
                      clip=clip)


def capacities_for(stats: RasterStats, caps: Capacities, k: int) -> Capacities:
    """Capacities that fit `stats` with some headroom, never smaller than `caps`."""
    pairs = max(caps.pairs, headroom(stats.pairs_needed))
    per_tile = max(caps.per_tile, headroom(stats.per_tile_needed), _pow2(k))
    clip = caps.clip or bool(int(stats.crossing) > 0)
    shadow = caps[4:]
    if caps.shadow_pairs:  # grown as the rasterizer's
        sort_sized = lambda n: headroom(n, _quarter_octave)  # noqa: E731
        near = int(stats.shadow_near_needed)
        shadow = (max(caps.shadow_pairs, sort_sized(stats.shadow_pairs_needed)),
                  max(caps.shadow_wide, headroom(stats.shadow_wide_needed)),
                  max(caps.shadow_slots, sort_sized(stats.shadow_slots_needed)),
                  max(caps.shadow_near, sort_sized(near)) if near else caps.shadow_near)
    return Capacities(pairs, per_tile, caps.tile, clip, *shadow)


def headroom(needed, rounding=None) -> int:
    """The capacity for `needed`: a quarter more, rounded up by `rounding` (a power of two
    unless given)."""
    return (rounding or _pow2)(int(int(needed) * 1.25) + 1)


def _pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


def _quarter_octave(n: int) -> int:
    """The smallest of 4, 5, 6 or 7 times a power of two that is at least n (>= 4): a
    capacity at most 25% above n, for the arrays whose sort dominates (the shadow pairs)."""
    shift = max(0, int(max(n, 4) - 1).bit_length() - 3)
    return -(-max(n, 4) // (1 << shift)) << shift
