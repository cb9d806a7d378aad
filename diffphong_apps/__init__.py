"""diffphong's applications, on the renderer (`diffphong`) and the fitter (`fitting`): the
`diffphong` command line (`cli`, `arguments`, `commands/`), the demo, and the benchmarks
(`bench/`).

`main` is the console entry point. XLA's CPU loader logs a spurious error-level line
("machine feature ... not supported") for every executable it loads from JAX's persistent
compilation cache, which the command line turns on; the C++ log level is read when jaxlib
loads, so it is set here, before anything imports JAX (a user's own TF_CPP_MIN_LOG_LEVEL
wins). Nothing in this package imports JAX at module level outside `commands/`, `bench/`
and `demo`.
"""

import os


def main(argv=None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from .cli import main as cli_main

    return cli_main(argv)
