"""A joint fit over several views and lights makes k and the light identifiable.

One lamp (unknown intensity, unknown attenuation constant k in 1/(d + k)) lights a known
sphere. In one image with the lamp far away, 1/(d + k) is nearly the same at every pixel, so
k trades off against the intensity: the identifiability report flags them. Photograph the
same sphere from other viewpoints with the lamp moved to other known places, some near, and
fit all images together: the same intensity and k must explain every image, the distances
differ, and both become determined. The targets carry a little Gaussian noise, as real
images do, so "determined" means a standard error well below the value.

    python examples/joint_fit.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

FREE = ("light_intensity", "attenuation_k")
NOISE = 0.005
#: (camera eye, lamp position) of each image: the first is the single-image experiment
SETUPS = [([0.0, 0.4, 3.5], [2.0, 4.0, 14.0]),
          ([3.0, 0.8, 2.0], [1.8, 0.6, 1.4]),
          ([-2.8, 1.2, 2.2], [-1.2, 1.5, 1.2]),
          ([0.5, 3.2, 1.8], [0.3, 1.9, 0.9])]


def scene_dict(size, eye, lamp) -> dict:
    return {
        "image": {"width": size, "height": size},
        "camera": {"eye": eye, "target": [0.0, 0.0, 0.0], "fov_y_deg": 42.0},
        "ambient_light": 0.1,
        "lights": [{"position": lamp, "intensity": [6.0, 5.5, 5.0]}],
        "attenuation_k": 1.5,
        "objects": [{"mesh": "sphere.obj", "material": {
            "ambient": 0.2, "diffuse": [0.7, 0.6, 0.5], "specular": 0.3, "shininess": 20.0}}],
    }


def report(name, result) -> bool:
    info = result.identifiability
    values = ", ".join(f"{v:.2e}" for v in info["singular_values"])
    cond = info["condition_number"]
    print(f"{name}: {result.result}; relative singular values [{values}], condition number "
          f"{cond if isinstance(cond, str) else f'{cond:.3g}'}")
    for item in info["unidentifiable"]:
        print(f"  unidentifiable: {item['message']}")
    if not info["unidentifiable"]:
        print("  every free parameter is identifiable")
    return bool(info["unidentifiable"])


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "joint_fit")
    _common.setup_path()
    import jax

    import diffphong
    import fitting
    from data_synth import icosphere, parameter_values, perturb_scene, write_scene

    size, detail = (40, 2) if args.quick else (96, 3)
    rng = np.random.default_rng(3)
    truths, targets = [], []
    for i, (eye, lamp) in enumerate(SETUPS):
        path = write_scene(args.out, scene_dict(size, eye, lamp),
                           {"sphere.obj": icosphere(detail)}, f"view_{i}.json")
        truths.append(diffphong.load_scene(path))
        clean = np.asarray(jax.block_until_ready(diffphong.render(truths[-1])), np.float64)
        targets.append(clean + rng.normal(0.0, NOISE, clean.shape))
    truth = parameter_values(truths[0], FREE)
    starts = [perturb_scene(t, FREE, np.random.default_rng(4), 0.3, 0.5) for t in truths]

    single = fitting.fit(starts[0], targets[0], list(FREE), rtol=1e-6, atol=1e-8)
    joint = fitting.fit(starts, targets, list(FREE), rtol=1e-6, atol=1e-8)
    print(f"truth: light_intensity {truth['light_intensity']}, attenuation_k "
          f"{truth['attenuation_k']}; noise sigma {NOISE} per pixel and channel")
    print("\none image, the lamp far away:")
    single_flagged = report("  single", single)
    _common.table(FREE, truth, single.values, single.standard_errors)
    print(f"\n{len(SETUPS)} images (other views, the lamp moved to known places) fitted jointly:")
    joint_flagged = report("  joint", joint)
    worst = _common.table(FREE, truth, joint.values, joint.standard_errors)
    k_error = abs(float(joint.values["attenuation_k"]) - truth["attenuation_k"])
    k_se = joint.standard_errors["attenuation_k"]

    figure = os.path.join(args.out, "joint_fit.png")
    _common.image_row(targets, [f"view {i}{' (the single image)' if i == 0 else ''}"
                                for i in range(len(SETUPS))], figure)
    print(f"wrote {figure}")
    checks = _common.Checks()
    checks.true("does one image (the lamp far away) leave k unidentifiable?", single_flagged)
    checks.true("does the joint fit identify every parameter?", not joint_flagged)
    if not isinstance(k_se, str):
        checks.below("joint fit: |k - truth| in standard errors", k_error / float(k_se), 4.0)
        checks.below("joint fit: standard error of k / k", float(k_se) / truth["attenuation_k"],
                     0.1)
    checks.below("joint fit: largest relative error", worst, 0.05)
    ok = checks.report()
    return {"single_flagged": single_flagged, "joint_flagged": joint_flagged,
            "max_relative_error": worst, "checks": checks.items, "ok": ok, "figure": figure}


if __name__ == "__main__":
    raise SystemExit(0 if main()["ok"] else 1)
