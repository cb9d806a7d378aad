"""Numerical stability on hard cases, in float32 and float64: finite images and finite gradients
(jax.grad of a pixel-weighted loss with respect to the whole Scene: every float leaf), and
float32 agreeing with float64 where a finite answer exists.

One scene structure holds every hard geometry at once (so that each mode and precision compiles
once): a sphere, two zero-area faces (a repeated vertex, three collinear vertices), a face seen
edge-on from the base camera, and a stack of 16 overlapping quads (more than faces_per_pixel) in
front of the sphere. The cases change only leaf values: shininess 0.5, 1 and 1e4; a light exactly
on the surface (at a mesh vertex) with k = 0; a light at the eye looking head-on at the sphere;
the whole scene translated 1e4 units away; the camera 1e4 units away with a narrow field of view;
the camera inside the sphere; the meshes wholly behind the camera; sigma = gamma = 1e-9 (soft).

Agreement: float32 against float64 run on exactly the float32 inputs (so that what is measured
is the renderer's rounding, not the rounding of the scene's numbers: at 1e4 units float32 holds
positions to about 1e-3), for every case, the degenerate limits included (with the blend taken
relative to its heaviest term, sigma = gamma = 1e-9 and the light on the surface with k = 0 agree
as well as the rest):
- images: at most 2% of pixels differ by more than 1e-4 (2e-3 in the two 1e4 cases, where
  float32 positions and depths keep about 1e-3 of absolute precision; a pixel centre on an edge
  may pick another face in float32) and none by more than 5e-3 (measured: at most 1.3e-3, in
  the 1e4 cases; elsewhere below 1e-4);
- gradients: for every leaf, |g32 - g64| <= 0.02 * |g64| + 1e-4 * (largest |g64| of the case)
  (1e-3 * largest in the two 1e4 cases), norms over the leaf's elements. Not compared: soft
  mode with the camera 1e4 away, where a float32 depth (~1e4, good to ~1e-3) normalized over the
  10-unit near-far range and divided by gamma = 1e-4 is good to only about 1 in the exponent of
  the soft z-buffer: its sigma and gamma gradients differ by O(1) (only finite is checked) (measured: at most 1e-2 relative, gamma in the 1e4 cases;
  elsewhere below 2e-4).
"""

import json
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong
from diffphong.raster import Capacities
import reference
from scenes import icosphere, material, scene_dict, write_scene

EYE = np.array([0.0, 0.3, 3.5])
FAR = 10.0
# generous static capacities: the cases move everything into a few tiles or out of view, and a
# traced gradient cannot grow capacities (see render.py); 3 pieces x 132 faces x 12 tiles < 8192
CAPS = Capacities(pairs=8192, per_tile=512)


def _junk_mesh():
    """Zero-area faces, an edge-on face and 16 overlapping quads: (vertices, faces)."""
    v, f = [], []

    def add(points, faces):
        base = len(v)
        v.extend(points)
        f.extend([[base + i for i in face] for face in faces])

    add([[-0.9, -0.6, 1.2], [-0.6, -0.6, 1.2]], [[0, 1, 1]])  # repeated vertex
    add([[0.6, -0.6, 1.2], [0.8, -0.5, 1.2], [1.0, -0.4, 1.2]], [[0, 1, 2]])  # collinear
    d1 = np.array([0.55, -0.2, -3.5])  # edge-on: the plane through the eye spanned by d1 and y
    add([EYE + 0.7 * d1, EYE + 0.9 * d1, EYE + 0.8 * d1 + [0.0, 0.3, 0.0]], [[0, 1, 2]])
    for i in range(16):  # overlapping quads, 0.01 apart in depth, facing the camera
        z = 1.3 + 0.01 * i
        add([[-0.3, 0.1, z], [-0.1, 0.1, z], [-0.1, 0.3, z], [-0.3, 0.3, z]], [[0, 1, 2], [0, 2, 3]])
    return np.asarray(v, float), np.asarray(f)


def write_stability_scene(folder):
    camera = {"eye": EYE.tolist(), "target": [0.0, 0.0, 0.0], "up": [0, 1, 0],
              "projection": "perspective", "fov_y_deg": 40.0, "near": 0.1, "far": FAR}
    scene = scene_dict([("sphere.obj", material()), ("junk.obj", material(diffuse=0.6))],
                       width=32, height=24, camera=camera,
                       raster={"mode": "soft", "sigma": 1e-4, "gamma": 1e-4, "faces_per_pixel": 8})
    return write_scene(folder, scene, {"sphere.obj": icosphere(1), "junk.obj": _junk_mesh()})


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return write_stability_scene(tmp_path_factory.mktemp("stability"))


def _set(scene, get, value):
    return eqx.tree_at(get, scene, jnp.asarray(value, dtype=get(scene).dtype))


def _shininess(value):
    return lambda s: eqx.tree_at(lambda q: (q.objects[0].material.shininess,
                                            q.objects[1].material.shininess), s,
                                 (jnp.asarray(value, s.objects[0].material.shininess.dtype),) * 2)


def _translated(s):
    off = np.full(3, 1.0e4)
    for i in range(len(s.objects)):
        s = _set(s, lambda q, i=i: q.objects[i].mesh.vertices,
                 np.asarray(s.objects[i].mesh.vertices, np.float64) + off)
    s = _set(s, lambda q: q.lights[0].position, np.asarray(s.lights[0].position, np.float64) + off)
    s = _set(s, lambda q: q.camera.eye, EYE + off)
    return _set(s, lambda q: q.camera.target, off)


def _far_camera(s):
    s = _set(s, lambda q: q.camera.eye, [0.0, 0.3, 1.0e4])
    s = _set(s, lambda q: q.camera.near, 1.0e4 - 5.0)
    s = _set(s, lambda q: q.camera.far, 1.0e4 + 5.0)
    return _set(s, lambda q: q.camera.fov_y_deg, 2 * np.degrees(np.arctan(1.5 / 1.0e4)))


def _light_on_surface(s):
    vertex = np.asarray(s.objects[0].mesh.vertices[25], np.float64)  # the front pole (0, 0, 1)
    s = _set(s, lambda q: q.lights[0].position, vertex)
    return _set(s, lambda q: q.attenuation_k, 0.0)


def _light_at_eye(s):
    s = _set(s, lambda q: q.lights[0].position, EYE)
    return _set(s, lambda q: q.camera.target, [0.0, 0.3, 0.0])  # head-on at the sphere's front


def _inside(s):
    s = _set(s, lambda q: q.camera.eye, [0.0, 0.0, 0.2])
    return _set(s, lambda q: q.camera.target, [0.0, 0.0, 5.0])


def _behind(s):
    return _set(s, lambda q: q.camera.target, EYE + [0.0, 0.0, 1.0])  # looking away from all


def _tiny_sigma_gamma(s):
    s = _set(s, lambda q: q.raster.sigma, 1e-9)
    return _set(s, lambda q: q.raster.gamma, 1e-9)


CASES = {
    "base": lambda s: s,
    "shininess-0.5": _shininess(0.5),
    "shininess-1": _shininess(1.0),
    "shininess-1e4": _shininess(1.0e4),
    "light-on-surface-k0": _light_on_surface,
    "light-at-eye-head-on": _light_at_eye,
    "translated-1e4": _translated,
    "camera-1e4-away": _far_camera,
    "camera-inside-mesh": _inside,
    "mesh-behind-camera": _behind,
    "sigma-gamma-1e-9": _tiny_sigma_gamma,
}


def _loss(scene, weights):
    image = diffphong.render(scene, capacities=CAPS)
    return jnp.sum(weights * image), image


_value_and_grad = eqx.filter_jit(jax.value_and_grad(_loss, has_aux=True, allow_int=True))


def _run(path, mode, inputs=None):
    """Renders every case: {case: (image, grad leaves, input leaves)} as NumPy.

    Without `inputs`, in float32; with `inputs` (the float32 run's input leaves), in float64 on
    exactly those values, so that the comparison measures the renderer's rounding, not the
    rounding of the scene's numbers to float32 (1e-3 at 1e4 units).
    """
    import dataclasses

    x64 = inputs is not None
    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", x64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the degenerate faces are reported, and kept
            scene = diffphong.load_scene(path)
        scene = dataclasses.replace(scene, raster=dataclasses.replace(scene.raster, mode=mode))
        dtype = jnp.float64 if x64 else jnp.float32
        # the same weights in both precisions (jax.random draws differently per dtype)
        weights = jnp.asarray(np.random.default_rng(1).uniform(size=(24, 32, 3)) / (24 * 32 * 3),
                              dtype)
        out = {}
        for name, change in CASES.items():
            if mode == "hard" and name == "sigma-gamma-1e-9":
                continue
            if x64:
                treedef = jax.tree_util.tree_structure(scene)
                case = jax.tree_util.tree_unflatten(
                    treedef, [jnp.asarray(x, jnp.float64) if np.issubdtype(np.asarray(x).dtype,
                                                                            np.floating) else x
                              for x in inputs[name]])
            else:
                case = change(scene)
            (_, image), grad = _value_and_grad(case, weights)
            out[name] = (np.asarray(image, np.float64),
                         [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(grad)
                          if eqx.is_inexact_array(x)],
                         [np.asarray(x) for x in jax.tree_util.tree_leaves(case)])
        return out
    finally:
        jax.config.update("jax_enable_x64", previous)


@pytest.fixture(scope="module", params=["hard", pytest.param("soft", marks=pytest.mark.slow)])
def results(request, scene_file):
    mode = request.param
    r32 = _run(scene_file, mode)
    return mode, r32, _run(scene_file, mode, {name: r[2] for name, r in r32.items()})


def test_finite(results):
    mode, r32, r64 = results
    for precision, res in (("float32", r32), ("float64", r64)):
        for name, (image, leaves, _) in res.items():
            assert np.all(np.isfinite(image)), (mode, precision, name, "image")
            for i, g in enumerate(leaves):
                assert np.all(np.isfinite(g)), (mode, precision, name, f"gradient leaf {i}")


def test_float32_agrees_with_float64(results):
    mode, r32, r64 = results
    for name in r64:
        (im32, g32, _), (im64, g64, _) = r32[name], r64[name]
        diff = np.abs(im32 - im64).max(-1)
        # 1e4 away: float32 positions and depths keep ~1e-3 of absolute precision there (and
        # over the far camera's 10-unit depth range zn / gamma is then good to about 1)
        threshold = 2e-3 if name in ("translated-1e4", "camera-1e4-away") else 1e-4
        assert np.mean(diff > threshold) <= 0.02, (mode, name, np.sort(diff.ravel())[-20:])
        assert diff.max() <= 5e-3, (mode, name, diff.max())
        if mode == "soft" and name == "camera-1e4-away":
            continue  # gradients ill-conditioned in float32 there: see the module docstring
        scale = max(np.linalg.norm(g) for g in g64)
        floor = 1e-3 if name in ("translated-1e4", "camera-1e4-away") else 1e-4
        for i, (a, b) in enumerate(zip(g32, g64)):
            err = np.linalg.norm(a - b)
            assert err <= 0.02 * np.linalg.norm(b) + floor * scale, (mode, name, i, err,
                                                                     np.linalg.norm(b))


def test_cases_are_what_they_claim(results):
    """The cases do reach their hard regimes (so that the finite checks above mean something)."""
    mode, _, r64 = results
    base = r64["base"][0]
    background = np.array([0.05, 0.1, 0.15])
    assert np.mean(np.abs(base - background).max(-1) > 1e-3) > 0.3  # the sphere is in view
    # behind the camera: nothing is drawn, the image is the background and no vertex matters
    behind_image = r64["mesh-behind-camera"][0]
    assert np.allclose(behind_image, background, atol=1e-12)
    # head-on with shininess 1e4 would be a point; here the highlight at the eye is bright
    assert r64["light-at-eye-head-on"][0].max() > base.max() * 0.9
    # 1e4-translated: the same picture as the base scene (translation invariance; the inputs
    # hold float32-rounded positions, ~1e-3 off at 1e4, so a few edge pixels may differ)
    shift = np.abs(r64["translated-1e4"][0] - base).max(-1)
    assert np.mean(shift > 1e-2) <= 0.02 and np.median(shift) < 1e-3


# ----------------------------------------------------------------------------- shadows


# the soft search's nearer binnings report their wide triangles times 4 and 8 (SOFT_SHARES):
# the light inside the sphere needs 872 (the padded scene)
SHADOW_CAPS = Capacities(pairs=8192, per_tile=512, shadow_pairs=1 << 18, shadow_wide=1024,
                         shadow_slots=1 << 14)


def write_shadow_scene(folder):
    """A coarse sphere (80 faces: its terminator shadows itself) standing on a floor that
    touches its lowest vertex, zero-area faces beside it, shadows on."""
    sphere = icosphere(1, 0.6)
    bottom = float(sphere[0][:, 1].min())
    floor = np.array([[-2.0, bottom, -2.0], [2.0, bottom, -2.0], [2.0, bottom, 2.0],
                      [-2.0, bottom, 2.0]]), np.array([[0, 2, 1], [0, 3, 2]])
    camera = {"eye": [0.0, 1.2, 3.2], "target": [0.0, -0.2, 0.0], "fov_y_deg": 40.0,
              "near": 0.1, "far": FAR}
    scene = scene_dict([("sphere.obj", material()), ("floor.obj", material(diffuse=0.5)),
                        ("junk.obj", material(diffuse=0.6))],
                       width=24, height=20, camera=camera,
                       lights=[{"position": [1.2, 2.2, 1.0], "intensity": 4.0}],
                       raster={"mode": "soft", "sigma": 1e-4, "gamma": 1e-3,
                               "faces_per_pixel": 4},
                       shadows={"width": 1e-4})
    # faces of exactly zero area (a repeated vertex; all three at one point, as padding makes
    # them); collinear corners are the rasterizer's case above: rounded in float32 to a sliver
    # of nonzero area, the camera draws them in soft mode, and float64 does not
    junk = np.concatenate([_junk_mesh()[0][:2], [[0.0, 0.0, 0.0]]]), \
        np.array([[0, 1, 1], [2, 2, 2]])
    return write_scene(folder, scene, {"sphere.obj": sphere, "floor.obj": floor,
                                       "junk.obj": junk}), bottom


#: the light inside the floor: the floor is edge-on from it, and whether a ray from a point
#: just above the floor meets the floor is decided by rounding (measured, hard mode: 1.0% of
#: pixels differ between float32 and float64 by more than 1e-4, at most by 2.0e-2); 1e-3 above
#: the floor (grazing) they agree (at most 5.8e-5)
EDGE_ON = ("light-on-floor",)


def _pixels_on_faces_around(path, corner):
    """(H, W) bool, by the reference ray caster: the pixels whose visible face has `corner` as
    a vertex. With the light at that vertex these faces are edge-on from it: the ray from a
    point of one to the light lies in its plane (by the page it meets the face itself, which
    Moller-Trumbore's determinant, rounding there, decides), so in hard mode whether such a
    pixel is lit is decided by rounding (measured: 1 of the 4 pixels, lit in float32 only, by
    0.23, on CI and here)."""
    scene = reference.parse_scene(json.loads(path.read_text()), path.parent)
    camera, triangles = scene.camera, scene.triangles
    origins, directions = camera.rays(1)
    nearest, _ = reference._intersect(origins, directions, triangles, camera.near, camera.far)
    around = (np.abs(triangles - np.asarray(corner)).max(-1) < 1e-6).any(-1)
    return ((nearest >= 0) & around[np.maximum(nearest, 0)]).reshape(camera.height, camera.width)


def _light_at(position, k=None):
    def change(s):
        s = _set(s, lambda q: q.lights[0].position, position)
        return s if k is None else _set(s, lambda q: q.attenuation_k, k)
    return change


def _shadow_cases(scene, bottom):
    vertex = np.asarray(scene.objects[0].mesh.vertices[0], np.float64)
    return {
        "base": lambda s: s,
        "light-on-sphere-vertex-k0": _light_at(vertex, 0.0),
        "light-inside-sphere": _light_at([0.0, 0.0, 0.0]),
        "light-on-floor": _light_at([1.0, bottom, 0.7], 0.0),
        "grazing-floor": _light_at([3.0, bottom + 1e-3, 0.5]),
        "unlit": lambda s: _set(s, lambda q: q.lights[0].intensity, [0.0, 0.0, 0.0]),
    }


def _shadow_run(path, bottom, mode, x64):
    import dataclasses

    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", x64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the degenerate faces are reported, and kept
            scene = diffphong.load_scene(path)
        scene = dataclasses.replace(scene, raster=dataclasses.replace(scene.raster, mode=mode))
        dtype = jnp.float64 if x64 else jnp.float32
        weights = jnp.asarray(np.random.default_rng(2).uniform(size=(20, 24, 3)) / 1440, dtype)
        loss = lambda s, w: (jnp.sum(w * diffphong.render(s, capacities=SHADOW_CAPS)),)
        grad = eqx.filter_jit(jax.value_and_grad(lambda s, w: loss(s, w)[0], allow_int=True))
        image = eqx.filter_jit(lambda s: diffphong.render(s, capacities=SHADOW_CAPS))
        out = {}
        for name, change in _shadow_cases(scene, bottom).items():
            case = change(scene)
            _, g = grad(case, weights)
            out[name] = (np.asarray(image(case), np.float64),
                         [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(g)
                          if eqx.is_inexact_array(x)])
        return out
    finally:
        jax.config.update("jax_enable_x64", previous)


@pytest.mark.slow  # hard ~60 s, soft ~4 min cold
@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_shadow_hard_cases_finite(tmp_path, mode):
    """Shadows on hard cases: a light on a surface (a sphere vertex, with k = 0, and inside the
    floor), inside the closed sphere, grazing the floor; the floor touching the sphere; the
    coarse sphere's own terminator; zero-area faces. Images and gradients (every leaf) finite
    in float32 and float64, and the two precisions agree on the image (as above: at most 2% of
    pixels by more than 1e-4, none by more than 5e-3) except where the light lies in the
    floor's plane (`EDGE_ON`) and, in hard mode, on the faces around the vertex that holds the
    light (`_pixels_on_faces_around`). A light inside the closed sphere reaches nothing outside it in
    hard mode (the image is that of the unlit scene); in soft mode only through the seams."""
    path, bottom = write_shadow_scene(tmp_path)
    runs = {x64: _shadow_run(path, bottom, mode, x64) for x64 in (False, True)}
    for x64, res in runs.items():
        for name, (image, leaves) in res.items():
            assert np.all(np.isfinite(image)), (mode, x64, name, "image")
            for i, g in enumerate(leaves):
                assert np.all(np.isfinite(g)), (mode, x64, name, f"gradient leaf {i}")
    edge_on = _pixels_on_faces_around(path, icosphere(1, 0.6)[0][0])
    assert 0 < edge_on.sum() <= 8, edge_on.sum()  # the case does light its faces edge-on
    for name in runs[True]:
        diff = np.abs(runs[False][name][0] - runs[True][name][0]).max(-1)
        if name in EDGE_ON:
            continue
        if mode == "hard" and name == "light-on-sphere-vertex-k0":
            diff = diff[~edge_on]
        assert np.mean(diff > 1e-4) <= 0.02 and diff.max() <= 5e-3, (mode, name, diff.max())
    res = runs[True]
    inside = np.abs(res["light-inside-sphere"][0] - res["unlit"][0]).max(-1)
    if mode == "hard":
        assert inside.max() < 1e-12
    else:  # soft: light leaks through the sphere's seams (docs/SCENE_FORMAT.md): two faces
        # sharing an edge each cover about half, and (1 - 1/2)^2 = 1/4 gets through
        assert np.median(inside) < 1e-12 and inside.max() < 0.3, inside.max()
    assert np.abs(res["base"][0] - res["unlit"][0]).max() > 0.05  # the base scene is lit
