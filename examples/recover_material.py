"""Recover a material (ambient, diffuse, specular, shininess) from one image of a torus.

The lights, camera, k and geometry are known; the ten material numbers start 30-50% away
from the truth. The coefficients are linear in the image, so the fitter solves them first
by linear least squares, then Levenberg-Marquardt refines them with the exponent.

    python examples/recover_material.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

FREE = ("ambient", "diffuse", "specular", "shininess")


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "recover_material")
    _common.setup_path()
    import jax

    import diffphong
    import fitting
    from data_synth import parameter_values, perturb_scene, torus, write_scene

    size, segments = (48, (24, 12)) if args.quick else (128, (64, 32))
    scene = {
        "image": {"width": size, "height": size},
        "camera": {"eye": [0.0, 2.2, 2.6], "target": [0.0, 0.0, 0.0], "fov_y_deg": 45.0},
        "ambient_light": 0.25,
        "lights": [{"position": [1.5, 3.0, 2.0], "intensity": 4.0},
                   {"position": [-2.5, 1.0, 1.0], "intensity": [0.8, 0.9, 1.2]}],
        "attenuation_k": 0.5,
        "objects": [{"mesh": "torus.obj", "material": {
            "ambient": [0.2, 0.15, 0.3], "diffuse": [0.3, 0.55, 0.8],
            "specular": [0.6, 0.6, 0.5], "shininess": 45.0}}],
    }
    mesh = torus(1.0, 0.4, *segments)
    # tip the torus (it lies in z = 0) towards the camera so that its hole shows
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    path = write_scene(args.out, scene, {"torus.obj": (mesh[0] @ tilt.T, mesh[1])}, "truth.json")
    truth = diffphong.load_scene(path)
    target = jax.block_until_ready(diffphong.render(truth))
    start = perturb_scene(truth, FREE, np.random.default_rng(1), 0.3, 0.5)

    result = fitting.fit(start, target, list(FREE), rtol=1e-6, atol=1e-6)
    print(f"{truth.num_faces} faces, {size}x{size}: {result.result} after {result.iterations} "
          f"iterations, rms residual {result.start_residual:.2e} -> {result.residual:.2e} "
          f"({result.wall_seconds:.1f} s, {result.compile_seconds:.1f} s of it compiling)")
    worst = _common.table(FREE, parameter_values(truth, FREE), result.values,
                          result.standard_errors)
    figure = os.path.join(args.out, "recover_material.png")
    _common.image_row([target, diffphong.render(start), diffphong.render(result.scene)],
                      ["target", "start (30-50% off)", "fitted"], figure)
    print(f"wrote {figure}")
    checks = _common.Checks()
    checks.true("did the fit converge?", result.success)
    checks.below("largest relative error of a material parameter", worst, 1e-4)
    ok = checks.report()
    return {"max_relative_error": worst, "iterations": result.iterations,
            "checks": checks.items, "ok": ok, "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
