"""Speed against error for fitting: wall time until the fit's parameters are within a
relative error of the truth, per solver (Levenberg-Marquardt, Gauss-Newton, dogleg and BFGS
through `fitting.fit`; optax Adam, `fitting.adam.fit_adam`, as the first-order baseline),
per image size, noise-free and with Gaussian noise on the target.

The scene is `diffphong_apps.bench.fit_problems`'s: an icosphere of 5,120 faces, 11 free numbers (diffuse and
specular triples, shininess, attenuation_k, light position), every one started 30-45% away.
The error of a point is the maximum over the free numbers of |x - x_true| / |x_true|.

Timing: every solver is compiled by a first (cold) fit of the case; the warm fits then
stamp each step with `common.clock` (a progress callback of `fitting.fit`, called as the
step's numbers reach the host; Adam: after each compiled step's result is on the host),
measured from the call of the fit, so the times include the fit's preparation (checks,
one rasterization, the per-pixel cache) as well as the solve. The last point of a curve is
the returned fit at the time the call returned. The hard render of the truth scene
(`diffphong.render`, median after a warm-up) is measured in the same run, for the ratio of
the issue's target (a fit to 1e-4 in at most the cost of 30 hard renders at 256x256).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import common
from .common import Table, time_call, save_plot

SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs")
THRESHOLDS = (1e-2, 1e-3, 1e-4)
NOISE = 0.01
#: the step cap of every solver (the Gauss-Newton family stops long before it)
MAX_STEPS = 500
#: the issue's target: time to 1e-4 at most this many hard renders (256x256, noise-free)
TARGET_RENDERS = 30.0


@dataclasses.dataclass
class FittingTable(Table):
    """A Table that also carries the measured error-against-time curves (for the plot):
    dicts with size, noise, solver, seconds, errors, losses, and the fitted and true scenes."""
    curves: list = dataclasses.field(default_factory=list)


def scene_error(scene, truth, layout) -> float:
    """Max relative error of the free numbers of `scene` against `truth`, read from the
    scenes' leaves (float64), not from the solver's vector."""
    from fitting.params import accessor

    worst = 0.0
    for unit in layout.units:
        get = accessor(unit)
        x = np.asarray(get(scene), np.float64).ravel()
        t = np.asarray(get(truth), np.float64).ravel()
        worst = max(worst, float(np.max(np.abs(x - t) / np.abs(t))))
    return worst


def first_time(curve: dict, threshold: float):
    """Seconds of the first point of `curve` with error <= threshold, or None."""
    return next((t for t, e in zip(curve["seconds"], curve["errors"]) if e <= threshold), None)


def _timed_fit(start, target, truth, layout, x_true, solver):
    """One warm `fitting.fit`, every step stamped with common.clock: (curve, result)."""
    import fitting
    from diffphong_apps.bench.fit_problems import FREE, relative_errors

    stamps = []
    t0 = common.clock()
    res = fitting.fit(start, target, FREE, solver=solver, max_steps=MAX_STEPS,
                      progress=lambda *_: stamps.append(common.clock()))
    t1 = common.clock()
    if len(stamps) != len(res.history):
        raise RuntimeError(f"{solver}: {len(stamps)} progress stamps for "
                           f"{len(res.history)} history entries")
    errors = [float(relative_errors(layout, h["theta"], x_true).max()) for h in res.history]
    curve = {"solver": solver, "seconds": [s - t0 for s in stamps] + [t1 - t0],
             "errors": errors + [scene_error(res.scene, truth, layout)],
             "losses": [h["residual"] for h in res.history], "steps": res.iterations,
             "result": res.result,
             "thetas": [h["theta"] for h in res.history] + [np.asarray(res.theta)],
             "scene": res.scene}
    return curve, res


def _timed_adam(start, target, truth, layout, x_true, lr, steps):
    from fitting.adam import fit_adam
    from diffphong_apps.bench.fit_problems import FREE, relative_errors

    stop = lambda theta: relative_errors(layout, theta, x_true).max() <= THRESHOLDS[-1]
    res = fit_adam(start, target, FREE, learning_rate=lr, steps=steps, stop=stop,
                   clock=lambda: common.clock())
    errors = [float(relative_errors(layout, h["theta"], x_true).max()) for h in res.history]
    return {"solver": "adam", "learning_rate": lr,
            "seconds": [h["seconds"] for h in res.history] + [res.wall_seconds],
            "errors": errors + [scene_error(res.scene, truth, layout)],
            "losses": [h["loss"] for h in res.history] + [res.final_loss],
            "thetas": [h["theta"] for h in res.history] + [res.theta],
            "result": "reached 1e-4" if res.steps < steps else "max_steps_reached",
            "steps": res.steps, "scene": res.scene}, res


def _prepare(start, target):
    """What every fit does before solving: check the inputs and build the problem (one
    rasterization and the per-pixel cache); returns an array of it to block on."""
    import fitting
    from diffphong_apps.bench.fit_problems import FREE

    scenes, targets, sqrt_w = fitting.check_inputs(start, target, None, None, "lm", 1, 0)
    problem = fitting.build_problem(scenes, targets, fitting.make_layout(FREE, scenes), sqrt_w)
    return problem.views[0].points


def _adam_score(curve: dict):
    """Lower is better: the tightest threshold reached first, then its time, then the
    final error."""
    for i, thr in reversed(list(enumerate(THRESHOLDS))):
        t = first_time(curve, thr)
        if t is not None:
            return (-i, t, curve["errors"][-1])
    return (1, 0.0, curve["errors"][-1])


def _cell(curve: dict, threshold: float, floor: float | None):
    if floor is not None and threshold < floor:
        return "below floor"
    t = first_time(curve, threshold)
    return "not reached" if t is None else t


def measure(sizes, noises, solvers=SOLVERS, adam_lrs=(3e-3, 1e-2, 3e-2, 1e-1),
            adam_steps=2000, warm=3, render_repeats=5) -> list[Table]:
    """The family's tables for the given cases (run() picks them for quick and full)."""
    import diffphong
    import fitting
    from diffphong_apps.bench.fit_problems import FREE, benchmark_problem, relative_errors

    table = FittingTable(
        "fitting", "Fitting: time to a parameter error, per solver",
        ["size", "noise sigma", "solver", "to 1e-2 (s)", "to 1e-3 (s)", "to 1e-4 (s)", "steps",
         "result", "final max rel. error", "floor", "to 1e-3 of LM optimum (s)", "compile (s)",
         "render (ms)", "to 1e-4 / render"])
    target_rows = []
    adam_notes = []
    for size in sizes:
        for noise in noises:
            truth, target, start, layout, x_true = benchmark_problem(size, noise)
            render = lambda truth=truth: diffphong.render(truth)
            render_times = time_call(render, repeats=render_repeats)["times"]
            # compiles the rasterizer and the per-pixel cache of this size, so that
            # "compile" is the solver's own; then the median of the preparation alone
            prepare_s = time_call(lambda start=start, target=target: _prepare(start, target),
                                  repeats=render_repeats)["median"]
            curves, compiles = [], []
            for solver in solvers:
                cold = fitting.fit(start, target, FREE, solver=solver, max_steps=MAX_STEPS)
                runs = [_timed_fit(start, target, truth, layout, x_true, solver)[0]
                        for _ in range(max(1, warm))]
                runs.sort(key=lambda c: c["seconds"][-1])
                # the median warm fit by its total time; every warm fit's time to 1e-4 kept
                curves.append(dict(runs[len(runs) // 2], warm_to_1e4=[
                    first_time(c, THRESHOLDS[-1]) for c in runs]))
                compiles.append(cold.compile_seconds)
            # the render is timed before and after the case's fits, against drifting load
            render_times += time_call(render, repeats=render_repeats)["times"]
            render_s = float(np.median(render_times))
            render_min = float(np.min(render_times))
            floor = x_opt = None
            lm = next((c for c in curves if c["solver"] == "lm"), None)
            if noise and lm is not None:
                floor = lm["errors"][-1]
                x_opt = np.asarray(fitting.constrained(layout, lm["thetas"][-1]), np.float64)
            if adam_lrs:
                warmup = _timed_adam(start, target, truth, layout, x_true, adam_lrs[0], 2)[1]
                sweep = [_timed_adam(start, target, truth, layout, x_true, lr, adam_steps)[0]
                         for lr in adam_lrs]
                best = min(sweep, key=_adam_score)
                curves.append(best)
                compiles.append(warmup.compile_seconds)
                adam_notes.append(
                    f"Adam at {size}x{size}, noise {noise:g}: final max rel. error per learning "
                    "rate " + ", ".join(f"{c['learning_rate']:g}: {c['errors'][-1]:.3g} "
                                        f"({c['steps']} steps)" for c in sweep)
                    + f"; best {best['learning_rate']:g}"
                    + ("" if first_time(best, THRESHOLDS[-1]) is not None else
                       f"; 1e-4 not reached in {best['steps']} steps, final error "
                       f"{best['errors'][-1]:.3g}"))
            for curve, compile_s in zip(curves, compiles):
                name = curve["solver"] + (f" (lr {curve['learning_rate']:g})"
                                          if curve["solver"] == "adam" else "")
                t4 = first_time(curve, THRESHOLDS[-1])
                ratio = None if (t4 is None or noise) else t4 / render_s
                to_optimum = None
                if floor is not None:
                    to_opt = [float(relative_errors(layout, th, x_opt).max())
                              for th in curve["thetas"]]
                    t = first_time({"seconds": curve["seconds"], "errors": to_opt}, 1e-3)
                    to_optimum = "not reached" if t is None else t
                table.add(size, noise, name, *[_cell(curve, thr, floor) for thr in THRESHOLDS],
                          curve["steps"], curve["result"], curve["errors"][-1], floor,
                          to_optimum, compile_s,
                          1e3 * render_s, ratio)
                table.curves.append(dict(curve, size=size, noise=noise, truth=truth,
                                         floor=floor, render_seconds=render_s))
                if not noise:
                    target_rows.append((size, name, 1e3 * render_s, 1e3 * prepare_s, t4, ratio,
                                        render_min, curve))
    table.notes += [
        ("scene: diffphong_apps.bench.fit_problems (icosphere, 5,120 faces; 11 free numbers: diffuse and specular "
        "triples, shininess, attenuation_k, light position; each started 30-45% away); error: "
        "max over the free numbers of |x - x_true| / |x_true|; float32"),
        ("times: wall clock after compilation (a cold fit of each solver and case first), from "
        "the call of the fit to the first step whose accepted point is within the error; they "
        "include the fit's preparation (one rasterization, the per-pixel cache). The GN family "
        f"and BFGS: the median of {max(1, warm)} warm fits (by total time), max_steps "
        f"{MAX_STEPS}; 'steps' is the solver's iterations"),
        ("compile: JAX's trace and compile seconds of the cold fit (the rasterizer was compiled "
        "before); render: diffphong.render of the truth scene (hard mode), the median of "
        f"{2 * render_repeats} timings of the case, half before and half after the solvers' "
        "fits (each half after a warm-up), against drifting load; to 1e-4 / render: the issue's target is at most "
        f"{TARGET_RENDERS:g} at 256x256, noise-free"),
        (f"with noise (sigma {NOISE:g} on every pixel and channel of the target) the error "
        "against the truth floors at the estimator's statistical error: 'floor' is the LM "
        "optimum's error, and thresholds below it are 'below floor'; 'to 1e-3 of LM optimum' "
        "is the time until every free number is within 1e-3 relative of the LM optimum's "
        "(how fast each solver converges to the estimate itself)"),
        ("compile is 0 where the same shapes were compiled by an earlier case (the noisy "
         "case reuses the noise-free case's programs); a noisy curve may pass below the floor "
         "on its way (chance, not accuracy): such cells still read 'below floor'"),
    ]
    if adam_lrs:
        table.notes.append(
            "Adam (optax, constant learning rate, the fitter's objective and unconstrained "
            "parametrization, no linear start for the coefficients, fitting.adam): one compiled "
            "value-and-grad + update per step, each step timed; learning rate tuned on the grid "
            + ", ".join(f"{lr:g}" for lr in adam_lrs)
            + f", at most {adam_steps} steps (stopped at 1e-4); the row is the best rate "
            "(the tightest threshold reached first, then the lowest final error)")
        table.notes += adam_notes
    tables: list[Table] = [table]
    if target_rows:
        big = max(r[0] for r in target_rows)
        target = Table("fitting_target",
                       f"Fitting target: time to 1e-4 against hard renders, {big}x{big}, noise-free",
                       ["solver", "hard render (ms)", "prepare (ms)", "first step (s)",
                        "to 1e-4 (s)", "renders", "renders after the first step",
                        "renders, fastest fit / fastest render", "target",
                        "met"])
        for size, name, render_ms, prepare_ms, t4, ratio, render_min, curve in target_rows:
            if size != big:
                continue
            first = curve["seconds"][0]
            reached = [t for t in curve.get("warm_to_1e4", [t4]) if t is not None]
            fastest = min(reached) / render_min if reached else None
            target.add(name, render_ms, prepare_ms, first, "not reached" if t4 is None else t4,
                       ratio, None if t4 is None else (t4 - first) / (1e-3 * render_ms),
                       fastest, TARGET_RENDERS, None if ratio is None else ratio <= TARGET_RENDERS)
        target.notes.append(
            f"renders = (time to 1e-4) / (median hard render of the same scene), both measured "
            "in this run; prepare: check_inputs + build_problem (one rasterization and the "
            "per-pixel cache, median, measured apart), part of every fit; first step: from the "
            "call of the fit to the first step's stamp (preparation, the linear start of the "
            "coefficients, the first residual and Jacobian); renders after the first step: "
            "(to 1e-4 - first step) / render, the iterations' share; fastest fit / fastest "
            "render: the least time to 1e-4 of the warm fits over the least render time (less "
            "exposed to the shared machine's load; 'met' is judged on the medians); the "
            "issue's target: at "
            f"most {TARGET_RENDERS:g} at 256x256"
            + ("" if big == 256 else f" (this run's largest size is {big}x{big})"))
        tables.append(target)
    return tables


def run(quick: bool) -> list[Table]:
    if quick:
        return measure([32], [0.0, NOISE], adam_lrs=(1e-2, 1e-1), adam_steps=300, warm=1,
                       render_repeats=3)
    return measure([64, 128, 256], [0.0, NOISE], warm=5)


def plot(tables, folder) -> list[str]:
    """One panel per (size, noise) case: every solver's error against time (log-log), the
    noise floor dashed. Also writes the curves' points as fitting_curves.csv."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffphong.atomic import atomic_write_text

    table = next((t for t in tables if t.name == "fitting"), None)
    if table is None or not getattr(table, "curves", None):
        return []
    curves = table.curves
    cases = list(dict.fromkeys((c["size"], c["noise"]) for c in curves))
    sizes = list(dict.fromkeys(s for s, _ in cases))
    noises = list(dict.fromkeys(n for _, n in cases))
    fig, axes = plt.subplots(len(sizes), len(noises), figsize=(5.5 * len(noises),
                                                                3.8 * len(sizes)),
                             squeeze=False)
    colours = dict(zip(list(SOLVERS) + ["adam"], ["C0", "C1", "C2", "C3", "C4"]))
    for c in curves:
        ax = axes[sizes.index(c["size"])][noises.index(c["noise"])]
        t = np.asarray(c["seconds"])
        e = np.maximum(np.asarray(c["errors"]), 1e-9)
        keep = t > 0
        label = c["solver"] + (f" (lr {c['learning_rate']:g})" if c["solver"] == "adam" else "")
        ax.plot(t[keep], e[keep], "-", color=colours.get(c["solver"], "k"), label=label, lw=1.2)
    for (size, noise) in cases:
        ax = axes[sizes.index(size)][noises.index(noise)]
        floor = next((c["floor"] for c in curves if (c["size"], c["noise"]) == (size, noise)), None)
        if floor:
            ax.axhline(floor, color="grey", ls="--", lw=1, label=f"noise floor {floor:.2g}")
        for thr in THRESHOLDS:
            ax.axhline(thr, color="lightgrey", ls=":", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{size}x{size}, " + ("noise-free" if not noise else f"noise sigma {noise:g}"),
                     fontsize=9)
        ax.set_xlabel("wall seconds after compilation")
        ax.set_ylabel("max relative parameter error")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = f"{folder}/fitting.png"
    save_plot(fig, path, dpi=110)
    rows = ["size,noise,solver,point,seconds,max_rel_error"]
    for c in curves:
        name = c["solver"] + (f" (lr {c['learning_rate']:g})" if c["solver"] == "adam" else "")
        rows += [f"{c['size']},{c['noise']:g},{name},{i},{t!r},{e!r}"
                 for i, (t, e) in enumerate(zip(c["seconds"], c["errors"]))]
    atomic_write_text(f"{folder}/fitting_curves.csv", "\n".join(rows) + "\n")
    return [path]

