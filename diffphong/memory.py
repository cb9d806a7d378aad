"""Freed memory is kept in the process for reuse, not handed back to the kernel.

XLA's CPU runtime allocates a compiled program's buffers with `malloc` on every call and
frees them at the end. With glibc's defaults, blocks above the mmap threshold (at most 32
MiB) and the per-thread arenas' heaps come from `mmap` and go back with `munmap`, so every
call faults its buffers in again, one zeroed 4 KiB page at a time. On the 2-core VM of
BENCHMARKS.md the soft 256x256 forward+backward (20,480 faces, K=8) faulted in 77,116 pages
(about 300 MiB) per call, and a quarter of its CPU samples were in the kernel's page-fault
path (`perf record`). Keeping freed memory, as Dr.Jit's and PyTorch's caching allocators
do, took that call from 706 to 482-494 ms and its faults to none (ad-hoc script, 2026-12-16),
and the hard frame timed right after it was no longer slowed.

`keep_freed_memory` sets three glibc `mallopt` parameters: one arena for every thread (so
that large blocks come from the main heap), no `mmap` for blocks, and a trim threshold of
2 GiB (the heap gives memory back only when more than that is free at its top). The cost:
the process's resident memory stays near its peak. `import diffphong` calls it unless
DIFFPHONG_KEEP_MEMORY=0; elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["ENV", "keep_freed_memory", "kept"]

ENV = "DIFFPHONG_KEEP_MEMORY"
#: glibc's mallopt parameter numbers (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8
#: the heap returns memory to the kernel only when more than this is free at its top
TRIM_THRESHOLD = 2**31 - 1

_kept = False


def keep_freed_memory() -> bool:
    """Makes glibc keep freed memory for reuse (see the module doc). Returns whether the
    settings took effect (False on a C library without `mallopt`)."""
    global _kept
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = all(mallopt(param, value) == 1 for param, value in (
        (_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD)))
    _kept = _kept or ok
    return ok


def kept() -> bool:
    """Whether `keep_freed_memory` has taken effect in this process."""
    return _kept


def _from_environment() -> None:
    value = os.environ.get(ENV, "1").strip().lower()
    if value not in ("0", "false", "no", "off"):
        keep_freed_memory()
