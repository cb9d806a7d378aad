"""The Phong model with distance attenuation, and the flat / Gouraud / per-pixel modes.

The extensions of SCENE_FORMAT.md ("Beyond the lecture's model") are static switches here:
the general attenuation `c + l d + q d^2` only where `scene.attenuation` is set, the Blinn lobe
only for materials whose `specular_model` is "blinn"; a scene without them traces exactly the
lecture's model.

All inputs are world space. Everything here is differentiable in the material, the lights,
k, the ambient light, the camera and the vertices.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import shadows
from .textures import TEXTURE_KEYS, Texture, VertexColors, is_varying, sample
from .camera import view_direction
from .numerics import safe_norm, safe_normalize, safe_pow
from .raster import Fragments
from .scene import Scene

#: d + k is kept at least this large, so that a light on the surface with k = 0 stays finite
MIN_DISTANCE = 1e-6


class Geometry(eqx.Module):
    """The scene's meshes concatenated (world space). Index arrays carry no gradient; the
    object ids follow from the meshes' (padded) sizes, so they are constants of a size class."""
    vertices: Float[Array, "V 3"]
    vertex_normals: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    face_object: Int[Array, " F"]
    vertex_object: Int[Array, " V"]
    uv: Float[Array, "F 3 2"] | None = None
    colors: Float[Array, "V 3"] | None = None


def _uses(scene: Scene, kind) -> bool:
    """Whether some material of the scene has a value of `kind` (Texture, VertexColors)."""
    return any(isinstance(getattr(o.material, key), kind)
               for o in scene.objects for key in TEXTURE_KEYS)


def face_normals_unnormalized(vertices: Array, faces: Array) -> Array:
    v = vertices[faces]
    return jnp.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def computed_vertex_normals(vertices: Array, faces: Array) -> Array:
    """Normalized sum of the unnormalized normals of the faces sharing each vertex."""
    fn = face_normals_unnormalized(vertices, faces)
    acc = jnp.zeros_like(vertices).at[faces.reshape(-1)].add(jnp.repeat(fn, 3, axis=0))
    return safe_normalize(acc)


def scene_geometry(scene: Scene) -> Geometry:
    verts, normals, faces, face_obj, vert_obj, uvs, colors = [], [], [], [], [], [], []
    textured, coloured = _uses(scene, Texture), _uses(scene, VertexColors)
    offset = 0
    for i, obj in enumerate(scene.objects):
        mesh = obj.mesh
        if textured:  # objects without texture coordinates never sample a texture
            uvs.append(mesh.uv if mesh.uv is not None else
                       jnp.zeros(mesh.faces.shape[:-1] + (3, 2), mesh.vertices.dtype))
        if coloured:
            colors.append(mesh.colors if mesh.colors is not None else
                          jnp.zeros_like(mesh.vertices))
        f = jnp.asarray(mesh.faces, jnp.int32)
        n = mesh.normals if mesh.normals is not None else computed_vertex_normals(mesh.vertices, f)
        verts.append(mesh.vertices)
        normals.append(safe_normalize(n))
        faces.append(f + offset)
        face_obj.append(np.full(mesh.faces.shape[0], i, np.int32))
        vert_obj.append(np.full(mesh.vertices.shape[0], i, np.int32))
        offset += mesh.vertices.shape[0]
    return Geometry(vertices=jnp.concatenate(verts), vertex_normals=jnp.concatenate(normals),
                    faces=jnp.concatenate(faces), face_object=jnp.asarray(np.concatenate(face_obj)),
                    vertex_object=jnp.asarray(np.concatenate(vert_obj)),
                    uv=jnp.concatenate(uvs) if textured else None,
                    colors=jnp.concatenate(colors) if coloured else None)


def _material_arrays(scene: Scene, object_index: Array, uv: Array | None = None,
                     colors: Array | None = None):
    """Per-point ambient, diffuse, specular (..., 3) and shininess (...) of the given objects,
    textures sampled at the points' texture coordinates `uv` (..., 2) and vertex colours
    taken from the points' `colors` (..., 3)."""
    mats = [o.material for o in scene.objects]
    if any(is_varying(getattr(m, key)) for m in mats for key in TEXTURE_KEYS):
        return tuple(_varying_values(mats, key, object_index, uv, colors)
                     for key in TEXTURE_KEYS)
    if len(mats) == 1:
        m = mats[0]
        shape = object_index.shape
        return (jnp.broadcast_to(m.ambient, shape + (3,)), jnp.broadcast_to(m.diffuse, shape + (3,)),
                jnp.broadcast_to(m.specular, shape + (3,)), jnp.broadcast_to(m.shininess, shape))
    stack = lambda name: jnp.stack([getattr(m, name) for m in mats])[object_index]
    return stack("ambient"), stack("diffuse"), stack("specular"), stack("shininess")


def _varying_values(mats, key: str, object_index: Array, uv, colors) -> Array:
    """One material key at every point: each object's constant, texture lookup or vertex
    colour, chosen by the point's object."""
    shape = object_index.shape + (() if key == "shininess" else (3,))

    def value(m):
        v = getattr(m, key)
        if isinstance(v, Texture):
            looked_up = sample(v.texels, uv)
            return looked_up[..., 0] if key == "shininess" else looked_up
        if isinstance(v, VertexColors):
            return colors
        return jnp.broadcast_to(v, shape)

    out = value(mats[0])
    for index, m in enumerate(mats[1:], start=1):
        mask = object_index == index
        out = jnp.where(mask if key == "shininess" else mask[..., None], value(m), out)
    return out


def _specular_base(scene: Scene, normals: Array, l_dir: Array, n_dot_l: Array,
                   view_dirs: Array, object_index: Array) -> Array:
    """The base of the specular power (..., 1): R.V (Phong) or N.H (Blinn) by each object's
    `specular_model`. Only the lobes that some object uses are traced."""
    models = [o.material.specular_model for o in scene.objects]
    if "blinn" in models:
        half = safe_normalize(l_dir + view_dirs)  # 0 (so no highlight) where L = -V
        n_dot_h = jnp.sum(normals * half, -1, keepdims=True)
        if "phong" not in models:
            return n_dot_h
    r = 2.0 * n_dot_l * normals - l_dir
    r_dot_v = jnp.sum(r * view_dirs, -1, keepdims=True)
    if "blinn" not in models:
        return r_dot_v
    blinn = jnp.asarray(np.array([m == "blinn" for m in models]))[object_index]
    return jnp.where(blinn[..., None], n_dot_h, r_dot_v)


def _attenuated(scene: Scene, term: Array, d: Array) -> Array:
    """term divided by the scene's attenuation at distance d (none: term as it is)."""
    if scene.attenuation is not None:
        a = scene.attenuation
        return term / jnp.maximum(a.constant + d * (a.linear + d * a.quadratic), MIN_DISTANCE)
    if scene.attenuation_k is not None:
        return term / jnp.maximum(d + scene.attenuation_k, MIN_DISTANCE)
    return term


def phong(scene: Scene, points: Array, normals: Array, view_dirs: Array, object_index: Array,
          visibility: list[Array] | None = None, uv: Array | None = None,
          colors: Array | None = None) -> Array:
    """The attenuated Phong model of SCENE_FORMAT.md at points (..., 3) with unit normals and V.
    `visibility`: per light, (..., 1) factors of its diffuse and specular terms (shadows);
    `uv` (..., 2) and `colors` (..., 3): the points' texture coordinates and vertex colours,
    where the scene's materials use them."""
    ambient, diffuse, specular, shininess = _material_arrays(scene, object_index, uv, colors)
    colour = scene.ambient_light * ambient
    for index, light in enumerate(scene.lights):
        to_light = light.position - points
        d = safe_norm(to_light, keepdims=True)
        l_dir = safe_normalize(to_light)
        n_dot_l = jnp.sum(normals * l_dir, -1, keepdims=True)
        base = _specular_base(scene, normals, l_dir, n_dot_l, view_dirs, object_index)
        lit = n_dot_l > 0
        term = light.intensity * diffuse * jnp.maximum(n_dot_l, 0.0)
        spec = light.intensity * specular * safe_pow(base, shininess[..., None])
        term = term + jnp.where(lit, spec, 0.0)
        if visibility is not None:
            term = term * visibility[index]
        colour = colour + _attenuated(scene, term, d)
    return colour


def _shaded(scene: Scene, geometry: Geometry, points: Array, normals: Array, object_index: Array,
            valid: Array | None, needs: list, uv: Array | None = None,
            colors: Array | None = None, faces: Array | None = None) -> Array:
    """`phong` at the points, with each light's visibility where the scene has shadows (the
    shadow binning's needs appended to `needs`; `faces`: the triangle of each point, where
    it lies on one)."""
    visibility = None
    if scene.shadows is not None:
        if valid is None:  # every vertex or face centroid
            valid = jnp.ones(points.shape[:-1], bool)
        visibility, need = shadows.visibilities(scene, geometry, points, valid, normals, faces)
        needs.append(need)
    return phong(scene, points, normals, view_direction(scene.camera, points), object_index,
                 visibility, uv, colors)


def shade_with_needs(scene: Scene, geometry: Geometry, fragments: Fragments):
    """Colour of every fragment by the scene's shading mode (invalid fragments: arbitrary),
    and what the shadow binning needed ((pairs, wide, slots, near); None without shadows)."""
    corners = geometry.faces[fragments.face]  # (H, W, K, 3)
    obj = geometry.face_object[fragments.face]
    b = fragments.bary[..., None]
    needs = []
    uv, vc = geometry.uv, geometry.colors
    if scene.shading == "phong":  # the material per pixel, perspective-correct (bary: world)
        p = jnp.sum(b * geometry.vertices[corners], -2)
        n = safe_normalize(jnp.sum(b * geometry.vertex_normals[corners], -2))
        colours = _shaded(scene, geometry, p, n, obj, fragments.valid, needs,
                          None if uv is None else jnp.sum(b * uv[fragments.face], -2),
                          None if vc is None else jnp.sum(b * vc[corners], -2), fragments.face)
    elif scene.shading == "gouraud" and uv is not None:  # at each face corner: its own uv
        f = geometry.faces
        cc = _shaded(scene, geometry, geometry.vertices[f], geometry.vertex_normals[f],
                     jnp.broadcast_to(geometry.face_object[:, None], f.shape), None, needs,
                     uv, None if vc is None else vc[f])
        colours = jnp.sum(b * cc[fragments.face], -2)
    elif scene.shading == "gouraud":
        v = geometry.vertices
        vcol = _shaded(scene, geometry, v, geometry.vertex_normals, geometry.vertex_object,
                       None, needs, None, vc)
        colours = jnp.sum(b * vcol[corners], -2)
    else:  # at the centroid, with the mean of the corners' coordinates and colours
        v = geometry.vertices[geometry.faces]
        centroid = jnp.mean(v, axis=1)
        normal = safe_normalize(face_normals_unnormalized(geometry.vertices, geometry.faces))
        fc = _shaded(scene, geometry, centroid, normal, geometry.face_object,
                     None, needs, None if uv is None else jnp.mean(uv, axis=1),
                     None if vc is None else jnp.mean(vc[geometry.faces], axis=1),
                     jnp.arange(geometry.faces.shape[0]))
        colours = fc[fragments.face]
    return colours, (needs[0] if needs else None)


def shade(scene: Scene, geometry: Geometry, fragments: Fragments) -> Float[Array, "H W K 3"]:
    """Colour of every fragment by the scene's shading mode (invalid fragments: arbitrary).
    A shadow binning overflow here (no capacities to grow) stops with an error."""
    colours, needs = shade_with_needs(scene, geometry, fragments)
    if needs is not None:
        colours = eqx.error_if(colours, shadows.overflowed(needs, scene, geometry.faces.shape[0]),
                               shadows.OVERFLOW_MESSAGE)
    return colours
