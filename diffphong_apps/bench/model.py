"""Model only what the scene needs, measured: diffuse-only against full Phong, attenuation
off against on, one light against four, and fixed-geometry work with cached fragments
against re-rasterizing every time (forward, and gradient with respect to the material and
light, as a fitter of materials and lights needs)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .common import Table, sphere_scene, time_call


def _material_light_grad(fn):
    """Gradient of sum(fn(scene)) with respect to the first object's material and light 0."""
    def loss(params, scene):
        mat, light = params
        scene = eqx.tree_at(lambda s: (s.objects[0].material, s.lights[0]), scene, (mat, light))
        return jnp.sum(fn(scene))
    grad = eqx.filter_jit(jax.grad(loss, allow_int=True))
    return lambda scene: grad((scene.objects[0].material, scene.lights[0]), scene)


def run(quick: bool) -> list[Table]:
    from diffphong.render import rasterize, render, shade_fragments

    sub, side = (3, 64) if quick else (5, 256)
    repeats = 3 if quick else 7
    table = Table("model", "Model only what the scene needs (hard mode, phong shading)",
                  ["case", "faces", "pixels", "forward ms", "gradient ms (material, light)"])
    cases = [("full: specular, attenuation, 1 light", {}),
             ("diffuse only (specular 0)", {"specular": 0.0}),
             ("attenuation off (k null)", {"attenuation": False}),
             ("4 lights", {"lights": 4})]
    for label, kw in cases:
        scene = sphere_scene(sub, side, side, **kw)
        fwd = time_call(lambda: render(scene), repeats)["median"]
        g = _material_light_grad(render)
        bwd = time_call(lambda: jax.tree_util.tree_leaves(g(scene)), repeats)["median"]
        table.add(label, scene.num_faces, f"{side}x{side}", 1e3 * fwd, 1e3 * bwd)
    scene = sphere_scene(sub, side, side)
    fragments = rasterize(scene)
    cached = lambda s: shade_fragments(s, fragments)
    fwd = time_call(lambda: cached(scene), repeats)["median"]
    g = _material_light_grad(cached)
    bwd = time_call(lambda: jax.tree_util.tree_leaves(g(scene)), repeats)["median"]
    table.add("cached fragments (shade_fragments)", scene.num_faces, f"{side}x{side}",
              1e3 * fwd, 1e3 * bwd)
    ras = time_call(lambda: rasterize(scene), repeats)["median"]
    table.add("rasterize alone", scene.num_faces, f"{side}x{side}", 1e3 * ras, None)
    table.notes.append("the full row re-rasterizes on every call; the cached row shades "
                       "fragments rasterized once (exact while geometry and camera are fixed)")
    return [table]
