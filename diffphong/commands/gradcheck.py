"""`diffphong gradcheck SCENE.json [--params NAMES] [--eps E] [--tol T] [--atol A] [--mode M]`.

Prints the table of `diffphong.gradcheck.gradcheck` (autodiff against float64 central finite
differences, per parameter and element) and exits 1 if any check fails. Runs in float64: it
turns `jax_enable_x64` on before loading the scene.
"""

from __future__ import annotations

import math

from ..errors import DiffphongError


def add_arguments(p):
    p.add_argument("scene", help="scene file (JSON, see SCENE_FORMAT.md)")
    p.add_argument("--params", help="comma-separated parameter names: full names such as "
                   "objects[0].material.diffuse, last parts such as diffuse, eye, vertices, or "
                   "groups such as camera, lights[1] (default: every leaf the image depends on)")
    p.add_argument("--eps", type=float, default=1e-6,
                   help="relative finite-difference step (default 1e-6)")
    p.add_argument("--tol", type=float, default=1e-4, help="relative tolerance (default 1e-4)")
    p.add_argument("--atol", type=float, default=1e-7,
                   help="absolute tolerance on the derivative of the loss (default 1e-7)")
    p.add_argument("--mode", choices=("both", "reverse", "forward"), default="both",
                   help="autodiff to check: jax.grad (reverse), jax.jvp (forward) or both")
    p.add_argument("--max-elements", type=int, default=6,
                   help="elements checked per large leaf such as vertices (default 6)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random pixel weights")


def run(args) -> int:
    import jax

    for name in ("eps", "tol", "atol"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0) or (name == "eps" and value == 0):
            raise DiffphongError(f"--{name}: {value:g} must be a "
                                 f"{'positive' if name == 'eps' else 'non-negative'} number")
    jax.config.update("jax_enable_x64", True)  # before loading: the scene's leaves are float64
    from ..gradcheck import gradcheck
    from ..scene import load_scene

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
