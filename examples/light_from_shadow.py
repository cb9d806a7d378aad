"""Recover a point light's position from a ball's shadow on the ground, and see what the
shadow adds over shading alone.

A matte ball stands above a floor, lit by one point light; the target is rendered with soft
shadows (soft mode: the shadow's edge moves smoothly with the light, so it has a gradient)
and noise of 0.01 per pixel value. The light starts 30-50% of its distance away. Two fits of
the light's position: from the ball's pixels alone (its shading), and from the whole image
(shading and the shadow on the floor). Each reports standard errors; the shadow pins the
light down better, most of all along the line from the ball to the light, where shading
alone sees only the fall-off with distance.

    python examples/light_from_shadow.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

FREE = ("light_position",)
NOISE = 0.01


def _scene(size: int) -> dict:
    return {
        "image": {"width": size, "height": size, "background": [0.0, 0.0, 0.0]},
        "camera": {"eye": [0.0, 2.2, 3.6], "target": [0.0, -0.3, 0.0], "fov_y_deg": 45.0,
                   "near": 0.5, "far": 20.0},
        "ambient_light": 0.1,
        "lights": [{"position": [1.5, 2.5, 1.0], "intensity": 6.0}],
        "attenuation_k": 1.0,
        "shadows": {"width": 3e-4},
        "raster": {"mode": "soft", "sigma": 1e-5, "gamma": 1e-4, "faces_per_pixel": 2},
        "objects": [
            {"mesh": "ball.obj", "material": {"ambient": 0.3, "diffuse": [0.7, 0.5, 0.3],
                                              "specular": 0.0, "shininess": 1.0}},
            {"mesh": "floor.obj", "material": {"ambient": 0.3, "diffuse": 0.6,
                                               "specular": 0.0, "shininess": 1.0}}],
    }


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "light_from_shadow")
    _common.setup_path()
    import jax

    import diffphong
    import fitting
    from data_synth import perturb_scene, write_scene
    from data_synth.meshes import icosphere, plane

    size, detail = (40, 2) if args.quick else (96, 3)
    ball = icosphere(detail)
    ball = (ball[0] * 0.5, ball[1])
    floor = plane(4.0)  # in z = 0 facing +z: turned to face +y, below the ball
    floor = (floor[0][:, [0, 2, 1]] * [1.0, 1.0, -1.0] + [0.0, -0.75, 0.0], floor[1])
    path = write_scene(args.out, _scene(size), {"ball.obj": ball, "floor.obj": floor},
                       "truth.json")
    truth = diffphong.load_scene(path)
    clean = np.asarray(jax.block_until_ready(diffphong.render(truth)))
    target = clean + np.random.default_rng(0).normal(0.0, NOISE, clean.shape)
    start = perturb_scene(truth, FREE, np.random.default_rng(3), 0.3, 0.5)

    fragments = diffphong.rasterize(truth)
    owner = np.asarray(diffphong.scene_geometry(truth).face_object)[np.asarray(
        fragments.face[..., 0])]
    on_ball = np.asarray(fragments.valid[..., 0]) & (owner == 0)
    fits = {"shading alone (ball pixels)": fitting.fit(start, target, list(FREE),
                                                       masks=on_ball.astype(float)),
            "shading and shadow (all pixels)": fitting.fit(start, target, list(FREE))}
    true_position = np.asarray(truth.lights[0].position, float)
    start_position = np.asarray(start.lights[0].position, float)
    print(f"light at {np.round(true_position, 4).tolist()}; start "
          f"{np.round(start_position, 4).tolist()} "
          f"({np.linalg.norm(start_position - true_position):.3f} away); noise {NOISE} per value")
    print(f"{'fit':34s} {'x':>8s} {'y':>8s} {'z':>8s}   {'std. errors (x, y, z)':>28s}  "
          f"{'error':>7s}")
    rows = {}
    for name, result in fits.items():
        fitted = np.asarray(result.values["light_position"], float)
        se = np.asarray(result.standard_errors["light_position"], float)
        error = np.linalg.norm(fitted - true_position)
        rows[name] = (result, fitted, se, error)
        print(f"{name:34s} {fitted[0]:8.4f} {fitted[1]:8.4f} {fitted[2]:8.4f}   "
              f"{se[0]:8.2e} {se[1]:8.2e} {se[2]:8.2e}  {error:7.4f}  ({result.result}, "
              f"{result.iterations} iterations)")
    (_, _, se_alone, _), (with_shadow, fitted, se_shadow, error) = rows.values()
    gain = float(np.linalg.norm(se_alone) / np.linalg.norm(se_shadow))
    print(f"the shadow shrinks the standard errors' norm {gain:.1f} times")
    figure = os.path.join(args.out, "light_from_shadow.png")
    _common.image_row([target, diffphong.render(start), diffphong.render(with_shadow.scene)],
                      ["target (noisy)", "start (light moved)", "fitted from the shadow"],
                      figure)
    print(f"wrote {figure}")
    distance = np.linalg.norm(true_position)
    checks = _common.Checks()
    checks.true("did both fits converge?", all(r[0].success for r in rows.values()))
    checks.below("fitted light's distance from the truth / its distance from the origin "
                 "(shading and shadow)", error / distance, 1e-2)
    checks.below("that error / the norm of its standard errors (within 4 standard errors)",
                 error / np.linalg.norm(se_shadow), 4.0)
    checks.below("norm of the standard errors with the shadow / shading alone",
                 1.0 / gain, 0.8)
    ok = checks.report()
    return {"gain": gain, "error": float(error), "checks": checks.items, "ok": ok,
            "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
