"""Hard mode of the real renderer against the ray-casting reference (tests/reference.py).

Pass criterion per scene: at most 1% of pixels differ (max over channels) by more than 1e-3
(pixel centres that fall on a shared edge or a silhouette can pick another face in float32),
and the median absolute difference is below 1e-5.
"""

import numpy as np
import pytest

import diffphong
from reference import render_hard
from scenes import (assert_matches_reference, grid_plane, icosphere, material,
                    orthographic_camera, perspective_camera, rotation, scene_dict, torus,
                    transformed, uv_sphere, with_changes, write_scene)

TWO_LIGHTS = [{"position": [2.0, 2.5, 3.0], "intensity": [4.0, 2.4, 1.2]},
              {"position": [-3.0, 0.5, 1.0], "intensity": [0.8, 2.0, 4.8]}]


def _sphere(**changes):
    scene = scene_dict([("sphere.obj", material())], **changes)
    return scene, {"sphere.obj": icosphere(2)}


def _two_objects(**changes):
    """A torus through a sphere (intersecting), both in front of a plane (occluding)."""
    meshes = {"sphere.obj": icosphere(2, 0.7),
              "torus.obj": transformed(torus(0.75, 0.22, 16, 8), rotation([1, 0, 0], 65),
                                       (0.25, 0.0, 0.2)),
              "back.obj": transformed(grid_plane(2.4, 3), None, (0.0, 0.0, -1.2))}
    scene = scene_dict([("sphere.obj", material()),
                        ("torus.obj", material(ambient=[0.05, 0.1, 0.05],
                                               diffuse=[0.2, 0.6, 0.3], specular=0.8,
                                               shininess=60.0)),
                        ("back.obj", material(diffuse=0.5, specular=0.0, shininess=1.0))],
                       lights=TWO_LIGHTS, **changes)
    return scene, meshes


def _file_normals():
    """A coarse UV sphere whose OBJ carries the exact sphere normals (not the face sums)."""
    vertices, faces = uv_sphere(6, 10)
    return vertices, faces, vertices.copy()


def _quads():
    """A tilted plane written as OBJ quads, fanned by the loaders."""
    vertices, faces = grid_plane(2.4, 4)
    quads = [[a, b, c, d] for (a, b, c), (_, _, d) in zip(faces[0::2], faces[1::2])]
    return transformed((vertices, np.asarray(quads)), rotation([1, 0.3, 0], -35))


def _ground(**changes):
    """A sphere on a large floor that reaches behind the eye: floor triangles with corners
    behind the camera are clipped at the near plane, never drawn from behind."""
    floor = transformed(grid_plane(20.0, 4), rotation([1, 0, 0], -90), (0.0, -0.8, 0.0))
    scene = scene_dict([("sphere.obj", material()),
                        ("floor.obj", material(diffuse=[0.4, 0.4, 0.5], specular=0.2))],
                       lights=TWO_LIGHTS, **changes)
    return scene, {"sphere.obj": icosphere(2, 0.8), "floor.obj": floor}


CASES = {
    "floor-behind-eye": lambda: _ground(),
    "floor-behind-eye-gouraud-nocull": lambda: _ground(shading="gouraud",
                                                       cull_backfaces=False),
    "perspective-phong": lambda: _sphere(),
    "perspective-gouraud": lambda: _sphere(shading="gouraud"),
    "perspective-flat": lambda: _sphere(shading="flat"),
    "orthographic-phong": lambda: _sphere(camera=orthographic_camera()),
    "orthographic-gouraud": lambda: _sphere(camera=orthographic_camera(), shading="gouraud"),
    "orthographic-flat": lambda: _sphere(camera=orthographic_camera(), shading="flat"),
    "two-coloured-lights": lambda: _sphere(lights=TWO_LIGHTS),
    "no-attenuation": lambda: _sphere(lights=TWO_LIGHTS, attenuation_k=None),
    "attenuation-k0": lambda: _sphere(attenuation_k=0.0),
    "attenuation-k3": lambda: _sphere(lights=TWO_LIGHTS, attenuation_k=3.0),
    "two-objects-phong": lambda: _two_objects(),
    "two-objects-gouraud-ortho": lambda: _two_objects(shading="gouraud",
                                                      camera=orthographic_camera()),
    "two-objects-flat": lambda: _two_objects(shading="flat"),
    # the near plane (depth 3.0 of eye distance 3.5) cuts the sphere's front off: the
    # inside shows where culling is off
    "near-cut-inside": lambda: _sphere(camera=perspective_camera(near=3.0), cull_backfaces=False,
                                       lights=TWO_LIGHTS),
    "near-cut-inside-ortho": lambda: _sphere(camera=orthographic_camera(near=3.2),
                                             cull_backfaces=False, shading="gouraud"),
    "near-cut-culled": lambda: _two_objects(camera=perspective_camera(near=3.1)),
    # the far plane (depth 3.3) cuts the sphere's visible front near its silhouette, and
    # the torus and the back plane
    "far-cut": lambda: _two_objects(camera=perspective_camera(far=3.3)),
    "far-cut-ortho-flat": lambda: _two_objects(camera=orthographic_camera(far=3.3),
                                               shading="flat"),
    "tilted-up": lambda: _two_objects(camera=perspective_camera(eye=(1.2, 1.5, 3.0),
                                                                up=(0.5, 1.0, -0.3))),
    "tilted-up-ortho": lambda: _two_objects(camera=orthographic_camera(
        eye=(-1.0, 2.0, 2.5), up=(-0.6, 0.8, 0.4)), shading="gouraud"),
    "tall-image": lambda: _two_objects(width=30, height=52),
    "wide-image": lambda: _two_objects(width=64, height=24, camera=orthographic_camera()),
    "file-normals": lambda: (scene_dict([("s.obj", material())], lights=TWO_LIGHTS),
                             {"s.obj": _file_normals()}),
    "file-normals-gouraud": lambda: (scene_dict([("s.obj", material())], shading="gouraud"),
                                     {"s.obj": _file_normals()}),
    "quad-faces": lambda: (scene_dict([("q.obj", material())], lights=TWO_LIGHTS),
                           {"q.obj": _quads()}),
}


# the default run covers each projection, the Phong and Gouraud modes, each clipping plane
# and extension once (flat shading: test_extensions.py's default cases); the rest of the
# matrix runs in the slow step
SLOW_CASES = {"floor-behind-eye-gouraud-nocull", "perspective-flat", "orthographic-flat",
              "no-attenuation", "attenuation-k3", "two-objects-gouraud-ortho", "two-objects-flat",
              "near-cut-inside-ortho", "far-cut-ortho-flat", "tilted-up-ortho", "tall-image",
              "file-normals-gouraud", "orthographic-phong", "perspective-gouraud"}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW_CASES
                                  else c for c in CASES])
def test_hard_matches_reference(tmp_path, case):
    scene, meshes = CASES[case]()
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    height, width = scene["image"]["height"], scene["image"]["width"]
    assert image.shape == (height, width, 3)
    assert np.issubdtype(image.dtype, np.floating)
    reference = render_hard(scene, tmp_path)
    background = np.all(reference == np.asarray(scene["image"]["background"]), -1)
    assert 0.05 < background.mean() < 0.95  # the scene is in view and not all of it
    assert_matches_reference(image, reference, tolerance=1e-3, max_fraction=0.01,
                             median_max=1e-5)


def test_defaults_are_applied(tmp_path):
    """A scene with only the required keys: background, up, near, far, ambient light,
    attenuation, shading, culling and raster mode take the page's defaults."""
    scene = {"image": {"width": 40, "height": 32},
             "camera": {"eye": [0.0, 0.4, 3.0], "target": [0.0, 0.0, 0.0],
                        "projection": "perspective", "fov_y_deg": 45.0},
             "lights": [{"position": [2.0, 2.0, 3.0], "intensity": 2.5}],
             "objects": [{"mesh": "sphere.obj", "material": material()}]}
    path = write_scene(tmp_path, scene, {"sphere.obj": icosphere(2)})
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert_matches_reference(image, render_hard(scene, tmp_path), tolerance=1e-3,
                             max_fraction=0.01, median_max=1e-5)


def test_reference_cases_differ_from_each_other(tmp_path):
    """The cases exercise what they name: shading modes, projection and culling change the
    reference image (so a renderer ignoring them cannot pass)."""
    scene, meshes = _sphere()
    write_scene(tmp_path, scene, meshes)
    base = render_hard(scene, tmp_path)
    for changes in [dict(shading="gouraud"), dict(shading="flat"),
                    dict(camera=orthographic_camera()), dict(attenuation_k=None),
                    dict(camera=perspective_camera(near=3.0), cull_backfaces=False)]:
        other = render_hard(with_changes(scene, **changes), tmp_path)
        assert (np.abs(other - base).max(-1) > 1e-3).mean() > 0.02, changes


@pytest.mark.parametrize("case", ["two-objects-phong",
                                  pytest.param("near-cut-inside-ortho", marks=pytest.mark.slow),
                                  pytest.param("floor-behind-eye", marks=pytest.mark.slow)])
def test_hard_matches_reference_in_float64(tmp_path, x64, case):
    """With jax_enable_x64 the renderer agrees with the float64 reference to rounding, except
    at pixel centres that lie on an edge (where either face is right)."""
    scene, meshes = CASES[case]()
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.dtype == np.float64
    assert_matches_reference(image, render_hard(scene, tmp_path), tolerance=1e-9,
                             max_fraction=0.01, median_max=1e-12)
