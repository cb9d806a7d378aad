"""Size classes: meshes of one class share one compiled program.

A mesh's face indices are array leaves of the Scene, so what a compiled program depends on is
the shape of its arrays, not their contents. Before a scene reaches a compiled program
(`render`, `rasterize`, the fitter) every mesh is padded to its class: its vertex and face
counts rounded up to the next of `STEPS_PER_OCTAVE` = 8 steps per power of two (1024, 1152,
1280, ..., 1920, 2048, 2304, ...; at least `MIN_VERTICES` and `MIN_FACES`), so a mesh is
padded by less than 12.5%. Two scenes whose meshes fall in the same classes, with the same
image size, modes, number of objects and lights, are then the same program, within a process
and through the persistent cache.

Why not powers of two: the work of a frame that follows its faces and vertices (transforms,
areas, boxes, the binning prefix sums, the vertex normals) is about a third of the 256x256
hard frame of 20,480 faces on the 2-core machine of BENCHMARKS.md, so padding a mesh just
above a power of two to the next one (almost twice the faces) cost 1.3-1.9x the unpadded
frame (measured side by side, `diffphong bench --only sizes`). Eighth-octave classes keep
that under the 10% that sharing a program is allowed to cost.

The padding is never drawn, never shaded and never in a gradient:
- a padded face has all three indices 0: zero area, so the rasterizer drops it before
  binning (`raster.MIN_AREA`), and its normal, a cross product of two zero vectors, adds
  exactly zero (with a zero derivative) to the computed vertex normals;
- padded vertices repeat the last vertex and no face uses them; padded file normals are zero.
`pad_scene` is differentiable (`jnp.pad`): the gradient of a padded scene's image comes back
to the user's unpadded arrays. `stack_scenes` pads scenes of different meshes to a common
class and stacks them into one batched Scene for `jax.vmap`.
"""

from __future__ import annotations

import weakref
from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .caches import PADDED, PADDED_MAX
from .errors import DiffphongError
from .scene import Mesh, Scene

__all__ = ["MIN_FACES", "MIN_VERTICES", "STEPS_PER_OCTAVE", "mesh_classes", "pad_mesh",
           "pad_scene", "size_class", "stack_scenes"]

#: the smallest face class: a mesh of fewer faces is padded to this many
MIN_FACES = 64
#: the smallest vertex class
MIN_VERTICES = 64
#: classes per power of two: a count is rounded up to a multiple of 2^(b - 4) for a count of
#: b bits (8 steps from 2^(b-1) to 2^b), so the padding is less than 1/8 of the mesh
STEPS_PER_OCTAVE = 8


def size_class(n: int, smallest: int) -> int:
    """The class of a count: max(n, smallest) rounded up to the next of STEPS_PER_OCTAVE
    equal steps between consecutive powers of two."""
    m = int(max(n, smallest, 1))
    step = 1 << max(0, m.bit_length() - STEPS_PER_OCTAVE.bit_length())
    return -(-m // step) * step


def mesh_classes(scene: Scene) -> tuple[tuple[int, int], ...]:
    """(vertex class, face class) of each object of `scene`."""
    return tuple((size_class(o.mesh.vertices.shape[-2], MIN_VERTICES),
                  size_class(o.mesh.faces.shape[-2], MIN_FACES)) for o in scene.objects)


def _pad_rows(x, rows: int, mode: str, axis: int = -2):
    """`x` padded along `axis` (rows: -2; the faces of per-corner (F, 3, 2) uv: -3)."""
    extra = rows - x.shape[axis]
    if extra == 0:
        return x
    if extra < 0:
        raise DiffphongError(f"a mesh of {x.shape[axis]} rows cannot be padded to {rows}")
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, extra)
    if isinstance(x, jax.core.Tracer):  # under grad, jit or vmap: differentiable padding
        return jnp.pad(x, widths, mode=mode)
    # concrete: padded on the host, so that a mesh of a new size compiles no padding kernel
    return np.pad(np.asarray(x), widths, mode=mode)


def _immutable(x) -> bool:
    return x is None or (isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)) or \
        (isinstance(x, np.ndarray) and not x.flags.writeable)


def pad_mesh(mesh: Mesh, vertices: int, faces: int) -> Mesh:
    """`mesh` with `vertices` vertices and `faces` faces (both at least its own counts): the
    padding is degenerate faces (0, 0, 0), copies of the last vertex (and of its colour),
    zero file normals and zero texture coordinates.
    A concrete mesh's padded copy is kept (`caches.PADDED`, by the identity of its arrays,
    which cannot change), so that rendering it again pads and transfers nothing."""
    parts = (mesh.vertices, mesh.normals, mesh.faces, mesh.uv, mesh.colors)
    key = None
    if all(_immutable(x) for x in parts):
        key = tuple(id(x) for x in parts) + (vertices, faces)
        hit = PADDED.get(key)
        if hit is not None and all((r is None and x is None) or (r is not None and r() is x)
                                   for r, x in zip(hit[0], parts)):
            return hit[1]
    v = _pad_rows(mesh.vertices, vertices, "edge")
    n = None if mesh.normals is None else _pad_rows(mesh.normals, vertices, "constant")
    f = _pad_rows(mesh.faces, faces, "constant")
    uv = None if mesh.uv is None else _pad_rows(mesh.uv, faces, "constant", axis=-3)
    c = None if mesh.colors is None else _pad_rows(mesh.colors, vertices, "edge")
    if key is not None:  # device arrays once, so that canonicalize has nothing to convert
        v, f = jnp.asarray(v), jnp.asarray(f)
        n, uv, c = (None if x is None else jnp.asarray(x) for x in (n, uv, c))
    padded = Mesh(vertices=v, normals=n, faces=f, path=mesh.path, uv=uv, colors=c)
    if key is not None:
        if len(PADDED) >= PADDED_MAX:
            PADDED.pop(next(iter(PADDED)))
        PADDED[key] = (tuple(None if x is None else weakref.ref(x) for x in parts), padded)
    return padded


def pad_scene(scene: Scene, classes: Sequence[tuple[int, int]] | None = None) -> Scene:
    """`scene` with every mesh padded to its size class (or to `classes`, one (vertices,
    faces) pair per object, each at least the class of the mesh). Renders the same image;
    a scene already at its classes is returned as it is."""
    classes = mesh_classes(scene) if classes is None else tuple(classes)
    if len(classes) != len(scene.objects):
        raise DiffphongError(f"classes: {len(classes)} given for {len(scene.objects)} objects")
    if all(o.mesh.vertices.shape[-2] == v and o.mesh.faces.shape[-2] == f
           for o, (v, f) in zip(scene.objects, classes)):
        return scene
    meshes = [pad_mesh(o.mesh, v, f) for o, (v, f) in zip(scene.objects, classes)]
    return eqx.tree_at(lambda s: [o.mesh for o in s.objects], scene, meshes)


def _describe(structure) -> str:
    text = str(structure)
    return text if len(text) < 200 else text[:200] + "..."


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
    """One batched Scene (every array leaf with a leading axis of len(scenes)) from scenes
    that differ in their meshes (vertices, normals, faces: padded to the largest class among
    them, object by object) and in any value, but not in structure: the same image size,
    modes, number of objects and lights, and, per object, file normals or none.
    `jax.vmap(diffphong.render)(stack_scenes(scenes))` renders them all in one program; the
    binning capacities for it are sized here, from every scene (counted on the host).
    Raises DiffphongError naming the first scene that does not fit the first."""
    from .binning import binning_needs
    from .caches import CAPACITIES
    from .raster import Capacities, RasterStats, capacities_for, tile_for
    from .render import canonicalize, capacity_key

    scenes = list(scenes)
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        raise DiffphongError("stack_scenes: expected a non-empty list of Scenes")
    for s in scenes:
        if any(x.ndim != 2 for o in s.objects for x in (o.mesh.vertices, o.mesh.faces)):
            raise DiffphongError("stack_scenes: the scenes must not be batched already")
    per_scene = [mesh_classes(s) for s in scenes]
    if len({len(c) for c in per_scene}) != 1:
        counts = [len(c) for c in per_scene]
        i = next(i for i, n in enumerate(counts) if n != counts[0])
        raise DiffphongError(f"stack_scenes: scene {i} has {counts[i]} objects, scene 0 has "
                             f"{counts[0]}; only scenes with as many objects stack")
    classes = [(max(c[j][0] for c in per_scene), max(c[j][1] for c in per_scene))
               for j in range(len(per_scene[0]))]
    padded = [canonicalize(pad_scene(s, classes)) for s in scenes]
    first = jax.tree_util.tree_structure(padded[0])
    for i, s in enumerate(padded[1:], 1):
        if jax.tree_util.tree_structure(s) != first:
            raise DiffphongError(
                f"stack_scenes: scene {i} differs from scene 0 in structure (image size, "
                "modes, lights, objects or file normals); scene 0 is "
                f"{_describe(first)}")
    shapes = [tuple(np.shape(x) for x in jax.tree_util.tree_leaves(s)) for s in padded]
    for i, sh in enumerate(shapes[1:], 1):
        if sh != shapes[0]:
            raise DiffphongError(f"stack_scenes: scene {i} has leaves of other shapes than "
                                 "scene 0's")
    soft = padded[0].raster.mode == "soft"
    k = padded[0].raster.faces_per_pixel if soft else 1
    needs = [binning_needs(s) for s in padded]
    most = RasterStats(*(max(int(getattr(n, f)) for n in needs) for f in RasterStats._fields))
    key = capacity_key(padded[0])
    caps = CAPACITIES.get(key)
    if caps is None or bool(most.overflow(caps)):
        caps = capacities_for(most, caps or Capacities(1, 1, tile_for(soft), clip=False), k)
        CAPACITIES[key] = caps
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded)
