"""Mitsuba 3 as a source of target images, and the diffphong scene that matches it.

SCENE_FORMAT.md, "Matching a physically based renderer": a Mitsuba `diffuse` BSDF of
reflectance rho under a `point` emitter of intensity I (`direct` integrator, box filter)
renders `rho I / pi * max(N.L, 0) * visibility / d^2`. That is this project's model with
`diffuse = rho`, `intensity = I / pi`, `attenuation {"quadratic": 1}`, no specular term and no
ambient light, the same vertex normals (written into the mesh file that both renderers read),
and supersampling for the box filter's average over the pixel. This module writes such a mesh
file, renders the Mitsuba image and builds the matching scene (of one mesh, or of several with
shadows: a ball on the ground); `examples/fit_mitsuba.py` and `examples/fit_mitsuba_shadow.py`
fit one to the other.

Mitsuba is optional (`pip install -e ".[bench]"`). Its `llvm_ad_rgb` variant needs an LLVM
shared library: drjit 1.5 fails on its first kernel with LLVM 14 (Debian 12's default), so
`import_mitsuba` points `DRJIT_LIBLLVM_PATH` at the newest libLLVM it finds unless it is set
(`apt-get install -y libllvm19` on Debian).
"""

from __future__ import annotations

import glob
import math
import os
import re

import numpy as np

#: where LLVM shared libraries live on Debian/Ubuntu (and in LLVM's own packages)
_LLVM_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
               "/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*")
#: how to get what is missing, for the messages of MitsubaUnavailable
INSTALL = ('pip install -e ".[bench]" (Mitsuba 3), and an LLVM of version 19 or later '
           "(Debian: apt-get install -y libllvm19; DRJIT_LIBLLVM_PATH names the library)")


class MitsubaUnavailable(RuntimeError):
    """Mitsuba 3 or its LLVM backend cannot be used here; the message says why and how to
    install them."""


def newest_llvm() -> str | None:
    """The libLLVM shared library of the highest major version found (None: none found)."""
    best, best_version = None, -1
    for path in sorted({p for g in _LLVM_GLOBS for p in glob.glob(g)}):
        match = re.search(r"libLLVM(?:-(\d+)|\.so\.(\d+))", os.path.basename(path)) or \
            re.search(r"llvm-(\d+)", path)
        version = int(next(g for g in match.groups() if g)) if match else -1
        if version > best_version:
            best, best_version = path, version
    return best


def import_mitsuba():
    """(mitsuba, drjit) with the `llvm_ad_rgb` variant set, or raises MitsubaUnavailable.

    A trial render of one pixel compiles a kernel: an old LLVM fails there, not at import."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        found = newest_llvm()
        if found:
            os.environ["DRJIT_LIBLLVM_PATH"] = found
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as exc:
        raise MitsubaUnavailable(f"Mitsuba 3 is not installed ({exc}); {INSTALL}") from None
    try:
        mi.set_variant("llvm_ad_rgb")
        mi.set_log_level(mi.LogLevel.Error)
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"}, "sensor": {
            "type": "perspective", "film": {"type": "hdrfilm", "width": 1, "height": 1}}})
        np.asarray(mi.render(scene, spp=1))
    except Exception as exc:  # noqa: BLE001 - whatever drjit raises, say why and what to do
        library = os.environ.get("DRJIT_LIBLLVM_PATH", "none found")
        raise MitsubaUnavailable(f"Mitsuba's llvm_ad_rgb variant does not run ({exc}; "
                                 f"DRJIT_LIBLLVM_PATH: {library}); {INSTALL}") from None
    return mi, dr


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """SCENE_FORMAT.md's vertex normals: the normalized sum of the unnormalized normals of the
    faces that share each vertex."""
    v = vertices[faces]
    face_normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    sums = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(sums, faces[:, corner], face_normals)
    return sums / np.linalg.norm(sums, axis=1, keepdims=True)


def write_ply(path: str, vertices, faces, normals=None) -> str:
    """A binary PLY (float32 positions and normals, int32 triangles) that Mitsuba and
    diffphong both read: the vertex normals (`vertex_normals` by default) travel in the file,
    so that both renderers shade with the same ones, rounded the same way."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int32)
    normals = vertex_normals(vertices, faces) if normals is None else np.asarray(normals)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(vertices)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    vertex_rows = np.concatenate([vertices, normals], 1).astype("<f4")
    face_rows = np.zeros(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_rows["n"], face_rows["v"] = 3, faces
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vertex_rows.tobytes())
        fh.write(face_rows.tobytes())
    return path


def _look_at(mi, eye, target, up):
    t = mi.ScalarTransform4f
    try:
        return t().look_at(origin=list(eye), target=list(target), up=list(up))
    except TypeError:  # Mitsuba before 3.5: a static method
        return t.look_at(origin=list(eye), target=list(target), up=list(up))


def _objects(mesh_path, reflectance) -> list:
    """[(mesh file, reflectance)]: one mesh file and its reflectance, or a list of
    (file, reflectance) pairs as `mesh_path` (then `reflectance` is None)."""
    if isinstance(mesh_path, (str, os.PathLike)):
        if reflectance is None:
            raise ValueError("render_target / matching_scene: give the mesh's reflectance")
        return [(mesh_path, reflectance)]
    if reflectance is not None:
        raise ValueError("render_target / matching_scene: with several meshes give each its "
                         "reflectance in the (file, reflectance) pairs, not `reflectance`")
    return [(path, rho) for path, rho in mesh_path]


def render_target(mesh_path, *, reflectance=None, light_position, intensity,
                  eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                  fov_y_deg: float = 45.0, width: int = 96, height: int = 96, spp: int = 256,
                  seed: int = 0) -> np.ndarray:
    """Mitsuba 3's image (H, W, 3 linear RGB, float32) of the mesh file with a `diffuse` BSDF
    of `reflectance` under a `point` emitter of `intensity` at `light_position`, seen by a
    perspective camera (world space, look-at as in SCENE_FORMAT.md, `fov_y_deg` the full
    vertical angle), `direct` integrator, box pixel filter, `spp` independent samples a pixel.
    `mesh_path` may instead be a list of (mesh file, reflectance) pairs: several diffuse
    meshes (Mitsuba's shadow rays see all of them)."""
    mi, _ = import_mitsuba()
    meshes = {f"mesh{i}" if i else "mesh": {
        "type": "ply", "filename": os.path.abspath(path), "bsdf": {
            "type": "diffuse", "reflectance": {"type": "rgb", "value": [
                float(x) for x in np.broadcast_to(rho, 3)]}}}
        for i, (path, rho) in enumerate(_objects(mesh_path, reflectance))}
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": float(fov_y_deg), "fov_axis": "y",
                   "near_clip": 0.01, "far_clip": 1000.0,
                   "to_world": _look_at(mi, eye, target, up),
                   "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": int(spp)}},
        "light": {"type": "point", "position": [float(x) for x in light_position],
                  "intensity": {"type": "rgb", "value": [float(x) for x in np.broadcast_to(
                      intensity, 3)]}},
        **meshes,
    })
    return np.asarray(mi.render(scene, spp=int(spp), seed=int(seed)), np.float32)


def matching_scene(mesh_file, *, reflectance=None, light_position, intensity,
                   eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                   fov_y_deg: float = 45.0, width: int = 96, height: int = 96,
                   supersampling: int = 4, shadows: bool = False) -> dict:
    """The scene file (a dict, SCENE_FORMAT.md) of this model that renders what
    `render_target` renders with the same arguments: diffuse = rho, intensity = I / pi,
    the inverse square law, no specular term, no ambient light, and `supersampling` x
    `supersampling` samples a pixel for the box filter. `mesh_file` (or each file of a list
    of (file, reflectance) pairs) is relative to the folder the scene file will be written
    to. `shadows`: the page's hard shadows with their default bias (Mitsuba has them always;
    off, a scene that shadows itself or another object differs from Mitsuba's image)."""
    data = {
        "image": {"width": int(width), "height": int(height), "background": 0.0},
        "camera": {"eye": list(map(float, eye)), "target": list(map(float, target)),
                   "up": list(map(float, up)), "projection": "perspective",
                   "fov_y_deg": float(fov_y_deg), "near": 0.01, "far": 1000.0},
        "ambient_light": 0.0,
        "lights": [{"position": [float(x) for x in light_position],
                    "intensity": [float(x) / math.pi for x in np.broadcast_to(intensity, 3)]}],
        "attenuation": {"quadratic": 1.0},
        "shading": "phong",
        "raster": {"mode": "hard", "supersampling": int(supersampling)},
        "objects": [{"mesh": str(path), "material": {
            "ambient": 0.0, "diffuse": [float(x) for x in np.broadcast_to(rho, 3)],
            "specular": 0.0, "shininess": 1.0}} for path, rho in _objects(mesh_file, reflectance)],
    }
    if shadows:
        data["shadows"] = {}
    return data
