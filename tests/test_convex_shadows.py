"""Convex closed meshes and the hard shadow rays that skip their own triangles
(diffphong/closed_meshes.py `is_convex`, `with_closed`, `convex_ranges`; diffphong/shadows.py
`own_skip`, `hard_occluded(..., point_faces=, convex_ranges=)`).

A point on a triangle of a convex closed object, where that triangle clearly faces the light,
tests none of its own object's triangles: the segment from it to the light meets that surface
nowhere else. What is checked:

- `is_convex` by hand: convex solids (coplanar triangle pairs, inward winding, padding and
  unused vertices too, and float32 vertices, whose rounding tilts coplanar triangles, and
  folds shallower than CONVEX_TOLERANCE of the size) are; open, dented (by 1e-4 of the size
  past flat), handled, disjoint or vertex-glued meshes and non-finite vertices are not;
- `with_closed` marks the scene's convex objects (closed ones only, concrete vertices only:
  not under a trace), forces the masks where given, leaves soft scenes and scenes without
  shadows alone, and checks writable vertex arrays again each time;
- `hard_occluded` with the skip against the float64 brute force of tests/reference.py over
  every triangle, for points on five convex objects (a ball, a cube, two small icospheres,
  a tetrahedron), a closed torus (never skips) and an open floor, and points off them, for
  lights outside, between the objects, just off the ball's surface, grazing it, in a face's
  plane and inside it; only the CONVEX_SLOTS = 4 largest convex objects skip (the
  tetrahedron does not); `own_skip`'s counts against the tiles' pair lists (it skips exactly
  the own object's run, which holds the point's own triangle on the lit side, and nothing on
  the dark side, on the torus, on the floor, off the surfaces or for points not tested);
- rendered hard phong images with the skip against tests/reference.render_hard (in the slow
  step, as are phong and flat, each against the same render with the convex mask forced off).
"""

import importlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong
from diffphong import closed_meshes, shadows
from reference import _shadow_hits, render_hard
from scenes import (assert_matches_reference, grid_plane, icosphere, material,
                    perspective_camera, rotation, scene_dict, torus, transformed, write_scene)

render_module = importlib.import_module("diffphong.render")


# ----------------------------------------------------------------------------- meshes


def _cube(half=1.0, center=(0.0, 0.0, 0.0)):
    """A closed cube, outward faces: 8 vertices, 12 triangles (two coplanar ones a side)."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return half * corners + np.asarray(center, float), faces


def _cube_with_fan(push=0.0):
    """The unit cube (half 1) with its x = +1 side cut into 4 triangles around a centre
    vertex (1 + push, 0, 0): flat at push 0, a flat pyramid outward (> 0), a dent (< 0)."""
    v, f = _cube()
    keep = [t for t in f.tolist() if not all(v[i][0] == 1.0 for i in t)]
    assert len(keep) == 10
    # around the x = +1 quad (4, 6, 7, 5), counter-clockwise seen from outside
    fan = [(4, 6, 8), (6, 7, 8), (7, 5, 8), (5, 4, 8)]
    return np.concatenate([v, [[1.0 + push, 0.0, 0.0]]]), np.array(keep + fan)


def _octahedron():
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    faces = []
    for a in (0, 1):
        for b in (2, 3):
            for c in (4, 5):
                t = [a, b, c]
                n = np.cross(v[b] - v[a], v[c] - v[a])
                faces.append(t if n @ v[t].mean(0) > 0 else t[::-1])
    return v, np.array(faces)


def _tetrahedron(center=(0.0, 0.0, 0.0), scale=1.0):
    v = scale * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) + center
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (np.einsum("fi,fi->f", n, v[f].mean(1) - center) > 0).all()
    return v, f


def _dented_icosphere(depth):
    """icosphere(2) with vertex 0 (one of the icosahedron's, 5 neighbours, which lie in one
    plane by symmetry) moved along its axis to `depth` (radii) above that plane: negative
    is a dent below it."""
    v, f = icosphere(2)
    ring = np.unique(f[np.any(f == 0, 1)])
    ring = ring[ring != 0]
    axis = v[0]
    heights = v[ring] @ axis
    assert len(ring) == 5 and np.ptp(heights) < 1e-12 and 0.96 < heights[0] < 0.97
    v = v.copy()
    v[0] = axis * (heights[0] + depth)
    return v, f


def _two_cubes_at_vertices(shared):
    """Two unit cubes side by side (the second shifted by 2 along x), whose touching sides'
    corners `shared` ((first's vertex, second's vertex) pairs) are one vertex each."""
    v, f = _cube()
    second = f + 8
    for a, b in shared:
        second = np.where(second == b + 8, a, second)
    return np.concatenate([v, v + [2.0, 0.0, 0.0]]), np.concatenate([f, second])


def _with_padding(mesh):
    """The mesh with 5 degenerate (0, 0, 0) faces and 4 unused vertices (copies of the last
    and a far one), as `sizes.pad_mesh` pads."""
    v, f = mesh
    return (np.concatenate([v, np.repeat(v[-1:], 3, 0), [[9.0, -7.0, 5.0]]]),
            np.concatenate([f, np.zeros((5, 3), int)]))


def _reversed(mesh):
    return mesh[0], mesh[1][:, ::-1]


CONVEX = {
    "icosphere-2": lambda: icosphere(2),
    "icosphere-1-inward": lambda: _reversed(icosphere(1)),
    "cube": lambda: _cube(),
    "cube-inward": lambda: _reversed(_cube()),
    "cube-padded": lambda: _with_padding(_cube()),
    "cube-rotated-off-centre": lambda: transformed(_cube(0.3), rotation([1, 2, 3], 37),
                                                   (10.123, -7.0, 3.0)),
    "octahedron": lambda: _octahedron(),
    "octahedron-inward-padded": lambda: _with_padding(_reversed(_octahedron())),
    "tetrahedron": lambda: _tetrahedron(),
    # a side cut into a fan around its centre: four coplanar triangles, angle sum 2 pi there
    "cube-flat-fan": lambda: _cube_with_fan(0.0),
    "cube-fan-pushed-out-1e-6": lambda: _cube_with_fan(1e-6),
    # folds shallower than CONVEX_TOLERANCE of the size count as flat
    "cube-fan-dented-1e-7": lambda: _cube_with_fan(-1e-7),
    "icosphere-with-a-1e-7-dent": lambda: _dented_icosphere(-1e-7),
    # a vertex pushed in radially by 1e-6 of the radius stays far above its neighbours'
    # plane (0.962 of the radius): still convex
    "icosphere-vertex-in-by-1e-6": lambda: (lambda v, f: (np.where(
        np.arange(len(v))[:, None] == 0, v * (1 - 1e-6), v), f))(*icosphere(2)),
    "icosphere-vertex-1e-6-above-its-neighbours": lambda: _dented_icosphere(1e-6),
}

NOT_CONVEX = {
    "cube-minus-a-side": lambda: (_cube()[0], _cube()[1][2:]),
    "icosphere-with-a-dent": lambda: _dented_icosphere(-0.2),
    "icosphere-with-a-1e-4-dent": lambda: _dented_icosphere(-1e-4),
    "cube-fan-dented-1e-4": lambda: _cube_with_fan(-1e-4),
    "torus": lambda: torus(),
    "two-disjoint-cubes": lambda: (np.concatenate([_cube()[0], _cube()[0] + [3.0, 0.0, 0.0]]),
                                   np.concatenate([_cube()[1], _cube()[1] + 8])),
    # the first's corner 5 = (1, -1, 1) is the second's 1 = (-1, -1, 1) + (2, 0, 0)
    "cubes-glued-at-a-vertex": lambda: _two_cubes_at_vertices([(5, 1)]),
    # the first's x = +1 corners 5 = (1, -1, 1), 6 = (1, 1, -1), no edge between them in
    # either cube (both sides are cut along the other diagonal): Euler characteristic 2
    "cubes-glued-at-two-vertices": lambda: _two_cubes_at_vertices([(5, 1), (6, 2)]),
    # the second's corner 3 = (-1, -1, 1) + (2, 2, 0) is the first's 0 = (1, 1, 1)
    "tetrahedra-glued-at-a-vertex": lambda: (lambda a, b: (
        np.concatenate([a[0], b[0][:3]]),
        np.concatenate([a[1], np.where(b[1] == 3, 0, b[1] + 4)])))(
            _tetrahedron(), _tetrahedron((2.0, 2.0, 0.0))),
    "flat-tetrahedron": lambda: (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float),
                                 np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])),
    "cube-with-a-nan-vertex": lambda: (np.where(np.arange(8)[:, None] == 3, np.nan,
                                                _cube()[0]), _cube()[1]),
    "cube-with-an-infinite-vertex": lambda: (np.where(np.arange(8)[:, None] == 3, np.inf,
                                                      _cube()[0]), _cube()[1]),
    "only-padding": lambda: (_cube()[0], np.zeros((12, 3), int)),
}


@pytest.mark.parametrize("case", CONVEX)
def test_convex_meshes(case):
    vertices, faces = CONVEX[case]()
    assert closed_meshes.is_closed(faces)
    assert closed_meshes.is_convex(vertices, faces)
    # float32 tilts a turned box's coplanar triangles apart, by less than the tolerance
    assert closed_meshes.is_convex(vertices.astype(np.float32), faces.astype(np.int32))


@pytest.mark.parametrize("case", NOT_CONVEX)
def test_not_convex_meshes(case):
    vertices, faces = NOT_CONVEX[case]()
    if case == "cubes-glued-at-two-vertices":
        # closed, and of a sphere's Euler characteristic: two pieces through edges only
        assert closed_meshes.is_closed(faces)
        used = np.unique(faces)
        assert used.size - len(faces) * 3 // 2 + len(faces) == 2
    if case in ("icosphere-with-a-1e-4-dent", "cube-fan-dented-1e-4", "torus"):
        assert closed_meshes.is_closed(faces)
    assert not closed_meshes.is_convex(vertices, faces)


# ----------------------------------------------------------------------------- with_closed


def _ball_torus_floor(tmp_path, **changes):
    """A hard-mode scene with shadows: a convex ball (object 0), a closed torus (1), an open
    floor (2)."""
    changes = {"shadows": {}, **changes}
    scene = scene_dict([("ball.obj", material()), ("torus.obj", material(diffuse=0.5)),
                        ("floor.obj", material(diffuse=0.4, specular=0.1))],
                       width=24, height=20, **changes)
    meshes = {"ball.obj": icosphere(1, 0.4, (-0.5, 0.0, 0.0)),
              "torus.obj": transformed(torus(0.4, 0.12, 10, 6), rotation([1, 0, 0], 60),
                                       (0.6, 0.0, 0.0)),
              "floor.obj": transformed(grid_plane(3.0, 2), rotation([1, 0, 0], -90),
                                       (0.0, -0.6, 0.0))}
    return diffphong.load_scene(write_scene(tmp_path, scene, meshes))


def test_with_closed_marks_the_convex_objects(tmp_path):
    scene = _ball_torus_floor(tmp_path)
    assert (scene.shadows.closed, scene.shadows.convex) == (0, 0)
    marked = shadows.with_closed(scene)
    assert (marked.shadows.closed, marked.shadows.convex) == (0b011, 0b001)
    ball, tor = (o.mesh.num_faces for o in scene.objects[:2])
    assert (ball, tor) == (80, 120)
    assert shadows.closed_ranges(marked) == ((0, 80), (80, 200))
    assert shadows.convex_ranges(marked) == ((0, 80),)
    assert shadows.with_closed(marked) is marked  # nothing to change
    # padded as `render` pads (degenerate faces, copies of the last vertex): the same marks
    padded = shadows.with_closed(render_module.canonicalize(render_module.pad_scene(scene)))
    assert padded.objects[0].mesh.vertices.shape[0] > 42  # copies of the last vertex
    assert padded.objects[2].mesh.num_faces > 8  # (0, 0, 0) faces
    assert (padded.shadows.closed, padded.shadows.convex) == (0b011, 0b001)
    # forced: convex defaults to the scene's, and only closed meshes are marked convex
    off = shadows.with_closed(marked, 0b011, 0)
    assert (off.shadows.closed, off.shadows.convex) == (0b011, 0)
    assert shadows.convex_ranges(off) == ()
    kept = shadows.with_closed(marked, 0b011)
    assert (kept.shadows.closed, kept.shadows.convex) == (0b011, 0b001)
    forced = shadows.with_closed(marked, 0b010, 0b111)
    assert (forced.shadows.closed, forced.shadows.convex) == (0b010, 0b010)
    # soft mode, and no shadows: as they are
    soft = _ball_torus_floor(tmp_path / "soft", raster={"mode": "soft"})
    assert soft.raster.mode == "soft" and soft.shadows is not None
    assert shadows.with_closed(soft) is soft
    assert shadows.with_closed(soft, 0b011, 0b001) is soft
    none = _ball_torus_floor(tmp_path / "none", shadows=None)
    assert none.shadows is None and shadows.with_closed(none) is none


def test_capacities_are_shared_whether_a_mesh_is_known_convex_or_not(tmp_path):
    """The shadow binning bins the same pairs whichever meshes are convex, so a scene whose
    vertices are traced (no convex mesh known) finds the capacities a concrete render of it
    sized (or a fit's reserved ones): one `capacity_key` for both marks."""
    padded = shadows.with_closed(render_module.canonicalize(render_module.pad_scene(
        _ball_torus_floor(tmp_path))))
    assert padded.shadows.convex == 0b001
    off = shadows.with_closed(padded, padded.shadows.closed, 0)
    assert render_module.capacity_key(padded) == render_module.capacity_key(off)
    # the closed mask still tells structures apart (its far sides are not binned)
    plain = shadows.with_closed(padded, 0)
    assert render_module.capacity_key(plain) != render_module.capacity_key(off)


def test_with_closed_under_a_trace_of_the_vertices_marks_no_convex_object(tmp_path):
    """Traced vertices (faces concrete): closed meshes are still known, convex ones not,
    even where the scene came in marked."""
    marked = shadows.with_closed(_ball_torus_floor(tmp_path))
    assert marked.shadows.convex == 0b001
    seen = []

    @jax.jit
    def traced(vertices):
        scene = eqx.tree_at(lambda s: [o.mesh.vertices for o in s.objects], marked,
                            list(vertices))
        out = shadows.with_closed(scene)
        seen.append((out.shadows.closed, out.shadows.convex))
        return sum(jnp.sum(v) for v in vertices)

    traced([o.mesh.vertices for o in marked.objects])
    assert seen == [(0b011, 0)]
    # only the torus's traced: the ball (concrete) stays convex
    seen.clear()
    jax.jit(lambda v: (seen.append(tuple(
        (lambda s: (s.shadows.closed, s.shadows.convex))(shadows.with_closed(
            eqx.tree_at(lambda s: s.objects[1].mesh.vertices, marked, v))))),
        jnp.sum(v))[1])(marked.objects[1].mesh.vertices)
    assert seen == [(0b011, 0b001)]


def test_with_closed_checks_writable_vertices_again(tmp_path):
    """A writable NumPy vertex array may change between renders: no stale convex mark."""
    scene = _ball_torus_floor(tmp_path)
    vertices = np.array(scene.objects[0].mesh.vertices, np.float32)
    assert vertices.flags.writeable
    scene = eqx.tree_at(lambda s: s.objects[0].mesh.vertices, scene, vertices)
    assert shadows.with_closed(scene).shadows.convex == 0b001
    centre = vertices.mean(0)
    vertices[0] = centre + 0.2 * (vertices[0] - centre)  # a deep dent, in place
    marked = shadows.with_closed(scene)
    assert (marked.shadows.closed, marked.shadows.convex) == (0b011, 0)


# ----------------------------------------------------------------------------- the skip


def _floor(y=-0.7, size=5.0, cells=2):
    return transformed(grid_plane(size, cells), rotation([1, 0, 0], -90), (0.0, y, 0.0))


def _parts_scene(parts):
    """The parts' vertices and faces concatenated: (vertices (V, 3) float64, faces (F, 3)
    int32, each part's (start, end) face range)."""
    vertices, faces, ranges, at, offset = [], [], [], 0, 0
    for v, f in parts:
        vertices.append(np.asarray(v, float))
        faces.append(np.asarray(f) + offset)
        ranges.append((at, at + len(f)))
        at, offset = at + len(f), offset + len(v)
    return np.concatenate(vertices), np.concatenate(faces).astype(np.int32), ranges


BALL_RADIUS = 0.5


def _skip_scene():
    """(vertices, faces, {name: (start, end)}): a convex cube (faces 0-11) right of a convex
    ball at the origin, a closed torus (not convex) left of it, two small convex icospheres
    (above the ball and in front of it), a small convex tetrahedron behind it, an open floor
    below. Five convex objects: the four largest skip (the ball's, the icospheres', the
    cube's: not in the mesh's order, one of them from face 0), the tetrahedron's do not."""
    named = {"cube": _cube(0.3, (1.1, 0.2, 0.1)),
             "ball": icosphere(2, BALL_RADIUS),
             "torus": transformed(torus(0.5, 0.15, 12, 6), rotation([1, 0, 0], 70),
                                  (-1.2, 0.2, 0.0)),
             "above": icosphere(0, 0.2, (0.1, 0.95, 0.05)),
             "tetrahedron": _tetrahedron((0.0, 0.2, -1.0), 0.2),
             "front": icosphere(0, 0.2, (0.3, 0.1, 0.95)),
             "floor": _floor()}
    convex = {n: closed_meshes.is_convex(*m) for n, m in named.items()}
    assert [n for n, c in convex.items() if c] == ["cube", "ball", "above", "tetrahedron",
                                                    "front"]
    assert closed_meshes.is_closed(named["torus"][1])
    vertices, faces, ranges = _parts_scene(named.values())
    return vertices, faces, dict(zip(named, ranges))


def _ranges(ranges, *names):
    return tuple(ranges[n] for n in names)


CLOSED = ("cube", "ball", "torus", "above", "tetrahedron", "front")
CONVEX_OBJECTS = ("cube", "ball", "above", "tetrahedron", "front")
SKIPPING = ("ball", "above", "front", "cube")  # the 4 largest, largest first (ties in order)


def _outward_facing(tri, light):
    """Float64, per triangle: N . (light - corner) / (|N| |light - corner|), N outward (the
    test's meshes are outward-wound)."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    to = light - tri[:, 0]
    return np.einsum("fi,fi->f", n, to) / (np.linalg.norm(n, axis=-1)
                                           * np.linalg.norm(to, axis=-1))


def _lights(vertices, faces, ranges):
    """Name -> light position for the skip tests."""
    tri = vertices[faces]
    f0 = ranges["ball"][0] + 5  # a face of the ball
    centre = tri[f0].mean(0)
    n = np.cross(tri[f0, 1] - tri[f0, 0], tri[f0, 2] - tri[f0, 0])
    n /= np.linalg.norm(n)
    tangent = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    tangent /= np.linalg.norm(tangent)
    return {
        # the icosphere above shades the ball's top
        "above-outside": np.array([0.8, 2.6, 1.2]),
        # the cube shades the ball's right side, the ball the torus's right side
        "right-of-the-cube": np.array([2.6, 0.35, 0.25]),
        # the torus shades the ball's left side, the ball the cube's left side
        "left-of-the-torus": np.array([-2.6, 0.3, 0.05]),
        "between-ball-and-cube": np.array([0.62, 0.25, 0.15]),
        # the front icosphere and the ball, the tetrahedron and the ball shade each other
        "in-front": np.array([0.4, 0.2, 2.5]),
        "behind": np.array([-0.1, 0.25, -2.5]),
        "just-off-the-ball": centre + 1e-3 * BALL_RADIUS * n,
        # along the face's plane, a little in front of it: its points' rays graze the
        # neighbours
        "grazing": centre + 2.0 * BALL_RADIUS * tangent + 2e-3 * BALL_RADIUS * n,
        # in the face's plane: it faces the light by no margin (not skipped)
        "in-a-face-plane": centre + 2.0 * BALL_RADIUS * tangent,
        "inside-the-ball": np.array([0.05, 0.1, -0.02]),
    }


def _skip_points(vertices, faces, ranges, rng, n_on=1500, n_off=500):
    """Points on the surfaces (random barycentric points of random faces, their face as
    point_faces), and off them (point_faces: floor faces, or -1)."""
    tri = vertices[faces]
    on_faces = rng.integers(0, len(faces), n_on)
    w = rng.dirichlet(np.ones(3), n_on)
    on = np.einsum("nk,nki->ni", w, tri[on_faces])
    off = rng.uniform([-2.0, -0.65, -1.3], [2.0, 1.5, 1.3], (n_off, 3))
    off_faces = np.where(rng.uniform(size=n_off) < 0.5,
                         rng.integers(*ranges["floor"], n_off), -1)
    return (np.concatenate([on, off]), np.concatenate([on_faces, off_faces]).astype(np.int32))


def _on(point_faces, *groups):
    return np.any([(point_faces >= a) & (point_faces < b) for a, b in groups], 0)


BIAS = 1e-4
CAPS = (1 << 19, 1 << 10)


def test_skipping_the_own_convex_object_keeps_every_shadow(monkeypatch):
    """`hard_occluded` with each point's face (convex ranges: five objects) against every
    triangle in float64 (tests/reference.py), for points on every surface and off them;
    points not tested (valid False, some on faces the skip would use) are lit. At most 3
    points a light may differ (rays within rounding of an edge). The skip runs for the 4
    largest convex objects (`own_skip`'s groups, seen as it is called)."""
    vertices, faces, ranges = _skip_scene()
    tri = vertices[faces]
    closed, convex = _ranges(ranges, *CLOSED), _ranges(ranges, *CONVEX_OBJECTS)
    rng = np.random.default_rng(11)
    points, point_faces = _skip_points(vertices, faces, ranges, rng)
    valid = rng.uniform(size=len(points)) > 0.1
    seen, real = [], shadows.own_skip

    def spy(bins, tile, counts, pf, front, groups):
        seen.append(groups)
        return real(bins, tile, counts, pf, front, groups)

    monkeypatch.setattr(shadows, "own_skip", spy)
    # the loop's points ordered by blocks, as those of an image of 50 x 40
    occluded = jax.jit(lambda p, ok, light, pf: shadows.hard_occluded(
        p, ok, light, jnp.asarray(vertices, jnp.float32), jnp.asarray(faces),
        jnp.float32(BIAS), CAPS, closed, shadows.image_blocks((50, 40)), pf, convex))
    skipping = _on(point_faces, *_ranges(ranges, *SKIPPING))
    shaded_by_others = 0
    for name, light in _lights(vertices, faces, ranges).items():
        hit, (pairs, wide) = occluded(jnp.asarray(points, jnp.float32), jnp.asarray(valid),
                                      jnp.asarray(light, jnp.float32), jnp.asarray(point_faces))
        hit = np.asarray(hit)
        assert pairs <= CAPS[0] and wide <= CAPS[1], name
        to_light = light - points
        d = np.linalg.norm(to_light, axis=-1)
        reference = _shadow_hits(points, to_light / d[:, None], np.full(len(d), BIAS),
                                 d - BIAS, tri).any(1)
        tested = valid & (d > 2 * BIAS)
        assert not hit[~tested].any(), name
        if name == "in-a-face-plane":  # that face's rays lie in its plane: rounding decides
            tested &= point_faces != ranges["ball"][0] + 5
        assert 0.05 < reference[tested].mean() < 0.97, name
        wrong = np.flatnonzero(hit[tested] != reference[tested])
        assert len(wrong) <= 3, (name, wrong)
        # the points that skip (on a convex object's face clearly facing the light) and are
        # shaded by another object: a skip of the wrong run would lose their shadows
        lit_side = _outward_facing(tri, light)[np.maximum(point_faces, 0)] > 1e-3
        shaded_by_others += np.sum(tested & skipping & lit_side & reference)
    assert seen == [_ranges(ranges, *SKIPPING)]  # one trace
    assert shaded_by_others > 100


def _own_skip_fn(vertices, faces, closed, groups):
    """Jitted: what `hard_occluded` computes of the skip for the convex objects `groups`
    (its setup, `own_skip`), and the tiles' pair lists."""
    tri = jnp.asarray(vertices[faces], jnp.float32)

    @jax.jit
    def fn(points, valid, light, point_faces):
        keep, front = shadows.shadow_faces(tri, light, closed, front=True)
        bins, _, _, first, _, valid, counts, tile, _ = shadows.points_setup(
            points, valid, light, tri, jnp.float32(BIAS), jnp.zeros((), jnp.float32), CAPS,
            False, keep=keep, groups=groups)
        split, skip = shadows.own_skip(bins, tile, counts, point_faces, front, groups)
        big = jnp.where(bins.big_used, bins.big_face, -1)
        return (bins.face, bins.start, bins.count, tile, first, counts, split, skip, valid,
                big, bins.needed)
    return fn


def _check_runs(fn, points, point_faces, light, owners, tri):
    """`own_skip` against each point's run of pairs: where its face is one of `owners`'
    ((start, end) of a skipping convex object) and clearly faces the light, it skips exactly
    that object's triangles in the run (sorted in the mesh's order: one stretch, after the
    split of the others before it), at least its own triangle (unless a big one); nothing
    elsewhere, nor for the points not tested (one in 10, valid False: no count to take a
    skip from). Returns (skip, facing, valid, whether the point's face is a big one)."""
    n, num_faces = len(points), len(tri)
    given = np.arange(n) % 10 != 3
    face, start, count, tile, first, counts, split, skip, valid, big, needed = (
        np.asarray(a) for a in fn(jnp.asarray(points, jnp.float32), jnp.asarray(given),
                                  jnp.asarray(light, jnp.float32), jnp.asarray(point_faces)))
    assert needed <= CAPS[0]
    assert not (valid & ~given).any() and not skip[~valid].any() and (counts >= skip).all()
    assert (first == start[tile]).all() and (counts == np.where(valid, count[tile], 0)).all()
    # every tile's run in the mesh's order
    pair_tile = np.repeat(np.arange(len(count)), count)
    pairs = len(pair_tile)
    same = pair_tile[1:] == pair_tile[:-1]
    assert (np.diff(face[:pairs])[same] > 0).all()
    keys = pair_tile * num_faces + face[:pairs]  # (tile, face) pairs: unique
    facing = _outward_facing(tri, light)[np.maximum(point_faces, 0)]
    expected_skip, expected_split = np.zeros(n, int), counts.copy()
    decided = np.ones(n, bool)
    for lo, hi in owners:
        own = valid & (point_faces >= lo) & (point_faces < hi)
        decided &= ~(own & (np.abs(facing) < 1e-3))  # within rounding of the light's plane
        use = own & (facing >= 1e-3)
        inside = np.concatenate([[0], np.cumsum((face[:pairs] >= lo) & (face[:pairs] < hi))])
        below = np.concatenate([[0], np.cumsum(face[:pairs] < lo)])
        expected_skip[use] = (inside[first + counts] - inside[first])[use]
        expected_split[use] = (below[first + counts] - below[first])[use]
        # its own triangle is in its tile's run
        mine = use & ~np.isin(point_faces, big)
        assert np.isin(tile[mine] * num_faces + point_faces[mine], keys).all()
    assert (skip[decided] == expected_skip[decided]).all()
    skipping = decided & (expected_skip > 0)
    assert (split[skipping] == expected_split[skipping]).all()
    return skip, facing, valid, np.isin(point_faces, big)


@pytest.mark.slow  # ~8 s cold; the brute-force test above is the default run's
def test_own_skip_skips_the_own_convex_objects_run_only():
    """`own_skip` (with `hard_occluded`'s groups: the 4 largest convex objects) against the
    tiles' pair lists, and by hand: the lit faces of the ball and of the other skipping
    objects skip at least their own triangle, the dark ones, the torus, the floor, points off
    the surfaces (-1) and the fifth convex object (the tetrahedron) nothing; a light inside
    the ball: none of its points skips."""
    vertices, faces, ranges = _skip_scene()
    tri = vertices[faces]
    groups = _ranges(ranges, *SKIPPING)
    assert closed_meshes.largest(_ranges(ranges, *CONVEX_OBJECTS), shadows.CONVEX_SLOTS) \
        == groups
    fn = _own_skip_fn(vertices, faces, _ranges(ranges, *CLOSED), groups)
    points, point_faces = _skip_points(vertices, faces, ranges, np.random.default_rng(5),
                                       n_on=1600, n_off=200)
    lights = _lights(vertices, faces, ranges)
    lit_others = 0
    for name in ("above-outside", "right-of-the-cube", "behind", "between-ball-and-cube",
                 "inside-the-ball"):
        skip, facing, valid, big = _check_runs(fn, points, point_faces, lights[name], groups,
                                               tri)
        on = lambda *names: valid & _on(point_faces, *_ranges(ranges, *names))  # noqa: E731
        lit = (facing > 1e-3) & ~big
        if name == "inside-the-ball":  # every ball face faces away: none of its points skips
            assert (facing[on("ball")] < 0).all() and not skip[on("ball")].any()
            continue
        assert (on("ball") & lit).sum() > 50 and (skip[on("ball") & lit] >= 1).all(), name
        assert not skip[on("ball") & (facing < -1e-3)].any(), name
        assert not skip[on("torus", "floor", "tetrahedron")].any(), name
        assert not skip[point_faces < 0].any(), name
        assert (skip[on("cube", "above", "front") & lit] >= 1).all(), name
        lit_others += np.sum(on("cube", "above", "front") & lit)
        tetrahedron = on("tetrahedron") & (facing > 1e-3)
        if name == "behind":
            assert tetrahedron.sum() > 2  # lit, and skips nothing
    assert lit_others > 20


# ----------------------------------------------------------------------------- rendered


LIGHTS = [{"position": [2.4, 0.6, 1.6], "intensity": 5.0},
          {"position": [-2.2, 0.7, 0.9], "intensity": 3.0}]


def _ball_cube_floor(tmp_path, shading):
    """A convex ball and a convex cube over a floor, each shading the other's lit side from
    one of two lights (the cube's shadow on the ball is some 20 pixels: a skip of the rest of
    the ball's runs, past its own triangles, fails the reference)."""
    scene = scene_dict([("ball.obj", material()),
                        ("cube.obj", material(diffuse=[0.3, 0.6, 0.3])),
                        ("floor.obj", material(diffuse=[0.4, 0.4, 0.5], specular=0.2))],
                       width=40, height=32, shading=shading, shadows={}, lights=LIGHTS,
                       camera=perspective_camera(eye=(0.0, 1.4, 3.2), target=(0.0, -0.2, 0.0)))
    meshes = {"ball.obj": icosphere(2, 0.45, (-0.25, 0.0, 0.0)),
              "cube.obj": _cube(0.2, (0.55, 0.05, 0.45)),
              "floor.obj": _floor(size=4.0)}
    path = write_scene(tmp_path, scene, meshes)
    return scene, diffphong.load_scene(path)


def _check_render(tmp_path, shading, forced_off):
    scene, loaded = _ball_cube_floor(tmp_path, shading)
    image = np.asarray(diffphong.render(loaded))
    reference = render_hard(scene, tmp_path)
    unshadowed = render_hard(dict(scene, shadows=None), tmp_path)
    assert (np.abs(reference - unshadowed).max(-1) > 1e-2).mean() > 0.05  # shadows show
    padded = shadows.with_closed(render_module.canonicalize(render_module.pad_scene(loaded)))
    assert (padded.shadows.closed, padded.shadows.convex) == (0b011, 0b011)
    assert_matches_reference(image, reference, tolerance=1e-3, max_fraction=0.01,
                             median_max=1e-5)
    if forced_off:
        caps = render_module.CAPACITIES[render_module.capacity_key(padded)]
        off = shadows.with_closed(padded, padded.shadows.closed, 0)
        assert off.shadows.convex == 0
        plain, stats = render_module._render_jit(off, caps)
        assert not bool(stats.overflow(caps))
        np.testing.assert_allclose(np.asarray(plain), image, rtol=0, atol=1e-6)


@pytest.mark.slow  # a render program and the reference's: ~12 s cold (the brute-force
# tests above are the default run's check of the skip)
def test_rendered_phong_with_the_convex_skip_matches_the_reference(tmp_path):
    _check_render(tmp_path, "phong", forced_off=False)


@pytest.mark.slow  # three more render programs: ~25 s cold
@pytest.mark.parametrize("shading", ["phong", "flat"])
def test_rendered_with_and_without_the_convex_skip(tmp_path, shading):
    _check_render(tmp_path, shading, forced_off=True)


def test_a_convex_objects_far_sides_found_without_solid_angles():
    """A light is outside a convex object where it is in front of one of its triangles'
    planes: the far sides `shadow_faces` skips are then those the winding number finds, for
    lights outside (some skipped) and inside (none), in NumPy and JAX, either orientation;
    on a face or at a vertex none is skipped (the winding number rounds either way there,
    whose light lies in a triangle's plane)."""
    for mesh in (icosphere(2), _reversed(icosphere(2))):
        v, f = (np.asarray(a) for a in mesh)
        tri = v[f]
        whole = ((0, len(f)),)
        centroid = tri[7].mean(0)
        lights = {"outside": [2.0, 0.1, 0.0], "outside-near": centroid * 1.01,
                  "inside": [0.1, -0.2, 0.3], "on-a-face": centroid, "at-a-vertex": v[0]}
        for name, light in lights.items():
            for xp in (np, jnp):
                winding = np.asarray(closed_meshes.shadow_faces(
                    xp.asarray(tri), xp.asarray(light), whole, xp))
                convex = np.asarray(closed_meshes.shadow_faces(
                    xp.asarray(tri), xp.asarray(light), whole, xp, convex_ranges=whole))
                assert convex.all() == (name not in ("outside", "outside-near")), name
                if name not in ("on-a-face", "at-a-vertex"):
                    assert np.array_equal(winding, convex), (name, xp.__name__)
