"""The command line's arguments, command by command: what `diffphong --help` shows.

This module imports nothing but the standard library, so that building the parser (and
`--help`) costs no JAX import; each command's module (`commands/<name>.py`, its `run`) is
imported only when the command runs. Choices that the renderer also defines (shading modes,
mesh kinds, solvers, bench families) are written out here; `tests/test_layers.py` checks
that they equal the library's.
"""

from __future__ import annotations

import argparse

SHADINGS = ("phong", "gouraud", "flat")
RASTER_MODES = ("hard", "soft")
SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs")
MESH_KINDS = ("icosphere", "uv_sphere", "blob", "torus", "cube", "plane")
BENCH_FAMILIES = ("speed_error", "scaling", "model", "mitsuba", "profile", "ops", "fitting",
                  "mitsuba_fit", "sizes", "fit_target", "shadows", "textures")

#: command -> one line of help (the order of `diffphong --help`)
COMMANDS = {
    "render": "render a scene file to an image",
    "fit": "fit named parameters of a scene to target images",
    "fit-batch": "fit every scene of a dataset folder (batched, sharded across devices)",
    "synth": "write a dataset of random synthetic scenes with ground truth",
    "gradcheck": "compare autodiff gradients with float64 finite differences",
    "bench": "run the benchmarks (speed against error, scaling, peers)",
    "demo": "render a synthetic scene, perturb it, fit it back, report",
}

FIT_EPILOG = """\
MORE_TARGETS: each is either SCENE2.json=TARGET2.exr, another view or lighting setup of the
same object with its own scene file (free parameters with the same name are shared by all
scenes; their start values come from SCENE.json), or a plain image, another exposure of
SCENE.json itself (same camera and lights) fitted jointly.

NAMES: comma-separated ambient, diffuse, specular, shininess, attenuation_k, light_position,
light_intensity, ambient_light, attenuation_constant, attenuation_linear,
attenuation_quadratic (each: that parameter of every object or light), or one of
them: objects[I].diffuse, lights[I].position, lights[I].intensity; camera.eye,
camera.target, camera.fov_y_deg in soft raster mode.

Writes FITTED.json (the fitted scene with a "fit" section: values, standard_errors, iterations,
residual, wall_seconds, compile_seconds, solver, result, identifiability) and a PNG of
target | fit | |fit - target| (scaled so that its largest value is white) side by side, one
row per view. Progress (one line per solver step) goes to stderr. A fit that ends
unidentifiable or at --max-steps is written with its result and a warning line; bad input or
a non-finite solve is one error line, exit status 2, and no file is written or changed.
"""


def render(p):
    p.add_argument("scene", help="scene file (JSON, see SCENE_FORMAT.md)")
    p.add_argument("-o", "--output", required=True,
                   help="output image (.exr/.hdr/.tif linear, .png/.jpg sRGB)")
    p.add_argument("--shading", choices=SHADINGS, help="override the scene's shading mode")
    p.add_argument("--width", type=int, help="override the image width")
    p.add_argument("--height", type=int, help="override the image height")
    p.add_argument("--mode", choices=RASTER_MODES, help="override raster.mode")


def fit(p):
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = FIT_EPILOG
    p.add_argument("scene", help="scene file with the start values (JSON, SCENE_FORMAT.md)")
    p.add_argument("target", help="target image of SCENE (.exr/.hdr/.tif linear, .png/.jpg sRGB)")
    p.add_argument("more", nargs="*", metavar="MORE_TARGETS",
                   help="SCENE2.json=TARGET2.exr pairs or more images of SCENE (see below)")
    p.add_argument("--free", required=True, metavar="NAMES", help="parameters to fit")
    p.add_argument("-o", "--output", required=True, metavar="FITTED.json",
                   help="fitted scene file to write")
    p.add_argument("--solver", default="lm", choices=SOLVERS,
                   help="optimistix solver (default lm: Levenberg-Marquardt)")
    p.add_argument("--max-steps", type=int, default=100, metavar="N",
                   help="solver steps at most (default 100)")
    p.add_argument("--mask", metavar="MASK.png",
                   help="fit only pixels where the mask is > 0.5 (white); applies to every view")
    p.add_argument("--multistart", type=int, default=0, metavar="N",
                   help="N more random starts over shininess and light positions (default 0)")
    p.add_argument("--seed", type=int, default=0, help="random seed of --multistart (default 0)")
    p.add_argument("--preview", metavar="PATH.png",
                   help="where to write the side-by-side PNG (default: FITTED.png)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def fit_batch(p):
    p.add_argument("dataset", help="dataset folder (index.json, or X.json + X.exr pairs)")
    p.add_argument("--free", help="comma-separated parameters to fit (default: the "
                                  "dataset index's \"free\")")
    p.add_argument("-o", "--output", required=True, help="results folder (created)")
    p.add_argument("--batch-size", type=int, default=64,
                   help="problems per compiled call (default 64; rounded up to a multiple "
                        "of the device count)")
    p.add_argument("--solver", default="lm", help="lm (default), gauss-newton, dogleg, bfgs")
    p.add_argument("--max-steps", type=int, default=100, help="solver steps (default 100)")
    p.add_argument("--limit", type=int, help="fit only the first LIMIT problems")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no table")
    p.add_argument("--distributed", action="store_true",
                   help="run under jax.distributed (every process runs this same command); "
                        "coordinator from --coordinator/--num-processes/--process-id, the "
                        "DIFFPHONG_* variables, or the cluster's own (SLURM...)")
    p.add_argument("--coordinator", help="host:port of process 0 (with --distributed)")
    p.add_argument("--num-processes", type=int, help="number of processes (with --distributed)")
    p.add_argument("--process-id", type=int, help="this process's id (with --distributed)")


def synth(p):
    p.add_argument("outdir", help="output folder (created; its parent must exist)")
    p.add_argument("--count", type=int, default=10, help="number of scenes (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the whole dataset (default 0)")
    p.add_argument("--size", default="64x48", help="image size WxH (default 64x48)")
    p.add_argument("--mesh", choices=MESH_KINDS,
                   help="one mesh kind for every scene (default: icosphere, blob or torus)")
    p.add_argument("--lights", default="1", help="lights per scene: N or LOW-HIGH (default 1)")
    p.add_argument("--no-attenuation", action="store_true",
                   help="write scenes with attenuation_k null")
    p.add_argument("--detail", type=int, default=3,
                   help="mesh detail (icosphere subdivisions; default 3, 1280 faces)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--textured", nargs="?", const="noise", choices=("noise", "checkers"),
                   help="give each object a procedural diffuse texture and spherical texture "
                   "coordinates: smooth noise (the default kind) or checkers")
    p.add_argument("--texture-size", type=int, default=64,
                   help="texels per side of --textured's textures (default 64)")


def gradcheck(p):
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


def bench(p):
    p.add_argument("--quick", action="store_true",
                   help="small sizes and few repeats (about a minute): checks that it runs")
    p.add_argument("--out", default="bench_out", help="output folder (default bench_out/)")
    p.add_argument("--only", default="",
                   help="comma-separated families to run (default all): "
                        + ", ".join(BENCH_FAMILIES))


def demo(p):
    p.add_argument("--out", default="diffphong-demo",
                   help="output folder for images, plots and scenes (default diffphong-demo)")
    p.add_argument("--quick", action="store_true", help="a 64x64 image: a few seconds")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbation (default 0)")
    p.add_argument("--noise", type=float, default=0.0,
                   help="Gaussian noise sigma added to the target (default 0: exact recovery)")
    p.add_argument("--picture", help="also copy the summary picture here (e.g. docs/images/demo.png)")


def add_arguments(command: str, parser) -> None:
    """Adds `command`'s arguments to its subparser."""
    globals()[command.replace("-", "_")](parser)
