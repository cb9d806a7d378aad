"""diffphong: a differentiable renderer for the Phong illumination model, in JAX.

The public API is what this module exports. With DIFFPHONG_KEEP_MEMORY=1, importing it makes
glibc keep freed memory for reuse (`diffphong.memory`, `keep_freed_memory`).
"""

from .memory import _from_environment

_from_environment()  # before JAX allocates: see diffphong.memory

from .cli import enable_compile_cache
from .errors import DiffphongError
from .gradcheck import GradcheckReport, gradcheck
from .images import read_image, write_image
from .memory import keep_freed_memory
from .raster import Capacities, Fragments
from .render import rasterize, render, shade_fragments
from .scene import (Attenuation, Camera, Light, Material, Mesh, Raster, Scene, SceneObject,
                    load_scene, save_scene, scene_from_dict, scene_to_dict)

__all__ = [
    "Attenuation", "Camera", "Capacities", "DiffphongError", "enable_compile_cache", "Fragments",
    "GradcheckReport", "gradcheck",
    "keep_freed_memory", "Light", "Material", "Mesh", "Raster",
    "Scene", "SceneObject", "load_scene", "rasterize", "read_image", "render", "save_scene",
    "scene_from_dict", "scene_to_dict", "shade_fragments", "write_image",
]
__version__ = "0.1.0"
