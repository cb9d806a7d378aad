"""Console entry point of `diffphong`, outside the package so that it runs before JAX loads.

XLA's CPU loader logs a spurious error-level line ("machine feature ... not supported") for
every executable it loads from JAX's persistent compilation cache, which the command line
turns on. The C++ log level is read when jaxlib loads, i.e. when `diffphong` is imported, so
it is set here first (a user's own TF_CPP_MIN_LOG_LEVEL wins).
"""

import os
import sys


def main():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    try:
        from diffphong.cli import main as cli_main
    except ValueError as exc:  # a bad DIFFPHONG_* switch, read when diffphong loads
        if type(exc).__module__ != "diffphong.errors":
            raise  # not bad input: a bug, shown with its traceback
        sys.stderr.write(f"error: {exc}\n")
        return 2
    return cli_main()


if __name__ == "__main__":
    raise SystemExit(main())
