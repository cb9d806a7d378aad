"""Loading and saving triangle meshes.

OBJ is read by a small parser of this module's own (``v``, ``vn`` and ``f`` records; the
rest is ignored), because trimesh's OBJ loader either merges vertices that the file gives
different normals (``maintain_order=True``) or drops the file's normals when it joins the
file's parts (``force="mesh"``). PLY and every other format trimesh knows are read through
``trimesh.load_scene`` with ``process=False``, so vertices keep the file's order.

Normals are returned only where the file has them; the renderer computes the others.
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
    file has none. path: the file it came from.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    path: str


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
        vertices, faces, normals = _read_obj(name)
    else:
        vertices, faces, normals = _read_with_trimesh(name)
    return _validated(name, vertices, faces, normals)


# ---------------------------------------------------------------------------------- OBJ


def _read_obj(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    try:
        with open(name, encoding="utf-8", errors="replace") as handle:
            lines = handle.read().splitlines()
    except OSError as error:
        raise DiffphongError(f"{name}: cannot read mesh file: {error.strerror}") from error
    positions: list[list[float]] = []
    file_normals: list[list[float]] = []
    corners: list[tuple[int, int]] = []  # (position index, normal index or -1), 3 per face
    for number, line in enumerate(lines, start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if words[0] in ("v", "vn"):
            target = positions if words[0] == "v" else file_normals
            target.append(_obj_numbers(name, number, words))
        elif words[0] == "f":
            refs = [_obj_ref(name, number, w, len(positions), len(file_normals)) for w in words[1:]]
            if len(refs) < 3:
                raise DiffphongError(
                    f"{name}: line {number}: face has {len(refs)} vertices; at least 3 are needed"
                )
            for k in range(1, len(refs) - 1):  # fan the polygon around its first vertex
                corners.extend((refs[0], refs[k], refs[k + 1]))
    if not corners:
        raise DiffphongError(f"{name}: mesh has no faces ('f' records)")
    with_normal = sum(n >= 0 for _, n in corners)
    if 0 < with_normal < len(corners):
        warnings.warn(
            f"{name}: {len(corners) - with_normal} of {len(corners)} face corners have no "
            "normal index; ignoring the file's normals and computing them all",
            stacklevel=3,
        )
    if with_normal < len(corners):
        faces = np.array([p for p, _ in corners], dtype=np.int64).reshape(-1, 3)
        return np.array(positions, dtype=np.float64).reshape(-1, 3), faces, None
    return _split_by_normal(positions, file_normals, corners)


def _obj_numbers(name: str, number: int, words: list[str]) -> list[float]:
    if len(words) < 4:
        raise DiffphongError(
            f"{name}: line {number}: '{words[0]}' has {len(words) - 1} numbers; 3 are needed"
        )
    try:
        return [float(w) for w in words[1:4]]
    except ValueError as error:
        raise DiffphongError(f"{name}: line {number}: '{words[0]}': {error}") from error


def _obj_ref(name: str, number: int, word: str, n_positions: int, n_normals: int):
    """'v', 'v/vt', 'v//vn' or 'v/vt/vn' to zero-based (position, normal or -1)."""
    parts = word.split("/")
    position = _obj_index(name, number, parts[0], n_positions, "vertex")
    if len(parts) >= 3 and parts[2]:
        return position, _obj_index(name, number, parts[2], n_normals, "normal")
    return position, -1


_PLURAL = {"vertex": "vertices", "normal": "normals"}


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


def _read_with_trimesh(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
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
    return np.concatenate(vertices), np.concatenate(faces), merged_normals


# --------------------------------------------------------------------------- validation


def _validated(name, vertices, faces, normals) -> MeshData:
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
    _warn_degenerate(name, vertices, faces)
    return MeshData(vertices=vertices, faces=faces.astype(np.int32), normals=normals, path=name)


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


def save_obj(path: str | os.PathLike, vertices, faces, normals=None) -> None:
    """Write a triangle mesh as OBJ, atomically; floats written so that they read back exactly.

    vertices: (V, 3), faces: (F, 3) zero-based indices, normals: (V, 3) or None.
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
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    if normals is None:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    else:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != vertices.shape:
            raise DiffphongError(
                f"{name}: normals have shape {normals.shape}; {vertices.shape} (one per vertex) "
                "is needed"
            )
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in normals.tolist()]
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in (faces + 1).tolist()]
    atomic_write_text(name, "\n".join(lines) + "\n")
