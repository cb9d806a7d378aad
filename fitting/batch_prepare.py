"""Preparing the problems of a batch: checked, rasterized once, cached, padded and stacked.

Preparation is batched where the problems allow it: for hard-mode per-pixel Phong problems
(the fitter's cached-points case) every group of problems with one scene structure and mesh
size is rasterized and cached in one compiled, vmapped call (the binning capacities are
grown, by the renderer's own loop `diffphong.grow_until_fits`, until no problem of the group
overflows, so no face is dropped silently), and the drawn pixels are gathered in NumPy for
the whole group at once (`objective.pixel_views`, as for one problem). Other problems are
built one by one (`objective.build_problem`).

Shadows: the shadow binning's capacities are static fields, so every problem of a batch gets
the same (the largest any of them needs, counted on the host, doubled where a light is free
to move). Where the lights are fixed each problem's cached pixels carry their visibility
(computed once, vmapped per group); where a light is free they carry their geometry (padded
to the batch's largest), and the visibility is recomputed at every step, as `fitting.fit`
does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from diffphong import (Capacities, DiffphongError, Scene, canonicalize, capacity_key, caches,
                       counted_capacities, grow_until_fits, pad_scene, rasterize_geometry,
                       reserve_shadow_capacities, scene_geometry, shadow_visibility)
from diffphong import shadows as shadow_module

from .batch_padding import (Shapes, check_structures, pad, pad_geometry, padded,
                            padded_stack, real_rows, shapes_of, stack, without_meshes)
from .fitter import check_inputs
from .objective import Problem, build_problem, pixel_arrays, pixel_views
from .params import Layout, make_layout, to_theta

__all__ = ["Prepared", "padded_to", "prepare_problems", "rasterize_group", "stack_scenes"]


class Prepared(NamedTuple):
    """Problems ready for `solve_prepared`: `problems` and `theta0` padded and stacked (host
    arrays, leading axis N) to `shapes`; per problem the `scenes` given, its own entries of
    the padded residual vector (`rows`: a slice or indices), `counts` (pixel values with
    non-zero weight), and `classes`: the groups of problems rasterized together (meshes of
    one size class, `diffphong.sizes`; 0 where problems were built one by one)."""
    problems: Problem
    theta0: np.ndarray
    layout: Layout
    shapes: Shapes
    scenes: list
    rows: list
    counts: list
    classes: int = 0


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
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
    caches.TRACE_COUNTS["fit_batch_rasterize"] += 1

    def one(scene):
        fragments, stats = rasterize_geometry(scene, scene_geometry(scene), caps)
        return (fragments.valid[..., 0],) + pixel_arrays(scene, fragments), stats
    return jax.vmap(one)(scenes)


def rasterize_group(scenes: Sequence[Scene]):
    """`_raster_pixels` of a group of scenes of one structure and leaf shapes (meshes padded
    to one size class: `diffphong.pad_scene`). The binning
    capacities start from those cached for the structure (`caches.CAPACITIES`, shared with
    `diffphong.render`) or from what the group's first scene needs, and are grown by the
    renderer's own loop until no problem of the group overflows."""
    first = canonicalize(scenes[0])
    key = capacity_key(first)
    caps = caches.CAPACITIES.get(key) or counted_capacities(first)
    stacked = stack_scenes(scenes)
    arrays, _ = grow_until_fits(lambda c: jax.device_get(_raster_pixels(stacked, c)), caps, 1, key)
    return stacked, arrays


def _pixel_views(groups, targets, sqrt_ws, pixels: int):
    """The stacked "pixels" views of every problem (leading axis N, in problem order) with
    `pixels` rows each, and per problem its drawn pixels with weight: `objective.pixel_views`
    for each group of problems."""
    parts, order, counts = [], [], []
    for indices, scenes, arrays in groups:
        target = np.stack([targets[i] for i in indices])
        sqrt_w = np.stack([sqrt_ws[i] for i in indices])
        background = np.stack([np.asarray(s.background, np.float64) for s in scenes])
        view, count = pixel_views(arrays, target, sqrt_w, background, pixels)
        parts.append(view)
        order.extend(indices)
        counts.extend(count.tolist())
    view = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
    back = np.argsort(np.asarray(order))
    return jax.tree_util.tree_map(lambda x: x[back], view), np.asarray(counts)[back]


def batchable(scenes: Sequence[Scene], layout: Layout) -> bool:
    """Whether every problem caches per-pixel points (hard mode, per-pixel Phong, camera
    fixed): then preparation is batched per group of problems of one structure."""
    return not any(u.kind == "camera" for u in layout.units) and all(
        s.raster.mode == "hard" and s.shading == "phong" and s.raster.supersampling == 1
        for s in scenes)


def light_free(layout: Layout) -> bool:
    return any(u.kind == "light" and u.field == "position" for u in layout.units)


def _with_shadow_capacities(scenes, pairs: int, wide: int, slots: int, near: int = 0):
    return [dataclasses.replace(s, shadows=dataclasses.replace(
        s.shadows, pairs=pairs, wide=wide, slots=slots, near=near)) for s in scenes]


def common_shadow_capacities(scenes: Sequence[Scene], moving: bool) -> list:
    """`scenes` (padded, with shadows) with one set of static shadow capacities: the largest
    that any of them needs, as counted on the host (`shadows.first_capacities`, with its
    headroom), twice that where a light moves during the fit. The soft pass's pairs, which
    the host does not count, come from a render of each soft scene
    (`reserve_shadow_capacities`). Scenes without shadows are returned as they are."""
    if scenes[0].shadows is None:
        return list(scenes)
    counted = [shadow_module.first_capacities(s, Capacities(1, 1)) for s in scenes]
    factor = 2 if moving else 1  # capacities are powers of two: so are their doubles
    slots = max([c.shadow_slots for c in counted]
                + [reserve_shadow_capacities(s, float(factor)).shadows.slots
                   for s in scenes if s.raster.mode == "soft"])
    return _with_shadow_capacities(scenes, factor * max(c.shadow_pairs for c in counted),
                                   factor * max(c.shadow_wide for c in counted), slots,
                                   factor * max(c.shadow_near for c in counted))


def unify_shadow_capacities(problems: Sequence[Problem]) -> list:
    """Problems built one by one (each with its own static shadow capacities) with the
    largest capacities of any of them, so that they stack; as they are without shadows."""
    first = problems[0].scenes[0].shadows
    if first is None:
        return list(problems)
    caps = [max(getattr(p.scenes[0].shadows, f) for p in problems)
            for f in ("pairs", "wide", "slots")]
    # the nearer binnings' pairs: 0 where every problem takes `pairs` for them
    near = [p.scenes[0].shadows.near for p in problems]
    caps.append(max(n or p.scenes[0].shadows.pairs for n, p in zip(near, problems))
                if any(near) else 0)
    return [dataclasses.replace(p, scenes=tuple(_with_shadow_capacities(p.scenes, *caps)))
            for p in problems]


@eqx.filter_jit
def _group_visibility(scenes: Scene, points):
    """Per light, the visibility (G, n, 1) of each problem's cached points (G, n, 3) in its
    own scene (a stacked group of one structure and leaf shapes): one compiled call."""
    caches.TRACE_COUNTS["fit_batch_shadows"] += 1
    return jax.vmap(lambda s, p: tuple(shadow_visibility(s, scene_geometry(s), p)))(scenes,
                                                                                  points)


_group_geometry = eqx.filter_jit(jax.vmap(scene_geometry))


def _shadowed_view(view, rastered, moving: bool, common: Shapes):
    """The stacked "pixels" view with what its shadows need: per light the visibility of
    its points (lights fixed), or each problem's geometry padded to `common`'s vertices and
    faces (a light free: the visibility is recomputed at every step)."""
    n = view.points.shape[0]
    if moving:
        parts = [(ix, jax.device_get(_group_geometry(st))) for ix, _, _, st in rastered]
        geometry = [None] * n
        for ix, g in parts:
            for row, i in enumerate(ix):
                geometry[i] = pad_geometry(jax.tree_util.tree_map(lambda x, r=row: x[r], g),
                                           common)
        stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *geometry)
        return dataclasses.replace(view, geometry=stacked)
    visibility = None
    for ix, _, _, st in rastered:
        got = jax.device_get(_group_visibility(st, np.asarray(view.points)[np.asarray(ix)]))
        if visibility is None:
            visibility = [np.ones((n,) + v.shape[1:], v.dtype) for v in got]
        for out, v in zip(visibility, got):
            out[np.asarray(ix)] = v
    return dataclasses.replace(view, visibility=tuple(visibility))


def _prepare_batched(scenes, targets, sqrt_ws, layout, names, shapes: Shapes | None) -> tuple:
    # meshes padded to their size classes: one rasterizing program per class, not per mesh;
    # shadows: one set of static capacities for all (a static field must not split groups)
    scenes = [canonicalize(pad_scene(s)) for s in scenes]
    moving = light_free(layout)
    scenes = common_shadow_capacities(scenes, moving)
    groups: dict = {}
    for i, s in enumerate(scenes):
        groups.setdefault(_group_key(s), []).append(i)
    rastered = []
    for indices in groups.values():
        group = [scenes[i] for i in indices]
        stacked, arrays = rasterize_group(group)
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
    geometry = (0, 0)
    if scenes[0].shadows is not None and moving:  # the geometry travels with the views
        geometry = (max(sum(o.mesh.vertices.shape[-2] for o in s.objects) for s in scenes),
                    max(s.num_faces for s in scenes))
    common = Shapes(max(s.height for s in scenes), max(s.width for s in scenes),
                    max(c for _, c in counts), *geometry)
    common = common if shapes is None else common.union(shapes)
    view, pixels = _pixel_views([(ix, g, a) for ix, g, a, _ in rastered], targets, sqrt_ws,
                                common.pixels)
    if scenes[0].shadows is not None:
        view = _shadowed_view(view, rastered, moving, common)
    placeholders = [without_meshes(st, common, (len(ix),)) for ix, _, _, st in rastered]
    check_structures([Problem((p,), (), layout) for p in
                       [jax.tree_util.tree_map(lambda x: x[0], q) for q in placeholders]])
    order = np.argsort(np.asarray([i for ix, *_ in rastered for i in ix]))
    scene = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[order], *placeholders)
    problems = Problem(scenes=(scene,), views=(view,), layout=layout)
    rows = [slice(0, 3 * int(c)) for c in pixels]
    return problems, common, rows, len(groups)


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
    if batchable(scenes, layout):
        problems, common, rows, classes = _prepare_batched(scenes, checked_targets, sqrt_ws,
                                                           layout, names, shapes)
        if progress is not None:
            progress(n)
    else:
        classes = 0
        built = []
        for scene, target, sqrt_w in zip(scenes, checked_targets, sqrt_ws):
            built.append(build_problem([scene], [target], layout, [sqrt_w], samples=False))
            if progress is not None:
                progress(1)
        built = unify_shadow_capacities(built)
        common = shapes_of(built[0]) if shapes is None else shapes
        for p in built:
            common = common.union(shapes_of(p))
        problems = stack([padded(p, common) for p in built])
        rows = [real_rows(p, common) for p in built]
    return Prepared(problems, np.stack(theta0), layout, common, list(scenes), rows, counts,
                    classes)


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
    return prepared._replace(problems=padded_stack(prepared.problems, common), shapes=common,
                             rows=rows)
