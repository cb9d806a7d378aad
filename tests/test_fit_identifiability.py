"""Parameters the images cannot determine are reported as such, never returned as answers;
standard errors agree with an independent computation."""

from __future__ import annotations

import json

import numpy as np
import pytest

import diffphong
from scenes import icosphere, material, scene_dict, write_scene


def _scene(tmp_path, **kw):
    return diffphong.load_scene(write_scene(
        tmp_path, scene_dict([("sphere.obj", material())], width=32, height=24, **kw),
        {"sphere.obj": icosphere(2)}))


def test_ambient_against_ambient_light(tmp_path, x64):
    import fitting

    truth = _scene(tmp_path)
    target = np.asarray(diffphong.render(truth))
    result = fitting.fit(truth, target, "ambient,ambient_light,diffuse")
    assert result.result == "unidentifiable" and not result.success
    assert result.standard_errors["ambient"] == fitting.UNIDENTIFIABLE
    assert result.standard_errors["ambient_light"] == fitting.UNIDENTIFIABLE
    # diffuse is still determined, and its standard error is a number per channel
    assert np.asarray(result.standard_errors["diffuse"]).shape == (3,)
    entries = result.identifiability["unidentifiable"]
    assert {tuple(sorted(e["parameters"])) for e in entries} == {("ambient_light", "objects[0].ambient")}
    assert "product ambient_light * ambient" in entries[0]["message"]
    # the fitted values are finite and still reproduce the image (one of many equivalent answers)
    assert np.all(np.isfinite(result.theta))
    assert result.residual < 1e-8
    json.dumps(result.report(), allow_nan=False)  # JSON-safe: no NaN or Infinity


@pytest.mark.slow
def test_far_light_makes_k_unidentifiable(tmp_path, x64):
    import fitting

    # 1e4 away and 1e4 times brighter: the image is ordinary, but 1/(d + k) is flat in k
    truth = _scene(tmp_path, lights=[{"position": [2e4, 2e4, 3e4], "intensity": 3.6e4}])
    target = np.asarray(diffphong.render(truth))
    assert 0.05 < target.mean() < 1.0
    result = fitting.fit(truth, target, "diffuse,attenuation_k")
    assert result.result == "unidentifiable"
    assert result.standard_errors["attenuation_k"] == fitting.UNIDENTIFIABLE
    messages = " ".join(e["message"] for e in result.identifiability["unidentifiable"])
    assert "attenuation_k" in messages and "far" in messages


@pytest.mark.slow
def test_near_light_k_is_identifiable(tmp_path, x64):
    """The same fit with the light near: nothing flagged, k determined."""
    import fitting

    truth = _scene(tmp_path, lights=[{"position": [0.9, 0.8, 1.6], "intensity": 1.0}])
    target = np.asarray(diffphong.render(truth))
    result = fitting.fit(truth, target, "diffuse,attenuation_k")
    assert result.result == "successful", result.message
    assert result.identifiability["unidentifiable"] == []
    assert isinstance(result.report()["standard_errors"]["attenuation_k"], float)


def test_standard_errors_match_finite_difference_jacobian(tmp_path, x64):
    """Diffuse only: the image is linear in it, so cov = sigma^2 (A^T A)^-1 with A from
    central differences of full renders (an independent path through render())."""
    import equinox as eqx
    import fitting

    truth = _scene(tmp_path)
    clean = np.asarray(diffphong.render(truth))
    noise = np.random.default_rng(3).normal(0.0, 0.02, clean.shape)
    result = fitting.fit(truth, clean + noise, "diffuse")
    x = np.asarray(result.values["diffuse"])
    cols = []
    for c in range(3):
        h = np.zeros(3)
        h[c] = 1e-4
        up = eqx.tree_at(lambda s: s.objects[0].material.diffuse, result.scene, x + h)
        dn = eqx.tree_at(lambda s: s.objects[0].material.diffuse, result.scene, x - h)
        cols.append(((np.asarray(diffphong.render(up)) - np.asarray(diffphong.render(dn))) / 2e-4).ravel())
    a = np.stack(cols, 1)
    r = (np.asarray(diffphong.render(result.scene)) - clean - noise).ravel()
    # the fit's residuals are those of the drawn pixels (3 channels each)
    on_object = np.repeat(np.asarray(diffphong.rasterize(truth).valid[..., 0]).ravel(), 3)
    sigma2 = np.sum(r[on_object] ** 2) / (on_object.sum() - 3)
    se = np.sqrt(np.diag(sigma2 * np.linalg.inv(a.T @ a)))
    np.testing.assert_allclose(result.standard_errors["diffuse"], se, rtol=1e-5)
    # and the estimate of the noise level is honest
    assert 0.018 < np.sqrt(sigma2) < 0.022
