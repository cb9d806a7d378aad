"""The coarse stage of Levenberg-Marquardt (`fitting.solve.lm_solve`): a fit of many cached
pixels is solved on every k-th pixel first, then on all of them from there. Its result must
be the full problem's least-squares solution, which the single-stage solver (optimistix's
Levenberg-Marquardt, `optimistix_solve`, the reference `lm_solve` is tested against in
tests/test_batch.py) reaches on its own, with noise on the target (where the subset's
solution is not the full one's) and without."""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import pytest

FREE = "diffuse,specular,shininess,attenuation_k,light_position"


@pytest.fixture
def small_stage(monkeypatch):
    """The coarse stage from 2,048 pixels on (about 512 kept), so that a 64x64 image has one."""
    import fitting.solve as solve

    monkeypatch.setattr(solve, "COARSE_PIXELS", 512)
    monkeypatch.setattr(solve, "COARSE_MIN_PIXELS", 2048)
    return solve


@pytest.mark.parametrize("noise", [pytest.param(0.0, marks=pytest.mark.slow),
                                   pytest.param(0.02, marks=pytest.mark.slow)])
def test_coarse_then_full_is_the_full_solution(small_stage, noise, tmp_path):
    import diffphong
    import fitting
    from data_synth.catalogue import fitting_bench_scene, load_with_mesh, sphere_mesh
    from fitting.objective import build_problem

    truth = load_with_mesh(fitting_bench_scene(64), *sphere_mesh(3)[:2], str(tmp_path))
    target = np.asarray(diffphong.render(truth), np.float64)
    target = target + noise * np.random.default_rng(1).standard_normal(target.shape)
    layout = fitting.make_layout(FREE, [truth])
    x_true = np.asarray(fitting.constrained(layout, fitting.to_theta(layout, truth)), np.float64)
    factors = np.resize(np.array([1.3, 0.7, 1.25, 0.75, 1.3, 0.8]), x_true.size)
    start = fitting.apply(layout, fitting.unconstrained(layout, x_true * factors), truth)
    problem = build_problem([start], [target], layout, [np.ones_like(target)])
    stride = small_stage.coarse_stride(problem)
    assert stride >= 4, stride  # the stage is there: 2,000-odd pixels, every 4th or more
    theta0 = fitting.to_theta(layout, start)
    config = small_stage.SolverConfig("lm", max_steps=200)
    two, stats = eqx.filter_jit(small_stage.lm_solve)(problem, theta0, config)
    one, ref = eqx.filter_jit(small_stage.optimistix_solve)(problem, theta0, config)
    assert int(stats["result"]) == int(ref["result"]) == 0  # both successful
    assert int(stats["coarse_steps"]) > int(stats["steps"])  # most of the work on the subset
    assert int(ref["coarse_steps"]) == 0
    x2, x1 = (np.asarray(fitting.constrained(layout, t), np.float64) for t in (two, one))
    # the same least-squares solution (float32: to a few 1e-5), and its cost no higher
    # the same least-squares solution: no higher a cost (to float32 rounding), and the same
    # numbers well within their standard errors (with noise the minimum is shallow along
    # k and the intensity-like directions: float32 costs cannot tell points 0.1% apart)
    assert float(stats["cost"]) <= float(ref["cost"]) * (1 + 1e-5) + 1e-10
    if noise == 0.0:
        np.testing.assert_allclose(x2, x_true, rtol=1e-4)
        np.testing.assert_allclose(x1, x_true, rtol=1e-4)
    else:
        se = fitting.uncertainty.analyse(problem, one)["standard_errors"]
        assert np.all(np.isfinite(se)) and np.all(se > 0)
        assert np.all(np.abs(x2 - x1) <= 0.1 * se), (np.abs(x2 - x1) / se)


@pytest.mark.slow  # a hard shadowed scene of 16,000+ cached pixels (~20 s)
def test_coarse_stage_thins_the_cached_shadow_visibility(tmp_path):
    """With the light fixed, each pixel's visibility is cached beside its point: the coarse
    stage keeps every k-th of both, and the fit recovers both reflectances exactly."""
    import equinox as eqx
    import jax.numpy as jnp

    import diffphong
    import fitting
    from data_synth import write_scene
    from data_synth.meshes import icosphere, plane

    floor = plane(8.0)
    floor = (floor[0][:, [0, 2, 1]] * [1.0, 1.0, -1.0] + [0.0, -0.8, 0.0], floor[1])
    ball = icosphere(3)
    scene = {"image": {"width": 160, "height": 160},
             "camera": {"eye": [0, 2.0, 3.5], "target": [0, -0.4, 0], "fov_y_deg": 50},
             "ambient_light": 0.1, "attenuation_k": 1.0, "shadows": True,
             "lights": [{"position": [1.5, 2.5, 1.0], "intensity": 6.0}],
             "objects": [{"mesh": "ball.obj", "material": {"diffuse": [0.7, 0.5, 0.3]}},
                         {"mesh": "floor.obj", "material": {"diffuse": 0.5}}]}
    path = write_scene(tmp_path, scene, {"ball.obj": (ball[0] * 0.6, ball[1]), "floor.obj": floor})
    truth = diffphong.load_scene(path)
    start = eqx.tree_at(lambda s: s.objects[1].material.diffuse, truth, jnp.full(3, 0.3))
    result = fitting.fit(start, diffphong.render(truth), "objects[0].diffuse,objects[1].diffuse")
    assert result.success and result.coarse_iterations > 0
    np.testing.assert_allclose(result.values["objects[0].diffuse"], [0.7, 0.5, 0.3], rtol=1e-5)
    np.testing.assert_allclose(result.values["objects[1].diffuse"], [0.5] * 3, rtol=1e-5)
