"""`diffphong render SCENE.json -o OUT.exr [--shading MODE] [--width W] [--height H]`."""

from __future__ import annotations

import dataclasses
import os
import sys
import time

from diffphong.errors import DiffphongError


def check_output_path(path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise DiffphongError(f"{path}: output folder {folder} does not exist")


def run(args) -> int:
    import jax

    from diffphong.images import write_image
    from diffphong import render
    from diffphong.caches import (TRACE_COUNTS, backend_compiles_since, compile_seconds_since,
                                  listen_for_compiles)
    from diffphong.scene import load_scene

    from diffphong.images import EXTENSIONS
    from diffphong.validate import check_image_size

    check_output_path(args.output)
    # Everything that can be checked before the (slow) render is checked first.
    if os.path.splitext(args.output)[1].lower() not in EXTENSIONS:
        raise DiffphongError(f"{args.output}: -o/--output: image format "
                             f"{os.path.splitext(args.output)[1] or '(no extension)'!r} is not "
                             f"one of {', '.join(EXTENSIONS)}")
    check_image_size(args.width, args.height, "--")
    scene = load_scene(args.scene)
    changes = {k: getattr(args, k) for k in ("shading", "width", "height")
               if getattr(args, k) is not None}
    scene = dataclasses.replace(scene, **changes) if changes else scene
    if args.mode:
        scene = dataclasses.replace(scene, raster=dataclasses.replace(scene.raster, mode=args.mode))
    listen_for_compiles()
    traces = TRACE_COUNTS["render"]
    t0, start = time.time(), time.perf_counter()
    image = jax.block_until_ready(render(scene))
    seconds = time.perf_counter() - start
    compiled, loaded = backend_compiles_since(t0)
    if compiled:
        how = (f" (including {compile_seconds_since(t0):.2f} s compiling {compiled} "
               f"program{'s' if compiled > 1 else ''})")
    elif TRACE_COUNTS["render"] > traces or loaded:
        how = f" (no compilation: {'traced, ' if TRACE_COUNTS['render'] > traces else ''}" \
              "program from the persistent cache)"
    else:
        how = " (no compilation)"
    write_image(args.output, image)
    print(f"rendered {scene.width}x{scene.height}, {scene.num_faces} faces, {scene.shading} "
          f"shading, {scene.raster.mode} raster in {seconds:.3f} s{how} -> {args.output}",
          file=sys.stderr)
    return 0
