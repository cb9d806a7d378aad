"""data_synth's sampler and dataset writer, and `diffphong synth`."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from data_synth import (MESH_KINDS, SceneRanges, parameter_values, perturb_scene, rng_from_seed,
                        sample_scene, write_dataset, write_scene)
from diffphong import DiffphongError, load_scene, read_image, render

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_same_seed_same_scene_and_different_seeds_differ():
    a, b = sample_scene(5).scene, sample_scene(5).scene
    assert a == b
    assert a["synth"]["seed"] == 5
    assert sample_scene(6).scene["lights"] != a["lights"]
    # a jax key and a numpy Generator seed it too, reproducibly
    key = jax.random.PRNGKey(3)
    assert sample_scene(key).scene == sample_scene(jax.random.PRNGKey(3)).scene
    assert sample_scene(key).scene != sample_scene(jax.random.PRNGKey(4)).scene
    assert sample_scene(np.random.default_rng(9)).scene == sample_scene(
        np.random.default_rng(9)).scene


def test_samples_stay_within_the_ranges():
    ranges = SceneRanges(diffuse=(0.3, 0.4), shininess=(10.0, 12.0), lights=(1, 3),
                         light_distance=(3.0, 3.5), attenuation_k=(0.2, 0.3),
                         camera_distance=(5.0, 6.0), light_spread_deg=30.0,
                         mesh_kinds=("torus", "cube"), mesh_detail=1)
    counts = set()
    for seed in range(40):
        s = sample_scene(seed, ranges).scene
        m = s["objects"][0]["material"]
        assert all(0.3 <= d <= 0.4 for d in m["diffuse"])
        assert 10.0 <= m["shininess"] <= 12.0
        assert 0.2 <= s["attenuation_k"] <= 0.3
        eye = np.asarray(s["camera"]["eye"])
        assert 5.0 <= np.linalg.norm(eye) <= 6.0
        counts.add(len(s["lights"]))
        for light in s["lights"]:
            p = np.asarray(light["position"])
            assert 3.0 - 1e-9 <= np.linalg.norm(p) <= 3.5 + 1e-9
            cos = p @ eye / (np.linalg.norm(p) * np.linalg.norm(eye))
            assert cos >= np.cos(np.radians(30.0)) - 1e-9  # on the camera's side
        assert s["synth"]["mesh_kind"] in ("torus", "cube")
    assert counts == {1, 2, 3}


@pytest.mark.parametrize("bad", [dict(diffuse=(0.5, 0.2)), dict(shininess=(0.0, 5.0)),
                                 dict(lights=(0, 2)), dict(mesh_kinds=("teapot",)),
                                 dict(camera_elevation_deg=(0.0, 95.0)),
                                 dict(attenuation_k=(-1.0, 1.0))])
def test_bad_ranges_are_refused_naming_the_field(bad):
    with pytest.raises(DiffphongError, match=f"SceneRanges.{next(iter(bad))}"):
        SceneRanges(**bad)


def test_bad_seed_is_refused():
    with pytest.raises(DiffphongError, match="seed"):
        rng_from_seed(-1)
    with pytest.raises(DiffphongError, match="seed"):
        rng_from_seed("seven")


@pytest.mark.parametrize("kind", MESH_KINDS)
def test_every_mesh_kind_is_in_view_and_lit_from_the_camera_side(kind):
    """Projects the mesh with the camera of SCENE_FORMAT.md: it lies in front of the camera,
    between near and far, inside the field of view, and not filling it all."""
    for seed in range(5):
        s = sample_scene(seed, SceneRanges(mesh_detail=1), width=24, height=20, mesh_kind=kind)
        cam = s.scene["camera"]
        eye, target = np.asarray(cam["eye"]), np.asarray(cam["target"])
        f = (target - eye) / np.linalg.norm(target - eye)
        r = np.cross(f, cam["up"])
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        rel = s.vertices - eye
        depth = rel @ f
        assert np.all((depth > cam["near"]) & (depth < cam["far"])), kind
        tan = np.tan(np.radians(cam["fov_y_deg"]) / 2)
        x = (rel @ r) / (depth * tan * 24 / 20)
        y = (rel @ u) / (depth * tan)
        assert np.all(np.abs(x) < 1) and np.all(np.abs(y) < 1), kind  # wholly in view
        assert np.ptp(y) > 0.2, kind  # and not a speck
        for light in s.scene["lights"]:
            assert np.dot(light["position"], eye) > 0  # on the camera's side of the object


def test_perturb_moves_each_parameter_by_the_asked_relative_amount(tmp_path):
    sample = sample_scene(2, SceneRanges(lights=(2, 2), mesh_detail=1), width=8, height=8)
    scene = load_scene(write_scene(tmp_path, sample.scene, {"mesh.obj": (sample.vertices,
                                                                        sample.faces)}))
    names = ["diffuse", "shininess", "attenuation_k", "light_position"]
    before = parameter_values(scene, names)
    after = parameter_values(perturb_scene(scene, names, 0, 0.3, 0.5), names)
    for name in ("diffuse", "shininess", "attenuation_k"):
        ratio = np.asarray(after[name]) / np.asarray(before[name])
        change = np.maximum(ratio, 1 / ratio) - 1
        assert np.all((change >= 0.3 - 1e-5) & (change <= 0.5 + 1e-5)), name
    assert len(after["light_position"]) == 2  # one triple per light
    for p0, p1 in zip(before["light_position"], after["light_position"]):
        moved = np.linalg.norm(np.subtract(p1, p0)) / np.linalg.norm(p0)
        assert 0.3 - 1e-5 <= moved <= 0.5 + 1e-5
    # reproducible from the seed; the original is untouched
    assert parameter_values(perturb_scene(scene, names, 0, 0.3, 0.5), names) == after
    assert parameter_values(scene, names) == before


def test_write_dataset_truth_renders_the_target(tmp_path):
    out = tmp_path / "data"
    # one mesh kind and one light: every scene shares one compiled renderer
    ranges = SceneRanges(mesh_detail=1, mesh_kinds=("blob",))
    index = write_dataset(out, 3, 11, ranges, width=20, height=16, progress=False)
    assert index["seed"] == 11 and index["count"] == 3 and len(index["scenes"]) == 3
    assert json.loads((out / "index.json").read_text()) == index
    rows = list(csv.DictReader((out / "index.csv").open()))
    assert [r["name"] for r in rows] == ["scene_0000", "scene_0001", "scene_0002"]
    for entry in index["scenes"]:
        for key in ("scene", "start", "target", "preview", "mesh"):
            assert (out / entry[key]).is_file(), entry[key]
        data = json.loads((out / entry["scene"]).read_text())
        assert data["synth"]["seed"] == {"seed": 11, "index": entry["index"], "count": 3}
        truth = load_scene(out / entry["scene"])
        target = read_image(out / entry["target"])
        assert target.shape == (16, 20, 3)
        np.testing.assert_allclose(np.asarray(render(_shared(truth))), target, atol=1e-6)
        values = data["ground_truth"]["values"]
        assert values == parameter_values(truth, list(values))
        start = parameter_values(load_scene(out / entry["start"]), ["diffuse", "shininess"])
        assert start["diffuse"] != values["diffuse"] and start["shininess"] != values["shininess"]
    # the same seed writes the same dataset
    again = write_dataset(tmp_path / "again", 3, 11, ranges, width=20, height=16,
                          progress=False)
    for a, b in zip(index["scenes"], again["scenes"]):
        ta = json.loads((out / a["scene"]).read_text())
        tb = json.loads((tmp_path / "again" / b["scene"]).read_text())
        assert ta["ground_truth"] == tb["ground_truth"]


def _shared(scene):
    """`scene` without its mesh paths (static fields): scenes of one mesh kind then share a
    compiled renderer instead of compiling once per file."""
    objects = tuple(dataclasses.replace(o, mesh=dataclasses.replace(o.mesh, path=""))
                    for o in scene.objects)
    return dataclasses.replace(scene, objects=objects)


def _cli(*args, cwd=ROOT):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    return subprocess.run([sys.executable, "-m", "diffphong_apps", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow  # ~25 s cold; in .ci/run's slow step
def test_synth_command_writes_the_dataset_and_refuses_bad_input(tmp_path):
    out = tmp_path / "ds"
    done = _cli("synth", str(out), "--count", "2", "--seed", "4", "--size", "16x12",
                "--mesh", "cube", "--detail", "1")
    assert done.returncode == 0, done.stderr
    index = json.loads((out / "index.json").read_text())
    assert [e["mesh_kind"] for e in index["scenes"]] == ["cube", "cube"]
    assert read_image(out / index["scenes"][1]["preview"]).shape == (12, 16, 3)

    bad = _cli("synth", str(tmp_path / "x"), "--size", "16by12")
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("error: --size")
    assert not (tmp_path / "x").exists()
    bad = _cli("synth", str(tmp_path / "missing" / "ds"), "--count", "1")
    assert bad.returncode == 2 and "does not exist" in bad.stderr
    bad = _cli("synth", str(tmp_path / "y"), "--count", "0")
    assert bad.returncode == 2 and "--count" in bad.stderr
