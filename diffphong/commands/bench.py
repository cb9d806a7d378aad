"""`diffphong bench [--quick] [--out DIR] [--only NAMES]`: speed against error, scaling,
model-only-what-is-needed, Mitsuba side by side, the stage and operation profiles, fitting speed against
error per solver, and Mitsuba with Adam against our fitter; tables on stdout, Markdown, CSV
and PNG plots in DIR."""

from __future__ import annotations

from ..errors import DiffphongError


def add_arguments(p):
    p.add_argument("--quick", action="store_true",
                   help="small sizes and few repeats (about a minute): checks that it runs")
    p.add_argument("--out", default="bench_out", help="output folder (default bench_out/)")
    p.add_argument("--only", default="",
                   help="comma-separated families to run (default all): "
                        "speed_error, scaling, model, mitsuba, profile, ops, fitting, mitsuba_fit")


def run(args) -> int:
    import os

    from ..bench import FAMILIES, run_benchmarks
    from ..memory import ENV, _from_environment

    # The benchmarks run with freed memory kept (diffphong.memory), in this process and in
    # their worker processes, unless DIFFPHONG_KEEP_MEMORY says otherwise.
    os.environ.setdefault(ENV, "1")
    _from_environment()

    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in FAMILIES]
    if unknown:
        raise DiffphongError(f"--only: {', '.join(unknown)} not a benchmark family; allowed: "
                             f"{', '.join(FAMILIES)}")
    run_benchmarks(names, args.quick, args.out)
    return 0
