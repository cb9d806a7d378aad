"""`diffphong fit`: a fit over two views, and bad input that leaves outputs untouched."""

from __future__ import annotations

import json

import numpy as np
import pytest

import diffphong
from diffphong_apps import cli
from scenes import icosphere, material, scene_dict, write_scene

OLD_JSON = b'{"old": "fitted scene, must survive"}\n'
OLD_PNG = b"\x89PNG old preview bytes"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Scene, a second view (other light), their targets and a start (written once: a mesh
    path is part of the compiled functions' structure)."""
    tmp_path = tmp_path_factory.mktemp("fit_cli")
    truth = scene_dict([("sphere.obj", material())], width=32, height=24)
    other = dict(truth, lights=[{"position": [-2.0, 1.0, 2.5], "intensity": 0.8}])
    paths = {"truth": write_scene(tmp_path, truth, {"sphere.obj": icosphere(2)}, "truth.json"),
             "other": write_scene(tmp_path, other, {}, "other.json")}
    for name in ("truth", "other"):
        paths[name + "_exr"] = tmp_path / f"{name}.exr"
        diffphong.write_image(paths[name + "_exr"], diffphong.render(diffphong.load_scene(paths[name])))
    start = json.loads(paths["truth"].read_text())
    start["objects"][0]["material"].update(diffuse=[0.45, 0.7, 0.2], shininess=30.0)
    paths["start"] = tmp_path / "start.json"
    paths["start"].write_text(json.dumps(start))
    return paths


@pytest.fixture
def files(inputs, tmp_path):
    """The inputs, and pre-existing outputs that a failed run must leave as they are."""
    paths = dict(inputs)
    paths["out"] = tmp_path / "fitted.json"
    paths["png"] = tmp_path / "fitted.png"
    paths["out"].write_bytes(OLD_JSON)
    paths["png"].write_bytes(OLD_PNG)
    return paths


def _run(capsys, *argv):
    try:
        code = cli.main(["--no-compile-cache", "fit", *map(str, argv)])
    except SystemExit as exc:  # argparse's own errors (also one "error:" line)
        code = exc.code
    return code, capsys.readouterr()


def _fails(capsys, files, *argv, expect: str):
    code, out = _run(capsys, *argv)
    lines = out.err.strip().splitlines()
    assert code != 0
    assert len(lines) == 1 and lines[0].startswith("error: "), out.err
    assert expect in lines[0], lines[0]
    assert files["out"].read_bytes() == OLD_JSON and files["png"].read_bytes() == OLD_PNG


def test_missing_target(capsys, files, tmp_path):
    _fails(capsys, files, files["start"], tmp_path / "nope.exr", "--free", "diffuse",
           "-o", files["out"], expect="nope.exr")


def test_corrupt_target(capsys, files, tmp_path):
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"not an exr at all" * 10)
    _fails(capsys, files, files["start"], bad, "--free", "diffuse", "-o", files["out"],
           expect="bad.exr")


def test_wrong_size_target(capsys, files, tmp_path):
    small = tmp_path / "small.exr"
    diffphong.write_image(small, np.zeros((10, 12, 3), np.float32))
    _fails(capsys, files, files["start"], small, "--free", "diffuse", "-o", files["out"],
           expect="12x10")


def test_non_finite_target(capsys, files, tmp_path):
    image = np.asarray(diffphong.read_image(files["truth_exr"])).copy()
    image[3, 5, 1] = np.inf
    path = tmp_path / "inf.exr"
    diffphong.write_image(path, image)
    _fails(capsys, files, files["start"], path, "--free", "diffuse", "-o", files["out"],
           expect="non-finite")


def test_non_finite_second_view(capsys, files, tmp_path):
    image = np.asarray(diffphong.read_image(files["other_exr"])).copy()
    image[0, 0, 0] = -np.inf
    path = tmp_path / "inf2.exr"
    diffphong.write_image(path, image)
    _fails(capsys, files, files["start"], files["truth_exr"], f"{files['other']}={path}",
           "--free", "diffuse", "-o", files["out"], expect="inf2.exr")


@pytest.mark.parametrize("names, expect", [("diffuse,glossiness", "glossiness"),
                                           ("objects[3].diffuse", "objects[3]"),
                                           ("lights[0].colour", "colour"),
                                           (" , ", "nothing is free")])
def test_bad_free_names(capsys, files, names, expect):
    _fails(capsys, files, files["start"], files["truth_exr"], "--free", names, "-o", files["out"],
           expect=expect)


def test_bad_solver_and_steps(capsys, files):
    _fails(capsys, files, files["start"], files["truth_exr"], "--free", "diffuse", "--solver",
           "newton", "-o", files["out"], expect="newton")
    _fails(capsys, files, files["start"], files["truth_exr"], "--free", "diffuse",
           "--max-steps", "0", "-o", files["out"], expect="--max-steps")


def test_empty_mask(capsys, files, tmp_path):
    mask = tmp_path / "mask.png"
    diffphong.write_image(mask, np.zeros((24, 32, 3), np.float32))
    _fails(capsys, files, files["start"], files["truth_exr"], "--free", "diffuse", "--mask", mask,
           "-o", files["out"], expect="no pixel")


@pytest.mark.slow  # ~15 s cold; in .ci/run's slow step
def test_fit_two_views(capsys, files):
    code, out = _run(capsys, files["start"], files["truth_exr"],
                     f"{files['other']}={files['other_exr']}", "--free", "diffuse,shininess",
                     "-o", files["out"])
    assert code == 0, out.err
    progress = [l for l in out.err.splitlines() if l.startswith("iteration")]
    assert progress and "residual" in progress[0] and "step" in progress[0]
    data = json.loads(files["out"].read_text())
    fit = data["fit"]
    assert fit["result"] == "successful" and fit["solver"] == "lm"
    np.testing.assert_allclose(data["objects"][0]["material"]["diffuse"], [0.7, 0.5, 0.3], rtol=1e-4)
    np.testing.assert_allclose(data["objects"][0]["material"]["shininess"], 20.0, rtol=1e-4)
    assert len(fit["standard_errors"]["diffuse"]) == 3
    assert fit["iterations"] == len(progress) and len(fit["views"]) == 2
    for key in ("residual", "wall_seconds", "compile_seconds", "identifiability"):
        assert key in fit
    preview = diffphong.read_image(files["png"])
    assert preview.shape == (2 * 24, 3 * 32, 3)
    # the middle panel is the fitted render, which matches the target panel to 8-bit rounding
    np.testing.assert_allclose(preview[:24, 32:64], preview[:24, :32], atol=2e-2)
