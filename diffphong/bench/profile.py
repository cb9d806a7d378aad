"""Where a frame's time goes, stage by stage (each stage jitted on its own, its inputs
precomputed): geometry and culling, the selection pass, the differentiable fragment
recompute, shading and blending, and the backward passes of the last two."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .common import Table, sphere_scene, time_call


def _stages(scene, repeats):
    from .. import raster
    from ..render import _CAPACITY_CACHE, _capacity_key, _rasterize_impl, _shade_impl, rasterize
    from ..shading import scene_geometry

    fragments = rasterize(scene)
    caps = _CAPACITY_CACHE[_capacity_key(scene)]
    soft = scene.raster.mode == "soft"
    k = scene.raster.faces_per_pixel if soft else 1
    w, h = scene.width, scene.height

    @jax.jit
    def geometry(s):
        from ..camera import view_to_screen, world_to_view
        from ..clip import clip_faces, unclipped_faces
        g = scene_geometry(s)
        view = world_to_view(s.camera, g.vertices)[g.faces]
        pieces = (clip_faces(view, s.camera.near, s.camera.far) if caps.clip
                  else unclipped_faces(view, s.camera.near, s.camera.far)[0])
        screen = view_to_screen(s.camera, pieces.view)
        area = raster.triangle_area2(screen)
        return screen, pieces.view[..., 2], pieces.valid & (area > raster.MIN_AREA)

    screen, depth, ok = geometry(scene)
    thr2 = scene.raster.sigma * raster.COVERAGE_LOGIT if soft else jnp.zeros((), screen.dtype)
    select = jax.jit(lambda sc, d, o, t: raster._select(sc, d, o, w, h, jnp.sqrt(t), t, k, soft,
                                                        True, caps))
    full = eqx.filter_jit(lambda s: _rasterize_impl(s, scene_geometry(s), caps))
    shade = eqx.filter_jit(lambda s, f: _shade_impl(s, scene_geometry(s), f))
    t = lambda fn: 1e3 * time_call(fn, repeats)["median"]
    out = {"geometry, clip, cull": t(lambda: geometry(scene)),
           "selection pass": t(lambda: select(screen, depth, ok, thr2)),
           "rasterize (geometry + selection + fragments)": t(lambda: full(scene)),
           "shade + blend": t(lambda: shade(scene, fragments))}
    gr = eqx.filter_jit(eqx.filter_grad(
        lambda s: sum(jnp.sum(x) for x in (lambda f: (f.bary, f.depth, f.dist2))(full(s)[0]))))
    out["backward of rasterize (to vertices, camera)"] = t(
        lambda: jax.tree_util.tree_leaves(gr(scene)))
    gs = eqx.filter_jit(eqx.filter_grad(lambda s, f: jnp.sum(shade(s, f))))
    out["backward of shade + blend (fixed fragments)"] = t(
        lambda: jax.tree_util.tree_leaves(gs(scene, fragments)))
    return out, caps


def run(quick: bool) -> list[Table]:
    sub, side = (3, 64) if quick else (5, 256)
    repeats = 3 if quick else 7
    table = Table("profile", "Where the time goes, stage by stage (phong shading)",
                  ["mode", "faces", "pixels", "stage", "ms", "capacities"])
    for mode in ("hard", "soft"):
        scene = sphere_scene(sub, side, side, mode=mode, k=8)
        stages, caps = _stages(scene, repeats)
        for name, ms in stages.items():
            table.add(mode, scene.num_faces, f"{side}x{side}", name, ms,
                      f"pairs {caps.pairs}, per tile {caps.per_tile}, tile {caps.tile}, "
                      f"clip {caps.clip}")
    table.notes.append("each stage is its own compiled function, so the sum differs a little "
                       "from a whole frame (fusion across stages, one dispatch)")
    return [table]
