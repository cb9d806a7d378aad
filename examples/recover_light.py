"""Recover a point light's position in 3D (and its intensity) from one image.

A blob lit by one point light with distance attenuation 1/(d + k). The light starts 30-50%
of its distance away in a random direction; shading alone (the diffuse gradient, the
highlight and the fall-off with distance) brings it back.

    python examples/recover_light.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

FREE = ("light_position", "light_intensity")


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "recover_light")
    _common.setup_path()
    import jax

    import diffphong
    import fitting
    from data_synth import blob, parameter_values, perturb_scene, write_scene

    size, detail = (48, 2) if args.quick else (128, 4)
    scene = {
        "image": {"width": size, "height": size, "background": [0.03, 0.03, 0.05]},
        "camera": {"eye": [0.0, 0.5, 3.4], "target": [0.0, 0.0, 0.0], "fov_y_deg": 42.0},
        "ambient_light": 0.15,
        "lights": [{"position": [1.6, 1.8, 2.2], "intensity": [4.0, 3.6, 3.0]}],
        "attenuation_k": 1.0,
        "objects": [{"mesh": "blob.obj", "material": {
            "ambient": 0.2, "diffuse": [0.6, 0.6, 0.65], "specular": 0.5, "shininess": 25.0}}],
    }
    path = write_scene(args.out, scene, {"blob.obj": blob(detail, 0.12, 3, seed=4)}, "truth.json")
    truth = diffphong.load_scene(path)
    target = jax.block_until_ready(diffphong.render(truth))
    start = perturb_scene(truth, FREE, np.random.default_rng(2), 0.3, 0.5)

    result = fitting.fit(start, target, list(FREE), rtol=1e-6, atol=1e-6)
    true_position = np.asarray(truth.lights[0].position, float)
    start_position = np.asarray(start.lights[0].position, float)
    fitted_position = np.asarray(result.values["light_position"], float)
    print(f"light at {np.round(true_position, 4).tolist()}; start "
          f"{np.round(start_position, 4).tolist()} "
          f"({np.linalg.norm(start_position - true_position):.3f} away)")
    print(f"{result.result} after {result.iterations} iterations: fitted "
          f"{np.round(fitted_position, 5).tolist()}, "
          f"{np.linalg.norm(fitted_position - true_position):.2e} from the truth")
    worst = _common.table(FREE, parameter_values(truth, FREE), result.values,
                          result.standard_errors)
    figure = os.path.join(args.out, "recover_light.png")
    _common.image_row([target, diffphong.render(start), diffphong.render(result.scene)],
                      ["target", "start (light moved)", "fitted"], figure)
    print(f"wrote {figure}")
    checks = _common.Checks()
    checks.true("did the fit converge?", result.success)
    checks.below("distance of the fitted light from the truth / its distance from the origin",
                 np.linalg.norm(fitted_position - true_position) / np.linalg.norm(true_position),
                 1e-4)
    checks.below("largest relative error (position, intensity)", worst, 1e-4)
    ok = checks.report()
    return {"max_relative_error": worst, "checks": checks.items, "ok": ok, "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
