"""Shadows (SCENE_FORMAT.md, "Shadows"; diffphong/shadows.py).

- hard shadows against the page's shadow rays in tests/reference.py (brute force, float64:
  every triangle of every object, either side, the bias rule; it shares no code with
  diffphong), in every shading mode, with the core renderer's criterion (at most 1% of pixels
  off by more than 1e-3, median under 1e-5); the reference's shadows change the image, so a
  renderer that ignored them could not pass;
- hand-derived: a point under a single triangle is ambient only, whichever way the triangle
  faces; an occluder nearer to the receiver than the bias does not shade it;
- zero-area triangles (the padding of other meshes) never occlude and give finite gradients;
- overflow of a shadow capacity is grown by render and an error under an outer trace;
- static switch: without shadows (absent, null, false) the same pytree, jaxpr and image as
  before; the bias and the width are leaves (no recompile);
- loading, saving and bad values (naming file and field);
- soft shadows against the reference's formula (docs/SCENE_FORMAT.md), tending to the hard
  ones as the width goes to 0, and float64 finite-difference gradients (diffphong.gradcheck)
  of the light position and of occluder and receiver vertices.
"""

import dataclasses
import importlib
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong
from diffphong.caches import TRACE_COUNTS
from diffphong.raster import Capacities
from reference import render_hard, render_soft
from scenes import (assert_matches_reference, grid_plane, icosphere, material,
                    orthographic_camera, perspective_camera, rotation, scene_dict, torus,
                    transformed, write_scene)

render_module = importlib.import_module("diffphong.render")

LIGHT = [{"position": [1.2, 2.2, 1.0], "intensity": 6.0}]
TWO_LIGHTS = [{"position": [1.2, 2.2, 1.0], "intensity": [4.0, 2.4, 1.2]},
              {"position": [-2.0, 1.5, 0.5], "intensity": [0.8, 2.0, 4.8]}]
CAMERA = perspective_camera(eye=(0.0, 1.4, 3.2), target=(0.0, -0.2, 0.0))
SOFT = {"mode": "soft", "sigma": 1e-4, "gamma": 1e-3, "faces_per_pixel": 4}


def _floor(y=-0.7, size=4.0, cells=2):
    return transformed(grid_plane(size, cells), rotation([1, 0, 0], -90), (0.0, y, 0.0))


def _ball(width=40, height=32, **changes):
    """A ball above the ground, lit from above: its shadow falls on the ground, and its lower
    half is in its own shadow."""
    changes = {"camera": CAMERA, "lights": LIGHT, "shadows": {}, **changes}
    scene = scene_dict([("ball.obj", material()),
                        ("floor.obj", material(diffuse=[0.4, 0.4, 0.5], specular=0.2))],
                       width=width, height=height, **changes)
    return scene, {"ball.obj": icosphere(2, 0.55), "floor.obj": _floor()}


def _two_objects(**changes):
    """A torus through a ball above the ground, two lights, culling off: shadows of one
    object on the other, through the torus's hole, and of both on the ground."""
    changes = {"camera": CAMERA, "lights": TWO_LIGHTS, "shadows": {}, **changes}
    scene = scene_dict([("ball.obj", material()),
                        ("torus.obj", material(ambient=[0.05, 0.1, 0.05], diffuse=[0.2, 0.6, 0.3],
                                               specular=0.6, shininess=40.0)),
                        ("floor.obj", material(diffuse=[0.4, 0.4, 0.5], specular=0.2))],
                       width=40, height=32, **changes)
    meshes = {"ball.obj": icosphere(2, 0.45),
              "torus.obj": transformed(torus(0.7, 0.2, 16, 8), rotation([1, 0, 0], 70),
                                       (0.15, 0.1, 0.1)),
              "floor.obj": _floor()}
    return scene, meshes


HARD_CASES = {
    "ball-phong": lambda: _ball(),
    "ball-gouraud": lambda: _ball(shading="gouraud"),
    "ball-flat": lambda: _ball(shading="flat"),
    "ball-orthographic": lambda: _ball(camera=orthographic_camera(
        eye=(0.0, 1.4, 3.2), target=(0.0, -0.2, 0.0), ortho_height=3.0)),
    "ball-bias-0.02": lambda: _ball(shadows={"bias": 0.02}),
    "two-objects-nocull-two-lights": lambda: _two_objects(cull_backfaces=False),
    "two-objects-gouraud": lambda: _two_objects(shading="gouraud"),
    "two-objects-flat": lambda: _two_objects(shading="flat", lights=LIGHT),
    # the light below a floor of 18 triangles each boxed into more tiles than BIG_TILES: 8
    # are tested by every point (BIG_SLOTS), the other 10 binned; all of them shade
    "floor-of-18-big-triangles-above-the-light": lambda: _ball(
        lights=[{"position": [0.5, -1.5, 0.5], "intensity": 6.0}], cull_backfaces=False),
    # the light below the floor: the floor's back shades everything above it
    "light-below-floor": lambda: _ball(lights=[{"position": [0.5, -1.5, 0.5], "intensity": 6.0}],
                                       cull_backfaces=False),
}


def _assert_more_big_triangles_than_slots(scene, meshes):
    """The case's premise: more of its floor's triangles cover over BIG_TILES tiles than the
    big list holds (counted with the binning's own boxes, in float64)."""
    from diffphong import shadow_binning as sb

    floor = meshes["floor.obj"]
    vertices, faces = np.asarray(floor[0], float), np.asarray(floor[1])
    dirs = vertices[faces] - np.asarray(scene["lights"][0]["position"], float)
    grid = sb.grid_for(faces.shape[0], False)
    _, box, fast = sb._fast_boxes(dirs, 0.0, np, grid)
    per_face = sb.pair_count(*box, fast, xp=np)
    per_face[~fast] += sb.pair_count(*sb.face_boxes(dirs[~fast], 0.0, np, grid), xp=np).sum(0)
    assert np.sum(per_face > sb.BIG_TILES) > sb.BIG_SLOTS


#: the default run's cases (each scene structure compiles its own shadow pass, ~10 s); the
#: rest runs in the slow step
FAST_CASES = ("ball-phong", "floor-of-18-big-triangles-above-the-light")


@pytest.mark.parametrize("case", [c if c in FAST_CASES else pytest.param(c, marks=pytest.mark.slow)
                                  for c in HARD_CASES])
def test_hard_shadows_match_reference(tmp_path, case):
    scene, meshes = HARD_CASES[case]()
    if case == "floor-of-18-big-triangles-above-the-light":
        meshes["floor.obj"] = _floor(cells=3)
        _assert_more_big_triangles_than_slots(scene, meshes)
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    reference = render_hard(scene, tmp_path)
    unshadowed = render_hard(dict(scene, shadows=None), tmp_path)
    assert (np.abs(reference - unshadowed).max(-1) > 1e-2).mean() > 0.02  # shadows show
    assert_matches_reference(image, reference, tolerance=1e-3, max_fraction=0.01,
                             median_max=1e-5)


@pytest.mark.slow
def test_hard_shadows_match_reference_in_float64(tmp_path, x64):
    scene, meshes = _two_objects(cull_backfaces=False)
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.dtype == np.float64
    assert_matches_reference(image, render_hard(scene, tmp_path), tolerance=1e-9,
                             max_fraction=0.01, median_max=1e-12)


# ----------------------------------------------------------------------------- hand-derived


def _roof(tmp_path, flip=False, height=0.5, bias=None):
    """An orthographic camera looking straight down on a floor (y = 0, 21 x 21 pixels over
    [-1, 1]^2, image x along world x, image up along world -z), a light straight above at
    height 2, and a small triangle (the roof) at `height` between them, facing down (culled:
    the camera sees the floor under it) or up (`flip`). No attenuation."""
    roof = np.array([[-0.3, height, -0.3], [0.3, height, -0.3], [0.0, height, 0.4]])
    faces = np.array([[0, 2, 1]]) if flip else np.array([[0, 1, 2]])  # normal up / down
    camera = orthographic_camera(eye=(0.0, 3.0, 0.0), target=(0.0, 0.0, 0.0),
                                 up=(0.0, 0.0, -1.0), ortho_height=2.0)
    scene = scene_dict([("floor.obj", {"ambient": 0.25, "diffuse": 0.5, "specular": 0.0,
                                       "shininess": 1.0}),
                        ("roof.obj", {"ambient": 0.0, "diffuse": 0.0, "specular": 0.0,
                                      "shininess": 1.0})],
                       width=21, height=21, camera=camera, ambient_light=1.0,
                       lights=[{"position": [0.0, 2.0, 0.0], "intensity": 1.0}],
                       attenuation_k=None, shadows={} if bias is None else {"bias": bias})
    meshes = {"floor.obj": _floor(0.0, 2.0, 1), "roof.obj": (roof, faces)}
    path = write_scene(tmp_path, scene, meshes)
    return np.asarray(diffphong.render(diffphong.load_scene(path)))[..., 0]


def _lit(x, z):
    """The floor's colour at (x, 0, z) lit by the light at (0, 2, 0): ambient 0.25 plus
    diffuse 0.5 N.L with N.L = 2 / |(x, 2, z)|."""
    return 0.25 + 0.5 * 2.0 / np.sqrt(x * x + 4.0 + z * z)


@pytest.mark.slow  # ~10 s cold; the reference scene stays in the default run
def test_hand_derived_shadow_either_side_and_bias(tmp_path):
    """The roof's shadow on the floor is the roof scaled by 2 / (2 - 0.5) = 4/3 about the
    light's foot: its near edge at z = -0.4. Pixel (row 6, column 10) is the floor point
    (0, 0, -0.381): in shadow, outside the roof's own outline (z >= -0.3), so ambient only
    whichever way the roof faces; (row 10, column 2), the point (-0.762, 0, 0), is lit. A
    roof 0.01 above the floor shades the point under it with the default bias (2.8e-4), and
    not with a bias of 0.02."""
    x = lambda j: 2 * (j + 0.5) / 21 - 1
    down = _roof(tmp_path / "down")
    np.testing.assert_allclose(down[6, 10], 0.25, rtol=1e-6)
    np.testing.assert_allclose(down[10, 10], 0.25, rtol=1e-6)  # under the roof
    np.testing.assert_allclose(down[10, 2], _lit(x(2), 0.0), rtol=1e-5)
    up = _roof(tmp_path / "up", flip=True)
    np.testing.assert_allclose(up[6, 10], 0.25, rtol=1e-6)
    np.testing.assert_allclose(up[10, 10], 0.0, atol=1e-7)  # the roof itself, black
    outside = up != 0.0
    assert outside.mean() > 0.8
    np.testing.assert_array_equal(up[outside], down[outside])
    np.testing.assert_allclose(_roof(tmp_path / "low", height=0.01)[10, 10], 0.25, rtol=1e-6)
    np.testing.assert_allclose(_roof(tmp_path / "biased", height=0.01, bias=0.02)[10, 10],
                               _lit(0.0, 0.0), rtol=1e-5)


# ----------------------------------------------------------------------------- padding, overflow


def _padded(mesh, count=8):
    """The mesh with `count` zero-area faces (0, 0, 0) appended, as padding makes them."""
    vertices, faces = mesh
    return vertices, np.concatenate([faces, np.zeros((count, 3), np.int64)])


@pytest.mark.slow
def test_zero_area_faces_never_occlude(tmp_path):
    """Degenerate faces whose corners are one vertex (other meshes' padding) change neither
    the hard nor the soft image, and the soft gradient stays finite."""
    for raster in ({"mode": "hard"}, SOFT):
        scene, meshes = _ball(raster=raster)
        plain = diffphong.load_scene(write_scene(tmp_path / "plain", scene, meshes))
        meshes = {name: _padded(mesh) for name, mesh in meshes.items()}
        with pytest.warns(UserWarning, match="degenerate"):
            padded = diffphong.load_scene(write_scene(tmp_path / "padded", scene, meshes))
        np.testing.assert_array_equal(np.asarray(diffphong.render(padded)),
                                      np.asarray(diffphong.render(plain)))
    grads = jax.grad(lambda s: jnp.sum(diffphong.render(s) ** 2), allow_int=True)(padded)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads)
               if g.dtype != jax.dtypes.float0)


@pytest.mark.slow
def test_shadow_overflow_is_grown_or_raised(tmp_path):
    """Capacities far too small for the shadow binning: render grows them (the same image as
    with counted capacities); under an outer jit, where they cannot grow, it stops with an
    error instead of dropping triangles."""
    scene, meshes = _ball()
    loaded = diffphong.load_scene(write_scene(tmp_path, scene, meshes))
    image = np.asarray(diffphong.render(loaded))
    caps = render_module.counted_capacities(render_module.canonicalize(loaded))
    tiny = caps._replace(shadow_pairs=16, shadow_wide=1, shadow_slots=1)
    np.testing.assert_array_equal(np.asarray(diffphong.render(loaded, capacities=tiny)), image)
    traced = eqx.filter_jit(lambda s: diffphong.render(s, capacities=tiny))
    with pytest.raises(Exception, match=r"capacity exceeded .*\(Capacities\.shadow_pairs=16\)"):
        jax.block_until_ready(traced(loaded))


# ----------------------------------------------------------------------------- static switch


def _jaxpr(scene) -> str:
    scene = render_module.canonicalize(scene)
    caps = render_module.counted_capacities(scene)
    return str(jax.make_jaxpr(lambda s: render_module.render_with_capacities(s, caps)[0])(scene))


def test_without_shadows_the_program_is_unchanged(tmp_path):
    """No "shadows" key, null and false: one pytree structure, one jaxpr, one image; shadows
    on change the program; the bias and the width are leaves (no recompile)."""
    scene, meshes = _ball()
    loads = [diffphong.load_scene(write_scene(tmp_path / str(i), dict(scene, shadows=value),
                                              meshes))
             for i, value in enumerate((None, False))]
    del scene["shadows"]
    absent = diffphong.load_scene(write_scene(tmp_path / "absent", scene, meshes))
    assert absent.shadows is None
    for other in loads:
        assert jax.tree_util.tree_structure(other) == jax.tree_util.tree_structure(absent)
        assert _jaxpr(other) == _jaxpr(absent)
        np.testing.assert_array_equal(np.asarray(diffphong.render(other)),
                                      np.asarray(diffphong.render(absent)))
    shadowed = diffphong.load_scene(write_scene(tmp_path / "on", dict(scene, shadows=True),
                                                meshes))
    assert _jaxpr(shadowed) != _jaxpr(absent)
    base = np.asarray(diffphong.render(shadowed))
    before = TRACE_COUNTS["render"]
    moved = eqx.tree_at(lambda s: s.shadows.bias, shadowed, jnp.asarray(0.3))
    widened = eqx.tree_at(lambda s: s.shadows.width, shadowed, jnp.asarray(5e-4))
    assert np.abs(np.asarray(diffphong.render(moved)) - base).max() > 1e-2
    np.testing.assert_array_equal(np.asarray(diffphong.render(widened)), base)  # hard mode
    assert TRACE_COUNTS["render"] == before


# ----------------------------------------------------------------------------- file format


def test_shadows_load_and_round_trip(tmp_path):
    scene, meshes = _ball(shadows=True)
    loaded = diffphong.load_scene(write_scene(tmp_path, scene, meshes))
    corners = np.concatenate([meshes["ball.obj"][0], meshes["floor.obj"][0]])
    diagonal = np.linalg.norm(corners.max(0) - corners.min(0))
    np.testing.assert_allclose(float(loaded.shadows.bias), 1e-4 * diagonal, rtol=1e-6)
    assert float(loaded.shadows.width) == pytest.approx(1e-4)
    out = tmp_path / "saved.json"
    diffphong.save_scene(eqx.tree_at(lambda s: s.shadows.width, loaded, jnp.asarray(5e-4)), out)
    data = json.loads(out.read_text())
    assert data["shadows"]["width"] == pytest.approx(5e-4)
    assert data["shadows"]["bias"] == pytest.approx(1e-4 * diagonal, rel=1e-6)
    again = diffphong.load_scene(out)
    assert float(again.shadows.width) == pytest.approx(5e-4)
    assert jax.tree_util.tree_structure(again) == jax.tree_util.tree_structure(loaded)
    diffphong.save_scene(diffphong.load_scene(write_scene(tmp_path / "off", dict(
        scene, shadows=None), meshes)), tmp_path / "off.json")
    assert "shadows" not in json.loads((tmp_path / "off.json").read_text())


BAD = {
    "number": (3, ["shadows", "expected true, false, null or an object"]),
    "string": ("yes", ["shadows", "expected true"]),
    "negative-bias": ({"bias": -0.1}, ["shadows.bias", "-0.1", ">= 0"]),
    "bias-not-number": ({"bias": "small"}, ["shadows.bias", "expected a number"]),
    "zero-width": ({"width": 0}, ["shadows.width", "(0, 0.001]"]),
    "wide-width": ({"width": 0.5}, ["shadows.width", "0.5"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_shadows_name_file_and_field(tmp_path, case):
    value, words = BAD[case]
    scene, meshes = _ball(shadows=value)
    with pytest.raises(diffphong.DiffphongError) as info:
        diffphong.load_scene(write_scene(tmp_path, scene, meshes))
    message = str(info.value)
    assert str(tmp_path / "scene.json") in message
    for word in words:
        assert word in message, message


def test_unknown_shadow_key_warns(tmp_path):
    scene, meshes = _ball(shadows={"softness": 1})
    with pytest.warns(UserWarning, match="shadows.softness"):
        diffphong.load_scene(write_scene(tmp_path, scene, meshes))


# ----------------------------------------------------------------------------- soft shadows


def _soft_ball(width):
    return _ball(raster=SOFT, shadows={"width": width})


@pytest.mark.slow  # the soft shadow pass compiles in ~50 s
@pytest.mark.parametrize("width", [1e-3, 1e-4])
def test_soft_shadows_match_reference(tmp_path, width):
    """Soft visibility against the reference's formula (docs/SCENE_FORMAT.md), with the soft
    renderer's criterion (test_soft_vs_reference.py: median under 1e-6, 1e-4 off ties) except
    that 0.5% of pixels may differ by up to 1e-3: an occluder near the receiver is sharpened
    by (lam / (1 - lam))^2, so its coverage is steep there and float32 rounding shows
    (measured at width 1e-3: 2 of 3072 pixels above 1e-4, at most 1.6e-4)."""
    scene, meshes = _soft_ball(width)
    image = np.asarray(diffphong.render(diffphong.load_scene(write_scene(tmp_path, scene,
                                                                         meshes))))
    reference, ties = render_soft(scene, tmp_path, return_ties=True)
    hard, _ = render_soft(scene, tmp_path, return_ties=True, hard_shadows=True)
    assert (np.abs(reference - hard).max(-1) > 1e-3).mean() > 0.01  # the penumbra shows
    assert ties.mean() < 0.1
    assert_matches_reference(image[~ties], reference[~ties], tolerance=1e-4,
                             max_fraction=0.005, median_max=1e-6)
    assert np.abs(image[~ties] - reference[~ties]).max() < 1e-3


@pytest.mark.slow
def test_soft_shadows_tend_to_hard(tmp_path):
    """As the width goes to 0 the soft image goes to the soft render with the page's hard
    shadow rays: fewer pixels differ at each step, and at 1e-8 almost none (a pixel whose
    point lies within about sqrt(1e-8) rad of a shadow's edge as seen from the light may
    still differ)."""
    scene, meshes = _soft_ball(1e-3)
    loaded = diffphong.load_scene(write_scene(tmp_path, scene, meshes))
    hard, _ = render_soft(scene, tmp_path, return_ties=True, hard_shadows=True)
    fractions = []
    for width in (1e-3, 1e-5, 1e-8):
        image = np.asarray(diffphong.render(eqx.tree_at(lambda s: s.shadows.width, loaded,
                                                        jnp.asarray(width))))
        fractions.append((np.abs(image - hard).max(-1) > 1e-3).mean())
    assert fractions[0] > fractions[1] > fractions[2], fractions
    assert fractions[0] > 0.02 and fractions[2] < 0.005, fractions


def _gradient_scene(tmp_path):
    """A coarse ball above a floor, small: the shadow's edge crosses many of its pixels."""
    scene = scene_dict([("ball.obj", material()),
                        ("floor.obj", material(diffuse=[0.4, 0.4, 0.5], specular=0.2))],
                       width=20, height=16, camera=CAMERA, lights=LIGHT,
                       raster={"mode": "soft", "sigma": 1e-3, "gamma": 1e-2,
                               "faces_per_pixel": 4},
                       shadows={"width": 1e-3})
    meshes = {"ball.obj": icosphere(1, 0.55), "floor.obj": _floor(cells=1)}
    return diffphong.load_scene(write_scene(tmp_path, scene, meshes))


@pytest.mark.slow  # a soft float64 gradient through the shadow loop: ~80 s cold
def test_soft_shadow_gradients(tmp_path, x64):
    """Float64 central finite differences (diffphong.gradcheck) of the light position, the
    occluder's (ball's) and the receiver's (floor's) vertices and the width, through the
    soft shadow; and the shadow carries them: the light's gradient differs from that of the
    same scene without shadows. The width is checked with a step of 1e-9 (the default's
    1e-6 is a thousandth of the width, and moves the 1e-4 coverage cutoff across a few
    occluders: jumps of 1e-4 that a central difference reads as a 2e-3 relative error)."""
    scene = _gradient_scene(tmp_path)
    names = ["lights[0].position", "objects[0].mesh.vertices", "objects[1].mesh.vertices"]
    report = diffphong.gradcheck(scene, params=names)
    assert report.ok, report.table()
    assert {r.parameter for r in report.rows} == set(names)
    width = diffphong.gradcheck(scene, params=["shadows.width"], eps=1e-9)
    assert width.ok, width.table()
    assert abs(width.rows[0].reverse) > 1e-2
    plain = diffphong.gradcheck(dataclasses.replace(scene, shadows=None),
                                params=["lights[0].position"], mode="reverse")
    with_shadow = [r.reverse for r in report.rows if r.parameter == "lights[0].position"]
    without = [r.reverse for r in plain.rows]
    assert max(abs(a - b) for a, b in zip(with_shadow, without)) > 1e-3 * max(map(abs, without))


# ----------------------------------------------------------------------------- fitting


@pytest.mark.slow  # two fits, each compiling its solver (~40 s)
def test_fit_with_cached_visibility(tmp_path):
    """A hard per-pixel fit of both objects' diffuse reflectance from a shadowed image: with
    shadows the visibility is cached with the fragments (the lights are fixed) and the
    reflectances come back exactly; the same fit without shadows cannot explain the shadow."""
    import fitting

    scene, meshes = _ball()
    truth = diffphong.load_scene(write_scene(tmp_path, scene, meshes))
    target = np.asarray(diffphong.render(truth))
    start = eqx.tree_at(lambda s: (s.objects[0].material.diffuse, s.objects[1].material.diffuse),
                        truth, (jnp.asarray([0.3, 0.3, 0.3]), jnp.asarray([0.8, 0.8, 0.8])))
    fitted = fitting.fit(start, target, "diffuse")
    for i in range(2):
        np.testing.assert_allclose(np.asarray(fitted.scene.objects[i].material.diffuse),
                                   np.asarray(truth.objects[i].material.diffuse), rtol=1e-4)
    blind = fitting.fit(dataclasses.replace(start, shadows=None), target, "diffuse")
    error = np.abs(np.asarray(blind.scene.objects[1].material.diffuse)
                   - np.asarray(truth.objects[1].material.diffuse)).max()
    assert error > 0.01, error


def _host_scene(light):
    """What `host_needs` reads of a scene: hard mode, one light at `light`."""
    return type("Scene", (), {"raster": type("R", (), {"mode": "hard"}),
                              "shadows": type("S", (), {"width": 1e-4}),
                              "lights": [type("L", (), {"position": light})]})


@pytest.mark.slow  # each floor compiles its binning, 8-15 s
@pytest.mark.parametrize("cells, light", [(3, [0.5, -1.5, 0.5]), (2, [1.2, 2.2, 1.0]),
                                          (8, [0.0, 0.3, 0.0])])
def test_host_count_of_shadow_pairs_equals_the_device_count(cells, light):
    """The host's count (NumPy, float64), which sizes a first render's capacities, takes the
    same triangles into the big list as the device and so counts the same pairs: floors of
    18 big triangles (10 binned), of 8 (all in the big list: no pair), and of 128 with the
    light just above (some big, some not)."""
    from diffphong import shadow_binning as sb

    vertices, faces = (np.asarray(a) for a in _floor(cells=cells))
    pairs, wide, near = sb.host_needs(_host_scene(light), vertices.astype(float), faces)
    assert near == 0  # hard shadows: one binning
    dirs = jnp.asarray(vertices[faces] - np.asarray(light), jnp.float32)
    bins = sb.bin_faces(dirs, jnp.zeros(()), 1 << 17, 256, False)
    assert (pairs, wide) == (int(bins.needed), int(bins.wide_needed))


def test_host_count_of_a_triangle_inside_one_cube_face():
    """By hand: a small triangle straight ahead of the light, its directions within u, v in
    [-0.01, 0.01] of the +z cube face, is no wide triangle (none takes the general path,
    whose boxes of no triangle are empty), and its box widened by SLACK covers tiles 63 and
    64 of 128 on each axis: 4 pairs."""
    from diffphong import shadow_binning as sb

    vertices = np.array([[-0.01, -0.01, 1.0], [0.01, -0.01, 1.0], [0.0, 0.01, 1.0]])
    assert sb.host_needs(_host_scene([0.0, 0.0, 0.0]), vertices, np.array([[0, 1, 2]])) == (4, 0, 0)
    for xp in (np, jnp):
        boxes = sb.face_boxes(xp.zeros((0, 3, 3)), 0.0, xp, sb.FINE_GRID)
        assert all(np.shape(b) == (6, 0) for b in boxes)


def _cube(half=1.0, center=(0.0, 0.0, 0.0), flip=False):
    """A closed cube, outward faces (inward with `flip`): 8 vertices, 12 triangles."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return half * corners + np.asarray(center), faces[:, ::-1] if flip else faces


def test_closed_meshes_and_the_triangles_shadow_rays_skip():
    """By hand, on a cube: closed; open without a face; not closed with one face flipped.
    A light at (3, 0, 0) sees only the 2 triangles of the x = 1 side facing it, whatever the
    cube's orientation; from inside (the origin) or on its surface (1, 0, 0) none is
    skipped; an open mesh's never are."""
    from diffphong import closed_meshes as sb

    vertices, faces = _cube()
    assert [q[0] for q in _cube()[1][::2]] == [0, 4, 0, 2, 0, 1]
    outward = np.einsum("fi,fi->f", np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                             vertices[faces[:, 2]] - vertices[faces[:, 0]]),
                        vertices[faces].mean(1))
    assert (outward > 0).all()
    assert sb.is_closed(faces) and sb.is_closed(faces[:, ::-1])
    assert not sb.is_closed(faces[2:])
    assert not sb.is_closed(np.concatenate([faces[:1, ::-1], faces[1:]]))
    assert sb.is_closed(np.concatenate([faces, np.zeros((4, 3), int)]))  # padding
    x_side = vertices[faces][:, :, 0].min(1) == 1.0
    for flip in (False, True):
        tri = _cube(flip=flip)
        tri = tri[0][tri[1]]
        for xp in (np, jnp):
            keep = np.asarray(sb.shadow_faces(xp.asarray(tri), xp.asarray([3.0, 0.0, 0.0]),
                                              ((0, 12),), xp))
            assert (keep == x_side).all(), keep
            for light in ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, -0.9, 0.99]):
                assert np.asarray(sb.shadow_faces(xp.asarray(tri), xp.asarray(light),
                                                  ((0, 12),), xp)).all()
    assert sb.shadow_faces(vertices[faces], np.zeros(3), (), np) is None


def test_skipping_far_sides_of_closed_meshes_keeps_every_shadow():
    """The hard shadow rays of points everywhere (inside the meshes too, and on their
    surfaces) among a torus (not convex), a ball inside a closed box and an open floor, with
    the triangles of the closed meshes facing away from a light outside them skipped,
    against every triangle tested by the reference's ray test (float64), for lights
    outside every mesh, inside the box, and on its surface."""
    from diffphong import shadows

    from reference import _shadow_hits

    rng = np.random.default_rng(3)
    tv, tf = torus(major=0.6, minor=0.25, n_major=12, n_minor=6)
    sv, sf = icosphere(1, radius=0.3, center=(0.0, 0.0, 1.6))
    bv, bf = _cube(half=0.6, center=(0.0, 0.0, 1.6))
    fv, ff = (np.asarray(a) for a in _floor(y=-0.5, size=4.0, cells=2))
    parts = [(tv, tf), (sv, sf), (bv, bf), (fv, ff)]
    vertices, faces, ranges, at, offset = [], [], [], 0, 0
    for i, (v, f) in enumerate(parts):
        vertices.append(np.asarray(v, float))
        faces.append(np.asarray(f) + offset)
        if i < 3:
            assert shadows.is_closed(f)
            ranges.append((at, at + len(f)))
        at, offset = at + len(f), offset + len(v)
    vertices, faces = np.concatenate(vertices), np.concatenate(faces).astype(np.int32)
    tri = vertices[faces]
    on_surface = tri[rng.integers(0, len(faces), 1500)]
    w = rng.dirichlet(np.ones(3), 1500)
    points = np.concatenate([rng.uniform([-1.5, -0.5, -1.0], [1.5, 1.5, 2.4], (2500, 3)),
                             np.einsum("nk,nki->ni", w, on_surface)])
    bias = 1e-4
    # the loop's points ordered by blocks, as those of an image of 50 x 80 (whose last blocks
    # run past its edge; the shading modes of the reference tests order them one by one)
    occluded = jax.jit(lambda p, light: shadows.hard_occluded(
        p, jnp.ones(len(p), bool), light, jnp.asarray(vertices, jnp.float32),
        jnp.asarray(faces), jnp.float32(bias), (1 << 19, 1 << 10), tuple(ranges),
        shadows.image_blocks((50, 80))))
    for light in ([1.3, 2.6, 0.4], [0.1, 0.2, 1.7], [0.6, 0.0, 1.6]):
        hit, (pairs, wide) = occluded(jnp.asarray(points, jnp.float32), jnp.asarray(light))
        assert pairs <= 1 << 19 and wide <= 1 << 10
        to_light = np.asarray(light) - points
        d = np.linalg.norm(to_light, axis=-1)
        reference = _shadow_hits(points, to_light / d[:, None], np.full(len(d), bias),
                                 d - bias, tri).any(1)
        assert 0.1 < reference.mean() < 0.9
        assert np.sum(np.asarray(hit) != reference) <= 3, light


def test_points_ordered_by_blocks_of_work():
    """The blocks' indices by hand on a 5 x 6 image (blocks of 4 x 4, the edge's padded with
    the point count), the same in JAX as in NumPy; `by_work` by blocks lists every point
    with work exactly once, at its own count, busiest blocks first (so each chunk's largest
    count never grows and the chunks with nothing to test come last)."""
    from diffphong import shadows

    blocks = shadows.block_indices(shadows.image_blocks((5, 6)), np)
    assert blocks.shape == (4, 16)
    assert blocks[0].tolist() == [0, 1, 2, 3, 6, 7, 8, 9, 12, 13, 14, 15, 18, 19, 20, 21]
    assert blocks[1].tolist() == [4, 5, 30, 30, 10, 11, 30, 30, 16, 17, 30, 30, 22, 23, 30, 30]
    assert blocks[2].tolist() == [24, 25, 26, 27] + [30] * 12
    assert shadows.image_blocks((7,)) is None
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 9, (10, 13, 2)) * (rng.uniform(size=(10, 13, 2)) < 0.6)
    blocks = shadows.image_blocks(counts.shape)
    assert (np.asarray(shadows.block_indices(blocks)) == shadows.block_indices(blocks, np)).all()
    order, work, chunk_max = (np.asarray(a) for a in shadows.by_work(
        jnp.asarray(counts.reshape(-1), jnp.int32), 64, blocks))
    flat = counts.reshape(-1)
    busy = work > 0
    assert sorted(order[busy].tolist()) == np.flatnonzero(flat).tolist()
    assert (work[busy] == flat[order[busy]]).all()
    assert len(order) % 64 == 0 and (chunk_max == work.reshape(-1, 64).max(1)).all()
    assert (np.diff(chunk_max) <= 0).all()


def test_first_guess_of_the_soft_pairs_and_its_settling():
    """By hand: a 20 x 16 frame of 4 fragments a pixel, 2x2 supersampled, has 5,120
    fragments: 8 a fragment is 40,960 (5 x 2^13, the quarter octave above); a render that
    needed 10,000 settles to 12,501 -> 14,336 (7 x 2^11), and one that needed 20,000 to
    25,001 -> 28,672 (7 x 2^12), at most 3/4 of 40,960 (30,720); one that needed 25,000
    keeps the guess (31,251 -> 32,768 is more)."""
    from diffphong import shadows

    scene = type("Scene", (), {"sample_width": 40, "sample_height": 32,
                               "raster": type("R", (), {"faces_per_pixel": 4})})
    assert shadows.first_slots(scene) == 40960
    caps = Capacities(1, 1, shadow_pairs=8, shadow_wide=1, shadow_slots=40960)
    assert shadows.settled_slots(caps, 10000).shadow_slots == 14336
    assert shadows.settled_slots(caps, 20000).shadow_slots == 28672
    assert shadows.settled_slots(caps, 25000) == caps
    tiny = type("Scene", (), {"sample_width": 2, "sample_height": 2,
                              "raster": type("R", (), {"faces_per_pixel": 1})})
    assert shadows.first_slots(tiny) == shadows.DEFAULT_SLOTS


@pytest.mark.slow  # one soft shadow compile and a second at the settled size: ~30 s cold
def test_first_soft_shadowed_render_compiles_once(tmp_path):
    """The first render of a soft scene with shadows fits the guess (one trace), keeps the
    settled capacities, and renders the same image with them."""
    from diffphong.caches import clear_caches

    scene = _gradient_scene(tmp_path)
    clear_caches(jax_caches=True)  # as in a new process (no test before has this program)
    before = TRACE_COUNTS["render"]
    image = np.asarray(diffphong.render(scene))
    assert TRACE_COUNTS["render"] == before + 1
    key = render_module.capacity_key(render_module.canonicalize(render_module.pad_scene(scene)))
    settled = render_module.CAPACITIES[key]
    from diffphong import shadows

    assert settled.shadow_slots < shadows.first_slots(scene)
    again = np.asarray(diffphong.render(scene))
    assert TRACE_COUNTS["render"] == before + 2
    np.testing.assert_allclose(again, image, rtol=0, atol=1e-6)
