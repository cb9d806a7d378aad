"""Scene pytrees, and loading scene files of SCENE_FORMAT.md (writing them: `scene_save`).

Every floating-point number of a scene file is an array leaf of `Scene`, so `jax.grad`
reaches all of them and changing a value never recompiles. A mesh's face indices are integer
array leaves too (data, not structure): meshes of one size class (`diffphong.sizes`) share one
compiled program, and `jax.grad(..., allow_int=True)` or `equinox.filter_grad` over a whole
Scene gives them no gradient. What fixes code paths (image size, projection, shading, raster
mode, faces per pixel) is static: it is part of the pytree structure, so a change there is a
new compiled function.
"""

from __future__ import annotations

import json
import os
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .errors import DiffphongError
from .textures import Texture, VertexColors, material_value
from .validate import (ATTENUATION_KEYS, CAMERA_KEYS, EXTENSION_SECTIONS, IMAGE_KEYS, LIGHT_KEYS,
                       MATERIAL_KEYS, MAX_FACES_PER_PIXEL, MAX_IMAGE_SIDE, MAX_SUPERSAMPLING,
                       OBJECT_KEYS, RASTER_KEYS, SCENE_KEYS, SHADOW_KEYS, Fields,
                       check_camera_geometry, short)

PROJECTIONS = ("perspective", "orthographic")
SHADINGS = ("phong", "gouraud", "flat")
RASTER_MODES = ("hard", "soft")
SPECULAR_MODELS = ("phong", "blinn")
FREE_NAMES = ("ambient", "diffuse", "specular", "shininess", "attenuation_k",
              "light_position", "light_intensity", "ambient_light")


def _face_indices(faces):
    """Face indices as an (F, 3) int32 array leaf: a JAX array (traced or batched) is kept as
    it is, anything else becomes a read-only NumPy int32 array (host-side counts need no
    transfer, and the padded copy `sizes.pad_mesh` keeps for it stays valid)."""
    if isinstance(faces, jax.Array):
        if not jnp.issubdtype(faces.dtype, jnp.integer):
            raise DiffphongError(f"mesh faces: integer vertex indices are needed, got {faces.dtype}")
        return faces
    array = np.asarray(faces)
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise DiffphongError(f"mesh faces: integer vertex indices are needed, got {array.dtype}")
    if array.dtype != np.int32 or array.flags.writeable:
        array = np.array(array, np.int32)  # a read-only copy: a mesh's faces never change
        array.flags.writeable = False
    return array


def _float(x) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


class Material(eqx.Module):
    """Phong material: `ambient`, `diffuse`, `specular` reflectances (linear RGB) and `shininess`.
    Each is a constant, or a `diffphong.Texture` (texels as leaves), and each colour may be
    `diffphong.VertexColors()` (the mesh's `colors`): `diffphong.textures`.
    `specular_model` picks the lobe ("phong": max(R.V, 0)^s, "blinn": max(N.H, 0)^s); it
    changes the code, so it is static, and the default compiles the lecture's lobe alone."""
    ambient: Float[Array, "3"] | Texture | VertexColors
    diffuse: Float[Array, "3"] | Texture | VertexColors
    specular: Float[Array, "3"] | Texture | VertexColors
    shininess: Float[Array, ""] | Texture
    specular_model: str = eqx.field(static=True, default="phong")


class MeshPath(str):
    """The file a mesh came from: a string that compares equal to every other MeshPath.

    It is static metadata (used when a scene is saved), never part of a computation, so the
    same mesh loaded from two files must not make two compiled functions: in a pytree
    structure all MeshPaths are alike. Compared with a plain string it is an ordinary string.
    """

    def __eq__(self, other):
        return isinstance(other, MeshPath) or str.__eq__(self, other)

    def __ne__(self, other):
        return not self.__eq__(other)

    def __hash__(self):
        return hash(MeshPath)


class Mesh(eqx.Module):
    """Triangle mesh in world space. `normals` is None where the file has none (they are then
    computed from the vertices at render time, so they follow vertex gradients). `faces`
    holds int32 vertex indices, an array leaf (no gradient): a mesh of other connectivity
    but the same size class is the same compiled program (`diffphong.sizes`). `uv` holds
    texture coordinates per face corner, `colors` linear vertex colours (None where the file
    has none)."""
    vertices: Float[Array, "V 3"]
    normals: Float[Array, "V 3"] | None
    faces: Int[Array, "F 3"] = eqx.field(converter=_face_indices)
    path: MeshPath = eqx.field(static=True, default=MeshPath(""), converter=MeshPath)
    uv: Float[Array, "F 3 2"] | None = None
    colors: Float[Array, "V 3"] | None = None

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[-2])


class SceneObject(eqx.Module):
    mesh: Mesh
    material: Material


class Light(eqx.Module):
    """Point light: `position` (world space) and `intensity` (linear RGB)."""
    position: Float[Array, "3"]
    intensity: Float[Array, "3"]


class Camera(eqx.Module):
    """Look-at camera (world space). `fov_y_deg` is used by perspective, `ortho_height` by
    orthographic projection; both are always present so that every scene has the same leaves."""
    eye: Float[Array, "3"]
    target: Float[Array, "3"]
    up: Float[Array, "3"]
    fov_y_deg: Float[Array, ""]
    ortho_height: Float[Array, ""]
    near: Float[Array, ""]
    far: Float[Array, ""]
    projection: str = eqx.field(static=True, default="perspective")


class Raster(eqx.Module):
    """Rasterization settings: `sigma` and `gamma` are leaves (anneal them without recompiling);
    the mode, the number of faces per pixel and `supersampling` (n x n samples a pixel) fix
    code and shapes, so they are static."""
    sigma: Float[Array, ""]
    gamma: Float[Array, ""]
    mode: str = eqx.field(static=True, default="hard")
    faces_per_pixel: int = eqx.field(static=True, default=8)
    supersampling: int = eqx.field(static=True, default=1)


class Attenuation(eqx.Module):
    """General distance attenuation: each light's term is divided by
    `constant + linear * d + quadratic * d^2` (d in world units). All three are leaves, so a
    scene that uses the general form fits any of them without recompiling; a scene without it
    has `Scene.attenuation` None and compiles none of this."""
    constant: Float[Array, ""]
    linear: Float[Array, ""]
    quadratic: Float[Array, ""]


class Shadows(eqx.Module):
    """Shadows (SCENE_FORMAT.md): `bias` (world units) keeps a shadow ray from meeting its own
    surface; `width` is the soft-shadow width (soft mode only, docs/SCENE_FORMAT.md has the
    formula). Both are leaves. `pairs`, `wide` and `slots` are the static capacities of the
    shadow binning (0: not sized; `render` sizes them with the rasterizer's capacities), and
    `near` the pairs of the soft search's nearer binnings (0: `pairs`).
    `closed` (static, set by `render` for hard shadows of concrete meshes): bit i where
    object i's mesh is closed, whose triangles facing away from a light outside it the
    shadow rays need not test (`closed_meshes.shadow_faces`); `convex` (static, set with
    it for concrete vertices) where that mesh is also convex (`closed_meshes.is_convex`),
    whose own triangles the rays from its points need not test."""
    bias: Float[Array, ""]
    width: Float[Array, ""]
    pairs: int = eqx.field(static=True, default=0)
    wide: int = eqx.field(static=True, default=0)
    slots: int = eqx.field(static=True, default=0)
    near: int = eqx.field(static=True, default=0)
    closed: int = eqx.field(static=True, default=0)
    convex: int = eqx.field(static=True, default=0)


class Scene(eqx.Module):
    """A whole scene as a pytree; see SCENE_FORMAT.md for the meaning of every field.
    At most one of `attenuation_k` (the lecture's 1/(d + k)) and `attenuation` (the general
    form) is set; `attenuation` comes last, with a default, so that code that builds a Scene
    field by field needs no change."""
    background: Float[Array, "3"]
    camera: Camera
    ambient_light: Float[Array, "3"]
    lights: tuple[Light, ...]
    attenuation_k: Float[Array, ""] | None
    raster: Raster
    objects: tuple[SceneObject, ...]
    width: int = eqx.field(static=True, default=320)
    height: int = eqx.field(static=True, default=240)
    shading: str = eqx.field(static=True, default="phong")
    cull_backfaces: bool = eqx.field(static=True, default=True)
    attenuation: Attenuation | None = None
    shadows: Shadows | None = None

    @property
    def num_faces(self) -> int:
        return sum(o.mesh.num_faces for o in self.objects)

    @property
    def sample_width(self) -> int:
        """Columns of the sample grid that is rasterized: width times the supersampling."""
        return self.width * self.raster.supersampling

    @property
    def sample_height(self) -> int:
        return self.height * self.raster.supersampling


# ----------------------------------------------------------------------------- loading


def load_scene(path: str | os.PathLike) -> Scene:
    """Reads a scene file (SCENE_FORMAT.md). Raises `DiffphongError` naming file and field."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise DiffphongError(f"{path}: scene file not found") from None
    except IsADirectoryError:
        raise DiffphongError(f"{path}: is a folder; a scene file (JSON) is needed") from None
    except json.JSONDecodeError as exc:
        raise DiffphongError(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno}, "
                             f"column {exc.colno}") from None
    except UnicodeDecodeError as exc:
        raise DiffphongError(f"{path}: not a text (UTF-8) file: byte {exc.start} cannot be "
                             "decoded; a scene file is JSON") from None
    except RecursionError:
        raise DiffphongError(f"{path}: not a scene file: JSON nested too deeply") from None
    except OSError as exc:
        raise DiffphongError(f"{path}: cannot read the scene file: {exc.strerror}") from None
    return scene_from_dict(data, path)


def scene_from_dict(data: dict[str, Any], path: str = "<scene>") -> Scene:
    """Builds a Scene from the parsed JSON of a scene file; mesh paths are relative to `path`.

    Raises `DiffphongError` for any bad value (naming `path` and the field); warns about keys
    that SCENE_FORMAT.md does not define."""
    f = Fields(path)
    f.obj(data, "scene")
    f.known_keys(data, "", SCENE_KEYS, EXTENSION_SECTIONS)
    for key in ("image", "camera", "objects"):
        if key not in data:
            f.fail(key, "missing; a scene needs image, camera and objects")
    image = f.obj(data["image"], "image")
    f.known_keys(image, "image", IMAGE_KEYS)
    for key in ("width", "height"):
        if key not in image:
            f.fail(f"image.{key}", f"missing; an integer from 1 to {MAX_IMAGE_SIDE} is needed")
    width = f.integer(image["width"], "image.width", lo=1, hi=MAX_IMAGE_SIDE)
    height = f.integer(image["height"], "image.height", lo=1, hi=MAX_IMAGE_SIDE)
    background = f.triple(image.get("background", 0.0), "image.background")

    camera = _camera_from_dict(f, f.obj(data["camera"], "camera"))
    ambient_light = f.triple(data.get("ambient_light", 0.0), "ambient_light", lo=0.0)
    lights = _lights_from_list(f, data.get("lights", []))

    if "attenuation_k" in data and data.get("attenuation") is not None:  # null: not given
        f.fail("attenuation", "given together with attenuation_k; attenuation_k is shorthand "
               "for {\"constant\": k, \"linear\": 1}: give one of the two keys")
    k = data.get("attenuation_k", None)
    attenuation_k = None if k is None else _float(f.number(k, "attenuation_k", lo=0.0))
    attenuation = _attenuation_from_dict(f, data.get("attenuation", None))
    shading = f.choice(data.get("shading", "phong"), "shading", SHADINGS)
    cull = f.boolean(data.get("cull_backfaces", True), "cull_backfaces")
    raster = _raster_from_dict(f, f.obj(data.get("raster", {}), "raster"))

    objects_data = data["objects"]
    if raster.supersampling * max(width, height) > MAX_IMAGE_SIDE:
        f.fail("raster.supersampling", f"{raster.supersampling} makes a sample grid of "
               f"{raster.supersampling * width}x{raster.supersampling * height}; its sides must "
               f"not exceed {MAX_IMAGE_SIDE}")
    if not isinstance(objects_data, list) or not objects_data:
        f.fail("objects", f"expected a non-empty list of objects, got {short(objects_data)}")
    base = os.path.dirname(os.path.abspath(path)) if path != "<scene>" else os.getcwd()
    objects = tuple(_object_from_dict(f, f.obj(o, f"objects[{i}]"), f"objects[{i}]", base)
                    for i, o in enumerate(objects_data))
    shadows = _shadows_from_value(f, data.get("shadows", None), objects)
    return Scene(background=_float(background), camera=camera, ambient_light=_float(ambient_light),
                 lights=lights, attenuation_k=attenuation_k, raster=raster,
                 objects=objects, width=width, height=height, shading=shading,
                 cull_backfaces=cull, attenuation=attenuation, shadows=shadows)


def _shadows_from_value(f: Fields, value, objects) -> Shadows | None:
    """The shadows section: null or false is none, true or {} the defaults (bias 1e-4 times
    the diagonal of the bounding box of all vertices, width 1e-4)."""
    from .shadows import MAX_WIDTH, default_bias

    if value is None or value is False:
        return None
    if value is True:
        value = {}
    if not isinstance(value, dict):
        f.fail("shadows", f"expected true, false, null or an object ({{\"bias\": b}}), got "
               f"{short(value)}")
    f.known_keys(value, "shadows", SHADOW_KEYS)
    if "bias" in value:
        bias = f.number(value["bias"], "shadows.bias", lo=0.0)
    else:
        bias = default_bias(np.concatenate([np.asarray(o.mesh.vertices, np.float64)
                                            for o in objects]))
    width = f.number(value.get("width", 1e-4), "shadows.width", lo=0.0, hi=MAX_WIDTH,
                     lo_open=True)
    return Shadows(bias=_float(bias), width=_float(width))


def _attenuation_from_dict(f: Fields, att) -> Attenuation | None:
    """The general attenuation section (null: none). Absent coefficients are 0; all 0 would
    divide every light by 0."""
    if att is None:
        return None
    f.obj(att, "attenuation")
    f.known_keys(att, "attenuation", ATTENUATION_KEYS)
    values = {key: f.number(att.get(key, 0.0), f"attenuation.{key}", lo=0.0)
              for key in ATTENUATION_KEYS}
    if not any(v > 0 for v in values.values()):
        f.fail("attenuation", f"{short(att)}: constant, linear and quadratic are all 0 (or "
               "absent); at least one must be > 0 (e.g. {\"quadratic\": 1}, the inverse square "
               "law)")
    return Attenuation(**{key: _float(v) for key, v in values.items()})


def _lights_from_list(f: Fields, lights_data) -> tuple[Light, ...]:
    if not isinstance(lights_data, list):
        f.fail("lights", f"expected a list of lights, got {short(lights_data)}")
    lights = []
    for i, light in enumerate(lights_data):
        field = f"lights[{i}]"
        f.obj(light, field)
        f.known_keys(light, field, LIGHT_KEYS)
        if "position" not in light:
            f.fail(f"{field}.position", "missing; a light needs a position (3 numbers)")
        lights.append(Light(position=_float(f.triple(light["position"], f"{field}.position")),
                            intensity=_float(f.triple(light.get("intensity", 1.0),
                                                      f"{field}.intensity", lo=0.0))))
    return tuple(lights)


def _raster_from_dict(f: Fields, raster: dict) -> Raster:
    f.known_keys(raster, "raster", RASTER_KEYS)
    mode = f.choice(raster.get("mode", "hard"), "raster.mode", RASTER_MODES)
    sigma = f.number(raster.get("sigma", 1e-4), "raster.sigma", lo=0.0, lo_open=True)
    gamma = f.number(raster.get("gamma", 1e-4), "raster.gamma", lo=0.0, lo_open=True)
    fpp = f.integer(raster.get("faces_per_pixel", 8), "raster.faces_per_pixel", lo=1,
                    hi=MAX_FACES_PER_PIXEL)
    n = f.integer(raster.get("supersampling", 1), "raster.supersampling", lo=1,
                  hi=MAX_SUPERSAMPLING)
    return Raster(sigma=_float(sigma), gamma=_float(gamma), mode=mode, faces_per_pixel=fpp,
                  supersampling=n)


def _camera_from_dict(f: Fields, cam: dict) -> Camera:
    f.known_keys(cam, "camera", CAMERA_KEYS)
    for key in ("eye", "target"):
        if key not in cam:
            f.fail(f"camera.{key}", "missing; a camera needs eye and target (3 numbers each)")
    eye = f.triple(cam["eye"], "camera.eye")
    target = f.triple(cam["target"], "camera.target")
    up = f.triple(cam.get("up", [0.0, 1.0, 0.0]), "camera.up")
    projection = f.choice(cam.get("projection", "perspective"), "camera.projection", PROJECTIONS)
    fov = f.number(cam.get("fov_y_deg", 45.0), "camera.fov_y_deg", lo=0.0, hi=180.0,
                   lo_open=True, hi_open=True)
    if projection == "orthographic" and "ortho_height" not in cam:
        f.fail("camera.ortho_height", "missing; an orthographic projection needs the height of "
               "its view window (a number > 0)")
    ortho_height = f.number(cam.get("ortho_height", 2.0), "camera.ortho_height", lo=0.0,
                            lo_open=True)
    perspective = projection == "perspective"
    near = f.number(cam.get("near", 0.1), "camera.near", lo=0.0, lo_open=perspective)
    far = f.number(cam.get("far", 100.0), "camera.far", lo=0.0, lo_open=True)
    if near >= far:
        f.fail("camera.near", f"{near:g} is not less than camera.far ({far:g}); near must be "
               "less than far")
    check_camera_geometry(f, eye, target, up)
    return Camera(eye=_float(eye), target=_float(target), up=_float(up), fov_y_deg=_float(fov),
                  ortho_height=_float(ortho_height), near=_float(near), far=_float(far),
                  projection=projection)


def _object_from_dict(f: Fields, obj: dict, field: str, base: str) -> SceneObject:
    from .mesh import load_mesh  # local import: mesh loading pulls in trimesh

    f.known_keys(obj, field, OBJECT_KEYS)
    if "mesh" not in obj:
        f.fail(f"{field}.mesh", "missing; an object needs a mesh file path (OBJ or PLY)")
    mesh_path = obj["mesh"]
    if not isinstance(mesh_path, str) or not mesh_path:
        f.fail(f"{field}.mesh", f"expected a mesh file path (a string), got {short(mesh_path)}")
    full = mesh_path if os.path.isabs(mesh_path) else os.path.join(base, mesh_path)
    mat = f.obj(obj.get("material", {}), f"{field}.material")
    f.known_keys(mat, f"{field}.material", MATERIAL_KEYS)
    model = f.choice(mat.get("specular_model", "phong"), f"{field}.material.specular_model",
                     SPECULAR_MODELS)
    try:
        data = load_mesh(full)
    except DiffphongError as exc:
        raise DiffphongError(f"{f.path}: {field}.mesh: {exc}") from None
    defaults = {"ambient": 0.0, "diffuse": 0.0, "specular": 0.0, "shininess": 1.0}
    values = {key: material_value(f, mat.get(key, default), f"{field}.material", key, base, data)
              for key, default in defaults.items()}
    material = Material(**{key: value if isinstance(value, (Texture, VertexColors))
                           else _float(value) for key, value in values.items()},
                        specular_model=model)
    used = [v for v in values.values() if isinstance(v, (Texture, VertexColors))]
    mesh = Mesh(vertices=_float(data.vertices),
                normals=None if data.normals is None else _float(data.normals),
                faces=np.asarray(data.faces, np.int32), path=os.path.abspath(full),
                uv=None if data.uv is None or not any(isinstance(v, Texture) for v in used)
                else _float(data.uv),
                colors=None if data.colors is None or not any(isinstance(v, VertexColors)
                                                              for v in used)
                else _float(data.colors))
    return SceneObject(mesh=mesh, material=material)


# the JSON writer (diffphong/scene_save.py), here too, where the reader is
from .scene_save import save_scene, scene_to_dict  # noqa: E402, F401
