"""Adam (optax) on the fitter's objective: the first-order baseline of the benchmarks.

`fit_adam(scene, target, free, learning_rate=..., steps=...)` minimises the same cost as
`fitting.fit` (`objective.cost`: the sum of squared weighted residuals over the cached
fragments, `objective.build_problem`) in the same unconstrained parametrization
(`params.to_theta`: logarithms of the positive quantities, positions as they are), from the
scene's values, with a constant learning rate and no linear start for the coefficients, as
differentiable renderers' tutorials run it. Each step is one compiled call of value-and-grad
plus the Adam update; every step is timed (wall clock, blocking on its result) and recorded.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import numpy as np
import optax

from diffphong import DiffphongError, Scene

from .fitter import _compiled, check_inputs, compile_seconds_since, listen_for_compiles
from .objective import Problem, build_problem, cost
from .params import Layout, apply, make_layout, to_theta


@dataclasses.dataclass(frozen=True)
class AdamResult:
    """The outcome of `fit_adam`.

    scene: the scene at the last step's parameters. theta: those parameters (unconstrained).
    layout: the layout of theta. history: one dict per step: iteration, loss (the cost at
        the point the step started from: value-and-grad comes before the update), seconds
        (clock time since `fit_adam` was called, taken after the step's result was on the
        host), theta (the point after the update). final_loss: the cost at `theta`.
    steps: steps taken (fewer than asked when `stop` ended the run). learning_rate.
    wall_seconds: the whole call; compile_seconds: what JAX spent tracing and compiling in it
        (0 when the step was compiled by an earlier call of the same shapes).
    """
    scene: Scene
    theta: np.ndarray
    layout: Layout
    history: list
    final_loss: float
    steps: int
    learning_rate: float
    wall_seconds: float
    compile_seconds: float


def _step(theta, opt_state, learning_rate, problem: Problem):
    """One Adam step; the learning rate is an argument (a traced scalar), so that one
    compilation serves every learning rate of a sweep."""
    loss, grad = jax.value_and_grad(cost)(theta, problem)
    updates, opt_state = optax.adam(learning_rate).update(grad, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state, loss


def fit_adam(scene: Scene, target, free, *, learning_rate: float = 1e-2, steps: int = 1000,
             masks=None, weights=None, stop: Callable | None = None,
             clock: Callable[[], float] = time.perf_counter) -> AdamResult:
    """Adam with a constant `learning_rate` for `steps` steps on `fitting.fit`'s objective.

    scene, target, free, masks, weights: as for `fitting.fit` (one scene). stop:
    callable(theta) -> bool, called after each step (after its time was taken); True ends
    the run. clock: the wall clock of the history's times.
    Raises DiffphongError for bad input, before any work.
    """
    if not (isinstance(learning_rate, (int, float)) and np.isfinite(learning_rate)
            and learning_rate > 0):
        raise DiffphongError(f"learning_rate: {learning_rate!r} must be a positive number")
    listen_for_compiles()
    start, t0 = clock(), time.time()
    scenes, targets, sqrt_w = check_inputs(scene, targets=target, masks=masks, weights=weights,
                                           solver="lm", max_steps=steps, multistart=0)
    layout = make_layout(free, scenes)
    problem = build_problem(scenes, targets, layout, sqrt_w)
    theta = jax.numpy.asarray(to_theta(layout, scenes[0]))
    rate = jax.numpy.asarray(learning_rate, theta.dtype)
    opt_state = optax.adam(learning_rate).init(theta)
    run = _compiled(_step, theta, opt_state, rate, problem)
    history: list = []
    for i in range(steps):
        theta, opt_state, loss = run(theta, opt_state, rate, problem)
        loss, theta_host = float(loss), np.asarray(theta)
        history.append({"iteration": i + 1, "loss": loss, "seconds": clock() - start,
                        "theta": theta_host})
        if stop is not None and stop(theta_host):
            break
    wall = clock() - start
    final = float(_compiled(cost, theta, problem)(theta, problem))
    return AdamResult(scene=apply(layout, theta, scenes[0]), theta=np.asarray(theta),
                      layout=layout, history=history, final_loss=final, steps=len(history),
                      learning_rate=float(learning_rate), wall_seconds=wall,
                      compile_seconds=compile_seconds_since(t0))
