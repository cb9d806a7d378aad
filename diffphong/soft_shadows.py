"""Soft shadows (soft mode; docs/SCENE_FORMAT.md, "Shadows"): a smooth visibility of the
occluders, binned in the light's view as the hard shadow rays are (diffphong/shadows.py).

Soft visibility: `prod_j (1 - D_j)` over the triangles j whose point seen nearest to P's
direction lies within the hard window (at the distance `lam_j |P - light|` from the light:
the ray's hit where the direction is inside the triangle), with the coverage
`D_j = sigmoid(delta_j * s_j^2 * c_j^2 / width)`: c_j is the chordal distance, on the unit
sphere of directions around the light, from P's direction to the spherical triangle of j's
corners, delta_j = +1 inside and -1 outside, and s_j = max(1, lam_j / (1 - lam_j)) measures an
occluder nearer to P than to the light as seen from P. The same binning with a margin (s_j >= 1
only shrinks it), and the distance bounds of the hard shadows, find the candidates; cheap
pre-tests (the window on the triangle's distances, its cone of directions widened by the
margin, and its plane against the narrow cone seen from P toward the light, which a
receiver's own neighbours fail) put those that may have a coverage above 1e-4 into one list
of `slots` (point, triangle) pairs for all points (more is an overflow, reported as the
camera's binning reports one). Their coverage is computed exactly, without gradients: a
point whose product falls below exp(-OPAQUE_SUM) is in the umbra (visibility 0), and the
other points' pairs above 1e-4 are kept in a list of slots / KEPT_RATIO, where their
derivatives are computed (`kept_sums`), so gradients reach the light, the occluders'
vertices and the receiver.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .shadow_binning import (BIG_SLOTS, CHUNK, COVERAGE_LOGIT, _cross, _dot, _unit, bin_faces,
                             by_work, distance_bounds, nearer, point_tiles, points_setup,
                             soft_levels, soft_margin)

#: pairs per step of the exact and the differentiable passes (`_exact_keep`, `kept_sums`)
BLOCK = 1 << 15
#: the sum of `softplus` terms above which the visibility (exp(-sum), below 1e-13) is 0
OPAQUE_SUM = 30.0
#: the differentiable pass's list of kept pairs holds a KEPT_RATIO-th of the search's
#: `slots` (the exact test keeps a third of the listed pairs of a ball on the ground)
KEPT_RATIO = 2


def coverage_terms(q, tri, light):
    """For directions q (3 arrays) from the light and triangles (9 arrays of corners): the
    signed squared chord (+ inside) from q's unit direction to the spherical triangle, the
    distance of the triangle's point seen nearest to q as a fraction lam of |q| (inside: the
    ray's hit, at light + lam q; outside: the point of its boundary in the direction nearest
    to q's), and whether the triangle counts at all (nonzero area, plane not through the
    light, nor parallel to that direction). Differentiable, finite for every input."""
    a = tuple(tri[i] - light[i] for i in range(3))
    b = tuple(tri[3 + i] - light[i] for i in range(3))
    c = tuple(tri[6 + i] - light[i] for i in range(3))
    normal = _cross(tuple(b[i] - a[i] for i in range(3)), tuple(c[i] - a[i] for i in range(3)))
    det = _dot(normal, a)  # = a . (b x c), without its cancellation in float32
    qh, ah, bh, ch = _unit(q), _unit(a), _unit(b), _unit(c)
    sign = jnp.where(det >= 0, 1.0, -1.0)
    inside = best = near = code = None
    for arc, (u, v) in enumerate(((ah, bh), (bh, ch), (ch, ah))):
        n = _cross(u, v)
        side = sign * _dot(qh, n) >= 0
        nh = _unit(n)
        s = _dot(qh, nh)
        proj = tuple(qh[i] - s * nh[i] for i in range(3))
        within = (_dot(_cross(u, proj), n) >= 0) & (_dot(_cross(proj, v), n) >= 0) & \
            (_dot(n, n) > 0)
        root = jnp.sqrt(jnp.maximum(1.0 - s * s, 0.0))
        to_arc = 2.0 * s * s / (1.0 + root)  # |qh - proj/|proj||^2 without cancellation
        to_u = sum((qh[i] - u[i]) ** 2 for i in range(3))
        to_v = sum((qh[i] - v[i]) ** 2 for i in range(3))
        chord2 = jnp.where(within, to_arc, jnp.minimum(to_u, to_v))
        foot = _unit(proj)
        point = tuple(jnp.where(within, foot[i], jnp.where(to_u <= to_v, u[i], v[i]))
                      for i in range(3))
        branch = arc + jnp.where(within, WITHIN, jnp.where(to_u <= to_v, AT_U, 0))
        if best is None:
            inside, best, near, code = side, chord2, point, branch
        else:
            closer = chord2 < best
            inside, best = inside & side, jnp.where(closer, chord2, best)
            near = tuple(jnp.where(closer, point[i], near[i]) for i in range(3))
            code = jnp.where(closer, branch, code)
    # the distance to the plane along the nearest direction (q itself inside), over |q|
    length = jnp.sqrt(jnp.maximum(_dot(q, q), 1e-30))
    toward = tuple(jnp.where(inside, q[i], near[i] * length) for i in range(3))
    nq = _dot(normal, toward)
    counts = (_dot(normal, normal) > 0) & (det != 0) & (nq != 0)
    lam = det / jnp.where(counts, nq, 1.0)
    code = (code + jnp.where(inside, INSIDE, 0)).astype(jnp.int32)
    return jnp.where(inside, best, -best), lam, counts, code


#: the bits of `coverage_terms`'s branch code above the nearest arc's index (0, 1, 2): its
#: nearest point is within the arc, else at its first end (else its second); q is inside
WITHIN, AT_U, INSIDE = 4, 8, 16


def chosen_terms(q, tri, light, code):
    """`coverage_terms`'s signed squared chord and lam along the branch that `code` names
    (computed, without gradients, by `coverage_terms` itself), for triangles that count:
    the same values and, branch by branch, the same derivatives, from one arc's
    arithmetic instead of three arcs' and their selections."""
    a = tuple(tri[i] - light[i] for i in range(3))
    b = tuple(tri[3 + i] - light[i] for i in range(3))
    c = tuple(tri[6 + i] - light[i] for i in range(3))
    normal = _cross(tuple(b[i] - a[i] for i in range(3)), tuple(c[i] - a[i] for i in range(3)))
    det = _dot(normal, a)
    arc = code & 3
    pick = lambda x, y, z: tuple(jnp.where(arc == 0, x[i], jnp.where(arc == 1, y[i], z[i]))  # noqa: E731
                                 for i in range(3))
    u, v = _unit(pick(a, b, c)), _unit(pick(b, c, a))
    qh = _unit(q)
    within, at_u, inside = (code & WITHIN) > 0, (code & AT_U) > 0, (code & INSIDE) > 0
    nh = _unit(_cross(u, v))
    s = _dot(qh, nh)
    root = jnp.sqrt(jnp.maximum(1.0 - s * s, 0.0))
    end = tuple(jnp.where(at_u, u[i], v[i]) for i in range(3))
    chord2 = jnp.where(within, 2.0 * s * s / (1.0 + root),
                       sum((qh[i] - end[i]) ** 2 for i in range(3)))
    foot = _unit(tuple(qh[i] - s * nh[i] for i in range(3)))
    length = jnp.sqrt(jnp.maximum(_dot(q, q), 1e-30))
    toward = tuple(jnp.where(inside, q[i], jnp.where(within, foot[i], end[i]) * length)
                   for i in range(3))
    nq = _dot(normal, toward)
    lam = det / jnp.where(nq != 0, nq, 1.0)
    return jnp.where(inside, chord2, -chord2), lam


def sharpening(lam, inside):
    """`max(1, lam / (1 - lam))^2`: an occluder nearer to the point than to the light (lam >
    1/2) is seen from the point, where its angle is lam / (1 - lam) times the light's: its
    shadow sharpens as it nears the receiver (an area light's penumbra), so that a receiver's
    own neighbouring faces cast none. 1 elsewhere (the margin of the binning holds)."""
    lam = jnp.where(inside, lam, 0.5)
    ratio = jnp.maximum(lam / (1.0 - lam), 1.0)
    return ratio * ratio


def soft_visibility(points, valid, light_position, vertices, faces, bias, width, caps, slots):
    """Soft visibility (N,) in [0, 1] (differentiable), and the (pairs, wide, slots) needed:
    `slots` is the capacity of the search's list of (point, triangle) pairs that may count,
    over all points (`search`)."""
    tri = vertices[faces]
    sg = jax.lax.stop_gradient
    pair_point, pair_face, total, d, needs = search(
        *(sg(a) for a in (points, light_position, tri, bias, width)), valid, caps, slots)
    # the exact test, without gradients, leaves the differentiable pass the kept pairs only,
    # in a list of slots / KEPT_RATIO (more is an overflow of `slots`, reported as needing
    # KEPT_RATIO times the kept pairs)
    keep, code, sums = _exact_keep(
        *(sg(a) for a in (points, light_position, tri, width, bias, d)), pair_point,
        pair_face, total)
    # a point whose sum exceeds OPAQUE_SUM is in the umbra: visibility 0, no gradient, and
    # none of its pairs kept (a ball's shadow on the ground: a quarter of the kept pairs)
    opaque = sums > OPAQUE_SUM
    keep = keep & ~opaque[jnp.minimum(pair_point, points.shape[0] - 1)]
    kept_size = max(1, slots // KEPT_RATIO)
    pair_point, pair_face, code, kept = _compacted(keep, pair_point, pair_face, code,
                                                   kept_size, points.shape[0])
    vis = jnp.where(opaque, 0.0, jnp.exp(-kept_sums(points, light_position, tri, width,
                                                     sg(bias), d, pair_point, pair_face,
                                                     code, kept, sums)))
    return vis, needs + (jnp.maximum(total, KEPT_RATIO * kept),)


def cone_table(s_tri, s_light):
    """Per triangle, seen from the light, what the search's pre-tests need (F, 10): the unit
    direction of its corners' mean, the cosine of the angle from it to the farthest corner
    (-2 for a triangle reaching 90 degrees or more, whose spherical triangle may leave the
    cap: it always passes), bounds on the distance from the light of its points (the
    binning's lower bound, the farthest corner), and its plane: the unit normal (0 for no
    area) and the plane's distance from the light along it."""
    t = s_tri - s_light  # (F, 3, 3)
    length = jnp.linalg.norm(t, axis=-1)
    unit = t / jnp.maximum(length, 1e-30)[..., None]
    centre = jnp.sum(unit, 1)
    centre = centre / jnp.maximum(jnp.linalg.norm(centre, axis=-1, keepdims=True), 1e-30)
    cos_r = jnp.min(jnp.sum(unit * centre[:, None], -1), 1)
    normal = jnp.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    area = jnp.linalg.norm(normal, axis=-1, keepdims=True)
    normal = jnp.where(area > 0, normal / jnp.where(area > 0, area, 1.0), 0.0)
    return jnp.concatenate([centre, jnp.where(cos_r < 1e-3, -2.0, cos_r)[:, None],
                            distance_bounds(t)[:, None], jnp.max(length, 1)[:, None], normal,
                            jnp.sum(normal * t[:, 0], -1, keepdims=True)], 1)


def plane_pretest(row, q, dist, cos_a, sin_a, bias):
    """Whether a triangle's plane (row[6:10] of `cone_table`) meets, farther than `bias` from
    the point P (at q from the light, distance `dist`), the cone of half-angle a around P's
    direction to the light: the point of the triangle seen nearest to P's direction, where a
    pair counts, is in that cone (its angle seen from P has a tangent of at most s_j c_j, the
    coverage's chord margin) and farther than the bias from P (the window). A receiver's own
    face and its neighbours, whose planes pass through or next to P, fail it. Keeps more
    than the exact test: the plane, not the triangle; slack on every rounding."""
    normal, offset = row[6:9], row[9]
    nq = _dot(normal, q)
    h = nq - offset  # P's signed distance from the plane
    cu = -nq / jnp.maximum(dist, 1e-30)  # the normal's cosine with P's direction to the light
    su = jnp.sqrt(jnp.maximum(1.0 - cu * cu, 0.0))
    # over the cone's rays e, n.e ranges over [cos(psi + a), cos(psi - a)]; a ray meets the
    # plane at r = -h / n.e, and r > bias asks 0 < -sign(h) n.e < |h| / bias
    lo, hi = cu * cos_a - su * sin_a, cu * cos_a + su * sin_a
    up = h >= 0
    y_lo, y_hi = jnp.where(up, -hi, lo), jnp.where(up, -lo, hi)
    eps = jnp.finfo(q[0].dtype).eps
    rounding = 16.0 * eps * (dist + jnp.abs(offset))
    return (y_hi >= -PLANE_SLACK) & \
        (y_lo * bias <= (jnp.abs(h) + rounding) * (1.0 + PLANE_SLACK) + PLANE_SLACK * bias)


#: the pre-test's slack: relative on the window and the sharpening, absolute on the cosine
#: (float32 rounds a cosine near 1 to 6e-8), so that it never drops a pair the exact test keeps
PRE_SLACK = 1e-4
COS_SLACK = 1e-5
#: the plane pre-test's slack (on cosines and on the crossing's distance over the bias)
PLANE_SLACK = 1e-3


def _ranks(take):
    """Each lane's count of taking lanes before it (CHUNK,), and their total: a prefix sum by
    32-lane words and population counts (XLA's CPU cumsum of 4,096 lanes costs 4 times)."""
    words = jnp.sum(jnp.left_shift(take.reshape(-1, 32).astype(jnp.uint32), _SHIFTS), 1,
                    dtype=jnp.uint32)
    per_word = jax.lax.population_count(words).astype(jnp.int32)
    before = jnp.cumsum(per_word, dtype=jnp.int32) - per_word
    word, lane = jnp.repeat(words, 32), jnp.repeat(before, 32)
    return (lane + jax.lax.population_count(word & _BELOW).astype(jnp.int32),
            jnp.sum(per_word, dtype=jnp.int32))


_SHIFTS = np.arange(32, dtype=np.uint32)
_BELOW = np.tile((np.uint64(1) << _SHIFTS.astype(np.uint64)) - np.uint64(1), CHUNK // 32
                 ).astype(np.uint32)


def search(s_points, s_light, s_tri, s_bias, s_width, valid, caps, slots):
    """The (point, triangle) pairs that may have a coverage above 1e-4, in a list of `slots`
    (pair_point, pair_face: N and 0 past the end), how many there are (more than `slots` is
    an overflow), each point's distance from the light (N,) and the binnings' (pairs, wide)
    needs. Each candidate of a point's tile passes a pre-test that only keeps more than the
    exact one: the window on the triangle's range of distances from the light, and the cone
    of directions around the triangle widened by the margin that the sharpening leaves at
    its nearest distance (the exact test follows, in `soft_visibility`). Not
    differentiated: every input is a constant here."""
    capacity = caps[0]
    num_points = s_points.shape[0]
    margin = soft_margin(s_width)
    levels = soft_levels(s_tri.shape[0])
    # each triangle of a point's tile from one binning: the level whose distance range (a
    # fraction of the point's distance from the light) holds its distance bound
    cut_of = lambda f: lambda d, limit: jnp.minimum(f * d, limit)  # noqa: E731
    bins, q_all, d, first, limit, valid, count = points_setup(
        s_points, valid, s_light, s_tri, s_bias, margin, caps, True,
        upto=cut_of(levels[1][0]))
    all_bins, bases, ends, cuts = [bins], [first], [count], [jnp.zeros_like(d)]
    for i, (fraction, scale, grid) in enumerate(levels[1:], 1):
        level = bin_faces(s_tri - s_light, margin * scale, capacity, caps[1], True, grid)
        tile = point_tiles(q_all, grid)
        start_i = level.start[tile]
        in_tile = jnp.where(valid, level.count[tile], 0)
        cut = cut_of(fraction)(d, limit)
        upper = limit if i + 1 == len(levels) else cut_of(levels[i + 1][0])(d, limit)
        skip = nearer(level, start_i, in_tile, cut, capacity)
        count = count + nearer(level, start_i, in_tile, upper, capacity) - skip
        all_bins.append(level)
        bases.append(start_i + skip)
        ends.append(count)
        cuts.append(cut)
    cuts.append(limit)
    counts = count
    faces = jnp.concatenate([b.face for b in all_bins])
    # valid points first (those with no binned triangle still test the big ones): work is
    # one more than a valid point's count, and chunks with no valid point are skipped
    order, work, chunk_max = by_work(jnp.where(valid, counts + 1, 0))
    table = cone_table(s_tri, s_light)
    half_chord = 0.5 * jnp.sqrt(s_width * COVERAGE_LOGIT)  # of the margin where s = 1
    tan_a = 2.0 * half_chord * (1.0 + PLANE_SLACK)  # the cone seen from a point
    cos_a = 1.0 / jnp.sqrt(1.0 + tan_a * tan_a)
    sin_a = tan_a * cos_a
    # the big triangles of every level, in one list: (level, slot) for each used slot
    used = jnp.concatenate([b.big_used for b in all_bins])
    num_big = jnp.sum(used)
    (big_slot,) = jnp.nonzero(used, size=used.shape[0], fill_value=0)
    big_face = jnp.concatenate([b.big_face for b in all_bins])[big_slot]
    big_bound = jnp.concatenate([b.big_bound for b in all_bins])[big_slot]
    big_level = (big_slot // BIG_SLOTS).astype(jnp.int32)
    lanes = jnp.arange(CHUNK)

    def one_chunk(c, state):
        ids = jax.lax.dynamic_slice(order, (c * CHUNK,), (CHUNK,))
        cnt = jnp.maximum(jax.lax.dynamic_slice(work, (c * CHUNK,), (CHUNK,)) - 1, 0)
        pad = c * CHUNK + lanes >= num_points  # whole chunks: the last may hold copies of 0
        ok_point = valid[ids] & ~pad
        end = [e[ids] for e in ends]  # the j-th candidate is of the first level j < end
        base = [b[ids] - (e if i else 0) for i, (b, e) in enumerate(zip(bases, [0] + end))]
        cut = jnp.stack([x[ids] for x in cuts])  # (levels + 1, CHUNK)
        q = [q_all[ids, i] for i in range(3)]
        qh = _unit(q)
        dist = d[ids]
        t_lo, t_hi = s_bias * (1.0 - PRE_SLACK), dist - s_bias * (1.0 - PRE_SLACK)

        def append(face, take, state):
            pair_point, pair_face, total = state
            rank, taken = _ranks(take)
            at = jnp.where(take & (total + rank < slots), total + rank, slots)
            return (pair_point.at[at].set(ids, mode="drop"),
                    pair_face.at[at].set(face, mode="drop"), total + taken)

        def keep(face, live, state):  # appends the lanes whose triangle passes
            row = list(table[face].T)
            near_t, far_t = row[4] * (1.0 - PRE_SLACK), row[5] * (1.0 + PRE_SLACK)
            inside = live & (far_t > t_lo) & (near_t < t_hi)
            # the sharpening is at least that of the nearest point's distance
            sharp = jnp.maximum(near_t / jnp.maximum(dist - near_t, 1e-30), 1.0)
            x = jnp.minimum(half_chord / sharp, 1.0)  # sin of half the margin's angle
            cos_r = row[3]
            sin_r = jnp.sqrt(jnp.maximum(1.0 - cos_r * cos_r, 0.0))
            reach = cos_r * (1.0 - 2.0 * x * x) - sin_r * 2.0 * x * jnp.sqrt(1.0 - x * x)
            take = inside & (_dot(row[:3], qh) >= reach - COS_SLACK)  # cos(r + margin)
            take = take & plane_pretest(row, q, dist, cos_a, sin_a, s_bias)
            return append(face, take, state)

        def one(carry):  # the j-th of the tile's triangles nearer than the point: those of
            j, state = carry  # the first level, then of the next, ...
            slot = (len(levels) - 1) * capacity + jnp.minimum(base[-1] + j, capacity - 1)
            for i in range(len(levels) - 2, -1, -1):
                slot = jnp.where(j < end[i], i * capacity + jnp.minimum(base[i] + j,
                                                                        capacity - 1), slot)
            return j + 1, keep(faces[slot], j < cnt, state)

        # the big triangles, which every point tests: exactly, for their cones (a ground
        # plane's) would pass them all, and only in a chunk where some point passes the
        # plane pre-test (for a ground plane, points seen grazing it)
        def one_big(carry):
            i, state = carry
            lo, hi = cut[big_level[i]], cut[big_level[i] + 1]
            face = jnp.broadcast_to(big_face[i], ids.shape)
            live = ok_point & (big_bound[i] >= lo) & (big_bound[i] < hi) & \
                plane_pretest(list(table[big_face[i]]), q, dist, cos_a, sin_a, s_bias)
            take = jax.lax.cond(
                jnp.any(live), lambda _: _block_terms(s_points[ids], s_light, s_tri[face],
                                                      s_width, s_bias, dist, live)[0] > 0,
                lambda _: jnp.zeros(live.shape, bool), None)
            return i + 1, append(face, take, state)

        _, state = jax.lax.while_loop(lambda s: s[0] < num_big, one_big,
                                      (jnp.int32(0), state))
        _, state = jax.lax.while_loop(lambda s: s[0] < chunk_max[c] - 1, one,
                                      (jnp.int32(0), state))
        return state

    state = (jnp.full(slots, num_points, jnp.int32), jnp.zeros(slots, jnp.int32), jnp.int32(0))
    last = chunk_max.shape[0] - 1
    _, (pair_point, pair_face, total) = jax.lax.while_loop(  # every chunk holding a valid point
        lambda s: (s[0] <= last) & (chunk_max[jnp.minimum(s[0], last)] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), state))
    needs = (jnp.max(jnp.stack([b.needed for b in all_bins])),
             jnp.max(jnp.stack([b.wide_needed for b in all_bins])))
    return pair_point, pair_face, total, d, needs


def _block_terms(points, light, occ, width, bias, d, take):
    """`-log(1 - D)` = softplus of the coverage's logit for a block of pairs: the points
    (B, 3), their triangles' corners occ (B, 3, 3) and distances d (B,) from the light; a
    pair that is not taken (past the list, outside the window, or of coverage up to 1e-4)
    gives 0. And each pair's branch code (`coverage_terms`). Not differentiated."""
    q = [points[:, i] - light[i] for i in range(3)]
    signed, lam, ok, code = coverage_terms(q, [occ[:, i // 3, i % 3] for i in range(9)],
                                           [light[i] for i in range(3)])
    dd = jnp.maximum(d, 1e-30)
    take = take & ok & (lam > bias / dd) & (lam < 1.0 - bias / dd)
    logit = jnp.where(take, signed * sharpening(lam, take), 0.0)
    take = take & (logit > -width * COVERAGE_LOGIT)  # coverage above 1e-4
    return jnp.where(take, jax.nn.softplus(logit / width), 0.0), code


def _chosen_block_terms(points, light, occ, width, bias, d, code, take):
    """`_block_terms` of kept pairs (those that `take`) along their branch `code`:
    differentiable in the points, the light, the corners and the width; 0 elsewhere, and
    not differentiated there (double where). The window and the cut at 1e-4 are tested
    again on the values computed here: a pair that the exact test kept by a rounding (a
    receiver's own face seen edge-on, whose lam is ill-conditioned) but that fails them
    here takes no part in the derivatives."""
    q = [points[:, i] - light[i] for i in range(3)]
    signed, lam = chosen_terms(q, [occ[:, i // 3, i % 3] for i in range(9)],
                               [light[i] for i in range(3)], code)
    sg = jax.lax.stop_gradient
    dd = jnp.maximum(d, 1e-30)
    take = take & (sg(lam) > bias / dd) & (sg(lam) < 1.0 - bias / dd)
    logit = jnp.where(take, signed * sharpening(lam, take), 0.0)
    take = take & (sg(logit) > -sg(width) * COVERAGE_LOGIT)
    return jnp.where(take, jax.nn.softplus(logit / width), 0.0)


def _padded(pair_point, pair_face, n):
    """The list padded to whole blocks (pair_point N, pair_face 0 past its end), as (blocks,
    block) arrays, and each block's first index."""
    size = pair_point.shape[0]
    block = min(BLOCK, size)
    blocks = -(-size // block)
    pad = blocks * block - size
    return (jnp.pad(pair_point, (0, pad), constant_values=n).reshape(blocks, block),
            jnp.pad(pair_face, (0, pad)).reshape(blocks, block), jnp.arange(blocks) * block)


def _exact_keep(points, light, tri, width, bias, d, pair_point, pair_face, total):
    """Whether each listed pair has a coverage above 1e-4 (the exact test, no gradients),
    its branch code (`coverage_terms`), and each point's sum of its kept pairs' terms (N,):
    BLOCK pairs a step, each step gathering its own points and corners (no copy of the
    list's), those past `total` skipped."""
    n = points.shape[0]
    rows, faces, starts = _padded(pair_point, pair_face, n)
    block = rows.shape[1]

    def step(_, x):
        row, face, start = x

        def active(_):
            at = jnp.minimum(row, n - 1)
            return _block_terms(points[at], light, tri[face], width, bias, d[at],
                                start + jnp.arange(block) < total)

        return None, jax.lax.cond(start < total, active, lambda _: (
            jnp.zeros(block, points.dtype), jnp.zeros(block, jnp.int32)), None)

    _, (terms, code) = jax.lax.scan(step, None, (rows, faces, starts))
    sums = jax.ops.segment_sum(terms.reshape(-1), rows.reshape(-1), n + 1)[:n]
    size = pair_point.shape[0]
    return terms.reshape(-1)[:size] > 0, code.reshape(-1)[:size], sums


def _compacted(keep, pair_point, pair_face, pair_code, size, n):
    """The pairs where `keep`, moved to the front of a list of `size` (pair_point N and
    pair_face, pair_code 0 past the end; those past it are dropped), and their count."""
    at = jnp.where(keep, jnp.cumsum(keep, dtype=jnp.int32) - 1, size)
    return (jnp.full(size, n, jnp.int32).at[at].set(pair_point, mode="drop"),
            jnp.zeros(size, jnp.int32).at[at].set(pair_face, mode="drop"),
            jnp.zeros(size, jnp.int32).at[at].set(pair_code, mode="drop"),
            jnp.sum(keep, dtype=jnp.int32))


_SPARE_POINT = np.array([0.0, 0.0, 2.0])
_SPARE_TRIANGLE = np.array([[1.0, 0.0, 1.0], [-1.0, 1.0, 1.0], [-1.0, -1.0, 1.0]])


@jax.custom_jvp
def kept_sums(points, light, tri, width, bias, d, pair_point, pair_face, pair_code, total,
              sums):
    """Each point's `sum_j softplus(x_j)` over its kept triangles, x_j the logit of D_j
    (visibility = `exp(-sum)`: 1 - sigmoid(x) = exp(-softplus(x)), which is the product
    without its underflow: a triangle of D = 1 in floating point leaves the others'
    gradients), differentiable in the points (N, 3), the light, the triangles' corners tri
    (F, 3, 3) and the width, over the list of (pair_point, pair_face) pairs of which the
    first `total` count, each along its branch `pair_code`. Its value is `sums`, which the
    exact test computed from the same terms: only its derivatives compute them again
    (`_kept_terms_sum`), so that a forward pass computes each kept pair once."""
    return sums


@kept_sums.defjvp
def _kept_sums_jvp(primals, tangents):
    points, light, tri, width, bias, d, pair_point, pair_face, pair_code, total, sums = primals
    _, out = jax.jvp(lambda *x: _kept_terms_sum(*x, bias, d, pair_point, pair_face,
                                                pair_code, total),
                     (points, light, tri, width), tangents[:4])
    return sums, out


def _kept_terms_sum(points, light, tri, width, bias, d, pair_point, pair_face, pair_code,
                    total):
    """`kept_sums` computed: the pairs taken BLOCK at a time along their branches, those
    past `total` skipped, each block rematerialized in the backward pass; their points and
    corners are gathered before the scan, so that a step's cotangents are slices, not
    whole arrays, and those past `total` are not gathered nor scattered back (out of
    bounds: a point and a triangle in front of the light instead, whose terms, not taken,
    have finite derivatives)."""
    n = points.shape[0]
    rows, faces, starts = _padded(pair_point, pair_face, n)
    blocks, block = rows.shape
    at = rows.reshape(-1)  # N past the end: out of bounds
    live = at < n
    k = jnp.where(live, faces.reshape(-1), tri.shape[0])
    codes = jnp.pad(pair_code, (0, rows.size - pair_code.shape[0])).reshape(blocks, block)
    fill = dict(mode="fill", fill_value=0.0)
    base = jax.lax.stop_gradient(light)
    spare_p, spare_t = (jnp.asarray(a, points.dtype) for a in (_SPARE_POINT, _SPARE_TRIANGLE))
    p = jnp.where(live[:, None], points.at[at].get(**fill), base + spare_p)
    occ = jnp.where(live[:, None, None], tri.at[k].get(**fill), base + spare_t)
    xs = (p.reshape(blocks, block, 3), occ.reshape(blocks, block, 3, 3),
          d.at[at].get(mode="fill", fill_value=1.0).reshape(blocks, block), codes, starts)

    @jax.checkpoint
    def step(_, x):
        p, occ, dist, code, start = x

        def active(_):
            return _chosen_block_terms(p, light, occ, width, bias, dist, code,
                                       start + jnp.arange(block) < total)

        return None, jax.lax.cond(start < total, active,
                                  lambda _: jnp.zeros(block, points.dtype), None)

    _, terms = jax.lax.scan(step, None, xs)
    return jax.ops.segment_sum(terms.reshape(-1), rows.reshape(-1), n + 1)[:n]
