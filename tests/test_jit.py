"""render compiles once per scene structure: changing values never recompiles."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong
from diffphong.caches import TRACE_COUNTS

from scenes import icosphere, material, scene_dict, write_scene


def sphere_scene_file(folder, width, height):
    return write_scene(folder, scene_dict([("sphere.obj", material())], width=width,
                                          height=height), {"sphere.obj": icosphere(2)})


@pytest.fixture
def scene(tmp_path):
    return diffphong.load_scene(sphere_scene_file(tmp_path, width=40, height=30))


def test_changing_values_does_not_recompile(scene):
    first = np.asarray(diffphong.render(scene))
    before = TRACE_COUNTS["render"]
    variants = [
        eqx.tree_at(lambda s: s.objects[0].material.diffuse, scene, jnp.array([0.2, 0.9, 0.1])),
        eqx.tree_at(lambda s: s.lights[0].position, scene, jnp.array([-2.0, 1.0, 2.5])),
        eqx.tree_at(lambda s: s.objects[0].material.shininess, scene, jnp.array(50.0)),
        eqx.tree_at(lambda s: s.background, scene, jnp.array([0.3, 0.3, 0.3])),
    ]
    if scene.attenuation_k is not None:
        variants.append(eqx.tree_at(lambda s: s.attenuation_k, scene, jnp.array(4.0)))
    images = [np.asarray(diffphong.render(v)) for v in variants]
    assert TRACE_COUNTS["render"] == before
    for image in images:  # the values really changed the image
        assert np.abs(image - first).max() > 1e-3


def test_changing_structure_recompiles(scene):
    diffphong.render(scene)
    before = TRACE_COUNTS["render"]
    diffphong.render(dataclasses.replace(scene, shading="flat"))
    assert TRACE_COUNTS["render"] == before + 1


def test_float64_throughout(tmp_path, x64):
    scene = diffphong.load_scene(sphere_scene_file(tmp_path, width=24, height=18))
    leaves = jax.tree_util.tree_leaves(scene)
    assert all(x.dtype == jnp.float64 for x in leaves if not jnp.issubdtype(x.dtype, jnp.integer))
    assert all(x.dtype == jnp.int32 for x in leaves if jnp.issubdtype(x.dtype, jnp.integer))
    assert diffphong.render(scene).dtype == jnp.float64
