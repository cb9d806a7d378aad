"""diffphong: a differentiable renderer for the Phong illumination model, in JAX.

The public API is what this module exports; the fitter (`fitting`) and the applications
(`diffphong_apps`: the command line, the demo, the benchmarks) are built on it alone.
Importing it loads neither of them, and changes nothing process-wide.

- Scenes: `load_scene`, `save_scene`, `scene_from_dict`, `scene_to_dict`, the pytrees
  `Scene`, `Camera`, `Light`, `Material`, `Mesh`, `SceneObject`, `Raster`,
  `Attenuation`, `Shadows`; material values that vary over a surface, `Texture` and
  `VertexColors` (`textures`: `sample`, the bilinear lookup).
- Size classes (`sizes`): meshes are data, padded to eighth-octave size classes; one program
  per class. `pad_scene`, `stack_scenes` (scenes of different meshes -> one batched Scene for
  `jax.vmap`), `mesh_classes`, `size_class`.
- Rendering: `render`; its halves `rasterize` (-> `Fragments`) and `shade_fragments`.
- Stages as traceable functions, for programs of one's own (the fitter's): `scene_geometry`
  (-> `Geometry`, world frame), `rasterize_geometry` (-> `Fragments`, `RasterStats`),
  `shade_and_blend`, `render_with_capacities`, `phong` (the model at given points), `view_direction`,
  `safe_normalize`; their binning capacities: `Capacities`, `counted_capacities`,
  `reserve_capacities`, `grow_until_fits`, `capacity_key`, `canonicalize`; shadows at given
  points, `shadow_visibility`, and their capacities, `reserve_shadow_capacities`.
- Images: `read_image`, `write_image` (OpenImageIO). Errors: `DiffphongError`.
- Tools: `gradcheck`; state: `caches`, `clear_caches`, `enable_compile_cache`,
  `keep_freed_memory`.
"""

from . import caches, textures
from .binning import counted_capacities
from .caches import clear_caches, enable_compile_cache
from .camera import view_direction
from .errors import DiffphongError
from .gradcheck import GradcheckReport, gradcheck
from .images import read_image, write_image
from .memory import keep_freed_memory
from .numerics import safe_normalize
from .raster import Capacities, Fragments, RasterStats
from .render import (canonicalize, capacity_key, grow_until_fits, rasterize, rasterize_geometry,
                     render, render_with_capacities, reserve_capacities,
                     reserve_shadow_capacities, shade_and_blend, shade_fragments,
                     shadow_visibility)
from .scene import (FREE_NAMES, Attenuation, Camera, Light, Material, Mesh, Raster, Scene,
                    SceneObject, Shadows, load_scene, save_scene, scene_from_dict,
                    scene_to_dict)
from .shading import Geometry, phong, scene_geometry
from .sizes import mesh_classes, pad_scene, size_class, stack_scenes
from .textures import Texture, VertexColors

__all__ = [
    "Attenuation", "Camera", "Capacities", "DiffphongError", "FREE_NAMES", "Fragments", "Geometry",
    "GradcheckReport", "Light", "Material", "Mesh", "Raster", "RasterStats", "Scene",
    "SceneObject", "caches", "textures", "canonicalize", "capacity_key", "clear_caches",
    "counted_capacities", "enable_compile_cache", "gradcheck", "grow_until_fits",
    "keep_freed_memory", "load_scene", "mesh_classes", "pad_scene", "phong", "rasterize", "rasterize_geometry",
    "read_image", "render", "render_with_capacities", "reserve_capacities", "safe_normalize",
    "save_scene", "scene_from_dict", "scene_geometry", "scene_to_dict", "shade_and_blend",
    "Shadows", "reserve_shadow_capacities", "shadow_visibility",
    "shade_fragments", "size_class", "stack_scenes", "Texture", "VertexColors",
    "view_direction", "write_image",
]
__version__ = "0.1.0"
