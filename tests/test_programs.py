"""Stored render programs (diffphong/programs.py): a later process loads the program instead
of tracing it, gets the image the ordinary path renders, and never a program of another
structure (same shapes, other faces or another static field)."""

import importlib
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from data_synth.catalogue import peer_sphere as sphere_scene
from data_synth.catalogue import sphere_mesh
from diffphong import caches

render_module = importlib.import_module("diffphong.render")
programs = importlib.import_module("diffphong.programs")


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The store on, in a folder of its own (JAX's own persistent cache stays as it is)."""
    monkeypatch.setenv("DIFFPHONG_PROGRAM_CACHE", "1")  # conftest turns them off elsewhere
    monkeypatch.setattr(programs, "enabled",
                        lambda: os.environ.get("DIFFPHONG_PROGRAM_CACHE", "1") != "0")
    monkeypatch.setattr(programs, "folder", lambda: str(tmp_path / "programs"))
    caches.PROGRAMS.clear()
    yield tmp_path / "programs"
    caches.PROGRAMS.clear()


def _ordinary(scene):
    """The image of the ordinary jitted path (the store off)."""
    previous = os.environ.get("DIFFPHONG_PROGRAM_CACHE")
    os.environ["DIFFPHONG_PROGRAM_CACHE"] = "0"
    try:
        return np.asarray(render_module.render(scene))
    finally:
        if previous is None:
            del os.environ["DIFFPHONG_PROGRAM_CACHE"]
        else:
            os.environ["DIFFPHONG_PROGRAM_CACHE"] = previous


def _stored_files(folder):
    return sorted(p.name for p in folder.glob("*.jaxexport"))


def _flipped(subdivisions, width, height):
    """Same shapes, dtypes and face count; every face wound the other way."""
    vertices, faces = sphere_mesh(subdivisions)
    return sphere_scene(subdivisions, width, height, mesh=(vertices, np.asarray(faces)[:, ::-1]))


def test_stored_program_is_loaded_without_tracing_and_renders_the_same(store):
    scene = sphere_scene(2, 48, 40)
    before = dict(caches.PROGRAM_STATS)
    first = np.asarray(render_module.render(scene))
    assert caches.PROGRAM_STATS["stored"] == before["stored"] + 1
    assert len(_stored_files(store)) == 1

    caches.PROGRAMS.clear()  # as a new process: only the file is left
    traces = caches.TRACE_COUNTS["render"]
    again = np.asarray(render_module.render(scene))
    assert caches.TRACE_COUNTS["render"] == traces  # loaded, not traced
    assert caches.PROGRAM_STATS["loaded"] == before["loaded"] + 1
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(again, _ordinary(scene))
    assert first.max() > 0.1  # a lit sphere, not an empty frame


@pytest.mark.slow  # four structures: ~50 s cold; in .ci/run's slow step
def test_another_structure_with_the_same_shapes_gets_its_own_program(store):
    scene = sphere_scene(2, 48, 40)
    image = np.asarray(render_module.render(scene))
    others = {"faces wound the other way": _flipped(2, 48, 40),
              "flat shading": sphere_scene(2, 48, 40, shading="flat"),
              "soft mode": sphere_scene(2, 48, 40, mode="soft", k=4)}
    for count, (change, other) in enumerate(others.items(), start=2):
        caches.PROGRAMS.clear()
        traces = caches.TRACE_COUNTS["render"]
        image_other = np.asarray(render_module.render(other))
        assert caches.TRACE_COUNTS["render"] == traces + 1, change  # traced, not loaded
        assert len(_stored_files(store)) == count, change
        np.testing.assert_array_equal(image_other, _ordinary(other), err_msg=change)
        assert np.abs(image_other - image).max() > 0.05, change  # they do render differently


@pytest.mark.slow  # ~10 s cold; in .ci/run's slow step
def test_a_damaged_or_foreign_file_is_replaced(store):
    scene = sphere_scene(2, 32, 32)
    reference = np.asarray(render_module.render(scene))
    (path,) = store.glob("*.jaxexport")
    blob = path.read_bytes()
    for damaged in (blob[: len(blob) // 2],                        # truncated
                    blob.replace(b"('entry', 'render')", b"('entry', 'rendex')", 1)):  # other key
        path.write_bytes(damaged)
        caches.PROGRAMS.clear()
        unusable = caches.PROGRAM_STATS["unusable"]
        np.testing.assert_array_equal(np.asarray(render_module.render(scene)), reference)
        assert caches.PROGRAM_STATS["unusable"] == unusable + 1
    caches.PROGRAMS.clear()  # the file was written again, whole: the next process loads it
    loaded = caches.PROGRAM_STATS["loaded"]
    np.testing.assert_array_equal(np.asarray(render_module.render(scene)), reference)
    assert caches.PROGRAM_STATS["loaded"] == loaded + 1


def test_traced_calls_and_unkeyable_structures_take_the_ordinary_path(store):
    scene = sphere_scene(2, 32, 32)
    total = jax.jit(lambda s: render_module.render(s).sum())(scene)
    assert _stored_files(store) == []  # under jit: traced by the caller, nothing stored
    np.testing.assert_allclose(float(total), _ordinary(scene).sum(), rtol=1e-5)

    class Opaque:  # a static value the key cannot hold exactly
        pass

    with pytest.raises(programs.Uncacheable):
        programs._canon(Opaque())
    assert programs._canon(np.arange(3)) != programs._canon(np.arange(3)[::-1])
    assert programs._canon((1, 2)) != programs._canon((1.0, 2.0))
    assert programs._canon(True) != programs._canon(1)


_CHILD = """
import json, sys
import numpy as np
from diffphong import enable_compile_cache
enable_compile_cache()
import diffphong.render, diffphong.programs as programs
render_module = sys.modules["diffphong.render"]
from data_synth.catalogue import peer_sphere as sphere_scene
from diffphong import caches
image = np.asarray(render_module.render(sphere_scene(2, 48, 40)))
print(json.dumps({"traces": caches.TRACE_COUNTS["render"], "stats": caches.PROGRAM_STATS,
                  "sum": float(image.astype(np.float64).sum()), "bytes": image.tobytes().hex()}))
"""


@pytest.mark.slow  # two fresh processes: ~15 s; in .ci/run's slow step
def test_a_second_process_loads_the_program_the_first_stored(tmp_path):
    env = dict(os.environ, DIFFPHONG_CACHE_DIR=str(tmp_path / "cache"), TF_CPP_MIN_LOG_LEVEL="3")
    env.pop("DIFFPHONG_PROGRAM_CACHE", None)  # the command line's default: stored programs on
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                             text=True, timeout=600, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    first, second = runs
    assert first["traces"] == 1 and first["stats"]["stored"] == 1
    assert second["traces"] == 0 and second["stats"]["loaded"] == 1
    assert second["bytes"] == first["bytes"] and first["sum"] > 1.0
    assert len(list((tmp_path / "cache" / "diffphong-programs").glob("render-*.jaxexport"))) == 1


def test_the_key_holds_where_the_array_leaves_are(store):
    """Two pytrees of one structure with the same static values and array shapes, in other
    places: the second must not load the first one's program."""
    import jax.numpy as jnp

    def impl(tree):  # the static string's place decides what is computed
        return tree[1] * 3.0 if isinstance(tree[0], str) else tree[0] * 2.0

    a = jnp.arange(4.0)
    first = programs.run("test-places", impl, impl, (a, "x"))
    caches.PROGRAMS.clear()
    second = programs.run("test-places", impl, impl, ("x", a))
    np.testing.assert_array_equal(np.asarray(first), 2.0 * np.arange(4.0))
    np.testing.assert_array_equal(np.asarray(second), 3.0 * np.arange(4.0))
    assert len(list(store.glob("test-places-*.jaxexport"))) == 2
