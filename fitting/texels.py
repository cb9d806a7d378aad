"""Fitting textures: thousands of texels and a few global numbers, by their structure.

A 64 x 64 RGB texture is 12,288 numbers; a dense Jacobian and its normal equations are not
the way. With the geometry fixed (cached per-pixel views, `objective`), a colour texture's
texels enter each pixel linearly through the four texels its bilinear lookup blends:

    colour_p = a_p(theta) + d_p(theta) * sum_k w_pk t[idx_pk]       (per channel)

so a pixel couples a 2 x 2 block of texels, and J_t^T J_t is, per channel, a nine-point
stencil over the texture: banded, with bandwidth Wt + 1 in row-major order. Each
Levenberg-Marquardt step linearizes everything in one compiled call (`_linearize`: the
residual, d_p by one forward-mode product with a texture of ones, the global numbers'
Jacobian columns, and the normal equations' blocks assembled with segment sums on the
device), then solves the damped system on the host in float64: the texel blocks by banded
Cholesky (`scipy.linalg`), the global numbers by their Schur complement. The cost of a step
is that of a few renders; the solve costs milliseconds.

Standard errors are the delta method's, as for the other fits (`fitting.uncertainty`):
cov = sigma^2 (J^T J)^-1 with sigma^2 = sum(r^2) / (n - p). A texel's variance is the
diagonal of the inverse of its stencil (Takahashi's recurrence on the banded factor) plus
the share that the global numbers' uncertainty adds through the Schur complement. A texel
that no weighted pixel samples carries no information, and one whose standard error is more
than UNIDENTIFIED_RATIO times the median texel's (seen only grazing, at the terminator, by
pixels sparser than the texels) next to none: both keep their start value, are reported in
`FitResult.unseen` and have a NaN standard error; nothing is invented for them.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from threadpoolctl import threadpool_limits

from diffphong import DiffphongError, Scene, Texture, VertexColors
from diffphong import caches, textures

from .objective import Problem, _view_residual, build_problem
from .solve import coarse_problem
from .texel_algebra import (JITTER, UNSEEN, _factor, _inverse_diagonal, _schur,  # noqa: F401
                            _solve_blocks, _texel_optimum, _theta_step)
from .params import MATERIAL_NAMES, Layout, _split, apply, constrained, dx_dtheta, grouped, \
    make_layout, to_theta
from .result import FitResult, grouped_errors

#: material fields whose texels the image is linear in
LINEAR_TEXTURES = ("ambient", "diffuse", "specular")
#: the solve ends when a step's predicted decrease of the cost is at most this fraction of the
#: noise variance sigma^2 (a hundredth: theta within a tenth of its standard error)
PREDICTED = 1e-2
#: or when a rejected step changes the cost by at most this fraction of it
FLAT = 1e-2
#: or when the damping (relative to the diagonal) grows past this without a step lowering it
MAX_DAMPING = 1e6
#: a texel whose standard error is more than this many times the median texel's (pixels that
#: see it only grazing, at the terminator, or sparser than the texels) is reported with the
#: unseen ones: the data determine it a hundred times less well than the texture as a whole
UNIDENTIFIED_RATIO = 1e2
#: a step whose largest change is at most this relative to the values ends the solve
XTOL = 1e-7


class TextureUnit(NamedTuple):
    """A free texture: `objects[index].<field>`, texels of `shape` (Ht, Wt, C)."""
    key: str
    group: str
    index: int
    field: str
    shape: tuple


def split_free(free, scenes: Sequence[Scene]):
    """The free names split into texture units and the names of everything else (a material
    name that covers textured and constant objects is split object by object)."""
    names = _split(free)
    scene = scenes[0]
    units, rest = [], []
    for name in dict.fromkeys(names):
        if name in MATERIAL_NAMES:
            targets = [(i, name) for i in range(len(scene.objects))]
        elif name.startswith("objects[") and "." in name:
            head, field = name.rsplit(".", 1)
            try:
                targets = [(int(head[len("objects["):].split("]")[0]), field)]
            except ValueError:
                targets = []
            if not targets or not 0 <= targets[0][0] < len(scene.objects):
                rest.append(name)
                continue
        else:
            rest.append(name)
            continue
        for i, field in targets:
            value = getattr(scene.objects[i].material, field, None)
            key = f"objects[{i}].{field}"
            if isinstance(value, Texture):
                if field not in LINEAR_TEXTURES:
                    raise DiffphongError(f"free parameters: {key} is a texture; texel fits are "
                                         "for the colour textures (ambient, diffuse, specular), "
                                         "which the image is linear in; fix the shininess map")
                units.append(TextureUnit(key, name, i, field, tuple(value.texels.shape)))
            elif isinstance(value, VertexColors):
                raise DiffphongError(f"free parameters: {key} is the mesh's vertex colours; "
                                     "fitting vertex colours is not supported, fix them or "
                                     "give the material a texture")
            elif name in MATERIAL_NAMES and any(
                    isinstance(getattr(o.material, name), Texture) for o in scene.objects):
                rest.append(key)  # the constant objects of a name that also covers textures
            else:
                rest.append(name)
                break
    if len({u.index for u in units}) < len(units):
        raise DiffphongError("free parameters: one object has two free textures; free at most "
                             "one texture per object")
    return units, list(dict.fromkeys(rest))


def has_free_textures(free, scenes: Sequence[Scene]) -> bool:
    return bool(split_free(free, scenes)[0])


def _check_scenes(scenes: Sequence[Scene], units) -> None:
    for i, s in enumerate(scenes):
        tag = f"scenes[{i}]" if len(scenes) > 1 else "scene"
        if s.raster.mode != "hard" or s.shading != "phong" or s.raster.supersampling != 1:
            raise DiffphongError(f"{tag}: texture fits need hard mode, per-pixel Phong shading "
                                 f"and no supersampling (got {s.raster.mode}, {s.shading}, "
                                 f"supersampling {s.raster.supersampling})")
        for u in units:
            value = getattr(s.objects[u.index].material, u.field)
            if not isinstance(value, Texture) or tuple(value.texels.shape) != u.shape:
                raise DiffphongError(f"{tag}: {u.key} must be a texture of shape {u.shape} in "
                                     "every scene (one texture seen in every view)")


def _with_texels(scene: Scene, units, texels) -> Scene:
    return eqx.tree_at(lambda s: [getattr(s.objects[u.index].material, u.field).texels
                                  for u in units], scene, list(texels))


def texture_problem(scenes: Sequence[Scene], targets, free, masks=None, weights=None):
    """The cached problem of a texture fit as `fitting.fit` builds it, its free textures and
    its start: (problem, units, theta, texels), for solvers of one's own on the same
    objective (`texture_residuals`; the bench's Adam)."""
    from .fitter import check_inputs  # fitter dispatches here: imported when called

    scenes, targets, sqrt_w = check_inputs(scenes, targets, masks, weights, "lm", 1, 0)
    return _prepared(scenes, targets, sqrt_w, free)


def _prepared(scenes, targets, sqrt_w, free):
    """(problem, units, theta, texels) of checked inputs: the free textures split from the
    other free numbers, the cached problem, and the start of both."""
    units, rest = split_free(free, scenes)
    _check_scenes(scenes, units)
    layout = make_layout(rest, scenes) if rest else Layout((), ())
    problem = build_problem(scenes, targets, layout, sqrt_w)
    theta = jnp.asarray(to_theta(layout, scenes[0]) if layout.size else np.zeros(0),
                        jnp.result_type(float))
    texels = [jnp.asarray(getattr(scenes[0].objects[u.index].material, u.field).texels)
              for u in units]
    return problem, tuple(units), theta, texels


def texture_residuals(theta, texels, problem: Problem, units) -> jax.Array:
    """The weighted residuals of every view with the free textures' texels set to `texels`
    (traceable: jit, grad)."""
    return jnp.concatenate([
        _view_residual(_with_texels(apply(problem.layout, theta, s), units, texels), v)
        for s, v in zip(problem.scenes, problem.views)])


@eqx.filter_jit
def _linearize(theta, texels, problem: Problem, units):
    """Cost, and the blocks of the normal equations at (theta, texels): per texture unit the
    gradient (T, C), the stencil (T, 9, C) and the coupling to theta (T, C, P); and theta's
    gradient (P,) and Gram matrix (P, P)."""
    layout, views = problem.layout, problem.views

    def residual_parts(theta, texels):
        return [_view_residual(_with_texels(apply(layout, theta, s), units, texels), v)
                for s, v in zip(problem.scenes, views)]

    ones = [jnp.ones_like(t) for t in texels]
    r, sd = jax.jvp(lambda t: residual_parts(theta, t), (list(texels),), (ones,))
    jac = jax.jacfwd(residual_parts)(theta, list(texels)) if layout.size else None
    out = {"cost": sum(jnp.sum(x * x) + v.background for x, v in zip(r, views)),
           "g_theta": jnp.zeros((layout.size,), theta.dtype),
           "a_theta": jnp.zeros((layout.size, layout.size), theta.dtype),
           "g": [], "stencil": [], "coupling": []}
    for u, shape in zip(units, (t.shape for t in texels)):
        count, channels = shape[0] * shape[1], shape[2]
        g = jnp.zeros((count, channels), theta.dtype)
        stencil = jnp.zeros((count * 9, channels), theta.dtype)
        coupling = jnp.zeros((count, channels, layout.size), theta.dtype)
        for k, view in enumerate(views):
            n = view.target.shape[0]
            mine = (view.object_index == u.index)[:, None]
            a = jnp.where(mine, sd[k].reshape(n, 3), 0.0)        # sqrt(w) d_p per channel
            rr = r[k].reshape(n, 3)
            index, weight = textures.bilinear_taps(shape[:2], view.uv)     # (n, 4) each
            flat = index.reshape(-1)
            g = g + jax.ops.segment_sum((weight[..., None] * (a * rr)[:, None]).reshape(-1, 3),
                                        flat, count)
            row, col = index // shape[1], index % shape[1]
            code = 3 * (row[:, None, :] - row[:, :, None] + 1) + (col[:, None, :] - col[:, :, None] + 1)
            pair = (weight[:, :, None] * weight[:, None, :])[..., None] * (a * a)[:, None, None]
            stencil = stencil + jax.ops.segment_sum(
                pair.reshape(-1, 3), (index[:, :, None] * 9 + code).reshape(-1), count * 9)
            if jac is not None:
                jt = jac[k].reshape(n, 3, layout.size) * a[..., None]
                coupling = coupling + jax.ops.segment_sum(
                    (weight[..., None, None] * jt[:, None]).reshape(-1, 3, layout.size), flat,
                    count)
        out["g"].append(g)
        out["stencil"].append(stencil.reshape(count, 9, channels))
        out["coupling"].append(coupling)
    if jac is not None:
        for k in range(len(views)):
            out["g_theta"] = out["g_theta"] + jac[k].T @ r[k]
            out["a_theta"] = out["a_theta"] + jac[k].T @ jac[k]
    return out


def fit_textures(scenes: Sequence[Scene], targets, sqrt_w, free, *, max_steps: int = 50,
                 rtol: float = 1e-7, progress=None) -> FitResult:
    """Fits the free textures (and the other free numbers) of `scenes` to `targets`; called
    by `fitting.fit` when a free name means a texture. `sqrt_w`: the checked per-view square
    roots of mask * weight."""
    # the banded solves are small: BLAS threads cost 100x their work on a loaded machine
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_textures(scenes, targets, sqrt_w, free, max_steps, rtol, progress)


def _moved(texels, changes):
    return [t + jnp.asarray(d.reshape(t.shape), t.dtype) for t, d in zip(texels, changes)]


def _fit_textures(scenes, targets, sqrt_w, free, max_steps, rtol, progress) -> FitResult:
    caches.listen_for_compiles()
    start, t0 = time.perf_counter(), time.time()
    problem, units, theta, texels = _prepared(scenes, targets, sqrt_w, free)
    layout = problem.layout
    count = float(sum(np.count_nonzero(w) for w in sqrt_w))
    history: list = []
    solve_start = time.perf_counter()
    stride = coarse_stride(problem, units)
    coarse_steps = 0
    if stride > 1 and layout.size:  # theta's first steps on every stride-th pixel
        theta, texels, _, _, _, coarse_steps = _solve(
            coarse_problem(problem, stride), units, theta, texels, max_steps, rtol, progress,
            history, solve_start, count, "coarse")
    theta, texels, lin, cost, result, steps = _solve(
        problem, units, theta, texels, max_steps, rtol, progress, history, solve_start, count,
        "full")
    solve_seconds = time.perf_counter() - solve_start
    start_cost = history[0]["start_cost"] if history else cost
    return _result(problem, scenes, units, layout, theta, texels, lin, cost, start_cost, count,
                   steps, result, history, start, t0, solve_seconds, coarse_steps)


#: the coarse stage keeps at least this many pixels per free texel number
COARSE_PER_TEXEL = 8


def coarse_stride(problem: Problem, units) -> int:
    """Every how many pixels the coarse stage keeps (1: none): enough for every texel."""
    pixels = sum(int(v.target.shape[0]) for v in problem.views)
    texels = sum(u.shape[0] * u.shape[1] for u in units)
    return max(1, pixels // (COARSE_PER_TEXEL * texels))


def _solve(problem, units, theta, texels, max_steps, rtol, progress, history, solve_start,
           count, stage):
    """Variable projection: the texels are kept at their optimum for the current theta
    (closed form: the image is linear in them), and Levenberg-Marquardt steps theta on the
    reduced problem (its normal equations are the Schur complement); the texels follow each
    step to first order, then go to their optimum again. Returns (theta, texels, the
    linearization there, cost, result, steps)."""
    units_t, layout = tuple(units), problem.layout

    def linearize(theta, texels):
        return jax.device_get(_linearize(theta, texels, problem, units_t))

    lin = linearize(theta, texels)
    start_cost = float(lin["cost"])
    texels = _moved(texels, _texel_optimum(lin, units)[0])
    lin = linearize(theta, texels)
    cost = float(lin["cost"])
    lam, nu, result, steps = 1e-3, 2.0, "max_steps_reached", 0
    background = float(sum(float(v.background) for v in problem.views))
    n_free = sum(int(np.prod(v.target.shape)) for v in problem.views) - layout.size - \
        sum(float(np.count_nonzero(np.asarray(st)[:, 4, :])) for st in lin["stencil"])
    for steps in range(1, max_steps + 1):
        if not layout.size:
            steps, result = 0, "successful"  # texels alone: the closed form is the optimum
            break
        d_theta, d_tex, predicted = _theta_step(lin, units, lam)
        # converged: the reduced model expects less than a hundredth of the noise variance
        # sigma^2 = (the cost of the object's pixels) / (n - p) (the coarse stage, a warm start:
        # less than sigma^2, theta about within its standard error)
        sigma2 = (cost - background) / max(n_free, 1.0)
        enough = (1.0 if stage == "coarse" else PREDICTED) * sigma2
        if predicted <= enough:
            steps, result = steps - 1, "successful"
            break
        new_theta = theta + jnp.asarray(d_theta, theta.dtype)
        trial = _moved(texels, d_tex)
        trial_lin = linearize(new_theta, trial)
        d_opt, new_cost = _texel_optimum(trial_lin, units)
        accepted = math.isfinite(new_cost) and new_cost < cost
        size = float(np.max(np.abs(np.asarray(theta)), initial=0.0))
        tiny = float(np.max(np.abs(d_theta), initial=0.0)) <= XTOL * (1.0 + size)
        # a rejected step that changes the cost by less than FLAT: the floor of float
        # rounding is reached (steps that still make progress lower it by more)
        flat = not accepted and math.isfinite(new_cost) and new_cost - cost <= FLAT * cost
        history.append({"iteration": len(history) + 1, "stage": stage,
                        "residual": math.sqrt(max(new_cost, 0.0) / count),
                        "accepted_residual": math.sqrt(max(min(new_cost, cost), 0.0) / count),
                        "step": float(np.max(np.abs(d_theta), initial=0.0)),
                        "seconds": time.perf_counter() - solve_start, "damping": lam,
                        "start_cost": start_cost, "predicted": predicted / max(cost, 1e-300)})
        if progress is True:
            print(f"{stage:6s} step {steps:3d}  residual "
                  f"{history[-1]['accepted_residual']:.6g}  damping {lam:.1e}  "
                  f"predicted {history[-1]['predicted']:.1e}", flush=True)
        elif callable(progress):
            progress(len(history), history[-1]["accepted_residual"], history[-1]["step"])
        if accepted:
            decrease = cost - new_cost
            theta, texels = new_theta, _moved(trial, d_opt)
            lin = linearize(theta, texels)
            cost = float(lin["cost"])
            lam = max(lam / 3.0, 1e-9)
            nu = 2.0
            if decrease <= rtol * cost or tiny or cost <= 1e-30 * max(start_cost, 1e-30):
                result = "successful"
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > MAX_DAMPING or tiny or flat:  # the minimum, to precision
                result = "successful"
                break
    return theta, texels, lin, cost, result, steps


def _result(problem, scenes, units, layout, theta, texels, lin, cost, start_cost, count, steps,
            result, history, start, t0, solve_seconds, coarse_steps=0) -> FitResult:
    f = _factor(lin, units, 0.0)
    y, x = _solve_blocks(f, lin, units)
    s, _ = _schur(lin, units, y, x, 0.0)
    seen_numbers = sum(int(m.sum()) for m in f.seen)
    n_res = sum(int(np.prod(v.target.shape)) for v in problem.views)
    # the noise variance from the object's pixels (those the model explains), as
    # fitting.uncertainty estimates it
    background = float(sum(float(v.background) for v in problem.views))
    sigma2 = (cost - background) / max(n_res - seen_numbers - layout.size, 1)
    s_inv = np.linalg.inv(s) if s.size else np.zeros((0, 0))
    values, errors, unseen, weak = {}, {}, {}, 0
    for j, u in enumerate(units):
        var = np.stack([_inverse_diagonal(f.chol[j][c]) for c in range(u.shape[2])], -1)
        if layout.size:
            var = var + np.einsum("tcp,pq,tcq->tc", x[j], s_inv, x[j])
        var = np.maximum(var, 0.0)
        seen = f.seen[j]
        if seen.any():
            seen = seen & (var <= UNIDENTIFIED_RATIO ** 2 * np.median(var[seen]))
        weak += int((f.seen[j] & ~seen).sum())
        se = np.where(seen, np.sqrt(sigma2 * var), np.nan)
        # an unidentified texel keeps its start value: the data say (next to) nothing of it
        start_texels = np.asarray(getattr(scenes[0].objects[u.index].material, u.field).texels,
                                  np.float64).reshape(-1, u.shape[2])
        kept = np.where(seen, np.asarray(texels[j], np.float64).reshape(-1, u.shape[2]),
                        start_texels)
        texels[j] = jnp.asarray(kept.reshape(u.shape), texels[j].dtype)
        values[u.key] = kept.reshape(u.shape)
        errors[u.key] = se.reshape(u.shape)
        unseen[u.key] = ~seen.reshape(u.shape)
    if layout.size:
        jac_scale = np.asarray(dx_dtheta(layout, np.asarray(theta)), np.float64)
        cov = sigma2 * s_inv * np.outer(jac_scale, jac_scale)
        x_values = np.asarray(constrained(layout, np.asarray(theta)), np.float64)
        values.update({g: np.asarray(v) for g, v in grouped(layout, x_values).items()})
        errors.update(grouped_errors(layout, np.sqrt(np.maximum(np.diag(cov), 0.0)),
                                     np.zeros(layout.size, bool)))
    else:
        cov = np.zeros((0, 0))
    fitted = [_with_texels(apply(layout, theta, sc) if layout.size else sc, units,
                           [jnp.asarray(t) for t in texels]) for sc in scenes]
    unseen_count = sum(int(m.sum()) for m in unseen.values())
    return FitResult(
        scene=fitted[0] if len(fitted) == 1 else fitted, values=values, standard_errors=errors,
        iterations=steps, coarse_iterations=coarse_steps, residual=math.sqrt(cost / count),
        result=result,
        success=result == "successful", solver="lm-texels",
        wall_seconds=time.perf_counter() - start, compile_seconds=caches.compile_seconds_since(t0),
        solve_seconds=solve_seconds,
        identifiability={"unseen_texels": unseen_count, "unsampled_texels": unseen_count - weak,
                         "weak_texels": weak, "unidentifiable": []},
        history=history, message="converged" if result == "successful" else
        f"stopped after max_steps={len(history)} steps without meeting the tolerances",
        theta=np.asarray(theta), labels=tuple(layout.labels()), covariance=cov,
        start_residual=math.sqrt(start_cost / count), unseen=unseen)
