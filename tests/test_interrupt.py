"""A long `fit` and a long `synth`, interrupted mid-way (SIGINT as Ctrl-C sends it, SIGTERM as a
batch system or `kill` sends it): the run exits with 130 and one `error: interrupted` line,
writes no partial output, leaves every existing file byte for byte as it was and leaves no
temporary file behind.

The runs go at once (each is a fresh `python -m diffphong_apps` process) and each is signalled
as soon as it has shown that it is mid-way: a solver iteration printed, a dataset scene written.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import scenes  # noqa: E402

SENTINEL = b"an earlier result that an interrupted run must not touch\n" * 4
TIMEOUT = 400  # seconds for one run to reach mid-way; the machine may be very busy


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else b"<dir>")
            for p in sorted(folder.rglob("*"))}


def _fit_world(root: Path) -> list[str]:
    """A fit that takes many seconds: a 96x72 image, eleven free numbers, many restarts."""
    from diffphong import load_scene, render, write_image

    folder = root / "fit"
    folder.mkdir()
    vertices, faces = scenes.icosphere(2)
    truth = scenes.scene_dict([("sphere.obj", scenes.material())], width=96, height=72)
    scenes.write_scene(folder, truth, {"sphere.obj": (vertices, faces)}, name="truth.json")
    start = json.loads(json.dumps(truth))
    start["objects"][0]["material"].update(diffuse=[0.2, 0.9, 0.6], specular=0.1,
                                           shininess=60.0)
    start["lights"][0]["position"] = [-1.0, 3.0, 2.0]
    (folder / "start.json").write_text(json.dumps(start))
    write_image(folder / "target.exr", np.asarray(render(load_scene(folder / "truth.json"))))
    (folder / "fitted.json").write_bytes(SENTINEL)
    (folder / "fitted.png").write_bytes(SENTINEL)
    return ["fit", str(folder / "start.json"), str(folder / "target.exr"), "--free",
            "diffuse,specular,shininess,light_position", "--multistart", "200",
            "--max-steps", "1000", "-o", str(folder / "fitted.json")]


def _synth_world(root: Path) -> list[str]:
    """A dataset of many scenes written over an existing dataset folder."""
    folder = root / "synth"
    (folder / "data" / "scene_0000").mkdir(parents=True)
    (folder / "data" / "index.json").write_bytes(SENTINEL)
    (folder / "data" / "scene_0000" / "scene.json").write_bytes(SENTINEL)
    return ["synth", str(folder / "data"), "--count", "2000", "--size", "32x24", "--detail", "1",
            "--quiet"]


def _fit_is_midway(folder: Path, lines: list[str]) -> bool:
    return any(line.startswith("iteration") for line in lines)


def _synth_is_midway(folder: Path, lines: list[str]) -> bool:
    # the second scene's folder exists somewhere below (the dataset folder or a temporary one)
    return any(p.name == "scene_0001" for p in folder.rglob("scene_0001"))


def _run_and_interrupt(argv, folder: Path, midway, signum) -> tuple[int, list[str], float]:
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.Popen([sys.executable, "-m", "diffphong_apps", *argv], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    deadline = time.monotonic() + TIMEOUT
    while not midway(folder, lines):
        if proc.poll() is not None:
            reader.join(5)
            pytest.fail(f"{argv[0]} ended (exit {proc.returncode}) before it was interrupted; "
                        f"stderr: {''.join(lines)[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"{argv[0]} did not get mid-way in {TIMEOUT} s")
        time.sleep(0.2)
    sent = time.monotonic()
    proc.send_signal(signum)
    try:
        code = proc.wait(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"{argv[0]} did not stop within 120 s of {signal.Signals(signum).name}")
    reader.join(10)
    return code, [l.rstrip("\n") for l in lines], time.monotonic() - sent


# each command with one signal (two concurrent runs keep this 2-core machine responsive); both
# signals on both kinds of output are covered in-process below
CASES = [("fit", signal.SIGINT), ("synth", signal.SIGTERM)]


@pytest.mark.slow
def test_interrupted_runs_leave_nothing_behind(tmp_path):
    results: dict = {}
    worlds = {}
    for i, (command, signum) in enumerate(CASES):
        root = tmp_path / f"run{i}"
        root.mkdir()
        argv = _fit_world(root) if command == "fit" else _synth_world(root)
        folder = root / command
        worlds[i] = (argv, folder, _snapshot(folder))

    def one(i):
        argv, folder, _ = worlds[i]
        midway = _fit_is_midway if CASES[i][0] == "fit" else _synth_is_midway
        try:
            results[i] = _run_and_interrupt(argv, folder, midway, CASES[i][1])
        except BaseException as error:  # noqa: BLE001 - reported below, per run
            results[i] = error

    threads = [threading.Thread(target=one, args=(i,)) for i in worlds]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, (command, signum) in enumerate(CASES):
        outcome = results[i]
        name = f"{command} + {signal.Signals(signum).name}"
        if isinstance(outcome, BaseException):
            raise AssertionError(f"{name}: {outcome}") from outcome
        code, lines, seconds = outcome
        argv, folder, before = worlds[i]
        assert code == 130, f"{name}: exit {code}; stderr tail: {lines[-5:]}"
        errors = [l for l in lines if l.startswith("error: ")]
        assert errors == ["error: interrupted; no output was written"], f"{name}: {lines[-5:]}"
        assert not any("Traceback" in l for l in lines), f"{name}: {lines}"
        after = _snapshot(folder)
        assert sorted(after) == sorted(before), (
            f"{name}: files appeared or vanished: {sorted(set(after) ^ set(before))}")
        for path, content in before.items():
            assert after[path] == content, f"{name}: {path} was changed"


# ----------------------------------------------------------------- in-process, fast


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_while_writing_keeps_the_old_file(tmp_path, monkeypatch, signum):
    """The signal arrives while the image is being written (after its temporary file exists):
    `cli.main` returns 130 with the one interrupted line, the old file keeps its bytes and
    the temporary file is gone. SIGTERM goes through the handler cli.main installs."""
    import contextlib
    import io

    from diffphong import images
    from diffphong_apps import cli

    vertices, faces = scenes.icosphere(1)
    scene = scenes.scene_dict([("sphere.obj", scenes.material())], width=16, height=12)
    path = scenes.write_scene(tmp_path, scene, {"sphere.obj": (vertices, faces)})
    out = tmp_path / "out.exr"
    out.write_bytes(SENTINEL)
    seen = []
    real_write = images._write_pixels

    def write_then_signal(name, temporary, spec, pixels):
        real_write(name, temporary, spec, pixels)
        seen.append(os.path.exists(temporary))
        os.kill(os.getpid(), signum)  # delivered to this (main) thread
        time.sleep(5)  # the handler interrupts this sleep

    monkeypatch.setattr(images, "_write_pixels", write_then_signal)
    previous = signal.getsignal(signal.SIGTERM)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["--no-compile-cache", "render", str(path), "-o", str(out)])
    assert seen == [True]  # the temporary file was complete when the signal came
    assert code == 130, err.getvalue()
    assert err.getvalue().splitlines() == ["error: interrupted; no output was written"]
    assert out.read_bytes() == SENTINEL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.exr", "scene.json", "sphere.obj"]
    assert signal.getsignal(signal.SIGTERM) is previous  # main() restored the handler
