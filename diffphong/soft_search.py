"""The soft shadows' search (diffphong/soft_shadows.py): the (point, triangle) pairs that
may have a coverage above 1e-4, found in the light's view by the binnings of
diffphong/shadow_binning.py (`soft_levels`) and cheap pre-tests that only keep more than the
exact test: the window on a triangle's distances from the light, its cone of directions
widened by the margin, and its plane against the narrow cone seen from the point toward the
light (`plane_pretest`), which a receiver's own neighbours fail."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .shadow_binning import (BIG_SLOTS, CHUNK, COVERAGE_LOGIT, SOFT_SHARES, _dot, _unit,
                             bin_faces, distance_bounds, in_frame, level_capacities,
                             soft_levels, soft_margin)
from .shadow_points import by_work, nearer, point_tiles, points_setup
from .soft_coverage import block_terms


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


#: the points tested together in one step of the search, half the hard shadows' CHUNK: the
#: ball on the ground at 64x64 (32,768 points, 8,428 tested) runs 172 steps of 2,048 lanes
#: instead of 132 of 4,096, its forward+backward with shadows 1.99 -> 1.85 times the one
#: without, side by side; at 256x256, 7,621 steps instead of 4,219 for 10% fewer lanes,
#: 2.98 -> 2.84
SEARCH_CHUNK = CHUNK // 2


def _ranks(take):
    """Each lane's count of taking lanes before it (chunk,), and their total: a prefix sum by
    32-lane words and population counts (XLA's CPU cumsum of 4,096 lanes costs 4 times)."""
    words = jnp.sum(jnp.left_shift(take.reshape(-1, 32).astype(jnp.uint32), _SHIFTS), 1,
                    dtype=jnp.uint32)
    per_word = jax.lax.population_count(words).astype(jnp.int32)
    before = jnp.cumsum(per_word, dtype=jnp.int32) - per_word
    word, lane = jnp.repeat(words, 32), jnp.repeat(before, 32)
    return (lane + jax.lax.population_count(word & _BELOW).astype(jnp.int32),
            jnp.sum(per_word, dtype=jnp.int32))


_SHIFTS = np.arange(32, dtype=np.uint32)
_BELOW = np.tile((np.uint64(1) << _SHIFTS.astype(np.uint64)) - np.uint64(1), SEARCH_CHUNK // 32
                 ).astype(np.uint32)


def search(s_points, s_light, s_tri, s_bias, s_width, valid, caps, slots):
    """The (point, triangle) pairs that may have a coverage above 1e-4, in a list of `slots`
    (pair_point, pair_face: N and 0 past the end), how many there are (more than `slots` is
    an overflow), each point's distance from the light (N,) and the binnings' (pairs, wide,
    near) needs, for `caps` = (pairs, wide, near) (`level_capacities`). Each candidate of a
    point's tile passes a pre-test that only keeps more than the exact one: the window on
    the triangle's range of distances from the light, and the cone of directions around the
    triangle widened by the margin that the sharpening leaves at its nearest distance (the
    exact test follows, in `soft_visibility`). Not differentiated: every input is a
    constant here."""
    num_points = s_points.shape[0]
    margin = soft_margin(s_width)
    levels = soft_levels(s_tri.shape[0])
    # each binning's own capacities (a share of `caps`), its pairs at `offsets` in `faces`
    shares = level_capacities(caps)
    offsets = np.cumsum([0] + [c for c, _ in shares[:-1]]).tolist()
    # each triangle of a point's tile from one binning: the level whose distance range (a
    # fraction of the point's distance from the light) holds its distance bound
    cut_of = lambda f: lambda d, limit: jnp.minimum(f * d, limit)  # noqa: E731
    bins, q_all, d, first, limit, valid, count, _, frame = points_setup(
        s_points, valid, s_light, s_tri, s_bias, margin, shares[0], True,
        upto=cut_of(levels[1][0]))
    all_bins, bases, ends, cuts = [bins], [first], [count], [jnp.zeros_like(d)]
    turned_tri, turned_q = in_frame(s_tri - s_light, frame), in_frame(q_all, frame)
    for i, (fraction, scale, grid) in enumerate(levels[1:], 1):
        capacity, wide_capacity = shares[i]
        level = bin_faces(turned_tri, margin * scale, capacity, wide_capacity, True, grid)
        tile = point_tiles(turned_q, grid)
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
    chunk = SEARCH_CHUNK
    order, work, chunk_max = by_work(jnp.where(valid, counts + 1, 0), chunk)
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
    lanes = jnp.arange(chunk)

    def one_chunk(c, state):
        ids = jax.lax.dynamic_slice(order, (c * chunk,), (chunk,))
        cnt = jnp.maximum(jax.lax.dynamic_slice(work, (c * chunk,), (chunk,)) - 1, 0)
        pad = c * chunk + lanes >= num_points  # whole chunks: the last may hold copies of 0
        ok_point = valid[ids] & ~pad
        end = [e[ids] for e in ends]  # the j-th candidate is of the first level j < end
        base = [b[ids] - (e if i else 0) for i, (b, e) in enumerate(zip(bases, [0] + end))]
        cut = jnp.stack([x[ids] for x in cuts])  # (levels + 1, chunk)
        q = [q_all[ids, i] for i in range(3)]
        qh = _unit(q)
        dist = d[ids]
        t_lo, t_hi = s_bias * (1.0 - PRE_SLACK), dist - s_bias * (1.0 - PRE_SLACK)

        def append(face, take, state):  # one scatter of (point, triangle) rows
            pairs, total = state
            rank, taken = _ranks(take)
            at = jnp.where(take & (total + rank < slots), total + rank, slots)
            return pairs.at[at].set(jnp.stack([ids, face], 1), mode="drop"), total + taken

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
            at = lambda i: offsets[i] + jnp.minimum(base[i] + j, shares[i][0] - 1)  # noqa: E731
            slot = at(len(levels) - 1)
            for i in range(len(levels) - 2, -1, -1):
                slot = jnp.where(j < end[i], at(i), slot)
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
                jnp.any(live), lambda _: block_terms(s_points[ids], s_light, s_tri[face],
                                                      s_width, s_bias, dist, live)[0] > 0,
                lambda _: jnp.zeros(live.shape, bool), None)
            return i + 1, append(face, take, state)

        _, state = jax.lax.while_loop(lambda s: s[0] < num_big, one_big,
                                      (jnp.int32(0), state))
        _, state = jax.lax.while_loop(lambda s: s[0] < chunk_max[c] - 1, one,
                                      (jnp.int32(0), state))
        return state

    state = (jnp.broadcast_to(jnp.array([num_points, 0], jnp.int32), (slots, 2)), jnp.int32(0))
    last = chunk_max.shape[0] - 1
    _, (pairs, total) = jax.lax.while_loop(  # every chunk holding a valid point
        lambda s: (s[0] <= last) & (chunk_max[jnp.minimum(s[0], last)] > 0),
        lambda s: (s[0] + 1, one_chunk(s[0], s[1])), (jnp.int32(0), state))
    needs = (all_bins[0].needed,
             jnp.max(jnp.stack([b.wide_needed * w for b, w in zip(all_bins, SOFT_SHARES)])),
             jnp.max(jnp.stack([b.needed for b in all_bins[1:]])))
    return pairs[:, 0], pairs[:, 1], total, d, needs
