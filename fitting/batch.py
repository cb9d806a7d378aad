"""Many independent fits in one compiled call: `vmap` over problems, sharded over devices.

N problems of one scene *structure* (same numbers of objects and lights, shading, raster
mode, projection, free parameters) are prepared (`batch_prepare`: checked, rasterized once,
cached; `batch_padding`: padded to common shapes and stacked), fitted together over the
fitter's own residuals by `solve.solve_problem` (with "lm" the lean Levenberg-Marquardt loop
`solve.lm_solve`, which carries J^T J and J^T r instead of the Jacobian), and reported
(`batch_report`).

The problem axis is split over a 1-D device mesh (axis ``"problems"``). With "lm",
`jax.shard_map` gives each device its own solver loop over its share (a vmapped while-loop
runs until the slowest problem of that device stops; finished problems are frozen), with no
communication between devices; the other solvers run under jit with sharded inputs (one
cross-device "any problem still running" per step). N is padded to a multiple of the device
count, and with `batch_size` every chunk to the same size, by repeating a real problem whose
results are dropped: one compiled function serves every chunk (kept in `caches.COMPILED`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from diffphong import DiffphongError, Scene, caches

from .batch_padding import Shapes
from .batch_prepare import Prepared, padded_to, prepare_problems
from .batch_report import finish
from .objective import Problem, cost
from .result import FitResult
from .solve import SOLVERS, SolverConfig, solve_problem
from .texels import has_free_textures
from .uncertainty import TOLERANCE, residuals_and_jacobian

__all__ = ["AXIS", "Prepared", "Shapes", "chunk_size", "finish", "fit_batch",
           "padded_to", "prepare_problems", "problem_mesh", "program_counts", "programs_since",
           "solve_prepared"]

AXIS = "problems"


def problem_mesh(devices=None) -> Mesh:
    """A 1-D mesh named "problems" over `devices` (default: every device of every process)."""
    # grouped by process, so that each process's rows of a batch are one contiguous block
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id)) if devices is None \
        else list(devices)
    return Mesh(np.asarray(devices), (AXIS,))


def _solve_one(problem: Problem, theta0, config: SolverConfig):
    theta, stats = solve_problem(problem, theta0, config)
    r, jac = residuals_and_jacobian(problem, theta)
    return {"theta": theta, "steps": stats["steps"], "coarse_steps": stats["coarse_steps"],
            "result": stats["result"],
            "cost": stats["cost"], "start_cost": cost(theta0, problem), "r": r, "jac": jac}


def _per_device(problems, theta0, config):
    return jax.vmap(_solve_one, in_axes=(0, 0, None))(problems, theta0, config)


def _compiled(mesh: Mesh, config: SolverConfig, problems, theta0):
    """The AOT-compiled sharded solver for these shapes: (function, seconds compiling)."""
    leaves, treedef = jax.tree_util.tree_flatten((problems, theta0))
    key = ("fit_batch", mesh, config, treedef, tuple((x.shape, str(x.dtype)) for x in leaves))
    if key in caches.COMPILED:
        return caches.COMPILED[key], 0.0
    start = time.perf_counter()
    sharding = NamedSharding(mesh, P(AXIS))
    body = lambda p, t: _per_device(p, t, config)
    if config.solver == "lm":
        # each device solves its own block in its own loop (`jax.shard_map`): no
        # communication between devices at all, and each stops with its own slowest problem
        body = jax.shard_map(body, mesh=mesh, in_specs=P(AXIS), out_specs=P(AXIS),
                             check_vma=False)
    # else jit with the problem axis sharded: XLA's SPMD partitioner splits every batched
    # operation over the devices (the vmapped while-loop's "any problem still running" is
    # the only cross-device reduction); lineax's structure check fails under shard_map
    # (jax 0.10.1, lineax 0.1), which optimistix's solvers use
    fn = jax.jit(body, in_shardings=(sharding, sharding), out_shardings=sharding)
    compiled = fn.lower(problems, theta0).compile()
    caches.TRACE_COUNTS["fit_batch_solve"] += 1
    caches.COMPILED[key] = compiled
    return compiled, time.perf_counter() - start


def _rows(tree, start: int, size: int):
    """Rows start..start+size of every leaf, filled up to `size` with copies of row 0."""
    def take(x):
        rows = x[start:start + size]
        if rows.shape[0] < size:
            rows = np.concatenate([rows, np.repeat(x[:1], size - rows.shape[0], axis=0)])
        return rows
    return jax.tree_util.tree_map(take, tree)


def chunk_size(n: int, batch_size: int | None, devices: int) -> int:
    """Problems per compiled call: `batch_size` (default n) at most n, rounded up to a
    multiple of the number of devices."""
    size = n if batch_size is None else max(1, min(int(batch_size), n))
    return -(-size // devices) * devices


def _put_local(tree, sharding):
    return jax.device_put(tree, sharding)


def _to_host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def solve_prepared(prepared: Prepared, config: SolverConfig, mesh: Mesh, *,
                   batch_size: int | None = None, size: int | None = None,
                   chunks: int | None = None, put=_put_local, local=_to_host,
                   progress: Callable[[int], None] | None = None):
    """Solves every problem of `prepared` in compiled calls of `size` problems (default
    `chunk_size(N, batch_size, devices)`) sharded over `mesh`; returns (host arrays with
    leading axis N, seconds compiling).

    A distributed run passes `size` (this process's rows per call), `chunks` (every process
    makes the same calls), `put(tree, sharding)` (global arrays from each process's rows)
    and `local(tree)` (this process's rows of the results, on the host)."""
    n = prepared.theta0.shape[0]
    size = chunk_size(n, batch_size, mesh.devices.size) if size is None else size
    count = -(-n // size) if chunks is None else chunks
    sharding = NamedSharding(mesh, P(AXIS))
    outputs, compile_seconds = [], 0.0
    for c in range(count):
        start = c * size
        args = put(_rows((prepared.problems, prepared.theta0), min(start, n - 1) if start >= n
                         else start, size), sharding)
        fn, seconds = _compiled(mesh, config, *args)
        compile_seconds += seconds
        out = local(fn(*args))
        real = max(0, min(size, n - start))
        outputs.append(jax.tree_util.tree_map(lambda x, k=real: x[:k], out))
        if progress is not None and real:
            progress(real)
    merged = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outputs)
    return merged, compile_seconds


def _config(solver, max_steps, rtol, atol, linear_init) -> SolverConfig:
    if solver not in SOLVERS:
        raise DiffphongError(f"solver: {solver!r} is not one of {', '.join(SOLVERS)}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise DiffphongError(f"max_steps: {max_steps!r} must be an integer >= 1")
    return SolverConfig(solver=solver, rtol=rtol, atol=atol, max_steps=max_steps,
                        linear_init=linear_init, verbose=False)


def fit_batch(scenes: Sequence[Scene], targets: Sequence, free, *, solver: str = "lm",
              masks: Sequence | None = None, weights: Sequence | None = None,
              max_steps: int = 100, rtol: float = 1e-10, atol: float = 1e-12,
              linear_init: bool = True, tol: float = TOLERANCE, mesh: Mesh | None = None,
              batch_size: int | None = None, names: Sequence[str] | None = None,
              progress: Callable[[int], None] | None = None) -> list[FitResult]:
    """Fits the `free` parameters of N independent problems: `scenes[i]` is the start,
    `targets[i]` an (H, W, 3) image, `masks[i]` / `weights[i]` optional (H, W[, 3]) arrays.
    Arguments mean what they mean for `fitting.fit`; every problem is solved in compiled
    calls of `batch_size` problems (default: all N) sharded over `mesh` (default:
    `problem_mesh()`, every device). `progress(k)` is called as k more problems are done.
    Returns one `FitResult` per problem, in order. Raises DiffphongError on bad input."""
    start = time.perf_counter()
    first = list(scenes[:1]) if isinstance(scenes, (list, tuple)) else []
    if first and isinstance(first[0], Scene) and has_free_textures(free, first):
        raise DiffphongError("free parameters: a free texture (thousands of texels) is not a "
                             "problem fit_batch batches; fit each with fitting.fit, which "
                             "solves it by its structure (fitting.texels)")
    config = _config(solver, max_steps, rtol, atol, linear_init)
    mesh = problem_mesh() if mesh is None else mesh
    before = program_counts()
    prepared = prepare_problems(scenes, targets, free, masks=masks, weights=weights, names=names,
                                progress=None)
    out, compile_seconds = solve_prepared(prepared, config, mesh, batch_size=batch_size,
                                          progress=progress)
    return finish(prepared, out, config, time.perf_counter() - start, compile_seconds, tol,
                  programs_since(before, prepared))


def program_counts() -> tuple[int, int]:
    """How many rasterizing and solving programs fit_batch has traced in this process."""
    return (caches.TRACE_COUNTS["fit_batch_rasterize"], caches.TRACE_COUNTS["fit_batch_solve"])


def programs_since(before: tuple[int, int], prepared: Prepared) -> dict[str, int]:
    """`FitResult.programs` of a batch: its size classes, and the programs it compiled
    since `program_counts()` was `before`."""
    now = program_counts()
    return {"size_classes": prepared.classes, "rasterize": now[0] - before[0],
            "solve": now[1] - before[1]}
