"""Hard cases stay finite: many random scenes rendered and differentiated, no NaN or inf.

Each scene is drawn at random: camera (anywhere around the mesh, sometimes inside it or with
the near plane cutting it, perspective or orthographic, any up vector that defines a view),
materials (shininess from 0.05 to 1e4), lights (sometimes on the surface, k = 0 included),
soft-raster sigma and gamma over five decades, and meshes whose vertices are moved at random,
some collapsed onto each other or onto a line (zero-area faces). For each, the image and
`jax.grad` of a loss with respect to the whole scene (every floating-point leaf: vertices,
normals, camera, lights, materials, k, sigma, gamma) must be finite.

What fixes a compiled function (shading, raster mode, projection, culling, null k, the number
of lights and objects, mesh connectivity) takes a few values, cycled over STRUCTURES; all the
rest varies per scene, so 10,000 scenes cost a dozen compilations.

    python -m tests.test_random_scenes --count 10000      # the benchmark of BENCHMARKS.md
    pytest -m slow tests/test_random_scenes.py            # fewer scenes, same checks
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import sys
import tempfile
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import scenes  # noqa: E402

from diffphong import Capacities, render, scene_from_dict  # noqa: E402

WIDTH, HEIGHT = 16, 12


@dataclasses.dataclass(frozen=True)
class Structure:
    shading: str
    mode: str
    projection: str
    cull: bool
    attenuation: bool  # False: attenuation_k null
    lights: int
    mesh: str  # template name
    objects: int


def _structures() -> list[Structure]:
    """Every shading x raster mode x projection once, the other choices rotating."""
    meshes = ("sphere", "torus", "soup", "plane")
    out = []
    combos = itertools.product(("phong", "gouraud", "flat"), ("hard", "soft"),
                               ("perspective", "orthographic"))
    for i, (shading, mode, projection) in enumerate(combos):
        out.append(Structure(shading, mode, projection, cull=i % 2 == 0,
                             attenuation=i % 3 != 0, lights=1 + i % 2, mesh=meshes[i % 4],
                             objects=2 if i % 5 == 0 else 1))
    return out


STRUCTURES = _structures()


def _templates(rng) -> dict:
    """Mesh connectivity per template (vertices are redrawn per scene)."""
    soup_vertices = rng.uniform(-1, 1, (30, 3))
    soup_faces = rng.integers(0, 30, (24, 3))
    soup_faces[:3] = [[0, 0, 1], [2, 2, 2], [3, 4, 3]]  # degenerate by connectivity
    return {"sphere": scenes.icosphere(1), "torus": scenes.torus(n_major=8, n_minor=4),
            "soup": (soup_vertices, soup_faces), "plane": scenes.grid_plane(cells=2)}


def _base_scene(structure: Structure, folder: str, templates) -> object:
    """A valid scene of `structure` loaded through the loader (values redrawn later)."""
    objects = []
    for j in range(structure.objects):
        name = f"{structure.mesh}.obj"
        scenes.write_obj(os.path.join(folder, name), *templates[structure.mesh])
        objects.append((name, scenes.material()))
    camera = (scenes.perspective_camera() if structure.projection == "perspective"
              else scenes.orthographic_camera())
    lights = [{"position": [2.0, 2.0 - i, 3.0], "intensity": 1.0} for i in range(structure.lights)]
    data = scenes.scene_dict(objects, width=WIDTH, height=HEIGHT, camera=camera, lights=lights,
                             shading=structure.shading, cull_backfaces=structure.cull,
                             raster={"mode": structure.mode, "faces_per_pixel": 4})
    data["attenuation_k"] = 1.0 if structure.attenuation else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the soup's degenerate faces
        return scene_from_dict(data, os.path.join(folder, "scene.json"))


def _loguniform(rng, lo, hi, size=None):
    return np.exp(rng.uniform(math.log(lo), math.log(hi), size))


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _camera(rng, cam):
    target = rng.normal(scale=0.3, size=3)
    eye = target + _unit(rng) * _loguniform(rng, 0.3, 10.0)  # sometimes inside the mesh
    forward = (target - eye) / np.linalg.norm(target - eye)
    while True:
        up = _unit(rng)
        if np.linalg.norm(np.cross(forward, up)) > 0.05:
            break
    near = _loguniform(rng, 1e-3, 2.0)
    far = near * _loguniform(rng, 1.5, 1e4)
    return dataclasses.replace(
        cam, eye=_like(cam.eye, eye), target=_like(cam.target, target), up=_like(cam.up, up),
        fov_y_deg=_like(cam.fov_y_deg, rng.uniform(5.0, 150.0)),
        ortho_height=_like(cam.ortho_height, _loguniform(rng, 0.1, 10.0)),
        near=_like(cam.near, near), far=_like(cam.far, far))


def _vertices(rng, vertices):
    v = np.asarray(vertices, np.float64) * _loguniform(rng, 0.2, 3.0)
    v = v + rng.normal(scale=rng.choice([0.0, 0.02, 0.3]), size=v.shape)
    n = len(v)
    if rng.random() < 0.3:  # collapse some vertices onto others: zero-area faces
        k = rng.integers(1, max(2, n // 4))
        v[rng.integers(0, n, k)] = v[rng.integers(0, n, k)]
    if rng.random() < 0.2:  # flatten everything onto a line
        direction = _unit(rng)
        v = np.outer(v @ direction, direction)
    return v


def _light(rng, light, surface_points):
    if rng.random() < 0.15:  # exactly on a vertex of the surface: d = 0
        position = surface_points[rng.integers(0, len(surface_points))]
    else:
        position = _unit(rng) * _loguniform(rng, 0.05, 30.0)
    intensity = rng.uniform(0.0, 3.0, 3) if rng.random() < 0.8 else np.zeros(3)
    return dataclasses.replace(light, position=_like(light.position, position),
                               intensity=_like(light.intensity, intensity))


def _material(rng, material):
    colour = lambda: rng.uniform(0, 1, 3) * (rng.random() < 0.9)  # noqa: E731
    return dataclasses.replace(
        material, ambient=_like(material.ambient, colour()),
        diffuse=_like(material.diffuse, colour()), specular=_like(material.specular, colour()),
        shininess=_like(material.shininess, _loguniform(rng, 0.05, 1e4)))


def _like(leaf, value):
    return jnp.asarray(value, dtype=leaf.dtype)


def random_scene(rng, base):
    """`base` with every value redrawn; the structure is unchanged."""
    objects = []
    for obj in base.objects:
        vertices = _vertices(rng, obj.mesh.vertices)
        mesh = dataclasses.replace(obj.mesh, vertices=_like(obj.mesh.vertices, vertices))
        objects.append(dataclasses.replace(obj, mesh=mesh,
                                           material=_material(rng, obj.material)))
    points = np.asarray(objects[0].mesh.vertices)
    k = None
    if base.attenuation_k is not None:
        k = _like(base.attenuation_k, 0.0 if rng.random() < 0.3 else _loguniform(rng, 1e-4, 10))
    raster = dataclasses.replace(base.raster,
                                 sigma=_like(base.raster.sigma, _loguniform(rng, 1e-7, 1e-2)),
                                 gamma=_like(base.raster.gamma, _loguniform(rng, 1e-6, 1e-1)))
    return dataclasses.replace(
        base, background=_like(base.background, rng.uniform(0, 1, 3)),
        camera=_camera(rng, base.camera),
        ambient_light=_like(base.ambient_light, rng.uniform(0, 1, 3)),
        lights=tuple(_light(rng, light, points) for light in base.lights),
        attenuation_k=k, raster=raster, objects=tuple(objects))


def _max_capacities(scene) -> Capacities:
    """Capacities no scene of this structure can exceed (every clipped piece in every tile),
    so that one compiled gradient serves every scene of the structure."""
    from diffphong.raster import TILE

    pieces = 2 * scene.num_faces
    tiles = math.ceil(WIDTH / TILE) * math.ceil(HEIGHT / TILE)
    pow2 = lambda n: 1 << max(0, (n - 1).bit_length())  # noqa: E731
    caps = Capacities(pairs=pow2(pieces * tiles), per_tile=pow2(pieces))
    # clip: faces may cross the near or far plane in any scene (a field of newer renderers)
    return caps._replace(clip=True) if "clip" in Capacities._fields else caps


@eqx.filter_jit
def _image_and_grad(scene, caps, weights):
    def loss(s):
        image = render(s, capacities=caps)
        return jnp.mean((image - 0.5) ** 2) + jnp.sum(weights * image), image

    (value, image), grads = jax.value_and_grad(loss, has_aux=True, allow_int=True)(scene)
    return value, image, grads


def _non_finite(tree) -> list[str]:
    bad = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        if eqx.is_inexact_array(leaf) and not bool(jnp.all(jnp.isfinite(leaf))):
            bad.append(jax.tree_util.keystr(path))
    return bad


def run(count: int, seed: int = 0, progress=None) -> dict:
    """Renders and differentiates `count` random scenes; returns the counts and failures."""
    rng = np.random.default_rng(seed)
    templates = _templates(rng)
    failures, per_structure = [], {}
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        bases = [_base_scene(s, folder, templates) for s in STRUCTURES]
        caps = [_max_capacities(b) for b in bases]
        weights = jnp.asarray(rng.uniform(-1, 1, (HEIGHT, WIDTH, 3)), dtype=jnp.float32)
        for i in range(count):
            k = i % len(STRUCTURES)
            scene = random_scene(rng, bases[k])
            t = time.perf_counter()
            value, image, grads = _image_and_grad(scene, caps[k], weights)
            bad = _non_finite({"loss": value, "image": image, "grad": grads})
            seconds = time.perf_counter() - t
            stats = per_structure.setdefault(k, {"scenes": 0, "first_seconds": seconds})
            stats["scenes"] += 1
            if bad:
                failures.append({"index": i, "structure": dataclasses.asdict(STRUCTURES[k]),
                                 "non_finite": bad[:8]})
            if progress and (i + 1) % progress == 0:
                print(f"{i + 1}/{count} scenes, {len(failures)} failures, "
                      f"{time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    return {"count": count, "seed": seed, "failures": failures,
            "structures": len(STRUCTURES), "image": f"{WIDTH}x{HEIGHT}",
            "wall_seconds": time.perf_counter() - start,
            "first_call_seconds": sum(s["first_seconds"] for s in per_structure.values()),
            "jax": jax.__version__, "x64": bool(jax.config.read("jax_enable_x64"))}


@pytest.mark.slow
def test_random_scenes_stay_finite():
    """Two scenes per structure and more: every image and every gradient leaf is finite."""
    result = run(count=10 * len(STRUCTURES), seed=1)
    assert result["failures"] == [], json.dumps(result["failures"][:3], indent=1)


def test_random_scenes_keep_their_structure():
    """Redrawing values never changes the structure (no recompilation across scenes), and the
    draws do reach the hard cases they are meant to (degenerate faces, lights on vertices)."""
    rng = np.random.default_rng(0)
    templates = _templates(rng)
    with tempfile.TemporaryDirectory() as folder:
        base = _base_scene(STRUCTURES[1], folder, templates)
        structure = jax.tree_util.tree_structure(base)
        collapsed = on_surface = 0
        for _ in range(200):
            scene = random_scene(rng, base)
            assert jax.tree_util.tree_structure(scene) == structure
            v = np.asarray(scene.objects[0].mesh.vertices)
            f = np.asarray(scene.objects[0].mesh.faces)
            area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
            collapsed += bool((area == 0).any())
            light = np.asarray(scene.lights[0].position)
            on_surface += bool((np.abs(v - light).max(axis=1) == 0).any())
    assert 40 <= collapsed <= 160 and 10 <= on_surface <= 60, (collapsed, on_surface)
    # and the check itself sees a NaN or an inf wherever it is
    assert _non_finite({"a": jnp.ones(3), "b": (jnp.array([1.0, jnp.inf]),)}) == ["['b'][0]"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--x64", action="store_true", help="float64 instead of float32")
    parser.add_argument("--json", help="write the result here")
    args = parser.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    result = run(args.count, args.seed, progress=max(1, args.count // 20))
    print(f"{result['count']} random scenes ({result['image']}, {result['structures']} "
          f"structures, seed {result['seed']}, x64 {result['x64']}): "
          f"{len(result['failures'])} with a non-finite image or gradient; "
          f"{result['wall_seconds']:.1f} s wall, of which {result['first_call_seconds']:.1f} s "
          "first calls (compilation)")
    for failure in result["failures"][:10]:
        print(json.dumps(failure))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=1)
    return 1 if result["failures"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
