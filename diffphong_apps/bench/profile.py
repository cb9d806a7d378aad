"""Where a frame's time goes, stage by stage (each stage jitted on its own, its inputs
precomputed): geometry and culling, the selection pass, the differentiable fragment
recompute, shading and blending, and the backward passes of the last two. And where the
render's cold compile goes, phase by phase and kernel by kernel (bench/compile_profile.py)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .common import Table, sphere_scene, time_call


def _stages(scene, repeats):
    from diffphong import (caches, canonicalize, capacity_key, raster, rasterize,
                           rasterize_geometry, scene_geometry, shade_and_blend)

    fragments = rasterize(scene)
    caps = caches.CAPACITIES[capacity_key(canonicalize(scene))]
    soft = scene.raster.mode == "soft"
    k = scene.raster.faces_per_pixel if soft else 1
    w, h = scene.width, scene.height

    @jax.jit
    def geometry(s):
        from diffphong.camera import view_to_screen, world_to_view
        from diffphong.clip import clip_faces, unclipped_faces
        g = scene_geometry(s)
        view = world_to_view(s.camera, g.vertices)[g.faces]
        pieces = (clip_faces(view, s.camera.near, s.camera.far) if caps.clip
                  else unclipped_faces(view, s.camera.near, s.camera.far)[0])
        screen = view_to_screen(s.camera, pieces.view)
        area = raster.triangle_area2(screen)
        return screen, pieces.view[..., 2], pieces.valid & (area > raster.MIN_AREA)

    screen, depth, ok = geometry(scene)
    thr2 = scene.raster.sigma * raster.COVERAGE_LOGIT if soft else jnp.zeros((), screen.dtype)
    select = jax.jit(lambda sc, d, o, t: raster.select_candidates(sc, d, o, w, h, jnp.sqrt(t), t, k, soft,
                                                        True, caps))
    full = eqx.filter_jit(lambda s: rasterize_geometry(s, scene_geometry(s), caps))
    shade = eqx.filter_jit(lambda s, f: shade_and_blend(s, scene_geometry(s), f))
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
    # --quick: the hard render's compile only (the soft one is as long again)
    return [table, compile_table(sub, side, ("hard",) if quick else ("hard", "soft"))]


def compile_table(sub: int, side: int, modes=("hard", "soft"), top: int = 12) -> Table:
    """A render's cold compile, by phase and by the source function of each kernel."""
    from diffphong import canonicalize, counted_capacities, render_with_capacities
    from .compile_profile import profile_compile

    table = Table("compile_profile", "Where a render's cold compile goes (XLA's trace of it)",
                  ["mode", "faces", "pixels", "part", "kernels", "seconds"])
    for mode in modes:
        scene = canonicalize(sphere_scene(sub, side, side, mode=mode, k=8))
        caps = counted_capacities(scene)  # what render() compiles with
        lowered = jax.jit(lambda s, caps=caps: render_with_capacities(s, caps)).lower(scene)
        prof = profile_compile(lowered)
        row = lambda part, kernels, seconds: table.add(mode, scene.num_faces, f"{side}x{side}",
                                                       part, kernels, seconds)
        row("compile, wall", prof["kernels"], prof["wall_s"])
        row("compile, CPU (all threads)", None, prof["cpu_s"])
        if not prof["traced"]:
            row("XLA's trace: no events from this jaxlib", None, None)
            continue
        if not prof["kernels_traced"]:
            row("no kernel compiled: the compile was served from a cache", None, None)
            continue
        for name, seconds in prof["phases"].items():
            row(name, prof["kernels_traced"] if "emission" in name else None, seconds)
        ranked = sorted(prof["by_source"].items(), key=lambda kv: -kv[1][1])
        for source, (kernels, seconds) in ranked[:top]:
            row(f"emission of kernels from {source}", kernels, seconds)
        rest = ranked[top:]
        if rest:
            row(f"emission of kernels from {len(rest)} other functions",
                sum(k for _, (k, _) in rest), sum(t for _, (_, t) in rest))
    table.notes.append("the render's program compiled once more with JAX's persistent cache "
                       "off, under jax.profiler; phases and per-kernel times are XLA's own trace "
                       "events (FusionCompiler::Compile per kernel, JitCompiler::Compile for "
                       "LLVM's machine code), summed over threads where the emission says so")
    table.notes.append("a kernel's source is the innermost diffphong function that most of its "
                       "operations were traced in (the HLO's StackFrames); '?' marks kernels "
                       "with no location, which XLA's own rewrites make (a cumulative sum "
                       "becomes a tree of reduce-windows)")
    return table
