"""diffphong.atomic: all-or-nothing output files."""

import json
import os

import pytest

from diffphong.atomic import atomic_path, atomic_write, atomic_write_json, atomic_write_text
from diffphong.errors import DiffphongError


def _listing(folder):
    return sorted(os.listdir(folder))


def test_write_creates_the_file_and_leaves_nothing_else(tmp_path):
    target = tmp_path / "out.bin"
    with atomic_write(target) as handle:
        handle.write(b"\x00\x01abc")
        # nothing appears under the final name until the block ends
        assert not target.exists()
    assert target.read_bytes() == b"\x00\x01abc"
    assert _listing(tmp_path) == ["out.bin"]


@pytest.mark.parametrize("interruption", [KeyboardInterrupt, RuntimeError, SystemExit])
def test_interrupted_write_keeps_the_old_file_and_removes_the_temporary(tmp_path, interruption):
    target = tmp_path / "result.json"
    target.write_bytes(b"old contents")
    with pytest.raises(interruption):
        with atomic_write(target) as handle:
            handle.write(b"half of the new cont")
            handle.flush()
            # the partial output exists only under another name in the same folder
            assert len(_listing(tmp_path)) == 2
            raise interruption()
    assert target.read_bytes() == b"old contents"
    assert _listing(tmp_path) == ["result.json"]


def test_text_and_json(tmp_path):
    atomic_write_text(tmp_path / "a.txt", "héllo\n")
    assert (tmp_path / "a.txt").read_bytes() == "héllo\n".encode("utf-8")
    atomic_write_json(tmp_path / "b.json", {"x": [1, 2.5], "y": None})
    assert json.loads((tmp_path / "b.json").read_text()) == {"x": [1, 2.5], "y": None}


def test_json_that_cannot_be_written_leaves_the_old_file(tmp_path):
    target = tmp_path / "fit.json"
    target.write_text("{}")
    with pytest.raises(DiffphongError, match="fit.json"):
        atomic_write_json(target, {"residual": float("nan")})
    with pytest.raises(DiffphongError, match="fit.json"):
        atomic_write_json(target, {"x": object()})
    assert target.read_text() == "{}"
    assert _listing(tmp_path) == ["fit.json"]


def test_missing_output_folder_is_refused_before_writing(tmp_path):
    target = tmp_path / "no_such_folder" / "out.exr"
    with pytest.raises(DiffphongError) as info:
        with atomic_write(target):
            pytest.fail("the block must not run")
    message = str(info.value)
    assert message == f"{target}: output folder {tmp_path / 'no_such_folder'} does not exist"
    with pytest.raises(DiffphongError, match="does not exist"):
        with atomic_path(target):
            pytest.fail("the block must not run")
    assert _listing(tmp_path) == []


def test_atomic_path_same_folder_same_extension(tmp_path):
    target = tmp_path / "image.exr"
    with atomic_path(target) as temporary:
        assert os.path.dirname(temporary) == str(tmp_path)
        assert temporary.endswith(".exr") and temporary != str(target)
        with open(temporary, "wb") as handle:
            handle.write(b"new")
    assert target.read_bytes() == b"new"
    assert _listing(tmp_path) == ["image.exr"]


def test_atomic_path_failure_removes_the_temporary(tmp_path):
    target = tmp_path / "image.png"
    target.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as temporary:
            with open(temporary, "wb") as handle:
                handle.write(b"partial")
            raise KeyboardInterrupt
    assert target.read_bytes() == b"old"
    assert _listing(tmp_path) == ["image.png"]


def test_permissions_follow_umask_or_the_replaced_file(tmp_path):
    old_umask = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "new.txt", "x")
        assert os.stat(tmp_path / "new.txt").st_mode & 0o777 == 0o644
        existing = tmp_path / "existing.txt"
        existing.write_text("y")
        os.chmod(existing, 0o640)
        atomic_write_text(existing, "z")
        assert os.stat(existing).st_mode & 0o777 == 0o640
    finally:
        os.umask(old_umask)


def test_bad_mode_is_refused(tmp_path):
    with pytest.raises(DiffphongError, match="mode 'a'"):
        with atomic_write(tmp_path / "x", mode="a"):
            pass
    assert _listing(tmp_path) == []


def test_a_requested_stop_blocks_publishing(tmp_path):
    from diffphong.atomic import request_stop

    path = tmp_path / "out.txt"
    path.write_text("old")
    request_stop()
    try:
        with pytest.raises(KeyboardInterrupt):
            atomic_write_text(path, "new")
    finally:
        request_stop(False)
    assert path.read_text() == "old" and sorted(os.listdir(tmp_path)) == ["out.txt"]
    atomic_write_text(path, "new")
    assert path.read_text() == "new"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the point
def test_sigterm_dropped_in_a_finalizer_still_stops_the_run(tmp_path):
    """Python ignores an exception raised while it runs a finalizer, so a SIGTERM whose
    handler runs inside a `__del__` does not unwind the run; the recorded stop makes the
    next publishing rename raise it, so the output is not written."""
    import gc
    import signal

    from diffphong_apps.cli import _install_signal_and_warning_handlers

    class Signals:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs between these bytecodes, inside __del__
                pass

    restore = _install_signal_and_warning_handlers()
    try:
        Signals()  # freed at once: __del__ runs, its KeyboardInterrupt is dropped
        gc.collect()
        with pytest.raises(KeyboardInterrupt):
            atomic_write_text(tmp_path / "out.txt", "published")
    finally:
        restore()
    assert os.listdir(tmp_path) == []
