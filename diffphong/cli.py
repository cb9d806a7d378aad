"""`diffphong render | fit | fit-batch | synth | gradcheck | bench | demo`.

Each command lives in `diffphong.commands.<name>` with `add_arguments(parser)` and
`run(args) -> int`. Every failure is one `error: ...` line on stderr and a non-zero exit
(`--debug` shows the traceback); outputs are written atomically by the commands.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys

COMMANDS = {
    "render": "render a scene file to an image",
    "fit": "fit named parameters of a scene to target images",
    "fit-batch": "fit every scene of a dataset folder (batched, sharded across devices)",
    "synth": "write a dataset of random synthetic scenes with ground truth",
    "gradcheck": "compare autodiff gradients with float64 finite differences",
    "bench": "run the benchmarks (speed against error, scaling, peers)",
    "demo": "render a synthetic scene, perturb it, fit it back, report",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, as for every other failure
        sys.stderr.write(f"error: {message}\n")
        raise SystemExit(2)


def _module(name: str):
    return importlib.import_module(f"diffphong.commands.{name.replace('-', '_')}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="diffphong", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not use JAX's persistent compilation cache")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, help_text in COMMANDS.items():
        if importlib.util.find_spec(f"diffphong.commands.{name.replace('-', '_')}") is None:
            continue  # a command whose module is not installed in this build
        p = sub.add_parser(name, help=help_text, description=help_text)
        _module(name).add_arguments(p)
    return parser


def enable_compile_cache() -> None:
    """JAX's persistent compilation cache (`~/.cache/diffphong/jax` or `DIFFPHONG_CACHE_DIR`)
    and, beside it, stored render programs (`diffphong.programs`): a second run of a scene
    structure neither recompiles nor retraces its render."""
    import jax

    folder = os.environ.get("DIFFPHONG_CACHE_DIR",
                            os.path.join(os.path.expanduser("~"), ".cache", "diffphong", "jax"))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return  # a read-only home: run without the cache rather than fail
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _terminate(signum, frame):
    # SIGTERM (a batch system's stop, `kill`) ends a run exactly like Ctrl-C: the atomic
    # writers then remove their temporary files and nothing half-written is left behind.
    # The stop is also recorded: if the exception is dropped (Python ignores exceptions
    # raised in finalizers), the next publishing rename raises it again (atomic.check_stop).
    from .atomic import request_stop

    request_stop()
    raise KeyboardInterrupt


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    # Warnings (unknown keys, degenerate faces) as one `warning: ...` line, like errors.
    (file or sys.stderr).write(f"warning: {message}\n")


def _install_signal_and_warning_handlers():
    """Installs both; returns a function that restores what was there (for in-process use)."""
    import signal
    import threading
    import warnings

    from .atomic import request_stop

    previous_warning = warnings.showwarning
    previous = {}
    request_stop(False)
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGTERM, signal.SIGINT):
            previous[signum] = signal.signal(signum, _terminate)
    warnings.showwarning = _one_line_warning
    previous_unraisable = sys.unraisablehook

    def quiet_interrupt(unraisable):
        # Ctrl-C or SIGTERM that lands in a finalizer or a garbage-collection callback (JAX's
        # `_xla_gc_callback`) is dropped by Python with a printed traceback; the stop is
        # recorded (request_stop) and the run still ends with the one `error:` line
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            return
        previous_unraisable(unraisable)

    sys.unraisablehook = quiet_interrupt

    def restore():
        warnings.showwarning = previous_warning
        sys.unraisablehook = previous_unraisable
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        request_stop(False)

    return restore


def main(argv: list[str] | None = None) -> int:
    # XLA logs a harmless "machine feature" complaint at error level for every entry it loads
    # from the persistent cache; keep the command line's stderr to our own lines.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    argv = sys.argv[1:] if argv is None else argv
    restore = _install_signal_and_warning_handlers()
    try:
        return _main(argv)
    finally:
        restore()


def _main(argv: list[str]) -> int:
    from .errors import DiffphongError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if not args.no_compile_cache:
            enable_compile_cache()
        return int(_module(args.command).run(args) or 0)
    except DiffphongError as exc:
        if args.debug:
            raise
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        if args.debug:
            raise
        sys.stderr.write("error: interrupted; no output was written\n")
        return 130
    except Exception as exc:  # noqa: BLE001 - the command line never shows a bare traceback
        if args.debug:
            raise
        sys.stderr.write(f"error: internal error ({type(exc).__name__}: {exc}); "
                         "rerun with --debug for the traceback\n")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
