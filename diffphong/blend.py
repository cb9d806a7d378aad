"""Blending fragments to the viewport: the hard z-buffer, and SoftRas aggregation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .raster import Fragments

#: the background's depth term in soft aggregation (SCENE_FORMAT.md)
BACKGROUND_EPS = 1e-10


def blend_hard(fragments: Fragments, colours: Float[Array, "H W K 3"],
               background: Float[Array, "3"]) -> Float[Array, "H W 3"]:
    """Nearest fragment's colour, or the background where no face is drawn."""
    return jnp.where(fragments.valid[..., 0, None], colours[..., 0, :], background)


def blend_soft(fragments: Fragments, colours: Float[Array, "H W K 3"], background: Float[Array, "3"],
               sigma: Array, gamma: Array, near: Array, far: Array) -> Float[Array, "H W 3"]:
    """colour = (sum_j w_j C_j + w_b bg) / (sum_j w_j + w_b), w_j = D_j exp(zn_j / gamma).

    Coverage D_j = sigmoid(dist2_j / sigma) with dist2 signed (+ inside). The exponents are
    shifted by their maximum (which cancels exactly, so it carries no gradient) before exp.

    The average is taken relative to the colour C_r of the heaviest term r (background
    included): colour = C_r + sum_j w_j (C_j - C_r) / sum_j w_j. Same value, but the derivative
    no longer cancels two terms of size |d log w_r| ~ 1/sigma or 1/gamma against each other
    (in float32 that cancellation left errors of a few 1e-2 where a barely covering near face
    outweighs a covering far one); the term of r itself is exactly zero.
    """
    valid = fragments.valid
    coverage = jax.nn.sigmoid(fragments.dist2 / sigma)
    zn = (far - fragments.depth) / (far - near)
    zn = jnp.where(valid, zn, -jnp.inf)
    shift = jax.lax.stop_gradient(jnp.maximum(jnp.max(zn, axis=-1, keepdims=True), BACKGROUND_EPS))
    w = jnp.where(valid, coverage * jnp.exp(jnp.where(valid, zn - shift, 0.0) / gamma), 0.0)
    w_b = jnp.exp((BACKGROUND_EPS - shift) / gamma)
    weights = jnp.concatenate([w, w_b], axis=-1)  # (H, W, K + 1)
    terms = jnp.concatenate([jnp.where(valid[..., None], colours, 0.0),
                             jnp.broadcast_to(background, w_b.shape + (3,))], axis=-2)
    heaviest = jnp.argmax(jax.lax.stop_gradient(weights), axis=-1)
    ref = jnp.take_along_axis(terms, heaviest[..., None, None], axis=-2)  # (H, W, 1, 3)
    num = jnp.sum(weights[..., None] * (terms - ref), axis=-2)
    return ref[..., 0, :] + num / jnp.sum(weights, axis=-1, keepdims=True)
