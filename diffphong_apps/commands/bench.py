"""`diffphong bench [--quick] [--out DIR] [--only NAMES]`: speed against error, scaling,
model-only-what-is-needed, Mitsuba side by side, the stage and operation profiles, fitting speed against
error per solver, and Mitsuba with Adam against our fitter; tables on stdout, Markdown, CSV
and PNG plots in DIR."""

from __future__ import annotations

from diffphong.errors import DiffphongError


def run(args) -> int:
    import os

    from diffphong import keep_freed_memory
    from diffphong.environment import flag
    from diffphong.memory import ENV

    from ..bench import FAMILIES, run_benchmarks

    # The benchmarks run with freed memory kept (diffphong.memory) unless DIFFPHONG_KEEP_MEMORY
    # is off: here by the call, in their worker processes by glibc's own variables
    # (bench.common.run_worker), and the tables record which.
    if flag(ENV, True):
        os.environ[ENV] = "1"
        keep_freed_memory()

    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in FAMILIES]
    if unknown:
        raise DiffphongError(f"--only: {', '.join(unknown)} not a benchmark family; allowed: "
                             f"{', '.join(FAMILIES)}")
    run_benchmarks(names, args.quick, args.out)
    return 0
