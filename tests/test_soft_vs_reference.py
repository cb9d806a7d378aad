"""Soft mode of the real renderer (float32) against the brute-force SoftRas reference.

Pass criterion per scene: the median abs difference is below 1e-6, and the max abs
difference is below 1e-4 at every pixel except where the K-nearest selection is a tie.
A tie: the pixel has more than K candidates and the K-th and (K+1)-th depths are equal
(to a relative 1e-5), typically because the pixel lies outside several pieces that share a
vertex, so that their clipped barycentrics all land on that vertex; which of the tied pieces
make the K nearest is then float32 rounding (or tie order), and the page does not fix it.
The reference finds these pixels itself (render_soft(..., return_ties=True)). This replaces
a blanket "0.5% of pixels may differ": the near-cut scene with culling off has about 0.7%
of pixels that differ, every one of them a tie, and no other pixel is exempt.
"""

import numpy as np
import pytest

import diffphong
from reference import render_soft
from scenes import (assert_matches_reference, grid_plane, icosphere, material,
                    orthographic_camera, perspective_camera, rotation, scene_dict, transformed,
                    write_scene)

LIGHTS = [{"position": [2.0, 2.5, 3.0], "intensity": [4.0, 2.8, 1.6]},
          {"position": [-3.0, 0.5, 1.0], "intensity": [0.8, 2.0, 4.8]}]
CAMERAS = {"perspective": perspective_camera(eye=(0.3, 0.5, 3.0)),
           "orthographic": orthographic_camera(eye=(0.3, 0.5, 3.0), ortho_height=2.4)}


def _scene(camera, shading, sigma, gamma, faces_per_pixel, cull=True, floor=False):
    """A sphere with a tilted square partly in front of it (and crossing it), so that
    silhouettes, overlaps and depth blending all occur; optionally on a floor that reaches
    behind the eye (clipped at the near plane)."""
    meshes = {"sphere.obj": icosphere(2, 0.8),
              "square.obj": transformed(grid_plane(1.4, 2), rotation([0, 1, 0], 35),
                                        (0.45, 0.1, 0.5))}
    objects = [("sphere.obj", material()),
               ("square.obj", material(ambient=[0.05, 0.1, 0.05], diffuse=[0.2, 0.6, 0.3],
                                       specular=0.6, shininess=40.0))]
    if floor:
        meshes["floor.obj"] = transformed(grid_plane(20.0, 4), rotation([1, 0, 0], -90),
                                          (0.0, -0.8, 0.0))
        objects.append(("floor.obj", material(diffuse=[0.4, 0.4, 0.5], specular=0.2)))
    scene = scene_dict(objects,
                       width=40, height=32, camera=camera, lights=LIGHTS, shading=shading,
                       cull_backfaces=cull,
                       raster={"mode": "soft", "sigma": sigma, "gamma": gamma,
                               "faces_per_pixel": faces_per_pixel})
    return scene, meshes


# (sigma, gamma, faces_per_pixel): each value of each appears with each projection and mode
RASTER = [(1e-4, 1e-4, 8), (3e-3, 1e-2, 4), (1e-4, 1e-2, 4), (3e-3, 1e-4, 8)]
CASES = {}
for number, (projection, shading) in enumerate(
        [(p, s) for p in CAMERAS for s in ("phong", "gouraud", "flat")]):
    for raster in (RASTER[number % 4], RASTER[(number + 1) % 4]):
        name = f"{projection}-{shading}-s{raster[0]:g}-g{raster[1]:g}-k{raster[2]}"
        CASES[name] = (CAMERAS[projection], shading, *raster)
# the near plane cuts the sphere and the square; culling off shows the inside
CASES["near-cut-inside-phong-s0.003-g0.01-k8"] = (
    perspective_camera(eye=(0.0, 0.0, 2.6), near=2.0), "phong", 3e-3, 1e-2, 8, False)
CASES["near-cut-inside-flat-s0.0001-g0.0001-k4"] = (
    perspective_camera(eye=(0.0, 0.0, 2.6), near=2.0), "flat", 1e-4, 1e-4, 4, False)
CASES["floor-behind-eye-phong-s0.003-g0.01-k8"] = (
    perspective_camera(eye=(0.3, 0.5, 3.0)), "phong", 3e-3, 1e-2, 8, True, True)
CASES["far-cut-gouraud-s0.003-g0.0001-k8"] = (
    perspective_camera(eye=(0.3, 0.5, 3.0), far=3.0), "gouraud", 3e-3, 1e-4, 8)


# the default run covers each projection, shading mode and K; the rest runs in the slow step
SLOW_CASES = {"perspective-flat-s0.003-g0.0001-k8", "orthographic-gouraud-s0.003-g0.01-k4",
              "near-cut-inside-phong-s0.003-g0.01-k8", "perspective-phong-s0.003-g0.01-k4",
              "perspective-gouraud-s0.0001-g0.01-k4", "perspective-flat-s0.0001-g0.01-k4",
              "orthographic-phong-s0.003-g0.0001-k8", "orthographic-phong-s0.0001-g0.0001-k8",
              "orthographic-flat-s0.003-g0.01-k4", "far-cut-gouraud-s0.003-g0.0001-k8",
              "orthographic-gouraud-s0.0001-g0.0001-k8"}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW_CASES
                                  else c for c in CASES])
def test_soft_matches_reference(tmp_path, case):
    scene, meshes = _scene(*CASES[case])
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.shape == (scene["image"]["height"], scene["image"]["width"], 3)
    assert np.issubdtype(image.dtype, np.floating)
    reference, ties = render_soft(scene, tmp_path, return_ties=True)
    assert ties.mean() < 0.1  # the exemption stays an exception
    assert 0.05 < np.all(reference == np.asarray(scene["image"]["background"]), -1).mean() < 0.95
    assert_matches_reference(image[~ties], reference[~ties], tolerance=1e-4, max_fraction=0.0,
                             median_max=1e-6)
    assert np.median(np.abs(image - reference)) < 1e-6


@pytest.mark.parametrize("case", ["perspective-gouraud-s0.003-g0.01-k4",
                                  pytest.param("near-cut-inside-flat-s0.0001-g0.0001-k4",
                                               marks=pytest.mark.slow)])
def test_soft_matches_reference_in_float64(tmp_path, x64, case):
    """With jax_enable_x64 the renderer agrees with the float64 reference to rounding."""
    scene, meshes = _scene(*CASES[case])
    path = write_scene(tmp_path, scene, meshes)
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.dtype == np.float64
    reference, ties = render_soft(scene, tmp_path, return_ties=True)
    assert_matches_reference(image[~ties], reference[~ties], tolerance=1e-9, max_fraction=0.0,
                             median_max=1e-12)
