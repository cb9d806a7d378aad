"""Many independent fits in one compiled call: `vmap` over problems, sharded over devices.

N problems of one scene *structure* (same numbers of objects and lights, shading, raster
mode, projection, free parameters) are fitted together over the fitter's own residuals
(`fitting.objective.Problem`) by `fitting.solve.solve_problem` (with "lm" its lean loop
`lm_solve`). Each problem is rasterized once here; the solver only
re-shades its cached points or fragments.

Preparation is batched where the problems allow it: for hard-mode per-pixel Phong problems
(the fitter's cached-points case) every group of problems with one scene structure and mesh
size is rasterized and cached in one compiled, vmapped call (the capacities of the binning
stage are grown until no problem of the group overflows, so no face is dropped silently), and
the drawn pixels are gathered in NumPy for the whole group at once. Other problems are
built one by one (`objective.build_problem`). The "lm" solver runs the lean
Levenberg-Marquardt of `fitting.solve.lm_solve`: optimistix's LM step for step, whose loop
carries J^T J and J^T r instead of the Jacobian. The report is one batched NumPy pass (`uncertainty.analyse_batch`).

Problems that differ in image size, mesh size or drawn-pixel count are padded to the largest:
padded pixels have weight 0 and padded faces are never referenced by a fragment, so padding
changes no residual and no answer. Meshes leave the per-problem scenes (their geometry is in
the cached views), so scenes of different meshes share one pytree structure.

The problem axis is split over a 1-D device mesh (axis ``"problems"``). With "lm",
`jax.shard_map` gives each device its own solver loop over its share (a vmapped while-loop
runs until the slowest problem of that device stops; finished problems are frozen), with no
communication between devices; the other solvers run under jit with sharded inputs (one
cross-device "any problem still running" per step). N is padded to a multiple of the device count, and with `batch_size` every
chunk to the same size, by repeating a real problem whose results are dropped: one compiled
function serves every chunk.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from diffphong.errors import DiffphongError
from diffphong.raster import (
    Capacities,
    Fragments,
    RasterStats,
    capacities_for,
)
from diffphong.render import (
    _capacity_key,
    _rasterize_impl,
    canonicalize,
)
from diffphong.scene import Mesh as SceneMesh
from diffphong.scene import Scene, SceneObject, StaticArray
from diffphong.shading import Geometry, scene_geometry

from .fitter import check_inputs, result_message
from .objective import (
    Problem,
    View,
    _pixel_arrays,
    build_problem,
    cost,
)
from .params import Layout, accessor, apply, constrained, grouped, make_layout, to_theta
from .result import FitResult, grouped_errors
from .solve import (
    SOLVERS,
    SolverConfig,
    result_name,
    solve_problem,
)
from .uncertainty import TOLERANCE, analyse_batch, length_scales, residuals_and_jacobian

__all__ = ["AXIS", "Prepared", "Shapes", "chunk_size", "finish", "fit_batch",
           "padded_to", "prepare_problems", "problem_mesh", "solve_prepared"]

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

    def union(self, other: Shapes) -> Shapes:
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
    """`x` padded at the end of each axis to `shape` (a leading batch axis is kept when
    `shape` has one axis fewer than `x`)."""
    x = np.asarray(x)
    shape = tuple(x.shape[:x.ndim - len(shape)]) + tuple(shape)
    if shape == x.shape:
        return x
    return np.pad(x, [(0, n - m) for n, m in zip(shape, x.shape)], constant_values=value)


def _placeholder_mesh(dtype, batch: tuple = ()) -> SceneMesh:
    return SceneMesh(vertices=np.zeros(batch + (1, 3), dtype), normals=None,
                     faces=StaticArray(np.zeros((1, 3), np.int32)))


def _without_meshes(scene: Scene, shapes: Shapes, batch: tuple = ()) -> Scene:
    """`scene` (stacked: leaves with leading axes `batch`) with one-vertex placeholder
    meshes and the padded image size: the parts a cached view's residual reads (materials,
    lights, k, camera, background) are unchanged."""
    dtype = np.asarray(scene.objects[0].mesh.vertices).dtype
    objects = tuple(SceneObject(mesh=_placeholder_mesh(dtype, batch), material=o.material)
                    for o in scene.objects)
    return dataclasses.replace(scene, objects=objects, width=shapes.width, height=shapes.height)


def _padded_view(view: View, s: Shapes) -> View:
    """`view` (one problem's, or stacked) padded to the shapes `s`."""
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
    n = f.face.shape[-3] // view.target.shape[-3]  # supersampling: n x n fragments a pixel
    geometry = Geometry(vertices=_pad(g.vertices, (s.vertices, 3)),
                        vertex_normals=_pad(g.vertex_normals, (s.vertices, 3)),
                        faces=_pad(g.faces, (s.faces, 3)), face_object=_pad(g.face_object, (s.faces,)),
                        vertex_object=_pad(g.vertex_object, (s.vertices,)))
    fh, fw = n * h, n * w
    fragments = Fragments(face=_pad(f.face, (fh, fw, k)), bary=_pad(f.bary, (fh, fw, k, 3)),
                          depth=_pad(f.depth, (fh, fw, k), 1.0), dist2=_pad(f.dist2, (fh, fw, k)),
                          valid=_pad(f.valid, (fh, fw, k), False))
    return View(target=_pad(view.target, (h, w, 3)), sqrt_weight=_pad(view.sqrt_weight, (h, w, 3)),
                background=np.asarray(view.background), geometry=geometry, fragments=fragments,
                kind="image")


def _padded(problem: Problem, shapes: Shapes) -> Problem:
    return Problem(scenes=tuple(jax.device_get(_without_meshes(s, shapes)) for s in problem.scenes),
                   views=tuple(_padded_view(v, shapes) for v in problem.views),
                   layout=problem.layout)


def _padded_stack(problems: Problem, shapes: Shapes) -> Problem:
    """A stacked problem (leading axis N) padded to `shapes`."""
    scenes = tuple(dataclasses.replace(s, width=shapes.width, height=shapes.height)
                   for s in problems.scenes)
    return Problem(scenes=scenes, views=tuple(_padded_view(v, shapes) for v in problems.views),
                   layout=problems.layout)


def _check_structures(problems: Sequence[Problem]):
    first = jax.tree_util.tree_structure(problems[0])
    for i, p in enumerate(problems[1:], 1):
        if jax.tree_util.tree_structure(p) != first:
            raise DiffphongError(f"problem {i}: its scene structure differs from problem 0's "
                                 f"({_difference(problems[0].scenes[0], p.scenes[0])}); a "
                                 "batch needs one structure")


def _stack(problems: Sequence[Problem]):
    _check_structures(problems)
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
    arrays, leading axis N) to `shapes`; per problem the `scenes` given, its own entries of
    the padded residual vector (`rows`: a slice or indices), and `counts` (pixel values with
    non-zero weight)."""
    problems: Problem
    theta0: np.ndarray
    layout: Layout
    shapes: Shapes
    scenes: list
    rows: list
    counts: list


def _real_rows(problem: Problem, shapes: Shapes):
    """Where the unpadded problem's residuals are in the padded residual vector."""
    view, scene = problem.views[0], problem.scenes[0]
    if view.kind == "pixels":
        return slice(0, 3 * int(view.target.shape[0]))
    grid = np.arange(shapes.height * shapes.width * 3).reshape(shapes.height, shapes.width, 3)
    return grid[:scene.height, :scene.width].reshape(-1)


def _stack_scenes(scenes: Sequence[Scene]) -> Scene:
    """Scenes of one pytree structure as one scene of stacked NumPy leaves."""
    flat = [jax.tree_util.tree_flatten(s) for s in scenes]
    treedef = flat[0][1]
    columns = zip(*(leaves for leaves, _ in flat))
    return jax.tree_util.tree_unflatten(treedef, [np.stack([np.asarray(x) for x in col])
                                                  for col in columns])


def _group_key(scene: Scene):
    leaves, treedef = jax.tree_util.tree_flatten(scene)
    return treedef, tuple(np.shape(x) for x in leaves)


@eqx.filter_jit
def _raster_pixels(scenes: Scene, caps: Capacities):
    """Per problem of a stacked group (one compiled call): the first fragment's validity,
    world point, unit normal, view direction and object index per pixel, and what the
    binning stage needed."""
    def one(scene):
        fragments, stats = _rasterize_impl(scene, scene_geometry(scene), caps)
        points, normals, view_dirs, obj = _pixel_arrays(scene, fragments)
        return (fragments.valid[..., 0], points, normals, view_dirs, obj,
                stats.pairs_needed, stats.per_tile_needed, jnp.asarray(stats.crossing))
    return jax.vmap(one)(scenes)


_CAPACITIES: dict = {}
_RENDER = importlib.import_module("diffphong.render")  # the module (diffphong.render is also a function)


def _rasterize_group(scenes: Sequence[Scene]):
    """`_raster_pixels` of a group of scenes of one structure and mesh size. The binning
    capacities start from what the group's first scene needs (with `capacities_for`'s
    headroom: the binning's cost grows with them) and are grown, as `diffphong.render` does
    for one scene, until no problem of the group overflows; they are kept for the next call."""
    first = canonicalize(scenes[0])
    key = _capacity_key(first)
    caps = _CAPACITIES.get(key)
    if caps is None:  # its needs counted on the host (no rasterization), as render does
        caps = _RENDER.counted_capacities(first)
    stacked = _stack_scenes(scenes)
    while True:
        out = jax.device_get(_raster_pixels(stacked, caps))
        needed = RasterStats(int(np.max(out[5])), int(np.max(out[6])), int(np.max(out[7])))
        if not bool(needed.overflow(caps)):
            _CAPACITIES[key] = caps
            return stacked, out[:5]
        caps = capacities_for(needed, caps, 1)


def _gather(take, real, x, fill=0):
    """Rows `take` (N, n) of each problem's pixels of x (N, H, W, ...); `fill` where not `real`."""
    x = x.reshape((x.shape[0], -1) + x.shape[3:])
    extra = (1,) * (x.ndim - 2)
    got = np.take_along_axis(x, take.reshape(take.shape + extra), axis=1)
    return np.where(real.reshape(real.shape + extra), got, fill)


def _pixel_views(groups, targets, sqrt_ws, pixels: int):
    """The stacked "pixels" views of every problem (leading axis N, in problem order) with
    `pixels` rows each, and per problem its drawn pixels with weight. What
    `objective._pixel_view` does for one problem, for each group of problems at once."""
    parts, order, counts = [], [], []
    for indices, scenes, (valid, points, normals, view_dirs, obj) in groups:
        target = np.stack([targets[i] for i in indices])
        sqrt_w = np.stack([sqrt_ws[i] for i in indices])
        dtype = points.dtype
        keep = (valid & np.any(sqrt_w > 0, axis=-1)).reshape(len(indices), -1)
        count = keep.sum(axis=1)
        # each problem's drawn pixels in row-major order (as np.nonzero), then the others
        take = np.argsort(~keep, axis=1, kind="stable")[:, :pixels]
        real = np.arange(pixels)[None, :] < count[:, None]

        background = np.stack([np.asarray(s.background, np.float64) for s in scenes])
        bg = (background[:, None, None, :] - target) * sqrt_w
        bg = np.sum(np.where(~valid[..., None], bg, 0.0) ** 2, axis=(1, 2, 3))
        parts.append(View(target=_gather(take, real, target).astype(dtype), sqrt_weight=_gather(take, real, sqrt_w).astype(dtype),
                          background=bg.astype(dtype), points=_gather(take, real, points),
                          normals=_gather(take, real, normals), view_dirs=_gather(take, real, view_dirs),
                          object_index=_gather(take, real, obj), kind="pixels"))
        order.extend(indices)
        counts.extend(count.tolist())
    view = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
    back = np.argsort(np.asarray(order))
    return jax.tree_util.tree_map(lambda x: x[back], view), np.asarray(counts)[back]


def _batchable(scenes: Sequence[Scene], layout: Layout) -> bool:
    """Whether every problem caches per-pixel points (hard mode, per-pixel Phong, camera
    fixed): then preparation is batched per group of problems of one structure."""
    return not any(u.kind == "camera" for u in layout.units) and all(
        s.raster.mode == "hard" and s.shading == "phong" and s.raster.supersampling == 1
        for s in scenes)


def _prepare_batched(scenes, targets, sqrt_ws, layout, names, shapes: Shapes | None) -> tuple:
    groups: dict = {}
    for i, s in enumerate(scenes):
        groups.setdefault(_group_key(s), []).append(i)
    rastered = []
    for indices in groups.values():
        group = [scenes[i] for i in indices]
        stacked, arrays = _rasterize_group(group)
        rastered.append((indices, group, arrays, stacked))
    counts = []
    for indices, _, (valid, *_), _ in rastered:
        keep = valid & np.stack([np.any(sqrt_ws[i] > 0, axis=-1) for i in indices])
        counts.extend(zip(indices, keep.reshape(len(indices), -1).sum(axis=1).tolist()))
    for i, c in sorted(counts):
        if 3 * c <= layout.size:
            raise DiffphongError(f"{names[i]}: the targets have {3 * c} weighted pixel values on "
                                 f"the objects, not more than the {layout.size} free numbers: "
                                 "nothing to fit (is the mask empty, or the object outside the "
                                 "image?)")
    common = Shapes(max(s.height for s in scenes), max(s.width for s in scenes),
                    max(c for _, c in counts), 0, 0)
    common = common if shapes is None else common.union(shapes)
    view, pixels = _pixel_views([(ix, g, a) for ix, g, a, _ in rastered], targets, sqrt_ws,
                                common.pixels)
    placeholders = [_without_meshes(st, common, (len(ix),)) for ix, _, _, st in rastered]
    _check_structures([Problem((p,), (), layout) for p in
                       [jax.tree_util.tree_map(lambda x: x[0], q) for q in placeholders]])
    order = np.argsort(np.asarray([i for ix, *_ in rastered for i in ix]))
    scene = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[order], *placeholders)
    problems = Problem(scenes=(scene,), views=(view,), layout=layout)
    rows = [slice(0, 3 * int(c)) for c in pixels]
    return problems, common, rows


def prepare_problems(scenes: Sequence[Scene], targets: Sequence, free, *, masks=None,
                     weights=None, shapes: Shapes | None = None,
                     names: Sequence[str] | None = None,
                     progress: Callable[[int], None] | None = None) -> Prepared:
    """Validates (as `fitting.fit` does), rasterizes and caches every problem (batched per
    group of one structure where they cache per-pixel points, else one by one), pads all to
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
    checked_targets, sqrt_ws, theta0, counts = [], [], [], []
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
        checked_targets.append(checked[0])
        sqrt_ws.append(sqrt_w[0])
        theta0.append(np.asarray(to_theta(layout, scene)))
        counts.append(int(np.count_nonzero(sqrt_w[0])))
    if _batchable(scenes, layout):
        problems, common, rows = _prepare_batched(scenes, checked_targets, sqrt_ws, layout,
                                                  names, shapes)
        if progress is not None:
            progress(n)
    else:
        built = []
        for scene, target, sqrt_w in zip(scenes, checked_targets, sqrt_ws):
            built.append(build_problem([scene], [target], layout, [sqrt_w], samples=False))
            if progress is not None:
                progress(1)
        common = _shapes_of(built[0]) if shapes is None else shapes
        for p in built:
            common = common.union(_shapes_of(p))
        problems = _stack([_padded(p, common) for p in built])
        rows = [_real_rows(p, common) for p in built]
    return Prepared(problems, np.stack(theta0), layout, common, list(scenes), rows, counts)


def padded_to(prepared: Prepared, shapes: Shapes | None = None) -> Prepared:
    """`prepared` padded to the union of its shapes and `shapes` (a distributed run passes
    the union over every process, so that all processes stack equal shapes)."""
    common = prepared.shapes if shapes is None else prepared.shapes.union(shapes)
    if common == prepared.shapes:
        return prepared
    old = prepared.shapes
    rows = []
    for r in prepared.rows:
        if isinstance(r, slice):
            rows.append(r)
        else:  # image rows: (row, column, channel) of the old grid, placed in the new one
            y, rest = np.divmod(r, old.width * 3)
            rows.append(y * common.width * 3 + rest)
    return prepared._replace(problems=_padded_stack(prepared.problems, common), shapes=common,
                             rows=rows)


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
        outputs.append(jax.tree_util.tree_map(lambda x, k=real: x[:k], out))
        if progress is not None and real:
            progress(real)
    merged = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outputs)
    return merged, compile_seconds


# ----------------------------------------------------------------------------- results


class _Marker:
    """A placeholder leaf (finds where a layout's units sit in a scene's flat leaves)."""
    def __init__(self, index: int):
        self.index = index


_SLOTS: dict = {}


def _applier(layout: Layout, scene: Scene):
    """`params.apply(layout, theta, s)` for scenes `s` of `scene`'s structure, as a leaf
    substitution: the positions of the units in the flat leaves are found once."""
    treedef = jax.tree_util.tree_structure(scene)
    key = (layout, treedef)
    if key not in _SLOTS:
        marked = eqx.tree_at(lambda s: [accessor(u)(s) for u in layout.units], scene,
                             [_Marker(k) for k in range(len(layout.units))])
        leaves = jax.tree_util.tree_leaves(marked, is_leaf=lambda x: isinstance(x, _Marker))
        _SLOTS[key] = [(j, leaf.index) for j, leaf in enumerate(leaves) if isinstance(leaf, _Marker)]
    slots = _SLOTS[key]

    def put(thetas: np.ndarray, xs: np.ndarray, scenes: Sequence[Scene]) -> list[Scene]:
        """The scenes with their free leaves set from the rows of thetas (xs: their
        constrained values)."""
        flat = [jax.tree_util.tree_flatten(s) for s in scenes]
        same = [own == treedef for _, own in flat]
        # one transfer per unit for the whole batch, split into rows by one operation
        columns = {}
        for j, k in slots:
            u = layout.units[k]
            dtype = np.asarray(flat[0][0][j]).dtype
            block = xs[:, u.offset:u.offset + u.size].reshape((len(scenes),) + u.shape)
            columns[j] = list(jax.device_put(block.astype(dtype)))
        out = []
        for i, (theta, s, (leaves, _)) in enumerate(zip(thetas, scenes, flat)):
            if not same[i] or any(np.asarray(leaves[j]).dtype != columns[j][i].dtype
                                  for j, _ in slots):
                out.append(apply(layout, theta, s))
                continue
            for j, _ in slots:
                leaves[j] = columns[j][i]
            out.append(jax.tree_util.tree_unflatten(treedef, leaves))
        return out
    return put


def _centres(scene: Scene) -> np.ndarray:
    return np.mean(np.concatenate([np.asarray(o.mesh.vertices) for o in scene.objects]), 0)


def finish(prepared: Prepared, out: dict, config: SolverConfig, wall_seconds: float,
           compile_seconds: float, tol: float = TOLERANCE) -> list[FitResult]:
    """One FitResult per problem, as `fitting.fit` reports it (identifiability and standard
    errors as `fitting.uncertainty.analyse` gives them, from `analyse_batch` over the whole
    batch). `history` is empty (a batch has no per-step log); wall and compile seconds are
    those of the whole batch."""
    layout = prepared.layout
    n = prepared.theta0.shape[0]
    thetas = np.asarray(out["theta"])
    views = prepared.problems.views
    models = np.concatenate([np.asarray(v.target * v.sqrt_weight).reshape(n, -1)
                             for v in views], axis=1)
    sizes = [r.stop - r.start if isinstance(r, slice) else r.size for r in prepared.rows]
    if all(u.log for u in layout.units):
        refs = np.zeros((n, 3))
        centres = cameras = refs
    else:
        centres = np.stack([_centres(s) for s in prepared.scenes])
        cameras = np.stack([np.asarray(s.camera.target) for s in prepared.scenes])
    scales = length_scales(layout, thetas, centres, cameras)
    infos = analyse_batch(layout, thetas, out["r"], out["jac"], models, sizes, scales, tol,
                          prepared.rows)
    x_all = np.asarray(constrained(layout, thetas.astype(np.float64)), np.float64)
    fitted = _applier(layout, prepared.scenes[0])(thetas, x_all, prepared.scenes)
    results = []
    for i, info in enumerate(infos):
        theta = thetas[i]
        flagged = info["flagged"]
        result = result_name(int(out["result"][i]))
        if result == "successful" and flagged.any():
            result = "unidentifiable"
        count = prepared.counts[i]
        c = float(out["cost"][i])
        x = x_all[i]
        results.append(FitResult(
            scene=fitted[i],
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
