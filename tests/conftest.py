"""Shared fixtures. `x64` runs a test with float64 everywhere (load scenes inside the test).

The whole session, and every process it starts, runs with the same settings, whatever test
comes first. Before, an in-process `diffphong bench` turned on JAX's persistent cache and
freed memory kept for every test after it, and a warm cache took the default suite from 910 s
to 493 s (2026-12-17).
- JAX's persistent compilation cache is on from the start, in a folder of the tests' own
  (`DIFFPHONG_CACHE_DIR`, by default `~/.cache/diffphong/jax-tests`), so a rerun recompiles
  only what changed.
- Stored render programs (diffphong/programs.py) are off, so that trace counts mean what the
  tests say; tests/test_programs.py turns them on where it tests them.
- Freed memory is not kept (diffphong/memory.py; tests/test_memory_reuse.py sets it per
  process).
- XLA's C++ log is quiet (`TF_CPP_MIN_LOG_LEVEL=3`, as the command line sets it): with the
  persistent cache on, XLA logs a harmless "machine feature ... not supported" line for
  every executable it loads, and those lines would fill a failing test's captured stderr.
  tests/test_cli_errors.py removes it where it checks that the command line sets it itself.
"""

import os

os.environ.setdefault("DIFFPHONG_CACHE_DIR", os.path.join(
    os.path.expanduser("~"), ".cache", "diffphong", "jax-tests"))
os.environ.setdefault("DIFFPHONG_PROGRAM_CACHE", "0")
os.environ.setdefault("DIFFPHONG_KEEP_MEMORY", "0")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # read when jaxlib loads, just below

import jax  # noqa: E402
import pytest  # noqa: E402

from diffphong import enable_compile_cache  # noqa: E402

enable_compile_cache()


@pytest.fixture
def x64():
    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)
