"""Mitsuba 3's renders as targets (SCENE_FORMAT.md, "Matching a physically based renderer"):
examples/fit_mitsuba.py at full settings recovers the reflectance within 1% per channel and the
light within 1% of its distance, on an icosphere and a blob, at 96x96 and 256x256.

Mitsuba is optional (`.[bench]`) and needs an LLVM of version 19 or later: without them the
test is skipped, with the reason that `diffphong.mitsuba.import_mitsuba` gives.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

EXAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples",
                       "fit_mitsuba.py")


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
