"""The canonical scenes that the tests, the bench, the demo and the examples share.

One definition each, so that a figure in BENCHMARKS.md, the demo's table and the tests speak
of the same scene. Scene files (SCENE_FORMAT.md dicts, their mesh "sphere.obj") for what is
written to disk or loaded as a user would; `peer_sphere` as a pytree for what is rendered
directly. Float dtypes follow `jax_enable_x64`.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

from . import meshes

__all__ = ["SUBDIVISIONS", "batch_bench_scene", "demo_scene", "fitting_bench_scene",
           "load_with_mesh", "peer_sphere", "sphere_mesh"]

#: faces of the icosphere -> its subdivisions
SUBDIVISIONS = {1280: 3, 5120: 4, 20480: 5, 81920: 6, 327680: 7, 1310720: 8}


def sphere_mesh(subdivisions: int):
    """The unit icosphere of `subdivisions` (vertices, faces)."""
    return meshes.icosphere(subdivisions)


def peer_sphere(subdivisions: int = 5, width: int = 256, height: int = 256, *, mode="hard",
                k: int = 8, shading: str = "phong", sigma: float = 1e-4, gamma: float = 1e-4,
                lights: int = 1, attenuation: bool = True, specular: float = 0.4,
                mesh=None):
    """The peers' benchmark scene (ANCHORS.md): a unit icosphere, camera at distance 3 with
    a 45 degree field of view, point lights."""
    import jax.numpy as jnp

    from diffphong import Camera, Light, Material, Mesh, Raster, Scene, SceneObject

    v, f = sphere_mesh(subdivisions) if mesh is None else mesh
    dt = jnp.result_type(float)
    a = lambda x: jnp.asarray(x, dt)
    obj = SceneObject(mesh=Mesh(vertices=a(v), normals=None, faces=f),
                      material=Material(ambient=a([0.1] * 3), diffuse=a([0.7, 0.5, 0.3]),
                                        specular=a([specular] * 3), shininess=a(20.0)))
    positions = [[2.0, 2.0, 3.0], [-2.5, 1.0, 2.0], [0.5, -2.0, 3.0], [1.5, 3.0, -1.0]]
    light_list = tuple(Light(position=a(positions[i % 4]), intensity=a([1.0] * 3))
                       for i in range(lights))
    camera = Camera(eye=a([0.0, 0.0, 3.0]), target=a([0.0] * 3), up=a([0.0, 1.0, 0.0]),
                    fov_y_deg=a(45.0), ortho_height=a(2.0), near=a(0.1), far=a(100.0))
    return Scene(background=a([0.0] * 3), camera=camera, ambient_light=a([0.2] * 3),
                 lights=light_list, attenuation_k=a(1.0) if attenuation else None,
                 raster=Raster(sigma=a(sigma), gamma=a(gamma), mode=mode, faces_per_pixel=k),
                 objects=(obj,), width=width, height=height, shading=shading)


def demo_scene(size: int) -> dict[str, Any]:
    """`diffphong demo`'s ground truth: two lights, attenuation on."""
    return {
        "image": {"width": size, "height": size, "background": [0.02, 0.02, 0.03]},
        "camera": {"eye": [0.0, 0.6, 3.4], "target": [0.0, 0.0, 0.0], "fov_y_deg": 40.0,
                   "near": 0.5, "far": 10.0},
        "ambient_light": 0.2,
        "lights": [{"position": [2.0, 2.5, 2.5], "intensity": 5.0},
                   {"position": [-3.0, 0.5, 1.5], "intensity": [1.0, 1.2, 1.6]}],
        "attenuation_k": 1.0,
        "shading": "phong",
        "objects": [{"mesh": "sphere.obj", "material": {
            "ambient": [0.25, 0.2, 0.15], "diffuse": [0.75, 0.45, 0.25],
            "specular": [0.5, 0.5, 0.5], "shininess": 30.0}}],
    }


def fitting_bench_scene(size: int) -> dict[str, Any]:
    """The bench's `fitting` family's truth (with the 5,120-face icosphere)."""
    return {"image": {"width": size, "height": size, "background": [0.05, 0.1, 0.15]},
            "camera": {"eye": [0.0, 0.3, 3.5], "target": [0.0, 0.0, 0.0], "fov_y_deg": 40.0,
                       "near": 0.1, "far": 10.0},
            "ambient_light": 0.2, "attenuation_k": 1.0,
            "lights": [{"position": [2.0, 2.0, 3.0], "intensity": 4.0}],
            "objects": [{"mesh": "sphere.obj",
                         "material": {"ambient": 0.1, "diffuse": [0.7, 0.5, 0.3],
                                      "specular": [0.4, 0.35, 0.3], "shininess": 20.0}}]}


def batch_bench_scene(width: int, height: int) -> dict[str, Any]:
    """The batch benchmark's base scene (its materials are drawn per problem)."""
    return {"image": {"width": width, "height": height, "background": [0.05, 0.05, 0.1]},
            "camera": {"eye": [0, 0.3, 3.2], "target": [0, 0, 0], "fov_y_deg": 40.0},
            "ambient_light": 0.2, "lights": [{"position": [2, 2, 3], "intensity": 2.0}],
            "attenuation_k": 1.0,
            "objects": [{"mesh": "sphere.obj", "material": {"ambient": 0.1}}]}


def load_with_mesh(data: dict[str, Any], vertices, faces, folder: str | None = None):
    """The Scene of the scene dict `data` with (vertices, faces) as its "sphere.obj", loaded
    as a user's file would be (written to `folder`, default a temporary one)."""
    from diffphong import scene_from_dict
    from diffphong.mesh import save_obj

    if folder is not None:
        save_obj(os.path.join(folder, "sphere.obj"), vertices, faces)
        return scene_from_dict(data, os.path.join(folder, "scene.json"))
    with tempfile.TemporaryDirectory() as tmp:
        return load_with_mesh(data, vertices, faces, tmp)
