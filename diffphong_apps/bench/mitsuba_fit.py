"""Recovering a diffuse reflectance and a point light's position from a peer's image, side by
side with Mitsuba 3: Mitsuba (variant llvm_ad_rgb) with Adam as in its gradient-based
optimization tutorial, against our fitter (`fitting.fit(start, target, "diffuse,light_position")`,
Levenberg-Marquardt).

One target for both: Mitsuba's render of the truth at high spp (not an image of ours). Same mesh
(the icosphere of mitsuba_side.py, written with its vertex normals by `diffphong.mitsuba.write_ply`
so that both renderers shade with the same ones) and camera (distance 3, 45 degree field of
view), and the same relative start offsets. Our side fits the scene that SCENE_FORMAT.md maps
Mitsuba's onto (`diffphong.mitsuba.matching_scene`: intensity I / pi, the inverse square law,
SUPERSAMPLING x SUPERSAMPLING samples a pixel for the box filter); it has no shadows, so its
error has a floor where the models differ (the terminator), which the table shows. What is
compared is the wall time each needs to bring the six free numbers to a given maximum relative
error against the truth.

Every number is measured in this run: Mitsuba's per-iteration wall times through common.clock
(after two warm-up iterations that compile its kernels), ours from the per-step history of warm
fits (fitting.fit's `history[i]["seconds"]`, measured after compilation). The error curves ride
on the first table as `table.curves` (for `plot`; not part of the Markdown or the CSV).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np

from . import common
from .common import Table, sphere_mesh, save_plot

#: maximum relative parameter errors at which the time is reported
THRESHOLDS = (1e-1, 1e-2, 1e-3, 1e-4)
TRUTH_DIFFUSE = (0.7, 0.5, 0.3)
TRUTH_LIGHT = (2.0, 2.0, 3.0)
#: start = truth * factor, per number (reflectance RGB, then light x, y, z), on both sides
START_FACTORS = (1.4, 0.65, 1.35, 1.3, 0.7, 1.3)
FREE = "diffuse,light_position"
#: Mitsuba's point light intensity (1 / d^2 falloff); ours is its I / pi with attenuation
#: {"quadratic": 1} (SCENE_FORMAT.md, "Matching a physically based renderer")
MITSUBA_INTENSITY = 10.0
#: our samples a pixel side for Mitsuba's box filter (examples/fit_mitsuba.py: 1 and 4 leave
#: 13% and 0.7% reflectance errors at 96x96, 8 leaves 0.08%)
SUPERSAMPLING = 8
REFLECTANCE_KEY = "mesh.bsdf.reflectance.value"
LIGHT_KEY = "light.position"


@dataclass(frozen=True)
class Config:
    subdivisions: int
    side: int
    iterations: int                   # Adam iterations per learning rate
    learning_rates: tuple             # relative: per key, lr * mean |start value| of that key
    spp: int                          # samples per pixel in the optimization loop
    target_spp: int                   # samples per pixel of Mitsuba's target
    floor_iterations: int             # Adam started at the truth: the noise floor
    repeats: int                      # our warm fits (the median by time is reported)


QUICK = Config(subdivisions=4, side=64, iterations=30, learning_rates=(0.01, 0.03), spp=4,
               target_spp=256, floor_iterations=10, repeats=2)
FULL = Config(subdivisions=5, side=256, iterations=300, learning_rates=(0.003, 0.01, 0.03, 0.1),
              spp=4, target_spp=1024, floor_iterations=50, repeats=3)


def truth() -> np.ndarray:
    return np.array(TRUTH_DIFFUSE + TRUTH_LIGHT, np.float64)


def start() -> np.ndarray:
    return truth() * np.array(START_FACTORS)


def max_relative_error(x, reference) -> float:
    """max_i |x_i - reference_i| / |reference_i| (every reference number is non-zero)."""
    x, reference = np.asarray(x, np.float64), np.asarray(reference, np.float64)
    return float(np.max(np.abs(x - reference) / np.abs(reference)))


def time_to(seconds, errors, threshold: float) -> tuple[float, int] | None:
    """(seconds, 1-based iteration) of the first point with error <= threshold, or None.
    `seconds[i]` is the time elapsed when point i was reached."""
    for i, (s, e) in enumerate(zip(seconds, errors)):
        if e <= threshold:
            return float(s), i + 1
    return None


# ----------------------------------------------------------------------------- Mitsuba


def mitsuba_scene(mi, ply_path: str, side: int, spp: int):
    """Our sphere scene in Mitsuba at the truth (`mitsuba_side.mitsuba_scene`, whose light and
    reflectance are TRUTH_LIGHT, MITSUBA_INTENSITY and TRUTH_DIFFUSE) with the `direct`
    integrator: the one whose attached derivatives reach the point light's position (`prb`
    is detached there and `direct_projective` only differentiates geometry)."""
    from . import mitsuba_side

    return mitsuba_side.mitsuba_scene(mi, ply_path, side, "direct", spp)


def _set(mi, params, x):
    params[REFLECTANCE_KEY] = mi.Color3f(*map(float, x[:3]))
    params[LIGHT_KEY] = mi.Point3f(*map(float, x[3:]))
    params.update()


def _values(opt) -> np.ndarray:
    return np.concatenate([np.array(opt[REFLECTANCE_KEY], np.float64).ravel(),
                           np.array(opt[LIGHT_KEY], np.float64).ravel()])


def mitsuba_adam(mi, dr, scene, params, reference, x0, lr: float, iterations: int, spp: int,
                 seed0: int = 0) -> dict:
    """The tutorial's loop from x0: render (seed per iteration), mean squared error against
    `reference`, dr.backward, Adam step, clamp the reflectance to [0, 1], params.update(opt).
    Returns cumulative seconds (common.clock, one interval per iteration, values evaluated
    inside it), per-iteration seconds, losses and max relative errors of the iterates."""
    _set(mi, params, x0)
    opt = mi.ad.Adam(lr=lr)
    opt[REFLECTANCE_KEY] = params[REFLECTANCE_KEY]
    opt[LIGHT_KEY] = params[LIGHT_KEY]
    opt.set_learning_rate({REFLECTANCE_KEY: float(lr * np.abs(x0[:3]).mean()),
                           LIGHT_KEY: float(lr * np.abs(x0[3:]).mean())})
    params.update(opt)
    x_true = truth()
    elapsed, steps, losses, errors, values = 0.0, [], [], [], []
    cumulative = []
    for it in range(iterations):
        t0 = common.clock()
        image = mi.render(scene, params, spp=spp, seed=seed0 + it)
        loss = dr.mean(dr.square(image - reference))
        dr.backward(loss)
        opt.step()
        opt[REFLECTANCE_KEY] = dr.clip(opt[REFLECTANCE_KEY], 0.0, 1.0)
        params.update(opt)
        dr.eval(opt[REFLECTANCE_KEY], opt[LIGHT_KEY])
        dt = common.clock() - t0
        elapsed += dt
        steps.append(dt)
        cumulative.append(elapsed)
        losses.append(float(np.array(loss).ravel()[0]))
        x = _values(opt)
        values.append(x)
        errors.append(max_relative_error(x, x_true))
    return {"lr": lr, "seconds": cumulative, "step_seconds": steps, "losses": losses,
            "errors": errors, "values": values}


def _rank(run: dict):
    """Best learning rate first: most thresholds reached, then the least time to the tightest
    of them, then the lowest final error."""
    reached = [time_to(run["seconds"], run["errors"], t) for t in THRESHOLDS]
    n = sum(r is not None for r in reached)
    tightest = reached[n - 1][0] if n else 0.0
    return (-n, tightest, run["errors"][-1])


def run_mitsuba(config: Config, folder: str) -> dict:
    mi, dr = _import()

    from diffphong.mitsuba import write_ply

    v, f = sphere_mesh(config.subdivisions)
    ply = write_ply(os.path.join(folder, "sphere.ply"), v, f)  # with the vertex normals
    scene = mitsuba_scene(mi, ply, config.side, config.spp)
    params = mi.traverse(scene)
    reference = mi.render(scene, spp=config.target_spp, seed=2**20)
    dr.eval(reference)
    x0 = start()
    warm = mitsuba_adam(mi, dr, scene, params, reference, x0, config.learning_rates[0], 2,
                        config.spp, seed0=2**21)
    runs = [mitsuba_adam(mi, dr, scene, params, reference, x0, lr, config.iterations, config.spp)
            for lr in config.learning_rates]
    best = min(runs, key=_rank)
    floor = mitsuba_adam(mi, dr, scene, params, reference, truth(), best["lr"],
                         config.floor_iterations, config.spp, seed0=2**22)
    return {"runs": runs, "best": best, "floor": floor, "warmup_seconds": warm["seconds"][-1],
            "faces": len(f), "target": np.array(reference, np.float32), "ply": ply}


def _import():
    from .mitsuba_side import import_mitsuba
    return import_mitsuba()


# ----------------------------------------------------------------------------- ours


def our_scene(config: Config, ply: str):
    """The scene of this model that matches Mitsuba's (`diffphong.mitsuba.matching_scene`) on
    the same mesh file, at the truth."""
    import json

    from diffphong.mitsuba import matching_scene
    from diffphong.scene import load_scene

    data = matching_scene(os.path.basename(ply), reflectance=TRUTH_DIFFUSE,
                          light_position=TRUTH_LIGHT, intensity=MITSUBA_INTENSITY,
                          eye=(0.0, 0.0, 3.0), fov_y_deg=45.0, width=config.side,
                          height=config.side, supersampling=SUPERSAMPLING)
    path = os.path.join(os.path.dirname(ply), "ours.json")
    with open(path, "w") as fh:
        json.dump(data, fh)
    return load_scene(path)


def scene_values(scene) -> np.ndarray:
    """(reflectance RGB, light position) of a scene, as six float64 numbers."""
    return np.concatenate([np.asarray(scene.objects[0].material.diffuse, np.float64),
                           np.asarray(scene.lights[0].position, np.float64)])


def run_ours(config: Config, target, ply: str) -> dict:
    """Our fits of Mitsuba's `target` (the image run_mitsuba rendered of the mesh file `ply`)."""
    import equinox as eqx
    import jax.numpy as jnp

    import fitting

    truth_scene = our_scene(config, ply)
    dt = jnp.result_type(float)
    x0 = start()
    s0 = eqx.tree_at(lambda s: s.objects[0].material.diffuse, truth_scene,
                     jnp.asarray(x0[:3], dt))
    s0 = eqx.tree_at(lambda s: s.lights[0].position, s0, jnp.asarray(x0[3:], dt))
    layout = fitting.make_layout(FREE, [s0])
    expected = [f"objects[0].diffuse[{i}]" for i in range(3)] + \
        [f"lights[0].position[{i}]" for i in range(3)]
    if layout.labels() != expected:
        raise RuntimeError(f"unexpected free-number order {layout.labels()}")
    cold = fitting.fit(s0, target, FREE)
    warms, walls = [], []
    for _ in range(max(1, config.repeats)):
        t0 = common.clock()
        warms.append(fitting.fit(s0, target, FREE))
        walls.append(common.clock() - t0)
    x_true = truth()

    def curve(result):
        xs = [np.asarray(fitting.constrained(layout, np.asarray(h["theta"])), np.float64)
              for h in result.history]
        return [h["seconds"] for h in result.history], [max_relative_error(x, x_true) for x in xs]

    curves = [curve(w) for w in warms]
    tight = [time_to(*c, THRESHOLDS[-1]) for c in curves]
    order = np.argsort([t[0] if t else np.inf for t in tight])
    i = int(order[len(order) // 2])                    # the median fit by time to 1e-4
    seconds, errors = curves[i]
    values = scene_values(warms[i].scene)
    return {"seconds": seconds, "errors": errors, "values": values,
            "final_error": max_relative_error(values, x_true), "iterations": warms[i].iterations,
            "result": warms[i].result, "compile_seconds": cold.compile_seconds,
            "cold_wall_seconds": cold.wall_seconds, "wall_seconds": walls[i],
            "solve_seconds": warms[i].solve_seconds, "repeats": len(warms),
            "labels": layout.labels()}


# ----------------------------------------------------------------------------- tables


def _cell(run, threshold, iterations):
    hit = time_to(run["seconds"], run["errors"], threshold)
    if hit is None:
        return f"not reached in {iterations} iterations (final error {run['errors'][-1]:.2g})"
    return hit[0]


def run(quick: bool, config: Config | None = None) -> list[Table]:
    config = config or (QUICK if quick else FULL)
    th = [f"s to {t:g}" for t in THRESHOLDS]
    table = Table("mitsuba_fit",
                  "Recovering reflectance and a light: Mitsuba 3 with Adam against our fitter",
                  ["tool", *th, "iterations", "final max rel. error",
                   "error floor (Adam from the truth)", "compile / warm-up s", "total s"])
    grid = Table("mitsuba_fit_lr", "Mitsuba 3 Adam: the learning-rate grid (same run)",
                 ["relative lr", "median s / iteration", *th, "min error", "final error",
                  "first loss", "last loss", "best"])
    mitsuba, ours, why = None, None, None
    with tempfile.TemporaryDirectory() as folder:
        try:
            mitsuba = run_mitsuba(config, folder)
        except RuntimeError as exc:
            why = f"Mitsuba not run: {exc}"
        except Exception as exc:  # noqa: BLE001 - a Mitsuba failure is reported
            why = f"Mitsuba failed: {type(exc).__name__}: {exc}"
        if mitsuba is not None:  # the target is Mitsuba's: without it there is nothing to fit
            ours = run_ours(config, mitsuba["target"], mitsuba["ply"])
    if mitsuba is None:
        table.notes.append(f"{why}; the target is Mitsuba's render, so neither side ran")
        table.curves = {"ours": None, "mitsuba": None, "config": config}
        return [table]
    if mitsuba is not None:
        best, floor = mitsuba["best"], mitsuba["floor"]
        table.add(f"Mitsuba 3 direct, Adam lr {best['lr']:g} (best of grid)",
                  *[_cell(best, t, config.iterations) for t in THRESHOLDS],
                  config.iterations, best["errors"][-1],
                  f"median {np.median(floor['errors']):.2g}, max {np.max(floor['errors']):.2g}",
                  mitsuba["warmup_seconds"], best["seconds"][-1])
        for r in mitsuba["runs"]:
            grid.add(r["lr"], float(np.median(r["step_seconds"])),
                     *[_cell(r, t, config.iterations) for t in THRESHOLDS],
                     float(np.min(r["errors"])), r["errors"][-1], r["losses"][0], r["losses"][-1],
                     r is best)
    table.add("ours, fitting.fit LM (median warm fit)",
              *[_cell(ours, t, ours["iterations"]) for t in THRESHOLDS],
              ours["iterations"], ours["final_error"], "", ours["compile_seconds"],
              ours["wall_seconds"])
    if mitsuba is not None:
        ratios = []
        for t in THRESHOLDS:
            m = time_to(best["seconds"], best["errors"], t)
            o = time_to(ours["seconds"], ours["errors"], t)
            if o is None:
                ratios.append("ours did not reach it")
            elif m is None:
                ratios.append(f"> {best['seconds'][-1] / o[0]:.3g} (Adam did not reach it)")
            else:
                ratios.append(m[0] / o[0])
        table.add("ratio Mitsuba / ours", *ratios, "", "", "", "", "")
    faces = mitsuba["faces"] if mitsuba else None
    notes = table.notes
    notes.append(
        f"scene: icosphere ({faces or 'subdivision ' + str(config.subdivisions)} faces), camera "
        f"at distance 3, 45 degree fov, {config.side}x{config.side}; free: diffuse reflectance RGB "
        f"and the point light's position (6 numbers), start = truth x {START_FACTORS}; error = "
        "max relative error of the 6 numbers against the truth; time to a threshold = elapsed "
        "time at the first iterate within it")
    notes.append(
        f"Mitsuba: llvm_ad_rgb, `direct` integrator (attached AD; the keys `{LIGHT_KEY}` and "
        f"`{REFLECTANCE_KEY}` from mi.traverse), target at {config.target_spp} spp, optimization "
        f"at {config.spp} spp with a new seed per iteration, loss mean squared error, mi.ad.Adam, "
        "reflectance clamped to [0, 1] after each step; learning rate per key = relative lr x "
        "mean |start value| of that key; of the grid in mitsuba_fit_lr the best (most "
        "thresholds reached, then least time to the tightest, then lowest final error) is "
        f"reported; {config.iterations} iterations at most; warm-up = 2 iterations before "
        "timing (kernel compilation); error floor = the errors of Adam started at the truth, "
        f"{config.floor_iterations} iterations at the best lr (how far its steps wander under "
        "the Monte Carlo noise of target and gradients)")
    notes.append(
        f"ours: fitting.fit(start, target, {FREE!r}) (Levenberg-Marquardt) on Mitsuba's target, "
        "with the scene SCENE_FORMAT.md maps Mitsuba's onto (diffphong.mitsuba.matching_scene: "
        f"hard mode, per-pixel Phong, diffuse = rho, intensity {MITSUBA_INTENSITY:g} / pi, "
        'attenuation {"quadratic": 1}, specular 0, ambient 0, supersampling '
        f"{SUPERSAMPLING}, the mesh file's vertex normals); no shadows, so its error stops "
        "where the models differ; "
        f"thresholds from the per-step history of the median of {ours['repeats']} warm fits "
        "(seconds since the compiled solve began); total s = that fit's wall time (checks, "
        "solve and report); compile = the cold fit's compile seconds (cold wall "
        f"{ours['cold_wall_seconds']:.3g} s)")
    notes.append(
        "one target for both, Mitsuba's: Adam inverts the renderer that made it, we invert "
        "this model (no shadows: the smooth-shaded terminator differs)")
    table.curves = {"ours": ours, "mitsuba": mitsuba, "config": config}
    return [table, grid] if mitsuba is not None else [table]


def plot(tables, out_dir) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = next(t for t in tables if t.name == "mitsuba_fit")
    curves = getattr(table, "curves", None)
    if not curves or curves["ours"] is None:
        return []
    floor = 1e-8
    fig, ax = plt.subplots(figsize=(8, 6))
    mitsuba = curves["mitsuba"]
    if mitsuba is not None:
        for r in mitsuba["runs"]:
            best = r is mitsuba["best"]
            ax.plot(r["seconds"], np.maximum(r["errors"], floor), lw=2.0 if best else 0.8,
                    alpha=1.0 if best else 0.6,
                    label=f"Mitsuba 3 Adam, lr {r['lr']:g}" + (" (best)" if best else ""))
    ours = curves["ours"]
    ax.plot(ours["seconds"], np.maximum(ours["errors"], floor), "k-o", ms=4,
            label=f"ours, LM (errors below {floor:g} drawn at {floor:g})")
    for t in THRESHOLDS:
        ax.axhline(t, color="grey", ls=":", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds after compilation")
    ax.set_ylabel("max relative error of reflectance and light position")
    ax.set_title("Recovering reflectance and a point light: error against time")
    ax.legend(fontsize=8)
    path = os.path.join(out_dir, "mitsuba_fit.png")
    save_plot(fig, path, dpi=120)
    return [path]
