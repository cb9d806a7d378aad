"""Fit an image that Mitsuba 3 rendered of a ball on the ground: both reflectances and the light.

Mitsuba (llvm_ad_rgb, `direct` integrator, box filter) renders a diffuse ball resting on a
diffuse ground plane under a point light; the ball shadows the ground and its own far side.
SCENE_FORMAT.md ("Matching a physically based renderer") maps that onto this model with
shadows on: diffuse = rho, intensity = I / pi, attenuation {"quadratic": 1}, no specular or
ambient term, the same vertex normals (PLY files that both renderers read), supersampling for
the pixel filter, and the page's hard shadow rays. From a start 15-30% off, the fitter
recovers the ball's and the ground's reflectance (six numbers) and the light's position
(three), with the light's visibility recomputed at every step. The same fit without shadows
cannot explain the dark shadow on the ground: the script measures how far it misses.

    python examples/fit_mitsuba_shadow.py [--quick] [--out DIR]

Mitsuba is optional: pip install -e ".[bench]", and an LLVM of version 19 or later
(Debian: apt-get install -y libllvm19).
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

BALL = (0.7, 0.45, 0.25)                # reflectances: the ball, the ground
GROUND = (0.35, 0.5, 0.6)
LIGHT = (-1.4, 2.6, -0.3)
INTENSITY = 25.0                        # Mitsuba's point light (ours: 25 / pi)
RADIUS = 0.5
EYE, LOOK_AT, FOV = (0.0, 1.7, 3.2), (0.0, 0.25, 0.0), 45.0
#: start = truth * factor: the ball's reflectance, the ground's, then the light's x, y, z
START_FACTORS = (1.3, 0.75, 1.2, 0.8, 1.25, 0.85, 1.2, 0.85, 1.15)
SUBDIVISIONS = 3                        # the ball: 1,280 faces
SPP = 256
LIMIT = 0.01                            # the targets: 1% per channel, 1% of the distance


def _meshes():
    """The ball (its lowest vertex on the ground) and the ground (a 5 x 5 square, y = 0,
    facing +y: two triangles)."""
    from data_synth.meshes import icosphere, plane

    vertices, faces = icosphere(SUBDIVISIONS, RADIUS)
    vertices = vertices - [0.0, vertices[:, 1].min(), 0.0]
    ground, ground_faces = plane(5.0)
    ground = ground[:, [0, 2, 1]] * [1.0, 1.0, -1.0]  # (x, y, 0) -> (x, 0, -y): a rotation
    return {"ball.ply": (vertices, faces), "ground.ply": (ground, ground_faces)}


def _start(scene):
    import equinox as eqx
    import jax.numpy as jnp

    f = np.asarray(START_FACTORS)
    get = lambda s: (s.objects[0].material.diffuse, s.objects[1].material.diffuse,  # noqa: E731
                     s.lights[0].position)
    return eqx.tree_at(get, scene, tuple(x * jnp.asarray(k, x.dtype) for x, k in zip(
        get(scene), (f[:3], f[3:6], f[6:]))))


def render_target(folder: str, side: int):
    """Writes the meshes and Mitsuba's image of them (side x side) into `folder`; returns the
    image and the seconds Mitsuba took."""
    from diffphong import mitsuba

    os.makedirs(folder, exist_ok=True)
    for name, mesh in _meshes().items():
        mitsuba.write_ply(os.path.join(folder, name), *mesh)
    t0 = time.perf_counter()
    target = mitsuba.render_target(
        [(os.path.join(folder, "ball.ply"), BALL), (os.path.join(folder, "ground.ply"), GROUND)],
        light_position=LIGHT, intensity=INTENSITY, eye=EYE, target=LOOK_AT, fov_y_deg=FOV,
        width=side, height=side, spp=SPP)
    return target, time.perf_counter() - t0


def fit_case(folder: str, target, side: int, supersampling: int, shadows: bool) -> dict:
    """Fits both reflectances and the light position from the start, this model with or
    without shadows; returns the errors and the images."""
    import diffphong
    import fitting
    from diffphong import mitsuba

    scene_path = os.path.join(folder, f"scene_{'shadows' if shadows else 'plain'}.json")
    with open(scene_path, "w") as fh:
        json.dump(mitsuba.matching_scene(
            [("ball.ply", BALL), ("ground.ply", GROUND)], light_position=LIGHT,
            intensity=INTENSITY, eye=EYE, target=LOOK_AT, fov_y_deg=FOV, width=side,
            height=side, supersampling=supersampling, shadows=shadows), fh, indent=1)
    scene = diffphong.load_scene(scene_path)
    at_truth = np.asarray(diffphong.render(scene))
    start = _start(scene)
    result = fitting.fit(start, target, "diffuse,light_position")
    rho = [np.asarray(o.material.diffuse, np.float64) for o in result.scene.objects]
    light = np.asarray(result.scene.lights[0].position, np.float64)
    errors = {"ball": np.abs(rho[0] / BALL - 1.0), "ground": np.abs(rho[1] / GROUND - 1.0)}
    light_error = float(np.linalg.norm(light - LIGHT) / np.linalg.norm(LIGHT))
    fitted = np.asarray(diffphong.render(result.scene))
    label = "shadows on " if shadows else "shadows off"
    print(f"{label} {side}x{side} n={supersampling}: fit {result.result} in "
          f"{result.iterations} steps, {result.wall_seconds:5.1f} s "
          f"(compiling {result.compile_seconds:4.1f} s); rms residual {result.residual:.2e}")
    for name, value in zip(("ball", "ground"), rho):
        print(f"{'':12s}{name:6s} rho {np.array2string(value, precision=4)} (errors "
              f"{np.array2string(100 * errors[name], precision=2)} %)")
    print(f"{'':12s}light {np.array2string(light, precision=4)} ({100 * light_error:.2f} % of "
          f"its distance)")
    # this model at the truth against Mitsuba: how well the two agree before any fitting
    lit = at_truth.mean(-1) > 0.05 * at_truth.mean(-1).max()
    ratio = float(target.mean(-1)[lit].sum() / at_truth.mean(-1)[lit].sum())
    print(f"{'':12s}at the truth: Mitsuba / model = {ratio:.5f} on the lit pixels, rms "
          f"difference {float(np.sqrt(np.mean((at_truth - target) ** 2))):.2e}")
    return {"shadows": shadows, "side": side, "supersampling": supersampling,
            "rho_error": max(float(e.max()) for e in errors.values()),
            "ball_error": errors["ball"], "ground_error": errors["ground"],
            "light_error": light_error, "result": result.result, "iterations": result.iterations,
            "residual": result.residual, "seconds": result.wall_seconds,
            "truth_ratio": ratio, "start": np.asarray(diffphong.render(start)),
            "fitted": fitted}


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "fit_mitsuba_shadow")
    _common.setup_path()
    missing = _common.mitsuba_missing()
    if missing is not None:
        return missing
    side, supersampling = (64, 4) if args.quick else (96, 6)
    folder = os.path.join(args.out, f"ball{side}")
    target, seconds = render_target(folder, side)
    print(f"Mitsuba: ball on the ground, {side}x{side}, {SPP} samples a pixel, {seconds:.1f} s")
    cases = [fit_case(folder, target, side, supersampling, shadows) for shadows in (True, False)]
    on, off = cases
    figure = os.path.join(args.out, "fit_mitsuba_shadow.png")
    _common.image_grid(
        [target, on["start"], on["fitted"], 0.5 + 10 * (on["fitted"] - target),
         off["fitted"], 0.5 + 10 * (off["fitted"] - target)],
        ["Mitsuba (target)", "start", "fitted, shadows on", "10 x (fitted - Mitsuba) + 0.5",
         "fitted, shadows off", "10 x (fitted - Mitsuba) + 0.5"], figure, columns=3, scale=2.4)
    print(f"wrote {figure}")
    checks = _common.Checks()
    checks.true("shadows on: did the fit converge?", on["result"] == "successful")
    checks.below("shadows on: largest relative error of the ball's reflectance",
                 float(np.max(on["ball_error"])), LIMIT)
    checks.below("shadows on: largest relative error of the ground's reflectance",
                 float(np.max(on["ground_error"])), LIMIT)
    checks.below("shadows on: light position error / its distance", on["light_error"], LIMIT)
    # without shadows the model cannot explain the image: the fit misses the targets
    checks.true("shadows off: does the fit miss a 1% target by 10 times or more?",
                max(off["rho_error"], off["light_error"]) >= 10 * LIMIT)
    ok = checks.report()
    return {"cases": [{k: v for k, v in c.items() if k not in ("start", "fitted")}
                      for c in cases], "checks": checks.items, "ok": ok, "figure": figure,
            "mitsuba_seconds": seconds}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
