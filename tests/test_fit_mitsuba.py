"""Mitsuba 3's renders as targets (SCENE_FORMAT.md, "Matching a physically based renderer"):
examples/fit_mitsuba.py at full settings recovers the reflectance within 1% per channel and the
light within 1% of its distance, on an icosphere and a blob, at 96x96 and 256x256;
examples/fit_mitsuba_shadow.py recovers a ball's and the ground's reflectances (within 1%)
and the light (within 1% of its distance) from Mitsuba's image of the ball on the ground with
shadows on, and misses by 10% or more without them.

Mitsuba is optional (`.[bench]`) and needs an LLVM of version 19 or later: without them the
test is skipped, with the reason that `diffphong.mitsuba.import_mitsuba` gives.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")
EXAMPLE = os.path.join(EXAMPLES, "fit_mitsuba.py")


def _example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}",
                                                  os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _mitsuba_or_skip():
    from diffphong.mitsuba import MitsubaUnavailable, import_mitsuba

    try:
        import_mitsuba()
    except MitsubaUnavailable as exc:
        pytest.skip(str(exc))


def test_matching_scene_is_the_page_mapping(tmp_path):
    """The scene that matches Mitsuba: diffuse = rho, intensity = I / pi, inverse square law,
    no specular or ambient term, supersampling (no Mitsuba needed)."""
    import math

    import diffphong
    from diffphong.mitsuba import matching_scene, vertex_normals, write_ply
    from scenes import icosphere

    vertices, faces = icosphere(1)
    write_ply(tmp_path / "m.ply", vertices, faces)
    data = matching_scene("m.ply", reflectance=(0.6, 0.45, 0.3), light_position=(2, 2, 3),
                          intensity=10.0, width=8, height=6, supersampling=3)
    path = tmp_path / "scene.json"
    import json
    path.write_text(json.dumps(data))
    scene = diffphong.load_scene(path)
    np.testing.assert_allclose(np.asarray(scene.lights[0].intensity), 10.0 / math.pi, rtol=1e-6)
    assert float(scene.attenuation.quadratic) == 1.0
    assert float(scene.attenuation.constant) == float(scene.attenuation.linear) == 0.0
    assert scene.raster.supersampling == 3
    assert float(np.max(np.asarray(scene.objects[0].material.specular))) == 0.0
    # the PLY's normals are the page's vertex normals, read back as the file's
    np.testing.assert_allclose(np.asarray(scene.objects[0].mesh.normals),
                               vertex_normals(vertices, faces), atol=1e-6)


@pytest.mark.slow
def test_fit_mitsuba_targets(tmp_path):
    _mitsuba_or_skip()
    spec = importlib.util.spec_from_file_location("example_fit_mitsuba", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.main(["--out", str(tmp_path)])
    failed = [c for c in result["checks"] if not c[3]]
    assert not failed, failed
    claimed = [c for c in result["cases"]
               if c["supersampling"] == module.SUPERSAMPLING and not c["mask_terminator"]]
    assert {(c["name"], c["side"]) for c in claimed} == {
        (name, side) for name in ("icosphere", "blob") for side in (96, 256)}
    for case in claimed:
        assert np.max(case["rho_error"]) < 0.01, case
        assert case["light_error"] < 0.01, case
    assert os.path.getsize(result["figure"]) > 1000


def test_matching_scene_of_several_meshes_with_shadows(tmp_path):
    """Several (mesh, reflectance) pairs: one object each, in order, with their own diffuse;
    `shadows=True` turns on the page's shadows with the default bias (no Mitsuba needed)."""
    import json

    import diffphong
    from diffphong.mitsuba import matching_scene, write_ply
    from scenes import grid_plane, icosphere

    write_ply(tmp_path / "ball.ply", *icosphere(1))
    write_ply(tmp_path / "ground.ply", *grid_plane(4.0, 1))
    pairs = [("ball.ply", (0.7, 0.45, 0.25)), ("ground.ply", 0.5)]
    for shadows in (True, False):
        data = matching_scene(pairs, light_position=(1, 2, 3), intensity=10.0, width=8,
                              height=6, shadows=shadows)
        path = tmp_path / f"scene_{shadows}.json"
        path.write_text(json.dumps(data))
        scene = diffphong.load_scene(path)
        assert len(scene.objects) == 2
        np.testing.assert_allclose(np.asarray(scene.objects[0].material.diffuse),
                                   (0.7, 0.45, 0.25), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(scene.objects[1].material.diffuse), 0.5, rtol=1e-6)
        assert (scene.shadows is not None) == shadows
    with pytest.raises(ValueError, match="reflectance"):
        matching_scene(pairs, reflectance=(0.5, 0.5, 0.5), light_position=(1, 2, 3),
                       intensity=1.0)


@pytest.mark.slow  # two 96x96 fits with 36 samples a pixel, one with shadows: ~2 minutes
def test_fit_mitsuba_ball_on_the_ground(tmp_path):
    _mitsuba_or_skip()
    module = _example("fit_mitsuba_shadow")
    result = module.main(["--out", str(tmp_path)])
    failed = [c for c in result["checks"] if not c[3]]
    assert not failed, failed
    on, off = result["cases"]
    assert on["shadows"] and not off["shadows"] and on["side"] == 96
    assert on["result"] == "successful"
    assert np.max(on["ball_error"]) < 0.01 and np.max(on["ground_error"]) < 0.01, on
    assert on["light_error"] < 0.01, on
    # without shadows the lit ground around the shadow and the ball cannot both fit
    assert max(off["rho_error"], off["light_error"]) > 0.1, off
    assert os.path.getsize(result["figure"]) > 1000
