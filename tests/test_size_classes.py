"""Meshes are data: face indices are array leaves, meshes are padded to size classes, and
meshes of one class share one compiled program (`diffphong.sizes`).

Compilations are counted with JAX's own monitoring events (`jax.monitoring`'s
backend-compile spans and persistent-cache hits, via `diffphong.caches`). The padded frame is
compared with the same scene rendered unpadded by the same stages (`render_with_capacities`
jitted on the user's own arrays), and `tests/reference.py` (the oracle) checks the padded
renders of every reference case elsewhere (tests/test_hard_vs_reference.py and
tests/test_soft_vs_reference.py go through `render`, so through the padding).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong
from diffphong import caches
from data_synth import meshes
from data_synth.catalogue import peer_sphere

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: four meshes of different connectivity, all in the class (768 vertices, 1536 faces)
ONE_CLASS = {
    "torus 40x18": meshes.torus(1.0, 0.4, 40, 18),  # 720 vertices, 1440 faces
    "uv sphere 20x40": meshes.uv_sphere(20, 40),  # 762, 1520
    "torus 32x23": meshes.torus(1.0, 0.4, 32, 23),  # 736, 1472
    "uv sphere 17x46": meshes.uv_sphere(17, 46),  # 738, 1472
}


def _scene(mesh, width=96, height=72, mode="hard", shading="phong"):
    v, f = mesh
    v = np.asarray(v, np.float64) / np.max(np.linalg.norm(v, axis=1))
    scene = peer_sphere(0, width, height, mode=mode, mesh=(v, f), sigma=1e-4, gamma=1e-4)
    return dataclasses.replace(scene, shading=shading)


def _unpadded(scene, caps=None):
    """The same stages on the user's own (unpadded) arrays: with the capacities `render`
    used for the scene (default), or with `caps`."""
    scene = diffphong.canonicalize(scene)
    caps = caches.CAPACITIES[diffphong.capacity_key(scene)] if caps is None else caps
    return eqx.filter_jit(diffphong.render_with_capacities)(scene, caps)[0]


def test_classes_are_eight_steps_per_octave_with_a_floor():
    got = [diffphong.size_class(n, 64) for n in (0, 1, 64, 65, 1280, 1281, 2048, 2049, 16512)]
    assert got == [64, 64, 64, 72, 1280, 1408, 2048, 2304, 18432]
    for n in range(64, 5000):  # padded by less than an eighth
        c = diffphong.size_class(n, 64)
        assert n <= c < n * 1.125 + 1, n
    for name, mesh in ONE_CLASS.items():
        assert diffphong.mesh_classes(_scene(mesh)) == ((768, 1536),), name


def test_padding_is_degenerate_and_leaves_the_users_scene_alone():
    scene = _scene(ONE_CLASS["torus 40x18"])
    padded = diffphong.pad_scene(scene)
    mesh, big = scene.objects[0].mesh, padded.objects[0].mesh
    assert mesh.faces.shape == (1440, 3) and big.faces.shape == (1536, 3)
    assert big.vertices.shape == (768, 3)
    assert np.array_equal(np.asarray(big.faces[:1440]), np.asarray(mesh.faces))
    assert not np.asarray(big.faces[1440:]).any()  # (0, 0, 0): zero area, never drawn
    assert np.array_equal(np.asarray(big.vertices[720:]),
                          np.repeat(np.asarray(mesh.vertices[-1:]), 48, 0))
    assert diffphong.pad_scene(padded) is padded  # already at its classes


@pytest.mark.parametrize("mode,shading", [
    ("hard", "phong"), pytest.param("hard", "gouraud", marks=pytest.mark.slow),
    pytest.param("hard", "flat", marks=pytest.mark.slow),
    pytest.param("soft", "phong", marks=pytest.mark.slow)])
def test_padded_frame_equals_unpadded(mode, shading):
    """The same capacities, with and without the padding: the padding changes nothing. (The
    binning capacities are a choice of their own: soft mode's depth keys share their bits
    with the candidate slot, so a larger per-tile capacity can change a near tie among the
    K nearest; render sizes them for the class, `binning.counted_capacities`.)"""
    scene = _scene(ONE_CLASS["torus 40x18"], 64, 48, mode, shading)
    got, want = np.asarray(diffphong.render(scene)), np.asarray(_unpadded(scene))
    assert np.abs(want - 0.05).max() > 0.1  # the torus is in view and lit
    # bitwise or to float32 rounding (the vertex-normal sums add the padding's exact zeros)
    assert np.abs(got - want).max() <= 4 * np.finfo(np.float32).eps * max(1.0, want.max())
    if mode == "hard":  # hard mode: with the mesh's own (smaller) capacities too
        own = diffphong.counted_capacities(diffphong.canonicalize(scene), whole_class=False)
        assert np.abs(got - np.asarray(_unpadded(scene, own))).max() <= 4e-7


def test_meshes_of_one_class_compile_once():
    caches.listen_for_compiles()
    images, compiles = [], []
    for name, mesh in ONE_CLASS.items():
        scene = _scene(mesh, 88, 66)  # a size no other test uses: the first one compiles
        t0 = time.time()
        images.append(np.asarray(jax.block_until_ready(diffphong.render(scene))))
        compiles.append(caches.backend_compiles_since(t0))
    assert compiles[0][0] + compiles[0][1] >= 1, compiles  # the class's program
    assert compiles[1:] == [(0, 0)] * 3, compiles
    # and each is its own mesh, rendered right (the last one against the unpadded stages;
    # test_padded_frame_equals_unpadded checks the modes)
    assert len({img.tobytes() for img in images}) == 4
    want = np.asarray(_unpadded(_scene(list(ONE_CLASS.values())[-1], 88, 66)))
    assert np.abs(images[-1] - want).max() <= 1e-6


@pytest.mark.slow  # ~12 s cold: a vmapped program of its own
def test_vmap_over_mixed_meshes_equals_the_loop():
    scenes = [_scene(mesh, 48, 40) for mesh in ONE_CLASS.values()]
    scenes.append(_scene(meshes.icosphere(1), 48, 40))  # another class: padded up to the largest
    stacked = diffphong.stack_scenes(scenes)
    assert stacked.objects[0].mesh.faces.shape == (5, 1536, 3)
    batch = np.asarray(jax.vmap(diffphong.render)(stacked))
    for i, s in enumerate(scenes):
        assert np.abs(batch[i] - np.asarray(diffphong.render(s))).max() <= 1e-6, i


def test_stack_scenes_says_what_does_not_stack():
    a = _scene(ONE_CLASS["torus 40x18"], 48, 40)
    with pytest.raises(diffphong.DiffphongError, match="scene 1 differs from scene 0"):
        diffphong.stack_scenes([a, dataclasses.replace(a, width=40)])
    two = dataclasses.replace(a, objects=a.objects * 2)
    with pytest.raises(diffphong.DiffphongError, match="scene 1 has 2 objects"):
        diffphong.stack_scenes([a, two])
    with pytest.raises(diffphong.DiffphongError, match="non-empty list"):
        diffphong.stack_scenes([])


@pytest.mark.slow  # ~21 s cold: two gradient programs
def test_gradient_over_the_whole_scene_reaches_the_users_arrays():
    scene = _scene(ONE_CLASS["uv sphere 20x40"], 40, 32)
    diffphong.render(scene)
    caps = caches.CAPACITIES[diffphong.capacity_key(scene)]
    loss = lambda s: jnp.mean((diffphong.render(s) - 0.3) ** 2)
    grad = jax.grad(loss, allow_int=True)(scene)
    assert grad.objects[0].mesh.faces.dtype == jax.dtypes.float0  # integers: no gradient
    assert grad.objects[0].mesh.vertices.shape == scene.objects[0].mesh.vertices.shape
    # the same derivative as the unpadded stages (whose gradient knows nothing of padding)
    plain = eqx.filter_grad(lambda s: jnp.mean((_unpadded(s, caps) - 0.3) ** 2))(scene)
    for a, b in [(grad.objects[0].mesh.vertices, plain.objects[0].mesh.vertices),
                 (grad.objects[0].material.diffuse, plain.objects[0].material.diffuse),
                 (grad.lights[0].position, plain.lights[0].position)]:
        a, b = np.asarray(a), np.asarray(b)
        assert np.abs(b).max() > 0
        assert np.abs(a - b).max() <= 1e-4 * np.abs(b).max()
    # equinox's filter_grad gives None for the integer leaves
    assert eqx.filter_grad(loss)(scene).objects[0].mesh.faces is None


@pytest.mark.slow  # ~25 s: a synth dataset, two rasterizing programs and the batched solve
def test_fit_batch_compiles_one_rasterizer_per_size_class(tmp_path):
    import fitting
    from data_synth import write_dataset

    # three mesh kinds (the default draw: icosphere, blob, torus); an image size no other
    # test uses, so that every class's program is new to this process; every free number of
    # the dataset is fitted (index.json's free)
    index = write_dataset(tmp_path / "data", 6, seed=5, width=45, height=35, progress=False)
    kinds = {e["mesh_kind"] for e in index["scenes"]}
    assert kinds == {"icosphere", "blob", "torus"}, kinds
    scenes = [diffphong.load_scene(tmp_path / "data" / e["start"]) for e in index["scenes"]]
    targets = [diffphong.read_image(tmp_path / "data" / e["target"]) for e in index["scenes"]]
    classes = {diffphong.mesh_classes(s) for s in scenes}
    assert len(classes) == 2  # icosphere and blob share one (642 vertices, 1280 faces)
    results = fitting.fit_batch(scenes, targets, index["free"], max_steps=100)
    assert results[0].programs == {"size_classes": 2, "rasterize": 2, "solve": 1}
    assert all(r.success for r in results)
    truth = [diffphong.load_scene(tmp_path / "data" / e["scene"]) for e in index["scenes"]]
    for r, t in zip(results, truth):
        assert np.allclose(r.values["diffuse"], t.objects[0].material.diffuse, rtol=1e-4)


def _write_scene(folder, name, mesh):
    v, f = mesh
    v = np.asarray(v) / np.max(np.linalg.norm(v, axis=1))
    with open(folder / f"{name}.obj", "w") as out:
        out.writelines(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in v)
        out.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    scene = {"image": {"width": 128, "height": 128}, "camera": {"eye": [0, 0, 3], "target": [0, 0, 0]},
             "lights": [{"position": [2, 2, 3], "intensity": 1}], "attenuation_k": 1.0,
             "objects": [{"mesh": f"{name}.obj", "material": {"diffuse": [0.7, 0.5, 0.3],
                                                             "specular": 0.4, "shininess": 20}}]}
    (folder / f"{name}.json").write_text(json.dumps(scene))
    return folder / f"{name}.json"


@pytest.mark.slow  # ~15 s: two fresh processes, the first compiling
def test_a_never_seen_mesh_of_a_stored_class_compiles_nothing(tmp_path):
    """Two processes, each as a new user's `diffphong render`: the second renders a mesh it
    has never seen, of the class the first compiled, with no compilation at all."""
    env = dict(os.environ, DIFFPHONG_CACHE_DIR=str(tmp_path / "cache"), DIFFPHONG_PROGRAM_CACHE="1")
    lines = []
    for name in ("torus 40x18", "uv sphere 17x46"):
        path = _write_scene(tmp_path, name.replace(" ", "_"), ONE_CLASS[name])
        run = subprocess.run([sys.executable, "-m", "diffphong_apps", "render", str(path), "-o",
                              str(tmp_path / f"{path.stem}.exr")], env=env, cwd=ROOT,
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr
        lines.append(run.stderr.strip().splitlines()[-1])
    assert "compiling" in lines[0], lines
    assert "(no compilation: program from the persistent cache)" in lines[1], lines


@pytest.mark.slow  # ~8 s cold
def test_fragments_of_a_padded_multi_object_scene_shade_back_to_the_render():
    """`rasterize` gives face ids of the padded meshes (object 1's faces start after object
    0's padded class); `shade_fragments` pads the same way, so the two halves still make
    the render."""
    a = _scene(ONE_CLASS["torus 40x18"], 48, 40)
    v, f = meshes.icosphere(1)
    ball = dataclasses.replace(a.objects[0], mesh=diffphong.Mesh(
        vertices=jnp.asarray(0.3 * v + np.array([0.0, 0.0, 0.5]), jnp.float32), normals=None,
        faces=f))
    scene = dataclasses.replace(a, objects=(a.objects[0], ball))
    fragments = diffphong.rasterize(scene)
    drawn = np.asarray(fragments.face)[np.asarray(fragments.valid)]
    assert drawn.max() >= 1536  # the ball's faces come after the torus's padded class
    np.testing.assert_allclose(np.asarray(diffphong.shade_fragments(scene, fragments)),
                               np.asarray(diffphong.render(scene)), atol=1e-6)
