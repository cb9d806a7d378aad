"""Shadows (SCENE_FORMAT.md, "Shadows"): the page's shadow rays, binned in the light's view.

Hard visibility is exact: a point P is in shadow of a light where some triangle of the scene
(every object, either side) meets the ray `P + t L` with `bias < t < d - bias`. Testing every
point against every triangle costs points x faces; instead the shadow rays themselves are
binned around the light (the irregular z-buffer). A ray from P to the light has, at every
point, the direction of P as seen from the light, so a triangle can only stop it if the
triangle's directions from the light contain P's. Directions are mapped onto the six faces of
a cube around the light (face coordinates u = x/z, v = y/z in [-1, 1]), each face cut into
`GRID` x `GRID` tiles. Each triangle goes into the tiles of the bounding box of its directions
on each cube face: the box of the triangle clipped to the face's frustum, found without
clipping as the box of the clipped polygon's possible corners (the triangle's corners inside
the frustum, its edges' crossings of the frustum's four planes, and the frustum's four corner
rays where they meet the triangle). (tile, triangle) pairs are sorted, as the camera's binning
does (`raster._sort_pairs`), and each point is tested, with the page's ray-triangle test, only
against the triangles of its tile. The frusta are widened a little, and the boxes too, so that
rounding never loses a triangle: binning only chooses which exact tests run.

Soft visibility (soft mode): `prod_j (1 - D_j)` over the triangles j whose plane the segment
from the light to P meets within the same window (at `light + lam_j (P - light)`), with the
coverage `D_j = sigmoid(delta_j * s_j^2 * c_j^2 / width)`: c_j is the chordal distance, on
the unit sphere of directions around the light, from P's direction to the spherical triangle
of j's corners, delta_j = +1 inside and -1 outside, and s_j = max(1, lam_j / (1 - lam_j))
measures an occluder nearer to P than to the light as seen from P (docs/SCENE_FORMAT.md).
The same binning with a margin (s_j >= 1 only shrinks it) finds the triangles of coverage
above 1e-4; up to `slots` of them per point are kept (more is an overflow, reported as the
camera's binning reports one) and their coverage is recomputed differentiably, so gradients
reach the light, the occluders' vertices and the receiver.

Capacities (the number of (tile, triangle) pairs, of triangles not inside one cube face, the
soft slots per point) are static; the needs come back with the rasterizer's `RasterStats`, so `render` grows them like its own.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .raster import _sort_pairs

from .shadow_binning import (  # noqa: F401 (the light-view binning, reachable as shadows.*)
    BOUND_LEVELS, CHUNK, COVERAGE_LOGIT, COVERAGE_MIN, DEFAULT_SLOTS, GRID, MAX_WIDTH, SLACK,
    Bins, _corner_ray_hits, _fast_boxes, _major_face, _tile, bin_faces, default_bias,
    distance_bounds, face_boxes, host_needs, pair_count, point_tiles, soft_margin, _cross,
    _dot, _unit)


# ----------------------------------------------------------------------------- hard


def _segment_hits(origin, direction, lo, hi, tri):
    """The page's test: does the ray origin + t direction meet the triangle (corners tri,
    9 arrays of (N,)) for lo < t < hi, either side? Zero-area triangles never do."""
    v0 = tri[0:3]
    e1 = [tri[3 + i] - v0[i] for i in range(3)]
    e2 = [tri[6 + i] - v0[i] for i in range(3)]
    dx, dy, dz = direction
    p = (dy * e2[2] - dz * e2[1], dz * e2[0] - dx * e2[2], dx * e2[1] - dy * e2[0])
    det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2]
    ok = det != 0
    inv = 1.0 / jnp.where(ok, det, 1.0)
    s = [origin[i] - v0[i] for i in range(3)]
    b1 = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) * inv
    qv = (s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0])
    b2 = (dx * qv[0] + dy * qv[1] + dz * qv[2]) * inv
    t = (e2[0] * qv[0] + e2[1] * qv[1] + e2[2] * qv[2]) * inv
    return ok & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > lo) & (t < hi)


def _by_work(counts: Array):
    """Points ordered by their count of candidates, busiest first, padded to whole chunks,
    and each chunk's largest count (0 for the chunks with nothing to test, which come last)."""
    n = counts.shape[0]
    chunks = -(-n // CHUNK)
    top = (1 << max(1, 30 - int(n - 1).bit_length())) - 1  # the sort key packs both
    _, order = _sort_pairs(top - jnp.minimum(counts, top), jnp.arange(n, dtype=jnp.int32),
                           top, n - 1)
    pad = chunks * CHUNK - n
    order = jnp.concatenate([order, jnp.zeros((pad,), jnp.int32)])
    work = jnp.concatenate([counts[order[:n]], jnp.zeros((pad,), counts.dtype)])
    return order, work, jnp.max(work.reshape(chunks, CHUNK), 1)


def _points_setup(points, valid, light_position, tri, bias, margin, caps, soft):
    """What both loops need: the bins, each point's direction and distance from the light,
    its tile's start and count, the distance within which a triangle may shade it, and the
    work order. Hard: a point's count is only its tile's triangles nearer than that distance
    (`_nearer`): the loop tests no others, and the work order groups points of similar work."""
    capacity, wide_capacity = caps
    bins = bin_faces(tri - light_position, margin, capacity, wide_capacity, soft)
    q = points - light_position
    d = jnp.sqrt(jnp.sum(q * q, -1))
    tile = point_tiles(q)
    limit = (d - bias) * (1.0 + 1e-5) + 1e-30  # rounding of the bounds: never too few
    first = bins.start[tile]
    counts = jnp.where(valid & (d > 2 * bias), bins.count[tile], 0)
    if not soft:
        counts = _nearer(bins, first, counts, limit, capacity)
    order, work, chunk_max = _by_work(counts)
    return bins, q, d, first, limit, order, work, chunk_max


def _nearer(bins, first, counts, limit, capacity):
    """Per point, how many of its tile's triangles (a run of `counts` from `first`, bounds
    ascending) have a distance bound below `limit`: a binary search in the run."""
    def step(state):
        lo, hi = state
        mid = (lo + hi) // 2
        below = bins.bound[jnp.minimum(first + mid, capacity - 1)] < limit
        go = lo < hi
        return jnp.where(go & below, mid + 1, lo), jnp.where(go & ~below, mid, hi)

    lo, _ = jax.lax.while_loop(lambda s: jnp.any(s[0] < s[1]), step,
                               (jnp.zeros_like(counts), counts))
    return lo


def _candidates(bins, base, cnt, limit, j, capacity):
    """The j-th triangle of each point's tile, and whether it is near enough to count (a
    tile's triangles come nearest first, so a point is done at its first that is not)."""
    slot = jnp.minimum(base + j, capacity - 1)
    return bins.face[slot], (j < cnt) & (bins.bound[slot] < limit)


def hard_occluded(points, valid, light_position, vertices, faces, bias, caps):
    """Occlusion (N,) bool of the points' rays to the light, and the (pairs, wide) needed."""
    points, light_position, vertices, bias = (jax.lax.stop_gradient(a) for a in
                                              (points, light_position, vertices, bias))
    capacity = caps[0]
    tri = vertices[faces]  # (F, 3, 3)
    bins, q, d, first, limit, order, work, chunk_max = _points_setup(
        points, valid, light_position, tri, bias, jnp.zeros((), points.dtype), caps, False)
    table = tri.reshape(-1, 9)
    direction = -q / jnp.where(d > 0, d, 1.0)[:, None]

    def one_chunk(c, hit):
        ids = jax.lax.dynamic_slice(order, (c * CHUNK,), (CHUNK,))
        cnt = jax.lax.dynamic_slice(work, (c * CHUNK,), (CHUNK,))
        base = first[ids]
        origin = [points[ids, i] for i in range(3)]
        dirn = [direction[ids, i] for i in range(3)]
        hi = d[ids] - bias

        def one(state):
            j, acc, _ = state
            # every one of a point's first `cnt` triangles is near enough (`_nearer`)
            live = j < cnt
            face = bins.face[jnp.minimum(base + j, capacity - 1)]
            acc = acc | (live & _segment_hits(origin, dirn, bias, hi,
                                              [table[face, i] for i in range(9)]))
            return j + 1, acc, jnp.any(live & ~acc)

        # until every point of the chunk is shadowed or has no nearer triangle left
        _, chunk_hit, _ = jax.lax.while_loop(
            lambda s: (s[0] < chunk_max[c]) & s[2], one,
            (jnp.int32(0), jnp.zeros(CHUNK, bool), jnp.bool_(True)))
        return hit.at[ids].max(chunk_hit)

    hit = jnp.zeros(points.shape[0], bool)
    _, hit = jax.lax.while_loop(
        lambda s: (s[0] < chunk_max.shape[0]) & (chunk_max[jnp.minimum(s[0], chunk_max.shape[0] - 1)] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), hit))
    return hit, (bins.needed, bins.wide_needed)


# ----------------------------------------------------------------------------- soft



def coverage_terms(q, tri, light):
    """For directions q (3 arrays) from the light and triangles (9 arrays of corners): the
    signed squared chord (+ inside) from q's unit direction to the spherical triangle, the
    line parameter lam of the triangle's plane on the segment light -> P (the ray's hit is at
    light + lam q), and whether the triangle counts at all (nonzero area, plane not through
    the light or parallel to q). Differentiable, finite for every input."""
    a = tuple(tri[i] - light[i] for i in range(3))
    b = tuple(tri[3 + i] - light[i] for i in range(3))
    c = tuple(tri[6 + i] - light[i] for i in range(3))
    normal = _cross(tuple(b[i] - a[i] for i in range(3)), tuple(c[i] - a[i] for i in range(3)))
    det = _dot(a, _cross(b, c))
    nq = _dot(normal, q)
    area_ok = _dot(normal, normal) > 0
    counts = area_ok & (det != 0) & (nq != 0)
    lam = det / jnp.where(counts, nq, 1.0)
    qh, ah, bh, ch = _unit(q), _unit(a), _unit(b), _unit(c)
    sign = jnp.where(det >= 0, 1.0, -1.0)
    inside = None
    best = None
    for u, v in ((ah, bh), (bh, ch), (ch, ah)):
        n = _cross(u, v)
        side = sign * _dot(qh, n) >= 0
        inside = side if inside is None else inside & side
        nh = _unit(n)
        s = _dot(qh, nh)
        proj = tuple(qh[i] - s * nh[i] for i in range(3))
        within = (_dot(_cross(u, proj), n) >= 0) & (_dot(_cross(proj, v), n) >= 0)
        root = jnp.sqrt(jnp.maximum(1.0 - s * s, 0.0))
        to_arc = 2.0 * s * s / (1.0 + root)  # |qh - proj/|proj||^2 without cancellation
        ends = jnp.minimum(sum((qh[i] - u[i]) ** 2 for i in range(3)),
                           sum((qh[i] - v[i]) ** 2 for i in range(3)))
        chord2 = jnp.where(within & (_dot(n, n) > 0), to_arc, ends)
        best = chord2 if best is None else jnp.minimum(best, chord2)
    return jnp.where(inside, best, -best), lam, counts


def _sigmoid(x):
    return jax.nn.sigmoid(x)


def sharpening(lam, inside):
    """`max(1, lam / (1 - lam))^2`: an occluder nearer to the point than to the light (lam >
    1/2) is seen from the point, where its angle is lam / (1 - lam) times the light's: its
    shadow sharpens as it nears the receiver (an area light's penumbra), so that a receiver's
    own neighbouring faces cast none. 1 elsewhere (the margin of the binning holds)."""
    lam = jnp.where(inside, lam, 0.5)
    ratio = jnp.maximum(lam / (1.0 - lam), 1.0)
    return ratio * ratio


def soft_visibility(points, valid, light_position, vertices, faces, bias, width, caps, slots):
    """Soft visibility (N,) in [0, 1] (differentiable), and the (pairs, wide, slots) needed."""
    tri = vertices[faces]
    sg = jax.lax.stop_gradient
    s_points, s_light, s_tri, s_bias, s_width = (sg(a) for a in (points, light_position, tri,
                                                                 bias, width))
    capacity = caps[0]
    bins, q_all, d, first, limit, order, work, chunk_max = _points_setup(
        s_points, valid, s_light, s_tri, s_bias, soft_margin(s_width), caps, True)
    table = s_tri.reshape(-1, 9)
    threshold = -s_width * COVERAGE_LOGIT
    none = jnp.int32(-1)
    light = [s_light[i] for i in range(3)]

    def one_chunk(c, state):
        kept, used = state
        ids = jax.lax.dynamic_slice(order, (c * CHUNK,), (CHUNK,))
        cnt = jax.lax.dynamic_slice(work, (c * CHUNK,), (CHUNK,))
        base, near = first[ids], limit[ids]
        q = [q_all[ids, i] for i in range(3)]
        lam_lo, lam_hi = s_bias / d[ids], 1.0 - s_bias / d[ids]

        def one(carry):
            j, buf, n, _ = carry
            face, live = _candidates(bins, base, cnt, near, j, capacity)
            signed, lam, ok = coverage_terms(q, [table[face, i] for i in range(9)], light)
            inside = live & ok & (lam > lam_lo) & (lam < lam_hi)
            take = inside & (signed * sharpening(lam, inside) > threshold)
            buf = tuple(jnp.where(take & (n == s), face, b) for s, b in enumerate(buf))
            return j + 1, buf, n + take, jnp.any(live)

        init = (jnp.int32(0), tuple(jnp.full(CHUNK, none) for _ in range(slots)),
                jnp.zeros(CHUNK, jnp.int32), jnp.bool_(True))
        _, buf, n, _ = jax.lax.while_loop(lambda s: (s[0] < chunk_max[c]) & s[3], one, init)
        kept = kept.at[ids].set(jnp.stack(buf, -1))
        return kept, used.at[ids].max(n)

    kept = jnp.full((points.shape[0], slots), none)
    used = jnp.zeros(points.shape[0], jnp.int32)
    _, (kept, used) = jax.lax.while_loop(
        lambda s: (s[0] < chunk_max.shape[0]) & (chunk_max[jnp.minimum(s[0], chunk_max.shape[0] - 1)] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), (kept, used)))
    # the kept triangles' coverage, differentiably (in the receiver, the occluder, the light)
    occ = tri[jnp.maximum(kept, 0)]  # (N, S, 3, 3)
    q = [points[:, None, i] - light_position[i] for i in range(3)]
    signed, lam, ok = coverage_terms(q, [occ[..., i // 3, i % 3] for i in range(9)],
                                     [light_position[i] for i in range(3)])
    dd = jnp.maximum(d, 1e-30)[:, None]
    take = (kept >= 0) & ok & (sg(lam) > s_bias / dd) & (sg(lam) < 1.0 - s_bias / dd)
    # double where: a dropped slot's coverage is neither used nor differentiated
    x = jnp.where(take, signed * sharpening(lam, take), 0.0) / width
    cover = jnp.where(take, jax.nn.sigmoid(x), 0.0)
    return jnp.prod(1.0 - cover, -1), (bins.needed, bins.wide_needed, jnp.max(used, initial=0))


# ----------------------------------------------------------------------------- shading


def default_capacities(num_faces: int) -> tuple[int, int]:
    """A first guess of the pairs and wide triangles, for a trace nothing was counted for."""
    pairs = 1 << max(12, int(8 * num_faces - 1).bit_length())
    return pairs, 1 << max(6, int(num_faces // 8).bit_length())


def _capacities(scene, num_faces: int) -> tuple[int, int, int]:
    shadows = scene.shadows
    if shadows.pairs:
        return shadows.pairs, shadows.wide, shadows.slots
    return default_capacities(num_faces) + (DEFAULT_SLOTS,)


def visibilities(scene, geometry, points: Float[Array, "... 3"], valid: Bool[Array, "..."]):
    """Per light, the visibility of `points` (world space, shape (..., 1)), and what the
    shadow binning needed: (pairs, wide, slots). Soft visibility in soft mode
    (differentiable), hard elsewhere (0 or 1, no gradient)."""
    shadows = scene.shadows
    shape = points.shape[:-1]
    flat, ok = points.reshape(-1, 3), jnp.broadcast_to(valid, shape).reshape(-1)
    pairs_cap, wide_cap, slots = _capacities(scene, geometry.faces.shape[0])
    caps = (pairs_cap, wide_cap)
    out, needs = [], (jnp.int32(0), jnp.int32(0), jnp.int32(0))
    for light in scene.lights:
        if scene.raster.mode == "soft":
            vis, need = soft_visibility(flat, ok, light.position, geometry.vertices,
                                        geometry.faces, shadows.bias, shadows.width, caps,
                                        max(1, slots))
        else:
            hit, need = hard_occluded(flat, ok, light.position, geometry.vertices,
                                      geometry.faces, shadows.bias, caps)
            vis = jnp.where(hit, 0.0, 1.0).astype(points.dtype)
            need = need + (jnp.int32(0),)
        needs = tuple(jnp.maximum(a, b) for a, b in zip(needs, need))
        out.append(vis.reshape(shape + (1,)))
    return out, needs


def overflowed(needs, scene, num_faces: int) -> Array:
    pairs, wide, slots = _capacities(scene, num_faces)
    return (needs[0] > pairs) | (needs[1] > wide) | (needs[2] > max(1, slots))


OVERFLOW_MESSAGE = ("diffphong: shadow binning capacity exceeded; render the scene once "
                    "outside the transformation so that the capacities are sized for it")


def with_capacities(scene, caps):
    """`scene` with its shadow capacities set from the rasterizer's `caps` (static fields)."""
    import dataclasses

    return dataclasses.replace(scene, shadows=dataclasses.replace(
        scene.shadows, pairs=caps.shadow_pairs, wide=caps.shadow_wide, slots=caps.shadow_slots))


def first_capacities(scene, caps):
    """`caps` with the shadow capacities of a scene: the pairs and wide triangles counted on
    the host for a concrete scene (with the headroom of the rasterizer's), a guess for a
    traced one."""
    from .raster import _pow2

    num_faces = sum(o.mesh.num_faces for o in scene.objects)
    slots = DEFAULT_SLOTS if scene.raster.mode == "soft" else 1
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(scene)):
        pairs, wide = default_capacities(num_faces)
        return caps._replace(shadow_pairs=pairs, shadow_wide=wide, shadow_slots=slots)
    vertices, faces, offset = [], [], 0
    for obj in scene.objects:
        vertices.append(np.asarray(obj.mesh.vertices, np.float64))
        faces.append(np.asarray(obj.mesh.faces) + offset)
        offset += vertices[-1].shape[0]
    pairs, wide = host_needs(scene, np.concatenate(vertices), np.concatenate(faces))
    return caps._replace(shadow_pairs=_pow2(int(pairs * 1.25) + 1),
                         shadow_wide=_pow2(int(wide * 1.25) + 1), shadow_slots=slots)
