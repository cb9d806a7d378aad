"""Recover a 64 x 64 diffuse texture, the specular coefficient, the exponent and the light's
position from four views of a ball, with a standard error for every texel.

The ball carries a smooth random albedo; four cameras look at it from around, one point light
shines on it. The fit starts from a uniform grey texture, the light 0.6 away (15% of its
distance) and the specular numbers a third off. 12,288 texels plus 7 numbers are solved by
`fitting.fit`, which uses the texture's structure (`fitting.texels`: texels in closed form,
Levenberg-Marquardt on the rest). Two fits:

- noise-free: every seen texel within 1e-3 of the truth (relative);
- Gaussian noise of sigma 0.01: the 95% intervals of the texels hold the truth for 90-99%
  of them.

Texels that no weighted pixel determines (the ball's unlit side, its poles seen grazing)
are reported in the unseen mask and keep the start's grey: nothing is invented for them.
The picture shows truth, fit, error, standard error and the mask.

    python examples/recover_texture.py [--quick] [--out DIR]
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

FREE = "diffuse,specular,shininess,light_position"
NOISE = 0.01
Z95 = 1.959963984540054


def _fit(scenes, targets):
    import fitting

    result = fitting.fit(scenes, targets, FREE)
    key = "objects[0].diffuse"
    return result, result.values[key], result.standard_errors[key], result.unseen[key]


def main(argv=None) -> dict:
    args = _common.parse(__doc__.splitlines()[0], argv, "recover_texture")
    _common.setup_path()
    import diffphong
    from data_synth.textures import (BALL_LIGHT, BALL_SHININESS, BALL_SPECULAR, textured_ball)

    size, texture_size = (96, 16) if args.quick else (256, 64)
    truths, starts, truth = textured_ball(args.out, size=size, texture_size=texture_size)
    load = lambda name, k: diffphong.load_scene(os.path.join(args.out, f"{name}_{k}.json"))  # noqa: E731
    scenes = [load("start", k) for k in range(len(starts))]
    clean = [np.asarray(diffphong.render(load("truth", k))) for k in range(len(truths))]
    rng = np.random.default_rng(0)
    noisy = [t + rng.normal(0.0, NOISE, t.shape) for t in clean]

    _fit(scenes, clean)  # compiles: the fits below are timed after compilation
    result, fitted, se, unseen = _fit(scenes, clean)
    seen = ~unseen
    rel = np.abs(fitted - truth)[seen] / truth[seen]
    print(f"noise-free: {result.iterations + result.coarse_iterations} steps, "
          f"{result.wall_seconds:.2f} s (after compilation), {int(seen.sum())} of "
          f"{seen.size} texel values seen, largest relative error {rel.max():.2e}")
    truth_values = {"specular": [BALL_SPECULAR] * 3, "shininess": BALL_SHININESS,
                    "light_position": list(BALL_LIGHT)}
    worst = _common.table(["specular", "shininess", "light_position"], truth_values,
                          result.values, result.standard_errors)

    noisy_result, noisy_fit, noisy_se, noisy_unseen = _fit(scenes, noisy)
    noisy_seen = ~noisy_unseen
    inside = np.abs(noisy_fit - truth)[noisy_seen] <= Z95 * noisy_se[noisy_seen]
    coverage = float(np.mean(inside))
    print(f"noise {NOISE}: {noisy_result.wall_seconds:.2f} s, the 95% intervals hold the truth "
          f"for {100 * coverage:.1f}% of {int(noisy_seen.sum())} seen texel values; median "
          f"standard error {np.median(noisy_se[noisy_seen]):.2e}")

    figure = os.path.join(args.out, "recover_texture.png")
    error = np.where(noisy_unseen, 0.0, np.abs(noisy_fit - truth))
    se_image = np.where(noisy_unseen, 0.0, noisy_se)
    scale = 5.0 * float(np.median(noisy_se[noisy_seen])) if noisy_seen.any() else 1.0
    _common.image_row(
        [truth, noisy_fit, error / (3 * scale), se_image / scale, unseen.astype(float)],
        ["truth (64x64 texels)" if not args.quick else "truth", f"fitted (noise {NOISE})",
         f"|error| (white: {3 * scale:.2g})", f"standard error (white: {scale:.2g})",
         "unseen (white)"], figure)
    print(f"wrote {figure}")

    checks = _common.Checks()
    checks.below("noise-free: largest relative error of a seen texel", rel.max(), 1e-3)
    checks.below("noise-free: largest relative error of specular, shininess, light", worst,
                 1e-3)
    checks.true("noise 0.01: 95% intervals hold 90-99% of the seen texels?",
                0.90 <= coverage <= 0.99)
    checks.true("unseen texels keep the start value?",
                bool(np.all(fitted[unseen] == 0.5)))
    if not args.quick:
        checks.below("noise-free fit, seconds after compilation (2 cores)", result.wall_seconds,
                     10.0)
    ok = checks.report()
    return {"relative_error": float(rel.max()), "coverage": coverage, "checks": checks.items,
            "ok": ok, "figure": figure, "seconds": result.wall_seconds,
            "seen": int(seen.sum())}


if __name__ == "__main__":
    sys.exit(0 if main()["ok"] else 1)
