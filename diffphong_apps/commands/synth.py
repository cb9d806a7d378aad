"""`diffphong synth OUTDIR --count N --seed S [--size WxH] [--mesh KIND] [--lights A[-B]]
[--textured [noise|checkers]]`."""

from __future__ import annotations

import re
import sys
import time

from diffphong.errors import DiffphongError


def _size(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match or int(match[1]) < 1 or int(match[2]) < 1:
        raise DiffphongError(f"--size: {text!r} is not allowed; WxH with positive integers "
                             "(e.g. 64x48) is needed")
    return int(match[1]), int(match[2])


def _lights(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text)
    if not match:
        raise DiffphongError(f"--lights: {text!r} is not allowed; N or LOW-HIGH is needed")
    return int(match[1]), int(match[2] or match[1])


def run(args) -> int:
    import dataclasses

    from data_synth import SceneRanges, write_dataset

    width, height = _size(args.size)
    ranges = dataclasses.replace(SceneRanges(), lights=_lights(args.lights),
                                 mesh_detail=args.detail,
                                 attenuation_k=None if args.no_attenuation
                                 else SceneRanges().attenuation_k)
    start = time.perf_counter()
    index = write_dataset(args.outdir, args.count, args.seed, ranges, width=width,
                          height=height, mesh_kind=args.mesh, progress=not args.quiet,
                          textured=args.textured, texture_size=args.texture_size)
    print(f"wrote {index['count']} scenes ({width}x{height}, seed {args.seed}) to "
          f"{args.outdir} in {time.perf_counter() - start:.1f} s; index: "
          f"{args.outdir}/index.json", file=sys.stderr)
    return 0
