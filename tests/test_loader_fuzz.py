"""Property-based: random and mutated scene files either load into a scene that renders
finitely, or raise DiffphongError; never any other exception, never a NaN image.

Mutations replace, delete or add one field at a time (a few per example) with values drawn
from the awkward corners: NaN, infinities, huge and negative numbers, wrong types, wrong
lengths, the format's own words in the wrong place. Structural values (shading, mode, faces
per pixel) are drawn from small sets so that the examples share compiled renderers.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import sys
import warnings

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from diffphong import load_scene, render
from diffphong.errors import DiffphongError

sys.path.insert(0, os.path.dirname(__file__))
import scenes  # noqa: E402

FUZZ = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

MESHES = ["sphere.obj", "degenerate.obj", "nan.obj", "missing.obj", "flat.obj", "corrupt.ply", ""]
WORDS = ["phong", "gouraud", "flat", "hard", "soft", "perspective", "orthographic", "null", ""]
NUMBERS = [0, 1, 2, 8, -1, 0.5, -0.0, 1e-30, 1e-300, 1e15, 1e16, 1e300, 10**400, 179.999,
           180, 1e-7, 3, 0.1, 100, float("nan"), float("inf"), float("-inf")]
PATHS = [
    ("image",), ("image", "width"), ("image", "height"), ("image", "background"),
    ("image", "background", 0), ("camera",), ("camera", "eye"), ("camera", "eye", 0),
    ("camera", "eye", 2), ("camera", "target"), ("camera", "target", 1), ("camera", "up"),
    ("camera", "up", 1), ("camera", "projection"), ("camera", "fov_y_deg"),
    ("camera", "ortho_height"), ("camera", "near"), ("camera", "far"), ("ambient_light",),
    ("lights",), ("lights", 0), ("lights", 0, "position"), ("lights", 0, "position", 1),
    ("lights", 0, "intensity"), ("lights", 1), ("attenuation_k",), ("shading",),
    ("cull_backfaces",), ("raster",), ("raster", "mode"), ("raster", "sigma"),
    ("raster", "gamma"), ("raster", "faces_per_pixel"), ("objects",), ("objects", 0),
    ("objects", 0, "mesh"), ("objects", 0, "material"), ("objects", 0, "material", "ambient"),
    ("objects", 0, "material", "diffuse"), ("objects", 0, "material", "diffuse", 2),
    ("objects", 0, "material", "specular"), ("objects", 0, "material", "shininess"),
    ("objects", 1), ("objects", 1, "mesh"), ("unknown_section",), ("camera", "zoom"),
]

scalar = st.one_of(st.none(), st.booleans(), st.sampled_from(NUMBERS), st.sampled_from(WORDS),
                   st.sampled_from(MESHES),
                   st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.integers(min_value=-3, max_value=20), st.text(max_size=4))
triple_like = st.lists(st.one_of(st.sampled_from(NUMBERS), st.floats(-10, 10), st.booleans(),
                                 st.none()), min_size=0, max_size=4)
value = st.one_of(scalar, triple_like,
                  st.dictionaries(st.sampled_from(["position", "intensity", "mesh", "width",
                                                   "mode", "x"]), scalar, max_size=3),
                  st.just([{"position": [1, 1, 1]}]), st.just({}), st.just([]))
# Valid but extreme values, field by field: these must load and render finitely.
positive = st.one_of(st.sampled_from([1e-30, 1e-7, 1e-3, 1.0, 1e4, 1e15]),
                     st.floats(1e-30, 1e15))
coordinate = st.one_of(st.sampled_from([0.0, -0.0, 1e-30, 1e15, -1e15]), st.floats(-1e15, 1e15))
point = st.lists(coordinate, min_size=3, max_size=3)
colour = st.one_of(st.sampled_from([0.0, 1e-30, 1e15]), st.floats(0, 1e15),
                   st.lists(st.floats(0, 1e15), min_size=3, max_size=3))
PLAUSIBLE = {
    ("camera", "eye"): point, ("camera", "target"): point, ("camera", "up"): point,
    ("camera", "fov_y_deg"): st.floats(1e-7, 179.9999),
    ("camera", "near"): positive, ("camera", "far"): positive,
    ("camera", "projection"): st.sampled_from(["perspective", "orthographic"]),
    ("camera", "ortho_height"): positive,
    ("lights", 0, "position"): point, ("lights", 0, "intensity"): colour,
    ("lights", 1): st.fixed_dictionaries({"position": point, "intensity": colour}),
    ("lights",): st.just([]),
    ("attenuation_k",): st.one_of(st.none(), st.just(0.0), positive),
    ("ambient_light",): colour, ("image", "background"): st.lists(coordinate, min_size=3,
                                                                   max_size=3),
    ("shading",): st.sampled_from(["phong", "gouraud", "flat"]),
    ("cull_backfaces",): st.booleans(),
    ("raster", "mode"): st.sampled_from(["hard", "soft"]),
    ("raster", "sigma"): positive, ("raster", "gamma"): positive,
    ("raster", "faces_per_pixel"): st.sampled_from([1, 2, 8]),
    ("objects", 0, "mesh"): st.sampled_from(["sphere.obj", "degenerate.obj", "flat.obj"]),
    ("objects", 0, "material", "ambient"): colour,
    ("objects", 0, "material", "diffuse"): colour,
    ("objects", 0, "material", "specular"): colour,
    ("objects", 0, "material", "shininess"): positive,
}
#: fields whose value selects a compiled renderer (a new structure: seconds to compile)
STRUCTURAL = {("camera", "projection"), ("lights", 1), ("lights",), ("attenuation_k",),
              ("shading",), ("cull_backfaces",), ("raster", "mode"), ("raster", "faces_per_pixel"),
              ("objects", 0, "mesh")}
plausible = st.sampled_from(sorted(PLAUSIBLE, key=str)).flatmap(
    lambda path: st.tuples(st.just("set"), st.just(path), PLAUSIBLE[path]))
mutation = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(PATHS), value),
    st.tuples(st.just("delete"), st.sampled_from(PATHS), st.none()),
    plausible, plausible,
)


def _many_plausible(paths):
    """Many fields at once, each present with some probability: one mutated scene."""
    return st.fixed_dictionaries({}, optional={p: PLAUSIBLE[p] for p in sorted(paths, key=str)})


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    scenes.write_obj(root / "sphere.obj", *scenes.icosphere(1))
    # two good faces and three degenerate ones (a repeated vertex, collinear, all equal)
    (root / "degenerate.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 2 0\nv 0 0 0\n"
        "f 1 2 3\nf 2 4 3\nf 1 1 2\nf 1 4 5\nf 1 6 6\n")
    (root / "flat.obj").write_text("v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nf 1 2 3 4\n")
    (root / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    (root / "corrupt.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2")
    base = scenes.scene_dict([("sphere.obj", scenes.material())], width=8, height=6)
    return root, base


def _apply(scene: dict, kind: str, path: tuple, new) -> None:
    parent = scene
    for key in path[:-1]:
        try:
            parent = parent[key]
        except (KeyError, IndexError, TypeError):
            return  # the path no longer exists: an earlier mutation removed it
    last = path[-1]
    try:
        if kind == "delete":
            del parent[last]
        elif isinstance(parent, list) and isinstance(last, int) and last >= len(parent):
            parent.append(new)
        else:
            parent[last] = new
    except (KeyError, IndexError, TypeError):
        pass


def _load_or_error(path):
    """The property: returns a scene or None (DiffphongError); anything else propagates."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # unknown keys and degenerate faces are warnings
            return load_scene(path)
    except DiffphongError as error:
        message = str(error)
        assert message.startswith(str(path)), message  # names the file
        assert "\n" not in message, message  # one line on the command line
        event("DiffphongError")
        return None


def _renders_finitely(scene) -> None:
    event(f"rendered ({scene.shading}, {scene.raster.mode}, {scene.camera.projection})")
    small = dataclasses.replace(scene, width=8, height=6)
    image = np.asarray(jax.block_until_ready(render(small)))
    assert image.shape == (6, 8, 3)
    assert np.isfinite(image).all(), f"non-finite pixels for {scene}"


@pytest.mark.slow  # 200 mutated scenes: ~25 s; in .ci/run's slow step
@FUZZ
@given(mutations=st.lists(mutation, min_size=1, max_size=3))
def test_mutated_scene_loads_or_raises(folder, mutations):
    root, base = folder
    scene = copy.deepcopy(base)
    for kind, path, new in mutations:
        _apply(scene, kind, path, new)
    path = root / "mutated.json"
    path.write_text(json.dumps(scene))  # NaN and Infinity as Python writes them
    loaded = _load_or_error(path)
    if loaded is not None:
        _renders_finitely(loaded)


@FUZZ
@given(changes=_many_plausible(set(PLAUSIBLE) - STRUCTURAL))
def test_extreme_valid_values_render_finitely(folder, changes):
    """Values at the ends of their ranges, many fields at once, one compiled structure
    (k stays a number, so null attenuation is left to the structural test)."""
    root, base = folder
    scene = copy.deepcopy(base)
    for path, new in changes.items():
        _apply(scene, "set", path, new)
    path = root / "extreme.json"
    path.write_text(json.dumps(scene))
    loaded = _load_or_error(path)
    if loaded is not None:
        _renders_finitely(loaded)


@pytest.mark.slow
@settings(FUZZ, max_examples=120)
@given(changes=_many_plausible(set(PLAUSIBLE)))
def test_extreme_values_and_structures_render_finitely(folder, changes):
    """As above with the structural fields too (shading, raster mode, projection, culling,
    lights, meshes including degenerate faces): one compile per new structure, so slow."""
    test_extreme_valid_values_render_finitely.hypothesis.inner_test(folder, changes)


@FUZZ
@given(position=st.floats(0, 1), length=st.integers(0, 8), replacement=st.binary(max_size=6))
def test_corrupted_scene_text_loads_or_raises(folder, position, length, replacement):
    root, base = folder
    text = json.dumps(base).encode()
    at = int(position * len(text))
    path = root / "corrupted.json"
    path.write_bytes(text[:at] + replacement + text[at + length:])
    loaded = _load_or_error(path)
    if loaded is not None:
        _renders_finitely(loaded)


json_documents = st.recursive(
    st.one_of(st.none(), st.booleans(), st.sampled_from(NUMBERS), st.text(max_size=6)),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.sampled_from(["image", "camera", "objects", "lights", "width", "eye",
                                       "mesh", "material"]) | st.text(max_size=4),
                      children, max_size=4),
    max_leaves=12)


@FUZZ
@given(document=json_documents)
def test_random_json_document_raises(folder, document):
    """A random document is almost never a scene; when it is not, the error is ours."""
    root, _ = folder
    path = root / "random.json"
    path.write_text(json.dumps(document))
    loaded = _load_or_error(path)
    if loaded is not None:
        _renders_finitely(loaded)
