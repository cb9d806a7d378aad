"""The soft search's pre-tests (diffphong/soft_search.py) against the formula of
docs/SCENE_FORMAT.md as tests/test_soft_shadow_speed.py writes it out: every pair of coverage
above 1e-4 is found, in clutter (slivers, triangles past 90 degrees, hovering ones), at a
coarse sphere's self-shadowing terminator, for slivers seen nearly edge-on, and a fine
sphere's lit cap stays lit in float32."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from diffphong.soft_search import search
from test_soft_shadow_speed import BIAS, LIGHT, _coverage, soft_visibility


def _clutter(seed):
    """A floor under a light, 60 random triangles between them (sizes from 1e-3 to 3: so
    slivers, and triangles reaching past 90 degrees from the light; random orientations,
    some nearly edge-on to the light) and 30 small ones hovering just above the floor, whose
    sharpened penumbrae come from the second binning; points on the floor, many of them
    near the hovering triangles' shadows, and on the triangles themselves."""
    rng = np.random.default_rng(seed)
    floor = np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 3], [-4, 0, 4]], np.float64)
    centres = np.stack([rng.uniform(-1.5, 1.5, 60), rng.uniform(0.2, 2.9, 60),
                        rng.uniform(-1.5, 1.5, 60)], -1)
    sizes = np.exp(rng.uniform(np.log(1e-3), np.log(3.0), 60))[:, None, None]
    corners = centres[:, None] + sizes * rng.normal(size=(60, 3, 3))
    corners[:5, :, 1] = centres[:5, None, 1]  # flat, at the light's height range
    low = np.stack([rng.uniform(-2, 2, 30), rng.uniform(0.3, 0.7, 30),
                    rng.uniform(-2, 2, 30)], -1)
    hover = low[:, None] + rng.uniform(0.05, 0.3, (30, 1, 1)) * rng.normal(size=(30, 3, 3)) \
        * np.array([1.0, 0.1, 1.0])
    hover[..., 1] = np.maximum(hover[..., 1], 0.01)
    corners = np.concatenate([corners, hover])
    vertices = np.concatenate([floor, corners.reshape(-1, 3)])
    faces = np.concatenate([[[0, 2, 1], [0, 3, 2]], 4 + np.arange(270).reshape(90, 3)])
    xs = rng.uniform(-3, 3, (400, 2))
    on_floor = np.stack([xs[:, 0], np.zeros(400), xs[:, 1]], -1)
    # in the penumbrae of the hovering triangles: just outside the edges of their shadows
    shade = LIGHT + (hover - LIGHT) * (LIGHT[1] / (LIGHT[1] - hover[..., 1:2]))  # (30, 3, 3)
    edge = rng.integers(0, 3, 900)
    start, end = shade[np.arange(900) // 30, edge], shade[np.arange(900) // 30, (edge + 1) % 3]
    along = start + rng.uniform(0, 1, (900, 1)) * (end - start)
    out = along - shade[np.arange(900) // 30].mean(1)
    out -= np.sum(out * (end - start), -1, keepdims=True) * (end - start) / np.sum(
        (end - start) ** 2, -1, keepdims=True)
    near = along + rng.uniform(0, 0.06, (900, 1)) * out / np.linalg.norm(out, axis=-1,
                                                                         keepdims=True)
    near[:, 1] = 0.0
    bary = rng.dirichlet(np.ones(3), 200)
    on_tri = np.einsum("nk,nkc->nc", bary, corners[rng.integers(0, 90, 200)])
    points = np.concatenate([on_floor, near, on_tri])
    return points, np.ones(len(points), bool), vertices, faces.astype(np.int32)


#: every search test's inputs are padded to one shape (points, faces) and capacities, so
#: that the search compiles once a dtype for all of them
SHAPE = (3000, 320)
SEARCH_CAPS, SEARCH_SLOTS = (1 << 20, 1024, 1 << 20), 1 << 17


_search = jax.jit(search, static_argnums=(6, 7))


def _three_levels(*args):
    """`search` with the three binnings of a mesh above FEW_FACES faces (traced while
    FEW_FACES is 0: its own function, so that no trace of `_search` is reused)."""
    return search(*args)


_search_three = jax.jit(_three_levels, static_argnums=(6, 7))


def _runner(levels, monkeypatch):
    """The compiled search of `levels` binnings for SHAPE's faces (3: FEW_FACES patched to 0
    for this test)."""
    from diffphong import shadow_binning as sb

    if levels == 3:
        monkeypatch.setattr(sb, "FEW_FACES", 0)
    assert len(sb.soft_levels(SHAPE[1])) == levels
    return _search_three if levels == 3 else _search


def _search_against_formula(points, valid, vertices, faces, bias, width, dtype,
                            run=_search):
    """The pairs the formula keeps (coverage above 1e-4 in float64; in float32 above 1.2e-4,
    off the cut's rounding), (N, F), and those of them the search missed; the search, given
    the inputs padded to SHAPE (invalid copies of the first point, copies of the last
    triangle, whose pairs are not counted), must fit its capacities."""
    cast = lambda a: jnp.asarray(a, dtype)
    cover, take = _coverage(*(jnp.asarray(a) for a in (points, valid, LIGHT, vertices)),
                            jnp.asarray(faces), bias, width)
    (n, f), (size, count) = points.shape[:1] + faces.shape[:1], SHAPE
    assert n <= size and f <= count
    points = np.concatenate([points, np.repeat(points[:1], size - n, 0)])
    valid = np.concatenate([valid, np.zeros(size - n, bool)])
    faces = np.concatenate([faces, np.repeat(faces[-1:], count - f, 0)])
    pair_point, pair_face, total, _, needs = run(
        cast(points), cast(LIGHT), cast(vertices)[jnp.asarray(faces)], cast(bias), cast(width),
        jnp.asarray(valid), SEARCH_CAPS, SEARCH_SLOTS)
    total = int(total)
    assert total <= SEARCH_SLOTS and all(int(a) <= b for a, b in zip(needs, SEARCH_CAPS))
    pair_point, pair_face = np.asarray(pair_point)[:total], np.asarray(pair_face)[:total]
    real = (pair_point < n) & (pair_face < f)
    found = np.zeros(cover.shape, bool)
    found[pair_point[real], pair_face[real]] = True
    must = np.asarray(take) & (np.asarray(cover) > (1e-4 if dtype == "float64" else 1.2e-4))
    return must, must & ~found


# the float32 cases of two levels (the default dtype, whose rounding the slacks are for) run
# by default; the float64 ones and those of three levels (each a search compiled of its own,
# ~15 s cold; the fine sphere below takes three levels by default), in the slow step
SLOW = pytest.mark.slow


@pytest.mark.parametrize("seed, width, dtype, levels", [
    pytest.param(0, 1e-4, "float64", 2, marks=SLOW), (1, 1e-3, "float32", 2),
    (2, 1e-5, "float32", 2), pytest.param(3, 1e-4, "float32", 3, marks=SLOW)])
def test_search_keeps_every_pair_the_formula_keeps(x64, monkeypatch, seed, width, dtype,
                                                   levels):
    """The search's cheap pre-tests drop no pair of coverage above 1e-4 (float64 formula;
    in float32, none above 1.2e-4, off the cut's rounding), with the two binnings of the
    clutter's 320 faces and with the three of a larger mesh."""
    must, missed = _search_against_formula(*_clutter(seed), BIAS, width, dtype,
                                           _runner(levels, monkeypatch))
    assert must.sum() > 200  # the scene has shadows to find
    assert not np.any(missed), np.argwhere(missed)[:5]


def test_host_count_of_the_soft_binnings_equals_the_search():
    """The host's count of the soft search's binnings (NumPy, float64: `host_needs`), which
    sizes a first soft render's capacities, is the search's own (float32): the first level's
    pairs, the wide triangles (each level's times its share's divisor) and the nearer
    levels' pairs, on the clutter's 320 faces (padded as the search's are)."""
    from diffphong import shadow_binning as sb

    points, valid, vertices, faces = _clutter(1)
    faces = np.concatenate([faces, np.repeat(faces[-1:], SHAPE[1] - len(faces), 0)])
    points = np.concatenate([points, np.repeat(points[:1], SHAPE[0] - len(points), 0)])
    valid = np.concatenate([valid, np.zeros(SHAPE[0] - len(valid), bool)])
    scene = type("Scene", (), {"raster": type("R", (), {"mode": "soft"}),
                               "shadows": type("S", (), {"width": 1e-3}),
                               "lights": [type("L", (), {"position": LIGHT})]})
    host = sb.host_needs(scene, vertices, faces)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    needs = _search(f32(points), f32(LIGHT), f32(vertices)[jnp.asarray(faces)], f32(BIAS),
                    f32(1e-3), jnp.asarray(valid), SEARCH_CAPS, SEARCH_SLOTS)[4]
    assert host[0] > 0 and host[2] > 0
    assert host == tuple(int(n) for n in needs)


def test_float32_fine_sphere_does_not_shadow_its_lit_cap():
    """A 20,480-face sphere 4 units from the light: in float32, the lit points away from
    the terminator (N.L > 0.1, where no face of a convex mesh can cover them) keep
    visibility 1. Each face's distance to its plane from the light was once computed as
    a . (b x c) of corners 4 units out, whose cancellation left whole faces darkened."""
    from data_synth.meshes import icosphere

    vertices, faces = icosphere(5)
    vertices = np.asarray(vertices, np.float64)
    tri = vertices[faces]
    light = np.array([2.0, 2.0, 3.0])
    rng = np.random.default_rng(0)
    bary = rng.dirichlet(np.ones(3), len(faces))
    points = np.einsum("fk,fkc->fc", bary, tri)
    normals = points / np.linalg.norm(points, axis=-1, keepdims=True)
    to_light = light - points
    facing = np.sum(normals * to_light, -1) / np.linalg.norm(to_light, axis=-1)
    lit = facing > 0.1
    assert lit.sum() > 4000
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    vis, needs = jax.jit(lambda p, l, v: soft_visibility(
        p, jnp.asarray(lit), l, v, jnp.asarray(faces, jnp.int32), f32(2.3e-4), f32(1e-4),
        (1 << 21, 1 << 14, 0), 1 << 20))(f32(points), f32(light), f32(vertices))
    assert int(needs[0]) <= 1 << 21 and int(needs[1]) <= 1 << 14 and int(needs[2]) <= 1 << 20 \
        and int(needs[3]) <= 1 << 21
    np.testing.assert_array_equal(np.asarray(vis)[lit], 1.0)


def _terminator(subdivisions, seed):
    """A coarse sphere's terminator, where a receiver shadows itself: points on the faces
    that barely face the light (0 <= N.L < 0.08), many of them a few biases from an edge,
    whose neighbours across it are seen from the point at the angles where their coverage
    falls through 1e-4 (the plane pre-test's cone and its distance past the bias)."""
    from data_synth.meshes import icosphere

    vertices, faces = icosphere(subdivisions)
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int32)
    tri = vertices[faces]
    centre = tri.mean(1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    to_light = LIGHT - centre
    facing = np.sum(normal * to_light, -1) / np.linalg.norm(to_light, axis=-1)
    rim = np.flatnonzero((facing >= 0) & (facing < 0.08))
    rng = np.random.default_rng(seed)
    which = rim[rng.integers(0, len(rim), 3000)]
    bary = rng.dirichlet(np.ones(3), 3000)
    # half of them within 1e-4 to 1e-1 of an edge, in barycentric units
    near_edge = np.arange(3000) < 1500
    k = rng.integers(0, 3, 3000)
    small = 10.0 ** rng.uniform(-4, -1, 3000)
    bary[near_edge, k[near_edge]] = small[near_edge]
    bary /= bary.sum(1, keepdims=True)
    points = np.einsum("nk,nkc->nc", bary, tri[which])
    return points, np.ones(len(points), bool), vertices, faces


@pytest.mark.parametrize("subdivisions, seed, width, dtype, levels", [
    pytest.param(2, 0, 1e-4, "float64", 2, marks=SLOW), (2, 1, 1e-3, "float32", 2),
    pytest.param(2, 2, 1e-4, "float32", 3, marks=SLOW)])
def test_search_keeps_the_terminators_pairs(x64, monkeypatch, subdivisions, seed, width,
                                            dtype, levels):
    """At a coarse sphere's terminator, the search keeps every pair of coverage above 1e-4
    that the formula keeps: the receiver's neighbours, whose planes pass next to the point,
    are the pairs that the plane pre-test decides (float32: above 1.2e-4, as above), with
    two binnings and with three, whose last holds the neighbours."""
    bias = 1e-4 * 2 * np.sqrt(3)  # the default rule: 1e-4 of the bounding box's diagonal
    must, missed = _search_against_formula(*_terminator(subdivisions, seed), bias, width,
                                           dtype, _runner(levels, monkeypatch))
    assert must.sum() > 300, must.sum()  # the terminator shadows itself
    assert not np.any(missed), np.argwhere(missed)[:5]


def _edge_on(seed, width):
    """Points on a floor, each with a sliver in a plane that passes within half a bias of
    it at an angle gamma to its direction to the light, up to 1.3 times the angle where the
    coverage falls through 1e-4 (seen from the point, the sliver lies at gamma from the
    light): the plane pre-test's cone decides these pairs by its half-angle and its sides."""
    rng = np.random.default_rng(seed)
    n = 300
    floor = np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 3], [-4, 0, 4]], np.float64)
    points = np.stack([rng.uniform(-2, 2, n), np.zeros(n), rng.uniform(-2, 2, n)], -1)
    u = LIGHT - points
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    side = np.cross(u, rng.normal(size=(n, 3)))
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    across = np.cross(u, side)
    alpha = np.arctan(np.sqrt(width * np.log(1e4 - 1)))
    gamma = rng.uniform(0, 1.3, (n, 1)) * alpha
    along = np.cos(gamma) * u + np.sin(gamma) * side
    normal = np.cross(along, across)
    base = points + rng.uniform(-0.5, 0.5, (n, 1)) * BIAS * normal
    r0, r1 = rng.uniform(0.02, 0.3, (n, 1)), rng.uniform(0.3, 0.8, (n, 1))
    half = rng.uniform(0.01, 0.05, (n, 1))
    corners = np.stack([base + r0 * along, base + r1 * along - half * across,
                        base + r1 * along + half * across], 1)
    vertices = np.concatenate([floor, corners.reshape(-1, 3)])
    faces = np.concatenate([[[0, 2, 1], [0, 3, 2]], 4 + np.arange(3 * n).reshape(n, 3)])
    return points, np.ones(n, bool), vertices, faces.astype(np.int32)


@pytest.mark.parametrize("seed, width, dtype", [pytest.param(0, 1e-4, "float64", marks=SLOW),
                                                (2, 1e-3, "float32")])
def test_search_keeps_the_edge_on_pairs(x64, seed, width, dtype):
    """Slivers seen nearly edge-on from the points they shade, at angles on both sides of
    the coverage's cut: the search keeps every pair the formula keeps."""
    points, valid, vertices, faces = _edge_on(seed, width)
    must, missed = _search_against_formula(points, valid, vertices, faces, BIAS, width, dtype)
    own = must[np.arange(len(points)), 2 + np.arange(len(points))]
    assert own.sum() > 100, own.sum()  # most slivers shade their own point
    assert not np.any(missed), np.argwhere(missed)[:5]


@pytest.mark.parametrize("xp", ["numpy", "jax"])
def test_light_frame_turns_the_mean_direction_onto_an_axis(xp):
    """By hand: triangles whose centroids lie along m = (2, -1, -2) / 3 from the light, at
    distances 1 to 3, and one of no area toward +x (left out): the soft search's cube map
    (`light_frame`) is a rotation (orthonormal, determinant 1) that turns m onto -z, the
    axis nearer to it; triangles in opposite pairs around the light have no mean direction,
    and keep the world's axes. NumPy in float64, JAX in float32."""
    from diffphong import shadow_binning as sb

    m = np.array([2.0, -1.0, -2.0]) / 3.0
    offsets = np.array([[0.1, 0.0, 0.05], [-0.05, 0.1, 0.0], [-0.05, -0.1, -0.05]])
    tri = np.stack([s * m + offsets for s in (1.0, 2.0, 3.0)] + [np.full((3, 3), [1.0, 0, 0])])
    lib, tol = (np, 1e-12) if xp == "numpy" else (jnp, 1e-6)
    cast = (lambda a: a) if xp == "numpy" else (lambda a: jnp.asarray(a, jnp.float32))
    frame = np.asarray(sb.light_frame(cast(tri), lib), np.float64)
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=tol)
    assert abs(np.linalg.det(frame) - 1.0) < tol
    np.testing.assert_allclose(frame @ m, [0.0, 0.0, -1.0], atol=tol)
    np.testing.assert_allclose(np.asarray(sb.in_frame(cast(m), cast(frame))), frame @ m,
                               atol=tol)
    around = np.concatenate([tri[:3], -tri[:3]])
    np.testing.assert_array_equal(np.asarray(sb.light_frame(cast(around), lib)), np.eye(3))
