"""Atomic file output: a failed or interrupted run never leaves a half-written file.

Everything is written to a temporary file in the destination's own folder (so that the
final ``os.replace`` is a rename within one file system, which POSIX and Windows make
atomic), flushed to disk, and only then renamed over the destination. On any exception,
``KeyboardInterrupt`` included, the temporary file is deleted and an existing file at the
destination is left exactly as it was.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from typing import IO, Any

from .errors import DiffphongError

__all__ = ["atomic_path", "atomic_write", "atomic_write_json", "atomic_write_text",
           "check_stop", "request_stop"]

_STOP = {"requested": False}


def request_stop(requested: bool = True) -> None:
    """Marks the run as interrupted (the command line's SIGTERM and SIGINT handlers do, before
    raising KeyboardInterrupt), or clears the mark. The mark outlives the exception: Python
    drops an exception raised while it runs a finalizer (a `__del__`, a weakref callback), so
    a signal that lands there would otherwise let the run go on and publish its output."""
    _STOP["requested"] = requested


def check_stop() -> None:
    """Raises KeyboardInterrupt if a stop was requested; called just before every rename that
    publishes output, so an interrupted run never publishes, wherever the signal landed."""
    if _STOP["requested"]:
        raise KeyboardInterrupt


def _output_folder(path: str | os.PathLike) -> str:
    """The folder that will hold ``path``; refuses a missing one before anything is written."""
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    if not os.path.isdir(folder):
        raise DiffphongError(f"{os.fspath(path)}: output folder {folder} does not exist")
    return folder


def _temporary(path: str | os.PathLike, suffix: str) -> tuple[int, str]:
    folder = _output_folder(path)
    prefix = "." + os.path.basename(os.fspath(path)) + "."
    try:
        return tempfile.mkstemp(dir=folder, prefix=prefix, suffix=suffix)
    except OSError as error:
        raise DiffphongError(
            f"{os.fspath(path)}: cannot create a file in output folder {folder}: "
            f"{error.strerror}"
        ) from error


def _remove_quietly(temporary: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.remove(temporary)


def _publish(temporary: str, path: str | os.PathLike) -> None:
    """Give the temporary the permissions a plain ``open`` would have, then rename it."""
    # mkstemp creates files readable by their owner only; an output file should get the
    # mode of the file it replaces, or the usual 0o666 less the umask.
    try:
        mode = os.stat(path).st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    os.chmod(temporary, mode)
    check_stop()
    os.replace(temporary, path)
    _fsync_folder(os.path.dirname(os.path.abspath(os.fspath(path))))


def _fsync_folder(folder: str) -> None:
    # The rename itself is durable only once the folder's entry is on disk (POSIX only).
    if os.name != "posix":
        return
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open ``path`` for writing through a temporary file renamed into place on success.

    ``mode`` is ``"wb"`` (binary) or ``"w"`` (text, UTF-8). Raises ``DiffphongError`` if
    the output folder does not exist, before anything is written.
    """
    if mode not in ("w", "wb"):
        raise DiffphongError(f"{os.fspath(path)}: atomic_write mode {mode!r} is not 'w' or 'wb'")
    descriptor, temporary = _temporary(path, ".tmp")
    try:
        encoding = None if "b" in mode else "utf-8"
        with os.fdopen(descriptor, mode, encoding=encoding) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        _publish(temporary, path)
    except BaseException:
        _remove_quietly(temporary)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary file name beside ``path`` with the same extension.

    For libraries (OpenImageIO) that insist on opening the file themselves and choose the
    format from the extension. The temporary is renamed over ``path`` when the block ends
    normally and removed when it raises.
    """
    extension = os.path.splitext(os.fspath(path))[1]
    descriptor, temporary = _temporary(path, extension)
    os.close(descriptor)
    try:
        yield temporary
        _fsync_file(temporary)
        _publish(temporary, path)
    except BaseException:
        _remove_quietly(temporary)
        raise


def _fsync_file(name: str) -> None:
    descriptor = os.open(name, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_write(path, "w") as handle:
        handle.write(text)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically.

    The object is serialized before the file is opened, so an object that JSON cannot
    represent (or a NaN, which strict JSON forbids) fails without touching the file.
    """
    try:
        text = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    except (TypeError, ValueError) as error:
        raise DiffphongError(f"{os.fspath(path)}: cannot write as JSON: {error}") from error
    atomic_write_text(path, text)
