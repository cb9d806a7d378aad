"""The host-side algebra of texture fits (`fitting.texels`): one channel's texel matrix from
its nine-point stencil in LAPACK's banded storage, its banded Cholesky factor, the solves of
the texel blocks, the Schur complement of the other numbers, the variable-projection step, and
the diagonal of the inverse by Takahashi's recurrence. Float64 NumPy/SciPy; the caller limits
BLAS to one thread."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg

#: a texel whose information (diagonal of J^T J) is at most this fraction of the median
#: texel's is unseen: no weighted pixel samples it (float32 dust aside)
UNSEEN = 1e-12
#: relative diagonal added to every texel block: J^T J is positive semi-definite, and its
#: float32 assembly can make directions that few pixels determine (grazing views, pixels
#: sparser than texels) slightly indefinite; the step's fixed point is not moved by it
JITTER = 1e-6

# offsets (rows, columns) of the nine-point stencil: code = 3 (di + 1) + (dj + 1)
_UPPER = ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1))  # the upper half of the band


def _banded(stencil: np.ndarray, width: int, keep: np.ndarray) -> np.ndarray:
    """The upper band (LAPACK's storage for `scipy.linalg.cholesky_banded`) of one channel's
    texel matrix from its stencil (T, 9): texel q couples q + di * width + dj. The rows and
    columns of the texels not in `keep` are left out (zero)."""
    count, band = stencil.shape[0], width + 1
    ab = np.zeros((band + 1, count))
    for di, dj in _UPPER:
        offset, code = di * width + dj, 3 * (di + 1) + (dj + 1)
        if offset < count:
            both = keep[:count - offset] & keep[offset:]
            ab[band - offset, offset:] = np.where(both, stencil[:count - offset, code], 0.0)
    return ab


class _Factored(NamedTuple):
    chol: list           # per unit, per channel: the banded Cholesky factor
    seen: list           # per unit: (T, C) bool


def _factor(lin, units, lam: float, seen=None) -> _Factored:
    chol, seen_out = [], []
    for j, u in enumerate(units):
        stencil = np.asarray(lin["stencil"][j], np.float64)
        diag = stencil[:, 4, :]
        if seen is None:
            positive = diag[diag > 0]
            floor = UNSEEN * float(np.median(positive)) if positive.size else np.inf
            s = diag > floor
        else:
            s = seen[j]
        per_channel = []
        for c in range(u.shape[2]):
            ab = _banded(stencil[:, :, c], u.shape[1], s[:, c])
            main = ab[-1]
            main[:] = np.where(s[:, c], main * (1.0 + lam + JITTER), 1.0)
            # rows and columns of unseen texels are identity: their step is 0
            per_channel.append(scipy.linalg.cholesky_banded(ab, lower=False))
        chol.append(per_channel)
        seen_out.append(s)
    return _Factored(chol, seen_out)


def _solve_blocks(f: _Factored, lin, units):
    """Per unit and channel: B^-1 [g, coupling] (zero rows for unseen texels)."""
    y, x = [], []
    for j, u in enumerate(units):
        g = np.asarray(lin["g"][j], np.float64)
        coupling = np.asarray(lin["coupling"][j], np.float64)
        yu, xu = np.zeros_like(g), np.zeros_like(coupling)
        for c in range(u.shape[2]):
            s = f.seen[j][:, c]
            rhs = np.concatenate([g[:, c:c + 1], coupling[:, c, :]], axis=1) * s[:, None]
            sol = scipy.linalg.cho_solve_banded((f.chol[j][c], False), rhs)
            yu[:, c], xu[:, c, :] = sol[:, 0], sol[:, 1:]
        y.append(yu)
        x.append(xu)
    return y, x


def _schur(lin, units, y, x, lam: float):
    """theta's Schur complement S and right-hand side (for the damped step)."""
    a = np.asarray(lin["a_theta"], np.float64)
    s = a + lam * np.diag(np.diag(a))
    rhs = -np.asarray(lin["g_theta"], np.float64)
    for j in range(len(units)):
        coupling = np.asarray(lin["coupling"][j], np.float64)
        s = s - np.einsum("tcp,tcq->pq", coupling, x[j])
        rhs = rhs + np.einsum("tcp,tc->p", coupling, y[j])
    return s, rhs


def _theta_step(lin, units, lam: float):
    """The variable-projection step at a point whose texels are optimal for its theta: the
    damped Schur complement's step in theta, and the texels' first-order change with it."""
    f = _factor(lin, units, 0.0)
    y, x = _solve_blocks(f, lin, units)
    s, rhs = _schur(lin, units, y, x, lam)
    d_theta = np.linalg.solve(s, rhs) if s.size else np.zeros(0)
    d_tex = [-(yu + np.einsum("tcp,p->tc", xu, d_theta)) for yu, xu in zip(y, x)]
    return d_theta, d_tex, float(d_theta @ rhs)


def _texel_optimum(lin, units):
    """The texels' change to their least-squares optimum with theta fixed (the image is
    linear in them: one solve), and the cost there."""
    f = _factor(lin, units, 0.0)
    y, _ = _solve_blocks(f, lin, units)
    drop = sum(float(np.sum(yu * np.asarray(g, np.float64))) for yu, g in zip(y, lin["g"]))
    return [-yu for yu in y], float(lin["cost"]) - drop


def _inverse_diagonal(chol: np.ndarray) -> np.ndarray:
    """diag(A^-1) of A = U^T U from its upper banded factor (LAPACK storage), by Takahashi's
    recurrence over the band of the inverse: O(T b^2)."""
    band = chol.shape[0] - 1
    count = chol.shape[1]
    u = np.zeros((count, band + 1))          # u[i, d] = U[i, i + d]
    for d in range(band + 1):
        u[:count - d, d] = chol[band - d, d:]
    z = np.zeros((count + band, band + 1))   # z[i, d] = Z[i, i + d] (rows past the end: 0)
    for i in range(count - 1, -1, -1):
        m = min(band, count - 1 - i)
        if m:
            # Z[k, j] for k, j in i+1..i+m, from the band of the rows below i
            ks = np.arange(1, m + 1)
            lo, hi = np.minimum.outer(ks, ks), np.abs(np.subtract.outer(ks, ks))
            block = z[i + lo, hi]
            row = -(u[i, 1:m + 1] @ block) / u[i, 0]           # Z[i, i+1..i+m]
            z[i, 1:m + 1] = row
            z[i, 0] = (1.0 / u[i, 0] - u[i, 1:m + 1] @ row) / u[i, 0]
        else:
            z[i, 0] = 1.0 / u[i, 0] ** 2
    return z[:count, 0]
