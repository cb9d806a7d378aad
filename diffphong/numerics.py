"""Guarded primitives: finite values and finite gradients at the degenerate points.

The double-`where` pattern: the unsafe branch is fed a harmless input wherever it would be
undefined, so that neither the value nor the gradient of the discarded branch is NaN.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array


def safe_norm(v: Array, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm with gradient 0 (not NaN) at the zero vector."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def safe_normalize(v: Array, axis: int = -1) -> Array:
    """v / |v|, and 0 with gradient 0 for the zero vector."""
    sq = jnp.sum(v * v, axis=axis, keepdims=True)
    positive = sq > 0
    inv = jnp.where(positive, 1.0 / jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)
    return v * inv


def safe_pow(base: Array, exponent: Array) -> Array:
    """max(base, 0) ** exponent for exponent > 0, with finite derivatives in both arguments.

    exp(s log b) with the log guarded: at b ~ 0 the value is 0 and so are both derivatives
    (exact for s > 1; for s <= 1 the true derivative in b is infinite there and 0 is the
    finite choice), and the exponent's derivative b^s log b tends to 0 as well.
    """
    # Below 1e-18 the value is taken as 0: the derivative of log there (1/base) would overflow
    # float32, and base**s is negligible (< 1e-9 even for s = 0.5).
    positive = base > 1e-18
    log_base = jnp.log(jnp.where(positive, base, 1.0))
    return jnp.where(positive, jnp.exp(exponent * log_base), 0.0)


def safe_divide(num: Array, den: Array, tiny: float = 1e-30) -> Array:
    """num / den with den pushed away from 0 (keeping its sign)."""
    den = jnp.where(jnp.abs(den) < tiny, jnp.where(den < 0, -tiny, tiny), den)
    return num / den
