"""fitting.fit_batch with shadows (SCENE_FORMAT.md, "Shadows"; fitting/batch_prepare.py).

A ball over a floor at 64x64, hard shadows, three problems of two mesh size classes (so the
drawn pixels, the groups and, with a light free, the geometry are padded):
- slow: with the lights fixed (visibility cached with the pixels) and with the light free
  (visibility recomputed at every step, the geometry carried by the views), fit_batch
  recovers what `fitting.fit` recovers on each problem alone, and the truth;
- slow: the prepared batch's residuals at the truth are those of the renderer's shadowed
  image (zero), and they are not without the visibility;
- slow: a batch of soft-shadow scenes gets the soft pass's (point, triangle) pairs from a
  render (the host does not count them);
- fast (no compilation): padded views keep their visibility (padded with 1) and geometry
  (padded with zero-area faces); problems built one by one get one set of static shadow
  capacities (else they do not stack); a view without shadows is padded as before (no
  visibility, no geometry leaves).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scenes import (grid_plane, icosphere, material, perspective_camera, rotation, scene_dict,
                    transformed, write_scene)

CAMERA = perspective_camera(eye=(0.0, 1.4, 3.2), target=(0.0, -0.2, 0.0))
FLOOR = [0.4, 0.4, 0.5]
#: (ball mesh, light position, ball diffuse): two problems of one size class, one of another
CASES = [("ball2.obj", [1.2, 2.2, 1.0], [0.7, 0.5, 0.3]),
         ("ball2.obj", [-1.0, 2.5, 0.5], [0.3, 0.6, 0.5]),
         ("ball1.obj", [0.8, 2.0, -0.5], [0.5, 0.5, 0.2])]


def _scene(ball, light, diffuse, floor=FLOOR) -> dict:
    return scene_dict([(ball, material(diffuse=diffuse, specular=0.2)),
                       ("floor.obj", material(diffuse=floor, specular=0.2))],
                      width=64, height=64, camera=CAMERA,
                      lights=[{"position": light, "intensity": 6.0}], shadows={})


def _problems(folder):
    """Truth scenes, starts (reflectances 10-25% off; with the light moved by 10% of its
    distance, and with it where it is) and the renderer's shadowed targets."""
    from diffphong import load_scene, render

    meshes = {"ball2.obj": icosphere(2, 0.55), "ball1.obj": icosphere(1, 0.55),
              "floor.obj": transformed(grid_plane(4.0, 2), rotation([1, 0, 0], -90),
                                       (0.0, -0.7, 0.0))}
    truths, starts = [], {"diffuse": [], "diffuse,light_position": []}
    for i, (ball, light, diffuse) in enumerate(CASES):
        truths.append(load_scene(write_scene(folder, _scene(ball, light, diffuse), meshes,
                                             name=f"truth{i}.json")))
        for free, moved in (("diffuse", light), ("diffuse,light_position",
                                                 [1.1 * x for x in light])):
            starts[free].append(load_scene(write_scene(folder, _scene(
                ball, moved, [1.25 * x for x in diffuse], [0.9 * x for x in FLOOR]), meshes,
                name=f"start{i}_{len(free)}.json")))
    return truths, starts, [np.asarray(render(t)) for t in truths]


@pytest.fixture(scope="module")
def problems(tmp_path_factory):
    return _problems(tmp_path_factory.mktemp("batch_shadows"))


@pytest.mark.slow  # each free set compiles a shadowed batch and fits alone: minutes
@pytest.mark.parametrize("free", ["diffuse", "diffuse,light_position"])
def test_fit_batch_with_shadows_matches_fitting_alone(problems, free):
    import fitting

    truths, starts, targets = problems
    starts = starts[free]
    together = fitting.fit_batch(starts, targets, free)
    alone = [fitting.fit(s, t, free) for s, t in zip(starts, targets)]
    assert together[0].programs["size_classes"] == 2
    for b, a, (_, light, diffuse) in zip(together, alone, CASES):
        assert b.result == a.result == "successful"
        for name in a.values:
            np.testing.assert_allclose(b.values[name], a.values[name], rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(b.values["diffuse"], [diffuse, FLOOR], rtol=1e-4)
        if "light_position" in free:
            np.testing.assert_allclose(b.values["light_position"], light, rtol=1e-4)


@pytest.mark.slow  # compiles the shadow pass of two size classes
@pytest.mark.parametrize("free", ["diffuse", "diffuse,light_position"])
def test_prepared_batch_explains_the_shadowed_targets(problems, free):
    """At the truth the batch's residuals are the renderer's (zero: the targets are its
    images, shadows and all); with every point lit they are not (the shadows are missing)."""
    import jax

    from fitting import batch
    from fitting.objective import residuals

    truths, _, targets = problems
    prepared = batch.prepare_problems(truths, targets, free)
    view = prepared.problems.views[0]
    if "light_position" in free:
        assert view.visibility is None and view.geometry is not None
    else:
        assert view.visibility is not None and view.geometry is None
    r = np.asarray(jax.vmap(residuals)(prepared.theta0, prepared.problems))
    for i, rows in enumerate(prepared.rows):
        assert np.abs(r[i][rows]).max() < 1e-4, i
    lit = dataclasses.replace(prepared.problems, scenes=tuple(
        dataclasses.replace(s, shadows=None) for s in prepared.problems.scenes))
    unshadowed = np.asarray(jax.vmap(residuals)(prepared.theta0, lit))
    for i, rows in enumerate(prepared.rows):
        assert (np.abs(unshadowed[i][rows]) > 1e-2).mean() > 0.02, i


# ---------------------------------------------------------------- padding (no compilation)


def _pixel_view(n, shadows: str | None, vertices=5, faces=4):
    from diffphong import Geometry
    from fitting.objective import View

    rng = np.random.default_rng(n)
    rows = lambda k=3: rng.uniform(0.1, 1.0, (n, k)).astype(np.float32)  # noqa: E731
    geometry = visibility = None
    if shadows == "moving":
        geometry = Geometry(vertices=rows()[:1].repeat(vertices, 0),
                            vertex_normals=rows()[:1].repeat(vertices, 0),
                            faces=np.arange(3 * faces, dtype=np.int32).reshape(faces, 3) % vertices,
                            face_object=np.zeros(faces, np.int32),
                            vertex_object=np.zeros(vertices, np.int32))
    elif shadows == "fixed":
        visibility = (rng.integers(0, 2, (n, 1)).astype(np.float32),)
    return View(target=rows(), sqrt_weight=rows(), background=np.float32(0.0), points=rows(),
                normals=rows(), view_dirs=rows(), object_index=np.zeros(n, np.int32),
                geometry=geometry, visibility=visibility, kind="pixels")


def test_padded_pixel_views_keep_their_shadows():
    from fitting.batch_padding import Shapes, padded_view

    view = _pixel_view(4, "fixed")
    out = padded_view(view, Shapes(8, 8, 7, 0, 0))
    assert len(out.visibility) == 1 and out.visibility[0].shape == (7, 1)
    np.testing.assert_array_equal(out.visibility[0][:4], view.visibility[0])
    np.testing.assert_array_equal(out.visibility[0][4:], 1.0)
    assert out.geometry is None

    view = _pixel_view(4, "moving", vertices=5, faces=4)
    out = padded_view(view, Shapes(8, 8, 6, 9, 10))
    assert out.visibility is None
    assert out.geometry.vertices.shape == (9, 3) and out.geometry.faces.shape == (10, 3)
    np.testing.assert_array_equal(out.geometry.faces[:4], view.geometry.faces)
    np.testing.assert_array_equal(out.geometry.faces[4:], 0)  # zero-area: occlude nothing
    np.testing.assert_array_equal(out.geometry.vertices[:5], view.geometry.vertices)


def test_padded_pixel_view_without_shadows_is_as_before():
    import jax

    from fitting.batch_padding import Shapes, padded_view

    out = padded_view(_pixel_view(4, None), Shapes(8, 8, 6, 0, 0))
    assert out.visibility is None and out.geometry is None
    # the leaves of a pixels view without shadows, as before shadows were carried
    fields = [f.name for f in dataclasses.fields(out) if isinstance(getattr(out, f.name),
                                                                     np.ndarray | np.generic)]
    assert fields == ["target", "sqrt_weight", "background", "points", "normals", "view_dirs",
                      "object_index"]
    assert len(jax.tree_util.tree_leaves(out)) == 7


@dataclasses.dataclass(frozen=True)
class _SceneStub:
    """Only a scene's `shadows` is read (and replaced) when capacities are unified."""
    shadows: object


def test_problems_built_alone_get_one_set_of_shadow_capacities():
    from diffphong.scene import Shadows
    from fitting.batch_prepare import unify_shadow_capacities
    from fitting.objective import Problem

    shadows_a = Shadows(bias=np.float32(1e-3), width=np.float32(1e-4), pairs=4096, wide=64,
                        slots=1)
    shadows_b = dataclasses.replace(shadows_a, pairs=16384, wide=32, slots=2)
    a = Problem(scenes=(_SceneStub(shadows_a),), views=(), layout=None)
    b = Problem(scenes=(_SceneStub(shadows_b),), views=(), layout=None)
    for p in unify_shadow_capacities([a, b]):
        s = p.scenes[0].shadows
        assert (s.pairs, s.wide, s.slots) == (16384, 64, 2)
    plain = Problem(scenes=(_SceneStub(None),), views=(), layout=None)
    assert unify_shadow_capacities([plain, plain])[0] is plain



@pytest.mark.slow  # a soft render with shadows, sized twice: ~20 s cold
def test_soft_scenes_get_the_soft_pairs_they_need(tmp_path):
    """The host counts the binning's pairs, not the soft pass's (point, triangle) pairs: a
    batch of soft-shadow scenes gets those from a render (the first guess is too few here),
    so that its shading, traced with them, has room."""
    import equinox as eqx

    from diffphong import canonicalize, load_scene, pad_scene, render_with_capacities
    from diffphong.render import counted_capacities
    from diffphong.shadow_binning import DEFAULT_SLOTS
    from fitting.batch_prepare import common_shadow_capacities

    meshes = {"ball1.obj": icosphere(1, 0.55),
              "floor.obj": transformed(grid_plane(4.0, 2), rotation([1, 0, 0], -90),
                                       (0.0, -0.7, 0.0))}
    d = _scene(*CASES[2])
    d["raster"] = {"mode": "soft"}
    d["shadows"] = {"width": 1e-3}
    scene = canonicalize(pad_scene(load_scene(write_scene(tmp_path, d, meshes))))
    sized = common_shadow_capacities([scene], False)[0]
    caps = counted_capacities(sized)._replace(
        shadow_pairs=sized.shadows.pairs, shadow_wide=sized.shadows.wide,
        shadow_slots=sized.shadows.slots)
    _, stats = eqx.filter_jit(render_with_capacities)(sized, caps)
    assert DEFAULT_SLOTS < int(stats.shadow_slots_needed) <= sized.shadows.slots
