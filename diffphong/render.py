"""render(scene): camera -> clip -> raster -> shade -> blend, compiled once per scene structure.

`rasterize` and `shade_fragments` are the two halves, for callers that keep the fragments of
fixed geometry (the fitter): every solver iteration then re-runs only shading and blending.
Capacities of the binning stage are static; the selection pass reports what it needed, and
an overflow is retried with larger capacities (or, under an outer trace where no retry is
possible, raised as an error), so a face is never dropped silently.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import programs, shadows
from .binning import binning_needs, counted_capacities
from .blend import blend_hard, blend_soft
from .caches import CAPACITIES, CONVEX_KEYS, RESERVED, TRACE_COUNTS
from .camera import view_to_screen, world_to_view
from .clip import clip_faces, unclipped_faces
from .raster import (MIN_AREA, Capacities, Fragments, RasterStats, capacities_for,
                     default_capacities, rasterize_pieces, tile_for, triangle_area2)
from .scene import Scene
from .shading import Geometry, scene_geometry, shade, shade_with_needs
from .sizes import pad_scene

__all__ = ["canonicalize", "capacity_key", "grow_until_fits", "rasterize", "rasterize_geometry",
           "render", "render_with_capacities", "reserve_capacities", "reserve_shadow_capacities",
           "shade_and_blend", "shade_fragments", "shadow_visibility"]


def rasterize_geometry(scene: Scene, geometry: Geometry,
                       caps: Capacities) -> tuple[Fragments, RasterStats]:
    """Steps 2-6 as a traceable function: the `Fragments` of `geometry` (world frame,
    `shading.scene_geometry`) seen by `scene`'s camera with the static capacities `caps`,
    and what the binning stage needed (`RasterStats`: compare with `caps` for an overflow).
    For callers that compose their own jitted or vmapped programs; `rasterize` is the
    checked, cached entry point."""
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
        width=scene.sample_width,
        height=scene.sample_height, k=scene.raster.faces_per_pixel if soft else 1, soft=soft,
        perspective=cam.projection == "perspective", sigma=scene.raster.sigma, caps=caps)
    return fragments, stats._replace(crossing=crossing)


def shade_and_blend(scene: Scene, geometry: Geometry,
                    fragments: Fragments) -> Float[Array, "H W 3"]:
    """Steps 7-8 as a traceable function: `fragments` shaded with `scene`'s materials and
    lights and blended (hard or soft, by `scene.raster.mode`) into an (H, W, 3) image."""
    return _blend(scene, fragments, shade(scene, geometry, fragments))


def _blend(scene: Scene, fragments: Fragments, colours: Array) -> Float[Array, "H W 3"]:
    if scene.raster.mode == "soft":
        samples = blend_soft(fragments, colours, scene.background, scene.raster.sigma,
                             scene.raster.gamma, scene.camera.near, scene.camera.far)
    else:
        samples = blend_hard(fragments, colours, scene.background)
    return box_average(samples, scene.raster.supersampling)


def box_average(samples: Float[Array, "nH nW 3"], n: int) -> Float[Array, "H W 3"]:
    """The mean of each n x n block of samples: the pixels of a supersampled render (the
    fragments are rasterized at n*width x n*height, so sample (n i + a, n j + b) lies at the
    page's position (a, b) of pixel (i, j)). n = 1 returns the samples themselves."""
    if n == 1:
        return samples
    height, width = samples.shape[0] // n, samples.shape[1] // n
    return jnp.mean(samples.reshape(height, n, width, n, samples.shape[-1]), axis=(1, 3))


def render_with_capacities(scene: Scene, caps: Capacities):
    """The whole render as a traceable function with static capacities `caps`: the image and
    what the binning stage needed (`RasterStats`). `render` is its checked, cached entry
    point; this is for programs of one's own (the bench's compile profile)."""
    TRACE_COUNTS["render"] += 1
    geometry = scene_geometry(scene)
    fragments, stats = rasterize_geometry(scene, geometry, caps)
    if scene.shadows is not None:  # the shadow binning's needs join the rasterizer's
        scene = shadows.with_capacities(scene, caps)
        colours, (pairs, wide, slots, near) = shade_with_needs(scene, geometry, fragments)
        stats = stats._replace(shadow_pairs_needed=pairs, shadow_wide_needed=wide,
                               shadow_slots_needed=slots, shadow_near_needed=near)
        return _blend(scene, fragments, colours), stats
    return shade_and_blend(scene, geometry, fragments), stats


_render_jit = eqx.filter_jit(render_with_capacities)


def _render_program(scene: Scene, caps: Capacities):
    # with a persistent cache folder, a program stored by an earlier process (programs.py)
    return programs.run("render", render_with_capacities, _render_jit, scene, caps)


@eqx.filter_jit
def _rasterize_jit(scene: Scene, caps: Capacities):
    TRACE_COUNTS["rasterize"] += 1
    return rasterize_geometry(scene, scene_geometry(scene), caps)


@eqx.filter_jit
def _shade_jit(scene: Scene, fragments: Fragments):
    TRACE_COUNTS["shade"] += 1
    return shade_and_blend(scene, scene_geometry(scene), fragments)


def _canonical_leaf(x):
    """Leaves as strongly typed float arrays, so that `eqx.tree_at(..., jnp.array(50.0))` or a
    Python float for a leaf changes a value, not the compiled function's signature."""
    if isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) and not x.weak_type:
        return x  # already canonical (the common case: skip the conversions, ~1 ms a frame)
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


def capacity_key(scene: Scene):
    """The key of `caches.CAPACITIES` for a scene: the pytree structure and the leaf shapes
    of the scene padded to its size classes (`sizes.pad_scene`), so meshes of one class
    share their capacities as they share their program. Which meshes are convex
    (`Shadows.convex`, unknown where the vertices are traced) is left out: the shadow
    binning bins the same pairs either way."""
    scene = pad_scene(scene)
    leaves, treedef = jax.tree_util.tree_flatten(scene)
    key = treedef, tuple(np.shape(x) for x in leaves)
    if scene.shadows is not None and scene.shadows.convex:
        # the key without the mark, kept (rebuilding the scene costs 8 times the key)
        if key not in CONVEX_KEYS:
            CONVEX_KEYS[key] = capacity_key(shadows.with_closed(scene, scene.shadows.closed, 0))
        key = CONVEX_KEYS[key]
    return key


def grow_until_fits(call, caps: Capacities, k: int, key=None, settle=None):
    """`call(caps) -> (out, stats)` with concrete stats (for a batch, the largest need of
    each field), called with capacities grown (`raster.capacities_for`) until nothing
    overflows; returns (out, caps). The capacities that fit (`settle(caps, stats)` where
    given) are kept under `key` in `caches.CAPACITIES`. The one grow loop of render,
    rasterize and `fitting.fit_batch`."""
    while True:
        out, stats = call(caps)
        # read on the host: small integers, and no eager comparison for JAX to compile
        stats = RasterStats(*(int(np.max(np.asarray(x))) for x in jax.device_get(stats)))
        if not bool(stats.overflow(caps)):
            if settle is not None:
                caps = settle(caps, stats)
            if key is not None:
                CAPACITIES[key] = caps
            return out, caps
        caps = capacities_for(stats, caps, k)


def _run_binned(fn, scene: Scene, capacities: Capacities | None):
    """Runs fn(scene, caps) -> (out, stats) on `scene` padded to its size classes, growing
    capacities until nothing overflows."""
    scene = shadows.with_closed(canonicalize(pad_scene(scene)))
    key = capacity_key(scene)
    k = scene.raster.faces_per_pixel if scene.raster.mode == "soft" else 1
    unseen = key not in CAPACITIES  # the structure's first render here
    known = capacities is not None or not unseen
    caps = capacities or CAPACITIES.get(key)
    if caps is None and _is_traced(scene):  # nothing to count: a guess (overflow: an error)
        caps = default_capacities(3 * scene.num_faces, k, True,
                                  tile_for(scene.raster.mode == "soft"))
    elif caps is None:
        needs = binning_needs(scene)
        caps = counted_capacities(scene, needs=needs)
        if fn is _render_program:  # a stored program of the class that fits: no compile
            stored = [c for c in programs.stored_capacities("render", scene)
                      if not bool(needs.overflow(c)) and c.tile == caps.tile]
            caps = min(stored, key=lambda c: (c.pairs, c.per_tile, c.clip, c.shadow_slots),
                       default=caps)
    if scene.shadows is not None and not caps.shadow_pairs:
        caps = shadows.first_capacities(scene, caps)
        if scene.raster.mode == "soft":  # a guess from the frame's size
            caps = caps._replace(shadow_slots=shadows.first_slots(scene))
    settle = None
    if scene.shadows is not None and scene.raster.mode == "soft" and not known:
        # the first render of the structure here (a guess, or a stored program's): the
        # soft pairs it keeps are those its need calls for, where at most 3/4 of these
        settle = lambda c, stats: shadows.settled_slots(  # noqa: E731
            c, stats.shadow_slots_needed)
    if _is_traced(scene):
        out, stats = fn(scene, caps)
        over = stats.overflows(caps)  # the first field exceeded names the error
        messages = [f"diffphong: rasterizer capacity exceeded under an outer jit/grad "
                    f"(Capacities.{name}={getattr(caps, name)}); render the scene once "
                    "outside the transformation (or pass capacities= with more) so that the "
                    "capacities are sized for it" for name in over]
        flags = jnp.stack([jnp.asarray(f) for f in over.values()])
        first = jnp.argmax(flags)
        out = jax.tree_util.tree_map(
            lambda x: eqx.branched_error_if(x, jnp.any(flags), first, messages)
            if eqx.is_inexact_array(x) else x, out)
        return out, caps
    out, caps = grow_until_fits(lambda c: fn(scene, c), caps, k, key, settle)
    if scene.shadows is not None and scene.shadows.closed and unseen:
        # a trace of the structure whose faces are traced cannot tell a closed mesh: its
        # key is that of closed 0, with the capacities of every triangle binned (set at the
        # structure's first render here)
        plain = shadows.with_closed(scene, 0)
        plain_key = capacity_key(plain)
        if plain_key not in CAPACITIES:
            CAPACITIES[plain_key] = shadows.first_capacities(
                plain, caps._replace(shadow_pairs=0, shadow_wide=0, shadow_slots=0,
                                     shadow_near=0))
    return out, caps


def reserve_capacities(scene: Scene, factor: float = 2.0) -> Capacities:
    """Sizes the binning capacities of `scene`'s structure (a concrete rasterization) and
    multiplies them by `factor`, for traced renders whose geometry moves (a camera or vertex
    fit): under a transformation they cannot grow, and an overflow stops with an error.
    Returns the capacities now cached for the structure."""
    scene = shadows.with_closed(canonicalize(pad_scene(scene)))
    key = capacity_key(scene)
    reserved = RESERVED.get(key)
    if reserved is not None and CAPACITIES.get(key) == reserved \
            and not bool(binning_needs(scene).overflow(reserved)):
        # grown before, and this scene fits (counted on the host): nothing to rasterize, so
        # nothing to compile (a concrete rasterization with the grown capacities would be a
        # new program; a coarse-to-fine fit calls this once per stage)
        return reserved
    caps = _run_binned(_rasterize_jit, scene, None)[1]
    if reserved == caps:  # grown before, and this scene fits: not grown again
        return caps
    grown = lambda n: 1 << max(0, int(n * factor - 1).bit_length())
    caps = caps._replace(pairs=max(caps.pairs, grown(caps.pairs)),
                         per_tile=max(caps.per_tile, grown(caps.per_tile)),
                         shadow_pairs=grown(caps.shadow_pairs) if caps.shadow_pairs else 0,
                         shadow_wide=grown(caps.shadow_wide) if caps.shadow_wide else 0,
                         shadow_near=grown(caps.shadow_near) if caps.shadow_near else 0)
    CAPACITIES[key] = RESERVED[key] = caps
    return caps


def render(scene: Scene, capacities: Capacities | None = None) -> Float[Array, "H W 3"]:
    """Renders `scene` to a (height, width, 3) linear-RGB image (differentiable)."""
    image, _ = _run_binned(_render_program, scene, capacities)
    return image


def rasterize(scene: Scene, capacities: Capacities | None = None) -> Fragments:
    """The Fragments of `scene` (see raster.Fragments for which outputs carry gradients)."""
    fragments, _ = _run_binned(_rasterize_jit, scene, capacities)
    return fragments


def shade_fragments(scene: Scene, fragments: Fragments) -> Float[Array, "H W 3"]:
    """Shades and blends precomputed fragments: exact when the geometry and camera are those
    the fragments were rasterized with (materials, lights, k, background may differ)."""
    return _shade_jit(shadows.with_closed(canonicalize(pad_scene(scene))), fragments)


def reserve_shadow_capacities(scene: Scene, factor: float = 2.0) -> Scene:
    """`scene` with the static capacities of its shadow binning set from a concrete render of
    it, each multiplied by `factor`: for shading traced with lights or geometry that move (a
    fit), where capacities cannot grow and an overflow stops with an error. A scene without
    shadows is returned as it is."""
    if scene.shadows is None:
        return scene
    scene = shadows.with_closed(scene)
    _, caps = _run_binned(_render_program, shadows.with_capacities(
        scene, Capacities(1, 1)), None)
    grown = lambda n: 1 << max(0, int(n * factor - 1).bit_length())
    return shadows.with_capacities(scene, caps._replace(
        shadow_pairs=grown(caps.shadow_pairs), shadow_wide=grown(caps.shadow_wide),
        shadow_slots=grown(caps.shadow_slots),
        shadow_near=grown(caps.shadow_near) if caps.shadow_near else 0))


def shadow_visibility(scene: Scene, geometry: Geometry, points: Array,
                      valid: Array | None = None) -> list[Array]:
    """Per light of `scene` (with shadows), the visibility (..., 1) of world-space `points`
    among the triangles of `geometry` (`scene_geometry`): 0 or 1 in hard mode (no gradient),
    the soft visibility in soft mode (SCENE_FORMAT.md). Traceable; an overflow of the shadow
    capacities (`reserve_shadow_capacities`) stops with an error."""
    valid = jnp.ones(points.shape[:-1], bool) if valid is None else valid
    out, needs = shadows.visibilities(scene, geometry, points, valid)
    flag = shadows.overflowed(needs, scene, geometry.faces.shape[0])
    return [eqx.error_if(v, flag, shadows.OVERFLOW_MESSAGE) for v in out]
