"""`diffphong render | fit | fit-batch | synth | gradcheck | bench | demo`.

The parser comes from `arguments.py` (standard library only, so `diffphong --help` loads no
JAX); each command's module, `commands/<name>.py` with `run(args) -> int`, is imported only
when that command runs. Every failure is one `error: ...` line on stderr and a non-zero exit
(`--debug` shows the traceback); outputs are written atomically by the commands.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from . import arguments


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, as for every other failure
        sys.stderr.write(f"error: {message}\n")
        raise SystemExit(2)


def _module(name: str):
    return importlib.import_module(f"diffphong_apps.commands.{name.replace('-', '_')}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="diffphong", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not use JAX's persistent compilation cache")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, help_text in arguments.COMMANDS.items():
        arguments.add_arguments(name, sub.add_parser(name, help=help_text, description=help_text))
    return parser


def _terminate(signum, frame):
    # SIGTERM (a batch system's stop, `kill`) ends a run exactly like Ctrl-C: the atomic
    # writers then remove their temporary files and nothing half-written is left behind.
    # The stop is also recorded: if the exception is dropped (Python ignores exceptions
    # raised in finalizers), the next publishing rename raises it again (atomic.check_stop).
    from diffphong.atomic import request_stop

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

    from diffphong.atomic import request_stop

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
    args = build_parser().parse_args(argv)  # --help and usage errors end here, before JAX loads
    restore = _install_signal_and_warning_handlers()
    try:
        return _run(args)
    finally:
        restore()


def _run(args) -> int:
    from diffphong.errors import DiffphongError

    try:
        _set_up_process(args)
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


def _set_up_process(args) -> None:
    """What the command line turns on for its own process (the library never does it on
    import): JAX's persistent compilation cache, and kept freed memory where
    DIFFPHONG_KEEP_MEMORY says so (`diffphong bench` turns it on itself)."""
    from diffphong import enable_compile_cache, keep_freed_memory
    from diffphong.environment import flag
    from diffphong.memory import ENV

    if flag(ENV, False):
        keep_freed_memory()
    if not args.no_compile_cache:
        enable_compile_cache()


if __name__ == "__main__":
    raise SystemExit(main())
