"""`fit(scenes, targets, free, ...)`: the checked, timed, reporting wrapper of the pure core."""

from __future__ import annotations

import math
import time
from typing import Callable, Sequence

import equinox as eqx
import jax
import numpy as np

from diffphong import DiffphongError, Scene, caches

from .objective import Problem, build_problem, cost
from .params import apply, constrained, grouped, make_layout, to_theta
from .result import FitResult, grouped_errors
from .texels import fit_textures, has_free_textures
from .solve import SOLVERS, SolverConfig, multistart_thetas, progress_sink, result_name, \
    solve_problem, solve_starts
from .uncertainty import TOLERANCE, analyse, residuals_and_jacobian

# the renderer's compile listener (kept in diffphong.caches); fit and fit_batch report with it
listen_for_compiles = caches.listen_for_compiles
compile_seconds_since = caches.compile_seconds_since


def _as_list(x, n: int, what: str) -> list:
    if x is None:
        return [None] * n
    if isinstance(x, (list, tuple)):
        if len(x) != n:
            raise DiffphongError(f"{what}: {len(x)} given for {n} scene(s)")
        return list(x)
    if n != 1:
        raise DiffphongError(f"{what}: one array given for {n} scenes; give a list, one per scene")
    return [x]


def _check_image(name: str, array, scene: Scene, *, channels_ok=(3,), lo=None) -> np.ndarray:
    a = np.asarray(array, np.float64)
    want = (scene.height, scene.width)
    if a.shape[:2] != want or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in channels_ok):
        raise DiffphongError(f"{name}: shape {a.shape} does not match the scene's image "
                             f"({scene.height}, {scene.width}"
                             + (", 3)" if channels_ok == (3,) else ")") )
    bad = ~np.isfinite(a)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0][:2])
        raise DiffphongError(f"{name}: {int(bad.sum())} non-finite value(s), the first at "
                             f"(row, column) {where}")
    if lo is not None and (a < lo).any():
        raise DiffphongError(f"{name}: negative values are not allowed (min {a.min():g})")
    return a


def check_inputs(scenes, targets, masks, weights, solver, max_steps, multistart):
    """Validates everything before any work; returns (scenes, targets, sqrt_weights)."""
    scenes = list(scenes) if isinstance(scenes, (list, tuple)) else [scenes]
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        raise DiffphongError("scenes: expected a Scene or a non-empty list of Scenes")
    if solver not in SOLVERS:
        raise DiffphongError(f"solver: {solver!r} is not one of {', '.join(SOLVERS)}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise DiffphongError(f"max_steps: {max_steps!r} must be an integer >= 1")
    if isinstance(multistart, bool) or not isinstance(multistart, int) or multistart < 0:
        raise DiffphongError(f"multistart: {multistart!r} must be an integer >= 0")
    targets = _as_list(targets, len(scenes), "targets")
    masks = _as_list(masks, len(scenes), "masks")
    weights = _as_list(weights, len(scenes), "weights")
    checked, sqrt_w = [], []
    for i, (s, t, m, w) in enumerate(zip(scenes, targets, masks, weights)):
        tag = f"[{i}]" if len(scenes) > 1 else ""
        if t is None:
            raise DiffphongError(f"targets{tag}: missing")
        checked.append(_check_image(f"targets{tag}", t, s))
        total = np.ones((s.height, s.width, 3))
        if m is not None:
            m = _check_image(f"masks{tag}", m, s, channels_ok=(1, 3), lo=0.0)
            total = total * (m if m.ndim == 3 else m[..., None])
        if w is not None:
            w = _check_image(f"weights{tag}", w, s, channels_ok=(1, 3), lo=0.0)
            total = total * (w if w.ndim == 3 else w[..., None])
        if not (total > 0).any():
            raise DiffphongError(f"masks{tag}/weights{tag}: every pixel has weight 0")
        sqrt_w.append(np.sqrt(total))
    return scenes, checked, sqrt_w


def _compiled(fn, *args):
    """AOT-compiled `fn(*args)`, cached by the arguments' structure; returns (callable, seconds)."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = ("fit", fn, treedef, tuple((np.shape(x), str(x.dtype)) if eqx.is_array(x) else x
                                     for x in leaves))
    if key not in caches.COMPILED:
        caches.COMPILED[key] = eqx.filter_jit(fn).lower(*args).compile()
    return caches.COMPILED[key]


def _report_arrays(problem: Problem, theta, theta0):
    r, jac = residuals_and_jacobian(problem, theta)
    return {"r": r, "jac": jac, "start_cost": cost(theta0, problem)}


def _printer(count: float, background: float, history: list, progress) -> Callable:
    t0 = time.perf_counter()

    def sink(loss_this, loss_accepted, step, theta_accepted):
        rms = math.sqrt(max(2.0 * loss_this + background, 0.0) / count)
        best = math.sqrt(max(2.0 * loss_accepted + background, 0.0) / count)
        history.append({"iteration": len(history) + 1, "residual": rms,
                        "accepted_residual": best, "step": step,
                        "seconds": time.perf_counter() - t0, "theta": theta_accepted})
        if callable(progress):
            progress(len(history), rms, step)
        elif progress:
            print(f"iteration {len(history):4d}  residual {rms:.6e}  step {step:.3e}", flush=True)
    return sink


def fit(scenes: Scene | Sequence[Scene], targets, free, *, solver: str = "lm", masks=None,
        weights=None, max_steps: int = 100, rtol: float = 1e-10, atol: float = 1e-12,
        multistart: int = 0, key=None, progress=None, linear_init: bool = True,
        tol: float = TOLERANCE) -> FitResult:
    """Fits the `free` parameters of `scenes` to `targets`; see FitResult for what comes back.

    scenes: a Scene or a list (views or lighting setups of one object: a free name means the
        same parameter in every scene; its start is the first scene's value).
    targets: an (H, W, 3) linear image per scene. masks, weights: (H, W) or (H, W, 3) arrays
        >= 0 per scene (None: all pixels, weight 1); a pixel's weight is mask * weight, and
        should be proportional to 1 / noise variance for the standard errors to hold.
    free: "diffuse,specular" or a list of names (params.GROUP_NAMES, objects[i].<field>,
        lights[i].<position|intensity>, camera.<eye|target|fov_y_deg> in soft mode).
    solver: "lm", "gauss-newton", "dogleg" or "bfgs". multistart: that many extra random
        starts over shininess and light positions (key: a PRNG key, default key 0), solved
        together with vmap; the best is kept. progress: None, True (one line per step on
        stdout) or callable(iteration, residual, step). tol: see fitting.uncertainty.
    Raises DiffphongError for bad input (before any work); a fit that fails numerically
    returns with `success` False and `result` saying why (values are never NaN).
    """
    listen_for_compiles()
    start, t0 = time.perf_counter(), time.time()
    scenes, targets, sqrt_w = check_inputs(scenes, targets, masks, weights, solver, max_steps,
                                           multistart)
    if has_free_textures(free, scenes):  # thousands of texels: their own structured solver
        if solver != "lm" or multistart:
            raise DiffphongError(f"solver: a fit of free textures uses its own Levenberg-"
                                 f"Marquardt (fitting.texels); solver={solver!r} and "
                                 f"multistart={multistart} are not available for it")
        return fit_textures(scenes, targets, sqrt_w, free, max_steps=max_steps,
                            progress=progress)
    layout = make_layout(free, scenes)
    problem = build_problem(scenes, targets, layout, sqrt_w)
    theta0 = to_theta(layout, scenes[0])
    count = float(sum(np.count_nonzero(w) for w in sqrt_w))
    background = float(sum(v.background for v in problem.views))
    history: list = []
    if multistart:
        config = SolverConfig(solver, rtol, atol, max_steps, linear_init, verbose=False)
        key = jax.random.PRNGKey(0) if key is None else key
        thetas = multistart_thetas(problem, theta0, multistart, key)
        run = _compiled(solve_starts, problem, thetas, config)
        solve_start = time.perf_counter()
        thetas, stats = jax.block_until_ready(run(problem, thetas, config))
        solve_seconds = time.perf_counter() - solve_start
        costs = np.where(np.isfinite(np.asarray(stats["cost"])), np.asarray(stats["cost"]), np.inf)
        best = int(np.argmin(costs))
        for i, c in enumerate(costs):
            history.append({"start": i, "residual": math.sqrt(c / count) if np.isfinite(c) else None,
                            "iterations": int(stats["steps"][i])})
            rms = history[-1]["residual"]
            if callable(progress):
                progress(i + 1, float("inf") if rms is None else rms, 0.0)
            elif progress:
                print(f"start {i:3d}  residual {rms}  iterations {history[-1]['iterations']}",
                      flush=True)
        theta = thetas[best]
        stats = jax.tree.map(lambda x: x[best], stats)
        final = None
    else:
        config = SolverConfig(solver, rtol, atol, max_steps, linear_init, verbose=True)
        run = _compiled(_solve_and_report, problem, theta0, config)
        with progress_sink(_printer(count, background, history, progress)):
            solve_start = time.perf_counter()
            theta, stats, final = jax.block_until_ready(run(problem, theta0, config))
            solve_seconds = time.perf_counter() - solve_start
    return _finish(problem, scenes, theta, theta0, stats, config, history, count, start, t0,
                   solve_seconds, tol, final)


def _solve_and_report(problem: Problem, theta0, config: SolverConfig):
    """`solve_problem`, plus what the report needs (residuals and Jacobian at the solution,
    the start's cost) in the same compiled call: one compilation per fit, not three."""
    theta, stats = solve_problem(problem, theta0, config)
    r, jac = residuals_and_jacobian(problem, theta)
    return theta, stats, {"r": r, "jac": jac, "start_cost": cost(theta0, problem)}


def _finish(problem: Problem, scenes, theta, theta0, stats, config, history, count, start, t0,
            solve_seconds, tol, final=None) -> FitResult:
    layout = problem.layout
    result = result_name(int(stats["result"]))
    if final is None:
        final = _compiled(_report_arrays, problem, theta, theta0)(problem, theta, theta0)
    final = jax.device_get(final)
    r, jac = final["r"], final["jac"]
    info = analyse(problem, theta, tol, r, jac)
    flagged = info["flagged"]
    if result == "successful" and flagged.any():
        result = "unidentifiable"
    x = np.asarray(constrained(layout, theta), np.float64)
    values = {g: np.asarray(v) for g, v in grouped(layout, x).items()}
    fitted = [apply(layout, theta, s) for s in scenes]
    residual = math.sqrt(float(stats["cost"]) / count) if np.isfinite(float(stats["cost"])) else float("inf")
    start_cost = float(final["start_cost"])
    return FitResult(
        scene=fitted[0] if len(fitted) == 1 else fitted, values=values,
        standard_errors=grouped_errors(layout, info["standard_errors"], flagged),
        iterations=int(stats["steps"]), coarse_iterations=int(stats["coarse_steps"]),
        residual=residual, result=result,
        success=result == "successful", solver=config.solver,
        wall_seconds=time.perf_counter() - start, compile_seconds=compile_seconds_since(t0),
        solve_seconds=solve_seconds,
        identifiability=info["identifiability"], history=history,
        message=result_message(result, config, info), theta=np.asarray(theta),
        labels=tuple(layout.labels()), covariance=info["covariance"],
        start_residual=math.sqrt(start_cost / count))


def result_message(result: str, config, info: dict) -> str:
    """The words for a fit's result code (FitResult.message)."""
    if result == "successful":
        return "converged"
    if result == "max_steps_reached":
        return f"stopped after max_steps={config.max_steps} steps without meeting the tolerances"
    if result == "nonfinite":
        return "the solve produced non-finite values; the start is returned"
    if result == "unidentifiable":
        return "; ".join(u["message"] for u in info["identifiability"]["unidentifiable"])
    return result
