"""The fitter's target in hard renders: the whole fit (`fitting.fit`: checks, one
rasterization and the per-pixel cache, the solve, the report with standard errors and
identifiability) of the 256x256 benchmark problem (`fit_problems`: 11 free numbers, every one
started 30-45% away, noise-free), as `wall_seconds - compile_seconds` of the fit against the
median hard render of the same scene, the two interleaved round by round
(`time_interleaved`, so that the shared machine's load falls on both alike)."""

from __future__ import annotations

import numpy as np

from .common import Table, time_interleaved

#: issue "Meshes are data": the whole 256x256 fit after compilation, in hard renders
TARGET_RENDERS = 15.0


def run(quick: bool) -> list[Table]:
    import jax

    import diffphong
    import fitting
    from .fit_problems import FREE, benchmark_problem, relative_errors

    size = 64 if quick else 256
    repeats = 3 if quick else 9
    truth, target, start, layout, x_true = benchmark_problem(size)
    table = Table("fit_target", f"The whole fit in hard renders ({size}x{size}, 11 numbers, "
                  "noise-free)", ["solver", "hard render ms", "fit wall - compile ms",
                                  "solve ms", "renders (median)", "renders (quartiles)",
                                  "median fit / fastest render", "steps (coarse + full)",
                                  "max rel. error", "first fit compile s", "target", "met"])
    for solver in ("lm", "dogleg"):
        cold = fitting.fit(start, target, FREE, solver=solver)  # compiles
        fits = []

        def one_fit(solver=solver):
            res = fitting.fit(start, target, FREE, solver=solver)
            fits.append(res)
            return res.theta

        t = time_interleaved({"render": lambda: diffphong.render(truth), "fit": one_fit},
                             repeats)
        # the fit's own measure of itself, per round: wall minus compile seconds
        whole = np.array([r.wall_seconds - r.compile_seconds for r in fits[-repeats:]])
        renders = whole / np.asarray(t["render"]["times"])
        last = fits[-1]
        err = float(relative_errors(layout, last.theta, x_true).max())
        q = np.percentile(renders, [25, 50, 75])
        table.add(solver, 1e3 * t["render"]["median"], 1e3 * float(np.median(whole)),
                  1e3 * float(np.median([r.solve_seconds for r in fits[-repeats:]])),
                  float(q[1]), f"{q[0]:.1f}-{q[2]:.1f}",
                  float(np.median(whole)) / t["render"]["min"],
                  f"{last.coarse_iterations} + {last.iterations}", err, cold.compile_seconds,
                  TARGET_RENDERS, bool(q[1] <= TARGET_RENDERS))
    jax.clear_caches()
    table.notes.append("renders: per round, the fit's wall_seconds - compile_seconds over that "
                       "round's render time ('met' is judged on their median); the fastest "
                       "render is the least of the rounds (the least exposed to the shared "
                       "machine's load); coarse: the steps on every k-th pixel before the "
                       "full problem's (fitting.solve.lm_solve; dogleg has no coarse stage)")
    return [table]
