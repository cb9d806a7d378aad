"""A brute-force NumPy (float64) renderer written from shared/SCENE_FORMAT.md: the test oracle.

It shares no code with ``diffphong`` on purpose (it parses OBJ and PLY itself, decodes sRGB
itself and applies the page's defaults itself; images are read through OpenImageIO), so that
a bug can only hide if both sides make it independently. It is slow by design: every pixel
tests every face.

- ``render_hard``: rays through pixel centres, Moller-Trumbore against every face, depth
  window [near, far] and back-face culling applied per hit, nearest hit wins.
- ``render_soft``: SoftRas aggregation over every (near/far-clipped) triangle piece.

The page's "Beyond the lecture's model" extensions, from its text: the general attenuation
divisor ``c + l d + q d^2`` (``attenuation_k`` standing for c = k, l = 1), the Blinn lobe
``max(N.H, 0)^s`` with ``H = normalize(L + V)``, and supersampling: every pixel the mean of
n x n samples at ``x_ndc = 2 (j + (b + 0.5)/n) / width - 1``,
``y_ndc = 1 - 2 (i + (a + 0.5)/n) / height`` (both modes, each sample as a pixel centre is).
Textures and vertex colours: OBJ ``vt`` / PLY ``u v`` (``s t``, ``texture_u texture_v``) per
face corner, PLY ``red green blue`` (8-bit: sRGB decoded; float: linear), material values
``{"texture": file}`` (bilinear between texel centres, clamped to the edge texels' centres) and
``{"vertex_colors": true}``, evaluated where the model is (``shade``).

Frames: "world" is the scene's frame; "view" has x along r, y along u, looking along -z;
"screen" is NDC with x multiplied by the aspect ratio (a pixel is 2/height wide both ways).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BACKGROUND_EPS = 1e-10  # eps of the soft z-buffer's background term
COVERAGE_MIN = 1e-4  # a soft piece takes part only where its coverage exceeds this
OPAQUE_SUM = 30.0  # a soft visibility below exp(-OPAQUE_SUM) is 0 (the umbra)


# --------------------------------------------------------------------------- parsing


def triple(value) -> np.ndarray:
    """A colour / intensity: a triple, or a single number standing for a grey triple."""
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        return np.full(3, float(array))
    if array.shape != (3,):
        raise ValueError(f"expected a number or a triple, got {value!r}")
    return array


def _obj_index(field: str, count: int) -> int:
    index = int(field)
    resolved = index - 1 if index > 0 else count + index
    if not 0 <= resolved < count:
        raise ValueError(f"OBJ index {field} out of range (1..{count})")
    return resolved


@dataclass(frozen=True)
class MeshFile:
    """A mesh file as the page reads it.

    vertices (V, 3) world; faces (F, 3); file_normals (F, 3, 3) per corner (NaN where a
    corner has none) or None; uv (F, 3, 2) texture coordinates per corner (NaN where a corner
    has none) or None; colors (V, 3) linear RGB or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    file_normals: np.ndarray | None
    uv: np.ndarray | None = None
    colors: np.ndarray | None = None


def _fan(corners):
    return [(corners[0], corners[i], corners[i + 1]) for i in range(1, len(corners) - 1)]


def _per_corner(table: list, ids: list, width: int) -> np.ndarray | None:
    """Rows of ``table`` per face corner (index -1: NaN), or None where no corner has one."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1, 3)
    if not (ids >= 0).any():
        return None
    rows = np.concatenate([np.asarray(table, dtype=np.float64).reshape(-1, width),
                           np.full((1, width), np.nan)])
    return rows[ids]  # index -1 picks the NaN row


def read_obj(path) -> MeshFile:
    """``v``, ``vt`` (u v, a third value ignored), ``vn`` and ``f v[/vt[/vn]]`` records.

    Polygons are fanned (0, i, i+1). Corners without a ``vn`` get NaN normals (filled in
    from the faces by ``corner_normals``), corners without a ``vt`` NaN coordinates.
    """
    positions, texcoords, normals = [], [], []
    faces, uv_ids, normal_ids = [], [], []
    with open(path) as file:
        for line in file:
            fields = line.split("#", 1)[0].split()
            if not fields:
                continue
            if fields[0] == "v":
                positions.append([float(x) for x in fields[1:4]])
            elif fields[0] == "vt":
                texcoords.append([float(x) for x in fields[1:3]])
            elif fields[0] == "vn":
                normals.append([float(x) for x in fields[1:4]])
            elif fields[0] == "f":
                corners = [corner.split("/") for corner in fields[1:]]
                vids = [_obj_index(c[0], len(positions)) for c in corners]
                tids = [_obj_index(c[1], len(texcoords)) if len(c) >= 2 and c[1] else -1
                        for c in corners]
                nids = [_obj_index(c[2], len(normals)) if len(c) >= 3 and c[2] else -1
                        for c in corners]
                faces += _fan(vids)
                uv_ids += _fan(tids)
                normal_ids += _fan(nids)
    return MeshFile(vertices=np.asarray(positions, dtype=np.float64).reshape(-1, 3),
                    faces=np.asarray(faces, dtype=np.int64).reshape(-1, 3),
                    file_normals=_per_corner(normals, normal_ids, 3),
                    uv=_per_corner(texcoords, uv_ids, 2))


def load_obj(path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Positions (V, 3), triangles (F, 3) and per-corner file normals (F, 3, 3) or None."""
    mesh = read_obj(path)
    return mesh.vertices, mesh.faces, mesh.file_normals


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB transfer function's inverse (IEC 61966-2-1), for values in [0, 1]."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}
_PLY_UV_NAMES = (("u", "v"), ("s", "t"), ("texture_u", "texture_v"))


def _ply_header(data: bytes):
    """(format, elements, body offset); an element is (name, count, properties), a
    property (name, dtype string) or (name, (count dtype, item dtype)) for a list."""
    end = data.index(b"end_header")
    body = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii").splitlines()
    if lines[0].strip() != "ply":
        raise ValueError("not a PLY file")
    fmt, elements = None, []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and words[1] == "list":
            elements[-1][2].append((words[4], (_PLY_TYPES[words[2]], _PLY_TYPES[words[3]])))
        elif words[0] == "property":
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    return fmt, elements, body


def _ply_ascii(tokens, position, count, properties):
    """One element's rows from ASCII tokens: ({property: values}, new position)."""
    columns = {name: [] for name, _ in properties}
    for _ in range(count):
        for name, kind in properties:
            if isinstance(kind, tuple):
                n = int(tokens[position])
                columns[name].append([float(x) for x in tokens[position + 1:position + 1 + n]])
                position += 1 + n
            else:
                columns[name].append(float(tokens[position]))
                position += 1
    types = dict(properties)
    return {name: (values if isinstance(types[name], tuple) else np.asarray(values))
            for name, values in columns.items()}, position


def _ply_binary(data, offset, count, properties, order):
    """One element's rows from binary data: ({property: values}, new offset)."""
    if not any(isinstance(kind, tuple) for _, kind in properties):
        dtype = np.dtype([(name, order + kind) for name, kind in properties])
        rows = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        return {name: rows[name] for name, _ in properties}, offset + count * dtype.itemsize
    columns = {name: [] for name, _ in properties}
    for _ in range(count):
        for name, kind in properties:
            if isinstance(kind, tuple):
                count_type, item_type = np.dtype(order + kind[0]), np.dtype(order + kind[1])
                n = int(np.frombuffer(data, count_type, 1, offset)[0])
                offset += count_type.itemsize
                columns[name].append(np.frombuffer(data, item_type, n, offset).tolist())
                offset += n * item_type.itemsize
            else:
                value = np.dtype(order + kind)
                columns[name].append(np.frombuffer(data, value, 1, offset)[0])
                offset += value.itemsize
    types = dict(properties)
    return {name: (values if isinstance(types[name], tuple) else np.asarray(values))
            for name, values in columns.items()}, offset


def read_ply(path) -> MeshFile:
    """ASCII or binary PLY: vertex x y z, optional nx ny nz, u v (or s t, texture_u
    texture_v), red green blue (8-bit: sRGB, decoded; float: linear); face vertex_indices
    (or vertex_index) lists, fanned (0, i, i+1)."""
    data = Path(path).read_bytes()
    fmt, elements, offset = _ply_header(data)
    tokens = data[offset:].split() if fmt == "ascii" else None
    position, tables, types = 0, {}, {}
    for name, count, properties in elements:
        if fmt == "ascii":
            tables[name], position = _ply_ascii(tokens, position, count, properties)
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            order = "<" if fmt == "binary_little_endian" else ">"
            tables[name], offset = _ply_binary(data, offset, count, properties, order)
        else:
            raise ValueError(f"unknown PLY format {fmt!r}")
        types[name] = dict(properties)
    vertex, vertex_types = tables["vertex"], types["vertex"]
    vertices = np.stack([np.asarray(vertex[c], np.float64) for c in "xyz"], -1)
    lists = tables["face"].get("vertex_indices", tables["face"].get("vertex_index"))
    faces = np.asarray([t for polygon in lists for t in _fan([int(i) for i in polygon])],
                       dtype=np.int64).reshape(-1, 3)
    file_normals = None
    if all(c in vertex for c in ("nx", "ny", "nz")):
        file_normals = np.stack([np.asarray(vertex[c], np.float64)
                                 for c in ("nx", "ny", "nz")], -1)[faces]
    uv = None
    for u_name, v_name in _PLY_UV_NAMES:
        if u_name in vertex and v_name in vertex:
            uv = np.stack([np.asarray(vertex[u_name], np.float64),
                           np.asarray(vertex[v_name], np.float64)], -1)[faces]
            break
    colors = None
    if all(c in vertex for c in ("red", "green", "blue")):
        kinds = {vertex_types[c] for c in ("red", "green", "blue")}
        rgb = np.stack([np.asarray(vertex[c], np.float64) for c in ("red", "green", "blue")],
                       -1)
        if kinds == {"u1"}:
            colors = srgb_to_linear(rgb / 255.0)
        elif kinds <= {"f4", "f8"}:
            colors = rgb
        else:
            raise ValueError(f"PLY colours of types {sorted(kinds)}: neither 8-bit nor float")
    return MeshFile(vertices=vertices, faces=faces, file_normals=file_normals, uv=uv,
                    colors=colors)


def read_mesh(path) -> MeshFile:
    if Path(path).suffix.lower() == ".ply":
        return read_ply(path)
    return read_obj(path)


def face_normals_unnormalized(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    return np.cross(v1 - v0, v2 - v0)


def normalize(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Normalized sum of the unnormalized normals of the faces sharing each vertex."""
    sums = np.zeros_like(vertices)
    face_normals = face_normals_unnormalized(vertices, faces)
    for corner in range(3):
        np.add.at(sums, faces[:, corner], face_normals)
    return normalize(sums)


def corner_normals(vertices, faces, file_normals) -> np.ndarray:
    """Unit normal of every face corner (F, 3, 3): the file's where it has one."""
    computed = vertex_normals(vertices, faces)[faces]
    if file_normals is None:
        return computed
    return np.where(np.isnan(file_normals), computed, normalize(file_normals))


# --------------------------------------------------------------------------- textures


def read_texture(path, *, as_stored: bool = False) -> np.ndarray:
    """Texels (Ht, Wt, C) float64 of an image file through OpenImageIO, row 0 the file's top
    row. Integer pixels are scaled to [0, 1] (value / max); PNG and JPEG are then decoded
    from sRGB unless ``as_stored`` (a shininess texture); EXR, HDR and TIFF are linear."""
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # never premultiply a PNG's colour
    image = oiio.ImageInput.open(str(path), config)
    if image is None:
        raise ValueError(f"{path}: cannot read texture: {oiio.geterror()}")
    try:
        fmt = image.format_name()
        pixels = image.read_image(0, 0, 0, image.spec().nchannels, oiio.UNKNOWN)  # native
    finally:
        image.close()
    pixels = np.asarray(pixels)
    if np.issubdtype(pixels.dtype, np.integer):
        texels = pixels.astype(np.float64) / np.iinfo(pixels.dtype).max
    else:
        texels = pixels.astype(np.float64)
    texels = texels.reshape(texels.shape[0], texels.shape[1], -1)
    if fmt in ("png", "jpeg") and not as_stored:
        texels = srgb_to_linear(texels)
    return texels


def texture_lookup(texels: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup (N, C) of texels (Ht, Wt, C) at texture coordinates uv (N, 2).

    Texel (row i, column j) is centred at u = (j + 0.5) / Wt, v = 1 - (i + 0.5) / Ht; u and
    v are first clamped to the centres of the edge texels, then the four nearest centres
    are blended.
    """
    height, width = texels.shape[:2]
    u = np.clip(uv[:, 0], 0.5 / width, 1 - 0.5 / width)
    v = np.clip(uv[:, 1], 0.5 / height, 1 - 0.5 / height)
    column = u * width - 0.5  # in [0, Wt - 1]: texel centres at integers
    row = (1 - v) * height - 0.5
    j0 = np.clip(np.floor(column).astype(np.int64), 0, max(width - 2, 0))
    i0 = np.clip(np.floor(row).astype(np.int64), 0, max(height - 2, 0))
    j1, i1 = np.minimum(j0 + 1, width - 1), np.minimum(i0 + 1, height - 1)
    fx, fy = (column - j0)[:, None], (row - i0)[:, None]
    return ((1 - fx) * (1 - fy) * texels[i0, j0] + fx * (1 - fy) * texels[i0, j1]
            + (1 - fx) * fy * texels[i1, j0] + fx * fy * texels[i1, j1])


@dataclass(frozen=True)
class Camera:
    eye: np.ndarray
    forward: np.ndarray  # f
    right: np.ndarray  # r
    up: np.ndarray  # u
    perspective: bool
    tan_half_fov: float  # perspective only
    half_height: float  # orthographic only
    near: float
    far: float
    width: int
    height: int

    @property
    def aspect(self) -> float:
        return self.width / self.height

    def to_view(self, world: np.ndarray) -> np.ndarray:
        offset = world - self.eye
        return np.stack([offset @ self.right, offset @ self.up, -(offset @ self.forward)], -1)

    def view_to_screen(self, view: np.ndarray) -> np.ndarray:
        """View space -> screen space (x_ndc * aspect, y_ndc)."""
        if self.perspective:
            scale = (-view[..., 2] * self.tan_half_fov)[..., None]
        else:
            scale = self.half_height
        return view[..., :2] / scale

    def pixel_centres(self, n: int = 1) -> np.ndarray:
        """Screen-space sample positions, (H, W, n*n, 2), row 0 at the top: sample (a, b) of
        pixel (i, j) at x_ndc = 2 (j + (b + 0.5)/n) / width - 1,
        y_ndc = 1 - 2 (i + (a + 0.5)/n) / height; n = 1 gives the pixel centres."""
        i, j, a, b = np.meshgrid(np.arange(self.height), np.arange(self.width), np.arange(n),
                                 np.arange(n), indexing="ij")
        x = (2 * (j + (b + 0.5) / n) / self.width - 1) * self.aspect
        y = 1 - 2 * (i + (a + 0.5) / n) / self.height
        return np.stack([x, y], -1).reshape(self.height, self.width, n * n, 2)

    def rays(self, n: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """World-space ray origins and directions (H*W*n*n, 3), pixel by pixel, through the
        samples of ``pixel_centres(n)``; a direction's f-part is 1, so the ray parameter t of a
        hit is its depth."""
        screen = self.pixel_centres(n).reshape(-1, 2)
        if self.perspective:
            sx, sy = screen[:, :1] * self.tan_half_fov, screen[:, 1:] * self.tan_half_fov
            directions = sx * self.right + sy * self.up + self.forward
            origins = np.broadcast_to(self.eye, directions.shape)
        else:
            sx, sy = screen[:, :1] * self.half_height, screen[:, 1:] * self.half_height
            origins = self.eye + sx * self.right + sy * self.up
            directions = np.broadcast_to(self.forward, origins.shape)
        return origins, directions


def parse_camera(camera: dict, image: dict) -> Camera:
    eye = np.asarray(camera["eye"], dtype=np.float64)
    target = np.asarray(camera["target"], dtype=np.float64)
    up = np.asarray(camera.get("up", [0.0, 1.0, 0.0]), dtype=np.float64)
    forward = normalize(target - eye)
    right = normalize(np.cross(forward, up))
    true_up = np.cross(right, forward)
    perspective = camera.get("projection", "perspective") == "perspective"
    return Camera(
        eye=eye, forward=forward, right=right, up=true_up, perspective=perspective,
        tan_half_fov=math.tan(math.radians(camera["fov_y_deg"]) / 2) if perspective else 0.0,
        half_height=0.0 if perspective else camera["ortho_height"] / 2,
        near=float(camera.get("near", 0.1)), far=float(camera.get("far", 100.0)),
        width=int(image["width"]), height=int(image["height"]),
    )


@dataclass(frozen=True)
class Scene:
    """All objects' faces concatenated, with per-face materials."""

    camera: Camera
    background: np.ndarray
    ambient_light: np.ndarray
    light_positions: np.ndarray  # (L, 3)
    light_intensities: np.ndarray  # (L, 3)
    attenuation: tuple[float, float, float] | None  # (c, l, q): divisor c + l d + q d^2
    shading: str
    cull_backfaces: bool
    triangles: np.ndarray  # (F, 3 corners, 3) world
    normals: np.ndarray  # (F, 3 corners, 3) unit, world
    ambient: np.ndarray  # (F, 3): constants (0 where the object's value varies)
    diffuse: np.ndarray  # (F, 3)
    specular: np.ndarray  # (F, 3)
    shininess: np.ndarray  # (F,)
    blinn: np.ndarray  # (F,) bool: the face's material has specular_model "blinn"
    supersampling: int
    sigma: float
    gamma: float
    faces_per_pixel: int
    shadow_bias: float | None = None  # None: no shadows
    shadow_width: float = 0.0  # soft shadows' width (soft mode)
    soft: bool = False
    object_ids: np.ndarray | None = None  # (F,) the object each face belongs to
    uv: np.ndarray | None = None  # (F, 3 corners, 2) texture coordinates, NaN where none
    colors: np.ndarray | None = None  # (F, 3 corners, 3) linear vertex colours, NaN where none
    # (object, material name, texels (Ht, Wt, C) or None for the vertex colours): the
    # material values that vary over a surface
    varying: tuple = ()


MATERIAL_NAMES = ("ambient", "diffuse", "specular", "shininess")


def parse_material_value(value, name: str, mesh: MeshFile, base_dir, field: str):
    """A material value: ("constant", triple or number), ("texture", texels (Ht, Wt, C)) or
    ("vertex_colors", None). Raises ValueError naming ``field`` where the mesh lacks what
    the value needs."""
    if isinstance(value, dict) and "texture" in value:
        if mesh.uv is None or np.isnan(mesh.uv).any():
            raise ValueError(f"{field}: a texture on a mesh without texture coordinates")
        texels = read_texture(Path(base_dir) / value["texture"],
                              as_stored=name == "shininess")
        if name == "shininess":
            return "texture", texels[..., :1]
        if texels.shape[-1] < 3:  # grey (and grey + alpha): the first channel for all three
            return "texture", np.repeat(texels[..., :1], 3, axis=-1)
        return "texture", texels[..., :3]
    if isinstance(value, dict) and value.get("vertex_colors") is True:
        if name == "shininess":
            raise ValueError(f"{field}: vertex colours are for the colours only")
        if mesh.colors is None:
            raise ValueError(f"{field}: vertex colours on a mesh without colours")
        return "vertex_colors", None
    if isinstance(value, dict):
        raise ValueError(f"{field}: unknown material value {value!r}")
    return "constant", float(value) if name == "shininess" else triple(value)


def parse_scene(scene: dict, base_dir) -> Scene:
    image = scene["image"]
    triangles, normals, materials = [], [], {"ambient": [], "diffuse": [], "specular": [],
                                             "shininess": [], "blinn": []}
    all_vertices, object_ids, uvs, colors, varying = [], [], [], [], []
    for index, obj in enumerate(scene["objects"]):
        mesh = read_mesh(Path(base_dir) / obj["mesh"])
        vertices, faces = mesh.vertices, mesh.faces
        all_vertices.append(vertices)
        triangles.append(vertices[faces])
        normals.append(corner_normals(vertices, faces, mesh.file_normals))
        object_ids.append(np.full(len(faces), index))
        uvs.append(mesh.uv if mesh.uv is not None else np.full((len(faces), 3, 2), np.nan))
        colors.append(mesh.colors[faces] if mesh.colors is not None
                      else np.full((len(faces), 3, 3), np.nan))
        material = obj["material"]
        for name in MATERIAL_NAMES:
            kind, value = parse_material_value(material[name], name, mesh, base_dir,
                                               f"objects[{index}].material.{name}")
            if kind != "constant":
                varying.append((index, name, value))
                value = 0.0 if name == "shininess" else np.zeros(3)
            shape = (len(faces),) if name == "shininess" else (len(faces), 1)
            materials[name].append(np.tile(value, shape))
        model = material.get("specular_model", "phong")
        if model not in ("phong", "blinn"):
            raise ValueError(f"unknown specular_model {model!r}")
        materials["blinn"].append(np.full(len(faces), model == "blinn"))
    lights = scene.get("lights", [])
    raster = scene.get("raster", {})
    k = scene.get("attenuation_k", None)
    general = scene.get("attenuation", None)
    if k is not None and general is not None:
        raise ValueError("attenuation_k and attenuation together")
    if general is not None:
        attenuation = tuple(float(general.get(key, 0.0))
                            for key in ("constant", "linear", "quadratic"))
    else:
        attenuation = None if k is None else (float(k), 1.0, 0.0)
    shadows = scene.get("shadows", None)
    if shadows is True:
        shadows = {}
    bias = width = None
    if isinstance(shadows, dict):
        corners = np.concatenate(all_vertices)
        diagonal = np.linalg.norm(corners.max(0) - corners.min(0))
        bias = float(shadows.get("bias", 1e-4 * diagonal))
        width = float(shadows.get("width", 1e-4))
    return Scene(
        shadow_bias=bias, shadow_width=width or 0.0, soft=raster.get("mode", "hard") == "soft",
        camera=parse_camera(scene["camera"], image),
        background=triple(image.get("background", 0.0)),
        ambient_light=triple(scene.get("ambient_light", 0.0)),
        light_positions=np.asarray([l["position"] for l in lights], np.float64).reshape(-1, 3),
        light_intensities=np.asarray([triple(l["intensity"]) for l in lights]).reshape(-1, 3),
        attenuation=attenuation,
        shading=scene.get("shading", "phong"),
        cull_backfaces=bool(scene.get("cull_backfaces", True)),
        triangles=np.concatenate(triangles),
        normals=np.concatenate(normals),
        **{name: np.concatenate(values) for name, values in materials.items()},
        supersampling=int(raster.get("supersampling", 1)),
        sigma=float(raster.get("sigma", 1e-4)),
        gamma=float(raster.get("gamma", 1e-4)),
        faces_per_pixel=int(raster.get("faces_per_pixel", 8)),
        object_ids=np.concatenate(object_ids), uv=np.concatenate(uvs),
        colors=np.concatenate(colors), varying=tuple(varying),
    )


# --------------------------------------------------------------------------- shading


def material_at(scene: Scene, face_ids, uv=None, colors=None) -> dict:
    """The material of faces ``face_ids`` (N,) at texture coordinates uv (N, 2) and vertex
    colours (N, 3) (where the material is evaluated: see ``shade``): {name: (N, 3), and
    shininess (N,)}."""
    values = {name: getattr(scene, name)[face_ids].copy() for name in MATERIAL_NAMES}
    objects = scene.object_ids[face_ids]
    for index, name, texels in scene.varying:
        rows = objects == index
        if not rows.any():
            continue
        if texels is None:
            value = colors[rows]
        else:
            value = texture_lookup(texels, uv[rows])
        values[name][rows] = value[:, 0] if name == "shininess" else value
    return values


def phong_model(scene: Scene, points, normals, face_ids, material=None) -> np.ndarray:
    """The page's Phong model at world points (N, 3) with unit normals (N, 3), with the
    material ``material_at`` gives there (default: the faces' constants)."""
    camera = scene.camera
    if material is None:
        material = {name: getattr(scene, name)[face_ids] for name in MATERIAL_NAMES}
    if camera.perspective:
        view_dirs = normalize(camera.eye - points)
    else:
        view_dirs = np.broadcast_to(-camera.forward, points.shape)
    specular, shininess = material["specular"], material["shininess"][:, None]
    colour = scene.ambient_light * material["ambient"]
    for position, intensity in zip(scene.light_positions, scene.light_intensities):
        to_light = position - points
        distance = np.linalg.norm(to_light, axis=-1, keepdims=True)
        light_dirs = to_light / distance
        n_dot_l = np.sum(normals * light_dirs, -1, keepdims=True)
        reflected = 2 * n_dot_l * normals - light_dirs
        r_dot_v = np.maximum(np.sum(reflected * view_dirs, -1, keepdims=True), 0.0)
        half = light_dirs + view_dirs
        length = np.linalg.norm(half, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            n_dot_h = np.maximum(np.sum(normals * half, -1, keepdims=True) / length, 0.0)
        n_dot_h = np.where(length > 0, n_dot_h, 0.0)  # L = -V: no half vector, no highlight
        base = np.where(scene.blinn[face_ids][:, None], n_dot_h, r_dot_v)
        diffuse = material["diffuse"] * np.maximum(n_dot_l, 0.0)
        spec = np.where(n_dot_l > 0, specular * base**shininess, 0.0)
        if scene.shadow_bias is not None:
            visible = visibility(scene, points, position)[:, None]
            diffuse, spec = diffuse * visible, spec * visible
        if scene.attenuation is None:
            divisor = 1.0
        else:
            c, l, q = scene.attenuation
            divisor = c + l * distance + q * distance**2
        colour = colour + intensity * (diffuse + spec) / divisor
    return colour


def _shadow_hits(points, light_dirs, lo, hi, triangles):
    """(N, F): does the ray points + t light_dirs meet each triangle, either side, for
    lo < t < hi (per point)? Moller-Trumbore; a triangle of zero area (det 0) never does."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    d = light_dirs[:, None, :]
    pvec = np.cross(d, e2[None])
    det = np.sum(e1[None] * pvec, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
        tvec = points[:, None, :] - v0[None]
        b1 = np.sum(tvec * pvec, -1) * inv_det
        qvec = np.cross(tvec, e1[None])
        b2 = np.sum(d * qvec, -1) * inv_det
        t = np.sum(e2[None] * qvec, -1) * inv_det
        return ((det != 0) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > lo[:, None])
                & (t < hi[:, None]))


def _unit(v):
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(length > 0, v / np.where(length > 0, length, 1.0), 0.0)


def soft_coverage(points, position, triangles):
    """(None, (N, F) inside, (N, F) c^2) of docs/SCENE_FORMAT.md's soft shadows: c the chord on
    the unit sphere around the light from the point's direction to the spherical triangle of
    the corners' directions, inside where the direction lies in it; and (N, F) lam: the
    distance from the light of the triangle's point seen nearest to the point's direction
    (inside: where the ray meets the triangle's plane; outside: the point of the nearest
    edge, or corner, in the direction nearest to it) over the point's distance, NaN where the
    triangle has zero area or its plane holds the light or the ray's direction."""
    rel_points = points - position
    dist = np.linalg.norm(rel_points, axis=-1)
    q = _unit(rel_points)[:, None, :]  # (N, 1, 3)
    rel = triangles - position  # (F, 3, 3)
    corners = _unit(rel)[None]  # (1, F, 3, 3)
    a, b, c = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    sign = np.sign(np.sum(a * np.cross(b, c), -1))
    shape = np.broadcast_shapes(q.shape[:2], a.shape[:2])
    chord2, reach = np.full(shape, np.inf), np.full(shape, np.nan)
    inside = np.ones(shape, dtype=bool)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        u, v = corners[..., i, :], corners[..., j, :]
        n = np.cross(u, v)
        inside &= sign * np.sum(q * n, -1) >= 0
        on_circle = _unit(q - np.sum(q * _unit(n), -1, keepdims=True) * _unit(n))
        within = ((np.sum(np.cross(u, on_circle) * n, -1) >= 0)
                  & (np.sum(np.cross(on_circle, v) * n, -1) >= 0)
                  & (np.linalg.norm(n, axis=-1) > 0))
        to_arc = np.sum((q - on_circle) ** 2, -1)
        to_u, to_v = np.sum((q - u) ** 2, -1), np.sum((q - v) ** 2, -1)
        here = np.where(within, to_arc, np.minimum(to_u, to_v))
        # the edge's point in the direction on_circle, from the two rays' closest approach
        start, edge = rel[None, :, i], rel[None, :, j] - rel[None, :, i]
        with np.errstate(divide="ignore", invalid="ignore"):
            ee, ef, ff = (np.sum(edge * edge, -1), np.sum(edge * on_circle, -1), 1.0)
            sf, se = np.sum(start * on_circle, -1), np.sum(start * edge, -1)
            t = (ef * sf - ff * se) / (ee * ff - ef * ef)
        on_edge = np.linalg.norm(start + t[..., None] * edge, axis=-1)
        corner = np.where(to_u <= to_v, np.linalg.norm(start, axis=-1),
                          np.linalg.norm(rel[None, :, j], axis=-1))
        closer = here < chord2
        chord2 = np.where(closer, here, chord2)
        reach = np.where(closer, np.where(within, on_edge, corner), reach)
    coverage = (None, inside, chord2)
    normal = np.cross(rel[:, 1] - rel[:, 0], rel[:, 2] - rel[:, 0])
    det = np.sum(rel[:, 0] * np.cross(rel[:, 1], rel[:, 2]), -1)
    nq = rel_points @ normal.T  # (N, F)
    with np.errstate(divide="ignore", invalid="ignore"):
        hit = np.where(nq != 0, det / nq, np.nan)
        lam = np.where(inside, hit, reach / dist[:, None])
    lam = np.where((np.linalg.norm(normal, axis=-1) > 0) & (det != 0), lam, np.nan)
    return coverage, lam


def visibility(scene: Scene, points, position, chunk: int = 512) -> np.ndarray:
    """The page's shadow rays from points (N, 3) to a light: 1 where no triangle of the
    scene (every object, either side) meets P + t L with bias < t < d - bias, else 0. In
    soft mode the product of (1 - coverage) over the triangles whose point seen nearest to
    the point's direction lies within the same window of distances from the light and whose
    coverage exceeds 1e-4, and 0 where that product is below exp(-30)
    (docs/SCENE_FORMAT.md)."""
    out = np.ones(len(points))
    b = scene.shadow_bias
    for start in range(0, len(points), chunk):
        p = points[start:start + chunk]
        to_light = position - p
        d = np.linalg.norm(to_light, axis=-1)
        if scene.soft:
            coverage, lam = soft_coverage(p, position, scene.triangles)
            with np.errstate(invalid="ignore", divide="ignore"):
                window = (lam > b / d[:, None]) & (lam < 1 - b / d[:, None])
            # an occluder nearer to the point than to the light is seen from the point: its
            # chord scaled by lam / (1 - lam) (where that exceeds 1)
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(window, np.maximum(lam / (1 - lam), 1.0), 1.0) ** 2
            x = np.where(window, np.where(coverage[1], 1.0, -1.0) * coverage[2] * scale
                         / scene.shadow_width, -np.inf)
            coverage = np.where(x >= 0, 1 / (1 + np.exp(-np.abs(x))),
                                np.exp(-np.abs(x)) / (1 + np.exp(-np.abs(x))))
            take = window & (coverage > COVERAGE_MIN) & (d[:, None] > 2 * b)
            vis = np.prod(np.where(take, 1 - coverage, 1.0), -1)
            # the umbra: 0 where the sum of -log(1 - coverage) exceeds 30
            out[start:start + chunk] = np.where(vis < np.exp(-OPAQUE_SUM), 0.0, vis)
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                dirs = to_light / d[:, None]
            hits = _shadow_hits(p, dirs, np.full(len(p), b), d - b, scene.triangles)
            out[start:start + chunk] = np.where(hits.any(-1), 0.0, 1.0)
    return out


def shade(scene: Scene, face_ids: np.ndarray, barycentrics: np.ndarray,
          attribute_barycentrics: np.ndarray | None = None) -> np.ndarray:
    """Colour of the points of original faces ``face_ids`` (N,) at world-space
    barycentrics (N, 3), in the scene's shading mode.

    The material is evaluated where the model is: per pixel at the interpolated texture
    coordinates and vertex colours (phong); at each face corner with that corner's
    coordinates and its vertex's colour (gouraud); at the mean of the three corners'
    coordinates (flat). The page says nothing of flat vertex colours: here the mean of the
    three vertices' colours, as for the coordinates.

    ``attribute_barycentrics`` (N, 3), only for the tests' own checks: interpolate texture
    coordinates and colours (phong) with these instead (e.g. screen-space ones, the wrong
    model that a perspective-correctness test must reject).
    """
    corners = scene.triangles[face_ids]  # (N, 3, 3)
    corner_uv, corner_colors = scene.uv[face_ids], scene.colors[face_ids]
    if scene.shading == "phong":
        points = np.einsum("nc,ncx->nx", barycentrics, corners)
        normals = normalize(np.einsum("nc,ncx->nx", barycentrics, scene.normals[face_ids]))
        weights = barycentrics if attribute_barycentrics is None else attribute_barycentrics
        material = material_at(scene, face_ids, np.einsum("nc,ncx->nx", weights, corner_uv),
                               np.einsum("nc,ncx->nx", weights, corner_colors))
        return phong_model(scene, points, normals, face_ids, material)
    if scene.shading == "gouraud":
        n = len(face_ids)
        corner_faces = np.repeat(face_ids, 3)
        material = material_at(scene, corner_faces, corner_uv.reshape(-1, 2),
                               corner_colors.reshape(-1, 3))
        corner_colours = phong_model(
            scene, corners.reshape(-1, 3), scene.normals[face_ids].reshape(-1, 3),
            corner_faces, material).reshape(n, 3, 3)
        return np.einsum("nc,ncx->nx", barycentrics, corner_colours)
    if scene.shading == "flat":
        centroids = corners.mean(axis=1)
        face_normal = normalize(np.cross(corners[:, 1] - corners[:, 0],
                                         corners[:, 2] - corners[:, 0]))
        material = material_at(scene, face_ids, corner_uv.mean(axis=1),
                               corner_colors.mean(axis=1))
        return phong_model(scene, centroids, face_normal, face_ids, material)
    raise ValueError(f"unknown shading {scene.shading!r}")


def drawn_faces(scene: Scene) -> np.ndarray:
    """Mask (F,) of the faces that culling keeps (by the original face's orientation)."""
    if not scene.cull_backfaces:
        return np.ones(len(scene.triangles), dtype=bool)
    tri = scene.triangles
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    camera = scene.camera
    if camera.perspective:
        return np.sum(normal * (camera.eye - tri[:, 0]), -1) > 0
    return normal @ (-camera.forward) > 0


# --------------------------------------------------------------------------- hard mode


def _intersect(origins, directions, triangles, near, far):
    """Moller-Trumbore of rays (R, 3) against triangles (F, 3, 3): nearest face (R,) (-1
    where none), and the hit's barycentrics (R, 3). Hits outside [near, far] are ignored."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    d = directions[:, None, :]
    pvec = np.cross(d, e2[None])
    det = np.sum(e1[None] * pvec, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
        tvec = origins[:, None, :] - v0[None]
        b1 = np.sum(tvec * pvec, -1) * inv_det
        qvec = np.cross(tvec, e1[None])
        b2 = np.sum(d * qvec, -1) * inv_det
        t = np.sum(e2[None] * qvec, -1) * inv_det
        hit = (det != 0) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t >= near) & (t <= far)
    t = np.where(hit, t, np.inf)
    nearest = np.argmin(t, axis=1)  # ties: the lowest face index
    rows = np.arange(len(origins))
    found = hit[rows, nearest]
    u, v = b1[rows, nearest], b2[rows, nearest]
    return np.where(found, nearest, -1), np.stack([1 - u - v, u, v], -1)


def _screen_barycentrics(scene: Scene, face_ids, barycentrics):
    """World-space (perspective-correct) barycentrics (N, 3) of points of faces ``face_ids``
    turned into screen-space (affine) ones: lambda_i = b_i z_i / sum_j b_j z_j, z the
    corners' depths (the same under orthographic projection)."""
    if not scene.camera.perspective:
        return barycentrics
    depths = -scene.camera.to_view(scene.triangles[face_ids])[..., 2]  # (N, 3)
    weights = barycentrics * depths
    return weights / weights.sum(-1, keepdims=True)


def render_hard(scene_dict: dict, base_dir, chunk: int = 1024,
                affine_attributes: bool = False) -> np.ndarray:
    """The scene ray-cast at pixel centres (with supersampling n: at each pixel's n x n
    samples, averaged): (H, W, 3) float64.

    ``affine_attributes``: the wrong model, for the tests' own checks: texture coordinates
    and vertex colours (phong) interpolated with screen-space barycentrics."""
    scene = parse_scene(scene_dict, base_dir)
    camera = scene.camera
    n = scene.supersampling
    face_index = np.flatnonzero(drawn_faces(scene))
    triangles = scene.triangles[face_index]
    origins, directions = camera.rays(n)
    image = np.tile(scene.background, (len(origins), 1))
    for start in range(0, len(origins), chunk):
        rows = slice(start, start + chunk)
        nearest, barycentrics = _intersect(origins[rows], directions[rows], triangles,
                                           camera.near, camera.far)
        found = nearest >= 0
        if found.any():
            faces, weights = face_index[nearest[found]], barycentrics[found]
            attributes = _screen_barycentrics(scene, faces, weights) if affine_attributes else None
            image[rows][found] = shade(scene, faces, weights, attributes)
    return image.reshape(camera.height, camera.width, n * n, 3).mean(axis=2)


# --------------------------------------------------------------------------- soft mode


def _clip_plane(points, barys, inside, depth, plane):
    """One Sutherland-Hodgman pass; ``depth`` gives each point's depth."""
    out_points, out_barys = [], []
    n = len(points)
    for i in range(n):
        a, b = i, (i + 1) % n
        if inside(points[a]):
            out_points.append(points[a])
            out_barys.append(barys[a])
        if inside(points[a]) != inside(points[b]):
            t = (plane - depth(points[a])) / (depth(points[b]) - depth(points[a]))
            out_points.append(points[a] + t * (points[b] - points[a]))
            out_barys.append(barys[a] + t * (barys[b] - barys[a]))
    return out_points, out_barys


def clip_triangle(view_corners: np.ndarray, near: float, far: float):
    """Near then far clip of a view-space triangle, fanned: a list of (view (3, 3),
    original-face barycentrics (3, 3)) pieces."""
    depth = lambda p: -p[2]
    points, barys = list(view_corners), list(np.eye(3))
    points, barys = _clip_plane(points, barys, lambda p: depth(p) >= near, depth, near)
    points, barys = _clip_plane(points, barys, lambda p: depth(p) <= far, depth, far)
    return [(np.stack([points[0], points[i], points[i + 1]]),
             np.stack([barys[0], barys[i], barys[i + 1]])) for i in range(1, len(points) - 1)]


def soft_pieces(scene: Scene):
    """The drawn triangles: view corners (P, 3, 3), original barycentrics (P, 3, 3) and
    original face index (P,)."""
    camera = scene.camera
    views, barys, faces = [], [], []
    for face in np.flatnonzero(drawn_faces(scene)):
        for view, bary in clip_triangle(camera.to_view(scene.triangles[face]),
                                        camera.near, camera.far):
            views.append(view)
            barys.append(bary)
            faces.append(face)
    return (np.asarray(views).reshape(-1, 3, 3), np.asarray(barys).reshape(-1, 3, 3),
            np.asarray(faces, dtype=np.int64))


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _segment_distance_squared(p, a, b):
    """Squared distance from points p (N, 1, 2) to segments ab (1, P, 2) -> (N, P)."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.sum((p - closest) ** 2, -1)


def _sigmoid(x):
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1 / (1 + e), e / (1 + e))


def render_soft(scene_dict: dict, base_dir, chunk: int = 256, return_ties: bool = False,
                tie_tolerance: float = 1e-5, hard_shadows: bool = False):
    """SoftRas aggregation over every drawn (clipped) triangle piece: (H, W, 3) float64.

    ``hard_shadows``: the page's hard shadow rays instead of the soft visibility (the limit
    of soft shadows as their width goes to 0).

    With ``return_ties`` also a mask (H, W) of the pixels where the K-nearest selection is
    ambiguous: more than K candidates and the K-th and (K+1)-th depths equal to a relative
    ``tie_tolerance`` (typically pieces whose clipped barycentrics land on a shared vertex),
    so that any order of the tied pieces is as right as this one.
    """
    scene = parse_scene(scene_dict, base_dir)
    if hard_shadows:  # the hard shadow rays in a soft render (the limit of soft shadows)
        scene = dataclasses.replace(scene, soft=False)
    camera = scene.camera
    views, piece_barys, piece_faces = soft_pieces(scene)
    screen = camera.view_to_screen(views)  # (P, 3, 2)
    depths = -views[..., 2]  # (P, 3)
    area = _cross2(screen[:, 1] - screen[:, 0], screen[:, 2] - screen[:, 0])
    keep = area != 0  # a zero-area piece has no inside and no barycentrics
    screen, depths, area = screen[keep], depths[keep], area[keep]
    piece_barys, piece_faces = piece_barys[keep], piece_faces[keep]
    n = scene.supersampling
    pixels = camera.pixel_centres(n).reshape(-1, 2)  # samples, pixel by pixel
    image = np.tile(scene.background, (len(pixels), 1))
    ties = np.zeros(len(pixels), dtype=bool)
    # a pixel is a tie where any of its samples is
    shaped = lambda: ((image.reshape(camera.height, camera.width, n * n, 3).mean(2),
                       ties.reshape(camera.height, camera.width, n * n).any(2)) if return_ties
                      else image.reshape(camera.height, camera.width, n * n, 3).mean(2))
    if len(screen) == 0:
        return shaped()
    K, gamma = scene.faces_per_pixel, scene.gamma
    for start in range(0, len(pixels), chunk):
        p = pixels[start:start + chunk, None, :]  # (N, 1, 2)
        s0, s1, s2 = screen[None, :, 0], screen[None, :, 1], screen[None, :, 2]
        w = np.stack([_cross2(s1 - p, s2 - p), _cross2(s2 - p, s0 - p),
                      _cross2(s0 - p, s1 - p)], -1) / area[None, :, None]  # (N, P, 3)
        inside = np.all(w >= 0, -1)
        d2 = np.minimum(np.minimum(_segment_distance_squared(p, s0, s1),
                                   _segment_distance_squared(p, s1, s2)),
                        _segment_distance_squared(p, s2, s0))
        coverage = _sigmoid(np.where(inside, 1.0, -1.0) * d2 / scene.sigma)
        clipped = np.maximum(w, 0.0)
        clipped = clipped / clipped.sum(-1, keepdims=True)
        if camera.perspective:
            clipped = clipped / depths[None]
            clipped = clipped / clipped.sum(-1, keepdims=True)
        z = np.sum(clipped * depths[None], -1)  # (N, P)
        candidate = coverage > COVERAGE_MIN
        order = np.argsort(np.where(candidate, z, np.inf), axis=1, kind="stable")
        n_idx = np.arange(len(p))[:, None]
        if order.shape[1] > K:
            kth, next_ = z[n_idx[:, 0], order[:, K - 1]], z[n_idx[:, 0], order[:, K]]
            ties[start:start + chunk] = (candidate[n_idx[:, 0], order[:, K]]
                                         & (next_ - kth <= tie_tolerance * kth))
        order = order[:, :K]
        selected = candidate[n_idx, order]  # (N, K)
        zn = (camera.far - z[n_idx, order]) / (camera.far - camera.near)
        z_max = np.maximum(np.max(np.where(selected, zn, -np.inf), axis=1), BACKGROUND_EPS)
        exponent = np.where(selected, (zn - z_max[:, None]) / gamma, -np.inf)
        weights = np.where(selected, coverage[n_idx, order], 0.0) * np.exp(exponent)
        background_weight = np.exp((BACKGROUND_EPS - z_max) / gamma)
        # Shade each selected piece at its point, mapped back onto its original face.
        sel_bary = clipped[n_idx, order]  # (N, K, 3) over the piece's corners
        face_bary = np.einsum("nkc,nkcx->nkx", sel_bary, piece_barys[order])
        colours = shade(scene, piece_faces[order].reshape(-1),
                        face_bary.reshape(-1, 3)).reshape(*order.shape, 3)
        colours = np.where(selected[..., None], colours, 0.0)
        numerator = np.einsum("nk,nkx->nx", weights, colours) + background_weight[:, None] * scene.background
        image[start:start + chunk] = numerator / (weights.sum(1) + background_weight)[:, None]
    return shaped()
