"""Soft shadows (soft mode; docs/SCENE_FORMAT.md, "Shadows"): a smooth visibility of the
occluders, binned in the light's view as the hard shadow rays are (diffphong/shadows.py).

Soft visibility: `prod_j (1 - D_j)` over the triangles j whose point seen nearest to P's
direction lies within the hard window (at the distance `lam_j |P - light|` from the light:
the ray's hit where the direction is inside the triangle), with the coverage
`D_j = sigmoid(delta_j * s_j^2 * c_j^2 / width)`: c_j is the chordal distance, on the unit
sphere of directions around the light, from P's direction to the spherical triangle of j's
corners, delta_j = +1 inside and -1 outside, and s_j = max(1, lam_j / (1 - lam_j)) measures an
occluder nearer to P than to the light as seen from P (diffphong/soft_coverage.py). The same
binning with a margin (s_j >= 1 only shrinks it), and the distance bounds of the hard
shadows, find the candidates; cheap pre-tests (the window on the triangle's distances, its
cone of directions widened by the margin, and its plane against the narrow cone seen from P
toward the light, which a receiver's own neighbours fail) put those that may have a coverage
above 1e-4 into one list of `slots` (point, triangle) pairs for all points (more is an
overflow, reported as the camera's binning reports one; diffphong/soft_search.py). Their
coverage is computed exactly, without gradients: a point whose product falls below
exp(-OPAQUE_SUM) is in the umbra (visibility 0), and the other points' pairs above 1e-4 are
kept in a list of slots / KEPT_RATIO, where their derivatives are computed (`kept_sums`), so
gradients reach the light, the occluders' vertices and the receiver.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .soft_coverage import block_terms, chosen_block_terms
from .soft_search import search

#: pairs per step of the exact and the differentiable passes (`_exact_keep`, `kept_sums`):
#: the steps past a list's end are skipped, so a list computes fewer than a block of pairs
#: beyond it (the ball on the ground at 64x64, 46,839 listed pairs of 65,536 slots and a
#: kept list of 21,845: the forward+backward with shadows 2.23 -> 1.97 times the one
#: without, against steps of 32,768, side by side; 2.81 -> 2.72 at 256x256)
BLOCK = 1 << 13
#: the sum of `softplus` terms above which the visibility (exp(-sum), below 1e-13) is 0
OPAQUE_SUM = 30.0
#: the differentiable pass's list of kept pairs holds a KEPT_RATIO-th of the search's
#: `slots` (the exact test keeps 30% of the listed pairs of the ball on the ground at
#: 256x256, 28% at 64x64): its gathers and scatters cost as much as its length; a third
#: instead of a half took that frame's forward+backward with shadows from 0.98 to 0.93 of
#: the previous code's, timed side by side
KEPT_RATIO = 3


def soft_visibility(points, valid, light_position, vertices, faces, bias, width, caps, slots):
    """Soft visibility (N,) in [0, 1] (differentiable), and the (pairs, wide, slots, near)
    needed, for `caps` = (pairs, wide, near) (`soft_search.search`): `slots` is the capacity
    of the search's list of (point, triangle) pairs that may count, over all points."""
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
    return vis, needs[:2] + (jnp.maximum(total, KEPT_RATIO * kept),) + needs[2:]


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
            return block_terms(points[at], light, tri[face], width, bias, d[at],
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
            return chosen_block_terms(p, light, occ, width, bias, dist, code,
                                       start + jnp.arange(block) < total)

        return None, jax.lax.cond(start < total, active,
                                  lambda _: jnp.zeros(block, points.dtype), None)

    _, terms = jax.lax.scan(step, None, xs)
    return jax.ops.segment_sum(terms.reshape(-1), rows.reshape(-1), n + 1)[:n]
