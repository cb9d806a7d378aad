"""Scaling: time and peak memory against faces and pixels, forward and forward+backward,
hard and soft; compile time cold and from the persistent compilation cache.

Each case runs in its own process (worker.py), so that its first call is a cold compile
and its peak resident memory is its own.
"""

from __future__ import annotations

import shutil
import tempfile

from .common import Table, run_worker

FULL_FACES = [(3, 256), (5, 256), (7, 256), (8, 1024)]  # (icosphere subdivisions, side)
FULL_PIXELS = [(5, 64), (5, 512), (5, 1024)]  # (5, 256) is in FULL_FACES
QUICK_FACES = [(3, 64), (4, 64)]
QUICK_PIXELS = [(3, 32), (3, 64)]


def _case_rows(table, cases, modes, repeats):
    for sub, side in cases:
        for mode in modes:
            r = run_worker({"subdivisions": sub, "width": side, "height": side, "mode": mode,
                            "k": 8, "backward": True, "repeats": repeats})
            if "error" in r:
                table.add(mode, None, f"{side}x{side}", None, None, None, None, r["error"])
                continue
            table.add(mode, r["faces"], f"{side}x{side}", 1e3 * r["forward_s"],
                      1e3 * r["forward_backward_s"], r["peak_rss_mib"],
                      r["forward_first_cpu_s"], "")


def run(quick: bool) -> list[Table]:
    columns = ["mode", "faces", "pixels", "forward ms", "forward+backward ms",
               "peak RSS MiB", "first render CPU s", "error"]
    repeats = 2 if quick else 3
    faces = Table("scaling_faces", "Scaling with faces (K=8 in soft mode)", list(columns))
    _case_rows(faces, QUICK_FACES if quick else FULL_FACES, ("hard", "soft"), repeats)
    pixels = Table("scaling_pixels", "Scaling with pixels", list(columns))
    _case_rows(pixels, QUICK_PIXELS if quick else FULL_PIXELS, ("hard", "soft"), repeats)
    for t in (faces, pixels):
        t.notes.append("peak RSS: the whole process (Python, JAX, compiled code, buffers); "
                       "each row is a fresh process")
        t.notes.append("first render CPU s: process CPU time of the first call (trace, "
                       "compile, run); wall time on a shared machine inflates it further")
    return [faces, pixels, compile_table(quick)]


def compile_table(quick: bool) -> Table:
    table = Table("compile", "Compile time of a render: cold and from the persistent cache",
                  ["mode", "faces", "pixels", "cache", "first call wall s", "first call CPU s",
                   "steady call ms", "compile wall s (first - steady)", "error"])
    sub, side = (3, 64) if quick else (5, 256)
    folder = tempfile.mkdtemp(prefix="diffphong-bench-cache-")
    try:
        for mode in ("hard", "soft"):
            # the stored program lowers to another module than the ordinary path's, so each
            # way has its own cold row: the warm row finds what its cold row wrote
            for label, stored in (("cold, XLA cache only", False),
                                  ("warm, XLA cache only", False),
                                  ("cold, XLA cache + stored program", True),
                                  ("warm, XLA cache + stored program", True)):
                r = run_worker({"subdivisions": sub, "width": side, "height": side,
                                "mode": mode, "k": 8, "repeats": 3, "cache_dir": folder,
                                "program_cache": stored, "keep_memory": False})
                if "error" in r:
                    table.add(mode, None, f"{side}x{side}", label, None, None, None, None,
                              r["error"])
                    continue
                table.add(mode, r["faces"], f"{side}x{side}", label, r["forward_first_s"],
                          r["forward_first_cpu_s"], 1e3 * r["forward_s"],
                          r["forward_first_s"] - r["forward_s"], "")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    table.notes.append("each row is a fresh process; the warm rows reuse the cache the cold "
                       "row of the same mode wrote (diffphong.enable_compile_cache)")
    table.notes.append("with a user's default settings: freed memory is not kept "
                       "(glibc's defaults, whatever the bench runs with), because the single "
                       "malloc arena that keeping needs costs compiles about 18% more CPU "
                       "(BENCHMARKS.md, \"Kept freed memory\")")
    table.notes.append("XLA cache only: JAX's persistent cache alone "
                       "(DIFFPHONG_PROGRAM_CACHE=0), so a warm process still traces and lowers "
                       "the render before it finds the executable; + stored program: the "
                       "command line's default, the lowered program that diffphong.programs "
                       "stored is loaded instead, so a warm process does neither")
    return table
