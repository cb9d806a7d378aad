"""`diffphong fit SCENE.json TARGET.exr [MORE_TARGETS...] --free NAMES -o FITTED.json`."""

from __future__ import annotations

import os
import sys

from ..errors import DiffphongError

EPILOG = """\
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


def add_arguments(p):
    import argparse

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("scene", help="scene file with the start values (JSON, SCENE_FORMAT.md)")
    p.add_argument("target", help="target image of SCENE (.exr/.hdr/.tif linear, .png/.jpg sRGB)")
    p.add_argument("more", nargs="*", metavar="MORE_TARGETS",
                   help="SCENE2.json=TARGET2.exr pairs or more images of SCENE (see below)")
    p.add_argument("--free", required=True, metavar="NAMES", help="parameters to fit")
    p.add_argument("-o", "--output", required=True, metavar="FITTED.json",
                   help="fitted scene file to write")
    p.add_argument("--solver", default="lm", choices=("lm", "gauss-newton", "dogleg", "bfgs"),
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


def _views(args):
    """[(scene path, target path)] from the positional arguments."""
    views = [(args.scene, args.target)]
    for item in args.more:
        if "=" in item:
            scene, target = item.split("=", 1)
            if not scene or not target:
                raise DiffphongError(f"{item}: expected SCENE.json=TARGET.exr")
            views.append((scene, target))
        else:
            views.append((args.scene, item))
    return views


def _check_folder(path: str, what: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise DiffphongError(f"{path}: {what} folder {folder} does not exist")


def preview_image(targets, fitted):
    """Rows of target | fit | |fit - target| (scaled to its maximum), one per view."""
    import numpy as np

    rows = []
    for t, f in zip(targets, fitted):
        diff = np.abs(np.asarray(f) - np.asarray(t))
        scale = float(diff.max())
        rows.append(np.concatenate([t, f, diff / scale if scale > 0 else diff], axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    return np.concatenate(rows, axis=0).astype(np.float32)


def run(args) -> int:
    import numpy as np

    from ..atomic import atomic_path
    from ..images import read_image, write_image
    from ..render import render
    from ..scene import load_scene, save_scene
    from ..validate import check_image

    preview = args.preview or os.path.splitext(args.output)[0] + ".png"
    if os.path.splitext(preview)[1].lower() != ".png":
        raise DiffphongError(f"--preview {preview}: must be a .png file")
    if os.path.abspath(preview) == os.path.abspath(args.output):
        raise DiffphongError(f"--preview {preview}: is the same file as --output")
    if os.path.splitext(args.output)[1].lower() != ".json":
        raise DiffphongError(f"-o {args.output}: the fitted scene must be a .json file")
    _check_folder(args.output, "output")
    _check_folder(preview, "preview")
    if args.max_steps < 1:
        raise DiffphongError(f"--max-steps: {args.max_steps} must be at least 1")
    if args.multistart < 0:
        raise DiffphongError(f"--multistart: {args.multistart} must be 0 or more")
    loaded: dict = {}
    scenes, targets = [], []
    for scene_path, target_path in _views(args):
        if scene_path not in loaded:
            loaded[scene_path] = load_scene(scene_path)
        scene = loaded[scene_path]
        # size, finite pixels, magnitudes that float32 residuals can square
        target = check_image(read_image(target_path), target_path, width=scene.width,
                             height=scene.height, what="target image", scene=scene_path)
        scenes.append(scene)
        targets.append(target)
    masks = None
    if args.mask:
        mask = np.mean(read_image(args.mask), axis=-1) > 0.5
        for (scene_path, _), s in zip(_views(args), scenes):
            if mask.shape != (s.height, s.width):
                raise DiffphongError(f"{args.mask}: mask is {mask.shape[1]}x{mask.shape[0]}, "
                                     f"the scene {scene_path} renders {s.width}x{s.height}")
        if not mask.any():
            raise DiffphongError(f"{args.mask}: the mask selects no pixel (none is > 0.5)")
        masks = [mask.astype(np.float64)] * len(scenes)

    import jax

    import fitting

    def progress(iteration, residual, step):
        print(f"iteration {iteration:4d}  residual {residual:.6e}  step {step:.3e}",
              file=sys.stderr, flush=True)

    result = fitting.fit(scenes, targets, args.free, solver=args.solver, masks=masks,
                         max_steps=args.max_steps, multistart=args.multistart,
                         key=jax.random.PRNGKey(args.seed),
                         progress=None if args.quiet else progress)
    if result.result == "nonfinite":
        raise DiffphongError(f"{args.scene}: fitting {args.free} to {args.target} did not "
                             f"converge ({result.message}); nothing written")
    fitted = result.scene if isinstance(result.scene, list) else [result.scene]
    images = [np.asarray(render(s)) for s in fitted]
    report = result.report()
    views = _views(args)
    if len(views) > 1:
        report["views"] = [{"scene": s, "target": t,
                            "residual": float(np.sqrt(np.mean((im - tg) ** 2)))}
                           for (s, t), im, tg in zip(views, images, targets)]
    # Both files are written in full to temporaries first and renamed together at the end, so
    # an interrupted or failed write leaves neither (not a preview without its fitted scene).
    with atomic_path(args.output) as scene_tmp, atomic_path(preview) as preview_tmp:
        write_image(preview_tmp, preview_image(targets, images))
        save_scene(fitted[0], scene_tmp, extra={"fit": report})
    print(f"fit {result.result} after {result.iterations} steps ({result.solver}): residual "
          f"{result.residual:.3e} (start {result.start_residual:.3e}), {result.wall_seconds:.2f} s "
          f"({result.compile_seconds:.2f} s compiling) -> {args.output}, {preview}",
          file=sys.stderr)
    if not result.success:
        print(f"warning: {result.result}: {result.message}", file=sys.stderr)
    return 0
