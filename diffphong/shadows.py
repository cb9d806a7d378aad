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

Soft visibility (soft mode): `prod_j (1 - D_j)` over the triangles j that the ray's line meets
within the same window, with the coverage `D_j = sigmoid(delta_j * c_j^2 / width)` of the
triangle seen from the light: c_j is the chordal distance, on the unit sphere of directions
around the light, from P's direction to the spherical triangle of j's corners, delta_j = +1
inside and -1 outside (docs/SCENE_FORMAT.md). The same binning with a margin finds the
triangles of coverage above 1e-4; up to `slots` of them per point are kept (more is an
overflow, reported as the camera's binning reports one) and their coverage is recomputed
differentiably, so gradients reach the light, the occluders' vertices and the receiver.

Capacities (the number of (tile, triangle) pairs, the soft slots per point) are static; the
needs come back with the rasterizer's `RasterStats`, so `render` grows them like its own.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .numerics import safe_normalize
from .raster import _sort_pairs

#: tiles per side of each of the six cube faces around a light
GRID = 64
#: the frusta of the cube faces are widened by this much (face units), and every box too, so
#: that a direction on a face's border, or rounded across it, finds its triangles
SLACK = 1e-3
#: points tested together in one step of the shadow loop
CHUNK = 4096
#: coverage below which a triangle takes no part in soft visibility (as in soft blending)
COVERAGE_MIN = 1e-4
COVERAGE_LOGIT = math.log(1.0 / COVERAGE_MIN - 1.0)
#: largest soft-shadow width accepted: the binning margin assumes small angles (the chordal
#: margin sqrt(width * logit) stays below 0.1 rad)
MAX_WIDTH = 1e-3
#: soft slots when nothing has been counted yet
DEFAULT_SLOTS = 8


def default_bias(vertices: np.ndarray) -> float:
    """1e-4 times the diagonal of the bounding box of all vertices (SCENE_FORMAT.md)."""
    if vertices.size == 0:
        return 0.0
    return 1e-4 * float(np.linalg.norm(vertices.max(0) - vertices.min(0)))


# ----------------------------------------------------------------------------- binning


def _face_frame(dirs, face: int, xp):
    """Directions (..., 3) in cube face `face`'s frame: (x, y, z) with z along its axis."""
    axis, sign = face // 2, 1.0 - 2.0 * (face % 2)
    return dirs[..., (axis + 1) % 3], dirs[..., (axis + 2) % 3], sign * dirs[..., axis]


def _corner_ray_hits(x, y, z, k, xp):
    """Whether the four corner rays (+-k, +-k, 1) of a face's frustum meet each triangle
    (corners x, y, z: (F, 3) in the face's frame), either side, beyond the light."""
    hits = []
    o = [(x[:, i], y[:, i], z[:, i]) for i in range(3)]
    e1 = tuple(o[1][i] - o[0][i] for i in range(3))
    e2 = tuple(o[2][i] - o[0][i] for i in range(3))
    s = tuple(-o[0][i] for i in range(3))
    q = _cross(s, e1)
    for sx in (-k, k):
        for sy in (-k, k):
            d = (sx, sy, 1.0)
            p = _cross(d, e2)
            det = _dot(e1, p)
            ok = det != 0
            inv = 1.0 / xp.where(ok, det, 1.0)
            b1 = _dot(s, p) * inv
            b2 = _dot(d, q) * inv
            t = _dot(e2, q) * inv
            hits.append(ok & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0))
    return hits


def face_boxes(dirs, margin, xp=jnp):
    """Per cube face (6) and triangle (F): the tile box [tx0, tx1] x [ty0, ty1] of the
    triangle's directions (corners `dirs` (F, 3, 3), light at the origin) widened by `margin`
    (face units), and whether it is on that face at all. Works on NumPy (host counts) and JAX."""
    k = 1.0 + SLACK + 4.0 * margin
    pad = SLACK + 4.0 * margin
    boxes = []
    for face in range(6):
        x, y, z = _face_frame(dirs, face, xp)
        cand_u, cand_v, cand_ok = [], [], []

        def add(px, py, pz, ok):
            inside = (pz > 0) & (xp.abs(px) <= k * pz * (1 + 1e-6)) & \
                     (xp.abs(py) <= k * pz * (1 + 1e-6))
            ok = ok & inside
            safe = xp.where(ok, pz, 1.0)
            cand_u.append(xp.clip(px / safe, -k, k))
            cand_v.append(xp.clip(py / safe, -k, k))
            cand_ok.append(ok)

        for i in range(3):
            add(x[:, i], y[:, i], z[:, i], xp.ones(x.shape[:1], bool))
        for i in range(3):
            j = (i + 1) % 3
            for plane in ((1, 0), (-1, 0), (0, 1), (0, -1)):  # a x + b y - k z = 0
                g = lambda n: plane[0] * x[:, n] + plane[1] * y[:, n] - k * z[:, n]
                gi, gj = g(i), g(j)
                cross = (gi * gj <= 0) & (gi != gj)
                t = gi / xp.where(cross, gi - gj, 1.0)
                add(x[:, i] + t * (x[:, j] - x[:, i]), y[:, i] + t * (y[:, j] - y[:, i]),
                    z[:, i] + t * (z[:, j] - z[:, i]), cross)
        corners = [(-k, -k), (-k, k), (k, -k), (k, k)]
        for (cu, cv), hit in zip(corners, _corner_ray_hits(x, y, z, k, xp)):
            cand_u.append(xp.full(x.shape[:1], cu))
            cand_v.append(xp.full(x.shape[:1], cv))
            cand_ok.append(hit)
        u, v, ok = xp.stack(cand_u, -1), xp.stack(cand_v, -1), xp.stack(cand_ok, -1)
        lo_u = xp.min(xp.where(ok, u, np.inf), -1) - pad
        hi_u = xp.max(xp.where(ok, u, -np.inf), -1) + pad
        lo_v = xp.min(xp.where(ok, v, np.inf), -1) - pad
        hi_v = xp.max(xp.where(ok, v, -np.inf), -1) + pad
        any_ok = xp.any(ok, -1)
        tile = lambda w: xp.clip(xp.floor((xp.where(any_ok, w, 0.0) + 1.0) * (GRID / 2.0)),
                                 0, GRID - 1).astype(np.int32)
        boxes.append((tile(lo_u), tile(hi_u), tile(lo_v), tile(hi_v), any_ok))
    return [xp.stack([b[i] for b in boxes]) for i in range(5)]  # each (6, F)


def point_tiles(q: Array) -> Array:
    """The tile of each direction q (N, 3) from the light: its cube face (largest axis, the
    positive side first on a tie) and the tile of (u, v) on it."""
    a = jnp.abs(q)
    axis = jnp.where((a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2]), 0,
                     jnp.where(a[:, 1] >= a[:, 2], 1, 2))
    major = jnp.take_along_axis(q, axis[:, None], 1)[:, 0]
    face = 2 * axis + (major < 0)
    x = jnp.take_along_axis(q, ((axis + 1) % 3)[:, None], 1)[:, 0]
    y = jnp.take_along_axis(q, ((axis + 2) % 3)[:, None], 1)[:, 0]
    z = jnp.abs(major)
    safe = jnp.where(z > 0, z, 1.0)
    tile = lambda w: jnp.clip(jnp.floor((jnp.clip(w / safe, -1, 1) + 1.0) * (GRID / 2.0)),
                              0, GRID - 1).astype(jnp.int32)
    return (face * GRID + tile(y)) * GRID + tile(x)


def pair_count(tx0, tx1, ty0, ty1, ok, xp=jnp):
    return xp.where(ok, (tx1 - tx0 + 1) * (ty1 - ty0 + 1), 0)


def soft_margin(width) -> Array:
    """The angular margin (radians, >= the chord) within which a coverage exceeds 1e-4."""
    chord = jnp.sqrt(width * COVERAGE_LOGIT)
    return 2.0 * jnp.arcsin(jnp.minimum(chord / 2.0, 1.0))


def host_pairs_needed(scene, vertices: np.ndarray, faces: np.ndarray) -> int:
    """The (tile, triangle) pairs every light of a concrete scene needs (NumPy float64)."""
    soft = scene.raster.mode == "soft"
    total = 0
    for light in scene.lights:
        dirs = vertices[faces] - np.asarray(light.position, np.float64)
        margin = float(soft_margin(float(scene.shadows.width))) if soft else 0.0
        total = max(total, int(pair_count(*face_boxes(dirs, margin, np), xp=np).sum()))
    return total


class Bins(eqx.Module):
    """Triangles binned around one light: per tile its run in `face` (sorted pairs)."""
    face: Array  # (pairs,) triangle of each sorted pair
    start: Array  # (tiles + 1,)
    count: Array  # (tiles + 1,)
    needed: Array  # () pairs needed


def bin_faces(dirs: Array, margin: Array, capacity: int) -> Bins:
    """Sorted (tile, triangle) pairs of the triangles (corners `dirs` from the light)."""
    num_faces = dirs.shape[0]
    tx0, tx1, ty0, ty1, ok = face_boxes(dirs, margin)
    tx0, tx1, ty0, ty1, ok = (a.reshape(-1) for a in (tx0, tx1, ty0, ty1, ok))
    span = tx1 - tx0 + 1
    count = pair_count(tx0, tx1, ty0, ty1, ok)
    ends = jnp.cumsum(count)
    total = ends[-1]
    num_tiles = 6 * GRID * GRID
    q = jnp.arange(capacity, dtype=jnp.int32)
    # item of each pair slot: searchsorted(ends, q, "right") as a cumulative histogram
    hist = jnp.zeros(capacity + 1, jnp.int32).at[jnp.minimum(ends, capacity)].add(1)
    item = jnp.minimum(jnp.cumsum(hist[:-1]), 6 * num_faces - 1).astype(jnp.int32)
    local = q - (ends[item] - count[item])
    cube = item // num_faces
    tile = (cube * GRID + ty0[item] + local // span[item]) * GRID + tx0[item] + local % span[item]
    tile = jnp.where(q < total, tile, num_tiles).astype(jnp.int32)
    tile, item = _sort_pairs(tile, item, num_tiles, 6 * num_faces - 1)
    needed = jnp.zeros(num_tiles + 1, jnp.int32).at[tile].add(1)
    start = (jnp.cumsum(needed) - needed).astype(jnp.int32)
    needed = needed.at[num_tiles].set(0)
    return Bins(face=item % num_faces, start=start, count=needed, needed=total)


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
    """Points ordered by their tile's count, busiest first, padded to whole chunks."""
    n = counts.shape[0]
    chunks = -(-n // CHUNK)
    order = jnp.argsort(-counts).astype(jnp.int32)
    pad = chunks * CHUNK - n
    order = jnp.concatenate([order, jnp.zeros((pad,), jnp.int32)])
    work = jnp.concatenate([counts[order[:n]], jnp.zeros((pad,), counts.dtype)])
    return order, work, chunks


def hard_occluded(points, valid, light_position, vertices, faces, bias, capacity):
    """Occlusion (N,) bool of the points' rays to the light, and the pairs needed."""
    points, light_position, vertices, bias = (jax.lax.stop_gradient(a) for a in
                                              (points, light_position, vertices, bias))
    tri = vertices[faces]  # (F, 3, 3)
    bins = bin_faces(tri - light_position, jnp.zeros((), points.dtype), capacity)
    table = tri.reshape(-1, 9)
    to_light = light_position - points
    d = jnp.sqrt(jnp.sum(to_light * to_light, -1))
    direction = to_light / jnp.where(d > 0, d, 1.0)[:, None]
    tile = point_tiles(points - light_position)
    counts = jnp.where(valid & (d > 2 * bias), bins.count[tile], 0)
    order, work, chunks = _by_work(counts)
    first = bins.start[tile]

    def one_chunk(c, hit):
        ids = jax.lax.dynamic_slice(order, (c * CHUNK,), (CHUNK,))
        cnt, base = work[c * CHUNK + jnp.arange(CHUNK)], first[ids]
        origin = [points[ids, i] for i in range(3)]
        dirn = [direction[ids, i] for i in range(3)]
        hi = d[ids] - bias

        def one(j, acc):
            face = bins.face[jnp.minimum(base + j, capacity - 1)]
            tri_j = [table[face, i] for i in range(9)]
            return acc | ((j < cnt) & _segment_hits(origin, dirn, bias, hi, tri_j))

        chunk_hit = jax.lax.fori_loop(0, work[c * CHUNK], one, jnp.zeros(CHUNK, bool))
        return hit.at[ids].max(chunk_hit)

    hit = jnp.zeros(points.shape[0], bool)
    _, hit = jax.lax.while_loop(
        lambda s: (s[0] < chunks) & (work[jnp.minimum(s[0], chunks - 1) * CHUNK] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), hit))
    return hit, bins.needed


# ----------------------------------------------------------------------------- soft


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a):
    sq = _dot(a, a)
    ok = sq > 0
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return tuple(x * inv for x in a)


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


def soft_visibility(points, valid, light_position, vertices, faces, bias, width, capacity, slots):
    """Soft visibility (N,) in [0, 1] (differentiable), and the pairs and slots needed."""
    tri = vertices[faces]
    sg = jax.lax.stop_gradient
    s_points, s_light, s_tri, s_bias, s_width = (sg(a) for a in (points, light_position, tri,
                                                                 bias, width))
    margin = soft_margin(s_width)
    bins = bin_faces(s_tri - s_light, margin, capacity)
    table = s_tri.reshape(-1, 9)
    q_all = s_points - s_light
    d = jnp.sqrt(jnp.sum(q_all * q_all, -1))
    tile = point_tiles(q_all)
    counts = jnp.where(valid & (d > 2 * s_bias), bins.count[tile], 0)
    order, work, chunks = _by_work(counts)
    first = bins.start[tile]
    threshold = -s_width * COVERAGE_LOGIT
    none = jnp.int32(-1)

    def one_chunk(c, state):
        kept, used = state
        ids = jax.lax.dynamic_slice(order, (c * CHUNK,), (CHUNK,))
        cnt, base = work[c * CHUNK + jnp.arange(CHUNK)], first[ids]
        q = [q_all[ids, i] for i in range(3)]
        lam_lo, lam_hi = s_bias / d[ids], 1.0 - s_bias / d[ids]
        light = [s_light[i] for i in range(3)]

        def one(j, carry):
            buf, n = carry
            face = bins.face[jnp.minimum(base + j, capacity - 1)]
            signed, lam, ok = coverage_terms(q, [table[face, i] for i in range(9)], light)
            take = (j < cnt) & ok & (lam > lam_lo) & (lam < lam_hi) & (signed > threshold)
            buf = tuple(jnp.where(take & (n == s), face, b) for s, b in enumerate(buf))
            return buf, n + take

        init = (tuple(jnp.full(CHUNK, none) for _ in range(slots)), jnp.zeros(CHUNK, jnp.int32))
        buf, n = jax.lax.fori_loop(0, work[c * CHUNK], one, init)
        kept = kept.at[ids].set(jnp.stack(buf, -1))
        return kept, used.at[ids].max(n)

    kept = jnp.full((points.shape[0], slots), none)
    used = jnp.zeros(points.shape[0], jnp.int32)
    _, (kept, used) = jax.lax.while_loop(
        lambda s: (s[0] < chunks) & (work[jnp.minimum(s[0], chunks - 1) * CHUNK] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), (kept, used)))
    # the kept triangles' coverage, differentiably (in the receiver, the occluder, the light)
    face = jnp.maximum(kept, 0)
    occ = tri[face]  # (N, S, 3, 3)
    q = [points[:, None, i] - light_position[i] for i in range(3)]
    signed, lam, ok = coverage_terms(q, [occ[..., i // 3, i % 3] for i in range(9)],
                                     [light_position[i] for i in range(3)])
    dd = sg(jnp.sqrt(jnp.sum(q_all * q_all, -1)))[:, None]
    window = (sg(lam) > s_bias / jnp.maximum(dd, 1e-30)) & (sg(lam) < 1.0 - s_bias / jnp.maximum(dd, 1e-30))
    take = (kept >= 0) & ok & window
    cover = jnp.where(take, _sigmoid(signed / width), 0.0)
    return jnp.prod(1.0 - cover, -1), bins.needed, jnp.max(used, initial=0)


# ----------------------------------------------------------------------------- shading


def default_capacity(num_faces: int) -> int:
    """A first guess of the pairs, for a trace that nothing was counted for."""
    return 1 << max(12, int(8 * num_faces - 1).bit_length())


def visibilities(scene, geometry, points: Float[Array, "... 3"], valid: Bool[Array, "..."]):
    """Per light, the visibility of `points` (world space, shape (..., 1)), and what the
    shadow binning needed: (pairs, slots). Soft visibility in soft mode (differentiable),
    hard elsewhere (0 or 1, no gradient)."""
    shadows = scene.shadows
    shape = points.shape[:-1]
    flat, ok = points.reshape(-1, 3), jnp.broadcast_to(valid, shape).reshape(-1)
    capacity = shadows.pairs or default_capacity(geometry.faces.shape[0])
    slots = shadows.slots or DEFAULT_SLOTS
    out, pairs, used = [], jnp.int32(0), jnp.int32(0)
    for light in scene.lights:
        if scene.raster.mode == "soft":
            vis, need, use = soft_visibility(flat, ok, light.position, geometry.vertices,
                                             geometry.faces, shadows.bias, shadows.width,
                                             capacity, slots)
            used = jnp.maximum(used, use)
        else:
            hit, need = hard_occluded(flat, ok, light.position, geometry.vertices,
                                      geometry.faces, shadows.bias, capacity)
            vis = jnp.where(hit, 0.0, 1.0).astype(points.dtype)
        pairs = jnp.maximum(pairs, need)
        out.append(vis.reshape(shape + (1,)))
    return out, (pairs, used)


def overflowed(needs, scene, num_faces: int) -> Array:
    pairs, used = needs
    capacity = scene.shadows.pairs or default_capacity(num_faces)
    return (pairs > capacity) | (used > (scene.shadows.slots or DEFAULT_SLOTS))


OVERFLOW_MESSAGE = ("diffphong: shadow binning capacity exceeded; render the scene once "
                    "outside the transformation so that the capacities are sized for it")


def with_capacities(scene, caps):
    """`scene` with its shadow capacities set from the rasterizer's `caps` (static fields)."""
    import dataclasses

    return dataclasses.replace(scene, shadows=dataclasses.replace(
        scene.shadows, pairs=caps.shadow_pairs, slots=caps.shadow_slots))


def first_capacities(scene, caps):
    """`caps` with the shadow capacities of a scene: the pairs counted on the host for a
    concrete scene (with the headroom of the rasterizer's), a guess for a traced one."""
    from .raster import _pow2

    geometry_faces = sum(o.mesh.num_faces for o in scene.objects)
    slots = DEFAULT_SLOTS if scene.raster.mode == "soft" else 1
    leaves = jax.tree_util.tree_leaves(scene)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return caps._replace(shadow_pairs=default_capacity(geometry_faces), shadow_slots=slots)
    vertices, faces, offset = [], [], 0
    for obj in scene.objects:
        vertices.append(np.asarray(obj.mesh.vertices, np.float64))
        faces.append(np.asarray(obj.mesh.faces.array) + offset)
        offset += vertices[-1].shape[0]
    need = host_pairs_needed(scene, np.concatenate(vertices), np.concatenate(faces))
    return caps._replace(shadow_pairs=_pow2(int(need * 1.25) + 1), shadow_slots=slots)
