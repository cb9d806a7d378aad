"""Gradients of the image against float64 central finite differences, through gradcheck.

`diffphong.gradcheck` compares jax.grad (reverse) and jax.jvp (forward) of a seeded random
pixel-weighted sum of the image with central differences for every floating-point leaf:
material coefficients, shininess, k, light positions and intensities, ambient light,
background, camera eye/target/up/fov/ortho_height/near/far, sigma and gamma (soft), vertex
positions and file normals. Tolerance: |autodiff - fd| <= 1e-7 + 1e-4 * max(|autodiff|, |fd|)
(the loss is a weighted mean of the pixels, of order 0.1; float64 rounding in the difference is
about 1e-10).

Discontinuities: where a perturbation of the camera, a vertex or sigma moves an edge across a
pixel centre (hard mode), or moves a face into or out of a pixel's candidate list (soft mode),
the image jumps and a finite difference is meaningless there. gradcheck masks exactly those
pixels (selected faces differ between x - h and x + h) in both the finite difference and
autodiff; `test_hard_masks_edge_crossings` uses a large step so that masks are non-empty.

The default (fast) tests cover soft mode on one scene; the matrix of scenes (one and two
objects, one and two lights, perspective and orthographic, phong/gouraud/flat, hard and soft)
is marked slow because every scene structure compiles its own gradient (tens of seconds).
"""

import re

import jax
import pytest

import diffphong
from diffphong_apps.cli import main as cli_main
from diffphong.errors import DiffphongError
from diffphong.gradcheck import gradcheck, scene_parameters
from scenes import (icosphere, material, orthographic_camera, perspective_camera,
                    rotation, scene_dict, torus, transformed, uv_sphere, write_scene)

# the second light is kept off the tangent planes of mesh vertices: at N.L = 0 exactly, max(N.L, 0)
# has a kink and the one-sided derivatives differ (the Phong model, not the renderer)
TWO_LIGHTS = [{"position": [2.0, 2.5, 3.0], "intensity": [1.0, 0.6, 0.3]},
              {"position": [-3.0, 0.5, 1.3], "intensity": [0.2, 0.5, 1.2]}]
SOFT = {"mode": "soft", "sigma": 1e-3, "gamma": 1e-2, "faces_per_pixel": 12}
HARD = {"mode": "hard"}


def _one_object(raster, shading, camera, lights, normals=False):
    if normals:  # a UV sphere whose file carries the exact sphere normals (a `normals` leaf)
        v, f = uv_sphere(5, 8)
        meshes = {"sphere.obj": (v, f, v.copy(), "v//vn")}  # corners reference their vn
    else:
        meshes = {"sphere.obj": icosphere(1)}
    scene = scene_dict([("sphere.obj", material())], width=32, height=24, camera=camera,
                       lights=lights, shading=shading, raster=raster)
    return scene, meshes


def _two_objects(raster, shading, camera, lights):
    """A small torus in front of a sphere: occlusion between objects, two materials."""
    meshes = {"sphere.obj": icosphere(1, 0.8),
              "torus.obj": transformed(torus(0.55, 0.18, 10, 6), rotation([1, 0, 0], 60),
                                       (0.3, -0.1, 0.9))}
    scene = scene_dict([("sphere.obj", material()),
                        ("torus.obj", material(ambient=[0.05, 0.1, 0.05], diffuse=[0.2, 0.6, 0.3],
                                               specular=0.8, shininess=60.0))],
                       width=32, height=24, camera=camera, lights=lights, shading=shading,
                       raster=raster)
    return scene, meshes


CASES = {
    # name: (builder, raster, shading, camera, lights)
    "soft-phong-persp-1obj-2lights": (_one_object, SOFT, "phong", perspective_camera(), TWO_LIGHTS),
    "hard-phong-persp-1obj-1light-normals": (lambda *a: _one_object(*a, normals=True), HARD,
                                             "phong", perspective_camera(), None),
    "hard-gouraud-ortho-2obj-1light": (_two_objects, HARD, "gouraud", orthographic_camera(), None),
    "soft-flat-ortho-2obj-2lights": (_two_objects, SOFT, "flat", orthographic_camera(), TWO_LIGHTS),
    "hard-flat-persp-2obj-2lights": (_two_objects, HARD, "flat", perspective_camera(), TWO_LIGHTS),
    "soft-gouraud-persp-2obj-1light": (_two_objects, SOFT, "gouraud", perspective_camera(), None),
    "soft-phong-ortho-1obj-1light-normals": (lambda *a: _one_object(*a, normals=True), SOFT,
                                             "phong", orthographic_camera(), None),
}
FAST = "soft-phong-persp-1obj-2lights"
#: the default run's full check (a hard float64 gradient compiles in a third of a soft one's
#: time); FAST and the rest of the matrix run in the slow step
HARD_FAST = "hard-phong-persp-1obj-1light-normals"


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """Scene files written once per module: the same paths give the same (compiled) structure."""
    root = tmp_path_factory.mktemp("gradient_scenes")
    files = {}
    for name, (build, raster, shading, camera, lights) in CASES.items():
        scene, meshes = build(raster, shading, camera, lights)
        files[name] = write_scene(root / name, scene, meshes)
    return files


def _kind(parameter):
    """A leaf's kind: its name without object and light indices."""
    return re.sub(r"\[\d+\]", "", parameter)


def _kinds(report):
    return {_kind(r.parameter) for r in report.rows}


def _assert_report(report, scene):
    assert report.ok, "\n" + report.table()
    names = {p.name for p in scene_parameters(scene)}
    assert {r.parameter for r in report.rows} == names
    # not vacuous: the image depends on every kind of leaf that it can depend on
    kinds = ["objects.material.diffuse", "lights.position", "lights.intensity", "ambient_light",
             "camera.eye", "camera.target", "objects.mesh.vertices"]
    if (scene.raster.mode, scene.shading, scene.camera.projection) == ("hard", "flat", "perspective"):
        kinds.remove("camera.target")  # a face's colour depends on the eye only: zero is right
    for kind in kinds:
        rows = [r for r in report.rows if _kind(r.parameter) == kind]
        assert max(abs(r.finite_difference) for r in rows) > 1e-5, kind


def _check_case(name, scene_files, **kwargs):
    scene = diffphong.load_scene(scene_files[name])
    report = gradcheck(scene, **kwargs)
    _assert_report(report, scene)
    return scene, report


@pytest.mark.slow  # every leaf of a hard scene in float64 (~25 s cold)
def test_hard_all_leaves(x64, scene_files):
    scene, report = _check_case(HARD_FAST, scene_files)
    assert scene.objects[0].mesh.normals is not None
    assert "objects.mesh.normals" in _kinds(report), sorted(_kinds(report))


@pytest.mark.slow  # the soft float64 gradient of every leaf: ~60 s cold; in .ci/run's slow step
def test_soft_all_leaves(x64, scene_files):
    scene, report = _check_case(FAST, scene_files)
    kinds = _kinds(report)
    assert {"raster.sigma", "raster.gamma", "attenuation_k", "camera.fov_y_deg", "background",
            "objects.material.specular", "objects.material.shininess",
            "objects.material.ambient"} <= kinds
    # soft mode: the silhouette moves the image, so the background colour and sigma matter
    by_name = {(r.parameter, r.element): r for r in report.rows}
    assert abs(by_name[("raster.sigma", ())].finite_difference) > 1e-3
    assert abs(by_name[("background", (0,))].finite_difference) > 1e-2


@pytest.mark.slow  # ~30 s cold; in .ci/run's slow step
def test_report_matches_hand_finite_difference(x64, scene_files):
    """The report's numbers are what they claim: one element recomputed here by hand."""
    import equinox as eqx
    import jax.numpy as jnp
    from diffphong.gradcheck import default_loss

    scene = diffphong.load_scene(scene_files[FAST])
    report = gradcheck(scene, params=["objects[0].material.diffuse", "light_position"])
    assert {r.parameter for r in report.rows} == {"objects[0].material.diffuse",
                                                  "lights[0].position", "lights[1].position"}
    loss = default_loss(scene)
    h = 1e-6  # eps * max(1, |x|) with x = 1.0
    get = lambda s: s.lights[1].position
    plus = eqx.tree_at(get, scene, get(scene).at[2].add(h))
    minus = eqx.tree_at(get, scene, get(scene).at[2].add(-h))
    fd = float(loss(diffphong.render(plus)) - loss(diffphong.render(minus))) / (2 * h)
    row = next(r for r in report.rows if r.parameter == "lights[1].position" and r.element == (2,))
    assert row.finite_difference == pytest.approx(fd, rel=1e-6)
    grad = jax.grad(lambda s: loss(diffphong.render(s)), allow_int=True)(scene)
    assert row.reverse == pytest.approx(float(grad.lights[1].position[2]), rel=1e-9)
    assert row.forward == pytest.approx(row.reverse, rel=1e-8)
    assert abs(fd) > 1e-4
    assert jnp.isfinite(fd)


def test_checker_can_fail(x64, scene_files):
    """With zero tolerance no finite difference equals autodiff exactly: every row fails."""
    scene = diffphong.load_scene(scene_files[HARD_FAST])
    report = gradcheck(scene, params=["diffuse"], rtol=0.0, atol=0.0)
    assert not report.ok and len(report.failures) == 3
    assert "FAIL" in report.table()


def test_refuses_float32(scene_files):
    assert not jax.config.read("jax_enable_x64")
    scene = diffphong.load_scene(scene_files[FAST])
    with pytest.raises(DiffphongError, match="float64"):
        gradcheck(scene)


def test_unknown_parameter(x64, scene_files):
    scene = diffphong.load_scene(scene_files[FAST])
    with pytest.raises(DiffphongError, match="unknown parameter 'colour'.*camera.eye"):
        gradcheck(scene, params=["colour"])


def test_command_line(x64, scene_files, capsys):
    path = str(scene_files[HARD_FAST])
    assert cli_main(["--no-compile-cache", "gradcheck", path, "--params", "diffuse,eye"]) == 0
    out = capsys.readouterr().out
    assert "camera.eye" in out and "objects[0].material.diffuse" in out
    assert "6 of 6 checks ok" in out
    assert cli_main(["--no-compile-cache", "gradcheck", path, "--params", "eye", "--tol", "0",
                     "--atol", "0"]) == 1
    assert "0 of 3 checks ok" in capsys.readouterr().out
    assert cli_main(["--no-compile-cache", "gradcheck", path, "--params", "nope"]) == 2
    assert "error: gradcheck: unknown parameter 'nope'" in capsys.readouterr().err
    assert cli_main(["--no-compile-cache", "gradcheck", path, "--eps", "0"]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in CASES if n not in (FAST, HARD_FAST)])
def test_scene_matrix(x64, scene_files, name):
    scene, report = _check_case(name, scene_files)
    if scene.objects[0].mesh.normals is not None:
        assert "objects.mesh.normals" in _kinds(report)


@pytest.mark.slow
def test_hard_masks_edge_crossings(x64, scene_files):
    """A step of 1e-3 moves edges across pixel centres: those pixels are masked (and only
    those), and on the rest autodiff still matches (truncation error ~ h^2, rtol 1e-3)."""
    scene = diffphong.load_scene(scene_files["hard-flat-persp-2obj-2lights"])
    report = gradcheck(scene, params=["eye", "vertices", "diffuse"], eps=1e-3, rtol=1e-3,
                       atol=1e-6)
    assert report.ok, "\n" + report.table()
    geometric = [r for r in report.rows if not r.parameter.endswith("diffuse")]
    assert max(r.masked_pixels for r in geometric) > 0
    assert all(r.masked_pixels == 0 for r in report.rows if r.parameter.endswith("diffuse"))
    # without the mask the same step would not match: an edge crossing is an O(1) jump
    masked = max(geometric, key=lambda r: r.masked_pixels)
    assert masked.masked_pixels < scene.width * scene.height // 4


@pytest.mark.slow
def test_detects_a_wrong_gradient(x64, scene_files):
    """A loss whose custom derivative is off by 10% fails the check, and the same loss with its
    true derivative passes. Reverse mode only (a wrong JVP reaches jax.grad through its
    transpose): each gradcheck then compiles one gradient, not a gradient and a JVP."""
    import jax.numpy as jnp

    @jax.custom_jvp
    def wrong(image):
        return jnp.sum(image * image)

    @wrong.defjvp
    def _wrong_jvp(primals, tangents):
        (image,), (t,) = primals, tangents
        return wrong(image), 1.1 * jnp.sum(2 * image * t)

    scene = diffphong.load_scene(scene_files[FAST])
    bad = gradcheck(scene, loss=wrong, params=["diffuse", "eye"], mode="reverse")
    assert len(bad.failures) == len(bad.rows) == 6
    good = gradcheck(scene, loss=lambda image: jnp.sum(image * image), params=["diffuse", "eye"],
                     mode="reverse")
    assert good.ok, "\n" + good.table()
