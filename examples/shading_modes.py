"""Flat, Gouraud and per-pixel (Phong) shading of coarse and fine spheres, as in the lecture.

Renders an icosphere at several tessellations in the three shading modes, writes them as one
PNG grid (rows: modes, columns: tessellations) and prints, for each mode and tessellation,
the mean absolute difference from per-pixel shading of the finest sphere. Per-pixel shading
converges fastest: it only needs the silhouette to be round, while Gouraud also needs enough
vertices to sample the highlight and flat shading needs faces small enough to hide.

    python examples/shading_modes.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

MODES = ("flat", "gouraud", "phong")


def sphere_scene(mesh_file: str, size: int, shading: str) -> dict:
    return {
        "image": {"width": size, "height": size, "background": [0.05, 0.05, 0.08]},
        "camera": {"eye": [0.0, 0.0, 3.2], "target": [0.0, 0.0, 0.0], "fov_y_deg": 42.0},
        "ambient_light": 0.2,
        "lights": [{"position": [2.0, 2.5, 3.0], "intensity": 1.0}],
        "attenuation_k": None,
        "shading": shading,
        "objects": [{"mesh": mesh_file, "material": {
            "ambient": [0.3, 0.25, 0.2], "diffuse": [0.75, 0.45, 0.25],
            "specular": 0.5, "shininess": 40.0}}],
    }


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "shading_modes")
    import jax
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import diffphong
    from data_synth import icosphere, write_scene

    size, levels, finest = (48, (1, 2), 3) if args.quick else (192, (1, 2, 4), 5)
    images, errors = {}, {}
    for level in (*levels, finest):
        vertices, faces = icosphere(level)
        for mode in MODES if level != finest else ("phong",):
            path = write_scene(os.path.join(args.out, "scenes"), sphere_scene(
                f"icosphere_{level}.obj", size, mode), {f"icosphere_{level}.obj": (vertices, faces)},
                name=f"sphere_{level}_{mode}.json")
            images[mode, level] = np.asarray(jax.block_until_ready(
                diffphong.render(diffphong.load_scene(path))))
    reference = images["phong", finest]
    faces_of = {level: 20 * 4 ** level for level in (*levels, finest)}

    print(f"mean |image - phong on the finest sphere ({faces_of[finest]} faces)|, {size}x{size}:")
    print(f"{'mode':>8}" + "".join(f"{faces_of[lv]:>10} faces" for lv in levels))
    for mode in MODES:
        errors[mode] = [float(np.mean(np.abs(images[mode, lv] - reference))) for lv in levels]
        print(f"{mode:>8}" + "".join(f"{e:>16.5f}" for e in errors[mode]))

    fig, axes = plt.subplots(len(MODES), len(levels), figsize=(2.2 * len(levels), 2.3 * len(MODES)),
                             dpi=100, squeeze=False)
    for row, mode in enumerate(MODES):
        for col, level in enumerate(levels):
            ax = axes[row, col]
            ax.imshow(_common.srgb(images[mode, level]), interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(f"{faces_of[level]} faces, error {errors[mode][col]:.4f}", fontsize=7)
            if col == 0:
                ax.set_ylabel(mode, fontsize=10)
    fig.tight_layout()
    figure = os.path.join(args.out, "shading_modes.png")
    _common.save_figure(fig, figure)
    plt.close(fig)
    print(f"wrote {figure}")

    checks = _common.Checks()
    for mode in MODES:  # every mode converges as the mesh is refined ...
        for a, b in zip(errors[mode], errors[mode][1:]):
            checks.below(f"{mode}: error at the finer mesh / at the coarser one", b / a, 1.0)
    for col, level in enumerate(levels):  # ... and per-pixel shading is the closest at each
        checks.below(f"{faces_of[level]} faces: phong error / gouraud error",
                     errors["phong"][col] / errors["gouraud"][col], 1.0)
        checks.below(f"{faces_of[level]} faces: gouraud error / flat error",
                     errors["gouraud"][col] / errors["flat"][col], 1.0)
    ok = checks.report()
    return {"errors": errors, "faces": [faces_of[lv] for lv in levels], "checks": checks.items,
            "ok": ok, "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
