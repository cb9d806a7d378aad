"""Freed memory is kept in the process for reuse, not handed back to the kernel.

XLA's CPU runtime allocates a compiled program's buffers with `malloc` on every call and
frees them at the end. With glibc's defaults, blocks above the mmap threshold (at most 32
MiB) and the per-thread arenas' heaps come from `mmap` and go back with `munmap`, so every
call faults its buffers in again, one zeroed 4 KiB page at a time. On the 2-core VM of
BENCHMARKS.md the soft 256x256 forward+backward (20,480 faces, K=8) faulted in 77,116 pages
(about 300 MiB) per call, and a quarter of its CPU samples were in the kernel's page-fault
path (`perf record`). Keeping freed memory, as Dr.Jit's allocator and PyTorch's CUDA
caching allocator do, took that call from 706 to 482-494 ms and its faults to none (ad-hoc script, 2026-12-16),
and the hard frame timed right after it was no longer slowed.

`keep_freed_memory` sets three glibc `mallopt` parameters: one arena for every thread (so
that large blocks come from the main heap), no `mmap` for blocks, and a trim threshold of
2 GiB (the heap gives memory back only when more than that is free at its top). Kept
memory is capped: without `mmap`, a freed block can be reused only by blocks that fit in
it, so programs of different sizes (a forward, then a forward+backward) leave holes, and
the 1024x1024 soft scaling cases of BENCHMARKS.md peaked at twice their resident memory
(18.4 against 5.8 GiB at 1.3M faces). A daemon thread therefore looks at the heap every
half second and, when more than the cap of freed memory is resident (anonymous resident
memory minus what malloc has handed out, `mallinfo2`; the cap is DIFFPHONG_KEEP_MEMORY_MAX
in MiB, by default 1 GiB: `cap_bytes`), hands the free pages back (`malloc_trim`), as a
caching allocator with a limit does. With a cap of 2.9 GiB the 1024x1024 soft case of 20,480
faces peaked at 8.2 GiB, against 5.5 GiB with the allocator's defaults.

It is opt-in, and `import diffphong` never does it: a program calls
`diffphong.keep_freed_memory()` before the work, or starts a process with the glibc settings
of `allocator_environment()` in its environment (glibc reads them when it starts, so they
reach child processes that a caching allocator's call could not). The command line calls it
with DIFFPHONG_KEEP_MEMORY=1; `diffphong bench` does both for itself and its worker
processes (its tables record it) unless DIFFPHONG_KEEP_MEMORY=0. Not the default: the single arena that removes the faults makes
XLA's compile threads share one lock. Compiling four small scenes took 18% more CPU with it
(means of 112.8 against 95.3 s), and a process that compiled 54 programs 713 against 610 s
(BENCHMARKS.md, "Kept freed memory", 2026-12-17). The cap's watcher never trimmed there. Two or four arenas
removed the faults only in some processes.
Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
import time

__all__ = ["ENV", "ENV_MAX", "allocator_environment", "cap_bytes", "keep_freed_memory",
           "kept"]

ENV = "DIFFPHONG_KEEP_MEMORY"
ENV_MAX = "DIFFPHONG_KEEP_MEMORY_MAX"
#: seconds between two looks at the heap's free memory
WATCH_INTERVAL = 0.5
#: glibc's mallopt parameter numbers (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8
#: the heap returns memory to the kernel only when more than this is free at its top
TRIM_THRESHOLD = 2**31 - 1

_kept = False
#: how many times the watcher has handed freed memory back (a one-element list)
TRIMS = [0]
_watcher: threading.Thread | None = None


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]


def cap_bytes() -> int:
    """Freed memory kept resident at most: DIFFPHONG_KEEP_MEMORY_MAX MiB, or 1 GiB (an eighth
    of the physical memory if that is less, but at least 256 MiB). 1 GiB holds what the
    256x256 soft forward+backward frees between two calls (about 300 MiB)."""
    env = os.environ.get(ENV_MAX, "").strip()
    if env:
        try:
            return max(0, int(float(env) * 2**20))
        except ValueError:
            raise ValueError(f"{ENV_MAX}={env!r}: expected a number of MiB") from None
    try:
        physical = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        physical = 8 * 2**30
    return max(256 * 2**20, min(2**30, physical // 8))


def resident_anonymous() -> int:
    """Bytes of this process's memory that are resident and not file-backed (/proc/self/statm:
    resident minus shared pages)."""
    with open("/proc/self/statm") as fh:
        fields = fh.read().split()
    return (int(fields[1]) - int(fields[2])) * os.sysconf("SC_PAGE_SIZE")


def resident_free(libc) -> int:
    """An estimate of the freed heap memory that is still resident: anonymous resident memory
    minus what malloc has handed out (`mallinfo2`'s uordblks). Python's own small-object
    arenas, thread stacks and other mappings count as free here: an overestimate."""
    libc.mallinfo2.restype = _MallInfo2
    return resident_anonymous() - int(libc.mallinfo2().uordblks)


def _watch(libc, cap: int) -> None:
    trim = libc.malloc_trim
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    while True:
        time.sleep(WATCH_INTERVAL)
        if resident_free(libc) > cap:
            trim(0)  # gives back the free pages, in the middle of the heap too
            TRIMS[0] += 1


def keep_freed_memory() -> bool:
    """Makes glibc keep freed memory for reuse, up to `cap_bytes()` of it (see the module
    doc). Returns whether the settings took effect (False on a C library without
    `mallopt`, `mallinfo2` and `malloc_trim`)."""
    global _kept, _watcher
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.mallinfo2, libc.malloc_trim  # noqa: B018 - the cap needs both
    except (OSError, AttributeError):
        return False
    cap = cap_bytes()
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = all(mallopt(param, value) == 1 for param, value in (
        (_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD)))
    if ok and _watcher is None:
        _watcher = threading.Thread(target=_watch, args=(libc, cap), daemon=True,
                                    name="diffphong-memory-cap")
        _watcher.start()
    _kept = _kept or ok
    return ok


def allocator_environment() -> dict[str, str]:
    """The environment variables through which glibc takes `keep_freed_memory`'s settings in
    a new process: one arena, no mmap for blocks, and the trim threshold at the cap
    (`cap_bytes`), which stands in for the watcher there: the heap's top is handed back once
    more than the cap is free at it."""
    return {"MALLOC_ARENA_MAX": "1", "MALLOC_MMAP_MAX_": "0",
            "MALLOC_TRIM_THRESHOLD_": str(min(cap_bytes(), TRIM_THRESHOLD))}


def kept() -> bool:
    """Whether freed memory is kept in this process: `keep_freed_memory` has taken effect,
    or the process started with `allocator_environment()`'s settings."""
    started = all(os.environ.get(k) == v for k, v in (("MALLOC_ARENA_MAX", "1"),
                                                       ("MALLOC_MMAP_MAX_", "0")))
    return _kept or started
