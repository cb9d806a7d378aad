"""Texture fits (fitting.texels): the normal equations it assembles from the texture's
structure against the dense Jacobian of the residuals (jax.jacfwd over every texel), its
banded inverse diagonal against NumPy's inverse, recovery of a texture with the global
numbers, the unseen texels, calibration of the per-texel standard errors, and bad input."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong
import fitting
from data_synth.textures import BALL_LIGHT, BALL_SHININESS, BALL_SPECULAR, textured_ball
from diffphong import DiffphongError
from fitting import texels as tx
from fitting.fitter import check_inputs
from fitting.objective import _view_residual, build_problem
from fitting.params import apply, make_layout, to_theta

FREE = "diffuse,specular,shininess,light_position"
KEY = "objects[0].diffuse"


def _ball(folder, size=64, texture_size=8, views=2, render=True, **start):
    truths, starts, texels = textured_ball(str(folder), size=size, texture_size=texture_size,
                                           views=views, start=start or None)
    load = lambda name, k: diffphong.load_scene(os.path.join(folder, f"{name}_{k}.json"))  # noqa: E731
    scenes = [load("start", k) for k in range(views)]
    targets = [np.asarray(diffphong.render(load("truth", k))) if render else
               np.zeros((size, size, 3)) for k in range(views)]
    return scenes, targets, texels


@pytest.mark.slow  # ~20 s: the dense Jacobian of every texel compiles
def test_normal_equations_equal_the_dense_jacobian(tmp_path):
    """Every block the fitter assembles (gradients, the texel stencil, the coupling to the
    global numbers, their Gram matrix) equals J^T J and J^T r of the dense Jacobian, and the
    step it solves equals the dense damped normal equations' solution."""
    scenes, targets, _ = _ball(tmp_path, size=32, texture_size=4)
    targets = [t * 1.1 + 0.01 for t in targets]  # a residual everywhere
    scenes, targets, sqrt_w = check_inputs(scenes, targets, None, None, "lm", 10, 0)
    units, rest = tx.split_free(FREE, scenes)
    layout = make_layout(rest, scenes)
    problem = build_problem(scenes, targets, layout, sqrt_w)
    theta = jnp.asarray(to_theta(layout, scenes[0]), jnp.float32)
    texels = jnp.asarray(scenes[0].objects[0].material.diffuse.texels)
    lin = jax.device_get(tx._linearize(theta, [texels], problem, tuple(units)))

    def residuals(theta, t):
        return jnp.concatenate([_view_residual(tx._with_texels(apply(layout, theta, s), units,
                                                               [t]), v)
                                for s, v in zip(problem.scenes, problem.views)])

    r = np.asarray(residuals(theta, texels), np.float64)
    n_tex = texels.size
    j_tex = np.asarray(jax.jacfwd(residuals, 1)(theta, texels), np.float64).reshape(len(r), -1)
    j_theta = np.asarray(jax.jacfwd(residuals, 0)(theta, texels), np.float64)
    jac = np.concatenate([j_tex, j_theta], 1)
    gram, grad = jac.T @ jac, jac.T @ r
    scale = np.abs(gram).max()
    np.testing.assert_allclose(np.asarray(lin["g"][0]).reshape(-1), grad[:n_tex],
                               atol=1e-5 * np.abs(grad).max())
    np.testing.assert_allclose(lin["g_theta"], grad[n_tex:], atol=1e-5 * np.abs(grad).max())
    np.testing.assert_allclose(np.asarray(lin["coupling"][0]).reshape(n_tex, -1),
                               gram[:n_tex, n_tex:], atol=1e-5 * scale)
    np.testing.assert_allclose(lin["a_theta"], gram[n_tex:, n_tex:], atol=1e-5 * scale)
    stencil, dense = np.asarray(lin["stencil"][0]), np.zeros((n_tex, n_tex))
    width = texels.shape[1]
    for q in range(texels.shape[0] * width):
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                for c in range(3):
                    value = stencil[q, 3 * (di + 1) + (dj + 1), c]
                    if value:
                        dense[3 * q + c, 3 * (q + di * width + dj) + c] += value
    np.testing.assert_allclose(dense, gram[:n_tex, :n_tex], atol=1e-5 * scale)
    assert np.count_nonzero(dense) > n_tex  # neighbours are coupled: not a diagonal

    # the variable-projection step: the damped Schur complement, texels to first order
    lam = 1e-2
    d_theta, d_tex, _ = tx._theta_step(lin, units, lam)
    damped = gram.copy()
    diag = np.diag(gram).copy()
    damped[np.arange(n_tex), np.arange(n_tex)] += tx.JITTER * diag[:n_tex]
    damped[n_tex + np.arange(layout.size), n_tex + np.arange(layout.size)] += lam * diag[n_tex:]
    keep = np.concatenate([diag[:n_tex] > 0, np.ones(layout.size, bool)])
    solution = np.zeros(len(diag))
    solution[keep] = np.linalg.solve(damped[np.ix_(keep, keep)], -grad[keep])
    np.testing.assert_allclose(d_theta, solution[n_tex:], rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(d_tex[0].reshape(-1), solution[:n_tex], rtol=1e-3,
                               atol=1e-4 * np.abs(solution[:n_tex]).max())


def test_inverse_diagonal_of_a_banded_matrix():
    rng = np.random.default_rng(0)
    count, band = 60, 7
    a = np.zeros((count, count))
    for d in range(band + 1):
        values = rng.uniform(-1, 1, count - d)
        a += np.diag(values, d) + (np.diag(values, -d) if d else 0)
    a += np.eye(count) * (np.abs(a).sum(1).max() + 1.0)  # diagonally dominant: SPD
    ab = np.zeros((band + 1, count))
    for d in range(band + 1):
        ab[band - d, d:] = np.diag(a, d)
    import scipy.linalg
    chol = scipy.linalg.cholesky_banded(ab, lower=False)
    np.testing.assert_allclose(tx._inverse_diagonal(chol), np.diag(np.linalg.inv(a)),
                               rtol=1e-10)


@pytest.mark.slow
def test_texture_and_globals_recovered_noise_free(tmp_path):
    scenes, targets, truth = _ball(tmp_path, size=96, texture_size=16, views=4)
    result = fitting.fit(scenes, targets, FREE)
    assert result.success, result.message
    fitted, unseen = result.values[KEY], result.unseen[KEY]
    seen = ~unseen
    assert 0.2 * seen.size < seen.sum() < seen.size  # the lit side seen, the dark side not
    assert np.max(np.abs(fitted - truth)[seen] / truth[seen]) <= 1e-3
    np.testing.assert_allclose(result.values["light_position"], BALL_LIGHT, rtol=1e-3)
    np.testing.assert_allclose(result.values["specular"], [BALL_SPECULAR] * 3, rtol=1e-3)
    np.testing.assert_allclose(result.values["shininess"], BALL_SHININESS, rtol=1e-3)
    # unidentified texels keep the start's grey, with no standard error
    assert np.all(fitted[unseen] == 0.5)
    assert np.all(np.isnan(result.standard_errors[KEY][unseen]))
    assert np.all(np.isfinite(result.standard_errors[KEY][seen]))
    # the fitted scene carries the fitted texels
    np.testing.assert_array_equal(
        np.asarray(result.scene[0].objects[0].material.diffuse.texels), fitted.astype(np.float32))


@pytest.mark.slow
def test_texels_alone_are_one_closed_form_solve(tmp_path):
    """With everything else fixed at the truth the texels enter linearly: no iteration."""
    scenes, targets, truth = _ball(tmp_path, size=64, texture_size=8,
                                   light=BALL_LIGHT, specular=BALL_SPECULAR,
                                   shininess=BALL_SHININESS)
    result = fitting.fit(scenes, targets, "diffuse")
    seen = ~result.unseen[KEY]
    assert result.iterations == 0 and result.success
    assert np.max(np.abs(result.values[KEY] - truth)[seen] / truth[seen]) <= 1e-4


@pytest.mark.slow
def test_texel_standard_errors_are_calibrated(tmp_path):
    """Over noise draws (sigma 0.01), the 95% intervals hold the truth for 90-99% of the
    seen texels, and the standard errors match the spread of the estimates."""
    scenes, clean, truth = _ball(tmp_path, size=96, texture_size=16, views=4)
    rng = np.random.default_rng(3)
    inside, estimates, errors = [], [], []
    for _ in range(8):
        noisy = [t + rng.normal(0.0, 0.01, t.shape) for t in clean]
        result = fitting.fit(scenes, noisy, FREE)
        seen = ~result.unseen[KEY]
        se = result.standard_errors[KEY]
        inside.append(np.mean(np.abs(result.values[KEY] - truth)[seen] <= 1.96 * se[seen]))
        estimates.append(np.where(seen, result.values[KEY], np.nan))
        errors.append(np.where(seen, se, np.nan))
    coverage = float(np.mean(inside))
    assert 0.90 <= coverage <= 0.99, coverage
    spread = np.nanstd(np.stack(estimates), axis=0, ddof=1)
    ratio = np.nanmedian(spread / np.nanmean(np.stack(errors), axis=0))
    assert 0.8 <= ratio <= 1.2, ratio


def test_bad_texture_fits_are_refused(tmp_path):
    scenes, targets, _ = _ball(tmp_path, size=32, texture_size=4, views=1, render=False)
    with pytest.raises(DiffphongError, match="solver"):
        fitting.fit(scenes, targets, FREE, solver="bfgs")
    soft = [s.__class__(**{**{f: getattr(s, f) for f in s.__dataclass_fields__},
                           "raster": diffphong.Raster(sigma=s.raster.sigma, gamma=s.raster.gamma,
                                                      mode="soft")}) for s in scenes]
    with pytest.raises(DiffphongError, match="hard mode"):
        fitting.fit(soft, targets, FREE)
    with pytest.raises(DiffphongError, match="fit_batch"):
        fitting.fit_batch(scenes, targets, FREE)
    import equinox as eqx
    shiny = [eqx.tree_at(lambda s: s.objects[0].material.shininess, s,
                         diffphong.Texture(np.full((4, 4, 1), 20.0))) for s in scenes]
    with pytest.raises(DiffphongError, match="shininess"):
        fitting.fit(shiny, targets, "objects[0].shininess")


def test_synth_textured_dataset(tmp_path):
    """`diffphong synth --textured`: the truth's texture is written beside its scene and is
    what renders the target; the start's texture is uniform."""
    from data_synth import write_dataset

    index = write_dataset(tmp_path / "data", 1, 0, width=32, height=32, textured="checkers",
                          texture_size=16, progress=False)
    folder = tmp_path / "data" / index["scenes"][0]["name"]
    scene = diffphong.load_scene(folder / "scene.json")
    texels = np.asarray(scene.objects[0].material.diffuse.texels)
    assert texels.shape == (16, 16, 3) and len(np.unique(texels[..., 0])) == 2  # checkers
    assert scene.objects[0].mesh.uv is not None
    target = diffphong.read_image(folder / "target.exr")
    np.testing.assert_allclose(np.asarray(diffphong.render(scene)), target, atol=1e-6)
    start = diffphong.load_scene(folder / "start.json")
    start_texels = np.asarray(start.objects[0].material.diffuse.texels)
    assert np.ptp(start_texels.reshape(-1, 3), axis=0).max() == 0.0
    with pytest.raises(DiffphongError, match="textured"):
        write_dataset(tmp_path / "bad", 1, 0, textured="marble", progress=False)


@pytest.mark.slow
def test_gradcheck_covers_texels(tmp_path, x64):
    """`diffphong.gradcheck` (float64 central differences) reaches a texture's texels."""
    _ball(tmp_path, size=24, texture_size=4, views=1)
    scene = diffphong.load_scene(os.path.join(tmp_path, "truth_0.json"))
    report = diffphong.gradcheck(scene, params=["diffuse"], max_elements=4)
    assert {r.parameter for r in report.rows} == {"objects[0].material.diffuse.texels"}
    assert len(report.rows) == 4 and report.ok, report.failures


def test_save_scene_writes_textures_beside_it_exactly(tmp_path):
    """A texture's texels (fitted ones) go beside the saved scene as linear EXR and load back
    bit for bit; one made in Python has no file until save_scene writes it."""
    import equinox as eqx

    _ball(tmp_path, size=16, texture_size=4, views=1, render=False)
    scene = diffphong.load_scene(os.path.join(tmp_path, "truth_0.json"))
    texels = np.random.default_rng(0).uniform(0.0, 1.0, (3, 5, 3)).astype(np.float32)
    scene = eqx.tree_at(lambda s: s.objects[0].material.specular, scene, diffphong.Texture(texels))
    with pytest.raises(DiffphongError, match="save_scene"):
        diffphong.scene_to_dict(scene)
    path = tmp_path / "out" / "fitted.json"
    path.parent.mkdir()
    diffphong.save_scene(scene, path)
    assert sorted(p.name for p in path.parent.iterdir()) == [
        "fitted.json", "fitted.objects0.diffuse.exr", "fitted.objects0.specular.exr"]
    back = diffphong.load_scene(path)
    np.testing.assert_array_equal(np.asarray(back.objects[0].material.specular.texels), texels)
    np.testing.assert_array_equal(np.asarray(back.objects[0].material.diffuse.texels),
                                  np.asarray(scene.objects[0].material.diffuse.texels))


@pytest.mark.slow  # a synth dataset and a fit through the command line (~20 s)
def test_fit_command_writes_the_texture_its_standard_errors_and_mask(tmp_path):
    import json

    from data_synth import write_dataset
    from diffphong_apps.cli import main

    write_dataset(tmp_path / "data", 1, 0, width=48, height=48, textured="noise",
                  texture_size=8, progress=False)
    folder = tmp_path / "data" / "scene_0000"
    out = tmp_path / "fitted.json"
    assert main(["fit", str(folder / "scene.json"), str(folder / "target.exr"), "--free",
                 "diffuse", "-o", str(out), "--quiet"]) == 0
    fit = json.loads(out.read_text())["fit"]
    names = (fit["values"][KEY]["file"], fit["standard_errors"][KEY]["file"],
             fit["unseen_masks"][KEY])
    assert names == ("fitted.objects0.diffuse.exr", "fitted.objects0.diffuse.se.exr",
                     "fitted.objects0.diffuse.unseen.png")
    fitted = diffphong.read_image(tmp_path / names[0])
    se = diffphong.read_image(tmp_path / names[1])
    unseen = diffphong.read_image(tmp_path / names[2])[..., 0] > 0.5
    truth = np.asarray(diffphong.load_scene(folder / "scene.json").objects[0].material
                       .diffuse.texels)
    assert 0 < unseen.sum() < unseen.size
    assert np.all(np.isinf(se[unseen])) and np.all(np.isfinite(se[~unseen]))
    # the truth's own scene: the texels alone are the one closed-form solve
    np.testing.assert_allclose(fitted[~unseen], truth[~unseen], rtol=1e-3)
    assert fit["standard_errors"][KEY]["unseen"] == int(unseen.sum()) * 3
