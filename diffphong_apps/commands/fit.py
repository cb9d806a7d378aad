"""`diffphong fit SCENE.json TARGET.exr [MORE_TARGETS...] --free NAMES -o FITTED.json`."""

from __future__ import annotations

import os
import sys

from diffphong.errors import DiffphongError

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


def _texture_outputs(result, output: str, report: dict):
    """A texture fit's images beside the fitted scene: per free texture its standard errors
    (linear EXR; infinite where unseen) and its unseen mask (PNG, white where no pixel determines
    the texel); `report` is told their file names. (The fitted texels themselves are the
    scene's texture, which save_scene writes.)"""
    import numpy as np

    out = []
    stem = os.path.splitext(output)[0]
    for key, unseen in (result.unseen or {}).items():
        name = key.replace("[", "").replace("]", "")  # objects[0].diffuse -> objects0.diffuse
        se_path, mask_path = f"{stem}.{name}.se.exr", f"{stem}.{name}.unseen.png"
        se = np.asarray(result.standard_errors[key], np.float32)
        out.append((key, se_path, np.where(np.asarray(unseen), np.inf, se)))
        out.append((key, mask_path, np.asarray(unseen, np.float32)))
        report["standard_errors"][key]["file"] = os.path.basename(se_path)
        report["values"][key]["file"] = f"{os.path.basename(stem)}.{name}.exr"
        report.setdefault("unseen_masks", {})[key] = os.path.basename(mask_path)
    return out


def run(args) -> int:
    import numpy as np

    from diffphong.atomic import atomic_path
    from diffphong.images import read_image, write_image
    from diffphong.render import render
    from diffphong.scene import load_scene, save_scene
    from diffphong.validate import check_image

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
    for key, path, image in _texture_outputs(result, args.output, report):
        write_image(path, image)  # each written atomically, before the scene names them
    # Both files are written in full to temporaries first and renamed together at the end, so
    # an interrupted or failed write leaves neither (not a preview without its fitted scene).
    with atomic_path(args.output) as scene_tmp, atomic_path(preview) as preview_tmp:
        write_image(preview_tmp, preview_image(targets, images))
        save_scene(fitted[0], scene_tmp, extra={"fit": report}, name_as=args.output)
    print(f"fit {result.result} after {result.iterations} steps ({result.solver}): residual "
          f"{result.residual:.3e} (start {result.start_residual:.3e}), {result.wall_seconds:.2f} s "
          f"({result.compile_seconds:.2f} s compiling) -> {args.output}, {preview}",
          file=sys.stderr)
    if not result.success:
        print(f"warning: {result.result}: {result.message}", file=sys.stderr)
    return 0
