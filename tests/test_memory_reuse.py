"""`diffphong.keep_freed_memory()` makes glibc keep freed memory (diffphong.memory): once the
heap has grown to what a compiled program needs, its next runs reuse the freed buffers
instead of faulting fresh zeroed pages in. Counted with the kernel's minor page faults per
call, in fresh processes, against the same program with glibc's defaults; the same through
glibc's own variables (`memory.allocator_environment`, what the bench gives its workers);
and `import diffphong` alone changes nothing, whatever DIFFPHONG_KEEP_MEMORY says."""

import json
import os
import platform
import subprocess
import sys

import pytest

PROBE = r"""
import json, os, resource
import diffphong, diffphong.memory
if os.environ.get("CALL_KEEP") == "1":
    diffphong.keep_freed_memory()
import jax, jax.numpy as jnp
# 16 Mi floats: the barrier makes XLA materialize x * 2 + 1, a 64 MiB temporary buffer
# that every call allocates and frees (the output is one number)
f = jax.jit(lambda x: jax.lax.optimization_barrier(x * 2.0 + 1.0).sum())
x = jnp.ones((1 << 24,), jnp.float32)
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
calls = []
for _ in range(20):
    before = faults()
    f(x).block_until_ready()
    calls.append(faults() - before)
print(json.dumps({"kept": diffphong.memory.kept(), "faults": calls}))
"""

PAGES = (1 << 26) // 4096  # the 64 MiB buffer in 4 KiB pages


def _probe(keep: str, probe: str = PROBE, **env) -> dict:
    base = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env = dict(base, CALL_KEEP=keep, DIFFPHONG_KEEP_MEMORY="1", JAX_PLATFORMS="cpu", **env)
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


glibc = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                           reason="mallopt is glibc's")


@glibc
def test_freed_buffers_are_reused_not_faulted_in_again():
    kept, default = _probe("1"), _probe("0")
    assert kept["kept"] and not default["kept"]
    # glibc's default maps a block this large afresh on every call (its mmap threshold is
    # at most 32 MiB), so every call faults the whole buffer in
    assert min(default["faults"][10:]) >= PAGES // 2
    # kept: after the heap has grown (the first calls may fault while it does), most calls
    # fault nothing (when this test was written, calls 5-20 faulted 0-1 pages, with at most
    # two relapses of a whole buffer in the runs looked at)
    quiet = sum(n < 64 for n in kept["faults"][10:])
    assert quiet >= 6, kept["faults"]


@glibc
def test_the_allocator_environment_keeps_memory_in_a_new_process():
    """glibc's own variables, set before the process starts (the bench's workers), do what
    the call does; `import diffphong` with DIFFPHONG_KEEP_MEMORY=1 alone does nothing."""
    from diffphong.memory import allocator_environment

    by_environment = _probe("0", **allocator_environment())
    assert by_environment["kept"]
    assert sum(n < 64 for n in by_environment["faults"][10:]) >= 6, by_environment["faults"]
    imported = _probe("0")
    assert not imported["kept"]
    assert min(imported["faults"][10:]) >= PAGES // 2


CAP_PROBE = r"""
import ctypes, json, time
import diffphong, diffphong.memory as memory
memory.keep_freed_memory()
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jax.lax.optimization_barrier(x * 2.0 + 1.0).sum())
x = jnp.ones((1 << 24,), jnp.float32)
for _ in range(3):
    f(x).block_until_ready()
del x
time.sleep(4 * memory.WATCH_INTERVAL)  # the watcher looks at the heap in the meantime
print(json.dumps({"cap": memory.cap_bytes(), "resident": memory.resident_anonymous()}))
"""


@glibc
def test_kept_memory_is_capped():
    """Above the cap, the watcher hands the free heap back to the kernel (malloc_trim): with
    a cap of 16 MiB the freed 64 MiB buffers (and the deleted input) are not kept resident;
    with 1 GiB they are."""
    small = _probe("1", CAP_PROBE, DIFFPHONG_KEEP_MEMORY_MAX="16")
    large = _probe("1", CAP_PROBE, DIFFPHONG_KEEP_MEMORY_MAX="1024")
    assert small["cap"] == 16 * 2**20 and large["cap"] == 2**30
    assert large["resident"] - small["resident"] >= 64 * 2**20
