"""Fit an image that Mitsuba 3 rendered: recover the reflectance and the light's position.

Mitsuba (llvm_ad_rgb, `direct` integrator, box filter, 256 samples a pixel) renders a diffuse
mesh under a point light. SCENE_FORMAT.md ("Matching a physically based renderer") maps that
onto this model: diffuse = rho, intensity = I / pi, attenuation {"quadratic": 1}, no specular
or ambient term, the same vertex normals (a PLY that both renderers read) and supersampling
for the pixel filter. From a start 15-30% off, the fitter recovers the three reflectance
numbers and the light position, on an icosphere and on a potato-shaped blob (its radius
varies by +-30%), at 96x96 and 256x256 (--quick: 96x96 only).

What this fit leaves out: shadows (examples/fit_mitsuba_shadow.py turns them on, for a ball
on the ground). On a smooth-shaded mesh Mitsuba's shadow rays see the
flat faces, so the band along the terminator where a face turns from the light while its
interpolated normal does not is dark in Mitsuba's image and lit in ours; the script prints
how much of the image that is and how it biases the fit.

    python examples/fit_mitsuba.py [--quick] [--out DIR]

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

REFLECTANCE = (0.6, 0.45, 0.3)
LIGHT = (2.0, 2.0, 3.0)
INTENSITY = 10.0                        # Mitsuba's point light (ours: 10 / pi)
#: start = truth * factor: reflectance per channel, then the light's x, y, z
START_FACTORS = (1.3, 0.75, 1.2, 1.2, 0.85, 1.15)
SUPERSAMPLING = 8                       # 64 samples a pixel for Mitsuba's box filter
SUBDIVISIONS = 4                        # 5,120 faces
SPP = 256
LIMIT = 0.01                            # the targets: 1% per channel, 1% of the distance


def _meshes():
    from data_synth.meshes import blob, icosphere

    return {"icosphere": icosphere(SUBDIVISIONS),
            "blob": blob(SUBDIVISIONS, amplitude=0.3, frequency=3.0, seed=1)}


def _start(scene):
    import equinox as eqx
    import jax.numpy as jnp

    f = np.asarray(START_FACTORS)
    return eqx.tree_at(lambda s: (s.objects[0].material.diffuse, s.lights[0].position), scene,
                       (scene.objects[0].material.diffuse * jnp.asarray(f[:3]),
                        scene.lights[0].position * jnp.asarray(f[3:])))


def fit_case(folder: str, name: str, mesh, side: int, supersampling: int = SUPERSAMPLING,
             mask_terminator: bool = False) -> dict:
    """Renders Mitsuba's target of `mesh` at side x side, fits diffuse and light_position from
    the start, and returns the errors, the images and the terminator's share. With
    `mask_terminator` (a diagnostic: the mask comes from the truth) the dim terminator pixels
    get weight 0, which measures what the missing shadows cost the fit."""
    import diffphong
    import fitting
    from diffphong import mitsuba

    os.makedirs(folder, exist_ok=True)
    mitsuba.write_ply(os.path.join(folder, "mesh.ply"), *mesh)
    truth = dict(reflectance=REFLECTANCE, light_position=LIGHT, intensity=INTENSITY)
    t0 = time.perf_counter()
    target = mitsuba.render_target(os.path.join(folder, "mesh.ply"), width=side, height=side,
                                   spp=SPP, **truth)
    mitsuba_seconds = time.perf_counter() - t0
    diffphong.write_image(os.path.join(folder, "target.exr"), target)
    scene_path = os.path.join(folder, "scene.json")
    with open(scene_path, "w") as fh:
        json.dump(mitsuba.matching_scene("mesh.ply", width=side, height=side,
                                         supersampling=supersampling, **truth), fh, indent=1)
    scene = diffphong.load_scene(scene_path)
    model = np.asarray(diffphong.render(scene))  # this model at the truth
    # the terminator: pixels that this model lights dimly (below 1% of the brightest), where
    # Mitsuba's shadow rays hit the mesh's own flat faces
    brightness, seen = model.mean(-1), target.mean(-1)
    dim = (brightness > 0) & (brightness < 0.01 * brightness.max())
    lit = brightness >= 0.1 * brightness.max()
    start = _start(scene)
    result = fitting.fit(start, target, "diffuse,light_position",
                         masks=(~dim).astype(np.float32) if mask_terminator else None)
    rho = np.asarray(result.scene.objects[0].material.diffuse, np.float64)
    light = np.asarray(result.scene.lights[0].position, np.float64)
    rho_error = np.abs(rho / np.asarray(REFLECTANCE) - 1.0)
    light_error = float(np.linalg.norm(light - LIGHT) / np.linalg.norm(LIGHT))
    masked = ", terminator masked" if mask_terminator else ""
    print(f"{name:9s} {side:3d}x{side:<3d} n={supersampling}{masked}: Mitsuba {mitsuba_seconds:4.1f} s, "
          f"fit {result.result} in {result.iterations} steps, {result.wall_seconds:5.1f} s; "
          f"rho {np.array2string(rho, precision=4)} (errors "
          f"{np.array2string(100 * rho_error, precision=2)} %), light "
          f"{np.array2string(light, precision=4)} ({100 * light_error:.2f} % of its distance); "
          f"rms residual {result.residual:.2e}")
    print(f"{'':9s} at the truth: Mitsuba / model = {seen[lit].sum() / brightness[lit].sum():.5f} "
          f"on the well-lit pixels, {seen[dim].sum() / brightness[dim].sum():.3f} on the "
          f"{int(dim.sum())} dim terminator pixels ({100 * dim.mean():.1f} % of the image)")
    return {"name": name, "side": side, "supersampling": supersampling,
            "mask_terminator": mask_terminator,
            "rho_error": rho_error, "light_error": light_error, "result": result.result,
            "residual": result.residual, "target": target, "start": np.asarray(
                diffphong.render(start)), "fitted": np.asarray(diffphong.render(result.scene)),
            "lit_ratio": float(seen[lit].sum() / brightness[lit].sum()),
            "seconds": result.wall_seconds, "mitsuba_seconds": mitsuba_seconds}


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "fit_mitsuba")
    _common.setup_path()
    missing = _common.mitsuba_missing()
    if missing is not None:
        return missing
    sides = (96,) if args.quick else (96, 256)
    cases = [fit_case(os.path.join(args.out, f"{name}{side}"), name, mesh, side)
             for side in sides for name, mesh in _meshes().items()]
    if not args.quick:
        sphere = _meshes()["icosphere"]
        # what the box filter's average is worth: the same fits with 1 and 4 samples a side
        for n in (1, 4):
            cases.append(fit_case(os.path.join(args.out, f"icosphere96_n{n}"), "icosphere",
                                  sphere, 96, supersampling=n))
        # what the missing shadows cost: the terminator's pixels left out
        cases.append(fit_case(os.path.join(args.out, "icosphere256_masked"), "icosphere",
                              sphere, 256, mask_terminator=True))
    figure = os.path.join(args.out, "fit_mitsuba.png")
    images, titles = [], []
    for c in cases[:2 * len(sides)]:
        label = f"{c['name']} {c['side']}"
        images += [c["target"], c["start"], c["fitted"], 0.5 + 10 * (c["fitted"] - c["target"])]
        titles += [f"Mitsuba: {label}", "start", "fitted", "10 x (fitted - Mitsuba) + 0.5"]
    _common.image_grid(images, titles, figure, columns=4)
    print(f"wrote {figure}")
    checks = _common.Checks()
    for c in cases:
        if c["supersampling"] != SUPERSAMPLING or c["mask_terminator"]:
            continue  # the diagnostics: they measure, they claim nothing
        label = f"{c['name']} {c['side']}x{c['side']}"
        checks.true(f"{label}: did the fit converge?", c["result"] == "successful")
        checks.below(f"{label}: largest relative error of the reflectance",
                     float(np.max(c["rho_error"])), LIMIT)
        checks.below(f"{label}: light position error / its distance", c["light_error"], LIMIT)
    ok = checks.report()
    return {"cases": [{k: v for k, v in c.items() if k not in ("target", "start", "fitted")}
                      for c in cases], "checks": checks.items, "ok": ok, "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
