"""Where a render's cold compile goes: XLA's own trace of the compile, kernel by kernel.

XLA's CPU backend turns every fusion into a kernel of its own and compiles each through its
emitters (MLIR) and LLVM, on the machine's cores. The time of a cold compile therefore
follows the number of kernels more than the size of the program. This module compiles the
render of a scene once more (JAX's persistent cache bypassed), records the compile with
`jax.profiler` (XLA's TraceMe events: `FusionCompiler::Compile` per kernel, with its module
name, `JitCompiler::Compile` for the machine code, the HLO pass pipelines), and attributes
each kernel to the diffphong function that its operations come from, by the source
locations that JAX writes into the HLO (`StackFrames`). The event names are XLA internals;
where a jaxlib does not emit them, the table says so instead of guessing.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import shutil
import tempfile
import time

import jax

#: XLA trace events summed into the table's phase rows (as this jaxlib names them)
PHASES = {
    "HLO passes": ("HLO passes through layout assignment", "HLO passes after layout assignment"),
    "kernel emission (MLIR), all threads": ("FusionCompiler::Compile",),
    "machine code (LLVM), wall": ("JitCompiler::Compile",),
}


def _sections(text: str) -> dict[str, list[str]]:
    """The HLO module's source tables (FileNames, FunctionNames, FileLocations, StackFrames)."""
    out = {}
    for name in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
        marker = f"\n{name}\n"
        if marker in text:
            out[name] = text.split(marker, 1)[1].split("\n\n", 1)[0].splitlines()
    return out


def kernel_sources(hlo_text: str, package: str = "diffphong") -> dict[str, str]:
    """Per fusion (kernel) of a compiled HLO module's text: the innermost function of
    `package` that most of its operations come from ("file.py:function"), or "?" where the
    module carries no source location for it (XLA's own rewrites, e.g. of a cumulative sum)."""
    sec = _sections(hlo_text)
    if len(sec) < 4:
        return {}
    files = {int(l.split()[0]): l.split('"')[1] for l in sec["FileNames"]}
    funcs = {int(l.split()[0]): l.split('"')[1] for l in sec["FunctionNames"]}
    locs, frames = {}, {}
    for line in sec["FileLocations"]:
        d = dict(re.findall(r"(\w+)=(\d+)", line))
        locs[int(line.split()[0])] = (files[int(d["file_name_id"])], funcs[int(d["function_name_id"])])
    for line in sec["StackFrames"]:
        d = dict(re.findall(r"(\w+)=(\d+)", line))
        frames[int(line.split()[0])] = (int(d["file_location_id"]), int(d["parent_frame_id"]))

    def innermost(frame_id: int) -> str | None:
        seen = set()
        while frame_id in frames and frame_id not in seen:
            seen.add(frame_id)
            loc, parent = frames[frame_id]
            path, func = locs[loc]
            if f"/{package}/" in path.replace(os.sep, "/"):
                return f"{os.path.basename(path)}:{func}"
            frame_id = parent
        return None

    computation_frames: dict[str, list[int]] = {}
    current = None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%(\S+) .*\{$", line)
        if head:
            current = computation_frames.setdefault(head.group(1), [])
            continue
        found = re.search(r"stack_frame_id=(\d+)", line)
        if current is not None and found:
            current.append(int(found.group(1)))
    out = {}
    for line in hlo_text.splitlines():
        m = re.match(r"^\s*(?:ROOT )?%(\S+) = .*? fusion\(.*calls=%([\w.\-]+)", line)
        if m:
            votes = collections.Counter(
                f for f in map(innermost, computation_frames.get(m.group(2), [])) if f)
            out[m.group(1)] = votes.most_common(1)[0][0] if votes else "?"
    return out


def _trace_events(folder: str) -> list[dict]:
    paths = sorted(glob.glob(os.path.join(folder, "**", "*.trace.json.gz"), recursive=True)) or \
        sorted(glob.glob(os.path.join(folder, "**", "*.json.gz"), recursive=True))
    if not paths:
        return []
    with gzip.open(paths[-1]) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    return [e for e in events if e.get("ph") == "X"]


def _use_persistent_cache(on: bool) -> None:
    """Turns JAX's persistent cache on or off for the compiles that follow. JAX decides once
    per process whether the cache is used and remembers it, so the flag alone would not
    take effect after the first compile: its cache module is also reset (jax._src, an
    internal module; where a jaxlib lacks it, the profile says when the compile was a hit)."""
    jax.config.update("jax_enable_compilation_cache", on)
    try:
        from jax._src import compilation_cache
        compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        pass


def _kernel_name(module: str) -> str:
    return module.removesuffix("_kernel_module").removeprefix("__compute_module_")


def profile_compile(lowered, package: str = "diffphong") -> dict:
    """Compiles `lowered` (a fresh `jax.jit(...).lower(...)`) with the persistent cache off
    and JAX's profiler on. Returns the wall and CPU seconds of the compile, the kernels, the
    phases' seconds and, per source function of `package`, [kernels, emitter seconds]."""
    folder = tempfile.mkdtemp(prefix="diffphong-compile-trace-")
    cache_on = jax.config.jax_enable_compilation_cache
    try:
        _use_persistent_cache(False)  # a real compile, not a cache hit
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        try:
            start, cpu = time.perf_counter(), time.process_time()
            compiled = lowered.compile()
            wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        finally:
            jax.profiler.stop_trace()
        events = _trace_events(folder)
    finally:
        _use_persistent_cache(cache_on)
        shutil.rmtree(folder, ignore_errors=True)
    text = compiled.as_text()
    sources = kernel_sources(text, package)
    phases = {name: sum(e["dur"] for e in events if e["name"] in names) / 1e6
              for name, names in PHASES.items()}
    per_kernel = collections.defaultdict(float)
    for e in events:
        if e["name"] == "FusionCompiler::Compile":
            per_kernel[_kernel_name(str(e.get("args", {}).get("module", "?")))] += e["dur"] / 1e6
    by_source: dict[str, list] = collections.defaultdict(lambda: [0, 0.0])
    for kernel, source in sources.items():
        by_source[source][0] += 1
        by_source[source][1] += per_kernel.get(kernel, 0.0)
    return {"wall_s": wall, "cpu_s": cpu, "kernels": len(sources), "traced": bool(events),
            "kernels_traced": len(per_kernel), "phases": phases, "by_source": dict(by_source)}
