"""Soft shadow visibility (diffphong/soft_shadows.py) against the formula of
docs/SCENE_FORMAT.md ("Shadows") written out here independently: every point against every
triangle, float64, no binning. Values and gradients (points, light, vertices, width; reverse
and forward mode) on a small scene: a receiver floor, two occluder quads and a tetrahedron
under a point light, with points deep in an umbra (D = 1 exactly), in penumbrae, on the
occluders themselves (their own faces fall outside the window), lit, and invalid; and the
umbra's cut (stacked triangles on either side of it). The search's pre-tests against the same
formula: tests/test_soft_shadow_search.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffphong.shadows import soft_visibility

LIGHT = np.array([0.1, 3.0, 0.2])
BIAS = 1e-4
WIDTH = 1e-4
CAPS = (1 << 14, 64, 0)  # (pairs, wide, near: 0, the same as pairs)


def _scene():
    """Vertices and faces: a floor (y = 0, 2 triangles), a quad at y = 1 and a smaller one at
    y = 2.2 (near the light), a tetrahedron at y ~ 1.5 and a large triangle at y = 2.5."""
    floor = [[-3, 0, -3], [3, 0, -3], [3, 0, 3], [-3, 0, 3]]
    quad = [[-0.5, 1, -0.4], [0.4, 1.02, -0.5], [0.5, 1, 0.45], [-0.45, 0.98, 0.5]]
    near = [[0.6, 2.2, 0.5], [0.9, 2.21, 0.5], [0.9, 2.2, 0.8], [0.6, 2.19, 0.8]]
    tet = [[-1.2, 1.4, 0.8], [-0.8, 1.4, 0.8], [-1.0, 1.4, 1.2], [-1.0, 1.7, 0.93]]
    big = [[0.4, 2.5, -0.2], [1.7, 2.5, -0.2], [0.4, 2.5, -1.5]]
    vertices = np.array(floor + quad + near + tet + big, np.float64)
    faces = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [8, 9, 10], [8, 10, 11],
                      [12, 13, 14], [12, 13, 15], [13, 14, 15], [14, 12, 15], [16, 17, 18]],
                     np.int32)
    return vertices, faces


def _points(vertices):
    """Floor points on a grid (umbrae, penumbrae, lit), points on the quad and tetrahedron,
    the floor point in the large triangle's umbra (D = 1), and an invalid one."""
    xs = np.linspace(-2.4, 2.4, 23)
    grid = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    floor = np.stack([grid[:, 0], np.zeros(len(grid)), grid[:, 1]], -1)
    quad = vertices[4:8]
    on_quad = 0.3 * quad[[0, 1, 2]].mean(0) + 0.7 * quad[[0, 2, 3]].mean(0)
    tet = vertices[12:16]
    on_tet = (tet[0] + tet[1] + tet[3]) / 3
    # below the large triangle's centroid as seen from the light: deep in its umbra
    centre = vertices[16:19].mean(0)
    umbra = LIGHT + (centre - LIGHT) * (LIGHT[1] / (LIGHT[1] - centre[1]))
    points = np.concatenate([floor, [on_quad, on_tet, umbra, [0.3, 0.0, 0.1]]])
    valid = np.ones(len(points), bool)
    valid[-1] = False
    return points, valid


@jax.jit
def _coverage(points, valid, light, vertices, faces, bias, width):
    """Every point's coverage by every triangle (N, F), and which of them take part (one
    compiled program a shape: eagerly, its hundred operations compile one by one)."""
    tri = vertices[faces] - light  # (F, 3, 3) corners from the light
    q = points - light  # (N, 3)
    dist = jnp.sqrt(jnp.sum(q * q, -1))
    qh = (q / dist[:, None])[:, None, :]  # (N, 1, 3)
    unit = tri / jnp.linalg.norm(tri, axis=-1, keepdims=True)
    det = jnp.einsum("fi,fi->f", tri[:, 0], jnp.cross(tri[:, 1], tri[:, 2]))
    normal = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nq = jnp.einsum("fi,ni->nf", normal, q)
    inside = jnp.ones(nq.shape, bool)
    chords, reach = [], []  # per edge: the chord to it and its 3D point seen nearest to q
    for a, b in ((0, 1), (1, 2), (2, 0)):
        u, v = unit[None, :, a], unit[None, :, b]
        n = jnp.cross(u, v)
        inside &= jnp.sign(det) * jnp.sum(qh * n, -1) >= 0
        nh = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
        s = jnp.sum(qh * nh, -1)
        foot = qh - s[..., None] * nh  # q projected onto the arc's great circle
        on_arc = (jnp.sum(jnp.cross(u, foot) * n, -1) >= 0) & \
            (jnp.sum(jnp.cross(foot, v) * n, -1) >= 0)
        to_circle = 2 * s * s / (1 + jnp.sqrt(jnp.maximum(1 - s * s, 0)))  # 2 (1 - cos)
        to_u, to_v = jnp.sum((qh - u) ** 2, -1), jnp.sum((qh - v) ** 2, -1)
        chords.append(jnp.where(on_arc, to_circle, jnp.minimum(to_u, to_v)))
        # the edge's point A + t (B - A) in the foot's direction: (A + t E) x foot = 0
        start, edge = tri[None, :, a], tri[None, :, b] - tri[None, :, a]
        ef = jnp.cross(edge, foot)
        t = -jnp.sum(jnp.cross(start, foot) * ef, -1) / jnp.sum(ef * ef, -1)
        on_edge = jnp.linalg.norm(start + t[..., None] * edge, axis=-1)
        corner = jnp.where(to_u <= to_v, jnp.linalg.norm(start, axis=-1),
                           jnp.linalg.norm(tri[None, :, b], axis=-1))
        reach.append(jnp.where(on_arc, on_edge, corner))
    chords, reach = jnp.stack(chords), jnp.stack(reach)
    nearest = jnp.argmin(chords, 0)[None]
    chord2 = jnp.take_along_axis(chords, nearest, 0)[0]
    counts = (jnp.sum(normal * normal, -1) > 0) & (det != 0) & (~inside | (nq != 0))
    # inside: the ray's hit on the plane; outside: the nearest edge point's distance
    lam = jnp.where(inside, det / jnp.where(counts, nq, 1.0),
                    jnp.take_along_axis(reach, nearest, 0)[0] / dist[:, None])
    lo, hi = bias / dist[:, None], 1 - bias / dist[:, None]
    window = counts & (jax.lax.stop_gradient(lam) > lo) & (jax.lax.stop_gradient(lam) < hi)
    ratio = jnp.maximum(jnp.where(window, lam, 0.5) / (1 - jnp.where(window, lam, 0.5)), 1.0)
    x = jnp.where(window, jnp.where(inside, 1.0, -1.0) * ratio ** 2 * chord2, 0.0) / width
    # (clipped: beyond +-60 the coverage is 0 or 1 to float64, and exp stays finite)
    cover = jnp.where(window, 1 / (1 + jnp.exp(-jnp.clip(x, -60, 60))), 0.0)
    take = window & (jax.lax.stop_gradient(cover) > 1e-4) & valid[:, None]
    return cover, take


def _reference(points, valid, light, vertices, faces, bias, width):
    """The documented visibility and, per point, the number of triangles taking part: the
    product, 0 where it is below exp(-30) (the umbra)."""
    cover, take = _coverage(points, valid, light, vertices, faces, bias, width)
    vis = jnp.prod(jnp.where(take, 1 - cover, 1.0), -1)
    return jnp.where(vis < np.exp(-30.0), 0.0, vis), jnp.sum(take, -1)


def _inputs(dtype):
    vertices, faces = _scene()
    points, valid = _points(vertices)
    cast = lambda a: jnp.asarray(a, dtype)
    return (cast(points), jnp.asarray(valid), cast(LIGHT), cast(vertices), jnp.asarray(faces),
            cast(BIAS), cast(WIDTH))


def _ours(points, valid, light, vertices, faces, bias, width, slots=4096):
    return soft_visibility(points, valid, light, vertices, faces, bias, width, CAPS, slots)


def _loss(fn, weights):
    def loss(points, light, vertices, width, valid, faces, bias):
        return jnp.sum(weights * fn(points, valid, light, vertices, faces, bias, width)[0])
    return loss


def test_scene_covers_the_cases(x64):
    """The scene has what the comparisons need: an umbra with D = 1 exactly, penumbrae
    (0 < visibility < 1), lit points, points with several occluders and with none."""
    points, valid, light, vertices, faces, bias, width = _inputs(jnp.float64)
    vis, count = _reference(points, valid, light, vertices, faces, bias, width)
    vis, count = np.asarray(vis), np.asarray(count)
    assert vis[-2] == 0.0  # the deep umbra: D = 1 exactly
    assert np.sum((vis > 1e-3) & (vis < 0.999)) >= 20
    assert np.sum(vis == 1.0) >= 100 and count.max() >= 2 and count[-1] == 0


def _with_vertex_grad(fn):
    """`fn`'s visibility, needs and gradient of the visibility's sum w.r.t. the vertices, as
    one jitted program (the value and umbra tests share it: their scenes have one shape)."""
    def total(vertices, points, valid, light, faces, bias, width):
        vis, needs = fn(points, valid, light, vertices, faces, bias, width)
        return jnp.sum(vis), (vis, needs)

    grad = jax.jit(jax.value_and_grad(total, has_aux=True))

    def run(points, valid, light, vertices, faces, bias, width):
        (_, (vis, needs)), g = grad(vertices, points, valid, light, faces, bias, width)
        return np.asarray(vis), needs, np.asarray(g)
    return run


_ours_with_grad = _with_vertex_grad(_ours)
_reference_with_grad = _with_vertex_grad(_reference)


def test_values_and_slots_match_brute_force(x64):
    args = _inputs(jnp.float64)
    valid = np.asarray(args[1])
    (ref, count, ref_grad), (vis, needs, grad) = (f(*args) for f in (_reference_with_grad,
                                                                     _ours_with_grad))
    np.testing.assert_allclose(vis, ref, rtol=0, atol=1e-12)
    scale = np.abs(ref_grad).max()
    assert scale > 0
    np.testing.assert_allclose(grad, ref_grad, rtol=0, atol=1e-10 * scale)
    # the search's pre-test keeps every pair the formula keeps, and not many more: the
    # floor's two triangles, whose cones it cannot use, pass for every floor point
    assert int(count.sum()) <= int(needs[2]) <= 4 * int(count.sum()) + 2 * int(np.sum(valid))


def _crowded(dtype):
    """`_inputs` with its occluders replaced by nine large triangles between the floor and
    the light (five level ones at heights 0.6 to 1.5, four slanted between them), each
    covering every floor point: more pairs than the 4,096 slots of `_ours` (the same shapes,
    so the same program as the value test's)."""
    points, valid, light, vertices, faces, bias, width = _inputs(dtype)
    corners = []
    for h in np.linspace(0.6, 1.5, 5):
        r = 2.0 * (3.0 - h)  # twice the half-width at h of the cone over the floor square
        corners.append([[0.1 - r, h, 0.2 - r], [0.1 + 2 * r, h, 0.2 - r],
                        [0.1 - r, h + 0.01, 0.2 + 2 * r]])
    stacked = np.concatenate([np.asarray(vertices)[:4], np.reshape(corners, (-1, 3))])
    tri = np.array([[0, 2, 1], [0, 3, 2]] + [[4 + 3 * i, 5 + 3 * i, 6 + 3 * i]
                                             for i in range(5)]
                   + [[4 + 3 * i, 5 + 3 * i, 6 + 3 * (i + 1)] for i in range(4)],
                   np.int32)
    assert stacked.shape == vertices.shape and tri.shape == faces.shape
    return points, valid, light, jnp.asarray(stacked, dtype), jnp.asarray(tri), bias, width


def test_overflowing_slots_are_reported(x64):
    """More pairs than slots: the need reported is at least the formula's count."""
    args = _crowded(jnp.float64)
    _, count = _reference(*args)
    _, needs, _ = _ours_with_grad(*args)
    assert int(needs[2]) >= int(count.sum()) > 4096, (int(needs[2]), int(count.sum()))


def _stacks():
    """Two floor points under stacks of three and of two triangles (each centred on the
    point's direction from the light, at the height 2, 1.9, 1.8, of an inradius of 0.035
    rad seen from the light), and the stacks' vertices and faces; padded to the shapes of
    `_inputs` (invalid points, faces on a tetrahedron above the light, which shade nothing)."""
    light = np.array([0.0, 3.0, 0.0])
    points = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.5]])
    vertices = []
    for point, heights in zip(points, ((2.0, 1.9, 1.8), (2.0, 1.9))):
        for h in heights:
            centre = light + (point - light) * (light[1] - h) / light[1]
            r = 2 * 0.035 * np.linalg.norm(centre - light)
            vertices += [centre + r * np.array([np.cos(a), 0.0, np.sin(a)])
                         for a in np.radians([90.0, 210.0, 330.0])]
    shape_vertices, shape_faces = _scene()
    shape_points, _ = _points(shape_vertices)
    pad_points = len(shape_points) - 2
    above = [[0.3, 4.0, 0.2], [0.8, 4.0, 0.3], [0.4, 4.1, 0.7], [0.5, 4.5, 0.4]]
    faces = np.concatenate([np.arange(15).reshape(-1, 3),
                            15 + np.array([[0, 1, 2], [0, 1, 3], [1, 2, 3], [2, 0, 3],
                                           [0, 2, 1], [0, 3, 1]])])
    vertices = np.array(vertices + above)
    assert vertices.shape == shape_vertices.shape and faces.shape == shape_faces.shape
    points = np.concatenate([points, np.tile([[2.0, 0.0, 1.5]], (pad_points, 1))])
    valid = np.arange(len(points)) < 2
    assert points.shape == shape_points.shape
    return light, points, valid, vertices, faces.astype(np.int32)


def test_umbra_is_zero_beyond_the_opaque_sum(x64):
    """The visibility is 0, with no gradient, where the sum of -log(1 - D_j) exceeds 30
    (three stacked triangles), and exp(-sum) with its gradient just below (two)."""
    light, points, valid, vertices, faces = _stacks()
    f64 = lambda a: jnp.asarray(a, jnp.float64)  # as `_inputs` casts: the same program
    args = (f64(points), jnp.asarray(valid), f64(light), f64(vertices), jnp.asarray(faces),
            f64(BIAS), f64(WIDTH))
    cover, take = _coverage(*args)
    sums = -np.sum(np.where(np.asarray(take), np.log1p(-np.asarray(cover)), 0.0), -1)
    assert sums[0] > 31 and 20 < sums[1] < 29 and np.asarray(take).sum() == 5, sums[:2]
    # the stacks share no vertex: the gradient of the sum is each point's on its own stack's
    (vis, _, grad), (ref, _, ref_grad) = (f(*args) for f in (_ours_with_grad,
                                                            _reference_with_grad))
    assert vis[0] == 0.0 and ref[0] == 0.0
    np.testing.assert_allclose(vis[1], np.exp(-sums[1]), rtol=1e-9)
    assert not np.any(grad[:9]) and not np.any(ref_grad[:9])  # the umbra's stack
    scale = np.abs(ref_grad[9:15]).max()
    assert scale > 0
    np.testing.assert_allclose(grad[9:], ref_grad[9:], rtol=0, atol=1e-9 * scale)


@pytest.mark.slow  # ~20 s cold each
@pytest.mark.parametrize("seed", [0, 1])
def test_gradients_match_brute_force(x64, seed):
    """Reverse mode w.r.t. the points, the light, the vertices and the width, for a random
    weighting of the points (the umbra's point weighs in too)."""
    points, valid, light, vertices, faces, bias, width = _inputs(jnp.float64)
    weights = jnp.asarray(np.random.default_rng(seed).uniform(0.5, 1.5, points.shape[0]))
    grads = [jax.jit(jax.grad(_loss(fn, weights), argnums=(0, 1, 2, 3)))(
        points, light, vertices, width, valid, faces, bias) for fn in (_ours, _reference)]
    for name, ours, ref in zip(("points", "light", "vertices", "width"), *grads):
        ours, ref = np.asarray(ours), np.asarray(ref)
        assert np.all(np.isfinite(ours)), name
        scale = np.abs(ref).max()
        assert scale > 0, name
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-10 * scale, err_msg=name)


@pytest.mark.slow  # ~16 s cold
def test_forward_mode_matches_reverse(x64):
    """jax.jvp (the fits' jacfwd, gradcheck's forward mode) agrees with jax.grad."""
    points, valid, light, vertices, faces, bias, width = _inputs(jnp.float64)
    loss = _loss(_ours, jnp.ones(points.shape[0]))
    primals = (points, light, vertices, width)
    rng = np.random.default_rng(2)
    tangents = tuple(jnp.asarray(rng.normal(size=np.shape(a))) for a in primals)
    rest = (valid, faces, bias)
    _, forward = jax.jit(lambda p, t: jax.jvp(lambda *x: loss(*x, *rest), p, t))(primals,
                                                                                  tangents)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*primals, *rest)
    reverse = sum(jnp.sum(g * t) for g, t in zip(grads, tangents))
    np.testing.assert_allclose(float(forward), float(reverse), rtol=1e-10)


@pytest.mark.slow  # ~30 s cold
def test_float32_values_match_brute_force(x64):
    """float32 against the float64 formula (float32 rounding of the steep coverage only)."""
    ref, _ = _reference(*_inputs(jnp.float64))
    vis, _ = jax.jit(_ours)(*_inputs(jnp.float32))
    assert vis.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(vis), np.asarray(ref), rtol=0, atol=2e-3)
    grads = jax.grad(_loss(_ours, jnp.ones(ref.shape[0])), argnums=(0, 1, 2, 3))(
        *(lambda p, v, l, vv, f, b, w: (p, l, vv, w, v, f, b))(*_inputs(jnp.float32)))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
