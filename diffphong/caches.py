"""Every cache and counter of diffphong and its fitter, in one place, and `clear_caches()`.

What each holds, and its key:

- `CAPACITIES`: the binning capacities that fit a scene structure (`jax.tree_util` structure
  of the canonical scene) — the ones the last render, `rasterize` or `fitting.fit_batch` of
  that structure ended with. A render of the same structure starts from them, so a value
  change never re-counts or recompiles. Render and fit-batch share it.
- `RESERVED`: per structure, the grown capacities `render.reserve_capacities` set for fits
  that move the geometry under a trace (where capacities cannot grow).
- `TRACE_COUNTS`: how many times each jitted entry point was traced (a trace is a
  compilation): "render", "rasterize", "shade", the fitter's programs. For tests and the bench.
- `PROGRAMS` / `PROGRAM_STATS`: the stored render programs this process has loaded
  (`diffphong.programs`: key -> callable), and how many were stored, loaded or unusable.
- `COMPILED`: the fitter's ahead-of-time compiled programs, keyed by (owner, structure and
  shapes of the arguments): `fitting.fit`'s solver and report, `fitting.fit_batch`'s
  sharded solver.
- `LEAF_SLOTS`: per (parameter layout, scene structure), where the free leaves sit among a
  scene's flat leaves (`fitting.fit_batch` writes its results into many scenes at once).
- `PADDED`: the padded copies of recently rendered meshes (`sizes.pad_mesh`), keyed by the
  identity of the mesh's arrays (JAX arrays and read-only faces cannot change), at most
  `PADDED_MAX` of them: rendering the same mesh again pads nothing.
- `CLOSED`: whether a concrete face array is a closed mesh (`closed_meshes.is_closed`), keyed
  by its identity like `PADDED`, at most `PADDED_MAX` of them.
- `CONVEX`: whether a closed mesh of concrete vertices is convex (`closed_meshes.is_convex`),
  keyed by the identities of its vertex and face arrays, at most `PADDED_MAX` of them.
- `CONVEX_KEYS`: per capacity key of a structure with convex meshes marked, the key without
  the mark (`render.capacity_key`: a trace of its vertices, which knows no convex mesh,
  shares the capacities).
- `COMPILE_SPANS`: (start, end, event) of every trace, lowering and backend compile JAX
  reported since something started listening (`listen_for_compiles`: a fit, the command
  line): a fit's `compile_seconds` is their union over its run, and
  `backend_compiles_since` counts the programs XLA compiled.

Nothing else in diffphong or fitting keeps state between calls, apart from what JAX itself
caches (its jit caches and, where enabled, its persistent compilation cache on disk).
`enable_compile_cache()` turns that persistent cache on.
"""

from __future__ import annotations

import os
from collections import Counter

__all__ = ["CAPACITIES", "CLOSED", "COMPILED", "CONVEX", "CONVEX_KEYS", "COMPILE_SPANS",
           "LEAF_SLOTS", "PADDED", "PROGRAMS", "PROGRAM_STATS",
           "RESERVED", "TRACE_COUNTS", "backend_compiles_since", "clear_caches",
           "compile_seconds_since", "enable_compile_cache", "listen_for_compiles"]

CAPACITIES: dict = {}
RESERVED: dict = {}
TRACE_COUNTS: Counter = Counter()
PROGRAMS: dict = {}
PROGRAM_STATS: Counter = Counter(stored=0, loaded=0, unusable=0)
COMPILED: dict = {}
LEAF_SLOTS: dict = {}
COMPILE_SPANS: list = []
PADDED: dict = {}
CLOSED: dict = {}
CONVEX: dict = {}
CONVEX_KEYS: dict = {}
PADDED_MAX = 8
COMPILE_LISTENING: list = []  # [True] once the listener is registered (it stays)
#: JAX's monitoring events of a compilation (jax.monitoring duration events)
BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration", BACKEND_COMPILE)


CACHE_HIT = "/jax/compilation_cache/cache_hits"


def _record_span(event, start, end, **kwargs):
    if event in COMPILE_EVENTS:
        COMPILE_SPANS.append((start, end, event))


def _record_event(event, **kwargs):
    if event == CACHE_HIT:  # inside a backend-compile span: the program came from the disk
        import time

        COMPILE_SPANS.append((time.time(), time.time(), event))


def listen_for_compiles() -> None:
    """Starts recording JAX's compile spans (`COMPILE_SPANS`), once per process. Called by
    whatever reports compile time (a fit, the command line), never at import."""
    if not COMPILE_LISTENING:
        import jax

        jax.monitoring.register_event_time_span_listener(_record_span)
        jax.monitoring.register_event_listener(_record_event)
        COMPILE_LISTENING.append(True)


def compile_seconds_since(t0: float) -> float:
    """Seconds (wall clock, overlaps merged) that JAX spent tracing, lowering and compiling
    since time.time() was t0 (with `listen_for_compiles` on)."""
    spans = sorted((max(a, t0), b) for a, b, event in COMPILE_SPANS
                   if b > t0 and event != CACHE_HIT)
    total, cur_a, cur_b = 0.0, None, None
    for a, b in spans:
        if cur_b is None or a > cur_b:
            total += 0.0 if cur_b is None else cur_b - cur_a
            cur_a, cur_b = a, b
        else:
            cur_b = max(cur_b, b)
    return total + (0.0 if cur_b is None else cur_b - cur_a)


def backend_compiles_since(t0: float) -> tuple[int, int]:
    """(compiled, from the disk): how many programs XLA compiled, and how many of those it
    asked for it found in its persistent cache instead, since time.time() was t0 (with
    `listen_for_compiles` on)."""
    asked = sum(1 for a, _, event in COMPILE_SPANS if event == BACKEND_COMPILE and a >= t0)
    hits = sum(1 for a, _, event in COMPILE_SPANS if event == CACHE_HIT and a >= t0)
    return asked - hits, hits


def clear_caches(jax_caches: bool = False) -> None:
    """Empties every cache and counter above, so that the next call of each entry point
    counts, sizes and compiles (or loads) afresh, as in a new process.

    With `jax_caches`, also `jax.clear_caches()`: JAX's in-memory jit caches of every
    function in the process (not only diffphong's), which frees the compiled executables.
    Files on disk (JAX's persistent cache, stored programs) are kept."""
    for store in (CAPACITIES, RESERVED, PROGRAMS, COMPILED, LEAF_SLOTS, COMPILE_SPANS, PADDED,
                  CLOSED, CONVEX, CONVEX_KEYS):
        store.clear()
    TRACE_COUNTS.clear()
    for name in PROGRAM_STATS:
        PROGRAM_STATS[name] = 0
    if jax_caches:
        import jax

        jax.clear_caches()


def default_cache_folder() -> str:
    """`DIFFPHONG_CACHE_DIR`, else `~/.cache/diffphong/jax`."""
    return os.environ.get("DIFFPHONG_CACHE_DIR",
                          os.path.join(os.path.expanduser("~"), ".cache", "diffphong", "jax"))


def enable_compile_cache(folder: str | None = None) -> bool:
    """JAX's persistent compilation cache in `folder` (default `default_cache_folder()`)
    and, beside it, stored render programs (`diffphong.programs`): a later process neither
    recompiles nor retraces a render structure it has seen. Returns False, changing
    nothing, where the folder cannot be made (a read-only home): diffphong then runs
    without the cache rather than fail."""
    import jax

    folder = default_cache_folder() if folder is None else folder
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return False
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return True
