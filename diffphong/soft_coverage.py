"""The soft shadows' coverage of a point by a triangle, seen from the light
(docs/SCENE_FORMAT.md, "Shadows"; diffphong/soft_shadows.py): the signed squared chord from
the point's direction to the spherical triangle and the distance of its point seen nearest
(`coverage_terms`, with the branch that gave them), the same along a known branch only
(`chosen_terms`, for the derivatives), the sharpening of an occluder near the receiver, and
a block of pairs' `-log(1 - D)` terms."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .shadow_binning import COVERAGE_LOGIT, _cross, _dot, _unit


def _corners(tri, light):
    """A triangle's corners from the light (3 tuples of 3 arrays), its normal (b - a) x (c - a)
    and `det` = normal . a (= a . (b x c), without its cancellation in float32)."""
    a = tuple(tri[i] - light[i] for i in range(3))
    b = tuple(tri[3 + i] - light[i] for i in range(3))
    c = tuple(tri[6 + i] - light[i] for i in range(3))
    normal = _cross(tuple(b[i] - a[i] for i in range(3)), tuple(c[i] - a[i] for i in range(3)))
    return a, b, c, normal, _dot(normal, a)


def coverage_terms(q, tri, light):
    """For directions q (3 arrays) from the light and triangles (9 arrays of corners): the
    signed squared chord (+ inside) from q's unit direction to the spherical triangle, the
    distance of the triangle's point seen nearest to q as a fraction lam of |q| (inside: the
    ray's hit, at light + lam q; outside: the point of its boundary in the direction nearest
    to q's), and whether the triangle counts at all (nonzero area, plane not through the
    light, nor parallel to that direction). Differentiable, finite for every input."""
    a, b, c, normal, det = _corners(tri, light)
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
    a, b, c, normal, det = _corners(tri, light)
    arc = code & 3

    def pick(x, y, z):  # the arc's corner among a triangle's three
        return tuple(jnp.where(arc == 0, x[i], jnp.where(arc == 1, y[i], z[i]))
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


def block_terms(points, light, occ, width, bias, d, take):
    """`-log(1 - D)` = softplus of the coverage's logit for a block of pairs: the points
    (B, 3), their triangles' corners occ (B, 3, 3) and distances d (B,) from the light; a
    pair that is not taken (past the list, outside the window, or of coverage up to 1e-4)
    gives 0. And each pair's branch code (`coverage_terms`). Not differentiated."""
    q = [points[:, i] - light[i] for i in range(3)]
    signed, lam, ok, code = coverage_terms(q, [occ[:, i // 3, i % 3] for i in range(9)],
                                           [light[i] for i in range(3)])
    return _softplus_terms(signed, lam, take & ok, width, bias, d), code


def chosen_block_terms(points, light, occ, width, bias, d, code, take):
    """`block_terms` of kept pairs (those that `take`) along their branch `code`:
    differentiable in the points, the light, the corners and the width; 0 elsewhere, and
    not differentiated there (double where). The window and the cut at 1e-4 are tested
    again on the values computed here: a pair that the exact test kept by a rounding (a
    receiver's own face seen edge-on, whose lam is ill-conditioned) but that fails them
    here takes no part in the derivatives."""
    q = [points[:, i] - light[i] for i in range(3)]
    signed, lam = chosen_terms(q, [occ[:, i // 3, i % 3] for i in range(9)],
                               [light[i] for i in range(3)], code)
    return _softplus_terms(signed, lam, take, width, bias, d)


def _softplus_terms(signed, lam, take, width, bias, d):
    """softplus(logit / width) where the pair is taken, within the window and of coverage
    above 1e-4; 0 elsewhere (the tests on values without gradients)."""
    sg = jax.lax.stop_gradient
    dd = jnp.maximum(d, 1e-30)
    take = take & (sg(lam) > bias / dd) & (sg(lam) < 1.0 - bias / dd)
    logit = jnp.where(take, signed * sharpening(lam, take), 0.0)
    take = take & (sg(logit) > -sg(width) * COVERAGE_LOGIT)  # coverage above 1e-4
    return jnp.where(take, jax.nn.softplus(logit / width), 0.0)
