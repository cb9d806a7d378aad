"""Loading and saving triangle meshes.

OBJ is read by a small parser of this module's own (``v``, ``vt``, ``vn`` and ``f`` records;
the rest is ignored), because trimesh's OBJ loader either merges vertices that the file gives
different normals (``maintain_order=True``) or drops the file's normals when it joins the
file's parts (``force="mesh"``). PLY and every other format trimesh knows are read through
``trimesh.load_scene`` with ``process=False``, so vertices keep the file's order.

Normals are returned only where the file has them; the renderer computes the others.
Texture coordinates come per face corner (OBJ ``vt`` through ``f v/vt[/vn]``, PLY per-vertex
``u v``, ``s t`` or ``texture_u texture_v``), vertex colours from PLY ``red green blue``
(8-bit values decoded from sRGB, floats as they are): SCENE_FORMAT.md, "Textures and vertex
colours".
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np
import trimesh

from .atomic import atomic_write_text
from .errors import DiffphongError
from .validate import MAX_MAGNITUDE

__all__ = ["MeshData", "load_mesh", "save_obj"]


@dataclasses.dataclass(frozen=True, eq=False)
class MeshData:
    """A triangle mesh as read from a file, in the file's (world) frame.

    vertices: float64 (V, 3). faces: int32 (F, 3), counter-clockwise seen from the front.
    normals: float64 (V, 3) as written in the file (not renormalized), or None where the
    file has none. path: the file it came from. uv: float64 (F, 3, 2) texture coordinates
    per face corner, or None. colors: float64 (V, 3) linear vertex colours, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    path: str
    uv: np.ndarray | None = None
    colors: np.ndarray | None = None


def load_mesh(path: str | os.PathLike) -> MeshData:
    """Read a mesh file (OBJ, PLY, or anything else trimesh reads) and validate it.

    Polygons are fanned into triangles. For OBJ with ``vn``, a vertex that the faces pair
    with several normals is split into one vertex per (position, normal) pair (the first
    pair keeps the file's index, the others are appended), and vertices no face uses are
    dropped. Raises ``DiffphongError`` naming the file for a missing or unreadable file,
    no faces, non-finite vertices, face indices out of range, and zero or non-finite
    normals. Warns (once per file) about degenerate, zero-area faces, which are kept.
    """
    name = os.fspath(path)
    if os.path.isdir(name):
        raise DiffphongError(f"{name}: is a folder; a mesh file (OBJ, PLY) is needed")
    if not os.path.isfile(name):
        raise DiffphongError(f"{name}: mesh file does not exist")
    if os.path.splitext(name)[1].lower() == ".obj":
        vertices, faces, normals, uv = _read_obj(name)
        colors = None
    else:
        vertices, faces, normals, uv, colors = _read_with_trimesh(name)
    return _validated(name, vertices, faces, normals, uv, colors)


# ---------------------------------------------------------------------------------- OBJ


def _read_obj(name: str):
    """(vertices, faces, normals or None, per-corner uv or None) of an OBJ file."""
    try:
        with open(name, encoding="utf-8", errors="replace") as handle:
            lines = handle.read().splitlines()
    except OSError as error:
        raise DiffphongError(f"{name}: cannot read mesh file: {error.strerror}") from error
    positions: list[list[float]] = []
    file_normals: list[list[float]] = []
    texcoords: list[list[float]] = []
    corners: list[tuple[int, int]] = []  # (position index, normal index or -1), 3 per face
    corner_uv: list[int] = []  # texture coordinate index or -1, per corner
    for number, line in enumerate(lines, start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if words[0] in ("v", "vn"):
            target = positions if words[0] == "v" else file_normals
            target.append(_obj_numbers(name, number, words))
        elif words[0] == "vt":
            texcoords.append(_obj_numbers(name, number, words, 2))
        elif words[0] == "f":
            refs = [_obj_ref(name, number, w, len(positions), len(texcoords), len(file_normals))
                    for w in words[1:]]
            if len(refs) < 3:
                raise DiffphongError(
                    f"{name}: line {number}: face has {len(refs)} vertices; at least 3 are needed"
                )
            for k in range(1, len(refs) - 1):  # fan the polygon around its first vertex
                for ref in (refs[0], refs[k], refs[k + 1]):
                    corners.append((ref[0], ref[2]))
                    corner_uv.append(ref[1])
    if not corners:
        raise DiffphongError(f"{name}: mesh has no faces ('f' records)")
    with_normal = sum(n >= 0 for _, n in corners)
    if 0 < with_normal < len(corners):
        warnings.warn(
            f"{name}: {len(corners) - with_normal} of {len(corners)} face corners have no "
            "normal index; ignoring the file's normals and computing them all",
            stacklevel=3,
        )
    uv = _corner_uv(name, texcoords, corner_uv)
    if with_normal < len(corners):
        faces = np.array([p for p, _ in corners], dtype=np.int64).reshape(-1, 3)
        return np.array(positions, dtype=np.float64).reshape(-1, 3), faces, None, uv
    return _split_by_normal(positions, file_normals, corners) + (uv,)


def _corner_uv(name: str, texcoords, corner_uv) -> np.ndarray | None:
    """(F, 3, 2) texture coordinates per face corner; None where no corner has one."""
    with_uv = sum(t >= 0 for t in corner_uv)
    if with_uv == 0:
        return None
    if with_uv < len(corner_uv):
        warnings.warn(
            f"{name}: {len(corner_uv) - with_uv} of {len(corner_uv)} face corners have no "
            "texture coordinate index; ignoring the file's texture coordinates",
            stacklevel=4,
        )
        return None
    return np.array(texcoords, dtype=np.float64).reshape(-1, 2)[np.array(corner_uv)].reshape(-1, 3, 2)


def _obj_numbers(name: str, number: int, words: list[str], count: int = 3) -> list[float]:
    if len(words) < count + 1:
        raise DiffphongError(
            f"{name}: line {number}: '{words[0]}' has {len(words) - 1} numbers; {count} are "
            "needed"
        )
    try:
        return [float(w) for w in words[1:count + 1]]
    except ValueError as error:
        raise DiffphongError(f"{name}: line {number}: '{words[0]}': {error}") from error


def _obj_ref(name: str, number: int, word: str, n_positions: int, n_texcoords: int,
             n_normals: int):
    """'v', 'v/vt', 'v//vn' or 'v/vt/vn' to zero-based (position, texcoord or -1, normal or
    -1)."""
    parts = word.split("/")
    position = _obj_index(name, number, parts[0], n_positions, "vertex")
    texcoord = normal = -1
    if len(parts) >= 2 and parts[1]:
        texcoord = _obj_index(name, number, parts[1], n_texcoords, "texture coordinate")
    if len(parts) >= 3 and parts[2]:
        normal = _obj_index(name, number, parts[2], n_normals, "normal")
    return position, texcoord, normal


_PLURAL = {"vertex": "vertices", "normal": "normals",
           "texture coordinate": "texture coordinates (vt)"}


def _obj_index(name: str, number: int, text: str, count: int, what: str) -> int:
    try:
        index = int(text)
    except ValueError:
        raise DiffphongError(
            f"{name}: line {number}: {what} index {text!r} is not an integer"
        ) from None
    # OBJ indices are 1-based; negative ones count back from the last record read so far.
    resolved = index - 1 if index > 0 else count + index
    if index == 0 or not 0 <= resolved < count:
        raise DiffphongError(
            f"{name}: line {number}: {what} index {index} is out of range; "
            f"{count} {_PLURAL[what]} are defined so far (allowed 1..{count} or -{count}..-1)"
        )
    return resolved


def _split_by_normal(positions, file_normals, corners):
    """One output vertex per distinct (position, normal) pair, keeping file order."""
    first_normal: dict[int, int] = {}
    for p, n in corners:
        first_normal.setdefault(p, n)
    used = sorted(first_normal)  # referenced positions, in file order
    index = {(p, first_normal[p]): i for i, p in enumerate(used)}
    pairs = [(p, first_normal[p]) for p in used]
    for pair in corners:
        if pair not in index:
            index[pair] = len(pairs)
            pairs.append(pair)
    positions_array = np.array(positions, dtype=np.float64).reshape(-1, 3)
    normals_array = np.array(file_normals, dtype=np.float64).reshape(-1, 3)
    vertex_positions = np.array([p for p, _ in pairs], dtype=np.int64)
    vertex_normals = np.array([n for _, n in pairs], dtype=np.int64)
    faces = np.array([index[pair] for pair in corners], dtype=np.int64).reshape(-1, 3)
    return positions_array[vertex_positions], faces, normals_array[vertex_normals]


# ------------------------------------------------------------------------------ trimesh


def _read_with_trimesh(name: str):
    """(vertices, faces, normals, per-corner uv, colours) of a file trimesh reads; uv and
    colours (None where absent) from a PLY's vertex properties."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = trimesh.load_scene(name, process=False, maintain_order=True)
    except Exception as error:  # trimesh raises many types for bad files
        raise DiffphongError(f"{name}: cannot read mesh file: {error}") from error
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry[geometry_name]
        if isinstance(geometry, trimesh.Trimesh) and len(geometry.faces):
            parts.append((np.asarray(transform, dtype=np.float64), geometry))
    if not parts:
        raise DiffphongError(f"{name}: file holds no triangle mesh (no faces)")
    vertices, faces, normals, offset = [], [], [], 0
    for transform, geometry in parts:
        linear, shift = transform[:3, :3], transform[:3, 3]
        vertices.append(np.asarray(geometry.vertices, dtype=np.float64) @ linear.T + shift)
        faces.append(np.asarray(geometry.faces, dtype=np.int64) + offset)
        offset += len(geometry.vertices)
        # trimesh keeps normals read from the file in its cache and computes them on
        # access otherwise: only the cache tells which is which.
        if "vertex_normals" in geometry._cache:
            file_normals = np.asarray(geometry._cache["vertex_normals"], dtype=np.float64)
            normals.append(file_normals @ np.linalg.inv(linear))  # inverse transpose
        else:
            normals.append(None)
    has_normals = [n is not None for n in normals]
    if any(has_normals) and not all(has_normals):
        warnings.warn(
            f"{name}: {has_normals.count(False)} of {len(parts)} parts have no vertex "
            "normals; ignoring the file's normals and computing them all",
            stacklevel=3,
        )
    merged_normals = np.concatenate(normals) if all(has_normals) else None
    faces = np.concatenate(faces)
    uv = colors = None
    if len(parts) == 1 and os.path.splitext(name)[1].lower() == ".ply":
        uv, colors = _ply_vertex_attributes(name, parts[0][1], faces)
    return np.concatenate(vertices), faces, merged_normals, uv, colors


#: PLY vertex properties that hold texture coordinates, in the order they are looked for
PLY_UV_NAMES = (("u", "v"), ("s", "t"), ("texture_u", "texture_v"))


def _ply_vertex_attributes(name: str, geometry, faces):
    """Per-corner uv (F, 3, 2) and linear colours (V, 3) from a PLY's vertex properties, read
    from the raw elements trimesh keeps (its own visuals turn colours into 8-bit values)."""
    from .images import srgb_decode

    raw = geometry.metadata.get("_ply_raw", {}).get("vertex")
    if raw is None:
        return None, None
    data, properties = raw["data"], raw["properties"]

    def column(key):
        values = data[key] if isinstance(data, dict) else data[key]
        return np.asarray(values).reshape(-1)

    uv = None
    for u_name, v_name in PLY_UV_NAMES:
        if u_name in properties and v_name in properties:
            per_vertex = np.stack([column(u_name), column(v_name)], -1).astype(np.float64)
            if not np.isfinite(per_vertex).all():
                raise DiffphongError(f"{name}: texture coordinates ({u_name} {v_name}) are not "
                                     "all finite")
            uv = per_vertex[faces]
            break
    colors = None
    if all(key in properties for key in ("red", "green", "blue")):
        stacked = np.stack([column(key) for key in ("red", "green", "blue")], -1)
        if np.issubdtype(stacked.dtype, np.integer):
            colors = srgb_decode(stacked.astype(np.float64) / 255.0)
        else:
            colors = stacked.astype(np.float64)
            if not (np.isfinite(colors).all() and (colors >= 0).all()):
                raise DiffphongError(f"{name}: vertex colours must be finite and >= 0")
    return uv, colors


# --------------------------------------------------------------------------- validation


def _validated(name, vertices, faces, normals, uv=None, colors=None) -> MeshData:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise DiffphongError(f"{name}: mesh has no faces")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise DiffphongError(
            f"{name}: {int(bad.sum())} vertices have NaN or infinite coordinates "
            f"(first: vertex {int(np.argmax(bad))}, {vertices[np.argmax(bad)].tolist()}); "
            "all must be finite"
        )
    huge = np.abs(vertices).max(axis=1) > MAX_MAGNITUDE
    if huge.any():
        first = int(np.argmax(huge))
        raise DiffphongError(
            f"{name}: {int(huge.sum())} vertices lie beyond +-{MAX_MAGNITUDE:g} (first: vertex "
            f"{first}, {vertices[first].tolist()}); coordinates must lie within it (float32 "
            "arithmetic of the renderer)"
        )
    out_of_range = (faces < 0) | (faces >= len(vertices))
    if out_of_range.any():
        face = int(np.argmax(out_of_range.any(axis=1)))
        raise DiffphongError(
            f"{name}: face {face} has vertex indices {faces[face].tolist()}; allowed are "
            f"0..{len(vertices) - 1} (zero-based, {len(vertices)} vertices)"
        )
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        _check_normals(name, normals)
    if uv is not None and not np.isfinite(uv).all():
        raise DiffphongError(f"{name}: texture coordinates (vt) are not all finite")
    _warn_degenerate(name, vertices, faces)
    return MeshData(vertices=vertices, faces=faces.astype(np.int32), normals=normals, path=name,
                    uv=uv, colors=colors)


def _check_normals(name: str, normals: np.ndarray) -> None:
    length = np.linalg.norm(normals, axis=1)
    bad = ~np.isfinite(length) | (length == 0)
    if bad.any():
        first = int(np.argmax(bad))
        raise DiffphongError(
            f"{name}: {int(bad.sum())} vertex normals are zero or not finite (first: vertex "
            f"{first}, {normals[first].tolist()}); all must be finite and non-zero"
        )


def _warn_degenerate(name: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    twice_area = np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)
    edges = (v1 - v0, v2 - v1, v0 - v2)
    longest = np.max([np.sum(e**2, axis=1) for e in edges], axis=0)
    # Zero area relative to the face's own size: collinear or repeated vertices.
    degenerate = twice_area <= 1e-12 * longest
    count = int(degenerate.sum())
    if count:
        warnings.warn(
            f"{name}: {count} of {len(faces)} faces are degenerate (zero area); they are kept "
            "and cover no pixels",
            stacklevel=4,
        )


# ------------------------------------------------------------------------------ saving


def save_obj(path: str | os.PathLike, vertices, faces, normals=None, uv=None) -> None:
    """Write a triangle mesh as OBJ, atomically; floats written so that they read back exactly.

    vertices: (V, 3), faces: (F, 3) zero-based indices, normals: (V, 3) or None, uv: texture
    coordinates per face corner (F, 3, 2) or None (written as one ``vt`` per corner).
    """
    name = os.fspath(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise DiffphongError(f"{name}: vertices have shape {vertices.shape}; (V, 3) is needed")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise DiffphongError(
            f"{name}: faces have shape {faces.shape} and dtype {faces.dtype}; integer (F, 3) "
            "is needed"
        )
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise DiffphongError(
            f"{name}: face indices span {faces.min()}..{faces.max()}; allowed are "
            f"0..{len(vertices) - 1}"
        )
    for what, values in (("vertices", vertices), ("normals", normals)):
        if values is not None and not np.isfinite(np.asarray(values, dtype=np.float64)).all():
            raise DiffphongError(
                f"{name}: {what} contain NaN or infinite values; all must be finite"
            )
    if normals is not None and np.shape(normals) != vertices.shape:
        raise DiffphongError(
            f"{name}: normals have shape {np.shape(normals)}; {vertices.shape} (one per vertex) "
            "is needed"
        )
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape != (len(faces), 3, 2) or not np.isfinite(uv).all():
            raise DiffphongError(f"{name}: uv has shape {uv.shape}; finite (F, 3, 2) values, "
                                 "one pair per face corner, are needed")
        lines += [f"vt {s!r} {t!r}" for s, t in uv.reshape(-1, 2).tolist()]
        vn = (lambda a: f"/{a}") if normals is not None else (lambda a: "")
        if normals is not None:
            lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in np.asarray(normals).tolist()]
        lines += ["f " + " ".join(f"{a}/{3 * i + k + 1}{vn(a)}" for k, a in enumerate(face))
                  for i, face in enumerate((faces + 1).tolist())]
    elif normals is None:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    else:
        normals = np.asarray(normals, dtype=np.float64)
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in normals.tolist()]
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in (faces + 1).tolist()]
    atomic_write_text(name, "\n".join(lines) + "\n")
