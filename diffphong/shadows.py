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
rounding never loses a triangle: binning only chooses which exact tests run. Up to BIG_SLOTS
triangles whose boxes cover more than BIG_TILES tiles (a ground plane under the light) are not
binned: every point tests them, before its tile's, and a point they shadow tests no more.
The triangles of a closed mesh that face away from a light outside it are not binned
(`shadow_faces`): a segment that meets a closed surface leaves it last through a triangle
facing the light.

Soft visibility (soft mode) is diffphong/soft_shadows.py.

Capacities (the number of (tile, triangle) pairs, of triangles not inside one cube face, the
soft pass's kept (point, triangle) pairs over all points) are static; the needs come back with the rasterizer's `RasterStats`, so `render` grows them like its own.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .closed_meshes import (  # noqa: F401 (reachable as shadows.*)
    closed_ranges, convex_ranges, is_closed, is_convex, largest, shadow_faces, with_closed)
from .shadow_binning import (  # noqa: F401 (the light-view binning, reachable as shadows.*)
    BOUND_LEVELS, CHUNK, COVERAGE_LOGIT, COVERAGE_MIN, DEFAULT_SLOTS, GRID, MAX_WIDTH, SLACK,
    SLOTS_PER_POINT, Bins, _corner_ray_hits, _fast_boxes, _major_face, _tile, bin_faces,
    default_bias, distance_bounds, face_boxes, host_needs, pair_count, soft_margin)
from .shadow_points import (  # noqa: F401
    block_indices, by_work, image_blocks, nearer, point_tiles, points_setup)
from .soft_coverage import coverage_terms, sharpening  # noqa: F401
from .soft_shadows import soft_visibility  # noqa: F401


# ----------------------------------------------------------------------------- hard


def _segment_hits(origin, direction, lo, hi, tri):
    """The page's test: does the ray origin + t direction meet the triangle (corners tri,
    9 arrays of (N,)) for lo < t < hi, either side? Zero-area triangles never do."""
    return _edge_hits(origin, direction, lo, hi, *_edges(tri))


def _edges(tri):
    """A triangle's first corner and its two edges from it (3 arrays each), of its corners
    (9 arrays)."""
    v0 = tri[0:3]
    return v0, [tri[3 + i] - v0[i] for i in range(3)], [tri[6 + i] - v0[i] for i in range(3)]


def _edge_hits(origin, direction, lo, hi, v0, e1, e2):
    """`_segment_hits` of the triangle of corner v0 and edges e1, e2 (3 arrays each)."""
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


def _big_hits(bins, points, valid, direction, d, limit, bias, table):
    """Whether each point's ray meets one of the big triangles (`Bins.big_face`), which every
    point tests, by a loop over the big triangles in use."""
    origin = [points[:, i] for i in range(3)]
    dirn = [direction[:, i] for i in range(3)]

    def one(state):
        b, hit = state
        face = bins.big_face[b]
        tri = [jnp.broadcast_to(table[face, i], d.shape) for i in range(9)]
        near = valid & (bins.big_bound[b] < limit)
        return b + 1, hit | (near & _segment_hits(origin, dirn, bias, d - bias, tri))

    used = jnp.sum(bins.big_used)
    _, hit = jax.lax.while_loop(lambda s: s[0] < used, one,
                                (jnp.int32(0), jnp.zeros(d.shape, bool)))
    return hit


#: at most this many convex objects (the largest) let their points skip their own triangles
#: (each is two columns of counts a tile: `Bins.group_counts`)
CONVEX_SLOTS = 4


def own_skip(bins, tile, counts, point_faces, front, groups):
    """Per point, where its tile's run skips the triangles of its own convex object (one of
    `groups`, (start, end) of its faces, `closed_meshes.is_convex`): the candidates before
    that object's run and the run's length, 0 where the point's triangle is of no such
    object or does not clearly face the light (`front`, of `shadow_faces`). A segment from a
    point of a convex surface to a light in front of its triangle meets the surface nowhere
    else."""
    row = bins.group_counts[tile]  # (N, columns): `bin_faces`' groups
    column = 0
    split, skip = counts, jnp.zeros_like(counts)
    facing = front[point_faces] & (counts > 0)  # (the points not tested have no count)
    for start, end in groups:
        use = facing & (point_faces >= start) & (point_faces < end)
        if start:  # the pairs before the group's (none before the first face)
            split = jnp.where(use, row[:, column], split)
            column += 1
        else:
            split = jnp.where(use, 0, split)
        skip = jnp.where(use, row[:, column], skip)
        column += 1
    return split, skip


def hard_occluded(points, valid, light_position, vertices, faces, bias, caps,
                  closed_ranges=(), blocks=None, point_faces=None, convex_ranges=()):
    """Occlusion (N,) bool of the points' rays to the light, and the (pairs, wide) needed;
    the triangles of closed objects (`closed_ranges`) facing away from it are not tested
    (`shadow_faces`; convex ones, `convex_ranges`, need no solid angles there), nor, where
    the points' triangles `point_faces` (N,) are given, those of a point's own convex object
    (`own_skip`). The points are ordered for the loop by blocks where `blocks` gives them
    (`image_blocks`, `by_work`)."""
    points, light_position, vertices, bias = (jax.lax.stop_gradient(a) for a in
                                              (points, light_position, vertices, bias))
    capacity = caps[0]
    tri = vertices[faces]  # (F, 3, 3)
    groups = largest(convex_ranges, CONVEX_SLOTS) if point_faces is not None else ()
    keep, front = shadow_faces(tri, light_position, closed_ranges, front=True,
                               convex_ranges=convex_ranges)
    bins, q, d, first, limit, valid, counts, tile, _ = points_setup(
        points, valid, light_position, tri, bias, jnp.zeros((), points.dtype), caps, False,
        keep=keep, groups=groups)
    table = tri.reshape(-1, 9)
    direction = -q / jnp.where(d > 0, d, 1.0)[:, None]
    big = _big_hits(bins, points, valid, direction, d, limit, bias, table)
    skipping = bool(groups)
    if skipping:
        split, skip = own_skip(bins, tile, counts, point_faces, front, groups)
        counts = counts - skip
    # a point a big triangle shadows needs no tile test
    order, work, chunk_max = by_work(jnp.where(big, 0, counts), blocks=blocks)
    # the points' rays in that order, as rows (one gather, not one a chunk and component)
    rays = jnp.concatenate([points, direction, (d - bias)[:, None]], 1)[order]
    base_all = first[order]
    if skipping:
        split_all, skip_all = split[order], skip[order]
    # each pair's triangle as its corner and edges, once (not a gather of its face, then of
    # its corners, at every step), a row a pair (gathered by rows, a step took 0.6-0.7 times
    # as long as from one array a component, in three runs of a micro-benchmark)
    corner, e1, e2 = _edges(list(table[bins.face].T))
    pair_edges = jnp.stack(corner + e1 + e2, 1)  # (pairs, 9)

    def one_chunk(c, hit):
        row = jax.lax.dynamic_slice(rays, (c * CHUNK, jnp.int32(0)), (CHUNK, 7)).T
        cnt = jax.lax.dynamic_slice(work, (c * CHUNK,), (CHUNK,))
        base = jax.lax.dynamic_slice(base_all, (c * CHUNK,), (CHUNK,))
        origin, dirn, hi = row[:3], row[3:6], row[6]
        if skipping:
            sp = jax.lax.dynamic_slice(split_all, (c * CHUNK,), (CHUNK,))
            sk = jax.lax.dynamic_slice(skip_all, (c * CHUNK,), (CHUNK,))

        def one(state):
            j, acc, _ = state
            live = j < cnt
            at = base + j
            if skipping:
                at = at + jnp.where(j >= sp, sk, 0)
            at = jnp.minimum(at, capacity - 1)
            w = [pair_edges[at, i] for i in range(9)]
            acc = acc | (live & _edge_hits(origin, dirn, bias, hi, w[0:3], w[3:6], w[6:9]))
            return j + 1, acc, jnp.any(live & ~acc)

        # until every point of the chunk is shadowed or has no triangle left
        _, chunk_hit, _ = jax.lax.while_loop(
            lambda s: (s[0] < chunk_max[c]) & s[2], one,
            (jnp.int32(0), jnp.zeros(CHUNK, bool), jnp.bool_(True)))
        return jax.lax.dynamic_update_slice(hit, chunk_hit, (c * CHUNK,))

    last = chunk_max.shape[0] - 1
    _, hit = jax.lax.while_loop(
        lambda s: (s[0] <= last) & (chunk_max[jnp.minimum(s[0], last)] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])),
        (jnp.int32(0), jnp.zeros(order.shape, bool)))
    # back in the points' order (the padding's copies of point 0 hit nothing)
    hit = big.at[order].max(hit)
    return hit, (bins.needed, bins.wide_needed)


# ----------------------------------------------------------------------------- shading


def default_capacities(num_faces: int) -> tuple[int, int]:
    """A first guess of the pairs and wide triangles, for a trace nothing was counted for."""
    pairs = 1 << max(12, int(8 * num_faces - 1).bit_length())
    return pairs, 1 << max(6, int(num_faces // 8).bit_length())


def _capacities(scene, num_faces: int) -> tuple[int, int, int, int]:
    """(pairs, wide, slots, near) of a scene's shadow binning (near 0: pairs)."""
    shadows = scene.shadows
    if shadows.pairs:
        return shadows.pairs, shadows.wide, shadows.slots, shadows.near or shadows.pairs
    pairs, wide = default_capacities(num_faces)
    return pairs, wide, DEFAULT_SLOTS, pairs


def visibilities(scene, geometry, points: Float[Array, "... 3"], valid: Bool[Array, "..."],
                 normals: Float[Array, "... 3"] | None = None,
                 faces: Int[Array, "..."] | None = None):
    """Per light, the visibility of `points` (world space, shape (..., 1)), and what the
    shadow binning needed: (pairs, wide, slots, near). Soft visibility in soft mode
    (differentiable), hard elsewhere (0 or 1, no gradient). Given the shading `normals`, a
    point clearly facing away from a light (N.L < -1e-6), whose diffuse and specular terms
    are 0 whatever its visibility, is not tested: its visibility is 1. Given the triangle
    each point lies on (`faces`, indices into `geometry.faces`), hard shadow rays from a
    convex object's points facing the light skip its own triangles (`own_skip`)."""
    shadows = scene.shadows
    shape = points.shape[:-1]
    flat, ok_point = points.reshape(-1, 3), jnp.broadcast_to(valid, shape).reshape(-1)
    pairs_cap, wide_cap, slots, near_cap = _capacities(scene, geometry.faces.shape[0])
    convex = convex_ranges(scene) if scene.raster.mode != "soft" else ()
    own = jnp.broadcast_to(faces, shape).reshape(-1).astype(jnp.int32) \
        if convex and faces is not None else None
    out, needs = [], (jnp.int32(0),) * 4
    for light in scene.lights:
        ok = ok_point
        if normals is not None:
            to_light = jax.lax.stop_gradient(light.position - flat)
            facing = jnp.sum(jax.lax.stop_gradient(normals).reshape(-1, 3) * to_light, -1)
            ok = ok & (facing >= -1e-6 * jnp.sqrt(jnp.sum(to_light * to_light, -1)))
        if scene.raster.mode == "soft":
            vis, need = soft_visibility(flat, ok, light.position, geometry.vertices,
                                        geometry.faces, shadows.bias, shadows.width,
                                        (pairs_cap, wide_cap, near_cap), max(1, slots))
        else:
            hit, need = hard_occluded(flat, ok, light.position, geometry.vertices,
                                      geometry.faces, shadows.bias, (pairs_cap, wide_cap),
                                      closed_ranges(scene), image_blocks(shape), own, convex)
            vis = jnp.where(hit, 0.0, 1.0).astype(points.dtype)
            need = need + (jnp.int32(0), jnp.int32(0))
        needs = tuple(jnp.maximum(a, b) for a, b in zip(needs, need))
        out.append(vis.reshape(shape + (1,)))
    return out, needs


def overflowed(needs, scene, num_faces: int) -> Array:
    pairs, wide, slots, near = _capacities(scene, num_faces)
    return (needs[0] > pairs) | (needs[1] > wide) | (needs[2] > max(1, slots)) \
        | (needs[3] > near)


OVERFLOW_MESSAGE = ("diffphong: shadow binning capacity exceeded; render the scene once "
                    "outside the transformation so that the capacities are sized for it")


def with_capacities(scene, caps):
    """`scene` with its shadow capacities set from the rasterizer's `caps` (static fields)."""
    import dataclasses

    return dataclasses.replace(scene, shadows=dataclasses.replace(
        scene.shadows, pairs=caps.shadow_pairs, wide=caps.shadow_wide, slots=caps.shadow_slots,
        near=caps.shadow_near))


def first_slots(scene) -> int:
    """The first guess of the soft pass's (point, triangle) pairs of a scene's frame."""
    from .raster import _quarter_octave

    points = scene.sample_width * scene.sample_height * scene.raster.faces_per_pixel
    return _quarter_octave(max(DEFAULT_SLOTS, SLOTS_PER_POINT * points))


def settled_slots(caps, needed: int):
    """`caps` with the soft pass's pairs sized for `needed` (with the rasterizer's headroom)
    where that is at most three quarters of them (a first guess that fitted: a quarter
    fewer pairs is worth the next render's compile, the list's gathers costing as much as
    its length), else as they are."""
    from .raster import _quarter_octave, headroom

    sized = headroom(needed, _quarter_octave)
    return caps._replace(shadow_slots=sized) if 4 * sized <= 3 * caps.shadow_slots else caps


def first_capacities(scene, caps):
    """`caps` with the shadow capacities of a scene: the pairs and wide triangles counted on
    the host for a concrete scene (with the headroom of the rasterizer's), a guess for a
    traced one."""
    from .raster import _quarter_octave, headroom

    num_faces = sum(o.mesh.num_faces for o in scene.objects)
    slots = DEFAULT_SLOTS if scene.raster.mode == "soft" else 1
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(scene)):
        pairs, wide = default_capacities(num_faces)
        return caps._replace(shadow_pairs=pairs, shadow_wide=wide, shadow_slots=slots,
                             shadow_near=0)
    vertices, faces, offset = [], [], 0
    for obj in scene.objects:
        vertices.append(np.asarray(obj.mesh.vertices, np.float64))
        faces.append(np.asarray(obj.mesh.faces) + offset)
        offset += vertices[-1].shape[0]
    pairs, wide, near = host_needs(scene, np.concatenate(vertices), np.concatenate(faces),
                                   closed_ranges(scene))
    return caps._replace(shadow_pairs=headroom(pairs, _quarter_octave),
                         shadow_wide=headroom(wide), shadow_slots=slots,
                         shadow_near=headroom(near, _quarter_octave) if near else 0)
