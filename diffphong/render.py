"""render(scene): camera -> clip -> raster -> shade -> blend, compiled once per scene structure.

`rasterize` and `shade_fragments` are the two halves, for callers that keep the fragments of
fixed geometry (the fitter): every solver iteration then re-runs only shading and blending.
Capacities of the binning stage are static; the selection pass reports what it needed, and
an overflow is retried with larger capacities (or, under an outer trace where no retry is
possible, raised as an error), so a face is never dropped silently.
"""

from __future__ import annotations

from collections import Counter

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .blend import blend_hard, blend_soft
from .camera import view_to_screen, world_to_view
from .clip import clip_faces, unclipped_faces
from .raster import (MIN_AREA, Capacities, Fragments, RasterStats, capacities_for,
                     default_capacities, rasterize_pieces, triangle_area2)
from .scene import Scene
from .shading import Geometry, scene_geometry, shade

#: how many times each jitted entry point was traced (a trace is a compilation); for tests
TRACE_COUNTS: Counter = Counter()
_CAPACITY_CACHE: dict = {}


def _rasterize_impl(scene: Scene, geometry: Geometry, caps: Capacities) -> tuple[Fragments, RasterStats]:
    cam = scene.camera
    view = world_to_view(cam, geometry.vertices)[geometry.faces]  # (F, 3, 3)
    if caps.clip:
        pieces, crossing = clip_faces(view, cam.near, cam.far), 0
    else:
        pieces, crossing = unclipped_faces(view, cam.near, cam.far)
    screen = view_to_screen(cam, pieces.view)
    area = triangle_area2(screen)
    ok = pieces.valid & (jnp.abs(area) > MIN_AREA)
    if scene.cull_backfaces:
        ok = ok & (area > 0)
    soft = scene.raster.mode == "soft"
    fragments, stats = rasterize_pieces(
        screen, pieces.view[..., 2], pieces.bary if caps.clip else None, pieces.face, ok,
        width=scene.width,
        height=scene.height, k=scene.raster.faces_per_pixel if soft else 1, soft=soft,
        perspective=cam.projection == "perspective", sigma=scene.raster.sigma, caps=caps)
    return fragments, stats._replace(crossing=crossing)


def _shade_impl(scene: Scene, geometry: Geometry, fragments: Fragments) -> Float[Array, "H W 3"]:
    colours = shade(scene, geometry, fragments)
    if scene.raster.mode == "soft":
        return blend_soft(fragments, colours, scene.background, scene.raster.sigma,
                          scene.raster.gamma, scene.camera.near, scene.camera.far)
    return blend_hard(fragments, colours, scene.background)


@eqx.filter_jit
def _render_jit(scene: Scene, caps: Capacities):
    TRACE_COUNTS["render"] += 1
    geometry = scene_geometry(scene)
    fragments, stats = _rasterize_impl(scene, geometry, caps)
    return _shade_impl(scene, geometry, fragments), stats


@eqx.filter_jit
def _rasterize_jit(scene: Scene, caps: Capacities):
    TRACE_COUNTS["rasterize"] += 1
    return _rasterize_impl(scene, scene_geometry(scene), caps)


@eqx.filter_jit
def _shade_jit(scene: Scene, fragments: Fragments):
    TRACE_COUNTS["shade"] += 1
    return _shade_impl(scene, scene_geometry(scene), fragments)


def _canonical_leaf(x):
    """Leaves as strongly typed float arrays, so that `eqx.tree_at(..., jnp.array(50.0))` or a
    Python float for a leaf changes a value, not the compiled function's signature."""
    if isinstance(x, (float, int)) and not isinstance(x, bool):
        return jnp.asarray(x, dtype=jnp.result_type(float))
    if isinstance(x, jax.core.Tracer) or hasattr(x, "dtype"):
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype=x.dtype)  # drops a weak type
    return x


def canonicalize(scene: Scene) -> Scene:
    return jax.tree_util.tree_map(_canonical_leaf, scene)


def _is_traced(scene: Scene) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(scene))


def _capacity_key(scene: Scene):
    return jax.tree_util.tree_structure(scene)


def _run_binned(fn, scene: Scene, capacities: Capacities | None):
    """Runs fn(scene, caps) -> (out, stats), growing capacities until nothing overflows."""
    scene = canonicalize(scene)
    key = _capacity_key(scene)
    k = scene.raster.faces_per_pixel if scene.raster.mode == "soft" else 1
    caps = capacities or _CAPACITY_CACHE.get(key)
    if caps is None:
        clip = _is_traced(scene) or _crosses_near_or_far(scene)
        caps = default_capacities((3 if clip else 1) * scene.num_faces, k, clip)
    if _is_traced(scene):
        out, stats = fn(scene, caps)
        message = ("diffphong: rasterizer capacity exceeded under an outer jit/grad; "
                   "render the scene once outside the transformation (or pass capacities=) "
                   "so that the capacities are sized for it")
        flag = stats.overflow(caps)
        out = jax.tree_util.tree_map(lambda x: eqx.error_if(x, flag, message)
                                     if eqx.is_inexact_array(x) else x, out)
        return out, caps
    while True:
        out, stats = fn(scene, caps)
        if not bool(stats.overflow(caps)):
            _CAPACITY_CACHE[key] = caps
            return out, caps
        caps = capacities_for(stats, caps, k)


def _crosses_near_or_far(scene: Scene) -> bool:
    """Whether any face of the (concrete) scene crosses the near or far plane (NumPy, before
    tracing: a scene that needs no clipping compiles without it)."""
    cam = scene.camera
    eye, target, up = (np.asarray(x, np.float64) for x in (cam.eye, cam.target, cam.up))
    forward = (target - eye) / np.linalg.norm(target - eye)
    near, far = float(cam.near), float(cam.far)
    slack = 1e-5 * max(1.0, abs(far))  # float32 rounding of the traced depths
    for obj in scene.objects:
        depth = (np.asarray(obj.mesh.vertices, np.float64) - eye) @ forward
        d = depth[obj.mesh.faces.array]
        lo, hi = d.min(1), d.max(1)
        outside = (hi < near - slack) | (lo > far + slack)
        inside = (lo >= near + slack) & (hi <= far - slack)
        if np.any(~inside & ~outside):
            return True
    return False


def render(scene: Scene, capacities: Capacities | None = None) -> Float[Array, "H W 3"]:
    """Renders `scene` to a (height, width, 3) linear-RGB image (differentiable)."""
    image, _ = _run_binned(_render_jit, scene, capacities)
    return image


def rasterize(scene: Scene, capacities: Capacities | None = None) -> Fragments:
    """The Fragments of `scene` (see raster.Fragments for which outputs carry gradients)."""
    fragments, _ = _run_binned(_rasterize_jit, scene, capacities)
    return fragments


def shade_fragments(scene: Scene, fragments: Fragments) -> Float[Array, "H W 3"]:
    """Shades and blends precomputed fragments: exact when the geometry and camera are those
    the fragments were rasterized with (materials, lights, k, background may differ)."""
    return _shade_jit(canonicalize(scene), fragments)
