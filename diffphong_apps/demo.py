"""The demo of the README's Quick start: render, perturb, fit back, report.

`run_demo(out, quick=False, seed=0, noise=0.0)` renders a synthetic sphere lit by a point
light with distance attenuation, moves every free parameter 30-50% away from the truth,
recovers them with `fitting.fit` (Levenberg-Marquardt), prints a table of truth, start,
fitted value, standard error and relative error, and writes into `out`: target / start / fit
images (EXR and PNG), the residual, a convergence plot and one summary picture (demo.png).
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np

FREE = ("ambient", "diffuse", "specular", "shininess", "attenuation_k", "light_position")
CHANNELS = ("r", "g", "b")


def _rows(names, truth, start, fitted, errors) -> list[tuple[str, float, float, float, Any]]:
    """One row per number: (label, truth, start, fitted, standard error or None)."""
    rows = []
    for name in names:
        t = np.asarray(truth[name], float)
        s, f = np.asarray(start[name], float), np.asarray(fitted[name], float)
        se = errors.get(name)
        se = None if isinstance(se, str) else np.asarray(se, float)
        several = t.ndim == 2  # one row of t per object or light
        for i in np.ndindex(t.shape):
            label = f"{name}[{i[0]}]" if several else name
            suffix = ""
            if t.ndim:
                axis = "xyz" if name == "light_position" else CHANNELS
                suffix = f".{axis[i[-1]]}" if several or name == "light_position" else \
                    f"[{axis[i[-1]]}]"
            rows.append((label + suffix, float(t[i]), float(s[i]), float(f[i]),
                         None if se is None else float(se[i])))
    return rows


def format_table(rows) -> str:
    head = (f"{'parameter':<19} {'truth':>9} {'start':>9} {'fitted':>9} {'std. error':>10} "
            f"{'rel. error':>10}")
    lines = [head, "-" * len(head)]
    for label, t, s, f, se in rows:
        rel = abs(f - t) / max(abs(t), 1e-12)
        se_text = "unident." if se is None else f"{se:.1e}"
        lines.append(f"{label:<19} {t:>9.4f} {s:>9.4f} {f:>9.4f} {se_text:>10} {rel:>10.1e}")
    return "\n".join(lines)


def run_demo(out: str, quick: bool = False, seed: int = 0, noise: float = 0.0,
             picture: str | None = None) -> dict[str, Any]:
    """Runs the demo (see the module docstring) and returns what it measured: rows, the
    largest relative error, the fit's iterations, residual and timings, file paths."""
    wall = time.perf_counter()
    import jax

    import fitting
    from data_synth import icosphere, parameter_values, perturb_scene, write_scene
    from data_synth.catalogue import demo_scene

    from diffphong.errors import DiffphongError
    from diffphong.render import render
    from diffphong.scene import load_scene, save_scene

    if not (np.isfinite(noise) and noise >= 0):
        raise DiffphongError(f"--noise: {noise} is not allowed; a number >= 0 is needed")
    os.makedirs(out, exist_ok=True)
    size, detail = (64, 2) if quick else (128, 3)
    path = write_scene(out, demo_scene(size), {"sphere.obj": icosphere(detail)}, "truth.json")
    truth = load_scene(path)
    target = np.asarray(jax.block_until_ready(render(truth)), np.float64)
    rng = np.random.default_rng(seed)
    if noise:
        target = target + rng.normal(0.0, noise, target.shape)
    start = perturb_scene(truth, FREE, rng, 0.3, 0.5)
    start_image = np.asarray(render(start))
    print(f"diffphong demo: a {size}x{size} sphere ({truth.num_faces} faces), two point lights, "
          f"attenuation 1/(d+k); {len(FREE)} parameters moved 30-50% away, fitted back "
          f"with Levenberg-Marquardt{f' (target noise sigma {noise:g})' if noise else ''}",
          flush=True)
    tty = sys.stdout.isatty()
    # float32 images: the residual bottoms out at rounding (~1e-7), so stop when the step
    # changes the parameters by less than 1e-6 of themselves rather than at max_steps
    result = fitting.fit(start, target, list(FREE), solver="lm", rtol=1e-6, atol=1e-6,
                         progress=lambda i, r, s: tty and print(
                             f"\r  iteration {i:3d}  rms residual {r:.3e}", end="", flush=True))
    if tty:
        print()
    fitted_image = np.asarray(render(result.scene), np.float64)

    rows = _rows(FREE, parameter_values(truth, FREE), parameter_values(start, FREE),
                 {k: np.asarray(v) for k, v in result.values.items()}, result.standard_errors)
    print(format_table(rows))
    rel = max(abs(f - t) / max(abs(t), 1e-12) for _, t, _, f, _ in rows)
    files = _write_outputs(out, target, start_image, fitted_image, result, picture)
    save_scene(result.scene, os.path.join(out, "fitted.json"), extra={"fit": result.report()})
    wall = time.perf_counter() - wall
    print(f"{result.result} after {result.iterations} iterations: rms residual "
          f"{result.start_residual:.2e} -> {result.residual:.2e}, largest relative error "
          f"{rel:.1e}; fit {result.wall_seconds:.1f} s (compiling {result.compile_seconds:.1f} s),"
          f" whole demo {wall:.1f} s")
    print(f"pictures: {files['summary']}, {files['convergence']} (and target/start/fit/"
          f"residual PNG and EXR in {out})")
    return {"rows": rows, "max_relative_error": rel, "iterations": result.iterations,
            "residual": result.residual, "result": result.result, "wall_seconds": wall,
            "fit_seconds": result.wall_seconds, "compile_seconds": result.compile_seconds,
            "files": files, "noise": noise}


def _write_outputs(out, target, start_image, fitted_image, result, picture) -> dict[str, str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffphong.atomic import atomic_path
    from diffphong.images import srgb_encode, write_image

    residual = np.abs(fitted_image - target).max(axis=2)
    files = {}
    for name, image in (("target", target), ("start", start_image), ("fit", fitted_image)):
        for ext in ("exr", "png"):
            files[f"{name}.{ext}"] = os.path.join(out, f"{name}.{ext}")
            write_image(files[f"{name}.{ext}"], np.asarray(image, np.float32))
    scale = max(float(residual.max()), 1e-12)
    files["residual.png"] = os.path.join(out, "residual.png")
    write_image(files["residual.png"], (residual / scale).astype(np.float32))
    write_image(os.path.join(out, "residual.exr"), residual.astype(np.float32))

    def save(fig, path):
        with atomic_path(path) as temporary:
            fig.savefig(temporary, format="png", dpi=fig.dpi)
        plt.close(fig)
        return path

    iters = [h["iteration"] for h in result.history]
    # the best residual so far (what Levenberg-Marquardt has accepted), from each trial step's
    best = np.minimum.accumulate([result.start_residual] + [h["residual"] for h in
                                                             result.history])[1:].tolist()
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    _convergence(ax, iters, best, result.start_residual)
    fig.tight_layout()
    files["convergence"] = save(fig, os.path.join(out, "convergence.png"))

    fig, axes = plt.subplots(1, 5, figsize=(12.5, 2.8), dpi=80, layout="constrained",
                             gridspec_kw={"width_ratios": [1, 1, 1, 1.25, 1.9]})
    display = lambda im: srgb_encode(np.clip(im, 0.0, 1.0))  # noqa: E731
    for ax, (title, image) in zip(axes, (("target", display(target)),
                                         ("start (30-50% off)", display(start_image)),
                                         ("fitted", display(fitted_image)))):
        ax.imshow(image, interpolation="nearest")
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    shown = axes[3].imshow(residual, cmap="magma", interpolation="nearest")
    axes[3].set_title("|fit - target|", fontsize=10)
    axes[3].axis("off")
    fig.colorbar(shown, ax=axes[3], fraction=0.046, pad=0.04, format="%.0e")
    _convergence(axes[4], iters, best, result.start_residual)
    files["summary"] = save(fig, os.path.join(out, "demo.png"))
    if picture:
        import shutil

        with atomic_path(picture) as temporary:
            shutil.copyfile(files["summary"], temporary)
        files["picture"] = picture
    return files


def _convergence(ax, iterations, residuals, start_residual) -> None:
    ax.semilogy([0, *iterations], [start_residual, *residuals], "o-", ms=3, lw=1.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("rms residual")
    ax.set_title("convergence", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)


def main(out: str, quick: bool, seed: int, noise: float, picture: str | None) -> int:
    summary = run_demo(out, quick=quick, seed=seed, noise=noise, picture=picture)
    if summary["noise"] == 0 and summary["max_relative_error"] > 1e-3:
        print(f"error: the demo's fit missed the truth (largest relative error "
              f"{summary['max_relative_error']:.1e} > 1e-3)", file=sys.stderr)
        return 1
    return 0
