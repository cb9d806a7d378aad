"""Soft tends to hard: as sigma and gamma go to 0 the soft image converges to the hard image
away from edges, as a sequence of decreasing errors (float64).

Scene: a torus facing the camera 0.2 units or more in front of a sphere (occlusion between
objects: the soft z-buffer must suppress the sphere behind the torus), Phong shading.

"Away from edges": pixels whose 3x3 neighbourhood has one and the same face in the hard image
(the face then contains the convex hull of those nine pixel centres, so the pixel centre lies at
least one pixel from every edge of its face). There the soft error has two sources that vanish
with sigma and gamma: neighbouring faces' coverage sigmoid(-d^2 / sigma) with d >= 1 pixel, and
the occluded faces' and background's weights exp(-delta_zn / gamma).
"""

import pytest
import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import diffphong
from scenes import icosphere, material, scene_dict, torus, transformed, write_scene

SEQUENCE = [2e-3, 1e-3, 5e-4, 3e-4, 2e-4, 1e-4, 5e-5]  # sigma = gamma


def _scene(tmp_path):
    meshes = {"sphere.obj": icosphere(1, 0.8), "torus.obj": transformed(torus(0.5, 0.16, 10, 5),
                                                                      None, (0.15, 0.0, 1.2))}
    scene = scene_dict([("sphere.obj", material()),
                        ("torus.obj", material(diffuse=[0.2, 0.6, 0.3], specular=0.8,
                                               shininess=60.0))],
                       width=64, height=48, raster={"mode": "soft", "faces_per_pixel": 16})
    return diffphong.load_scene(write_scene(tmp_path, scene, meshes))


def _interior(face_ids, valid):
    """Pixels whose 3x3 neighbourhood (inside the image) shows one and the same face."""
    ids = np.where(valid, face_ids, -1)
    padded = np.pad(ids, 1, constant_values=-2)
    h, w = ids.shape
    same = np.ones_like(ids, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= padded[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] == ids
    return same & valid


@pytest.mark.slow
def test_soft_converges_to_hard_away_from_edges(x64, tmp_path):
    soft = _scene(tmp_path)
    hard = dataclasses.replace(soft, raster=dataclasses.replace(soft.raster, mode="hard"))
    hard_image = np.asarray(diffphong.render(hard))
    frags = diffphong.rasterize(hard)
    mask = _interior(np.asarray(frags.face[..., 0]), np.asarray(frags.valid[..., 0]))
    objects = np.asarray(frags.face[..., 0])[mask] >= soft.objects[0].mesh.num_faces
    print("interior pixels", mask.sum(), "on the torus", objects.sum())
    assert mask.sum() > 100 and 20 < objects.sum() < mask.sum() - 20  # both objects in the test

    errors, means = [], []
    for value in SEQUENCE:
        scene = eqx.tree_at(lambda s: (s.raster.sigma, s.raster.gamma), soft,
                            (jnp.asarray(value), jnp.asarray(value)))
        image = np.asarray(diffphong.render(scene))
        err = np.abs(image - hard_image).max(-1)[mask]
        errors.append(float(err.max()))
        means.append(float(err.mean()))
    print("sigma = gamma in", SEQUENCE, "\nmax error away from edges:", errors, "\nmean:", means)
    # the mean error decreases strictly (until float64 rounding); the max error does not increase
    # (it has plateaus: a nearer face within the coverage cutoff outweighs the pixel's own face
    # while delta_zn / gamma > d^2 / sigma, until the cutoff sqrt(9.2 sigma) passes it by)
    for previous, current in zip(means, means[1:]):
        assert current < previous or current < 1e-13, means
    for previous, current in zip(errors, errors[1:]):
        assert current <= previous, errors
    assert errors[0] > 1e-3, errors  # the largest sigma is visibly soft: the sequence means something
    assert errors[-1] < 1e-9, errors
