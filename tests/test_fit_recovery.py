"""Noise-free recovery: every free parameter back to 1e-4 relative error from a start 30-50%
away, for each solver and scene (the matrix is slow; one case runs by default)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from test_fit_cases import CASES, relative_errors, start_scene, truth_and_target

SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs")


def _recover(tmp_path, case, solver, **kwargs):
    import fitting

    truth, target, free = truth_and_target(tmp_path, case)
    start, layout = start_scene(truth, free)
    result = fitting.fit(start, target, free, solver=solver,
                         max_steps=500 if solver == "bfgs" else 100, **kwargs)
    return truth, start, layout, result


def test_sphere_lm_recovers_and_reports(tmp_path, x64):
    seen = []
    truth, start, layout, result = _recover(
        tmp_path, "sphere", "lm", progress=lambda i, r, s: seen.append((i, r, s)))
    rel = relative_errors(layout, result.scene, truth)
    assert rel.max() <= 1e-4, dict(zip(layout.labels(), rel))
    assert result.result == "successful" and result.success
    assert result.residual < 1e-9 < result.start_residual
    # one progress call per solver step, numbered from 1, and the last accepted residual small
    assert [i for i, _, _ in seen] == list(range(1, len(seen) + 1))
    assert len(seen) == result.iterations == len(result.history)
    assert result.history[-1]["accepted_residual"] < 1e-9
    # report: keyed by the free names, shaped like the parameters, JSON-safe numbers
    rep = result.report()
    assert set(rep["standard_errors"]) == {"diffuse", "specular", "shininess"}
    assert len(rep["standard_errors"]["diffuse"]) == 3
    assert isinstance(rep["standard_errors"]["shininess"], float)
    np.testing.assert_allclose(rep["values"]["diffuse"], [0.7, 0.5, 0.3], rtol=1e-4)
    assert rep["identifiability"]["unidentifiable"] == []
    assert rep["compile_seconds"] <= rep["wall_seconds"]


@pytest.mark.slow
@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("case", sorted(CASES))
def test_recovery_matrix(tmp_path, x64, case, solver):
    truth, start, layout, result = _recover(tmp_path, case, solver)
    rel = relative_errors(layout, result.scene, truth)
    assert result.success, (result.result, result.message)
    assert rel.max() <= 1e-4, dict(zip(layout.labels(), rel))


@pytest.mark.slow
def test_pure_core_matches_fit(tmp_path, x64):
    """solve_problem (jit, no progress) reaches the same solution as fit (progress on)."""
    import fitting

    truth, target, free = truth_and_target(tmp_path, "sphere")
    start, layout = start_scene(truth, free)
    result = fitting.fit(start, target, free)
    problem = fitting.build_problem([start], [target], layout, [np.ones(target.shape)])
    theta, stats = jax.jit(fitting.solve_problem, static_argnums=2)(
        problem, fitting.to_theta(layout, start), fitting.SolverConfig())
    np.testing.assert_allclose(theta, result.theta, rtol=1e-10, atol=1e-12)
    assert int(stats["steps"]) == result.iterations
    assert fitting.result_name(int(stats["result"])) == "successful"


@pytest.mark.slow
def test_multistart_escapes_a_bad_start(tmp_path, x64):
    """From shininess 8x too high and the light behind the object, one start fails and the
    multistart finds the truth."""
    import equinox as eqx
    import fitting

    truth, target, _ = truth_and_target(tmp_path, "sphere")
    free = "diffuse,specular,shininess,light_position"
    start = eqx.tree_at(lambda s: (s.objects[0].material.shininess, s.lights[0].position), truth,
                        (truth.objects[0].material.shininess * 8.0,
                         -truth.lights[0].position * np.array([1.0, 1.0, 1.0])))
    single = fitting.fit(start, target, free, max_steps=60)
    multi = fitting.fit(start, target, free, multistart=8, key=jax.random.PRNGKey(1), max_steps=60)
    layout = fitting.make_layout(free, [truth])
    assert relative_errors(layout, multi.scene, truth).max() <= 1e-4
    assert multi.residual < single.residual
    assert len(multi.history) == 9


@pytest.mark.slow
def test_soft_mode_camera_eye_is_recovered(tmp_path, x64):
    """camera.eye in soft mode: the residual rasterizes again at every evaluation."""
    import equinox as eqx
    import diffphong
    import fitting
    from scenes import icosphere, material, scene_dict, write_scene

    truth = diffphong.load_scene(write_scene(tmp_path, scene_dict(
        [("s.obj", material())], width=24, height=20, raster={"mode": "soft"}),
        {"s.obj": icosphere(2)}))
    target = np.asarray(diffphong.render(truth))
    start = eqx.tree_at(lambda s: s.camera.eye, truth, truth.camera.eye + np.array([0.05, -0.04, 0.1]))
    result = fitting.fit(start, target, "camera.eye")
    assert result.success, result.message
    np.testing.assert_allclose(result.values["camera.eye"], [0.0, 0.3, 3.5], atol=1e-6)
