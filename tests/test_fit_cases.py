"""Scenes for the fitting tests: truths, starts 30-50% away, and recovery checks.

(Also one fast test of the start construction itself, so the helpers cannot silently drift.)
"""

from __future__ import annotations

import numpy as np

import diffphong
from scenes import (icosphere, material, perspective_camera, rotation, scene_dict, torus,
                    transformed, write_scene)

# factors applied to the free values to get a start 30-50% away (alternating up and down)
FACTORS = (1.4, 0.65, 1.35, 0.6, 1.45, 0.7)


def _sphere(tmp_path, **kw):
    return write_scene(tmp_path, scene_dict([("sphere.obj", material())], **kw),
                       {"sphere.obj": icosphere(2)})


CASES = {
    # name: (builder(tmp_path) -> scene file, free names)
    "sphere": (lambda p: _sphere(p), "diffuse,specular,shininess"),
    "torus": (lambda p: write_scene(
        p, scene_dict([("torus.obj", material(diffuse=(0.3, 0.6, 0.4), shininess=35.0))],
                      camera=perspective_camera(eye=(0.0, 0.2, 3.2))),
        {"torus.obj": transformed(torus(), rotation((1, 0, 0), -55.0))}),
        "diffuse,specular,shininess"),
    "two_objects": (lambda p: write_scene(
        p, scene_dict([("a.obj", material(diffuse=(0.8, 0.3, 0.2), specular=0.5, shininess=15.0)),
                       ("b.obj", material(diffuse=(0.2, 0.4, 0.8), specular=0.2, shininess=60.0))]),
        {"a.obj": icosphere(2, radius=0.55, center=(-0.65, 0.0, 0.0)),
         "b.obj": icosphere(2, radius=0.55, center=(0.65, 0.0, 0.0))}),
        "diffuse,specular,shininess"),
    "two_lights": (lambda p: _sphere(p, lights=[
        {"position": [2.0, 2.0, 3.0], "intensity": [1.0, 0.9, 0.8]},
        {"position": [-2.5, 0.5, 2.0], "intensity": [0.5, 0.6, 0.7]}]),
        "specular,shininess,light_position"),
    "light_position": (lambda p: _sphere(p), "diffuse,light_position"),
    "near_light_k": (lambda p: _sphere(p, lights=[{"position": [0.9, 0.8, 1.6], "intensity": 1.0}],
                                       attenuation_k=0.5),
                     "diffuse,specular,shininess,attenuation_k"),
}


def start_scene(truth, free):
    """The truth with every free leaf moved 30-50% away (positions: each coordinate scaled)."""
    import fitting

    layout = fitting.make_layout(free, [truth])
    x = np.asarray(fitting.constrained(layout, fitting.to_theta(layout, truth)), np.float64)
    factors = np.resize(np.asarray(FACTORS), x.size)
    moved = x * factors
    return fitting.apply(layout, fitting.unconstrained(layout, moved), truth), layout


def relative_errors(layout, fitted_scene, truth):
    import fitting

    got = np.asarray(fitting.constrained(layout, fitting.to_theta(layout, fitted_scene)))
    want = np.asarray(fitting.constrained(layout, fitting.to_theta(layout, truth)))
    return np.abs(got - want) / np.abs(want)


_WRITTEN: dict = {}


def truth_and_target(tmp_path, case):
    """The case's truth (its files written once per session, so that tests of one case share
    compiled functions: a mesh path is part of a scene's static structure) and its render."""
    build, free = CASES[case]
    if case not in _WRITTEN:
        folder = tmp_path / case
        folder.mkdir()
        _WRITTEN[case] = build(folder)
    truth = diffphong.load_scene(_WRITTEN[case])
    return truth, np.asarray(diffphong.render(truth), np.float64), free


def test_start_is_30_to_50_percent_away(tmp_path):
    truth, _, free = truth_and_target(tmp_path, "two_lights")
    start, layout = start_scene(truth, free)
    rel = relative_errors(layout, start, truth)
    assert rel.shape == (3 + 1 + 6,)
    assert np.all((rel >= 0.3 - 1e-6) & (rel <= 0.5 + 1e-6)), rel
    # light positions move by 30-50% of their distance from the origin as a whole, too
    for i in range(2):
        p0 = np.asarray(truth.lights[i].position)
        p1 = np.asarray(start.lights[i].position)
        assert 0.3 <= np.linalg.norm(p1 - p0) / np.linalg.norm(p0) <= 0.5
