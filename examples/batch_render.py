"""Render a batch of scenes with jax.vmap: one light moving around a sphere, many materials.

`jax.vmap` over a function of array leaves renders every variant in one compiled call. The
rasterizer's capacities are static: they are sized by one ordinary render of the scene
first (under vmap there is no concrete scene to size them from). Since the geometry is the
same for every variant here, the batch can also rasterize once and vmap only the shading
(diffphong.rasterize + diffphong.shade_fragments). Both are compared with a Python loop.

    python examples/batch_render.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402


def timed(fn, *args):
    """(result, seconds) of fn(*args), after a first call that compiles."""
    import jax

    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "batch_render")
    _common.setup_path()
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import diffphong
    from data_synth import icosphere, write_scene

    size, detail, count = (40, 2, 8) if args.quick else (128, 4, 16)
    scene = {
        "image": {"width": size, "height": size},
        "camera": {"eye": [0.0, 0.5, 3.2], "target": [0.0, 0.0, 0.0], "fov_y_deg": 40.0},
        "ambient_light": 0.15,
        "lights": [{"position": [2.0, 2.0, 3.0], "intensity": 4.0}],
        "attenuation_k": 1.0,
        "objects": [{"mesh": "sphere.obj", "material": {
            "ambient": 0.2, "diffuse": [0.7, 0.5, 0.3], "specular": 0.5, "shininess": 30.0}}],
    }
    base = diffphong.load_scene(write_scene(args.out, scene, {"sphere.obj": icosphere(detail)}))
    diffphong.render(base)  # sizes (and caches) the rasterizer's capacities for this scene

    angle = jnp.linspace(0.0, 2 * jnp.pi, count, endpoint=False)
    dtype = base.lights[0].position.dtype
    positions = jnp.stack([3.0 * jnp.sin(angle), jnp.full_like(angle, 1.5),
                           3.0 * jnp.cos(angle)], 1).astype(dtype)
    with_light = lambda p: eqx.tree_at(lambda s: s.lights[0].position, base, p)  # noqa: E731
    batch_render = jax.jit(jax.vmap(lambda p: diffphong.render(with_light(p))))
    batched, t_batch = timed(batch_render, positions)

    def loop(ps):
        return jnp.stack([diffphong.render(with_light(p)) for p in ps])
    looped, t_loop = timed(loop, positions)

    fragments = diffphong.rasterize(base)  # the geometry is shared: rasterize once
    shininess = jnp.geomspace(2.0, 200.0, count).astype(dtype)
    with_shininess = lambda s: eqx.tree_at(lambda x: x.objects[0].material.shininess, base, s)  # noqa: E731
    batch_shade = jax.jit(jax.vmap(lambda s: diffphong.shade_fragments(with_shininess(s),
                                                                       fragments)))
    shaded, t_shade = timed(batch_shade, shininess)
    reference = jnp.stack([diffphong.render(with_shininess(s)) for s in shininess])

    diff_light = float(jnp.max(jnp.abs(batched - looped)))
    diff_shade = float(jnp.max(jnp.abs(shaded - reference)))
    print(f"{count} light positions, {size}x{size}, {base.num_faces} faces:")
    print(f"  vmap(render): {t_batch * 1e3:.1f} ms for the batch, a Python loop of render: "
          f"{t_loop * 1e3:.1f} ms; max |difference| {diff_light:.1e}")
    print(f"{count} shininess values from 2 to 200, rasterized once:")
    print(f"  vmap(shade_fragments): {t_shade * 1e3:.1f} ms for the batch; "
          f"max |difference| from render {diff_shade:.1e}")

    figure = os.path.join(args.out, "batch_render.png")
    _common.image_row(list(np.asarray(batched)), [f"light {i}" for i in range(count)], figure,
                      scale=1.3)
    figure2 = os.path.join(args.out, "batch_shininess.png")
    _common.image_row(list(np.asarray(shaded)), [f"s = {float(s):.3g}" for s in shininess],
                      figure2, scale=1.3)
    print(f"wrote {figure} and {figure2}")
    checks = _common.Checks()
    checks.below("max |vmap(render) - loop of render|", diff_light, 1e-4)
    checks.below("max |vmap(shade_fragments) - render|", diff_shade, 1e-4)
    ok = checks.report()
    return {"difference_light": diff_light, "difference_shade": diff_shade,
            "seconds": {"vmap": t_batch, "loop": t_loop, "shade": t_shade},
            "checks": checks.items, "ok": ok, "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
