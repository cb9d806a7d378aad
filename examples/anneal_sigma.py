"""Anneal sigma in soft mode during a fit, without recompiling.

Soft rasterization blurs silhouettes over about sqrt(sigma) screen units, so a large sigma
gives the camera gradients from far away and a small one gives a sharp, accurate answer.
sigma is an array leaf of the Scene (raster.sigma), not static configuration: each stage of
the schedule below changes its value and re-runs the same compiled fit. The renderer's trace
counter (diffphong.caches.TRACE_COUNTS) and the fitter's compile time show it.

    python examples/anneal_sigma.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "anneal_sigma")
    _common.setup_path()

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import diffphong
    from diffphong.caches import TRACE_COUNTS
    import fitting
    from data_synth import blob, write_scene

    size, detail = (40, 2) if args.quick else (96, 3)
    schedule = (3e-3, 1e-3, 3e-4, 1e-4, 3e-5) if not args.quick else (3e-3, 3e-4, 3e-5)
    scene = {
        "image": {"width": size, "height": size, "background": [0.1, 0.1, 0.12]},
        "camera": {"eye": [0.3, 0.4, 3.2], "target": [0.0, 0.0, 0.0], "fov_y_deg": 40.0},
        "ambient_light": 0.3,
        "lights": [{"position": [2.0, 2.0, 3.0], "intensity": 3.0}],
        "attenuation_k": 1.0,
        "raster": {"mode": "soft", "sigma": schedule[0], "gamma": 1e-4, "faces_per_pixel": 8},
        "objects": [{"mesh": "blob.obj", "material": {
            "ambient": 0.3, "diffuse": [0.8, 0.5, 0.3], "specular": 0.3, "shininess": 20.0}}],
    }
    path = write_scene(args.out, scene, {"blob.obj": blob(detail, 0.15, 2, seed=1)}, "truth.json")
    truth = diffphong.load_scene(path)
    # The "photograph": the same soft model at the schedule's last, sharpest sigma. Against a
    # hard-mode target the blurred stages fit a different image model, and even the sharpest
    # stage keeps a bias of a few hundredths of the camera distance at the silhouette.
    final = eqx.tree_at(lambda s: s.raster.sigma, truth,
                        jnp.asarray(schedule[-1], truth.raster.sigma.dtype))
    target = jax.block_until_ready(diffphong.render(final))
    true_eye = np.asarray(truth.camera.eye, float)
    current = eqx.tree_at(lambda s: s.camera.eye, truth, truth.camera.eye + jnp.asarray(
        [0.35, -0.25, 0.3], truth.camera.eye.dtype))
    print(f"camera eye: truth {np.round(true_eye, 4).tolist()}, start "
          f"{np.round(np.asarray(current.camera.eye), 4).tolist()}")
    print(f"{'sigma':>8} {'iterations':>10} {'|eye - truth|':>14} {'compile s':>10} "
          f"{'renderer traces':>16}")
    rows, images = [], []
    for sigma in schedule:
        current = eqx.tree_at(lambda s: s.raster.sigma, current,
                              jnp.asarray(sigma, current.raster.sigma.dtype))
        result = fitting.fit(current, target, ["camera.eye"], rtol=1e-6, atol=1e-8)
        current = result.scene
        images.append(np.asarray(jax.block_until_ready(diffphong.render(current))))
        error = float(np.linalg.norm(np.asarray(current.camera.eye, float) - true_eye))
        traces = sum(TRACE_COUNTS.values())
        rows.append((sigma, result.iterations, error, result.compile_seconds, traces))
        print(f"{sigma:>8.0e} {result.iterations:>10d} {error:>14.2e} "
              f"{result.compile_seconds:>10.2f} {traces:>16d}")

    figure = os.path.join(args.out, "anneal_sigma.png")
    _common.image_row([target] + images, [f"target (sigma {schedule[-1]:.0e})"] + [f"sigma {r[0]:.0e}" for r in rows],
                      figure)
    print(f"wrote {figure}")
    checks = _common.Checks()
    checks.true("did the renderer trace nothing new after the first stage?",
                all(r[4] == rows[0][4] for r in rows))
    checks.below("compile seconds of the fits after the first stage",
                 max(r[3] for r in rows[1:]), 0.0)
    checks.below("|eye - truth| after annealing / at the first stage", rows[-1][2] / rows[0][2],
                 1.0)
    checks.below("|eye - truth| after annealing / camera distance",
                 rows[-1][2] / np.linalg.norm(true_eye), 1e-2)
    ok = checks.report()
    return {"rows": rows, "checks": checks.items, "ok": ok, "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
