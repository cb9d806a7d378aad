"""Textures and vertex colours (SCENE_FORMAT.md, "Textures and vertex colours").

A material's `ambient`, `diffuse`, `specular` or `shininess` is a constant (an array leaf, as
in the lecture's model), a `Texture` (its texels are leaves: fit them, differentiate them) or,
for the colours, `VertexColors` (the mesh's `colors`, leaves of the mesh). Which kind a value
is fixes code, so it is part of the pytree structure; a scene with constants alone traces
exactly the program it traced before textures existed.

Lookups follow the page: texel (row i, column j) of a Wt x Ht texture is centred at
u = (j + 0.5) / Wt, v = 1 - (i + 0.5) / Ht (row 0 is the top row of the file, v points up);
u and v are clamped to the centres of the edge texels, then the four nearest texels are
blended bilinearly.
"""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .errors import DiffphongError
from .validate import Fields, short

#: Material keys whose value may be a texture; the colours may be vertex colours too.
COLOUR_KEYS = ("ambient", "diffuse", "specular")
TEXTURE_KEYS = COLOUR_KEYS + ("shininess",)


def _texels(x):
    """Texels as a float leaf: JAX arrays (traced or batched) as they are, others converted."""
    return x if isinstance(x, jax.Array) else jnp.asarray(x, dtype=jnp.result_type(float))


def _path(path) -> str:
    from .scene import MeshPath  # a path that compares equal to every other path

    return MeshPath(os.fspath(path))


class Texture(eqx.Module):
    """A texture map: `texels` (Ht, Wt, C), linear values, row 0 the top row of the image file
    (C = 3 for a colour, 1 for shininess). `path` is the file it came from (metadata for
    saving; every path compares equal, so two files of one shape share a compiled program)."""
    texels: Float[Array, "Ht Wt C"] = eqx.field(converter=_texels)
    path: str = eqx.field(static=True, default="", converter=_path)


class VertexColors(eqx.Module):
    """The value is the mesh's vertex colours (`Mesh.colors`, linear RGB per vertex)."""


def is_varying(value) -> bool:
    """Whether a material value varies over the surface (a texture or vertex colours)."""
    return isinstance(value, (Texture, VertexColors))


def sample(texels: Float[Array, "Ht Wt C"], uv: Float[Array, "... 2"]) -> Float[Array, "... C"]:
    """Bilinear lookup of `texels` at texture coordinates `uv`, clamped to the edge texels'
    centres. Differentiable in the texels (and in uv between texel centres)."""
    index, weight = bilinear_taps(texels.shape[:2], uv)
    flat = texels.reshape(-1, texels.shape[-1])
    return jnp.sum(flat[index] * weight[..., None], axis=-2)


def bilinear_taps(shape: tuple[int, int], uv: np.ndarray | Array):
    """The four texels a lookup at `uv` blends and their weights: flat texel indices
    (row-major, (..., 4) int32) and weights (..., 4) that sum to 1 (what `sample` computes,
    as a sparse row; the texture fitter builds its normal equations from them)."""
    ht, wt = shape
    x = jnp.clip(uv[..., 0] * wt - 0.5, 0.0, wt - 1.0)
    y = jnp.clip((1.0 - uv[..., 1]) * ht - 0.5, 0.0, ht - 1.0)
    j0 = jnp.clip(jnp.floor(x), 0, max(wt - 2, 0)).astype(jnp.int32)
    i0 = jnp.clip(jnp.floor(y), 0, max(ht - 2, 0)).astype(jnp.int32)
    fx, fy = x - j0, y - i0
    j1, i1 = jnp.minimum(j0 + 1, wt - 1), jnp.minimum(i0 + 1, ht - 1)
    index = jnp.stack([i0 * wt + j0, i0 * wt + j1, i1 * wt + j0, i1 * wt + j1], -1)
    weight = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return index, weight


# ----------------------------------------------------------------------------- files


def read_texture(path: str, linear: bool) -> np.ndarray:
    """A texture file as float (Ht, Wt, 3): through OpenImageIO, PNG/JPEG decoded from sRGB
    unless `linear` (a shininess map is read as stored)."""
    from .images import read_image

    return read_image(path, decode_srgb=not linear, dtype=np.float64)


def material_value(f: Fields, value, field: str, key: str, base: str, mesh) -> object:
    """A material's `key` from the scene file: a constant (triple or number), a `Texture`
    (`{"texture": "file"}`, relative to the scene's folder) or `VertexColors`
    (`{"vertex_colors": true}`). `mesh` (a `MeshData`) must carry texture coordinates or
    colours for them. Returns NumPy values for constants, to be converted by the caller."""
    where = f"{field}.{key}"
    if not isinstance(value, dict):
        if key == "shininess":
            return f.number(value, where, lo=0.0, lo_open=True)
        return f.triple(value, where, lo=0.0)
    f.known_keys(value, where, ("texture", "vertex_colors"))
    if "texture" in value and "vertex_colors" in value:
        f.fail(where, "gives both texture and vertex_colors; give one")
    if "vertex_colors" in value:
        if key not in COLOUR_KEYS:
            f.fail(where, f"vertex colours are colours; {key} can be a number or a texture")
        if value["vertex_colors"] is not True:
            f.fail(f"{where}.vertex_colors", f"expected true, got {short(value['vertex_colors'])}")
        if mesh.colors is None:
            f.fail(where, f"vertex_colors, but the mesh {mesh.path} has no vertex colours "
                   "(PLY red green blue)")
        return VertexColors()
    if "texture" not in value:
        f.fail(where, "expected a number, a triple, {\"texture\": \"file\"} or "
               f"{{\"vertex_colors\": true}}, got {short(value)}")
    name = value["texture"]
    if not isinstance(name, str) or not name:
        f.fail(f"{where}.texture", f"expected an image file path (a string), got {short(name)}")
    if mesh.uv is None:
        f.fail(where, f"a texture, but the mesh {mesh.path} has no texture coordinates (OBJ vt "
               "in its faces, PLY u v)")
    full = name if os.path.isabs(name) else os.path.join(base, name)
    try:
        texels = read_texture(full, linear=key == "shininess")
    except DiffphongError as exc:
        raise DiffphongError(f"{f.path}: {where}.texture: {exc}") from None
    if key == "shininess":
        texels = texels[..., :1]
    if not np.all(np.isfinite(texels)):
        f.fail(f"{where}.texture", f"{full}: holds values that are not finite")
    if key == "shininess" and not np.all(texels > 0):
        f.fail(f"{where}.texture", f"{full}: a shininess texture must be > 0 everywhere; its "
               f"smallest value is {float(texels.min()):g}")
    if key != "shininess" and not np.all(texels >= 0):
        f.fail(f"{where}.texture", f"{full}: reflectances must be >= 0; its smallest value is "
               f"{float(texels.min()):g}")
    return Texture(np.asarray(texels), os.path.abspath(full))


def texture_file_name(scene_path: str, object_index: int, key: str) -> str:
    """Where `save_scene` writes an object's texture: beside the scene, linear EXR."""
    stem = os.path.splitext(os.path.basename(scene_path))[0]
    return os.path.join(os.path.dirname(os.path.abspath(scene_path)),
                        f"{stem}.objects{object_index}.{key}.exr")


def write_texture(path: str, texture: Texture) -> None:
    """A texture's texels as a linear EXR (atomically; a 1-channel map as grey)."""
    from .images import write_image

    texels = np.asarray(texture.texels, np.float32)
    write_image(path, texels[..., 0] if texels.shape[-1] == 1 else texels)
