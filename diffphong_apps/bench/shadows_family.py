"""What shadows cost (issue 19's targets): the 256x256 frame of the 20,480-face sphere on a
ground plane (two triangles) under one light, hard with and without shadows (target: at most
1.5x; and with the sphere dented, not convex, whose points then test its own triangles), and
soft forward+backward with and without them (target: at most 2x; measured at 64x64 and 1,280
faces, and in the full run at the hard row's size, see `run`). Measured side by side
(`time_interleaved`), compilation excluded."""

from __future__ import annotations

import dataclasses

from .common import Table, sphere_scene, time_interleaved


def shadow_scenes(subdivisions: int, side: int, mode: str, dented: bool = False):
    """The peers' sphere (catalogue.peer_sphere) with a 16 x 16 ground square under it, and
    the same scene with shadows (bias 1e-4 of the bounding box's diagonal, width 1e-4).
    `dented`: the sphere's first vertex moved in to 0.99 of the radius, below its
    neighbours' plane, so that the ball is not convex (its points test its own triangles:
    `closed_meshes.is_convex`), for what a mesh that is not convex costs."""
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    from diffphong import Material, Mesh, SceneObject, Shadows

    base = sphere_scene(subdivisions, side, side, mode=mode, k=8)
    if dented:
        vertices = base.objects[0].mesh.vertices
        base = eqx.tree_at(lambda s: s.objects[0].mesh.vertices, base,
                           vertices.at[0].multiply(0.99))
    dt = base.background.dtype
    ground = SceneObject(
        mesh=Mesh(vertices=jnp.asarray([[-8, -1, -8], [8, -1, -8], [8, -1, 8], [-8, -1, 8]], dt),
                  normals=None, faces=np.array([[0, 2, 1], [0, 3, 2]], np.int32)),
        material=Material(ambient=jnp.full(3, 0.1, dt), diffuse=jnp.full(3, 0.6, dt),
                          specular=jnp.zeros(3, dt), shininess=jnp.asarray(1.0, dt)))
    plain = dataclasses.replace(base, objects=base.objects + (ground,))
    diagonal = float(np.linalg.norm([16.0, 2.0, 16.0]))
    shadows = Shadows(bias=jnp.asarray(1e-4 * diagonal, dt), width=jnp.asarray(1e-4, dt))
    return plain, dataclasses.replace(plain, shadows=shadows)


def run(quick: bool) -> list[Table]:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import diffphong

    # soft at 64x64 and 1,280 faces, and (full run only, two rounds) at the size,
    # where one soft forward+backward with shadows takes about a minute
    rows = [("hard", 1.5, (3, 64) if quick else (5, 256), 3 if quick else 7),
            ("hard, dented ball (not convex)", 1.5, (3, 64) if quick else (5, 256),
             3 if quick else 7),
            ("soft", 2.0, (3, 64), 3 if quick else 7)]
    if not quick:
        rows.append(("soft", 2.0, (5, 256), 2))
    table = Table("shadows", "Shadows: the frame with and without them",
                  ["mode", "measured", "faces", "size", "without (ms)", "with (ms)", "ratio",
                   "target"])
    for row, target, (subdivisions, side), repeats in rows:
        mode = row.split(",")[0]
        plain, shadowed = shadow_scenes(subdivisions, side, mode, dented="dented" in row)
        for scene in (plain, shadowed):  # sizes the capacities for the traced gradient
            jax.block_until_ready(diffphong.render(scene))
        if mode == "hard":
            calls = {name: (lambda s=s: diffphong.render(s))
                     for name, s in (("without", plain), ("with", shadowed))}
            what = "render"
        else:
            grad = eqx.filter_jit(jax.grad(lambda s: jnp.sum(diffphong.render(s) ** 2),
                                           allow_int=True))
            calls = {name: (lambda s=s: jax.tree_util.tree_leaves(grad(s)))
                     for name, s in (("without", plain), ("with", shadowed))}
            what = "forward+backward (jax.grad of a sum of squares)"
        times = time_interleaved(calls, repeats=repeats)
        without, with_ = (1e3 * times[n]["median"] for n in ("without", "with"))
        table.add(row, what, plain.num_faces, f"{side}x{side}", without, with_,
                  with_ / without, target)
    table.notes.append("medians of interleaved rounds after a warm-up call (compilation "
                       "excluded); one light at (2, 2, 3), the unit icosphere on a ground "
                       "square at y = -1")
    return [table]
