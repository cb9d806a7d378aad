"""Every example runs to completion with --quick, and its numbers meet the claims it prints.

Each example's `main(argv)` returns what it measured and its checks (what, value, limit,
holds); the tests assert the checks and, independently, the key numbers themselves.
"""

from __future__ import annotations

import importlib.util
import os

import pytest

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")


def run_example(name: str, out) -> dict:
    spec = importlib.util.spec_from_file_location(f"example_{name}",
                                                  os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.main(["--quick", "--out", str(out)])
    failed = [c for c in result["checks"] if not c[3]]
    assert not failed, failed
    assert result["ok"]
    assert os.path.getsize(result["figure"]) > 1000  # a picture was written
    return result


@pytest.mark.slow  # ~15 s cold; in .ci/run's slow step
def test_batch_render(tmp_path):
    r = run_example("batch_render", tmp_path)
    assert r["difference_light"] < 1e-4 and r["difference_shade"] < 1e-4


@pytest.mark.slow
def test_recover_material(tmp_path):
    r = run_example("recover_material", tmp_path)
    assert r["max_relative_error"] < 1e-4


@pytest.mark.slow
def test_recover_light(tmp_path):
    r = run_example("recover_light", tmp_path)
    assert r["max_relative_error"] < 1e-4


@pytest.mark.slow
def test_shading_modes(tmp_path):
    r = run_example("shading_modes", tmp_path)
    e = r["errors"]
    for col in range(len(r["faces"])):
        assert e["phong"][col] < e["gouraud"][col] < e["flat"][col]
    for mode in e:
        assert all(b < a for a, b in zip(e[mode], e[mode][1:]))


@pytest.mark.slow
def test_joint_fit(tmp_path):
    r = run_example("joint_fit", tmp_path)
    assert r["single_flagged"] and not r["joint_flagged"]
    assert r["max_relative_error"] < 0.05


@pytest.mark.slow
def test_anneal_sigma(tmp_path):
    r = run_example("anneal_sigma", tmp_path)
    traces = [row[4] for row in r["rows"]]
    assert traces == [traces[0]] * len(traces)
    assert all(row[3] == 0.0 for row in r["rows"][1:])


@pytest.mark.slow  # a soft fit with soft shadows and a free light: minutes cold
def test_light_from_shadow(tmp_path):
    r = run_example("light_from_shadow", tmp_path)
    assert r["error"] < 1e-2 * 2.9  # within 1% of the light's distance from the origin
    assert r["gain"] > 1.25  # the shadow shrinks the standard errors


@pytest.mark.slow
def test_recover_texture(tmp_path):
    r = run_example("recover_texture", tmp_path)
    assert r["relative_error"] <= 1e-3
    assert 0.90 <= r["coverage"] <= 0.99
    assert r["seen"] > 0
