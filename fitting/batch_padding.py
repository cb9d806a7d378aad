"""Padding the problems of a batch to common shapes, and stacking them (`fitting.fit_batch`).

Problems that differ in image size, mesh size or drawn-pixel count are padded to the
largest: padded pixels have weight 0 and padded faces are never referenced by a fragment, so
padding changes no residual and no answer. Meshes leave the per-problem scenes (their
geometry is in the cached views), so scenes of different meshes share one pytree structure.
With shadows, a "pixels" view's visibility is padded with 1 (padded rows have weight 0) and
its geometry (where a light is free) with zero-area faces (0, 0, 0), which occlude nothing;
whatever other per-pixel arrays a view carries are padded with it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from diffphong import DiffphongError, Fragments, Geometry, Scene, SceneObject
from diffphong import Mesh as SceneMesh

from .objective import Problem, View

__all__ = ["Shapes", "check_structures", "pad", "pad_geometry", "padded", "padded_stack", "padded_view",
           "real_rows", "shapes_of", "stack", "without_meshes"]


class Shapes(NamedTuple):
    """Padded sizes of a batch: image height and width, drawn pixels, vertices, faces."""
    height: int
    width: int
    pixels: int
    vertices: int
    faces: int

    def union(self, other: Shapes) -> Shapes:
        return Shapes(*(max(a, b) for a, b in zip(self, other)))


def shapes_of(problem: Problem) -> Shapes:
    view, scene = problem.views[0], problem.scenes[0]
    vertices = faces = pixels = 0
    if view.kind == "pixels":
        pixels = int(view.target.shape[0])
        if view.geometry is not None:  # shadows with a light free: the geometry travels too
            vertices = int(view.geometry.vertices.shape[-2])
            faces = int(view.geometry.faces.shape[-2])
    else:
        vertices, faces = int(view.geometry.vertices.shape[0]), int(view.geometry.faces.shape[0])
    return Shapes(scene.height, scene.width, pixels, vertices, faces)


def pad(x, shape, value=0):
    """`x` padded at the end of each axis to `shape` (a leading batch axis is kept when
    `shape` has one axis fewer than `x`)."""
    x = np.asarray(x)
    shape = tuple(x.shape[:x.ndim - len(shape)]) + tuple(shape)
    if shape == x.shape:
        return x
    return np.pad(x, [(0, n - m) for n, m in zip(shape, x.shape)], constant_values=value)


def _placeholder_mesh(dtype, batch: tuple = ()) -> SceneMesh:
    return SceneMesh(vertices=np.zeros(batch + (1, 3), dtype), normals=None,
                     faces=np.zeros(batch + (1, 3), np.int32))


def without_meshes(scene: Scene, shapes: Shapes, batch: tuple = ()) -> Scene:
    """`scene` (stacked: leaves with leading axes `batch`) with one-vertex placeholder
    meshes and the padded image size: the parts a cached view's residual reads (materials,
    lights, k, camera, background) are unchanged."""
    dtype = np.asarray(scene.objects[0].mesh.vertices).dtype
    objects = tuple(SceneObject(mesh=_placeholder_mesh(dtype, batch), material=o.material)
                    for o in scene.objects)
    return dataclasses.replace(scene, objects=objects, width=shapes.width, height=shapes.height)


def pad_geometry(g: Geometry, s: Shapes) -> Geometry:
    """`g` (one problem's, or stacked) padded to `s.vertices` vertices and `s.faces` faces:
    padded faces are (0, 0, 0), of zero area (never drawn, never an occluder). Texture
    coordinates per face corner and colours per vertex, where the geometry has them, too."""
    padded = dict(vertices=pad(g.vertices, (s.vertices, 3)),
                  vertex_normals=pad(g.vertex_normals, (s.vertices, 3)),
                  faces=pad(g.faces, (s.faces, 3)), face_object=pad(g.face_object, (s.faces,)),
                  vertex_object=pad(g.vertex_object, (s.vertices,)))
    if getattr(g, "uv", None) is not None:
        padded["uv"] = pad(g.uv, (s.faces, 3, 2))
    if getattr(g, "colors", None) is not None:
        padded["colors"] = pad(g.colors, (s.vertices, 3))
    return dataclasses.replace(g, **padded)


def _padded_pixels(view: View, s: Shapes) -> View:
    """A "pixels" view padded to `s.pixels` rows: every per-pixel array (whatever the view
    carries) with zeros (weight 0: no residual), the visibility with 1, the geometry (shadows,
    a light free) to the batch's vertices and faces."""
    n = s.pixels
    stacked = np.ndim(view.object_index) == 2
    changes = {}
    for f in dataclasses.fields(view):
        value = getattr(view, f.name)
        if value is None or f.name in ("kind", "samples_per_pixel"):
            continue
        if f.name == "background":
            changes[f.name] = np.asarray(value)
        elif f.name == "visibility":
            changes[f.name] = tuple(pad(v, (n, 1), 1.0) for v in value)
        elif f.name == "geometry":
            changes[f.name] = pad_geometry(value, s)
        else:
            changes[f.name] = pad(value, (n,) + np.shape(value)[1 + stacked:])
    return dataclasses.replace(view, **changes)


def padded_view(view: View, s: Shapes) -> View:
    """`view` (one problem's, or stacked) padded to the shapes `s`."""
    if view.kind == "pixels":
        return _padded_pixels(view, s)
    if view.kind != "image":
        raise DiffphongError("fit_batch: the camera cannot be free in a batch (every problem "
                             "would rasterize in every step); fit it with fitting.fit")
    g, f = view.geometry, view.fragments
    h, w, k = s.height, s.width, f.face.shape[-1]
    n = f.face.shape[-3] // view.target.shape[-3]  # supersampling: n x n fragments a pixel
    geometry = pad_geometry(g, s)
    fh, fw = n * h, n * w
    fragments = Fragments(face=pad(f.face, (fh, fw, k)), bary=pad(f.bary, (fh, fw, k, 3)),
                          depth=pad(f.depth, (fh, fw, k), 1.0), dist2=pad(f.dist2, (fh, fw, k)),
                          valid=pad(f.valid, (fh, fw, k), False))
    return View(target=pad(view.target, (h, w, 3)), sqrt_weight=pad(view.sqrt_weight, (h, w, 3)),
                background=np.asarray(view.background), geometry=geometry, fragments=fragments,
                kind="image")


def padded(problem: Problem, shapes: Shapes) -> Problem:
    return Problem(scenes=tuple(jax.device_get(without_meshes(s, shapes)) for s in problem.scenes),
                   views=tuple(padded_view(v, shapes) for v in problem.views),
                   layout=problem.layout)


def padded_stack(problems: Problem, shapes: Shapes) -> Problem:
    """A stacked problem (leading axis N) padded to `shapes`."""
    scenes = tuple(dataclasses.replace(s, width=shapes.width, height=shapes.height)
                   for s in problems.scenes)
    return Problem(scenes=scenes, views=tuple(padded_view(v, shapes) for v in problems.views),
                   layout=problems.layout)


def check_structures(problems: Sequence[Problem]):
    first = jax.tree_util.tree_structure(problems[0])
    for i, p in enumerate(problems[1:], 1):
        if jax.tree_util.tree_structure(p) != first:
            raise DiffphongError(f"problem {i}: its scene structure differs from problem 0's "
                                 f"({_difference(problems[0].scenes[0], p.scenes[0])}); a "
                                 "batch needs one structure")


def stack(problems: Sequence[Problem]):
    check_structures(problems)
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *problems)


def _difference(a: Scene, b: Scene) -> str:
    pairs = [("shading", a.shading, b.shading), ("cull_backfaces", a.cull_backfaces, b.cull_backfaces),
             ("objects", len(a.objects), len(b.objects)), ("lights", len(a.lights), len(b.lights)),
             ("attenuation_k null", a.attenuation_k is None, b.attenuation_k is None),
             ("raster.mode", a.raster.mode, b.raster.mode),
             ("raster.faces_per_pixel", a.raster.faces_per_pixel, b.raster.faces_per_pixel),
             ("camera.projection", a.camera.projection, b.camera.projection)]
    for name, x, y in pairs:
        if x != y:
            return f"{name}: {x!r} vs {y!r}"
    return "a static field differs"


def real_rows(problem: Problem, shapes: Shapes):
    """Where the unpadded problem's residuals are in the padded residual vector."""
    view, scene = problem.views[0], problem.scenes[0]
    if view.kind == "pixels":
        return slice(0, 3 * int(view.target.shape[0]))
    grid = np.arange(shapes.height * shapes.width * 3).reshape(shapes.height, shapes.width, 3)
    return grid[:scene.height, :scene.width].reshape(-1)
