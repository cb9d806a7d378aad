"""Soft shadows (soft mode; docs/SCENE_FORMAT.md, "Shadows"): a smooth visibility of the
occluders, binned in the light's view as the hard shadow rays are (diffphong/shadows.py).

Soft visibility: `prod_j (1 - D_j)` over the triangles j whose plane the segment from the
light to P meets within the hard window (at `light + lam_j (P - light)`), with the coverage
`D_j = sigmoid(delta_j * s_j^2 * c_j^2 / width)`: c_j is the chordal distance, on the unit
sphere of directions around the light, from P's direction to the spherical triangle of j's
corners, delta_j = +1 inside and -1 outside, and s_j = max(1, lam_j / (1 - lam_j)) measures an
occluder nearer to P than to the light as seen from P. The same binning with a margin (s_j >= 1
only shrinks it) finds the triangles of coverage above 1e-4; up to `slots` of them per point
are kept (more is an overflow, reported as the camera's binning reports one) and their
coverage is recomputed differentiably, so gradients reach the light, the occluders' vertices
and the receiver.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .shadow_binning import (CHUNK, COVERAGE_LOGIT, _cross, _dot, _unit, by_work, candidates,
                             points_setup, soft_margin)

#: points and kept slots per step of the differentiable pass (`kept_visibility`)
ROWS = 1024
GROUP = 8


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
    kept, used, d, bins = search(*(sg(a) for a in (points, light_position, tri, bias, width)),
                                 valid, caps, slots)
    vis = kept_visibility(points, light_position, tri, width, sg(bias), d, kept, used)
    return vis, (bins.needed, bins.wide_needed, jnp.max(used, initial=0))


def search(s_points, s_light, s_tri, s_bias, s_width, valid, caps, slots):
    """Per point its first `slots` triangles of coverage above 1e-4 (kept (N, slots), -1 for
    none), how many it has (N,) (more than `slots` is an overflow), its distance from the
    light (N,) and the bins. Not differentiated: every input is a constant here."""
    capacity = caps[0]
    num_points = s_points.shape[0]
    bins, q_all, d, first, limit, valid, counts = points_setup(
        s_points, valid, s_light, s_tri, s_bias, soft_margin(s_width), caps, True)
    # valid points first (those with no binned triangle still test the big ones): work is
    # one more than a valid point's count, and chunks with no valid point are skipped
    order, work, chunk_max = by_work(jnp.where(valid, counts + 1, 0))
    table = s_tri.reshape(-1, 9)
    threshold = -s_width * COVERAGE_LOGIT
    none = jnp.int32(-1)
    light = [s_light[i] for i in range(3)]
    big_used = jnp.sum(bins.big_used)
    lanes = jnp.arange(CHUNK)

    def one_chunk(c, state):
        kept, used = state
        ids = jax.lax.dynamic_slice(order, (c * CHUNK,), (CHUNK,))
        cnt = jnp.maximum(jax.lax.dynamic_slice(work, (c * CHUNK,), (CHUNK,)) - 1, 0)
        pad = c * CHUNK + lanes >= num_points  # whole chunks: the last may hold copies of 0
        base, near, ok_point = first[ids], limit[ids], valid[ids] & ~pad
        q = [q_all[ids, i] for i in range(3)]
        lam_lo, lam_hi = s_bias / d[ids], 1.0 - s_bias / d[ids]

        def keep(face, live, buf, n):
            signed, lam, ok = coverage_terms(q, [table[face, i] for i in range(9)], light)
            inside = live & ok & (lam > lam_lo) & (lam < lam_hi)
            take = inside & (signed * sharpening(lam, inside) > threshold)
            buf = buf.at[lanes, jnp.where(take, n, slots)].set(face, mode="drop")
            return buf, n + take

        def one(carry):
            j, buf, n, _ = carry
            face, live = candidates(bins, base, cnt, near, j, capacity)
            buf, n = keep(face, live, buf, n)
            return j + 1, buf, n, jnp.any(live)

        def one_big(carry):  # the big triangles, which every point tests
            b, buf, n = carry
            face = jnp.broadcast_to(bins.big_face[b], ids.shape)
            buf, n = keep(face, ok_point & (bins.big_bound[b] < near), buf, n)
            return b + 1, buf, n

        init = (jnp.int32(0), jnp.full((CHUNK, slots), none), jnp.zeros(CHUNK, jnp.int32))
        _, buf, n = jax.lax.while_loop(lambda s: s[0] < big_used, one_big, init)
        _, buf, n, _ = jax.lax.while_loop(lambda s: (s[0] < chunk_max[c] - 1) & s[3], one,
                                          (jnp.int32(0), buf, n, jnp.bool_(True)))
        ids = jnp.where(pad, num_points, ids)
        return kept.at[ids].set(buf, mode="drop"), used.at[ids].max(n, mode="drop")

    kept = jnp.full((num_points, slots), none)
    used = jnp.zeros(num_points, jnp.int32)
    last = chunk_max.shape[0] - 1
    _, (kept, used) = jax.lax.while_loop(  # every chunk holding a valid point
        lambda s: (s[0] <= last) & (chunk_max[jnp.minimum(s[0], last)] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), (kept, used)))
    return kept, used, d, bins


def _group_product(points, light, occ, width, bias, d, kept):
    """`prod (1 - D)` over a group of kept slots (C, G) of C points (C, 3), their triangles'
    corners occ (C, G, 3, 3) and distances d (C,) from the light; a dropped slot (-1, or
    outside the window) counts 1 and is not differentiated (double where)."""
    q = [points[:, None, i] - light[i] for i in range(3)]
    signed, lam, ok = coverage_terms(q, [occ[..., i // 3, i % 3] for i in range(9)],
                                     [light[i] for i in range(3)])
    dd = jnp.maximum(d, 1e-30)[:, None]
    sg = jax.lax.stop_gradient
    take = (kept >= 0) & ok & (sg(lam) > bias / dd) & (sg(lam) < 1.0 - bias / dd)
    x = jnp.where(take, signed * sharpening(lam, take), 0.0) / width
    cover = jnp.where(take, jax.nn.sigmoid(x), 0.0)
    return jnp.prod(1.0 - cover, -1)


def kept_visibility(points, light, tri, width, bias, d, kept, used):
    """`prod_j (1 - D_j)` over each point's kept triangles (kept (N, S), -1 for none; `used`
    (N,) of them), differentiable in the points, the light, the triangles' corners tri
    (F, 3, 3) and the width. The points are taken busiest first, ROWS at a time and GROUP
    slots at a time: a scan over every (rows, group) step, each given its points, distances
    and slots, that computes only the steps holding a kept triangle (a `cond`). Both the
    step and its computation are rematerialized in the backward pass, so that the scan keeps
    no intermediates of its steps and a step without work costs next to nothing."""
    n, slots = kept.shape
    group = min(GROUP, slots)
    groups = -(-slots // group)
    kept = jnp.pad(kept, ((0, 0), (0, groups * group - slots)), constant_values=-1)
    order, work, _ = by_work(used)  # padded to whole CHUNKs, which ROWS divides
    chunks = order.shape[0] // ROWS
    ids, work = order.reshape(chunks, ROWS), work.reshape(chunks, ROWS)
    slots_of = kept[ids].reshape(chunks, ROWS, groups, group).transpose(0, 2, 1, 3)
    busy = jnp.arange(groups)[None] * group < work[:, :1]  # (chunks, groups)
    steps = (jnp.repeat(points[ids], groups, 0), jnp.repeat(d[ids], groups, 0),
             slots_of.reshape(chunks * groups, ROWS, group), busy.reshape(-1))

    @jax.checkpoint
    def step(_, x):
        p, dist, k, run = x

        @jax.checkpoint
        def active(_):
            return _group_product(p, light, tri[jnp.maximum(k, 0)], width, bias, dist, k)

        return None, jax.lax.cond(run, active, lambda _: jnp.ones(ROWS, points.dtype), None)

    _, prods = jax.lax.scan(step, None, steps)
    per_row = jnp.prod(prods.reshape(chunks, groups, ROWS), 1).reshape(-1)
    target = jnp.where(work.reshape(-1) > 0, ids.reshape(-1), n)
    return jnp.ones(n, points.dtype).at[target].set(per_row, mode="drop")
