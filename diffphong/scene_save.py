"""Writing scenes: `scene_to_dict` (a Scene as the JSON of SCENE_FORMAT.md) and `save_scene`
(the file, atomically, with its textures beside it as linear EXR). The reader is
`diffphong.scene`."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .errors import DiffphongError
from .scene import Scene
from .textures import TEXTURE_KEYS, Texture, VertexColors, texture_file_name


def _list(x) -> list[float] | float:
    value = np.asarray(x, dtype=np.float64)
    return float(value) if value.ndim == 0 else [float(v) for v in value]


def _material_entry(value, path: str | None, folder: str | None):
    """A material value's JSON: a number or triple, {"texture": path} or vertex colours."""
    if isinstance(value, VertexColors):
        return {"vertex_colors": True}
    if isinstance(value, Texture):
        path = path or value.path
        if not path:
            raise DiffphongError("a texture made in Python has no file: save the scene with "
                                 "save_scene, which writes its texels beside it")
        if folder is not None:
            path = os.path.relpath(path, os.path.abspath(folder))
        return {"texture": path}
    return _list(value)


def scene_to_dict(scene: Scene, folder: str | None = None,
                  texture_paths: dict | None = None) -> dict[str, Any]:
    """The JSON form of `scene`; mesh paths are written relative to `folder` when given.
    A texture is written as its file (`texture_paths[(object, key)]` where given)."""
    texture_paths = texture_paths or {}
    cam = scene.camera
    camera = {"eye": _list(cam.eye), "target": _list(cam.target), "up": _list(cam.up),
              "projection": cam.projection, "fov_y_deg": _list(cam.fov_y_deg),
              "ortho_height": _list(cam.ortho_height), "near": _list(cam.near),
              "far": _list(cam.far)}
    objects = []
    for index, obj in enumerate(scene.objects):
        mesh_path = obj.mesh.path
        if folder is not None and mesh_path:
            mesh_path = os.path.relpath(mesh_path, os.path.abspath(folder))
        m = obj.material
        material = {key: _material_entry(getattr(m, key), texture_paths.get((index, key)),
                                         folder) for key in TEXTURE_KEYS}
        if m.specular_model != "phong":  # the extensions' keys only where they are used
            material["specular_model"] = m.specular_model
        objects.append({"mesh": mesh_path, "material": material})
    raster = {"mode": scene.raster.mode, "sigma": _list(scene.raster.sigma),
              "gamma": _list(scene.raster.gamma),
              "faces_per_pixel": scene.raster.faces_per_pixel}
    if scene.raster.supersampling != 1:
        raster["supersampling"] = scene.raster.supersampling
    data = {
        "image": {"width": scene.width, "height": scene.height,
                  "background": _list(scene.background)},
        "camera": camera,
        "ambient_light": _list(scene.ambient_light),
        "lights": [{"position": _list(l.position), "intensity": _list(l.intensity)}
                   for l in scene.lights],
        "attenuation_k": None if scene.attenuation_k is None else _list(scene.attenuation_k),
        "shading": scene.shading,
        "cull_backfaces": scene.cull_backfaces,
        "raster": raster,
        "objects": objects,
    }
    if scene.shadows is not None:
        data["shadows"] = {"bias": _list(scene.shadows.bias), "width": _list(scene.shadows.width)}
    if scene.attenuation is not None:  # the general form replaces the shorthand
        a = scene.attenuation
        del data["attenuation_k"]
        data["attenuation"] = {"constant": _list(a.constant), "linear": _list(a.linear),
                               "quadratic": _list(a.quadratic)}
    return data


def save_scene(scene: Scene, path: str | os.PathLike, extra: dict[str, Any] | None = None,
               name_as: str | os.PathLike | None = None) -> None:
    """Writes `scene` as a scene file (atomically); `extra` adds top-level sections (e.g. "fit").
    Its textures are written beside it as linear EXR files (`<stem>.objects<i>.<key>.exr`),
    so that fitted texels are kept exactly as they are; `name_as`: the scene file's final
    path, where `path` is a temporary one that will be renamed to it."""
    from .atomic import atomic_write_json
    from .textures import write_texture

    path = os.fspath(path)
    texture_paths = {}
    for index, obj in enumerate(scene.objects):
        for key in TEXTURE_KEYS:
            value = getattr(obj.material, key)
            if isinstance(value, Texture):
                texture_paths[(index, key)] = texture_file_name(
                    os.fspath(name_as) if name_as is not None else path, index, key)
                write_texture(texture_paths[(index, key)], value)
    data = scene_to_dict(scene, os.path.dirname(os.path.abspath(path)), texture_paths)
    if extra:
        data.update(extra)
    atomic_write_json(path, data)
