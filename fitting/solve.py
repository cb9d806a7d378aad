"""The pure solver core: linear start for the coefficients, optimistix, multi-start.

`solve_problem(problem, theta0, config) -> (theta, stats)` is a pure function of arrays
(no printing, no timing, no Python branching on values): jit it, or `jax.vmap` it over
problems of one structure (stack the problems' array leaves with `jax.tree.map(jnp.stack,
...)`, `in_axes=(0, 0, None)`) or over starts (`in_axes=(None, 0, None)`). `config` is all
static. With `config.verbose` the solver reports every step through `jax.debug.callback`
to the sink installed by `progress_sink` (used by `fitting.fit`; leave it off under vmap).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .linalg import PlainCholesky, normal_lstsq, spd_solve
from .objective import Problem, _unit_residuals, cost, jacobian, residuals, solver_residuals
from .params import LINEAR_FIELDS, POSITIVE_FLOOR, Layout, apply, constrained, unconstrained

SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs")
#: optimistix's result names, indexed by their integer codes (stats["result"])
RESULT_NAMES = {int(item._value): name for name, item in optx.RESULTS._name_to_item.items()}
_RESULT_WORDS = {"successful": "successful", "nonlinear_max_steps_reached": "max_steps_reached",
                 "max_steps_reached": "max_steps_reached", "nonfinite": "nonfinite",
                 "nonlinear_divergence": "diverged"}


def result_name(code: int) -> str:
    """The short result string of FitResult.result for an optimistix result code."""
    name = RESULT_NAMES.get(int(code), "failed")
    return _RESULT_WORDS.get(name, name)


class SolverConfig(eqx.Module):
    """Static solver settings. `rtol`/`atol` are optimistix's Cauchy termination tolerances on
    the change of theta and of the residual; they are raised to a few ulps of the working
    dtype (float32 cannot meet 1e-10). `linear_init`: solve the linear least-squares problem
    in the ambient/diffuse/specular coefficients before the nonlinear solve."""
    solver: str = eqx.field(static=True, default="lm")
    rtol: float = eqx.field(static=True, default=1e-10)
    atol: float = eqx.field(static=True, default=1e-12)
    max_steps: int = eqx.field(static=True, default=100)
    linear_init: bool = eqx.field(static=True, default=True)
    verbose: bool = eqx.field(static=True, default=False)


#: consecutive rejected steps after which a Gauss-Newton-type solve stops: the trust region
#: (or line search) has shrunk by 4**12 (2**12) without any decrease of the cost, which at the
#: solution happens once the residual is at rounding level and no Cauchy test can pass
STALL_STEPS = 12
#: consecutive rejected steps after which a solve stops when its residual is already at the
#: rounding floor of the working dtype (FLOOR_ULPS ulps of the weighted data, RMS)
FLOOR_STALL_STEPS = 3
FLOOR_ULPS = 10.0
#: ratio of actual to predicted decrease above which the trust region grows
#: (optimistix's default 0.99 keeps it constant through long runs of good steps: LM took 33
#: steps on the benchmark where 0.75, the textbook value, takes 18)
TRUST_HIGH_CUTOFF = 0.75


class GaussNewtonFamily(optx.AbstractGaussNewton):
    """Levenberg-Marquardt, Gauss-Newton (with a backtracking Armijo line search, so that it
    does not overshoot from a far start) or dogleg: optimistix's composition of a descent and
    a search, plus a stop after `stall` consecutive rejected steps, or FLOOR_STALL_STEPS of
    them once the residual is at the rounding floor (`floor`, a sum of squares)."""
    rtol: float
    atol: float
    norm: Callable
    descent: optx.AbstractDescent
    search: optx.AbstractSearch
    verbose: Callable
    floor: jax.Array | float = 0.0
    stall: int = eqx.field(static=True, default=STALL_STEPS)

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        stalled = state.num_steps_since_acceptance
        at_floor = jnp.sum(state.f_info.residual ** 2) <= self.floor
        return done | (stalled >= self.stall) | ((stalled >= FLOOR_STALL_STEPS) & at_floor), result


def make_solver(config: SolverConfig, dtype=None, floor=0.0):
    """The optimistix solver of `config`. The Gauss-Newton family solves its linear systems
    through the normal equations (J^T J is P x P for P free numbers), factored by
    `fitting.linalg.PlainCholesky` (no LAPACK call: see that module): lineax's QR of the tall
    Jacobian costs 10-40 times more per step here. Cholesky, not SVD: lineax's SVD drops
    singular values below eps * P of the largest, and J^T J of an ordinary 11-parameter
    fit in float32 has some (Gauss-Newton then stalls far from the solution).
    `floor`: sum of squared residuals at or below which a few rejected steps in a row end
    the solve (the residual is at rounding level: no step can decrease it)."""
    eps = float(jnp.finfo(dtype or jnp.result_type(float)).eps)
    # The Cauchy test needs the change of every residual below atol + rtol * |r|: with
    # noise-free targets |r| reaches rounding, so atol must be at least a few ulps.
    rtol, atol = max(config.rtol, 30 * eps), max(config.atol, 10 * eps)
    verbose = _verbose_hook if config.verbose else _no_verbose
    if config.solver == "bfgs":
        return optx.BFGS(rtol, atol, verbose=verbose)
    if config.solver == "lm":
        descent = optx.DampedNewtonDescent(linear_solver=lx.Normal(PlainCholesky()))
        search = optx.ClassicalTrustRegion(high_cutoff=TRUST_HIGH_CUTOFF)
    elif config.solver == "gauss-newton":
        descent = optx.NewtonDescent(linear_solver=lx.Normal(PlainCholesky()))
        search = optx.BacktrackingArmijo()
    elif config.solver == "dogleg":
        descent = optx.DoglegDescent(linear_solver=lx.Normal(PlainCholesky()))
        search = optx.ClassicalTrustRegion(high_cutoff=TRUST_HIGH_CUTOFF)
    else:
        raise ValueError(f"solver {config.solver!r} is not one of {', '.join(SOLVERS)}")
    return GaussNewtonFamily(rtol, atol, optx.max_norm, descent, search, verbose, floor)


# ------------------------------------------------------------------- progress reporting

_SINKS: list = []


def _emit(loss_this, loss_accepted, y, y_accepted):
    if _SINKS:
        _SINKS[-1](float(loss_this), float(loss_accepted),
                   float(np.max(np.abs(np.asarray(y) - np.asarray(y_accepted)), initial=0.0)),
                   np.array(y_accepted))


def _no_verbose(**kwargs):
    del kwargs


def _verbose_hook(**kwargs):
    """optimistix's `verbose` callable: forwards each step's numbers to the active sink."""
    jax.debug.callback(_emit, kwargs["loss_this_step"][1], kwargs["loss_last_accepted_step"][1],
                       kwargs["y"][1], kwargs["y_last_accepted_step"][1], ordered=True)


@contextlib.contextmanager
def progress_sink(callback):
    """While active, verbose solves call `callback(loss_this_step, loss_accepted, step,
    theta_accepted)` (losses are optimistix's 0.5 * sum of squares; step is max |delta theta|
    of the step just evaluated; theta_accepted the current accepted point)."""
    _SINKS.append(callback)
    try:
        yield
    finally:
        _SINKS.pop()


# ------------------------------------------------------------------- linear start


def coefficient_indices(layout: Layout) -> np.ndarray:
    """Entries of theta that hold ambient, diffuse or specular coefficients."""
    return np.concatenate([np.arange(u.offset, u.offset + u.size) for u in layout.units
                           if u.kind == "object" and u.field in LINEAR_FIELDS] or
                          [np.zeros(0, int)])


def linear_init(problem: Problem, theta: jax.Array) -> jax.Array:
    """theta with its coefficients replaced by the least-squares solution for the others fixed.

    The weighted residual is affine in the (constrained) coefficients c: r(c) = A c + b,
    with A from one forward-mode Jacobian. Entries the solution makes non-positive (or
    non-finite) keep their start. Pure; a no-op when no coefficient is free.
    """
    idx = coefficient_indices(problem.layout)
    if idx.size == 0:
        return theta
    layout = problem.layout
    x0 = jnp.asarray(constrained(layout, theta))  # NumPy when theta is a concrete array
    # A's columns are the coefficients' basis images: one forward pass per unit, each with
    # its tangents entering at its own leaf (see objective.jacobian), in the coefficients'
    # own units (not their logarithms)
    scenes = [apply(layout, theta, s) for s in problem.scenes]
    cols = [jax.jacfwd(_unit_residuals)(x0[u.offset:u.offset + u.size], u._replace(log=False),
                                        scenes, problem.views)
            for u in layout.units if u.kind == "object" and u.field in LINEAR_FIELDS]
    a = jnp.concatenate(cols, axis=1)
    c0 = x0[idx]
    b = residuals(theta, problem) - a @ c0
    c = normal_lstsq(a, -b)  # not jnp.linalg.lstsq: see fitting.linalg
    c = jnp.where(jnp.isfinite(c) & (c > POSITIVE_FLOOR), c, c0)
    return unconstrained(layout, x0.at[idx].set(c))


# ------------------------------------------------------------------- the pure core


def _residual_fn(theta, problem):
    return solver_residuals(theta, problem)


def _floor(problem: Problem, dtype) -> jax.Array:
    """Sum of squared residuals at the rounding floor: FLOOR_ULPS ulps of the weighted data."""
    data = sum(jnp.sum((v.target * v.sqrt_weight) ** 2) for v in problem.views)
    return (FLOOR_ULPS * float(jnp.finfo(dtype).eps)) ** 2 * data


def _least_squares(fn, solver, y0, args, config):
    options = {} if config.solver == "bfgs" else {"jac": "fwd"}
    return optx.least_squares(fn, solver, y0, args=args, options=options,
                              max_steps=config.max_steps, throw=False)


def _solve_full(problem: Problem, theta0: jax.Array, config: SolverConfig):
    solver = make_solver(config, theta0.dtype, _floor(problem, theta0.dtype))
    sol = _least_squares(_residual_fn, solver, theta0, problem, config)
    return sol.value, sol.stats["num_steps"], sol.result._value


def solve_problem(problem: Problem, theta0: jax.Array, config: SolverConfig):
    """Fits theta (the unconstrained vector of `problem.layout`) from `theta0`.

    Returns `(theta, stats)`; stats holds arrays: "steps" (solver iterations),
    "coarse_steps" (those of `lm_solve`'s coarse stage, before them; else 0), "result"
    (optimistix result code, see `result_name`), "cost" (sum of squared weighted residuals
    over all pixels at theta), "start" (theta after the linear initialisation). A solve that
    ends non-finite returns the start instead (result says "nonfinite"), never NaN values.
    Pure and traceable: jit it, vmap it (see the module doc).
    """
    if config.solver == "lm":
        return lm_solve(problem, theta0, config)
    return optimistix_solve(problem, theta0, config)


def optimistix_solve(problem: Problem, theta0: jax.Array, config: SolverConfig):
    """`solve_problem` through `optimistix.least_squares` with `make_solver(config)`, for
    every solver, "lm" included (the reference that `lm_solve` is tested against)."""
    if config.linear_init:
        theta0 = linear_init(problem, theta0)
    theta, steps, code = _solve_full(problem, theta0, config)
    final_cost = cost(theta, problem)
    finite = jnp.all(jnp.isfinite(theta)) & jnp.isfinite(final_cost)
    code = jnp.where(finite, code, optx.RESULTS.nonfinite._value)
    theta = jnp.where(finite, theta, theta0)
    return theta, {"steps": steps, "coarse_steps": jnp.zeros_like(steps), "result": code,
                   "cost": jnp.where(finite, final_cost, jnp.inf), "start": theta0}


#: optimistix's ClassicalTrustRegion constants other than the high cutoff (solve.make_solver)
_LOW_CUTOFF, _HIGH_CONSTANT, _LOW_CONSTANT = 0.01, 3.5, 0.25
_SUCCESSFUL = int(optx.RESULTS.successful._value)
_MAX_STEPS = int(optx.RESULTS.nonlinear_max_steps_reached._value)
_NONFINITE = int(optx.RESULTS.nonfinite._value)


def _lm_core(problem: Problem, theta0, config: SolverConfig):
    """Levenberg-Marquardt as `solve.make_solver(config)` composes it in optimistix (damped
    Newton steps with lambda = 1/step size through the normal equations and Cholesky
    (`fitting.linalg.spd_solve`, in plain XLA operations),
    ClassicalTrustRegion with high cutoff TRUST_HIGH_CUTOFF, Cauchy termination in the max
    norm, the stall stops of GaussNewtonFamily), evaluated step for step in the same order.
    In float64 it takes the same steps on noise-free targets; where the last steps are
    decided at rounding level (noise, a model that cannot match the target) their number
    can differ, the solution not (tests/test_batch.py). Its loop carries the residuals,
    J^T J and J^T r of the accepted point, not the Jacobian, which under vmap is what the
    batch's loop would otherwise copy and select every step."""
    dtype = theta0.dtype
    finfo = jnp.finfo(dtype)
    eps = float(finfo.eps)
    rtol, atol = max(config.rtol, 30 * eps), max(config.atol, 10 * eps)
    floor = _floor(problem, dtype)
    p = theta0.shape[0]

    def stopped(s):
        at_floor = s["rr"] <= floor
        return s["terminate"] | (s["since"] >= STALL_STEPS) | \
            ((s["since"] >= FLOOR_STALL_STEPS) & at_floor)

    def running(s):
        return ~stopped(s) & (s["result"] == _SUCCESSFUL) & (s["steps"] < config.max_steps)

    def step(s):
        # computed once and kept (XLA would otherwise re-evaluate the model in each fusion
        # that reads the residuals), and one product gives J^T J, J^T r and r^T r
        r_eval = jax.lax.optimization_barrier(residuals(s["y_eval"], problem))
        both = jnp.concatenate([jacobian(s["y_eval"], problem), r_eval[:, None]], axis=1)
        gram = both.T @ both
        jtj_eval, jtr_eval, rr_eval = gram[:p, :p], gram[:p, p], gram[p, p]
        d = s["y_eval"] - s["y"]
        predicted = d @ s["jtr"] + 0.5 * d @ (s["jtj"] @ d)
        change = 0.5 * rr_eval - 0.5 * s["rr"]
        accept = (change <= _LOW_CUTOFF * predicted) | s["first"]
        good = (change < TRUST_HIGH_CUTOFF * predicted) & (predicted < 0) & ~s["first"]
        size = jnp.where(accept, jnp.where(good, _HIGH_CONSTANT, 1.0), _LOW_CONSTANT) * s["size"]
        converged = (jnp.max(jnp.abs(d) / (atol + rtol * jnp.abs(s["y_eval"]))) < 1) & \
            (jnp.max(jnp.abs(r_eval - s["r"]) / (atol + rtol * jnp.abs(r_eval))) < 1)
        y = jnp.where(accept, s["y_eval"], s["y"])
        jtj = jnp.where(accept, jtj_eval, s["jtj"])
        jtr = jnp.where(accept, jtr_eval, s["jtr"])
        positive = size > eps
        damping = jnp.where(positive, 1 / jnp.where(positive, size, 1), finfo.max)
        delta = spd_solve(jtj + damping * jnp.eye(p, dtype=dtype), jtr)  # see fitting.linalg
        rr = jnp.where(accept, rr_eval, s["rr"])
        if config.verbose:  # what optimistix's verbose hook reports (see progress_sink)
            jax.debug.callback(_emit, 0.5 * rr_eval, 0.5 * rr, s["y_eval"], y, ordered=True)
        return {"y": y, "y_eval": y - delta, "r": jnp.where(accept, r_eval, s["r"]),
                "rr": rr,
                "jtj": jtj, "jtr": jtr, "size": size.astype(dtype), "first": jnp.asarray(False),
                "terminate": accept & converged, "since": jnp.where(accept, 0, s["since"] + 1),
                "steps": s["steps"] + 1,
                "result": jnp.where(jnp.all(jnp.isfinite(y)), _SUCCESSFUL, _NONFINITE)}

    start = {"y": theta0, "y_eval": theta0, "r": jnp.zeros(problem.num_residuals, dtype),
             "rr": jnp.zeros((), dtype),
             "jtj": jnp.zeros((p, p), dtype), "jtr": jnp.zeros(p, dtype),
             "size": jnp.asarray(1.0, dtype), "first": jnp.asarray(True),
             "terminate": jnp.asarray(False), "since": jnp.asarray(0), "steps": jnp.asarray(0),
             "result": jnp.asarray(_SUCCESSFUL)}
    s = jax.lax.while_loop(running, step, start)
    code = jnp.where((s["result"] == _SUCCESSFUL) & ~stopped(s), _MAX_STEPS, s["result"])
    return s["y"], s["steps"], code


#: a problem of cached pixels with at least COARSE_MIN_PIXELS pixels is first solved on
#: about COARSE_PIXELS of them (every k-th drawn pixel of each view), then on all of them
#: from there (`lm_solve`)
COARSE_PIXELS = 4096
COARSE_MIN_PIXELS = 4 * COARSE_PIXELS


def coarse_stride(problem: Problem) -> int:
    """Every how many pixels the coarse stage of `lm_solve` keeps (1: no coarse stage).
    Static: from the shapes of `problem` alone. Only problems whose views are all cached
    pixels (kind "pixels": hard mode, per-pixel Phong, camera fixed) have one."""
    if not problem.views or any(v.kind != "pixels" for v in problem.views):
        return 1
    pixels = sum(int(v.target.shape[-2]) for v in problem.views)
    return pixels // COARSE_PIXELS if pixels >= COARSE_MIN_PIXELS else 1


def coarse_problem(problem: Problem, stride: int) -> Problem:
    """`problem` with every `stride`-th pixel of each view (the pixels are in row-major
    order, so these are spread over the whole object)."""
    def thin(view):
        rows = lambda x: None if x is None else x[..., ::stride, :] if x.ndim >= 2 else \
            x[..., ::stride]
        per_pixel = ("target", "sqrt_weight", "points", "normals", "view_dirs", "uv", "colors")
        changes = {name: rows(getattr(view, name)) for name in per_pixel}
        changes["object_index"] = view.object_index[..., ::stride]
        if view.visibility is not None:  # each light's (n, 1), cached with fixed lights
            changes["visibility"] = tuple(rows(v) for v in view.visibility)
        return dataclasses.replace(view, **changes)
    return Problem(problem.scenes, tuple(thin(v) for v in problem.views), problem.layout)


def lm_solve(problem: Problem, theta0, config: SolverConfig):
    """`solve_problem` for config.solver "lm", with the lean loop `_lm_core` in place of
    optimistix's: the same (theta, stats). Pure; jit it, vmap it over problems (with
    `config.verbose` off under vmap). `solve_problem` sends "lm" here.

    Coarse to fine: a problem of many cached pixels (`coarse_stride` > 1) is solved first
    on every k-th pixel (about COARSE_PIXELS of them; noise-free, its solution is the
    full problem's), without progress reports; the full problem then starts there and
    needs only the last few steps (the 256x256 benchmark fit: 22 full steps before, 2-4
    after 20-odd steps on an eighth of the pixels). The result is the full problem's
    solution either way. stats "steps" counts the full problem's steps (those the progress
    sink reports), "coarse_steps" the coarse stage's (each stage at most max_steps)."""
    stride = coarse_stride(problem)
    coarse_steps = jnp.asarray(0)
    if stride > 1:
        coarse = coarse_problem(problem, stride)
        if config.linear_init:
            theta0 = linear_init(coarse, theta0)
        quiet = dataclasses.replace(config, verbose=False)
        theta1, coarse_steps, code1 = _lm_core(coarse, theta0, quiet)
        usable = jnp.all(jnp.isfinite(theta1)) & (code1 != _NONFINITE)
        theta_full = jnp.where(usable, theta1, theta0)
    else:
        if config.linear_init:
            theta0 = linear_init(problem, theta0)
        theta_full = theta0
    theta, steps, code = _lm_core(problem, theta_full, config)
    final_cost = cost(theta, problem)
    finite = jnp.all(jnp.isfinite(theta)) & jnp.isfinite(final_cost)
    code = jnp.where(finite, code, _NONFINITE)
    theta = jnp.where(finite, theta, theta0)
    return theta, {"steps": steps, "coarse_steps": coarse_steps, "result": code,
                   "cost": jnp.where(finite, final_cost, jnp.inf), "start": theta0}


def solve_starts(problem: Problem, thetas: jax.Array, config: SolverConfig):
    """`solve_problem` vmapped over starting points (S, P); returns every start's result."""
    return jax.vmap(solve_problem, in_axes=(None, 0, None))(problem, thetas, config)


def multistart_thetas(problem: Problem, theta0: jax.Array, n: int, key: jax.Array) -> jax.Array:
    """theta0 and `n` more starts: shininess log-uniform in [2, 200]; each free light position
    at its own distance from the objects' centre, in a random direction on the camera's side."""
    layout, scene = problem.layout, problem.scenes[0]
    theta0 = jnp.asarray(theta0)
    centre = jnp.mean(jnp.concatenate([o.mesh.vertices for o in scene.objects]), axis=0)
    towards_eye = scene.camera.eye - centre
    starts = [theta0]
    for k in jax.random.split(key, n):
        theta = theta0
        for u, uk in zip(layout.units, jax.random.split(k, len(layout.units))):
            if u.field == "shininess":
                theta = theta.at[u.offset].set(jax.random.uniform(uk, (), theta.dtype,
                                                                  math.log(2.0), math.log(200.0)))
            elif u.kind == "light" and u.field == "position":
                p0 = theta0[u.offset:u.offset + 3]
                d = jax.random.normal(uk, (3,), theta.dtype)
                d = d / jnp.linalg.norm(d)
                d = jnp.where(jnp.dot(d, towards_eye) < 0, -d, d)
                theta = theta.at[u.offset:u.offset + 3].set(centre + jnp.linalg.norm(p0 - centre) * d)
        starts.append(theta)
    return jnp.stack(starts)
