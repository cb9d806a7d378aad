"""With Gaussian noise, the reported standard errors are calibrated: over 200 noise draws the
95% intervals hold the truth 90-99% of the time (every free number, and pooled)."""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import pytest

import diffphong
from scenes import icosphere, material, scene_dict, write_scene

DRAWS = 200
SIGMA = 0.02


@pytest.mark.slow
def test_intervals_hold_the_truth_95_percent_of_the_time(tmp_path, x64):
    import fitting

    truth = diffphong.load_scene(write_scene(
        tmp_path, scene_dict([("sphere.obj", material())], width=32, height=24),
        {"sphere.obj": icosphere(2)}))
    clean = np.asarray(diffphong.render(truth), np.float64)
    free = "diffuse,specular,shininess"
    layout = fitting.make_layout(free, [truth])
    problem = fitting.build_problem([truth], [clean], layout, [np.ones(clean.shape)])
    view = problem.views[0]
    rng = np.random.default_rng(2024)
    noisy = view.target[None] + rng.normal(0.0, SIGMA, (DRAWS,) + view.target.shape)
    theta0 = fitting.to_theta(layout, truth) + 0.3  # start 35% away (log space)

    def one(target):
        p = eqx.tree_at(lambda q: q.views[0].target, problem, target)
        theta, stats = fitting.solve_problem(p, theta0, fitting.SolverConfig())
        r, jac = fitting.residuals_and_jacobian(p, theta)
        return theta, stats["result"], r, jac

    thetas, results, rs, jacs = jax.jit(jax.vmap(one))(noisy)
    assert all(fitting.result_name(int(c)) == "successful" for c in results)
    want = np.asarray(fitting.constrained(layout, fitting.to_theta(layout, truth)))
    inside = []
    for theta, r, jac, target in zip(thetas, rs, jacs, noisy):
        p = eqx.tree_at(lambda q: q.views[0].target, problem, target)
        info = fitting.analyse(p, theta, r=r, jac=jac)
        assert not info["flagged"].any()
        x = np.asarray(fitting.constrained(layout, theta))
        inside.append(np.abs(x - want) <= 1.96 * info["standard_errors"])
    coverage = np.mean(inside, axis=0)
    print("coverage per free number:", dict(zip(layout.labels(), coverage.round(3))),
          "pooled:", coverage.mean().round(3))
    assert np.all((coverage >= 0.90) & (coverage <= 0.99)), coverage
    assert 0.93 <= coverage.mean() <= 0.97
