"""Scene files: defaults of SCENE_FORMAT.md, grey shorthands, relative mesh paths, round trip."""

import dataclasses
import json

import equinox as eqx
import jax
import numpy as np

import diffphong

from scenes import icosphere, material, scene_dict, write_scene


def _minimal(tmp_path):
    write_scene(tmp_path / "meshes", {"objects": []}, {"ball.obj": icosphere(1)}, name="unused.json")
    data = {"image": {"width": 20, "height": 10}, "camera": {"eye": [0, 0, 3], "target": [0, 0, 0]},
            "objects": [{"mesh": "meshes/ball.obj", "material": {"diffuse": 0.5}}]}
    path = tmp_path / "minimal.json"
    path.write_text(json.dumps(data))
    return path


def test_defaults_of_the_format(tmp_path):
    scene = diffphong.load_scene(_minimal(tmp_path))
    cam = scene.camera
    np.testing.assert_array_equal(scene.background, [0, 0, 0])
    np.testing.assert_array_equal(cam.up, [0, 1, 0])
    assert float(cam.near) == np.float32(0.1) and float(cam.far) == 100.0
    assert cam.projection == "perspective" and float(cam.fov_y_deg) == 45.0
    np.testing.assert_array_equal(scene.ambient_light, [0, 0, 0])
    assert scene.attenuation_k is None and scene.lights == ()
    assert scene.shading == "phong" and scene.cull_backfaces is True
    assert scene.raster.mode == "hard" and scene.raster.faces_per_pixel == 8
    assert np.isclose(float(scene.raster.sigma), 1e-4) and np.isclose(float(scene.raster.gamma), 1e-4)
    np.testing.assert_array_equal(scene.objects[0].material.diffuse, [0.5, 0.5, 0.5])  # grey


def test_mesh_path_is_relative_to_the_scene_file(tmp_path):
    scene = diffphong.load_scene(_minimal(tmp_path))
    assert scene.objects[0].mesh.path == str((tmp_path / "meshes" / "ball.obj").resolve())
    assert scene.objects[0].mesh.vertices.shape == (42, 3)


def test_every_number_is_a_leaf(tmp_path):
    """Every float of the file is a float leaf, and the face indices are int32 leaves (data,
    not structure: another mesh of the same sizes is the same pytree structure)."""
    path = write_scene(tmp_path, scene_dict([("a.obj", material()), ("b.obj", material(0.2))],
                                            lights=[{"position": [1, 2, 3], "intensity": [1, .5, .2]},
                                                    {"position": [-1, 0, 2], "intensity": 0.3}]),
                       {"a.obj": icosphere(1), "b.obj": icosphere(1, center=(1, 0, 0))})
    scene = diffphong.load_scene(path)
    leaves = jax.tree_util.tree_leaves(scene)
    floats = [x for x in leaves if np.issubdtype(np.asarray(x).dtype, np.floating)]
    ints = [x for x in leaves if not np.issubdtype(np.asarray(x).dtype, np.floating)]
    # 3 background + camera 3*3+4 + 3 ambient + 2 lights * 6 + k + sigma, gamma
    # + per object (42 * 3 vertices + 3 * 3 + 1)
    assert sum(np.size(x) for x in floats) == 3 + 13 + 3 + 12 + 1 + 2 + 2 * (126 + 10)
    assert [np.asarray(x).dtype for x in ints] == [np.int32, np.int32]
    assert [np.shape(x) for x in ints] == [(80, 3), (80, 3)]
    assert np.array_equal(np.asarray(ints[0]), np.asarray(ints[1]))
    other = dataclasses.replace(scene.objects[1].mesh, faces=np.asarray(ints[1])[:, ::-1])
    flipped = eqx.tree_at(lambda s: s.objects[1].mesh, scene, other)
    assert jax.tree_util.tree_structure(flipped) == jax.tree_util.tree_structure(scene)


def test_save_load_round_trip(tmp_path):
    lights = [{"position": [1.5, 2, 3], "intensity": [1, .5, .25]}]
    path = write_scene(tmp_path, scene_dict([("ball.obj", material())], lights=lights,
                                            shading="gouraud", cull_backfaces=False,
                                            raster={"mode": "soft", "sigma": 3e-4, "gamma": 1e-3,
                                                    "faces_per_pixel": 4}),
                       {"ball.obj": icosphere(1)})
    scene = diffphong.load_scene(path)
    out = tmp_path / "sub"
    out.mkdir()
    diffphong.save_scene(scene, out / "copy.json", extra={"fit": {"iterations": 3}})
    data = json.loads((out / "copy.json").read_text())
    assert data["objects"][0]["mesh"] == "../ball.obj" and data["fit"] == {"iterations": 3}
    again = diffphong.load_scene(out / "copy.json")
    flat1, tree1 = jax.tree_util.tree_flatten(scene)
    flat2, tree2 = jax.tree_util.tree_flatten(again)
    assert tree1 == tree2
    for a, b in zip(flat1, flat2):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(diffphong.render(scene), diffphong.render(again))
