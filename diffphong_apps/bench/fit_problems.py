"""Fitting benchmark: a 256x256 sphere with 11 free numbers (diffuse and specular triples,
shininess, k, light position), noise-free target, start 30-50% away.

    python -m diffphong_apps.bench.fit_problems [--size 256] [--solver lm] [--x64] [--repeats 5]

prints one JSON object: compile seconds (first fit), the warm fits' solve seconds, the seconds
until every free number is first within 1e-4 relative error (from the per-step history of
each warm fit, measured after compilation; the minimum and the median over `repeats` warm
fits, since the machine is shared), iterations and the final relative errors.
"""

from __future__ import annotations

import argparse
import json
import tempfile

import numpy as np

FREE = "diffuse,specular,shininess,attenuation_k,light_position"


def _scene(folder: str, size: int):
    from data_synth.catalogue import fitting_bench_scene, load_with_mesh, sphere_mesh

    return load_with_mesh(fitting_bench_scene(size), *sphere_mesh(4)[:2], folder)


def benchmark_problem(size: int = 256, noise: float = 0.0, seed: int = 0):
    """The benchmark's truth scene, its target image (plus Gaussian noise of standard
    deviation `noise` on every pixel and channel, from `seed`), the start scene (every free
    number 30-45% away), the layout of FREE and the true free numbers (float64), in the
    current precision: `(truth, target, start, layout, x_true)`."""
    import diffphong
    import fitting

    with tempfile.TemporaryDirectory() as folder:
        truth = _scene(folder, size)
    target = np.asarray(diffphong.render(truth))
    if noise:
        rng = np.random.default_rng(seed)
        target = (target + noise * rng.standard_normal(target.shape)).astype(target.dtype)
    layout = fitting.make_layout(FREE, [truth])
    x_true = np.asarray(fitting.constrained(layout, fitting.to_theta(layout, truth)), np.float64)
    factors = np.resize(np.array([1.4, 0.65, 1.35, 0.6, 1.45, 0.7]), x_true.size)
    start = fitting.apply(layout, fitting.unconstrained(layout, x_true * factors), truth)
    return truth, target, start, layout, x_true


def relative_errors(layout, theta, x_true) -> np.ndarray:
    """|x - x_true| / |x_true| of every free number, x the constrained values of theta."""
    import fitting

    x = np.asarray(fitting.constrained(layout, np.asarray(theta)), np.float64)
    return np.abs(x - x_true) / np.abs(x_true)


def fit_benchmark(size: int = 256, solver: str = "lm", threshold: float = 1e-4,
                  repeats: int = 5) -> dict:
    """Runs the benchmark in the current precision (float64 if jax_enable_x64 is on)."""
    import jax

    import fitting

    truth, target, start, layout, x_true = benchmark_problem(size)
    cold = fitting.fit(start, target, FREE, solver=solver)
    warms = [fitting.fit(start, target, FREE, solver=solver) for _ in range(max(1, repeats))]

    def rel(theta):
        return relative_errors(layout, theta, x_true)

    def first(w):
        return next((h for h in w.history if rel(h["theta"]).max() <= threshold), None)

    times = [first(w)["seconds"] if first(w) else float("inf") for w in warms]
    warm = warms[int(np.argsort(times)[len(times) // 2])]      # the median fit
    reached = first(warm)
    solves = sorted(w.solve_seconds for w in warms)
    return {
        "size": size, "faces": truth.num_faces, "free_numbers": layout.size, "solver": solver,
        "dtype": str(np.asarray(warm.theta).dtype), "device": str(jax.devices()[0].device_kind),
        "start_max_relative_error": float(rel(fitting.to_theta(layout, start)).max()),
        "compile_seconds": cold.compile_seconds, "cold_wall_seconds": cold.wall_seconds,
        "warm_wall_seconds": warm.wall_seconds, "warm_compile_seconds": warm.compile_seconds,
        "warm_solve_seconds": solves[len(solves) // 2], "min_solve_seconds": solves[0],
        "repeats": len(warms), "iterations": warm.iterations,
        "result": warm.result,
        "seconds_to_threshold": None if reached is None else reached["seconds"],
        "min_seconds_to_threshold": None if not np.isfinite(min(times)) else min(times),
        "iterations_to_threshold": None if reached is None else reached["iteration"],
        "threshold": threshold,
        "final_max_relative_error": float(rel(warm.theta).max()),
        "final_relative_errors": dict(zip(layout.labels(), rel(warm.theta).tolist())),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--solver", default="lm")
    p.add_argument("--x64", action="store_true", help="run in float64")
    p.add_argument("--repeats", type=int, default=5, help="warm fits (median and minimum)")
    args = p.parse_args(argv)
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    print(json.dumps(fit_benchmark(args.size, args.solver, repeats=args.repeats),
                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
