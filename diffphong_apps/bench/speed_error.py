"""Speed against error for rendering: time per frame against the image error from a
converged reference (float64, the finest mesh, 4x4 supersampled and box-downsampled), over
resolution, shading mode, tessellation, soft sigma and faces per pixel, float32 and float64.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .common import Table, sphere_scene, time_call, save_plot


def _x64(on: bool):
    import jax
    jax.config.update("jax_enable_x64", on)


def _downsample(image: np.ndarray, factor: int) -> np.ndarray:
    h, w, c = image.shape
    return image.reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))


def reference_image(side: int, subdivisions: int, shading: str) -> np.ndarray:
    """float64, the finest mesh, 4x supersampled (16 samples a pixel), box-downsampled."""
    from diffphong.render import render
    _x64(True)
    try:
        scene = sphere_scene(subdivisions, 4 * side, 4 * side, shading=shading)
        return _downsample(np.asarray(render(scene), np.float64), 4)
    finally:
        _x64(False)


def _measure(scene, reference, repeats, supersample=1):
    from diffphong.render import render
    timing = time_call(lambda: render(scene), repeats)
    image = np.asarray(render(scene), np.float64)
    if supersample > 1:
        image = _downsample(image, supersample)
    rmse = float(np.sqrt(np.mean((image - reference) ** 2)))
    return 1e3 * timing["median"], rmse


def run(quick: bool) -> list[Table]:
    table = Table("speed_error", "Rendering: time per frame against image error",
                  ["mode", "shading", "faces", "pixels", "dtype", "sigma", "K", "supersample",
                   "ms per frame", "RMSE vs reference"])
    sides = [32] if quick else [128, 256]
    subs = [3, 4] if quick else [3, 4, 5]
    finest = 5 if quick else 6
    repeats = 3 if quick else 5
    for side in sides:
        refs = {sh: reference_image(side, finest, sh) for sh in ("phong", "gouraud", "flat")}
        for shading in ("phong", "gouraud", "flat"):
            for sub in subs:
                s = sphere_scene(sub, side, side, shading=shading)
                ms, err = _measure(s, refs[shading], repeats)
                table.add("hard", shading, s.num_faces, f"{side}x{side}", "float32", None, 1, 1,
                          ms, err)
        sub = subs[-1]
        s = sphere_scene(sub, 2 * side, 2 * side)
        ms, err = _measure(s, refs["phong"], repeats, supersample=2)
        table.add("hard", "phong", s.num_faces, f"{side}x{side}", "float32", None, 1, 2, ms, err)
        _x64(True)
        try:
            s = sphere_scene(sub, side, side)
            ms, err = _measure(s, refs["phong"], repeats)
            table.add("hard", "phong", s.num_faces, f"{side}x{side}", "float64", None, 1, 1,
                      ms, err)
        finally:
            _x64(False)
        for k in ([1, 8] if quick else [1, 4, 8]):
            base = sphere_scene(sub, side, side, mode="soft", k=k)
            for sigma in ([1e-4] if quick else [1e-5, 1e-4, 1e-3]):
                import jax.numpy as jnp
                s = dataclasses.replace(base, raster=dataclasses.replace(
                    base.raster, sigma=jnp.asarray(sigma, base.raster.sigma.dtype)))
                ms, err = _measure(s, refs["phong"], repeats)
                table.add("soft", "phong", s.num_faces, f"{side}x{side}", "float32", sigma, k, 1,
                          ms, err)
    table.notes.append(f"reference: float64, icosphere with {sphere_scene(finest, 8, 8).num_faces} "
                       "faces, rendered at 4x the resolution and box-downsampled (16 samples "
                       "a pixel), same shading mode; RMSE over linear RGB")
    table.notes.append("soft rows are compared with the phong reference: their error is the "
                       "blur that sigma and K add; sigma changes do not recompile")
    return [table]


def pareto(points):
    """Indices of the points (time, error) that no other point beats on both."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], float("inf")
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot(tables, folder):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = next(t for t in tables if t.name == "speed_error")
    pts = [(r[8], r[9]) for r in table.rows]
    labels = [f"{r[0]} {r[1]} {r[2]}f {r[3]} {r[4]}" + (f" s={r[5]:g} K={r[6]}" if r[0] == "soft" else "")
              + (f" ss{r[7]}" if r[7] > 1 else "") for r in table.rows]
    fig, ax = plt.subplots(figsize=(8, 6))
    ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=14, c="grey", label="settings")
    front = pareto(pts)
    ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "r-o", label="Pareto front")
    for i in front:
        ax.annotate(labels[i], pts[i], fontsize=6)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("ms per frame")
    ax.set_ylabel("RMSE against the converged reference")
    ax.legend()
    path = f"{folder}/speed_error.png"
    save_plot(fig, path, dpi=120)
    return [path]
