"""The binning capacities of a first render are sized on the host, so that a new scene
structure compiles once (an undersized guess would overflow and compile a second time)."""

import importlib

import numpy as np
import pytest

import diffphong
from diffphong.raster import Capacities, tile_for

from scenes import (grid_plane, icosphere, material, orthographic_camera, perspective_camera,
                    scene_dict, transformed, with_changes, write_scene)

render_module = importlib.import_module("diffphong.render")


def _scene(tmp_path, **changes):
    meshes = {"sphere.obj": icosphere(3), "floor.obj": transformed(grid_plane(3.0, 6),
                                                                   offset=(0.0, -1.2, 0.0))}
    data = scene_dict([("sphere.obj", material()), ("floor.obj", material(diffuse=0.5))],
                      width=64, height=48)
    return diffphong.load_scene(write_scene(tmp_path, with_changes(data, **changes), meshes))


CASES = {
    "hard": {},
    "soft": {"raster": {"mode": "soft", "sigma": 1e-4, "faces_per_pixel": 4}},
    "soft wide": {"raster": {"mode": "soft", "sigma": 3e-3, "faces_per_pixel": 8}},
    "orthographic": {"camera": orthographic_camera()},
    "no culling": {"cull_backfaces": False, "raster": {"mode": "soft", "sigma": 1e-4}},
    "wide": {"image__width": 97, "image__height": 31},
    "close": {"camera": perspective_camera(eye=(0.0, 0.4, 1.6), fov_y_deg=70.0)},
}


@pytest.mark.parametrize("case", list(CASES))
def test_host_estimate_equals_what_the_selection_pass_needs(tmp_path, case):
    scene = render_module.canonicalize(_scene(tmp_path, **CASES[case]))
    assert not render_module._crosses_near_or_far(scene)
    host = render_module._binning_needs(scene)
    k = scene.raster.faces_per_pixel if scene.raster.mode == "soft" else 1
    roomy = Capacities(pairs=1 << 18, per_tile=1024, tile=tile_for(scene.raster.mode == "soft"),
                       clip=False)
    _, stats = render_module._render_jit(scene, roomy)
    assert int(stats.pairs_needed) == host.pairs_needed
    assert int(stats.per_tile_needed) == host.per_tile_needed
    assert host.pairs_needed > 0 and host.per_tile_needed >= k // 2


@pytest.mark.parametrize("mode, tile, pairs", [("hard", 8, 2 * 1), ("soft", 4, 4 * 2)])
def test_one_triangle_by_hand(tmp_path, mode, tile, pairs):
    """A triangle whose pixel box spans columns 8..23 and rows 8..15 of a 32x32 image covers
    2 x 1 tiles of 8x8 pixels (hard mode) or 4 x 2 tiles of 4x4 pixels (soft mode, whose
    margin of sqrt(1e-9 * 9.21) * 16 = 0.0015 px widens the box past no pixel centre), one
    pair each; the busiest tile holds it once."""
    # Orthographic, ortho height 2: screen x = view x, and column = (x + 1) * 16 - 0.5.
    vertices = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.0, 0.0]])
    # corners at columns 7.5, 23.5 and rows 7.5, 15.5: pixel centres 8..23, 8..15
    faces = np.array([[0, 2, 1]])
    raster = {"raster": {"mode": "soft", "sigma": 1e-9, "faces_per_pixel": 1}} if mode == "soft" else {}
    path = write_scene(tmp_path, scene_dict(
        [("tri.obj", material())], width=32, height=32, **raster,
        camera=orthographic_camera(eye=(0.0, 0.0, 3.0), ortho_height=2.0)),
        {"tri.obj": (vertices, faces)})
    scene = render_module.canonicalize(diffphong.load_scene(path))
    assert tile_for(mode == "soft") == tile
    host = render_module._binning_needs(scene)
    assert (host.pairs_needed, host.per_tile_needed) == (pairs, 1)
    _, stats = render_module._render_jit(scene, Capacities(pairs=64, per_tile=8, tile=tile,
                                                           clip=False))
    assert (int(stats.pairs_needed), int(stats.per_tile_needed)) == (pairs, 1)


def test_first_render_of_a_soft_structure_compiles_once(tmp_path):
    # 5e-3 widens every face's box far beyond the default guess of pairs per tile
    scene = _scene(tmp_path, raster={"mode": "soft", "sigma": 5e-3, "faces_per_pixel": 8})
    render_module._CAPACITY_CACHE.clear()
    before = render_module.TRACE_COUNTS["render"]
    diffphong.render(scene)
    assert render_module.TRACE_COUNTS["render"] == before + 1
