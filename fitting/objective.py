"""Residuals of one or several images of one scene, over cached fragments.

`build_problem` does all the work that does not depend on the free parameters once: it
rasterizes each view (geometry and camera fixed), and for hard-mode per-pixel Phong shading
it goes one step further and keeps, for every pixel that is drawn and has weight, the
interpolated world-space point, unit normal, view direction and object index. A residual
evaluation is then the Phong model at those points and nothing else. With supersampling the
same is kept per drawn sample, and a pixel is the mean of its samples' colours and of the
background for its samples that no face covers (SCENE_FORMAT.md). Other shading modes and
soft mode keep the Fragments and re-run shading and blending (`shade_and_blend`); with the
camera
free (soft mode) every evaluation rasterizes again.

`residuals(theta, problem)` is pure and traceable: jit, jvp, vmap (over problems of one
structure, e.g. many targets) all apply.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from diffphong import (
    DiffphongError, Fragments, Geometry, phong, rasterize, reserve_capacities,
    reserve_shadow_capacities, safe_normalize, Scene, pad_scene, scene_geometry,
    shade_and_blend, shadow_visibility, view_direction)

from .params import LINEAR_FIELDS, Layout, Unit, accessor, apply


class View(eqx.Module):
    """One image of the problem and what its residual needs.

    kind "pixels": `target` (n, 3) and `sqrt_weight` (n, 3) of the n drawn pixels with weight,
        `points`, `normals`, `view_dirs` (n, 3, world space) and `object_index` (n,).
    kind "samples" (supersampling s): `target`, `sqrt_weight` (n, 3) of the n pixels with weight
        that some face covers; `points`, `normals`, `view_dirs`, `object_index` of their m
        drawn samples, `sample_pixel` (m,) the pixel of each, and `fill` (n, 3) the background's
        share of each pixel (its uncovered samples / s^2 times the background).
    With shadows, a "pixels" or "samples" view keeps each light's `visibility` (n, 1) of its
        points where the lights are fixed, and the `geometry` to recompute it where a light
        moves. With textures or vertex colours it keeps its points' `uv` (n, 2) and
        `colors` (n, 3) (perspective-correct interpolations of the corners').
    kind "image": `target`, `sqrt_weight` (H, W, 3), `geometry` and `fragments` (fixed).
    kind "raster": `target`, `sqrt_weight` (H, W, 3); the scene is rasterized every time.
    `background` (scalar) is the sum of squared weighted residuals of the pixels a "pixels"
    view leaves out (they show the background whatever the parameters), so that costs are
    comparable between kinds.
    """
    target: Array
    sqrt_weight: Array
    background: Array
    points: Array | None = None
    normals: Array | None = None
    view_dirs: Array | None = None
    object_index: Array | None = None
    geometry: Geometry | None = None
    fragments: Fragments | None = None
    sample_pixel: Array | None = None
    fill: Array | None = None
    visibility: tuple[Array, ...] | None = None
    uv: Array | None = None
    colors: Array | None = None
    kind: str = eqx.field(static=True, default="pixels")
    samples_per_pixel: int = eqx.field(static=True, default=1)


class Problem(eqx.Module):
    """A fitting problem: the base scenes (one per view), their cached views, and the static
    layout of theta. A pytree of arrays with static structure: problems built from scenes of
    one structure and targets of one size can be stacked and vmapped."""
    scenes: tuple[Scene, ...]
    views: tuple[View, ...]
    layout: Layout = eqx.field(static=True)

    @property
    def num_residuals(self) -> int:
        return sum(int(np.prod(v.target.shape)) for v in self.views)


def _visibility(scene: Scene, view: View):
    """The lights' visibility at a "pixels" or "samples" view's points: cached where the
    lights are fixed, recomputed (hard: no gradient) where one moves; None without shadows."""
    if scene.shadows is None:
        return None
    if view.visibility is not None:
        return list(view.visibility)
    return shadow_visibility(scene, view.geometry, view.points)


def _view_residual(scene: Scene, view: View) -> Float[Array, " N"]:
    if view.kind == "pixels":
        colour = phong(scene, view.points, view.normals, view.view_dirs, view.object_index,
                       _visibility(scene, view), view.uv, view.colors)
        return jnp.ravel((colour - view.target) * view.sqrt_weight)
    if view.kind == "samples":
        samples = phong(scene, view.points, view.normals, view.view_dirs, view.object_index,
                        _visibility(scene, view), view.uv, view.colors)
        colour = jax.ops.segment_sum(samples, view.sample_pixel, view.target.shape[0],
                                     indices_are_sorted=True) / view.samples_per_pixel
        return jnp.ravel((colour + view.fill - view.target) * view.sqrt_weight)
    if view.kind == "image":
        image = shade_and_blend(scene, view.geometry, view.fragments)
    else:
        image = shade_and_blend(scene, scene_geometry(scene), rasterize(scene))
    return jnp.ravel((image - view.target) * view.sqrt_weight)


def residuals(theta: Float[Array, " P"], problem: Problem) -> Float[Array, " N"]:
    """Weighted residuals (model - target) * sqrt(weight) of every view, concatenated."""
    parts = [_view_residual(apply(problem.layout, theta, s), v)
             for s, v in zip(problem.scenes, problem.views)]
    return jnp.concatenate(parts)


def set_units(values: Float[Array, " M"], units: Sequence[Unit], scene: Scene) -> Scene:
    """`scene` with the leaves of `units` set from the concatenation `values` of their
    entries, as they are (log-stored units: pass theta's logarithms with log=True units)."""
    getters, vals, start = [], [], 0
    for u in units:
        get = accessor(u)
        v = values[start:start + u.size]
        v = (jnp.exp(v) if u.log else v).reshape(u.shape)
        getters.append(get)
        vals.append(v.astype(jnp.asarray(get(scene)).dtype))
        start += u.size
    return eqx.tree_at(lambda s: [g(s) for g in getters], scene, vals)


def _unit_residuals(values, units, scenes, views) -> Float[Array, " N"]:
    """The residuals with only the leaves of `units` (one Unit or a tuple) functions of
    `values` (their entries concatenated): forward-mode tangents of `values` then enter
    the model at those leaves only."""
    units = (units,) if isinstance(units, Unit) else tuple(units)
    parts = [_view_residual(set_units(values, units, s), v) for s, v in zip(scenes, views)]
    return jnp.concatenate(parts)


def unit_columns(theta, units, scenes, views) -> Float[Array, "N M"]:
    """dr/d(values of `units`) at theta's values, `scenes` being theta's scenes."""
    units = tuple(units)
    values = jnp.concatenate([theta[u.offset:u.offset + u.size] for u in units])
    return jax.jacfwd(_unit_residuals)(values, units, scenes, views)


def jacobian(theta: Float[Array, " P"], problem: Problem, units=None) -> Float[Array, "N P"]:
    """dr/dtheta (forward mode), built unit by unit: each unit's tangents enter the scene at
    its own leaf only, so they flow through the part of the model downstream of it (a
    coefficient's column is a basis image: one multiply; shininess only through the specular
    power) instead of 11 dense tangents through the whole model: about half the time of
    `jax.jacfwd(residuals)`. `units`: indices into `problem.layout.units` (default all); the
    columns come in theta's order of those units."""
    layout = problem.layout
    scenes = [apply(layout, theta, s) for s in problem.scenes]
    chosen = [layout.units[i] for i in (range(len(layout.units)) if units is None else units)]
    # the coefficients' tangents are one multiply each: one pass for all of them; the
    # others one pass per unit (their downstream parts of the model differ)
    linear = tuple(u for u in chosen if u.kind == "object" and u.field in LINEAR_FIELDS)
    groups = ([linear] if linear else []) + [(u,) for u in chosen if u not in linear]
    cols = {g: unit_columns(theta, g, scenes, problem.views) for g in groups}
    pieces = []
    for g, c in cols.items():
        start = 0
        for u in g:
            pieces.append((u.offset, c[:, start:start + u.size]))
            start += u.size
    return jnp.concatenate([c for _, c in sorted(pieces, key=lambda x: x[0])], axis=1)


@jax.custom_jvp
def solver_residuals(theta: Float[Array, " P"], problem: Problem) -> Float[Array, " N"]:
    """`residuals` whose derivative is the explicit `jacobian` times the tangent, for the
    solvers: `jax.linearize` (optimistix) then gets J once per step, and lineax's normal
    equations cost two small matrix products instead of 2P passes through the model. The
    derivative is with respect to theta only: tangents of `problem` are ignored."""
    return residuals(theta, problem)


@solver_residuals.defjvp
def _solver_residuals_jvp(primals, tangents):
    theta, problem = primals
    dtheta = tangents[0]
    return residuals(theta, problem), jacobian(theta, problem) @ dtheta


def cost(theta: Float[Array, " P"], problem: Problem) -> Float[Array, ""]:
    """Sum of squared weighted residuals over every pixel of every view (background included)."""
    r = residuals(theta, problem)
    return jnp.sum(r * r) + sum(v.background for v in problem.views)


def _needs_raster(layout: Layout) -> bool:
    return any(u.kind == "camera" for u in layout.units)


_geometry = eqx.filter_jit(scene_geometry)


@eqx.filter_jit
def pixel_arrays(scene: Scene, fragments: Fragments):
    """Per pixel of the image (first fragment): world point, unit normal, view direction,
    object index and a dict of what textures need ("uv", "colors"; empty without them): one
    compiled call per scene structure, instead of ~20 eager operations (each compiled on
    first use, and dispatched one by one, for every problem)."""
    geometry = scene_geometry(scene)
    face = fragments.face[..., 0]
    bary = fragments.bary[..., 0, :][..., None]
    corners = geometry.faces[face]
    points = jnp.sum(bary * geometry.vertices[corners], -2)
    normals = safe_normalize(jnp.sum(bary * geometry.vertex_normals[corners], -2))
    extras = {}
    if geometry.uv is not None:
        extras["uv"] = jnp.sum(bary * geometry.uv[face], -2)
    if geometry.colors is not None:
        extras["colors"] = jnp.sum(bary * geometry.colors[corners], -2)
    return (points, normals, view_direction(scene.camera, points), geometry.face_object[face],
            extras)


def _gather(take, real, x, fill=0):
    """Rows `take` (N, n) of each problem's pixels of x (N, H, W, ...); `fill` where not `real`."""
    x = x.reshape((x.shape[0], -1) + x.shape[3:])
    got = x[np.arange(x.shape[0])[:, None], take]
    if real.all():  # no padding rows (one problem, or problems of one count)
        return got
    return np.where(real.reshape(real.shape + (1,) * (x.ndim - 2)), got, fill)


def pixel_views(arrays, target, sqrt_w, background, pixels: int | None = None):
    """The "pixels" views of N problems (host arrays, leading axis N): `arrays` are
    `pixel_arrays`' outputs after the first fragment's validity (valid, points, normals,
    view_dirs, object index; each (N, H, W, ...)), `target` and `sqrt_w` (N, H, W, 3),
    `background` (N, 3). Each problem's drawn pixels with weight, in row-major order, then
    `pixels` - count rows of zero weight (default: the largest count). Returns the stacked
    View and the counts."""
    valid, points, normals, view_dirs, obj = (np.asarray(a) for a in arrays[:5])
    extras = {k: np.asarray(a) for k, a in (arrays[5] if len(arrays) > 5 else {}).items()}
    n, dtype = valid.shape[0], points.dtype
    keep = (valid & np.any(sqrt_w > 0, axis=-1)).reshape(n, -1)
    count = keep.sum(axis=1)
    pixels = int(count.max(initial=0)) if pixels is None else pixels
    # each problem's drawn pixels in row-major order (as np.nonzero), then pixel 0 for
    # the rows that `real` marks as padding
    take = np.zeros((n, pixels), np.int64)
    for i in range(n):
        rows = np.flatnonzero(keep[i])[:pixels]
        take[i, :rows.size] = rows
    real = np.arange(pixels)[None, :] < count[:, None]
    bg = (np.asarray(background)[:, None, None, :] - target) * sqrt_w
    bg = np.sum(np.where(~valid[..., None], bg, 0.0) ** 2, axis=(1, 2, 3))
    view = View(target=_gather(take, real, target).astype(dtype),
                sqrt_weight=_gather(take, real, sqrt_w).astype(dtype),
                background=bg.astype(dtype), points=_gather(take, real, points),
                normals=_gather(take, real, normals), view_dirs=_gather(take, real, view_dirs),
                object_index=_gather(take, real, obj), kind="pixels",
                **{k: _gather(take, real, a) for k, a in extras.items()})
    return view, count


def _pixel_view(scene: Scene, fragments: Fragments, target, sqrt_w) -> View:
    """Per-pixel points, normals and view directions of the drawn pixels with weight."""
    arrays = jax.device_get((fragments.valid[..., 0],) + pixel_arrays(scene, fragments))
    view, _ = pixel_views(jax.tree_util.tree_map(lambda a: a[None], arrays),
                          np.asarray(target)[None],
                          np.asarray(sqrt_w)[None], np.asarray(scene.background)[None])
    return jax.tree_util.tree_map(lambda x: x[0], view)


def _sample_view(scene: Scene, fragments: Fragments, target, sqrt_w) -> View:
    """`_pixel_view` for a supersampled scene: per drawn sample of the covered pixels with
    weight, its point, normal, view direction, object and pixel; per such pixel the
    background's share (see View)."""
    n, height, width = scene.raster.supersampling, scene.height, scene.width
    points, normals, view_dirs, obj, extras = jax.device_get(pixel_arrays(scene, fragments))
    valid = np.asarray(fragments.valid[..., 0])                           # (n H, n W)
    count = valid.reshape(height, n, width, n).sum(axis=(1, 3))            # (H, W)
    keep = (count > 0) & np.any(np.asarray(sqrt_w) > 0, axis=-1)
    rows, cols = np.nonzero(keep)
    index = np.full((height, width), -1, np.int64)
    index[rows, cols] = np.arange(rows.size)
    # samples in the order of their pixels (sorted ids for segment_sum)
    sample_pixel = np.repeat(np.repeat(index, n, 0), n, 1)
    drawn = valid & (sample_pixel >= 0)
    order = np.argsort(sample_pixel[drawn], kind="stable")
    pick = lambda a: a[drawn][order]  # noqa: E731
    dtype = points.dtype
    background = np.asarray(scene.background, np.float64)
    share = (1.0 - count[rows, cols] / (n * n))[:, None]
    bg = (background[None, None, :] - np.asarray(target)) * np.asarray(sqrt_w)
    outside = np.asarray(np.sum(np.where((count == 0)[..., None], bg, 0.0) ** 2), dtype)
    return View(target=np.asarray(target[rows, cols], dtype),
                sqrt_weight=np.asarray(sqrt_w[rows, cols], dtype), background=outside,
                points=pick(points), normals=pick(normals), view_dirs=pick(view_dirs),
                object_index=pick(obj), sample_pixel=np.asarray(pick(sample_pixel), np.int32),
                fill=np.asarray(share * background, dtype), kind="samples",
                samples_per_pixel=n * n, **{k: pick(a) for k, a in extras.items()})


_visibility_jit = eqx.filter_jit(lambda scene, points: tuple(
    shadow_visibility(scene, scene_geometry(scene), points)))


def _with_shadows(scene: Scene, view: View, light_free: bool) -> View:
    """A "pixels" or "samples" view with what its shadows need (nothing without shadows)."""
    if scene.shadows is None:
        return view
    if light_free:
        return dataclasses.replace(view, geometry=_geometry(scene))
    return dataclasses.replace(view, visibility=_visibility_jit(scene, jnp.asarray(view.points)))


def build_problem(scenes: Sequence[Scene], targets: Sequence, layout: Layout,
                  sqrt_weights: Sequence, samples: bool = True) -> Problem:
    """Rasterizes each scene once and caches what its residual needs (see the module doc).

    `targets[i]` and `sqrt_weights[i]` are (H, W, 3) arrays for `scenes[i]`, already checked.
    `samples`: a supersampled hard per-pixel Phong scene keeps its drawn samples (kind
    "samples"); False keeps its fragments instead (kind "image", as fit_batch pads them).
    """
    views = []
    dtype = jnp.result_type(float)
    # meshes padded to their size classes: the fragments' face ids index the padded meshes,
    # and problems of one class are one compiled program; shadows: capacities sized before
    # the solver traces the shading (with room for a light to move), and the visibility of
    # fixed lights cached with the fragments
    scenes = [reserve_shadow_capacities(pad_scene(s)) for s in scenes]
    light_free = any(u.kind == "light" and u.field == "position" for u in layout.units)
    for scene, target, sqrt_w in zip(scenes, targets, sqrt_weights):
        target = np.asarray(target, np.float64)
        sqrt_w = np.asarray(sqrt_w, np.float64)
        if _needs_raster(layout):
            # sizes the binning capacities before the solver traces it, with room for the
            # geometry to move on screen as the camera or the vertices change
            reserve_capacities(scene)
            views.append(View(jnp.asarray(target, dtype), jnp.asarray(sqrt_w, dtype),
                              jnp.zeros((), dtype), kind="raster"))
            continue
        fragments = rasterize(scene)
        per_pixel = scene.raster.mode == "hard" and scene.shading == "phong"
        if per_pixel and scene.raster.supersampling == 1:
            views.append(_with_shadows(scene, _pixel_view(scene, fragments, target, sqrt_w),
                                       light_free))
        elif per_pixel and samples:
            views.append(_with_shadows(scene, _sample_view(scene, fragments, target, sqrt_w),
                                       light_free))
        else:
            views.append(View(jnp.asarray(target, dtype), jnp.asarray(sqrt_w, dtype),
                              jnp.zeros((), dtype), geometry=_geometry(scene),
                              fragments=fragments, kind="image"))
    if sum(int(np.prod(v.target.shape)) for v in views) <= layout.size:
        raise DiffphongError(f"the targets have {sum(int(np.prod(v.target.shape)) for v in views)} "
                             f"weighted pixel values on the objects, not more than the "
                             f"{layout.size} free numbers: nothing to fit (is the mask empty, or "
                             "the object outside the image?)")
    return Problem(tuple(scenes), tuple(views), layout)
