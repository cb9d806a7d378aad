"""Recover a camera position from a target image with the soft rasterizer's gradients.

A tilted torus and a sphere, seen from a camera whose eye is perturbed by about 0.5 units.
Only the soft rasterizer gives the eye a gradient through the silhouettes (in hard mode a
pixel's face changes discontinuously), so the fit runs in soft mode and anneals sigma from
blurry (gradients from far away) to the target's sharp value (an exact answer). Each step is a
Levenberg-Marquardt step on the pixel residuals, with the 3-column Jacobian from jax.jacfwd;
sigma is an array leaf, so annealing it never recompiles.

    python examples/fit_camera.py [--quick] [--out DIR]

Prints |eye - truth| per step; writes DIR/fit_camera.png (target | start | fitted).
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

TRUE_EYE = (0.4, 0.7, 3.3)
START_OFFSET = (0.3, -0.25, 0.35)
FINAL_SIGMA = 1e-4


def _scene_dict(size: int, sigma: float) -> dict:
    return {
        "image": {"width": size, "height": size * 3 // 4, "background": [0.05, 0.05, 0.08]},
        "camera": {"eye": list(TRUE_EYE), "target": [0.0, 0.0, 0.0], "fov_y_deg": 45.0,
                   "near": 0.1, "far": 20.0},
        "ambient_light": 0.4,
        "lights": [{"position": [2.0, 3.0, 4.0], "intensity": 2.0}],
        "attenuation_k": 1.0,
        "raster": {"mode": "soft", "sigma": sigma, "gamma": 1e-3, "faces_per_pixel": 8},
        "objects": [
            {"mesh": "torus.obj", "material": {"ambient": 0.6, "diffuse": [0.9, 0.5, 0.2],
                                               "specular": 0.0, "shininess": 1.0}},
            {"mesh": "sphere.obj", "material": {"ambient": 0.6, "diffuse": [0.2, 0.5, 0.9],
                                                "specular": 0.0, "shininess": 1.0}},
        ],
    }


def _meshes(detail: int):
    from data_synth.meshes import icosphere, torus

    tv, tf = torus(0.8, 0.25, 12 * detail, 6 * detail)
    c, s = np.cos(np.radians(55)), np.sin(np.radians(55))
    tv = tv @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T  # tilted about x
    sv, sf = icosphere(detail, 0.35)
    return {"torus.obj": (tv, tf), "sphere.obj": (sv + [0.9, 0.5, -0.4], sf)}


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "fit_camera")
    _common.setup_path()
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import diffphong
    from diffphong.mesh import save_obj
    from diffphong.raster import Capacities

    size, detail = (48, 2) if args.quick else (128, 3)
    schedule = ((1e-3, 4), (3e-4, 6), (FINAL_SIGMA, 10))
    for name, (v, f) in _meshes(detail).items():
        save_obj(os.path.join(args.out, name), v, f)
    truth = diffphong.scene_from_dict(_scene_dict(size, FINAL_SIGMA),
                                      os.path.join(args.out, "scene.json"))
    target = jax.block_until_ready(diffphong.render(truth))
    true_eye = np.asarray(TRUE_EYE)
    # capacities fixed and generous: a traced render cannot grow them as the eye moves
    caps = Capacities(pairs=1 << 16, per_tile=1024)

    def residuals(eye, scene):
        return (diffphong.render(eqx.tree_at(lambda s: s.camera.eye, scene, eye), caps)
                - target).ravel()

    @eqx.filter_jit
    def linearized(eye, scene):
        r = residuals(eye, scene)
        jac = jax.jacfwd(residuals)(eye, scene)  # (pixels, 3): three forward passes
        return 0.5 * r @ r, jac.T @ jac, jac.T @ r

    eye = jnp.asarray(true_eye + START_OFFSET, target.dtype)
    start_eye = np.asarray(eye)
    scene = truth
    print(f"true eye {true_eye.tolist()}, start {np.round(start_eye, 4).tolist()}")
    print(f"{'step':>4} {'sigma':>8} {'loss':>11} {'|eye - truth|':>14}")
    step, damping = 0, 1.0
    for sigma, iterations in schedule:
        scene = eqx.tree_at(lambda s: s.raster.sigma, scene, jnp.asarray(sigma, target.dtype))
        loss, jtj, jtr = linearized(eye, scene)
        for _ in range(iterations):
            # Levenberg-Marquardt: shrink the damping after a good step, grow it after a bad one
            for _ in range(10):
                delta = jnp.linalg.solve(jtj + damping * jnp.diag(jnp.diag(jtj) + 1e-12), -jtr)
                trial = linearized(eye + delta, scene)
                if trial[0] < loss:
                    eye, (loss, jtj, jtr) = eye + delta, trial
                    damping = max(damping / 3, 1e-7)
                    break
                damping *= 4
            step += 1
            error = float(np.linalg.norm(np.asarray(eye, float) - true_eye))
            print(f"{step:>4} {sigma:>8.0e} {float(loss):>11.4e} {error:>14.3e}")
    final_error = float(np.linalg.norm(np.asarray(eye, float) - true_eye))
    print(f"final |eye - truth| = {final_error:.3e} (start {np.linalg.norm(START_OFFSET):.3f})")

    start_image = diffphong.render(eqx.tree_at(lambda s: s.camera.eye, truth,
                                               jnp.asarray(start_eye, target.dtype)))
    fitted_image = diffphong.render(eqx.tree_at(lambda s: s.camera.eye, truth, eye))
    figure = os.path.join(args.out, "fit_camera.png")
    _common.image_row([target, start_image, fitted_image], ["target", "start", "fitted"], figure)
    print(f"wrote {figure}")
    checks = _common.Checks()
    checks.below("final |eye - truth|", final_error, 1e-3)
    ok = checks.report()
    return {"final_error": final_error, "steps": step, "checks": checks.items, "ok": ok,
            "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
