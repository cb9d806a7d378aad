"""The binning capacities of a first render are sized on the host, so that a new scene
structure compiles once (an undersized guess would overflow and compile a second time)."""

import importlib

import numpy as np
import pytest

import diffphong
from diffphong import binning, caches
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


# the default run counts a hard, a soft and a close-up scene; the rest runs in the slow step
SLOW_CASES = {"soft wide", "no culling", "orthographic", "wide", "far cut, soft",
              "both, orthographic"}


def _cases(cases):
    return [pytest.param(c, marks=pytest.mark.slow) if c in SLOW_CASES else c for c in cases]


@pytest.mark.parametrize("case", _cases(CASES))
def test_host_estimate_equals_what_the_selection_pass_needs(tmp_path, case):
    scene = render_module.canonicalize(_scene(tmp_path, **CASES[case]))
    assert not binning.crosses_near_or_far(scene)
    host = binning.binning_needs(scene)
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
    host = binning.binning_needs(scene)
    assert (host.pairs_needed, host.per_tile_needed) == (pairs, 1)
    _, stats = render_module._render_jit(scene, Capacities(pairs=64, per_tile=8, tile=tile,
                                                           clip=False))
    assert (int(stats.pairs_needed), int(stats.per_tile_needed)) == (pairs, 1)


#: scenes with faces that cross the near or far plane: their pieces are clipped on the host
#: (clip.clip_faces in NumPy) for the count, as the render clips them
CLIPPED = {
    "near cut": {"camera": perspective_camera(near=3.0)},
    "far cut, soft": {"camera": perspective_camera(far=3.8),
                      "raster": {"mode": "soft", "sigma": 1e-4, "faces_per_pixel": 4}},
    "both, orthographic": {"camera": orthographic_camera(near=3.0, far=4.0)},
    "floor behind the eye": {"camera": perspective_camera(eye=(0.0, -0.6, 1.0), fov_y_deg=70.0)},
}


@pytest.mark.parametrize("case", _cases(CLIPPED))
def test_host_estimate_of_a_clipped_scene_equals_what_the_selection_pass_needs(tmp_path, case):
    scene = render_module.canonicalize(_scene(tmp_path, **CLIPPED[case]))
    assert binning.crosses_near_or_far(scene)
    host = binning.binning_needs(scene)
    assert host.crossing > 0
    roomy = Capacities(pairs=1 << 18, per_tile=1024, tile=tile_for(scene.raster.mode == "soft"),
                       clip=True)
    _, stats = render_module._render_jit(scene, roomy)
    assert int(stats.pairs_needed) == host.pairs_needed
    assert int(stats.per_tile_needed) == host.per_tile_needed
    # and the count is of the clipped pieces: the unclipped faces would need other numbers
    caps = binning.counted_capacities(scene)
    assert caps.clip and caps.pairs >= host.pairs_needed and caps.per_tile >= host.per_tile_needed


@pytest.mark.slow
def test_first_render_of_a_clipped_structure_compiles_once(tmp_path):
    """Before the host clipped for its count, a first render of a scene crossing the near
    plane compiled with a guess, overflowed it, and compiled again."""
    scene = _scene(tmp_path, camera=perspective_camera(near=3.0),
                   raster={"mode": "soft", "sigma": 3e-3, "faces_per_pixel": 8})
    caches.CAPACITIES.clear()
    before = caches.TRACE_COUNTS["render"]
    diffphong.render(scene)
    assert caches.TRACE_COUNTS["render"] == before + 1


def test_first_render_of_a_soft_structure_compiles_once(tmp_path):
    # 5e-3 widens every face's box far beyond the default guess of pairs per tile
    scene = _scene(tmp_path, raster={"mode": "soft", "sigma": 5e-3, "faces_per_pixel": 8})
    caches.CAPACITIES.clear()
    before = caches.TRACE_COUNTS["render"]
    diffphong.render(scene)
    assert caches.TRACE_COUNTS["render"] == before + 1


def _pow2(n):
    return 1 << (int(n) - 1).bit_length()


@pytest.mark.slow  # ~8 s cold; in .ci/run's slow step
def test_first_capacities_follow_the_count_not_the_face_count(tmp_path):
    """The pair capacity of an unclipped scene is the host count with 25% headroom, rounded
    up to a power of two: not floored by the face count (the sort and the prefix sums cost
    what the capacity is). Here 1,400 faces, most of them off screen or culled, need far
    fewer pairs than the 4,096 the face-count guess would give."""
    scene = render_module.canonicalize(_scene(tmp_path, **CASES["close"]))
    caches.CAPACITIES.clear()
    needs = binning.binning_needs(scene)
    diffphong.render(scene)
    caps = caches.CAPACITIES[render_module.capacity_key(scene)]
    assert caps.pairs == _pow2(int(needs.pairs_needed * 1.25) + 1)
    assert caps.per_tile == _pow2(int(needs.per_tile_needed * 1.25) + 1)
    assert caps.pairs < _pow2(max(4096, scene.num_faces))


@pytest.mark.slow  # ~20 s cold; in .ci/run's slow step
def test_reserved_capacities_double_once_and_grow_with_a_larger_scene(tmp_path):
    """`reserve_capacities` (for fits that move the geometry under a trace) doubles what a
    scene needs, once; a scene of the same structure that fits keeps them; one that needs
    more per tile grows them to fit it (with capacities_for's headroom), then doubles."""
    load = lambda name, eye, fov: render_module.canonicalize(_scene(
        tmp_path / name, camera=perspective_camera(eye=eye, fov_y_deg=fov)))
    small = load("small", (0.0, 0.0, 1.8), 40.0)
    middle = load("middle", (0.0, 0.3, 3.5), 40.0)
    top = load("top", (0.0, 3.0, 1.5), 70.0)
    needs = [binning.binning_needs(s) for s in (small, middle, top)]
    # (pairs, per tile): (408, 14), (782, 43), (576, 88) when this test was written
    assert needs[0].pairs_needed < needs[1].pairs_needed <= 2 * _pow2(needs[0].pairs_needed * 1.25 + 1)
    caches.CAPACITIES.clear()
    caches.RESERVED.clear()
    reserved = render_module.reserve_capacities(small)
    fitted = (_pow2(int(needs[0].pairs_needed * 1.25) + 1), _pow2(int(needs[0].per_tile_needed * 1.25) + 1))
    assert (reserved.pairs, reserved.per_tile) == (2 * fitted[0], 2 * fitted[1])
    assert render_module.reserve_capacities(small) == reserved  # not grown again
    assert needs[1].per_tile_needed <= reserved.per_tile
    assert render_module.reserve_capacities(middle) == reserved  # it fits: kept
    assert needs[2].per_tile_needed > reserved.per_tile
    grown = render_module.reserve_capacities(top)
    assert grown.per_tile == 2 * _pow2(int(needs[2].per_tile_needed * 1.25) + 1)
    assert grown.pairs == 2 * reserved.pairs


@pytest.mark.parametrize("n, expected", [(1, 4), (4, 4), (5, 5), (7, 7), (8, 8), (9, 10),
                                         (17, 20), (65536, 65536), (65537, 81920),
                                         (69010, 81920), (100000, 114688), (114689, 131072)])
def test_shadow_pairs_round_to_quarter_octaves(n, expected):
    """4, 5, 6 or 7 times a power of two, the smallest at least n (hand-derived: 69,010 lies
    between 65,536 = 4 * 2^14 and 81,920 = 5 * 2^14)."""
    from diffphong.raster import _quarter_octave

    assert _quarter_octave(n) == expected


def test_overflows_name_each_capacity_exceeded():
    """By hand: each field of the capacities that a run's needs exceed is flagged, the
    nearer soft binnings' pairs against `shadow_pairs` where `shadow_near` is 0, and
    `overflow` is any of them; without shadows their needs are not looked at."""
    from diffphong.raster import RasterStats

    caps = Capacities(pairs=64, per_tile=8, clip=False, shadow_pairs=100, shadow_wide=4,
                      shadow_slots=50)
    stats = RasterStats(pairs_needed=64, per_tile_needed=9, crossing=0, shadow_pairs_needed=100,
                        shadow_wide_needed=5, shadow_slots_needed=50, shadow_near_needed=101)
    over = {k: bool(v) for k, v in stats.overflows(caps).items()}
    assert over == {"pairs": False, "per_tile": True, "clip": False, "shadow_pairs": False,
                    "shadow_wide": True, "shadow_slots": False, "shadow_near": True}
    assert not stats.overflows(caps._replace(shadow_near=101))["shadow_near"]
    assert bool(stats.overflow(caps))
    fits = stats._replace(per_tile_needed=8, shadow_wide_needed=4, shadow_near_needed=100)
    assert not bool(fits.overflow(caps))
    assert bool(fits._replace(crossing=1).overflow(caps))  # a crossing face needs clip
    plain = caps._replace(shadow_pairs=0, shadow_wide=0, shadow_slots=0)
    assert set(fits.overflows(plain)) == {"pairs", "per_tile", "clip"}


def test_traced_overflow_names_the_capacity(tmp_path):
    """Under an outer jit, where capacities cannot grow, an overflow stops with an error that
    names the capacity exceeded and its value."""
    import equinox as eqx
    import jax

    scene = _scene(tmp_path)
    caps = render_module.counted_capacities(render_module.canonicalize(scene))
    tiny = caps._replace(per_tile=1)  # the second field: the message is the one exceeded
    traced = eqx.filter_jit(lambda s: diffphong.render(s, capacities=tiny))
    with pytest.raises(Exception, match=r"capacity exceeded .*\(Capacities\.per_tile=1\)"):
        jax.block_until_ready(traced(scene))
