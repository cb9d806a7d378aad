"""Scan conversion and z-buffering: binned candidate selection, then differentiable Fragments.

Two passes, as in DESIGN.md:

1. *Selection* (integer work, no gradient): every drawable piece goes into the 8x8-pixel tiles
   that its screen box (widened by the soft margin) touches, as (tile, piece) pairs; one sort
   by (tile, nearest depth) gives each tile its candidate list; each pixel of a tile tests its
   tile's candidates and keeps the nearest one (hard) or the `K` nearest whose coverage
   exceeds 1e-4 (soft). Capacities (pairs, candidates per tile) are static; the counts that
   would be needed are returned so that the caller can detect an overflow and retry, never
   dropping a face silently.
2. *Fragments* (differentiable): for the selected pieces only, barycentrics, depth and the
   signed distance to the boundary are recomputed from the geometry, so gradients reach the
   vertices and the camera while the memory of the backward pass is O(H W K).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .camera import pixel_centres_screen, screen_to_pixel
from .numerics import safe_divide

TILE = 8
#: coverage below which a face takes no part in soft blending (SCENE_FORMAT.md)
COVERAGE_MIN = 1e-4
COVERAGE_LOGIT = math.log(1.0 / COVERAGE_MIN - 1.0)
#: pieces with a smaller screen-space area (in screen units squared) are degenerate: not drawn
MIN_AREA = 1e-14


class Capacities(NamedTuple):
    """Static capacities of the binning stage (rounded to powers of two to limit recompiles)."""
    pairs: int
    per_tile: int


class RasterStats(NamedTuple):
    """What the selection pass needed; compare with the Capacities it ran with."""
    pairs_needed: Array
    per_tile_needed: Array

    def overflow(self, caps: Capacities) -> Array:
        return (self.pairs_needed > caps.pairs) | (self.per_tile_needed > caps.per_tile)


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


def _barycentric(tri: Array, p: Array, area: Array) -> Array:
    """Screen-space barycentrics of points p (..., 2) in triangles tri (..., 3, 2)."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    w0 = _cross2(c - b, p - b)
    w1 = _cross2(a - c, p - c)
    w2 = _cross2(b - a, p - a)
    return jnp.stack([w0, w1, w2], axis=-1) / area[..., None]


def _boundary_dist2(tri: Array, p: Array) -> Array:
    """Squared distance from p to the nearest of the triangle's three edge segments."""
    best = None
    for i in range(3):
        a, b = tri[..., i, :], tri[..., (i + 1) % 3, :]
        e = b - a
        t = jnp.clip(safe_divide(jnp.sum((p - a) * e, -1), jnp.sum(e * e, -1)), 0.0, 1.0)
        q = a + t[..., None] * e
        d2 = jnp.sum((p - q) ** 2, -1)
        best = d2 if best is None else jnp.minimum(best, d2)
    return best


def _correct(bary: Array, z: Array, perspective: bool) -> tuple[Array, Array]:
    """Perspective-correct barycentrics (from screen-space ones) and the depth they give."""
    if not perspective:
        return bary, jnp.sum(bary * z, -1)
    w = bary / z
    s = jnp.sum(w, -1)
    s = jnp.where(s > 0, s, 1.0)
    return w / s[..., None], 1.0 / s


def _clip_bary(bary: Array) -> Array:
    b = jnp.maximum(bary, 0.0)
    s = jnp.sum(b, -1, keepdims=True)
    return b / jnp.where(s > 0, s, 1.0)


# ----------------------------------------------------------------------------- selection


def _bin_pairs(screen, ok, width, height, margin, caps):
    """(tile, piece) pairs sorted by tile then nearest depth; candidates per tile."""
    ntx, nty = -(-width // TILE), -(-height // TILE)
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
    tx0, tx1, ty0, ty1 = c0 // TILE, c1 // TILE, r0 // TILE, r1 // TILE
    span = jnp.maximum(tx1 - tx0 + 1, 1)
    count = jnp.where(drawn, span * (ty1 - ty0 + 1), 0)
    ends = jnp.cumsum(count)
    total = ends[-1]

    q = jnp.arange(caps.pairs, dtype=jnp.int32)
    p = jnp.minimum(jnp.searchsorted(ends, q, side="right"), screen.shape[0] - 1)
    local = q - (ends[p] - count[p])
    tile = (ty0[p] + local // span[p]) * ntx + tx0[p] + local % span[p]
    used = q < total
    tile = jnp.where(used, tile, num_tiles)  # unused slots sort after every tile
    return tile, p, used, total, num_tiles


def _select(screen, depth, ok, width, height, margin, thr2, k, soft, perspective, caps):
    """Selection pass: piece ids (H, W, K), validity, and the capacities it needed."""
    ntx, nty = -(-width // TILE), -(-height // TILE)
    tile, p, used, total, num_tiles = _bin_pairs(screen, ok, width, height, margin, caps)
    zkey = jnp.where(used, jnp.min(depth, axis=1)[p], jnp.inf)
    tile, _, p = jax.lax.sort((tile, zkey, p), num_keys=2)
    tiles = jnp.arange(num_tiles, dtype=jnp.int32)
    start = jnp.searchsorted(tile, tiles, side="left")
    per_tile = jnp.searchsorted(tile, tiles, side="right") - start
    slot = jnp.arange(caps.per_tile)
    cand = p[jnp.minimum(start[:, None] + slot[None, :], caps.pairs - 1)]  # (T, C)
    cand_ok = slot[None, :] < per_tile[:, None]

    aspect = width / height  # the padded grid of whole tiles uses the real image's mapping
    xs = (2.0 * (jnp.arange(ntx * TILE, dtype=screen.dtype) + 0.5) / width - 1.0) * aspect
    ys = 1.0 - 2.0 * (jnp.arange(nty * TILE, dtype=screen.dtype) + 0.5) / height
    gy, gx = jnp.meshgrid(ys, xs, indexing="ij")
    grid = jnp.stack([gx, gy], -1).reshape(nty, TILE, ntx, TILE, 2)
    grid = grid.transpose(0, 2, 1, 3, 4).reshape(num_tiles, TILE * TILE, 2)

    def one_tile(args):
        cand, cand_ok, pts = args  # (C,), (C,), (TT, 2)
        tri = screen[cand][None]  # (1, C, 3, 2)
        z = depth[cand][None]
        area = triangle_area2(tri)
        area = jnp.where(jnp.abs(area) > 0, area, 1.0)
        pt = pts[:, None, :]
        bary = _barycentric(tri, pt, area)  # (TT, C, 3)
        inside = jnp.all(bary >= 0, -1)
        if soft:
            d2 = _boundary_dist2(tri, pt)
            keep = cand_ok[None] & (inside | (d2 < thr2))
            bary = _clip_bary(bary)
        else:
            keep = cand_ok[None] & inside
        _, zp = _correct(bary, z, perspective)
        zp = jnp.where(keep, zp, jnp.inf)
        if k == 1:
            best = jnp.argmin(zp, axis=-1)[:, None]
            found = jnp.take_along_axis(zp, best, -1) < jnp.inf
        else:
            neg, best = jax.lax.top_k(-zp, k)
            found = neg > -jnp.inf
        return cand[best], found

    batch = max(1, min(num_tiles, (1 << 21) // (TILE * TILE * caps.per_tile)))
    ids, found = jax.lax.map(one_tile, (cand, cand_ok, grid), batch_size=batch)
    ids = _untile(ids, nty, ntx, k)[:height, :width]
    found = _untile(found, nty, ntx, k)[:height, :width]
    return ids, found, RasterStats(total, jnp.max(per_tile))


def _untile(x: Array, nty: int, ntx: int, k: int) -> Array:
    x = x.reshape(nty, ntx, TILE, TILE, k).transpose(0, 2, 1, 3, 4)
    return x.reshape(nty * TILE, ntx * TILE, k)


# ----------------------------------------------------------------------------- fragments


def rasterize_pieces(screen: Float[Array, "P 3 2"], depth: Float[Array, "P 3"],
                     bary: Float[Array, "P 3 3"], face: Int[Array, " P"], ok: Bool[Array, " P"],
                     *, width: int, height: int, k: int, soft: bool, perspective: bool,
                     sigma: Array, caps: Capacities) -> tuple[Fragments, RasterStats]:
    """Fragments of drawable pieces (screen space, view depth, original-face barycentrics).

    `ok` marks pieces that may be drawn (exist, not culled, not degenerate). In hard mode
    k = 1 and `sigma` is unused.
    """
    thr2 = sigma * COVERAGE_LOGIT if soft else jnp.zeros((), screen.dtype)
    margin = jnp.sqrt(thr2) if soft else jnp.zeros((), screen.dtype)
    ids, found, stats = _select(jax.lax.stop_gradient(screen), jax.lax.stop_gradient(depth), ok,
                                width, height, jax.lax.stop_gradient(margin),
                                jax.lax.stop_gradient(thr2), k, soft, perspective, caps)
    ids = jnp.where(found, ids, 0)
    xs, ys = pixel_centres_screen(width, height, screen.dtype)
    gy, gx = jnp.meshgrid(ys, xs, indexing="ij")
    pts = jnp.stack([gx, gy], -1)[:, :, None, :]  # (H, W, 1, 2)
    tri = screen[ids]  # (H, W, K, 3, 2)
    area = triangle_area2(tri)
    area = jnp.where(found & (jnp.abs(area) > 0), area, 1.0)
    b = _barycentric(tri, pts, area)
    if soft:
        inside = jnp.all(b >= 0, -1)
        d2 = _boundary_dist2(tri, pts)
        dist2 = jnp.where(inside, d2, -d2)
        b = _clip_bary(b)
    else:
        dist2 = jnp.zeros(ids.shape, screen.dtype)
    b, z = _correct(b, depth[ids], perspective)
    orig = jnp.einsum("hwki,hwkij->hwkj", b, bary[ids])
    frags = Fragments(face=jnp.where(found, face[ids], 0), bary=orig, depth=z, dist2=dist2,
                      valid=found)
    return frags, stats


def default_capacities(num_pieces: int, k: int) -> Capacities:
    """A first guess; the renderer retries with what the selection pass reports it needed."""
    return Capacities(pairs=_pow2(max(4096, num_pieces)), per_tile=_pow2(max(32, k)))


def capacities_for(stats: RasterStats, caps: Capacities, k: int) -> Capacities:
    """Capacities that fit `stats` with some headroom, never smaller than `caps`."""
    pairs = max(caps.pairs, _pow2(int(int(stats.pairs_needed) * 1.25) + 1))
    per_tile = max(caps.per_tile, _pow2(int(int(stats.per_tile_needed) * 1.25) + 1), _pow2(k))
    return Capacities(pairs=pairs, per_tile=per_tile)


def _pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())
