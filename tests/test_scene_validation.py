"""Validation at the loader boundary: exact messages, warnings for unknown keys, degenerate
faces warned about and handled (no pixels, no NaN gradients), camera geometry limits, target
image checks."""

from __future__ import annotations

import json
import os
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffphong import load_scene, render, save_scene, scene_from_dict
from diffphong.errors import DiffphongError
from diffphong.validate import MAX_IMAGE_SIDE, check_image, check_image_size

sys.path.insert(0, os.path.dirname(__file__))
import scenes  # noqa: E402


@pytest.fixture
def base(tmp_path):
    vertices, faces = scenes.icosphere(1)
    scenes.write_obj(tmp_path / "sphere.obj", vertices, faces)
    data = scenes.scene_dict([("sphere.obj", scenes.material())], width=16, height=12)
    return tmp_path, data


def _error(data, path) -> str:
    with pytest.raises(DiffphongError) as info:
        scene_from_dict(data, str(path))
    return str(info.value)


@pytest.mark.parametrize("changes, message", [
    ({"camera__fov_y_deg": 180.0},
     "camera.fov_y_deg: 180 is not allowed; it must be in (0, 180)"),
    ({"camera__near": 3.0, "camera__far": 2.0},
     "camera.near: 3 is not less than camera.far (2); near must be less than far"),
    ({"image__height": 0},
     f"image.height: 0 is not allowed; it must be an integer from 1 to {MAX_IMAGE_SIDE}"),
    ({"attenuation_k": -2},
     "attenuation_k: -2 is not allowed; it must be >= 0"),
    ({"shading": "Phong"},
     "shading: 'Phong' is not one of 'phong', 'gouraud', 'flat'"),
    ({"ambient_light": [0.1, 0.1]},
     "ambient_light: expected 3 numbers (or one number for a grey triple), got [0.1, 0.1]"),
    ({"camera__up": [0.0, 0.0, 0.0]},
     "camera.up: [0.0, 0.0, 0.0] is the zero vector; it must be a direction that is not "
     "parallel to target - eye"),
    ({"raster__faces_per_pixel": True},
     "raster.faces_per_pixel: expected an integer from 1 to 128, got true"),
])
def test_message_names_file_field_value_and_what_is_allowed(base, changes, message):
    folder, data = base
    path = folder / "scene.json"
    assert _error(scenes.with_changes(data, **changes), path) == f"{path}: {message}"


def test_material_messages_name_the_object(base):
    folder, data = base
    data["objects"].append({"mesh": "sphere.obj", "material": {"shininess": -3}})
    message = _error(data, folder / "s.json")
    assert "objects[1].material.shininess: -3 is not allowed; it must be > 0" in message


def test_up_vector_limit_is_where_the_camera_breaks_down(base):
    """An up vector 0.01 degrees off the view direction is refused; 1 degree off works and
    renders finitely (the camera's right vector is then well defined)."""
    folder, data = base
    eye = np.array(data["camera"]["eye"])
    forward = -eye / np.linalg.norm(eye)  # target is the origin
    side = np.cross(forward, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    for degrees, ok in ((0.01, False), (1.0, True)):
        a = np.radians(degrees)
        up = (np.cos(a) * forward + np.sin(a) * side).tolist()
        changed = scenes.with_changes(data, camera__up=up)
        if ok:
            image = np.asarray(render(scene_from_dict(changed, str(folder / "s.json"))))
            assert np.isfinite(image).all() and image.max() > 0
        else:
            assert "camera.up" in _error(changed, folder / "s.json")


def test_eye_and_target_equal_in_float32(base):
    folder, data = base
    changed = scenes.with_changes(data, camera__eye=[1000.0, 0.0, 0.0],
                                  camera__target=[1000.0 + 1e-5, 0.0, 0.0])
    assert np.float32(1000.0) == np.float32(1000.0 + 1e-5)  # the reason for the check
    assert "camera.target" in _error(changed, folder / "s.json")


def test_unknown_keys_warn_and_change_nothing(base):
    folder, data = base
    extended = json.loads(json.dumps(data))
    extended["tone_mapping"] = "aces"
    extended["camera"]["aperture"] = 2.8
    extended["lights"][0]["kind"] = "point"
    extended["fit"] = {"result": "success"}  # a section this project writes: no warning
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = scene_from_dict(extended, str(folder / "s.json"))
    messages = sorted(str(w.message) for w in caught)
    assert len(messages) == 3, messages
    assert any("camera.aperture: unknown key" in m for m in messages)
    assert any("lights[0].kind: unknown key" in m for m in messages)
    assert any(": tone_mapping: unknown key" in m for m in messages)
    plain = scene_from_dict(data, str(folder / "s.json"))
    assert jax.tree_util.tree_structure(scene) == jax.tree_util.tree_structure(plain)
    for a, b in zip(jax.tree_util.tree_leaves(scene), jax.tree_util.tree_leaves(plain)):
        np.testing.assert_array_equal(a, b)


def test_saved_scene_loads_without_warnings(base, tmp_path):
    folder, data = base
    scene = scene_from_dict(data, str(folder / "s.json"))
    save_scene(scene, folder / "saved.json", extra={"fit": {"iterations": 3}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_scene(folder / "saved.json")


def test_number_limits(base):
    folder, data = base
    assert "out of range" in _error(scenes.with_changes(data, attenuation_k=10**400),
                                    folder / "s.json")
    assert "out of range" in _error(scenes.with_changes(data, camera__eye=[0, 0, 1e16]),
                                    folder / "s.json")
    (folder / "deep.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(DiffphongError, match="nested too deeply"):
        load_scene(folder / "deep.json")


# ---------------------------------------------------------------------- degenerate faces


def _plane_with_degenerate_faces(folder):
    """A 2x2 grid plane facing the camera plus three zero-area faces on its vertices."""
    vertices, faces = scenes.grid_plane(size=2.0, cells=2)
    degenerate = np.array([[0, 0, 1], [0, 1, 2], [4, 4, 4]])  # repeated, collinear, a point
    assert np.allclose(vertices[[0, 1, 2], 1], vertices[0, 1]) or np.allclose(
        vertices[[0, 1, 2], 0], vertices[0, 0])  # 0, 1, 2 lie on one grid line
    scenes.write_obj(folder / "clean.obj", vertices, faces)
    scenes.write_obj(folder / "dirty.obj", vertices, np.concatenate([faces, degenerate]))
    return scenes.scene_dict([("clean.obj", scenes.material())], width=20, height=16,
                             camera=scenes.perspective_camera(eye=(0.3, 0.2, 3.0)))


def test_degenerate_faces_warn_and_cover_no_pixels(tmp_path):
    data = _plane_with_degenerate_faces(tmp_path)
    clean = scene_from_dict(data, str(tmp_path / "s.json"))
    dirty_data = json.loads(json.dumps(data))
    dirty_data["objects"][0]["mesh"] = "dirty.obj"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dirty = scene_from_dict(dirty_data, str(tmp_path / "s.json"))
    assert [str(w.message) for w in caught if "degenerate" in str(w.message)] == [
        f"{tmp_path / 'dirty.obj'}: 3 of 11 faces are degenerate (zero area); they are kept "
        "and cover no pixels"]
    # per-pixel shading interpolates vertex normals: zero-area faces must add nothing to them
    a, b = np.asarray(render(clean)), np.asarray(render(dirty))
    assert a.max() > 0.1  # the plane is lit and in view
    np.testing.assert_allclose(b, a, atol=1e-6)


@pytest.mark.slow  # ~15 s cold; in .ci/run's slow step
def test_degenerate_faces_keep_gradients_finite(tmp_path):
    """Vertex, light and material gradients with zero-area faces present, hard and soft."""
    import dataclasses

    data = _plane_with_degenerate_faces(tmp_path)
    data["objects"][0]["mesh"] = "dirty.obj"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = scene_from_dict(data, str(tmp_path / "s.json"))
    for mode in ("hard", "soft"):
        s = dataclasses.replace(scene, raster=dataclasses.replace(scene.raster, mode=mode))
        render(s)  # sizes the rasterizer's capacities outside the gradient trace
        grads = jax.grad(lambda t: jnp.sum(render(t) ** 2), allow_int=True)(s)
        leaves = [g for g in jax.tree_util.tree_leaves(grads) if g.dtype != jax.dtypes.float0]
        assert all(np.isfinite(np.asarray(g)).all() for g in leaves), mode
        assert np.abs(np.asarray(grads.objects[0].material.diffuse)).max() > 0


# --------------------------------------------------------------------------- images


def test_check_image():
    good = np.full((6, 8, 3), 0.5, np.float32)
    assert check_image(good, "t.exr", width=8, height=6).shape == (6, 8, 3)
    with pytest.raises(DiffphongError, match=r"t.exr: image is 8x6 pixels; the scene renders "
                                             r"16x12"):
        check_image(good, "t.exr", width=16, height=12)
    bad = good.copy()
    bad[2, 3, 1] = np.nan
    bad[4, 0, 0] = -np.inf
    with pytest.raises(DiffphongError, match=r"t.exr: image has 2 pixels with non-finite "
                                             r"values, NaN or infinite \(first at row 2, column 3"):
        check_image(bad, "t.exr")
    with pytest.raises(DiffphongError, match=r"shape \(6, 8\)"):
        check_image(good[:, :, 0], "t.exr")


@pytest.mark.parametrize("width, height, ok", [(1, 1, True), (MAX_IMAGE_SIDE, 4, True),
                                               (0, 4, False), (4, -1, False),
                                               (MAX_IMAGE_SIDE + 1, 4, False),
                                               (True, 4, False), (2.0, 4, False)])
def test_check_image_size(width, height, ok):
    if ok:
        check_image_size(width, height, "--")
    else:
        with pytest.raises(DiffphongError, match=r"^--(width|height): .* from 1 to 16384"):
            check_image_size(width, height, "--")
