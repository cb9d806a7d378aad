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

from . import programs
from .blend import blend_hard, blend_soft
from .camera import view_to_screen, world_to_view
from .clip import clip_faces, unclipped_faces
from .raster import (COVERAGE_LOGIT, MIN_AREA, Capacities, Fragments, RasterStats, capacities_for,
                     default_capacities, rasterize_pieces, tile_for, triangle_area2)
from .scene import Scene
from .shading import Geometry, scene_geometry, shade

#: how many times each jitted entry point was traced (a trace is a compilation); for tests
TRACE_COUNTS: Counter = Counter()
_CAPACITY_CACHE: dict = {}
_RESERVED: dict = {}  # capacities that reserve_capacities set, per structure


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
        width=scene.sample_width,
        height=scene.sample_height, k=scene.raster.faces_per_pixel if soft else 1, soft=soft,
        perspective=cam.projection == "perspective", sigma=scene.raster.sigma, caps=caps)
    return fragments, stats._replace(crossing=crossing)


def _shade_impl(scene: Scene, geometry: Geometry, fragments: Fragments) -> Float[Array, "H W 3"]:
    colours = shade(scene, geometry, fragments)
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


def _render_impl(scene: Scene, caps: Capacities):
    TRACE_COUNTS["render"] += 1
    geometry = scene_geometry(scene)
    fragments, stats = _rasterize_impl(scene, geometry, caps)
    return _shade_impl(scene, geometry, fragments), stats


_render_jit = eqx.filter_jit(_render_impl)


def _render_program(scene: Scene, caps: Capacities):
    # with a persistent cache folder, a program stored by an earlier process (programs.py)
    return programs.run("render", _render_impl, _render_jit, scene, caps)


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


def _capacity_key(scene: Scene):
    return jax.tree_util.tree_structure(scene)


def _run_binned(fn, scene: Scene, capacities: Capacities | None):
    """Runs fn(scene, caps) -> (out, stats), growing capacities until nothing overflows."""
    scene = canonicalize(scene)
    key = _capacity_key(scene)
    k = scene.raster.faces_per_pixel if scene.raster.mode == "soft" else 1
    caps = capacities or _CAPACITY_CACHE.get(key)
    if caps is None and _is_traced(scene):  # nothing to count: a guess (overflow: an error)
        caps = default_capacities(3 * scene.num_faces, k, True,
                                  tile_for(scene.raster.mode == "soft"))
    elif caps is None:
        caps = counted_capacities(scene)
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
        # read on the host: two int32 scalars, and no eager comparison for JAX to compile
        stats = jax.device_get(stats)
        if not bool(stats.overflow(caps)):
            _CAPACITY_CACHE[key] = caps
            return out, caps
        caps = capacities_for(stats, caps, k)


def _host_views(scene: Scene):
    """Per object, its faces' corners in view space (F, 3, 3): x, y and depth along the
    camera's forward axis, in NumPy float64 from a concrete scene (camera.world_to_view on
    the host, for the decisions taken before tracing)."""
    cam = scene.camera
    eye, target, up = (np.asarray(x, np.float64) for x in (cam.eye, cam.target, cam.up))
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, up)
    r = r / np.linalg.norm(r)
    u = np.cross(r, f)
    for obj in scene.objects:
        d = np.asarray(obj.mesh.vertices, np.float64) - eye
        yield np.stack([d @ r, d @ u, d @ f], -1)[obj.mesh.faces.array]


def _crossing_faces(views, near: float, far: float) -> int:
    """How many faces of the views (`_host_views`) cross the near or far plane, or come within
    float32 rounding of the traced depths of crossing one."""
    slack = 1e-5 * max(1.0, abs(far))
    crossing = 0
    for view in views:
        d = view[..., 2]
        lo, hi = d.min(1), d.max(1)
        outside = (hi < near - slack) | (lo > far + slack)
        inside = (lo >= near + slack) & (hi <= far - slack)
        crossing += int(np.sum(~inside & ~outside))
    return crossing


def _crosses_near_or_far(scene: Scene) -> bool:
    """Whether any face of the (concrete) scene crosses the near or far plane (NumPy, before
    tracing: a scene that needs no clipping compiles without it)."""
    return _crossing_faces(_host_views(scene), float(scene.camera.near), float(scene.camera.far)) > 0


def counted_capacities(scene: Scene) -> Capacities:
    """The binning capacities of a concrete scene, counted on the host (`_binning_needs`,
    with `capacities_for`'s headroom; clipping on if a face crosses the near or far plane).
    From the count alone, not floored by a guess: the sort and the prefix sums cost what
    the capacity is (the 256x256 hard frame, 20,480 faces: 16,384 pairs instead of 32,768,
    4-7% faster). The one place, with `_binning_needs`, where a mode's tile is chosen for a
    scene."""
    soft = scene.raster.mode == "soft"
    k = scene.raster.faces_per_pixel if soft else 1
    return capacities_for(_binning_needs(scene), Capacities(1, 1, tile_for(soft), clip=False), k)


def _binning_needs(scene: Scene) -> RasterStats:
    """What the selection pass will need, computed on the host (NumPy, float64) from a
    concrete scene: the (tile, piece) pairs and the busiest tile's count, as
    `raster._bin_pairs` forms them, and the faces that cross the near or far plane. Where a
    face crosses one, the pieces are those that `clip.clip_faces` makes (run here in NumPy),
    as the render will then clip. A first guess that is too small would cost a second
    compilation (the overflow retry: 19 s instead of 9 for a first soft render of a clipped
    floor, 2026-12-17), so the first call of a structure compiles once; rounding differences
    from the traced float32 values are covered by the headroom of `capacities_for` and,
    failing that, by the retry."""
    cam = scene.camera
    soft = scene.raster.mode == "soft"
    width, height, tile = scene.sample_width, scene.sample_height, tile_for(soft)
    ntx, nty = -(-width // tile), -(-height // tile)
    margin_px = (np.sqrt(float(scene.raster.sigma) * COVERAGE_LOGIT) if soft else 0.0) * height / 2
    aspect = width / height
    near, far = float(cam.near), float(cam.far)
    hist = np.zeros((nty + 1, ntx + 1), np.int64)
    pairs = 0
    views = list(_host_views(scene))
    crossing = _crossing_faces(views, near, far)
    for view in views:
        if crossing:  # the render clips every face: its pieces (an inside face is piece 0)
            pieces = clip_faces(view, near, far, xp=np)
            view, inside = pieces.view, pieces.valid
        else:
            depth = view[..., 2]
            inside = (depth.min(1) >= near) & (depth.max(1) <= far)
        depth = view[..., 2]
        if cam.projection == "perspective":
            scale = 1.0 / (np.where(depth > 0, depth, 1.0) * np.tan(np.deg2rad(float(cam.fov_y_deg)) / 2))
        else:
            scale = 2.0 / float(cam.ortho_height)
        sx, sy = view[..., 0] * scale, view[..., 1] * scale
        area = (sx[:, 1] - sx[:, 0]) * (sy[:, 2] - sy[:, 0]) - (sy[:, 1] - sy[:, 0]) * (sx[:, 2] - sx[:, 0])
        ok = inside & (np.abs(area) > MIN_AREA) & ((area > 0) if scene.cull_backfaces else True)
        col = (sx / aspect + 1.0) * width / 2.0 - 0.5
        row = (1.0 - sy) * height / 2.0 - 0.5
        top = float(max(width, height)) + 1
        c0 = np.maximum(np.ceil(np.clip(col.min(1) - margin_px, -1, top)), 0).astype(np.int64)
        r0 = np.maximum(np.ceil(np.clip(row.min(1) - margin_px, -1, top)), 0).astype(np.int64)
        c1 = np.minimum(np.floor(np.clip(col.max(1) + margin_px, -1, top)), width - 1).astype(np.int64)
        r1 = np.minimum(np.floor(np.clip(row.max(1) + margin_px, -1, top)), height - 1).astype(np.int64)
        drawn = ok & (c0 <= c1) & (r0 <= r1)
        tx0, tx1, ty0, ty1 = (x[drawn] // tile for x in (c0, c1, r0, r1))
        pairs += int(np.sum((tx1 - tx0 + 1) * (ty1 - ty0 + 1)))
        for ty, tx, sign in ((ty0, tx0, 1), (ty0, tx1 + 1, -1), (ty1 + 1, tx0, -1),
                             (ty1 + 1, tx1 + 1, 1)):  # rectangles as a 2-D difference array
            np.add.at(hist, (ty, tx), sign)
    per_tile = int(np.cumsum(np.cumsum(hist, 0), 1)[:nty, :ntx].max(initial=0))
    return RasterStats(pairs_needed=pairs, per_tile_needed=per_tile, crossing=crossing)


def reserve_capacities(scene: Scene, factor: float = 2.0) -> Capacities:
    """Sizes the binning capacities of `scene`'s structure (a concrete rasterization) and
    multiplies them by `factor`, for traced renders whose geometry moves (a camera or vertex
    fit): under a transformation they cannot grow, and an overflow stops with an error.
    Returns the capacities now cached for the structure."""
    key = _capacity_key(canonicalize(scene))
    reserved = _RESERVED.get(key)
    if reserved is not None and _CAPACITY_CACHE.get(key) == reserved \
            and not bool(_binning_needs(scene).overflow(reserved)):
        # grown before, and this scene fits (counted on the host): nothing to rasterize, so
        # nothing to compile (a concrete rasterization with the grown capacities would be a
        # new program; a coarse-to-fine fit calls this once per stage)
        return reserved
    caps = _run_binned(_rasterize_jit, scene, None)[1]
    if reserved == caps:  # grown before, and this scene fits: not grown again
        return caps
    grown = lambda n: 1 << max(0, int(n * factor - 1).bit_length())
    caps = caps._replace(pairs=max(caps.pairs, grown(caps.pairs)),
                         per_tile=max(caps.per_tile, grown(caps.per_tile)))
    _CAPACITY_CACHE[key] = _RESERVED[key] = caps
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
    return _shade_jit(canonicalize(scene), fragments)
