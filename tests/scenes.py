"""Small procedural meshes (NumPy), an OBJ writer and scene-dict builders for the tests.

Meshes are outward-facing with counter-clockwise winding seen from outside, shared
vertices (no seams, no degenerate faces), and at most a few hundred faces, so that the
brute-force reference stays fast.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np


# --------------------------------------------------------------------------- meshes


def _orient_outward(vertices, faces, outward_of):
    """Flip each face whose normal points against ``outward_of(centroid)``."""
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.sum(normal * outward_of(tri.mean(1)), -1) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces


def icosphere(subdivisions: int = 2, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    """Icosphere with 20 * 4**subdivisions faces (320 at 2)."""
    t = (1 + math.sqrt(5)) / 2
    vertices = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
                (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    vertices = [np.asarray(v, float) / np.linalg.norm(v) for v in vertices]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9),
             (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2),
             (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
             (8, 6, 7), (9, 8, 1)]
    for _ in range(subdivisions):
        midpoints: dict[tuple[int, int], int] = {}

        def midpoint(a, b):
            key = (min(a, b), max(a, b))
            if key not in midpoints:
                m = vertices[a] + vertices[b]
                vertices.append(m / np.linalg.norm(m))
                midpoints[key] = len(vertices) - 1
            return midpoints[key]

        new_faces = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new_faces
    unit = np.asarray(vertices)
    faces = _orient_outward(unit, np.asarray(faces), lambda c: c)
    return unit * radius + np.asarray(center, float), faces


def uv_sphere(n_lat: int = 8, n_lon: int = 12, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    """UV sphere with poles on the y axis: 2 * n_lon * (n_lat - 1) faces."""
    rings = []
    for i in range(1, n_lat):
        theta = math.pi * i / n_lat
        for j in range(n_lon):
            phi = 2 * math.pi * j / n_lon
            rings.append((math.sin(theta) * math.cos(phi), math.cos(theta),
                          math.sin(theta) * math.sin(phi)))
    unit = np.asarray([(0.0, 1.0, 0.0)] + rings + [(0.0, -1.0, 0.0)])
    north, south = 0, len(unit) - 1
    ring = lambda i, j: 1 + i * n_lon + j % n_lon
    faces = []
    for j in range(n_lon):
        faces.append((north, ring(0, j), ring(0, j + 1)))
        faces.append((south, ring(n_lat - 2, j + 1), ring(n_lat - 2, j)))
        for i in range(n_lat - 2):
            a, b = ring(i, j), ring(i, j + 1)
            c, d = ring(i + 1, j + 1), ring(i + 1, j)
            faces += [(a, d, c), (a, c, b)]
    faces = _orient_outward(unit, np.asarray(faces), lambda c: c)
    return unit * radius + np.asarray(center, float), faces


def torus(major: float = 0.8, minor: float = 0.3, n_major: int = 16, n_minor: int = 8):
    """Torus around the z axis, centred at the origin: 2 * n_major * n_minor faces."""
    u = 2 * np.pi * np.arange(n_major) / n_major
    v = 2 * np.pi * np.arange(n_minor) / n_minor
    uu, vv = np.meshgrid(u, v, indexing="ij")
    vertices = np.stack([(major + minor * np.cos(vv)) * np.cos(uu),
                         (major + minor * np.cos(vv)) * np.sin(uu),
                         minor * np.sin(vv)], -1).reshape(-1, 3)
    index = lambda i, j: (i % n_major) * n_minor + j % n_minor
    faces = []
    for i in range(n_major):
        for j in range(n_minor):
            a, b, c, d = index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1)
            faces += [(a, b, c), (a, c, d)]

    def outward(points):
        ring = points.copy()
        ring[:, 2] = 0
        ring = major * ring / np.linalg.norm(ring, axis=1, keepdims=True)
        return points - ring

    return vertices, _orient_outward(vertices, np.asarray(faces), outward)


def grid_plane(size: float = 2.0, cells: int = 4):
    """Square in the z = 0 plane, centred at the origin, facing +z: 2 * cells**2 faces."""
    x = np.linspace(-size / 2, size / 2, cells + 1)
    xx, yy = np.meshgrid(x, x, indexing="ij")
    vertices = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
    index = lambda i, j: i * (cells + 1) + j
    faces = []
    for i in range(cells):
        for j in range(cells):
            a, b, c, d = index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1)
            faces += [(a, b, c), (a, c, d)]
    return vertices, np.asarray(faces)


def rotation(axis, degrees: float) -> np.ndarray:
    """Rotation matrix (right-handed) about ``axis``."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = axis
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) * c + s * k + (1 - c) * np.outer(axis, axis)


def transformed(mesh, matrix=None, offset=(0.0, 0.0, 0.0)):
    vertices, faces = mesh[0], mesh[1]
    matrix = np.eye(3) if matrix is None else matrix
    return vertices @ matrix.T + np.asarray(offset, float), faces


def write_obj(path, vertices, faces, normals=None, style: str = "v") -> Path:
    """Write an OBJ. ``faces`` is (F, 3) or a list of polygons; ``normals`` (V, 3) are
    written as ``vn`` with the vertex's own index. ``style`` picks the corner form:
    "v", "v/vt", "v//vn" or "v/vt/vn" (vt are written as dummy (0, 0))."""
    path = Path(path)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(vertices, float).tolist()]
    if normals is not None:
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in np.asarray(normals, float).tolist()]
    if "vt" in style:
        lines.append("vt 0 0")
    forms = {"v": "{v}", "v/vt": "{v}/1", "v//vn": "{v}//{v}", "v/vt/vn": "{v}/1/{v}"}
    for face in faces:
        lines.append("f " + " ".join(forms[style].format(v=int(i) + 1) for i in face))
    path.write_text("\n".join(lines) + "\n")
    return path


def write_obj_uv(path, vertices, faces, uv, normals=None) -> Path:
    """Write an OBJ whose corners carry texture coordinates: ``uv`` (F, 3, 2) per face
    corner, written as one ``vt`` per distinct pair and ``f v/vt`` corners (``v/vt/vn``
    with ``normals`` (V, 3), each vertex its own ``vn``)."""
    path = Path(path)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(vertices, float).tolist()]
    if normals is not None:
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in np.asarray(normals, float).tolist()]
    index: dict[tuple[float, float], int] = {}
    corners = []
    for face_uv in np.asarray(uv, float).tolist():
        for pair in face_uv:
            if tuple(pair) not in index:
                index[tuple(pair)] = len(index) + 1
                lines.append(f"vt {pair[0]!r} {pair[1]!r}")
            corners.append(index[tuple(pair)])
    corners = np.asarray(corners).reshape(-1, 3)
    for face, ids in zip(np.asarray(faces).tolist(), corners.tolist()):
        if normals is None:
            lines.append("f " + " ".join(f"{v + 1}/{t}" for v, t in zip(face, ids)))
        else:
            lines.append("f " + " ".join(f"{v + 1}/{t}/{v + 1}" for v, t in zip(face, ids)))
    path.write_text("\n".join(lines) + "\n")
    return path


def write_ply(path, vertices, faces, *, normals=None, uv=None, colors=None, binary=True,
              uv_names=("u", "v")) -> Path:
    """Write a PLY (binary little-endian or ASCII) with per-vertex float32 x y z, optional
    nx ny nz, uv (V, 2) under ``uv_names``, and ``colors`` (V, 3): uint8 arrays as uchar
    red green blue (sRGB), float arrays as float (linear); faces as uchar/int lists."""
    path = Path(path)
    vertices = np.asarray(vertices, float)
    columns = [("x", "f4", vertices[:, 0]), ("y", "f4", vertices[:, 1]),
               ("z", "f4", vertices[:, 2])]
    if normals is not None:
        normals = np.asarray(normals, float)
        columns += [(n, "f4", normals[:, i]) for i, n in enumerate(("nx", "ny", "nz"))]
    if uv is not None:
        uv = np.asarray(uv, float)
        columns += [(uv_names[0], "f4", uv[:, 0]), (uv_names[1], "f4", uv[:, 1])]
    if colors is not None:
        colors = np.asarray(colors)
        kind = "u1" if colors.dtype == np.uint8 else "f4"
        columns += [(n, kind, colors[:, i]) for i, n in enumerate(("red", "green", "blue"))]
    names = {"f4": "float", "u1": "uchar"}
    faces = np.asarray(faces, dtype=np.int64)
    header = ["ply", "format " + ("binary_little_endian" if binary else "ascii") + " 1.0",
              f"element vertex {len(vertices)}"]
    header += [f"property {names[kind]} {name}" for name, kind, _ in columns]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices",
               "end_header"]
    text = "\n".join(header) + "\n"
    if binary:
        rows = np.zeros(len(vertices), dtype=[(name, "<" + kind) for name, kind, _ in columns])
        for name, _, values in columns:
            rows[name] = values
        face_rows = np.zeros(len(faces), dtype=[("n", "u1"), ("ids", "<i4", (3,))])
        face_rows["n"], face_rows["ids"] = 3, faces
        path.write_bytes(text.encode("ascii") + rows.tobytes() + face_rows.tobytes())
    else:
        text_of = lambda kind, x: repr(float(np.float32(x))) if kind == "f4" else str(int(x))
        lines = [" ".join(text_of(kind, values[v]) for _, kind, values in columns)
                 for v in range(len(vertices))]
        lines += ["3 " + " ".join(str(int(i)) for i in face) for face in faces]
        path.write_text(text + "\n".join(lines) + "\n")
    return path


def write_texture(path, texels) -> Path:
    """Write texels (Ht, Wt, C), row 0 the image's top row, through OpenImageIO: uint8
    arrays as 8-bit (for PNG: the stored sRGB codes), others as float32 (EXR)."""
    import OpenImageIO as oiio

    path = Path(path)
    texels = np.asarray(texels)
    texels = texels.reshape(texels.shape[0], texels.shape[1], -1)
    pixel_type = "uint8" if texels.dtype == np.uint8 else "float"
    if pixel_type == "float":
        texels = texels.astype(np.float32)
    output = oiio.ImageOutput.create(str(path))
    if output is None:
        raise RuntimeError(oiio.geterror())
    height, width, channels = texels.shape
    output.open(str(path), oiio.ImageSpec(width, height, channels, pixel_type))
    output.write_image(np.ascontiguousarray(texels))
    output.close()
    return path


def planar_uv(vertices, faces, scale=(0.5, 0.5), offset=(0.5, 0.5)) -> np.ndarray:
    """Texture coordinates per face corner (F, 3, 2) from the vertices' x and y:
    u = scale_u x + offset_u, v = scale_v y + offset_v."""
    xy = np.asarray(vertices, float)[np.asarray(faces)][..., :2]
    return xy * np.asarray(scale, float) + np.asarray(offset, float)


# --------------------------------------------------------------------------- scenes


def material(ambient=0.1, diffuse=(0.7, 0.5, 0.3), specular=0.4, shininess=20.0) -> dict:
    return {"ambient": ambient, "diffuse": diffuse, "specular": specular,
            "shininess": shininess}


def perspective_camera(eye=(0.0, 0.3, 3.5), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                       fov_y_deg=40.0, near=0.1, far=10.0) -> dict:
    return {"eye": list(eye), "target": list(target), "up": list(up),
            "projection": "perspective", "fov_y_deg": fov_y_deg, "near": near, "far": far}


def orthographic_camera(eye=(0.0, 0.3, 3.5), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                        ortho_height=2.6, near=0.1, far=10.0) -> dict:
    return {"eye": list(eye), "target": list(target), "up": list(up),
            "projection": "orthographic", "ortho_height": ortho_height,
            "near": near, "far": far}


def scene_dict(objects, *, width=48, height=40, background=(0.05, 0.1, 0.15), camera=None,
               lights=None, **top_level) -> dict:
    """A scene dict as in SCENE_FORMAT.md; ``objects`` is a list of (mesh file, material)."""
    scene = {
        "image": {"width": width, "height": height, "background": list(background)},
        "camera": camera if camera is not None else perspective_camera(),
        "ambient_light": 0.2,
        "lights": lights if lights is not None else [
            {"position": [2.0, 2.0, 3.0], "intensity": 4.0}],
        "attenuation_k": 1.0,
        "objects": [{"mesh": mesh, "material": mat} for mesh, mat in objects],
    }
    scene.update(top_level)
    return scene


def write_scene(folder, scene: dict, meshes: dict, name: str = "scene.json") -> Path:
    """Write each mesh ({file name: (vertices, faces[, normals])}) and the scene JSON into
    ``folder``; returns the scene file's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for file_name, mesh in meshes.items():
        write_obj(folder / file_name, *mesh)
    path = folder / name
    path.write_text(json.dumps(scene, indent=1))
    return path


def with_changes(scene: dict, **changes) -> dict:
    """A deep copy of ``scene`` with top-level keys replaced; ``camera__x`` / ``image__x`` /
    ``raster__x`` replace one field of that section."""
    scene = copy.deepcopy(scene)
    for key, value in changes.items():
        if "__" in key:
            section, field = key.split("__", 1)
            scene.setdefault(section, {})[field] = value
        else:
            scene[key] = value
    return scene


# --------------------------------------------------------------------------- comparison


def assert_matches_reference(image, reference, *, tolerance, max_fraction, median_max):
    """At most ``max_fraction`` of pixels differ (max over channels) by more than
    ``tolerance``, and the median abs difference is below ``median_max``."""
    assert image.shape == reference.shape
    difference = np.abs(image.astype(np.float64) - reference)
    per_pixel = difference.max(-1)
    fraction = (per_pixel > tolerance).mean()
    median = np.median(difference)
    worst = np.unravel_index(np.argmax(per_pixel), per_pixel.shape)
    message = (f"{fraction:.2%} of pixels off by > {tolerance} (allowed {max_fraction:.1%}), "
               f"median {median:.2e}; worst at {worst}: renderer {image[worst]}, "
               f"reference {reference[worst]}")
    assert fraction <= max_fraction, message
    assert median < median_max, message
