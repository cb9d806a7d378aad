"""bench/compile_profile.py: kernels attributed to the functions they come from, and a
profiled compile that is a real compile even when the persistent cache holds the program."""

import jax
import jax.numpy as jnp

from diffphong_apps.bench.compile_profile import kernel_sources, profile_compile


def stage_one(x):
    return jnp.sin(x) * 3.0


def stage_two(y):
    return jnp.cos(y) + y[::-1]


def program(x):
    # the sort cannot fuse, so each stage is a kernel of its own
    return stage_two(jnp.sort(stage_one(x)))


def test_each_kernel_is_attributed_to_its_function():
    text = jax.jit(program).lower(jnp.ones(1000)).compile().as_text()
    sources = kernel_sources(text, package="tests")
    assert sorted(sources.values()) == ["test_compile_profile.py:stage_one",
                                        "test_compile_profile.py:stage_two"], sources


def test_profiled_compile_compiles_every_time():
    """Twice the same program, each a fresh lowering: with the tests' persistent cache on
    (conftest), the second would be a cache hit unless profile_compile turns it off."""
    assert jax.config.jax_compilation_cache_dir  # conftest turned the cache on
    runs = []
    for _ in range(2):
        jax.clear_caches()  # JAX's in-memory caches: only the persistent one may answer
        jax.jit(program).lower(jnp.ones(777)).compile()  # now in the persistent cache
        jax.clear_caches()
        runs.append(profile_compile(jax.jit(program).lower(jnp.ones(777)), package="tests"))
    for prof in runs:
        assert prof["kernels"] == 2
        assert prof["kernels_traced"] == 2, prof  # both kernels were compiled, not loaded
        assert prof["phases"]["kernel emission (MLIR), all threads"] > 0
        assert sum(k for k, _ in prof["by_source"].values()) == prof["kernels"]
        assert set(prof["by_source"]) == {"test_compile_profile.py:stage_one",
                                          "test_compile_profile.py:stage_two"}
    assert jax.config.jax_enable_compilation_cache  # restored
