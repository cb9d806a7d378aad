"""Small dense linear algebra for the solvers, in plain XLA operations (no LAPACK call).

Why not `jax.scipy.linalg.cho_solve` / `jnp.linalg.lstsq`: on CPU these lower to jaxlib's
LAPACK custom calls, which split a batch of matrices over XLA's intra-op thread pool and
block a pool thread until the pieces are done. With several CPU devices in one process
(`--xla_force_host_platform_device_count`, `jax_num_cpu_devices`) each device's program runs
on a thread of that same pool; once every pool thread is blocked that way, the pieces they
wait for never run. `fitting.batch` under `vmap` on 2 CPU devices hung like this (jax
0.10.1, 2-core machine: geqrf/gesdd of a batch of 6 (5 problems padded) 1728x9 matrices,
potrf of 128 30x30 matrices per device; a batch of one per device, or 32 11x11, ran). The
systems here are p x p with p the number of free parameters (11 for a material and a
light), so an unblocked Cholesky in vector operations costs little next to the render of a
step, and batches under `vmap` into the same operations for every problem.
"""

from __future__ import annotations

import equinox.internal as eqxi
import jax
import jax.flatten_util as jfu
import jax.numpy as jnp
import lineax as lx

__all__ = ["PlainCholesky", "cholesky", "normal_lstsq", "spd_solve"]


def _factor(a: jax.Array, columns: int) -> jax.Array:
    """The first `columns` columns of the lower Cholesky factor of `a`, by LAPACK's
    unblocked left-looking order (dpotf2): column j is a[:, j] - L[:, :j] L[j, :j],
    scaled by the square root of its diagonal entry. NaN where `a` is not positive
    definite (as `jax.scipy.linalg.cho_factor` gives it). A fori_loop: unrolled, the
    solve of 11 unknowns compiled 3-8 times slower and ran slower under vmap."""
    rows = jnp.arange(a.shape[0])

    def column(j, low):
        v = a[:, j] - low @ low[j, :]  # columns j.. of `low` are still zero
        return low.at[:, j].set(jnp.where(rows >= j, v / jnp.sqrt(v[j]), 0.0))

    return jax.lax.fori_loop(0, columns, column, jnp.zeros_like(a))


def cholesky(a: jax.Array) -> jax.Array:
    """Lower-triangular L with L L^T = a, for a symmetric positive definite (p, p) `a`."""
    return _factor(a, a.shape[-1])


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """x with a x = b for symmetric positive definite `a` (p, p) and b (p,).

    The factorisation runs on [[a, b], [b^T, 0]]: the first p columns of its factor are L
    above and (L^-1 b)^T in the last row, so the forward substitution comes out of the
    same loop; then one back substitution L^T x = L^-1 b."""
    dtype = jnp.result_type(a, b, float)
    a, b = jnp.asarray(a, dtype), jnp.asarray(b, dtype)
    p = a.shape[-1]
    aug = jnp.zeros((p + 1, p + 1), a.dtype).at[:p, :p].set(a).at[p, :p].set(b).at[:p, p].set(b)
    low = _factor(aug, p)
    y = low[p, :p]
    low = low[:p, :p]

    def backward(i, x):  # from the last row up; entries above j of x are still zero
        j = p - 1 - i
        return x.at[j].set((y[j] - low[:, j] @ x) / low[j, j])

    return jax.lax.fori_loop(0, p, backward, jnp.zeros_like(b))


def normal_lstsq(a: jax.Array, b: jax.Array) -> jax.Array:
    """argmin_x |a x - b| for a (n, m) with n >= m, through the normal equations.

    The columns are scaled to unit norm first (so the Gram matrix has a unit diagonal and
    its condition number is that of the columns' directions, not of their sizes), and a
    ridge of m sqrt(n) eps (about the rounding of the Gram entries) on that unit diagonal
    keeps the factorisation finite where columns are parallel or zero: a zero column gets
    x = 0 (as the minimum-norm solution gives it), and elsewhere the ridge moves x by about
    that relative amount times the condition number. Meant for starts
    (`fitting.solve.linear_init`), not for final answers."""
    n, m = a.shape
    norms = jnp.sqrt(jnp.sum(a * a, axis=0))
    scale = jnp.where(norms > 0, 1.0 / jnp.where(norms > 0, norms, 1.0), 0.0)
    scaled = a * scale
    gram = scaled.T @ scaled
    ridge = m * (n ** 0.5) * float(jnp.finfo(a.dtype).eps)
    return scale * spd_solve(gram + ridge * jnp.eye(m, dtype=a.dtype), scaled.T @ b)


class PlainCholesky(lx.Cholesky):
    """`lineax.Cholesky` for positive definite operators, solving with `spd_solve`, so that
    optimistix's Gauss-Newton and dogleg steps (`lineax.Normal(PlainCholesky())`) make no
    LAPACK call either. The state holds the matrix; each solve factors it again (the
    solvers solve once per factorisation)."""

    def init(self, operator, options):
        del options
        if not lx.is_positive_semidefinite(operator):
            raise ValueError("PlainCholesky needs a positive definite operator")
        matrix = operator.as_matrix()
        if matrix.shape[0] != matrix.shape[1]:
            raise ValueError("PlainCholesky needs a square operator")
        # the state has lineax.Cholesky's shape (matrix, is-negative-definite flag), so that
        # its transpose and conj apply unchanged; the flag is always False here
        return matrix, eqxi.Static(False)

    def compute(self, state, vector, options):
        del options
        matrix, _ = state
        flat, unflatten = jfu.ravel_pytree(vector)
        return unflatten(spd_solve(matrix, flat)), lx.RESULTS.successful, {}
