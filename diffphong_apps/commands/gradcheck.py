"""`diffphong gradcheck SCENE.json [--params NAMES] [--eps E] [--tol T] [--atol A] [--mode M]`.

Prints the table of `diffphong.gradcheck.gradcheck` (autodiff against float64 central finite
differences, per parameter and element) and exits 1 if any check fails. Runs in float64: it
turns `jax_enable_x64` on before loading the scene.
"""

from __future__ import annotations

import math

from diffphong.errors import DiffphongError


def run(args) -> int:
    import jax

    for name in ("eps", "tol", "atol"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0) or (name == "eps" and value == 0):
            raise DiffphongError(f"--{name}: {value:g} must be a "
                                 f"{'positive' if name == 'eps' else 'non-negative'} number")
    jax.config.update("jax_enable_x64", True)  # before loading: the scene's leaves are float64
    from diffphong.gradcheck import gradcheck
    from diffphong.scene import load_scene

    scene = load_scene(args.scene)
    params = None
    if args.params:
        params = [n.strip() for n in args.params.split(",") if n.strip()]
        if not params:
            raise DiffphongError(f"--params: {args.params!r} names no parameter")
    report = gradcheck(scene, params=params, eps=args.eps, mode=args.mode, rtol=args.tol,
                       atol=args.atol, max_elements=args.max_elements, seed=args.seed)
    print(report.table())
    return 0 if report.ok else 1
