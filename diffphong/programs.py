"""Rendering programs that outlive the process: a second run skips tracing and lowering.

JAX's persistent compilation cache (`caches.enable_compile_cache`) saves XLA's compile, but
each new process still traces the render in Python and lowers it to StableHLO before it
can look the executable up. On the 2-core machine of BENCHMARKS.md that was 0.5-0.8 s of
tracing and 0.4-0.5 s of lowering for the 256x256 hard frame of 20,480 faces: most of a
cached first call of 1.5 s. This module keeps the lowered program itself (`jax.export`'s
serialization) beside JAX's cache, under a key of everything that determines it. A later
process deserializes it (milliseconds) and goes straight to JAX's executable lookup.

The key holds:
- the entry point's name;
- a digest of this package's source files;
- the versions of jax, jaxlib, equinox and numpy;
- the backend and its device kind;
- JAX's configuration, except the options that only log or cache;
- the pytree structure with every static field;
- the shape and dtype of every array leaf (face indices are leaves: a mesh of another
  connectivity in the same size class is the same program);
- the static arguments (the binning capacities).

A structure that holds a static value this module cannot put into a key exactly (any type
it does not list) is never stored: it takes the ordinary `jax.jit` path. The store is on
whenever JAX's persistent cache has a folder (the command line sets one) and
`DIFFPHONG_PROGRAM_CACHE` is not off (`0`; diffphong.environment). It is used only for
concrete calls: under an outer `jit`, `grad` or `vmap` the caller traces the render as before.

The files are `<JAX cache folder>/diffphong-programs/<entry>-<digest>.jaxexport`. Each
holds its full key ahead of the program, and is checked against it on load. A file that
does not load (truncated, another version) is treated as absent and replaced.

Meshes are data (`sizes`): every mesh of a size class has the same key but for the binning
capacities, which follow what the mesh covers on screen. Beside the programs,
`<entry>-<digest>.capacities.json` lists, per key without the capacities, the capacities
stored programs were made for; `stored_capacities` reads it, and `render` runs a stored
program whose capacities fit a new mesh of the class instead of compiling its own.
"""

from __future__ import annotations

import enum
import hashlib
import json
import os
import struct
import sys
import threading

import jax
import numpy as np

from .caches import PROGRAM_STATS, PROGRAMS
from .environment import flag

__all__ = ["enabled", "folder", "run", "stored_capacities"]

_MAGIC = b"diffphong-program\x00"
_SUFFIX = ".jaxexport"
_INDEX_SUFFIX = ".capacities.json"
_LOCK = threading.Lock()
_ENVIRONMENT: list = []  # the process-wide part of the key, computed once
# configuration options that only log, dump, cache or time out: they never change a program
_CONFIG_SKIP = ("log", "dump", "cache", "traceback", "pprint", "explain", "timeout",
                "debug_log_modules", "source_url")


class Uncacheable(Exception):
    """A static value that cannot be put into a key exactly."""


def enabled() -> bool:
    return bool(jax.config.jax_compilation_cache_dir) and flag("DIFFPHONG_PROGRAM_CACHE", True)


def folder() -> str:
    return os.path.join(os.fspath(jax.config.jax_compilation_cache_dir), "diffphong-programs")


def _canon(x):
    """`x` as nested tuples of str/int/float/bool/None whose repr tells apart every two values
    that could trace differently; raises Uncacheable for a type not listed here."""
    from .scene import MeshPath

    if x is None or isinstance(x, (bool, int, float, str, bytes)) and not isinstance(x, MeshPath):
        return (type(x).__name__, x)
    if isinstance(x, MeshPath):  # file-name metadata; all MeshPaths are equal in a structure
        return ("MeshPath",)
    if isinstance(x, np.ndarray):
        return ("ndarray", x.shape, str(x.dtype),
                hashlib.blake2b(np.ascontiguousarray(x).tobytes(), digest_size=16).hexdigest())
    if isinstance(x, np.generic):
        return ("npscalar", str(x.dtype), x.item())
    if isinstance(x, enum.Enum):
        return ("enum", type(x).__qualname__, x.name)
    if isinstance(x, (tuple, list)):
        name = type(x).__qualname__
        if type(x) not in (tuple, list) and not hasattr(type(x), "_fields"):
            raise Uncacheable(name)  # a sequence type whose meaning a tuple would lose
        return (name,) + tuple(_canon(v) for v in x)
    if isinstance(x, dict):
        return ("dict",) + tuple((_canon(k), _canon(v)) for k, v in sorted(x.items(), key=repr))
    if type(x).__module__.startswith("equinox") and repr(x) == "Missing":
        return ("Missing",)  # equinox's marker for a module without wrapper fields
    raise Uncacheable(f"{type(x).__module__}.{type(x).__qualname__}")


def _canon_tree(treedef):
    data = treedef.node_data()
    if data is None:
        return "*"
    kind, aux = data
    return (f"{kind.__module__}.{kind.__qualname__}", _canon(aux),
            tuple(_canon_tree(c) for c in treedef.children()))


def _source_digest() -> str:
    root = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for folder_, dirs, files in os.walk(root):
        dirs.sort()
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder_, name)
                digest.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    digest.update(f.read())
    return digest.hexdigest()


def _config():
    values = jax.config.values
    return tuple((k, repr(values[k])) for k in sorted(values)
                 if not any(s in k for s in _CONFIG_SKIP))


def _environment():
    if not _ENVIRONMENT:
        import equinox
        import jaxlib

        device = jax.devices()[0]
        _ENVIRONMENT.append((("source", _source_digest()), ("jax", jax.__version__),
                             ("jaxlib", jaxlib.__version__), ("equinox", equinox.__version__),
                             ("numpy", np.__version__), ("python", sys.version_info[:2]),
                             ("platform", device.platform), ("device", device.device_kind)))
    return _ENVIRONMENT[0]


def _register_outputs():
    from .raster import RasterStats

    try:
        jax.export.register_namedtuple_serialization(
            RasterStats, serialized_name="diffphong.raster.RasterStats")
    except ValueError:
        pass  # registered already (this module imported twice, as in a reload)


def _split(scene):
    leaves, treedef = jax.tree_util.tree_flatten(scene)
    arrays, statics, where = [], [], []
    for leaf in leaves:
        if isinstance(leaf, jax.Array):
            where.append(True)
            arrays.append(leaf)
        else:
            where.append(False)
            statics.append(leaf)
    return arrays, statics, tuple(where), treedef


def _read(path: str, header: bytes):
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except OSError:
        return None
    try:
        if not blob.startswith(_MAGIC):
            raise ValueError("not a diffphong program")
        (length,) = struct.unpack_from("<Q", blob, len(_MAGIC))
        start = len(_MAGIC) + 8
        if blob[start:start + length] != header:
            raise ValueError("another key")
        return jax.export.deserialize(bytearray(blob[start + length:]))
    except Exception:  # noqa: BLE001 - any unreadable file is a miss, rewritten below
        PROGRAM_STATS["unusable"] += 1
        return None


def _write(path: str, header: bytes, payload: bytes) -> None:
    from .atomic import atomic_write

    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with atomic_write(path) as f:
            f.write(_MAGIC + struct.pack("<Q", len(header)) + header + payload)
        PROGRAM_STATS["stored"] += 1
    except Exception:  # noqa: BLE001 - a read-only or full cache folder: run without storing
        pass


def _keys(entry, arrays, statics, where, treedef, extra=None):
    """The key of a program (with `extra`, the static arguments), or of its structure alone
    (extra None: the key of the capacity index). Raises Uncacheable."""
    key = (("entry", entry), _environment(), ("config", _config()),
           ("tree", _canon_tree(treedef)), ("array leaves", where),
           ("statics", tuple(_canon(s) for s in statics)),
           ("arrays", tuple((a.shape, str(a.dtype), bool(a.weak_type)) for a in arrays)))
    return key if extra is None else key + (("extra", tuple(_canon(e) for e in extra)),)


def _path(entry: str, header: bytes, suffix: str = _SUFFIX) -> str:
    return os.path.join(folder(), f"{entry}-{hashlib.sha256(header).hexdigest()[:32]}{suffix}")


def _index_path(entry, arrays, statics, where, treedef) -> tuple[str, str]:
    header = repr(_keys(entry, arrays, statics, where, treedef))
    return _path(entry, header.encode(), _INDEX_SUFFIX), header


def _read_index(path: str, header: str) -> list:
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        return [tuple(c) for c in data["capacities"]] if data.get("key") == header else []
    except (OSError, ValueError, KeyError, TypeError):
        return []


def _add_to_index(entry, arrays, statics, where, treedef, caps) -> None:
    """Records that a program of this structure is stored for the capacities `caps`, so
    that a later process can choose it for another mesh of the class (`stored_capacities`)."""
    from .atomic import atomic_write_json

    try:
        path, header = _index_path(entry, arrays, statics, where, treedef)
        known = _read_index(path, header)
        row = [x if isinstance(x, bool) else int(x) for x in caps]
        if tuple(row) not in known:
            atomic_write_json(path, {"key": header, "capacities": [list(c) for c in known] + [row]})
    except Exception:  # noqa: BLE001 - a read-only or full cache folder: no index
        pass


def stored_capacities(entry: str, scene) -> list:
    """The binning capacities (`raster.Capacities`) for which a program of `entry` with the
    structure and leaf shapes of the concrete, canonical `scene` is stored: another mesh of
    the class that fits one of them runs that program, with no compilation."""
    from .raster import Capacities

    if not enabled():
        return []
    arrays, statics, where, treedef = _split(scene)
    try:
        path, header = _index_path(entry, arrays, statics, where, treedef)
    except Uncacheable:
        return []
    out = []
    for row in _read_index(path, header):
        try:
            out.append(Capacities(*row))
        except TypeError:  # written by another version of Capacities: not this program's
            continue
    return out


def _load_or_export(entry, impl, arrays, statics, where, treedef, extra):
    try:
        key = _keys(entry, arrays, statics, where, treedef, extra)
    except Uncacheable:
        return None
    header = repr(key).encode()
    path = _path(entry, header)
    exported = _read(path, header)
    if exported is not None:
        PROGRAM_STATS["loaded"] += 1
        return jax.jit(exported.call)

    def body(array_leaves):
        it_a, it_s = iter(array_leaves), iter(statics)
        leaves = [next(it_a) if w else next(it_s) for w in where]
        return impl(jax.tree_util.tree_unflatten(treedef, leaves), *extra)

    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in arrays]
    try:
        exported = jax.export.export(jax.jit(body))(specs)
        payload = exported.serialize()
    except Exception:  # noqa: BLE001 - not exportable: the ordinary path traces it (and raises
        return None    # there whatever error tracing raises)
    _write(path, header, bytes(payload))
    if len(extra) == 1 and type(extra[0]).__name__ == "Capacities":
        _add_to_index(entry, arrays, statics, where, treedef, extra[0])
    return jax.jit(exported.call)


def run(entry: str, impl, fallback, scene, *extra):
    """`impl(scene, *extra)` through a stored program when the store is on and `scene` is
    concrete; otherwise (or for a structure that cannot be keyed) `fallback(scene, *extra)`,
    the entry's ordinary jitted function."""
    if not enabled():
        return fallback(scene, *extra)
    arrays, statics, where, treedef = _split(scene)
    if any(isinstance(a, jax.core.Tracer) for a in arrays) or \
            any(isinstance(s, jax.core.Tracer) for s in statics):
        return fallback(scene, *extra)
    try:
        fast = (entry, treedef, where, tuple((a.shape, a.dtype, a.weak_type) for a in arrays),
                tuple(_canon(s) for s in statics), extra, tuple(jax.config.values.items()))
        hash(fast)
    except (Uncacheable, TypeError):
        return fallback(scene, *extra)
    with _LOCK:
        program = PROGRAMS.get(fast, False)
    if program is False:
        program = _load_or_export(entry, impl, arrays, statics, where, treedef, extra)
        with _LOCK:
            PROGRAMS[fast] = program
    if program is None:
        return fallback(scene, *extra)
    return program(arrays)


_register_outputs()
