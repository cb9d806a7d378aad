"""Many independent fits in one compiled call: `vmap` over problems, sharded over devices.

N problems of one scene *structure* (same numbers of objects and lights, shading, raster
mode, projection, free parameters) are fitted together by the fitter's own pure core
(`fitting.solve.solve_problem` over `fitting.objective.Problem`). Each problem is
rasterized once here; the solver only re-shades its cached points or fragments.

Problems that differ in image size, mesh size or drawn-pixel count are padded to the largest:
padded pixels have weight 0 and padded faces are never referenced by a fragment, so padding
changes no residual and no answer. Meshes leave the per-problem scenes (their geometry is in
the cached views), so scenes of different meshes share one pytree structure.

The problem axis is split over a 1-D device mesh (axis ``"problems"``) with `jax.shard_map`:
each device runs its own solver loop over its share (a vmapped while-loop runs until the
slowest problem of that device stops; finished problems are frozen), with no communication
between devices. N is padded to a multiple of the device count, and with `batch_size` every
chunk to the same size, by repeating a real problem whose results are dropped: one compiled
function serves every chunk.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from diffphong.errors import DiffphongError
from diffphong.raster import Fragments
from diffphong.scene import Mesh as SceneMesh, Scene, SceneObject, StaticArray
from diffphong.shading import Geometry

from .fitter import check_inputs, result_message
from .objective import Problem, View, build_problem, cost
from .params import Layout, apply, constrained, grouped, make_layout, to_theta
from .result import FitResult, grouped_errors
from .solve import SOLVERS, SolverConfig, result_name, solve_problem
from .uncertainty import TOLERANCE, analyse, residuals_and_jacobian

__all__ = ["AXIS", "Prepared", "Shapes", "chunk_size", "finish", "fit_batch", "padded_to",
           "prepare_problems", "problem_mesh", "solve_prepared"]

AXIS = "problems"


# ----------------------------------------------------------------------------- device mesh


def problem_mesh(devices=None) -> Mesh:
    """A 1-D mesh named "problems" over `devices` (default: every device of every process)."""
    # grouped by process, so that each process's rows of a batch are one contiguous block
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id)) if devices is None \
        else list(devices)
    return Mesh(np.asarray(devices), (AXIS,))


# ----------------------------------------------------------------------------- padding


class Shapes(NamedTuple):
    """Padded sizes of a batch: image height and width, drawn pixels, vertices, faces."""
    height: int
    width: int
    pixels: int
    vertices: int
    faces: int

    def union(self, other: "Shapes") -> "Shapes":
        return Shapes(*(max(a, b) for a, b in zip(self, other)))


def _shapes_of(problem: Problem) -> Shapes:
    view, scene = problem.views[0], problem.scenes[0]
    vertices = faces = pixels = 0
    if view.kind == "pixels":
        pixels = int(view.target.shape[0])
    else:
        vertices, faces = int(view.geometry.vertices.shape[0]), int(view.geometry.faces.shape[0])
    return Shapes(scene.height, scene.width, pixels, vertices, faces)


def _pad(x, shape, value=0):
    x = np.asarray(x)
    return np.pad(x, [(0, n - m) for n, m in zip(shape, x.shape)], constant_values=value)


def _without_meshes(scene: Scene, shapes: Shapes) -> Scene:
    """`scene` with one-vertex placeholder meshes and the padded image size: the parts a
    cached view's residual reads (materials, lights, k, camera, background) are unchanged."""
    dtype = np.asarray(scene.objects[0].mesh.vertices).dtype
    mesh = SceneMesh(vertices=np.zeros((1, 3), dtype), normals=None,
                     faces=StaticArray(np.zeros((1, 3), np.int32)))
    objects = tuple(SceneObject(mesh=mesh, material=o.material) for o in scene.objects)
    scene = dataclasses.replace(scene, objects=objects, width=shapes.width, height=shapes.height)
    return jax.device_get(scene)  # one transfer for every leaf


def _padded_view(view: View, s: Shapes) -> View:
    if view.kind == "pixels":
        n = s.pixels
        return View(target=_pad(view.target, (n, 3)), sqrt_weight=_pad(view.sqrt_weight, (n, 3)),
                    background=np.asarray(view.background), points=_pad(view.points, (n, 3)),
                    normals=_pad(view.normals, (n, 3)), view_dirs=_pad(view.view_dirs, (n, 3)),
                    object_index=_pad(view.object_index, (n,)), kind="pixels")
    if view.kind != "image":
        raise DiffphongError("fit_batch: the camera cannot be free in a batch (every problem "
                             "would rasterize in every step); fit it with fitting.fit")
    g, f = view.geometry, view.fragments
    h, w, k = s.height, s.width, f.face.shape[-1]
    geometry = Geometry(vertices=_pad(g.vertices, (s.vertices, 3)),
                        vertex_normals=_pad(g.vertex_normals, (s.vertices, 3)),
                        faces=_pad(g.faces, (s.faces, 3)), face_object=_pad(g.face_object, (s.faces,)),
                        vertex_object=_pad(g.vertex_object, (s.vertices,)))
    fragments = Fragments(face=_pad(f.face, (h, w, k)), bary=_pad(f.bary, (h, w, k, 3)),
                          depth=_pad(f.depth, (h, w, k), 1.0), dist2=_pad(f.dist2, (h, w, k)),
                          valid=_pad(f.valid, (h, w, k), False))
    return View(target=_pad(view.target, (h, w, 3)), sqrt_weight=_pad(view.sqrt_weight, (h, w, 3)),
                background=np.asarray(view.background), geometry=geometry, fragments=fragments,
                kind="image")


def _padded(problem: Problem, shapes: Shapes) -> Problem:
    return Problem(scenes=tuple(_without_meshes(s, shapes) for s in problem.scenes),
                   views=tuple(_padded_view(v, shapes) for v in problem.views),
                   layout=problem.layout)


def _stack(problems: Sequence[Problem]):
    first = jax.tree_util.tree_structure(problems[0])
    for i, p in enumerate(problems[1:], 1):
        if jax.tree_util.tree_structure(p) != first:
            raise DiffphongError(f"problem {i}: its scene structure differs from problem 0's "
                                 f"({_difference(problems[0].scenes[0], p.scenes[0])}); a "
                                 "batch needs one structure")
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *problems)


def _difference(a: Scene, b: Scene) -> str:
    pairs = [("shading", a.shading, b.shading), ("cull_backfaces", a.cull_backfaces, b.cull_backfaces),
             ("objects", len(a.objects), len(b.objects)), ("lights", len(a.lights), len(b.lights)),
             ("attenuation_k null", a.attenuation_k is None, b.attenuation_k is None),
             ("raster.mode", a.raster.mode, b.raster.mode),
             ("raster.faces_per_pixel", a.raster.faces_per_pixel, b.raster.faces_per_pixel),
             ("camera.projection", a.camera.projection, b.camera.projection)]
    for name, x, y in pairs:
        if x != y:
            return f"{name}: {x!r} vs {y!r}"
    return "a static field differs"


# ----------------------------------------------------------------------------- preparing


class Prepared(NamedTuple):
    """Problems ready for `solve_prepared`: `problems` and `theta0` padded and stacked (host
    arrays, leading axis N); per problem its unpadded `originals` (for the report), the
    `scenes` given, the entries of the padded residual vector that are real (`rows`), and
    `counts` (pixel values with non-zero weight)."""
    problems: Problem
    theta0: np.ndarray
    layout: Layout
    shapes: Shapes
    originals: list
    scenes: list
    rows: list
    counts: list


def _real_rows(problem: Problem, shapes: Shapes) -> np.ndarray:
    """Indices of the unpadded problem's residuals in the padded residual vector."""
    view, scene = problem.views[0], problem.scenes[0]
    if view.kind == "pixels":
        return np.arange(3 * int(view.target.shape[0]))
    grid = np.arange(shapes.height * shapes.width * 3).reshape(shapes.height, shapes.width, 3)
    return grid[:scene.height, :scene.width].reshape(-1)


def prepare_problems(scenes: Sequence[Scene], targets: Sequence, free, *, masks=None,
                     weights=None, shapes: Shapes | None = None,
                     names: Sequence[str] | None = None,
                     progress: Callable[[int], None] | None = None) -> Prepared:
    """Validates (as `fitting.fit` does), rasterizes and caches each problem, pads all to
    common shapes (at least `shapes`: a distributed run passes the union over processes) and
    stacks them. Raises DiffphongError naming the problem (`names[i]`) on bad input."""
    n = len(scenes)
    if n == 0 or len(targets) != n:
        raise DiffphongError(f"fit_batch: {n} scenes and {len(targets)} targets; give one "
                             "target per scene, at least one")
    for what, given in (("masks", masks), ("weights", weights)):
        if given is not None and len(given) != n:
            raise DiffphongError(f"fit_batch: {len(given)} {what} for {n} scenes")
    names = list(names) if names is not None else [f"problem {i}" for i in range(n)]
    layout = None
    built, theta0, counts = [], [], []
    for i, (scene, target) in enumerate(zip(scenes, targets)):
        try:
            _, checked, sqrt_w = check_inputs([scene], [target], None if masks is None else
                                              [masks[i]], None if weights is None else
                                              [weights[i]], "lm", 1, 0)
            own = make_layout(free, [scene])
        except DiffphongError as exc:
            raise DiffphongError(f"{names[i]}: {exc}") from None
        if layout is None:
            layout = own
        elif own.units != layout.units:
            raise DiffphongError(f"{names[i]}: the free parameters {','.join(layout.groups)} "
                                 f"mean other leaves than in {names[0]} (other numbers of "
                                 "objects or lights); a batch needs one structure")
        built.append(build_problem([scene], checked, layout, sqrt_w))
        theta0.append(np.asarray(to_theta(layout, scene)))
        counts.append(int(np.count_nonzero(sqrt_w[0])))
        if progress is not None:
            progress(1)
    empty = Prepared(None, np.stack(theta0), layout, None, built, list(scenes), [], counts)
    return padded_to(empty, shapes)


def padded_to(prepared: Prepared, shapes: Shapes | None = None) -> Prepared:
    """`prepared` padded to the union of its problems' shapes and `shapes` (a distributed run
    passes the union over every process, so that all processes stack equal shapes)."""
    common = _shapes_of(prepared.originals[0]) if shapes is None else shapes
    for p in prepared.originals:
        common = common.union(_shapes_of(p))
    stacked = _stack([_padded(p, common) for p in prepared.originals])
    return prepared._replace(problems=stacked, shapes=common,
                             rows=[_real_rows(p, common) for p in prepared.originals])


# ----------------------------------------------------------------------------- solving


def _solve_one(problem: Problem, theta0, config: SolverConfig):
    theta, stats = solve_problem(problem, theta0, config)
    r, jac = residuals_and_jacobian(problem, theta)
    return {"theta": theta, "steps": stats["steps"], "result": stats["result"],
            "cost": stats["cost"], "start_cost": cost(theta0, problem), "r": r, "jac": jac}


def _per_device(problems, theta0, config):
    return jax.vmap(_solve_one, in_axes=(0, 0, None))(problems, theta0, config)


_COMPILED: dict = {}


def _compiled(mesh: Mesh, config: SolverConfig, problems, theta0):
    """The AOT-compiled sharded solver for these shapes: (function, seconds compiling)."""
    leaves, treedef = jax.tree_util.tree_flatten((problems, theta0))
    key = (mesh, config, treedef, tuple((x.shape, str(x.dtype)) for x in leaves))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    start = time.perf_counter()
    sharding = NamedSharding(mesh, P(AXIS))
    # jit with the problem axis sharded: XLA's SPMD partitioner splits every batched
    # operation over the devices (the vmapped while-loop's "any problem still running"
    # is the only cross-device reduction). `jax.shard_map` would avoid even that, but
    # lineax's structure check fails under it (jax 0.10.1, lineax 0.1).
    fn = jax.jit(lambda p, t: _per_device(p, t, config), in_shardings=(sharding, sharding),
                 out_shardings=sharding)
    compiled = fn.lower(problems, theta0).compile()
    _COMPILED[key] = compiled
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
        outputs.append(jax.tree_util.tree_map(lambda x: x[:real], out))
        if progress is not None and real:
            progress(real)
    merged = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outputs)
    return merged, compile_seconds


# ----------------------------------------------------------------------------- results


def finish(prepared: Prepared, out: dict, config: SolverConfig, wall_seconds: float,
           compile_seconds: float, tol: float = TOLERANCE) -> list[FitResult]:
    """One FitResult per problem, as `fitting.fit` reports it (identifiability and standard
    errors from `fitting.uncertainty.analyse` on the unpadded problem). `history` is empty
    (a batch has no per-step log); wall and compile seconds are those of the whole batch."""
    layout = prepared.layout
    results = []
    for i, problem in enumerate(prepared.originals):
        rows = prepared.rows[i]
        theta = np.asarray(out["theta"][i])
        info = analyse(problem, theta, tol, out["r"][i][rows], out["jac"][i][rows])
        flagged = info["flagged"]
        result = result_name(int(out["result"][i]))
        if result == "successful" and flagged.any():
            result = "unidentifiable"
        count = prepared.counts[i]
        c = float(out["cost"][i])
        x = np.asarray(constrained(layout, theta), np.float64)
        results.append(FitResult(
            scene=apply(layout, jnp.asarray(theta), prepared.scenes[i]),
            values={g: np.asarray(v) for g, v in grouped(layout, x).items()},
            standard_errors=grouped_errors(layout, info["standard_errors"], flagged),
            iterations=int(out["steps"][i]),
            residual=math.sqrt(c / count) if math.isfinite(c) else float("inf"),
            result=result, success=result == "successful", solver=config.solver,
            wall_seconds=wall_seconds, compile_seconds=compile_seconds,
            identifiability=info["identifiability"], history=[],
            message=result_message(result, config, info), theta=theta, labels=tuple(layout.labels()),
            covariance=info["covariance"],
            start_residual=math.sqrt(float(out["start_cost"][i]) / count)))
    return results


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
    config = _config(solver, max_steps, rtol, atol, linear_init)
    mesh = problem_mesh() if mesh is None else mesh
    prepared = prepare_problems(scenes, targets, free, masks=masks, weights=weights, names=names,
                                progress=None)
    out, compile_seconds = solve_prepared(prepared, config, mesh, batch_size=batch_size,
                                          progress=progress)
    return finish(prepared, out, config, time.perf_counter() - start, compile_seconds, tol)
