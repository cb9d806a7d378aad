"""The extensions of SCENE_FORMAT.md, "Beyond the lecture's model": general attenuation, the
Blinn lobe and supersampling.

- against the ray caster of tests/reference.py (extended from the page, sharing no code with
  diffphong), with the criteria of test_hard_vs_reference.py and test_soft_vs_reference.py,
  varying one axis at a time (every shading mode, both projections, several lights and
  objects);
- hand-derived values of the model at one point;
- static switches: a scene without the new keys is the same program (jaxpr) and the same image
  as one that gives them their defaults, and values of the new leaves never recompile;
- loading, validation and the saved form;
- float64 finite-difference checks of the new leaves (diffphong.gradcheck);
- the fit names and the identifiability of attenuation against the light's intensity.
"""

import dataclasses
import importlib
import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong
from diffphong.caches import TRACE_COUNTS
from reference import render_hard, render_soft
from scenes import (assert_matches_reference, grid_plane, icosphere, material,
                    orthographic_camera, rotation, scene_dict, torus, transformed, write_scene)

render_module = importlib.import_module("diffphong.render")

TWO_LIGHTS = [{"position": [2.0, 2.5, 3.0], "intensity": [4.0, 2.4, 1.2]},
              {"position": [-3.0, 0.5, 1.0], "intensity": [0.8, 2.0, 4.8]}]
GENERAL = {"constant": 0.3, "linear": 0.2, "quadratic": 0.4}
SOFT = {"mode": "soft", "sigma": 3e-3, "gamma": 1e-2, "faces_per_pixel": 4}


def _sphere(blinn=False, attenuation=None, **changes):
    mat = material(specular=0.8, shininess=30.0)
    if blinn:
        mat["specular_model"] = "blinn"
    changes = {"width": 24, "height": 20, **changes}
    scene = scene_dict([("sphere.obj", mat)], **changes)
    if attenuation is not None:
        del scene["attenuation_k"]
        scene["attenuation"] = attenuation
    return scene, {"sphere.obj": icosphere(2)}


def _two_objects(**changes):
    """A Blinn sphere with a Phong torus through it, in front of a plane: both lobes in one
    image, occlusion, general attenuation, two lights."""
    meshes = {"sphere.obj": icosphere(1, 0.7),
              "torus.obj": transformed(torus(0.75, 0.22, 12, 6), rotation([1, 0, 0], 65),
                                       (0.25, 0.0, 0.2)),
              "back.obj": transformed(grid_plane(2.4, 2), None, (0.0, 0.0, -1.2))}
    blinn = dict(material(specular=0.8, shininess=30.0), specular_model="blinn")
    scene = scene_dict([("sphere.obj", blinn),
                        ("torus.obj", material(ambient=[0.05, 0.1, 0.05], diffuse=[0.2, 0.6, 0.3],
                                               specular=0.8, shininess=60.0)),
                        ("back.obj", material(diffuse=0.5, specular=0.3, shininess=5.0))],
                       width=24, height=20, lights=TWO_LIGHTS, **changes)
    del scene["attenuation_k"]
    scene["attenuation"] = {"constant": 0.5, "quadratic": 0.3}
    return scene, meshes


ORTHO = orthographic_camera()
HARD_CASES = {
    "attenuation-phong-two-lights": lambda: _sphere(attenuation=GENERAL, lights=TWO_LIGHTS),
    "attenuation-quadratic-gouraud-ortho": lambda: _sphere(attenuation={"quadratic": 1.0},
                                                           shading="gouraud", camera=ORTHO),
    "attenuation-flat": lambda: _sphere(attenuation={"constant": 1.0, "quadratic": 0.3},
                                        shading="flat"),
    "blinn-phong-two-lights": lambda: _sphere(blinn=True, lights=TWO_LIGHTS),
    "blinn-gouraud-ortho": lambda: _sphere(blinn=True, shading="gouraud", camera=ORTHO),
    "blinn-flat": lambda: _sphere(blinn=True, shading="flat"),
    "blinn-phong-mixed-objects": lambda: _two_objects(),
    "blinn-phong-mixed-objects-gouraud-ortho": lambda: _two_objects(shading="gouraud",
                                                                    camera=ORTHO),
    "supersampling2-phong": lambda: _sphere(raster={"supersampling": 2}),
    "supersampling3-gouraud-ortho": lambda: _sphere(raster={"supersampling": 3},
                                                    shading="gouraud", camera=ORTHO),
    "supersampling2-flat-objects": lambda: _two_objects(shading="flat",
                                                        raster={"supersampling": 2}),
    "supersampling2-wide": lambda: _sphere(raster={"supersampling": 2}, width=30, height=16),
}


# the default run has each extension in each shading mode once (general attenuation with
# flat shading in supersampling2-flat-objects, the Blinn lobe with Phong shading in
# blinn-phong-mixed-objects); these combinations again run in the slow step
SLOW_HARD_CASES = {"attenuation-flat", "blinn-phong-two-lights", "blinn-gouraud-ortho",
                   "supersampling2-phong"}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow)
                                  if c in SLOW_HARD_CASES else c for c in HARD_CASES])
def test_hard_extensions_match_reference(tmp_path, case):
    scene, meshes = HARD_CASES[case]()
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.shape == (scene["image"]["height"], scene["image"]["width"], 3)
    reference = render_hard(scene, tmp_path)
    # (a mean of n x n background samples is the background to rounding)
    background = np.all(np.abs(reference - scene["image"]["background"]) < 1e-12, -1)
    assert 0.05 < background.mean() < 0.95
    assert_matches_reference(image, reference, tolerance=1e-3, max_fraction=0.01,
                             median_max=1e-5)


SOFT_CASES = {
    "supersampling2-phong": lambda: _sphere(raster=dict(SOFT, supersampling=2),
                                            lights=TWO_LIGHTS),
    "supersampling2-gouraud-ortho-blinn-attenuation": lambda: _sphere(
        blinn=True, attenuation=GENERAL, shading="gouraud", camera=ORTHO,
        raster=dict(SOFT, supersampling=2)),
    "blinn-flat-objects": lambda: _two_objects(shading="flat", raster=SOFT),
}


@pytest.mark.parametrize("case", list(SOFT_CASES))
def test_soft_extensions_match_reference(tmp_path, case):
    scene, meshes = SOFT_CASES[case]()
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    reference, ties = render_soft(scene, tmp_path, return_ties=True)
    assert ties.mean() < 0.1
    assert_matches_reference(image[~ties], reference[~ties], tolerance=1e-4, max_fraction=0.0,
                             median_max=1e-6)


def test_extensions_match_reference_in_float64(tmp_path, x64):
    """All three at once, in float64: agreement to rounding (edge pixels aside)."""
    scene, meshes = _two_objects(raster={"supersampling": 2})
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.dtype == np.float64
    assert_matches_reference(image, render_hard(scene, tmp_path), tolerance=1e-9,
                             max_fraction=0.01, median_max=1e-12)


def test_reference_extensions_change_the_image(tmp_path):
    """Each extension changes the reference image where it should (so a renderer ignoring one
    cannot pass): the lobe the highlight, the falloff every lit pixel, supersampling only the
    pixels at the silhouette."""
    scene, meshes = _sphere()
    write_scene(tmp_path, scene, meshes)
    base = render_hard(scene, tmp_path)
    blinn = render_hard(_sphere(blinn=True)[0], tmp_path)
    assert (np.abs(blinn - base).max(-1) > 1e-2).mean() > 0.02
    quadratic = render_hard(_sphere(attenuation={"quadratic": 1.0})[0], tmp_path)
    assert (np.abs(quadratic - base).max(-1) > 1e-2).mean() > 0.3
    supersampled = render_hard(_sphere(raster={"supersampling": 3})[0], tmp_path)
    changed = np.abs(supersampled - base).max(-1) > 1e-3
    assert 0.02 < changed.mean() < 0.4


# ----------------------------------------------------------------------------- hand-derived


def _one_point_scene(tmp_path, **changes):
    """A light at 45 degrees in the x-z plane at distance 2 from the origin, the eye on +z."""
    light = [math.sqrt(2.0), 0.0, math.sqrt(2.0)]
    scene = scene_dict([("s.obj", {"ambient": 0.0, "diffuse": 0.5, "specular": 1.0,
                                   "shininess": 4.0})],
                       lights=[{"position": light, "intensity": 1.0}], ambient_light=0.0,
                       camera={"eye": [0.0, 0.0, 3.0], "target": [0.0, 0.0, 0.0]}, **changes)
    if "attenuation" in changes or changes.get("attenuation_k", 0) is None:
        del scene["attenuation_k"]
    return diffphong.load_scene(write_scene(tmp_path, scene, {"s.obj": icosphere(0)}))


def _at_origin(scene):
    from diffphong.shading import phong

    p = jnp.zeros((1, 3))
    n = jnp.asarray([[0.0, 0.0, 1.0]])
    v = jnp.asarray([[0.0, 0.0, 1.0]])
    return np.asarray(phong(scene, p, n, v, jnp.zeros((1,), jnp.int32)))[0]


def test_hand_derived_lobes_and_attenuation(tmp_path):
    """N = V = +z, L at 45 degrees: N.L = cos 45, R.V = cos 90 - 45 = 1/sqrt 2, and
    N.H = cos 22.5 (H halves the angle between L and V); at d = 2 the divisor of
    {c 0.5, l 0.25, q 0.125} is 0.5 + 0.5 + 0.5 = 1.5."""
    cos45, cos22 = math.cos(math.pi / 4), math.cos(math.pi / 8)
    att = {"constant": 0.5, "linear": 0.25, "quadratic": 0.125}
    phong = _at_origin(_one_point_scene(tmp_path / "p", attenuation_k=None))
    np.testing.assert_allclose(phong, 0.5 * cos45 + cos45 ** 4, rtol=1e-6)
    blinn_scene = _one_point_scene(tmp_path / "b", attenuation_k=None)
    blinn_scene = eqx.tree_at(lambda s: s.objects[0].material, blinn_scene,
                              dataclasses.replace(blinn_scene.objects[0].material,
                                                  specular_model="blinn"))
    np.testing.assert_allclose(_at_origin(blinn_scene), 0.5 * cos45 + cos22 ** 4, rtol=1e-6)
    general = _one_point_scene(tmp_path / "g", attenuation=att)
    np.testing.assert_allclose(_at_origin(general), (0.5 * cos45 + cos45 ** 4) / 1.5, rtol=1e-6)


# ----------------------------------------------------------------------------- static switches


def _lecture_scene(folder, **extra):
    scene, meshes = _sphere(lights=TWO_LIGHTS)
    scene["image"]["width"], scene["image"]["height"] = 16, 12
    for key, value in extra.items():
        if value is None:
            scene.pop(key, None)
        elif key == "raster":
            scene["raster"] = value
        elif key == "material":
            scene["objects"][0]["material"].update(value)
        else:
            scene[key] = value
    return diffphong.load_scene(write_scene(folder, scene, meshes))


def _jaxpr(scene) -> str:
    scene = render_module.canonicalize(scene)
    caps = render_module.counted_capacities(scene)
    return str(jax.make_jaxpr(lambda s: render_module.render_with_capacities(s, caps)[0])(scene))


def test_defaults_of_the_new_keys_are_the_lecture_program(tmp_path):
    """The new keys at their defaults give the pytree, the jaxpr and the image of a scene
    without them: the extensions compile only where a scene uses them. (The jaxpr of a scene
    without them was also compared with the code before the extensions: identical text.)"""
    old = _lecture_scene(tmp_path / "old")
    explicit = _lecture_scene(tmp_path / "new", attenuation_k=1.0,
                              raster={"mode": "hard", "supersampling": 1},
                              material={"specular_model": "phong"})
    assert jax.tree_util.tree_structure(old) == jax.tree_util.tree_structure(explicit)
    assert old.attenuation is None
    assert _jaxpr(old) == _jaxpr(explicit)
    np.testing.assert_array_equal(np.asarray(diffphong.render(old)),
                                  np.asarray(diffphong.render(explicit)))
    for changed in (dataclasses.replace(old, raster=dataclasses.replace(old.raster,
                                                                         supersampling=2)),
                    eqx.tree_at(lambda s: s.objects[0].material, old, dataclasses.replace(
                        old.objects[0].material, specular_model="blinn"))):
        assert _jaxpr(changed) != _jaxpr(old)


def test_shorthand_equals_general_form(tmp_path):
    """attenuation_k k is {constant k, linear 1}: the same image (to float32 rounding) from
    another program; changing the general form's values does not recompile."""
    short = _lecture_scene(tmp_path / "k", attenuation_k=0.7)
    general = _lecture_scene(tmp_path / "g", attenuation_k=None,
                             attenuation={"constant": 0.7, "linear": 1.0})
    np.testing.assert_allclose(np.asarray(diffphong.render(general)),
                               np.asarray(diffphong.render(short)), rtol=2e-6, atol=1e-7)
    before = TRACE_COUNTS["render"]
    images = [np.asarray(diffphong.render(eqx.tree_at(get, general, jnp.asarray(value))))
              for get, value in ((lambda s: s.attenuation.quadratic, 0.5),
                                 (lambda s: s.attenuation.linear, 0.1),
                                 (lambda s: s.attenuation.constant, 3.0))]
    assert TRACE_COUNTS["render"] == before
    base = np.asarray(diffphong.render(general))
    for image in images:
        assert np.abs(image - base).max() > 1e-3


# ----------------------------------------------------------------------------- file format


def _load(tmp_path, **changes):
    scene, meshes = _sphere()
    for key, value in changes.items():
        if key == "material":
            scene["objects"][0]["material"].update(value)
        elif value is None:
            scene.pop(key, None)
        else:
            scene[key] = value
    return diffphong.load_scene(write_scene(tmp_path, scene, meshes))


def test_new_keys_load_and_round_trip(tmp_path):
    scene = _load(tmp_path, attenuation_k=None, attenuation={"quadratic": 2.0, "linear": 0.5},
                  raster={"mode": "soft", "supersampling": 3},
                  material={"specular_model": "blinn"})
    assert scene.attenuation_k is None
    assert (float(scene.attenuation.constant), float(scene.attenuation.linear),
            float(scene.attenuation.quadratic)) == (0.0, 0.5, 2.0)
    assert scene.raster.supersampling == 3 and scene.sample_width == 3 * scene.width
    assert scene.objects[0].material.specular_model == "blinn"
    out = tmp_path / "saved.json"
    diffphong.save_scene(scene, out)
    data = json.loads(out.read_text())
    assert "attenuation_k" not in data
    assert data["attenuation"] == {"constant": 0.0, "linear": 0.5, "quadratic": 2.0}
    assert data["raster"]["supersampling"] == 3
    assert data["objects"][0]["material"]["specular_model"] == "blinn"
    again = diffphong.load_scene(out)
    assert jax.tree_util.tree_structure(again) == jax.tree_util.tree_structure(scene)
    for a, b in zip(jax.tree_util.tree_leaves(again), jax.tree_util.tree_leaves(scene)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_null_attenuation_is_no_section(tmp_path):
    """`"attenuation": null` is the key left out, also next to attenuation_k."""
    scene, meshes = _sphere()
    scene["attenuation"] = None
    loaded = diffphong.load_scene(write_scene(tmp_path, scene, meshes))
    assert loaded.attenuation is None and float(loaded.attenuation_k) == 1.0


def test_lecture_scene_saves_without_the_new_keys(tmp_path):
    out = tmp_path / "saved.json"
    diffphong.save_scene(_load(tmp_path), out)
    data = json.loads(out.read_text())
    assert "attenuation" not in data and data["attenuation_k"] == 1.0
    assert "supersampling" not in data["raster"]
    assert "specular_model" not in data["objects"][0]["material"]


BAD = {
    "both-attenuation-keys": (dict(attenuation={"quadratic": 1.0}),
                              ["attenuation", "attenuation_k", "one of the two"]),
    "attenuation-all-zero": (dict(attenuation_k=None, attenuation={"linear": 0}),
                             ["attenuation", "all 0"]),
    "attenuation-negative": (dict(attenuation_k=None, attenuation={"quadratic": -1}),
                             ["attenuation.quadratic", "-1", ">= 0"]),
    "attenuation-not-object": (dict(attenuation_k=None, attenuation=2.0),
                               ["attenuation", "expected an object"]),
    "specular-model-unknown": (dict(material={"specular_model": "cook"}),
                               ["objects[0].material.specular_model", "'cook'", "'blinn'"]),
    "supersampling-zero": (dict(raster={"supersampling": 0}),
                           ["raster.supersampling", "integer from 1"]),
    "supersampling-float": (dict(raster={"supersampling": 2.0}),
                            ["raster.supersampling", "expected an integer"]),
    "supersampling-too-many-samples": (dict(raster={"supersampling": 16}, image={
        "width": 2000, "height": 20}), ["raster.supersampling", "32000x320", "16384"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_new_keys_name_file_and_field(tmp_path, case):
    changes, words = BAD[case]
    with pytest.raises(diffphong.DiffphongError) as info:
        _load(tmp_path, **changes)
    message = str(info.value)
    assert str(tmp_path / "scene.json") in message
    for word in words:
        assert word in message, message


# ----------------------------------------------------------------------------- gradients


@pytest.mark.slow  # ~23 s cold: float64 gradcheck of every new leaf (slow step)
def test_gradcheck_new_leaves_hard(tmp_path, x64):
    """Float64 finite differences of the attenuation coefficients, and of the Blinn lobe's
    specular and shininess, through a supersampled hard render of two objects."""
    scene, meshes = _two_objects(raster={"supersampling": 2})
    scene["attenuation"] = GENERAL
    report = diffphong.gradcheck(diffphong.load_scene(write_scene(tmp_path, scene, meshes)),
                                 params=["attenuation", "objects[0].material.shininess",
                                         "objects[0].material.specular"])
    names = {row.parameter for row in report.rows}
    assert {"attenuation.constant", "attenuation.linear", "attenuation.quadratic"} <= names
    assert all(abs(row.reverse) > 1e-6 for row in report.rows), report.table()
    assert report.ok, report.table()


@pytest.mark.slow  # a soft float64 gradient at 2x2 samples: ~27 s cold; in .ci/run's slow step
def test_gradcheck_new_leaves_soft_supersampled(tmp_path, x64):
    """Soft mode with supersampling: the coefficients, the light and the vertices (through the
    coverage of the n x n samples)."""
    scene, meshes = _sphere(blinn=True, attenuation=GENERAL, raster=dict(SOFT, supersampling=2))
    report = diffphong.gradcheck(diffphong.load_scene(write_scene(tmp_path, scene, meshes)),
                                 params=["attenuation", "light_position", "vertices"],
                                 max_elements=3)
    assert report.ok, report.table()


# ----------------------------------------------------------------------------- fitting


def _fit_scene(tmp_path, attenuation, intensity=4.0, name="scene.json"):
    scene, meshes = _sphere(attenuation=attenuation,
                            lights=[{"position": [1.5, 1.2, 2.0], "intensity": intensity}])
    scene["image"]["width"], scene["image"]["height"] = 20, 16
    return diffphong.load_scene(write_scene(tmp_path, scene, meshes, name))


def test_fit_names_of_attenuation(tmp_path):
    import fitting

    general = _fit_scene(tmp_path, {"constant": 0.5, "quadratic": 1.0})
    layout = fitting.make_layout("attenuation_k,attenuation_quadratic", [general])
    assert [u.key for u in layout.units] == ["attenuation_constant", "attenuation_quadratic"]
    assert all(u.log for u in layout.units)
    with pytest.raises(diffphong.DiffphongError, match="named twice"):
        fitting.make_layout("attenuation_k,attenuation_constant", [general])
    with pytest.raises(diffphong.DiffphongError, match="starts at 0.*positive start value"):
        fitting.make_layout("attenuation_linear", [general])
    short = _fit_scene(tmp_path, None, name="short.json")
    assert [u.key for u in fitting.make_layout("attenuation_constant", [short]).units] == [
        "attenuation_k"]
    with pytest.raises(diffphong.DiffphongError, match="linear term is fixed at 1"):
        fitting.make_layout("attenuation_linear", [short])
    none = dataclasses.replace(short, attenuation_k=None)
    with pytest.raises(diffphong.DiffphongError, match="no attenuation"):
        fitting.make_layout("attenuation_quadratic", [none])


@pytest.mark.slow  # ~13 s cold: two fits (slow step)
def test_fit_recovers_attenuation_coefficients(tmp_path, x64):
    """Intensity known: the constant and quadratic terms are recovered from 30% off."""
    import fitting

    truth = _fit_scene(tmp_path, {"constant": 0.5, "quadratic": 1.0})
    target = np.asarray(diffphong.render(truth))
    start = eqx.tree_at(lambda s: (s.attenuation.constant, s.attenuation.quadratic), truth,
                        (jnp.asarray(0.65), jnp.asarray(0.7)))
    result = fitting.fit(start, target, "attenuation_constant,attenuation_quadratic,diffuse")
    assert result.result == "successful", result.message
    np.testing.assert_allclose(float(result.scene.attenuation.constant), 0.5, rtol=1e-5)
    np.testing.assert_allclose(float(result.scene.attenuation.quadratic), 1.0, rtol=1e-5)


def test_lone_quadratic_against_intensity_is_one_number(tmp_path, x64):
    """I / (q d^2): the images fix only I / q, so the pair is reported unidentifiable, in
    words that say so."""
    import fitting

    truth = _fit_scene(tmp_path, {"quadratic": 1.0})
    target = np.asarray(diffphong.render(truth))
    start = eqx.tree_at(lambda s: s.attenuation.quadratic, truth, jnp.asarray(1.3))
    result = fitting.fit(start, target, "light_intensity,attenuation_quadratic")
    assert result.result == "unidentifiable"
    assert result.standard_errors["attenuation_quadratic"] == fitting.UNIDENTIFIABLE
    messages = " ".join(e["message"] for e in result.identifiability["unidentifiable"])
    assert "I / q" in messages and "attenuation_quadratic" in messages
    # the one number the images do fix is recovered
    ratio = np.asarray(result.scene.lights[0].intensity) / float(result.scene.attenuation.quadratic)
    np.testing.assert_allclose(ratio, 4.0, rtol=1e-5)


@pytest.mark.slow  # float64 fit and fit-batch programs: ~31 s cold; in .ci/run's slow step
def test_fit_and_fit_batch_of_supersampled_scenes(tmp_path, x64):
    """A supersampled hard scene is fitted through its shaded and averaged samples (never the
    per-pixel shortcut, which would shade pixel centres): fitting.fit and fitting.fit_batch
    recover the diffuse coefficient and the light of their own renders."""
    import fitting

    scene, meshes = _sphere(attenuation={"quadratic": 1.0}, raster={"supersampling": 2},
                            lights=[{"position": [1.5, 1.2, 2.0], "intensity": 4.0}])
    scene["image"]["width"], scene["image"]["height"] = 16, 12
    truth = diffphong.load_scene(write_scene(tmp_path, scene, meshes))
    truths = [eqx.tree_at(lambda s: s.objects[0].material.diffuse, truth,
                          jnp.asarray(d)) for d in ([0.7, 0.5, 0.3], [0.2, 0.4, 0.6])]
    targets = [np.asarray(diffphong.render(t)) for t in truths]
    starts = [eqx.tree_at(lambda s: (s.objects[0].material.diffuse, s.lights[0].position), t,
                          (t.objects[0].material.diffuse * 1.3, t.lights[0].position * 0.85))
              for t in truths]
    # the samples' view (fit) and the fragments' view (fit_batch) are one model: same cost and
    # Jacobian at the start, where the residuals are far from 0
    layout = fitting.make_layout("diffuse,light_position", [starts[0]])
    ones = np.ones(targets[0].shape)
    views = [fitting.build_problem([starts[0]], [targets[0]], layout, [ones], samples=s)
             for s in (True, False)]
    assert [p.views[0].kind for p in views] == ["samples", "image"]
    theta = jnp.asarray(fitting.to_theta(layout, starts[0]))
    costs = [float(fitting.cost(theta, p)) for p in views]
    assert costs[0] > 1e-3
    np.testing.assert_allclose(costs[0], costs[1], rtol=1e-10)
    jacobians = [np.asarray(fitting.objective.jacobian(theta, p)) for p in views]
    np.testing.assert_allclose(np.linalg.norm(jacobians[0], axis=0),
                               np.linalg.norm(jacobians[1], axis=0), rtol=1e-10)
    single = fitting.fit(starts[0], targets[0], "diffuse,light_position")
    batched = fitting.fit_batch(starts, targets, "diffuse,light_position")
    for result, t in [(single, truths[0])] + list(zip(batched, truths)):
        assert result.result == "successful", result.message
        np.testing.assert_allclose(np.asarray(result.scene.objects[0].material.diffuse),
                                   np.asarray(t.objects[0].material.diffuse), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(result.scene.lights[0].position),
                                   np.asarray(t.lights[0].position), rtol=1e-5)
