"""Texture fits: time against texel error (issue "Spatially varying materials").

The canonical problem (`data_synth.textures.textured_ball`): a 64 x 64 RGB diffuse texture
(12,288 numbers), the specular coefficient, the exponent and the light's position (7 more)
from 4 views at 256 x 256, started from a uniform grey texture and the light 15% of its
distance away. Two solvers on the same cached problem (`fitting.objective.build_problem`):

- `fitting.fit`'s texel solver (`fitting.texels`: variable projection, banded normal
  equations): the whole fit's wall_seconds - compile_seconds, noise-free, over repeats;
  the largest and median relative error of the seen texels; with noise 0.01, the share of
  the seen texels whose 95% interval holds the truth;
- Adam (optax, the plain first-order method) on the sum of squared residuals over the same
  cached pixels (texels linear, the other numbers as the fitter stores them), one compiled
  step after another for a fixed time budget, its error recorded at checkpoints.

The errors are measured on the texels the texel fit reports seen.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from .common import Table, save_plot

#: the issue's targets: seen texels within 1e-3 (noise-free) in 10 s after compilation;
#: 95% intervals holding 90-99% of them with noise 0.01
TARGET_SECONDS, TARGET_ERROR, TARGET_COVERAGE = 10.0, 1e-3, (0.90, 0.99)
FREE = "diffuse,specular,shininess,light_position"
KEY = "objects[0].diffuse"


def _problem(folder: str, size: int, texture_size: int):
    import diffphong
    from data_synth.textures import textured_ball

    textured_ball(folder, size=size, texture_size=texture_size)
    load = lambda name, k: diffphong.load_scene(os.path.join(folder, f"{name}_{k}.json"))  # noqa: E731
    scenes = [load("start", k) for k in range(4)]
    truth_scenes = [load("truth", k) for k in range(4)]
    targets = [np.asarray(diffphong.render(s)) for s in truth_scenes]
    texels = np.asarray(truth_scenes[0].objects[0].material.diffuse.texels, np.float64)
    return scenes, targets, texels


def _errors(fitted, truth, seen):
    rel = np.abs(np.asarray(fitted, np.float64) - truth)[seen] / truth[seen]
    return float(rel.max()), float(np.median(rel))


def _adam(scenes, targets, truth, seen, budget: float, learning_rate: float):
    """(seconds, steps, max error, median error) checkpoints of Adam on the cached problem."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optax

    import fitting

    problem, units, theta, texels = fitting.texture_problem(scenes, targets, FREE)
    params = (texels[0], theta)
    optimizer = optax.adam(learning_rate)

    def loss(params, problem):
        texels, theta = params
        return jnp.sum(fitting.texture_residuals(theta, [texels], problem, units) ** 2)

    @eqx.filter_jit
    def step(params, state, problem):
        value, grad = jax.value_and_grad(loss)(params, problem)
        updates, state = optimizer.update(grad, state, params)
        return optax.apply_updates(params, updates), state, value

    state = optimizer.init(params)
    jax.block_until_ready(step(params, state, problem))  # compiles
    out, steps, start, next_check = [], 0, time.perf_counter(), 1
    while True:
        params, state, _ = step(params, state, problem)
        steps += 1
        if steps == next_check or time.perf_counter() - start > budget:
            texels = np.asarray(jax.block_until_ready(params[0]))
            elapsed = time.perf_counter() - start
            out.append((elapsed, steps, *_errors(texels, truth, seen)))
            next_check *= 2
            if elapsed > budget:
                return out


def run(quick: bool) -> list[Table]:
    import jax

    import fitting

    size, texture_size, repeats = (96, 16, 2) if quick else (256, 64, 3)
    table = Table("textures", f"Texture fit: time against texel error ({texture_size}x"
                  f"{texture_size} RGB texels + 7 numbers, 4 views at {size}x{size})",
                  ["solver", "steps", "seconds after compilation", "max rel. error (seen)",
                   "median rel. error (seen)", "seen texel values", "95% coverage (noise 0.01)",
                   "target", "met"])
    with tempfile.TemporaryDirectory() as folder:
        scenes, targets, truth = _problem(folder, size, texture_size)
        cold = fitting.fit(scenes, targets, FREE)  # compiles
        fits = [fitting.fit(scenes, targets, FREE) for _ in range(repeats)]
        seconds = np.array([r.wall_seconds - r.compile_seconds for r in fits])
        last = fits[-1]
        seen = ~last.unseen[KEY]
        worst, median = _errors(last.values[KEY], truth, seen)
        rng = np.random.default_rng(0)
        noisy = fitting.fit(scenes, [t + rng.normal(0, 0.01, t.shape) for t in targets], FREE)
        noisy_seen = ~noisy.unseen[KEY]
        coverage = float(np.mean(np.abs(noisy.values[KEY] - truth)[noisy_seen]
                                 <= 1.959964 * noisy.standard_errors[KEY][noisy_seen]))
        met = bool(np.median(seconds) <= TARGET_SECONDS and worst <= TARGET_ERROR
                   and TARGET_COVERAGE[0] <= coverage <= TARGET_COVERAGE[1])
        table.add("texel LM (fitting.fit)", f"{last.coarse_iterations} + {last.iterations}",
                  f"{np.median(seconds):.2f} (of {', '.join(f'{s:.2f}' for s in seconds)})",
                  worst, median, int(seen.sum()), coverage,
                  f"<= {TARGET_SECONDS:g} s, <= {TARGET_ERROR:g}, "
                  f"{TARGET_COVERAGE[0]:.0%}-{TARGET_COVERAGE[1]:.0%}", met)
        budget = (5.0 if quick else 20.0) * float(np.median(seconds))
        for learning_rate in (1e-2, 3e-3):
            for elapsed, steps, worst_a, median_a in _adam(scenes, targets, truth, seen, budget,
                                                           learning_rate):
                if steps >= 16 or elapsed > budget:
                    table.add(f"Adam lr {learning_rate:g}", steps, f"{elapsed:.2f}", worst_a,
                              median_a, int(seen.sum()), "", "", "")
        table.notes.append(f"texel LM: steps on the coarse problem + on all pixels; its first "
                           f"fit compiled for {cold.compile_seconds:.1f} s; the noise-free "
                           "fits' seconds are wall_seconds - compile_seconds; coverage from one "
                           "fit with noise 0.01 (seed 0)")
        table.notes.append(f"Adam: compiled once before its clock starts, run for {budget:.0f} s "
                           "(20 times the texel fit's median; 5 times with --quick), errors "
                           "at doubling step counts from 16 on")
    jax.clear_caches()
    return [table]


def plot(tables, folder):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = next(t for t in tables if t.name == "textures")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label in dict.fromkeys(r[0] for r in table.rows):
        rows = [r for r in table.rows if r[0] == label]
        times = [float(str(r[2]).split()[0]) for r in rows]
        ax.plot(times, [r[3] for r in rows], "o-" if len(rows) > 1 else "r*",
                markersize=6 if len(rows) > 1 else 14, label=f"{label}: largest")
        if len(rows) > 1:
            ax.plot(times, [r[4] for r in rows], ":", label=f"{label}: median")
    ax.axhline(TARGET_ERROR, color="grey", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds after compilation")
    ax.set_ylabel("relative error of the seen texels")
    ax.legend(fontsize=7)
    path = os.path.join(folder, "textures.png")
    save_plot(fig, path, dpi=120)
    return [path]
