"""The JAX in use computes a jitted pair of reductions that share an operand correctly.

jax/jaxlib 0.10.2 on x86-64 with AVX-512 gets about 30% of the signs wrong under jit (the same
shape as an edge-function or ray-triangle test); pyproject.toml excludes it. If an upgrade
brings the bug back, this test fails before any rendering test can mislead.
"""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

CHECK = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "jax_cpu_miscompile_check.py")


def _two_reductions(z, x, w):
    return (x[None] * z).sum(-1) * (w[None] * z).sum(-1)


def test_fused_reductions_match_float64_numpy():
    rng = np.random.default_rng(0)
    z = rng.standard_normal((512, 256, 3)).astype(np.float32)
    x = rng.standard_normal((256, 3)).astype(np.float32)
    w = rng.standard_normal((256, 3)).astype(np.float32)
    exact = (np.einsum("fk,pfk->pf", np.float64(x), np.float64(z))
             * np.einsum("fk,pfk->pf", np.float64(w), np.float64(z)))
    jitted = np.asarray(jax.jit(_two_reductions)(jnp.asarray(z), jnp.asarray(x), jnp.asarray(w)))
    wrong = np.mean(np.sign(jitted) != np.sign(exact))
    assert wrong < 1e-3, f"jax {jax.__version__} gets {100 * wrong:.1f}% of signs wrong under jit"
    np.testing.assert_allclose(jitted, exact, rtol=1e-3, atol=1e-3)


def test_not_the_known_broken_release():
    assert jax.__version__ != "0.10.2"


def test_shared_check_script_passes_where_present():
    if not os.path.exists(CHECK):
        import pytest
        pytest.skip("../shared/jax_cpu_miscompile_check.py is not beside this checkout")
    result = subprocess.run([sys.executable, CHECK], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
