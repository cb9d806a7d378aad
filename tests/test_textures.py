"""Textures and vertex colours (SCENE_FORMAT.md, "Beyond the lecture's model") against the
reference (tests/reference.py, written from the page, sharing no code with diffphong).

- Hard mode, with test_hard_vs_reference.py's criterion: at most 1% of pixels off by more
  than 1e-3, median under 1e-5. Soft mode, with test_soft_vs_reference.py's: median under
  1e-6 and every pixel but the K-nearest ties within 1e-4. In float64 (slow): 1e-9.
- Cases: a texture on each of ambient, diffuse, specular and shininess; PNG (sRGB) and EXR
  (linear); a UV seam on a sphere whose vertex normals are computed (one vertex, two vt: the
  seam must neither split the normals nor blend across); 1x1 and 2x3 textures with
  coordinates outside [0, 1] (the clamp); vertex colours from an 8-bit binary PLY and a
  float ASCII PLY; texture coordinates from a PLY; textures, vertex colours and constants
  in one scene; grey and RGBA textures; a textured floor clipped at the near plane; textures
  with shadows, supersampling and the Blinn lobe; a checker plane seen at a grazing angle,
  which screen-space (affine) interpolation of the coordinates fails (checked on the
  reference itself); phong, gouraud and flat; perspective and orthographic. Every file kind
  the page names, and PLYs as other tools write them (slow).
- A hand-derived case: an orthographic view of a unit square, ambient only, 2x2 texture
  (EXR, and PNG with its sRGB decode written out).
- The loaded scene's leaves: texels (row 0 the file's top row), uv per corner, colours.
- Gradients (slow) with respect to every texel of 4x4 textures (diffuse, shininess) and
  every vertex colour of a small PLY, against float64 central differences, hard and soft.
- Loader errors, each one DiffphongError naming the file and the field.

The default run holds six renders (about 55 s cold, 25 s warm, on 2 cores); the rest of
the matrix is marked slow.
"""

import re

import numpy as np
import pytest

import diffphong
from reference import render_hard, render_soft, srgb_to_linear
from scenes import (assert_matches_reference, grid_plane, icosphere, material,
                    orthographic_camera, perspective_camera, planar_uv, rotation,
                    scene_dict, transformed, uv_sphere, write_obj, write_obj_uv, write_ply,
                    write_scene, write_texture)

LIGHTS = [{"position": [2.0, 2.5, 3.0], "intensity": [4.0, 3.2, 2.4]},
          {"position": [-3.0, 0.5, 1.5], "intensity": [0.8, 1.6, 3.2]}]
SOFT = {"mode": "soft", "sigma": 3e-3, "gamma": 1e-2, "faces_per_pixel": 8}
PERSPECTIVE = perspective_camera(eye=(0.3, 0.5, 3.0))
ORTHOGRAPHIC = orthographic_camera(eye=(0.3, 0.5, 3.0), ortho_height=2.4)


# --------------------------------------------------------------------------- fixtures


def _checker(rows, columns, a, b, cell=1):
    """A (rows, columns, 3) checker of colours a and b in cells of ``cell`` texels."""
    i, j = np.meshgrid(np.arange(rows), np.arange(columns), indexing="ij")
    odd = ((i // cell + j // cell) % 2 == 1)[..., None]
    return np.where(odd, np.asarray(b), np.asarray(a))


def seam_sphere(n_lat=8, n_lon=12):
    """A UV sphere (shared vertices, so computed normals are smooth across the seam) with
    spherical texture coordinates per corner: u = phi / 2 pi, v = 1 - theta / pi. The faces
    of the last column give their phi = 0 corners u = 1: those vertices have two vt. Pole
    corners take the mean u of their face's other corners. Rotated so that the seam
    (phi = 0, +x) faces the camera a little left of centre."""
    vertices, faces = uv_sphere(n_lat, n_lon)
    x, y, z = vertices.T
    u = (np.arctan2(z, x) % (2 * np.pi)) / (2 * np.pi)
    v = 1 - np.arccos(np.clip(y, -1, 1)) / np.pi
    uv = np.stack([u[faces], v[faces]], -1)  # (F, 3, 2)
    wraps = uv[..., 0].max(1) > 0.5
    uv[..., 0] = np.where(wraps[:, None] & (uv[..., 0] < 1e-9), 1.0, uv[..., 0])
    poles = np.abs(vertices[faces][..., 1]) > 1 - 1e-9
    for f, c in zip(*np.nonzero(poles)):
        uv[f, c, 0] = uv[f, [k for k in range(3) if k != c], 0].mean()
    return transformed((vertices, faces), rotation([0, 1, 0], -75)) + (uv,)


def coloured_sphere(eight_bit: bool):
    """An icosphere whose vertices carry smooth colours: uint8 codes (sRGB) or linear floats."""
    vertices, faces = transformed(icosphere(2, 0.9), rotation([1, 1, 0], 25))
    smooth = 0.5 + 0.45 * np.sin(3.0 * vertices @ np.array([[1, 0.3, 0], [0, 1, 0.4],
                                                             [0.5, 0, 1]]).T + [0, 1, 2])
    colours = np.round(smooth * 255).astype(np.uint8) if eight_bit else smooth.astype(np.float32)
    return vertices, faces, colours


BACK = ("back.obj", material(ambient=0.05, diffuse=[0.3, 0.35, 0.4], specular=0.1,
                             shininess=5.0))


def _write_back(folder):
    """An untextured square behind the sphere (an OBJ without vt): objects mix."""
    write_obj(folder / "back.obj", *transformed(grid_plane(2.0, 2), None, (0.7, -0.4, -1.3)))


def _sphere_case(folder, textures, *, shading, camera, raster=None, back=True):
    """The seam sphere with ``textures`` ({material name: texture file}) on the default
    material (a PNG checker is written as diffuse.png, an EXR one as the others)."""
    vertices, faces, uv = seam_sphere()
    write_obj_uv(folder / "sphere.obj", vertices, faces, uv)
    write_texture(folder / "diffuse.png", _checker(4, 8, (230, 60, 40), (40, 120, 220))
                  .astype(np.uint8))
    write_texture(folder / "specular.png", _checker(4, 8, (250, 250, 250), (20, 20, 20))
                  .astype(np.uint8))
    write_texture(folder / "shininess.exr", _checker(4, 8, [3.0] * 3, [80.0] * 3))
    write_texture(folder / "ambient.exr", _checker(4, 8, [0.9, 0.1, 0.1], [0.1, 0.1, 0.9]))
    mat = material(specular=0.5)
    mat.update({name: {"texture": file} for name, file in textures.items()})
    objects = [("sphere.obj", mat)]
    if back:
        _write_back(folder)
        objects.append(BACK)
    return scene_dict(objects, width=40, height=32, camera=camera, lights=LIGHTS,
                      shading=shading, ambient_light=0.3, raster=raster or {"mode": "hard"})


def _tiny_case(folder, shape, *, shading, camera, raster=None):
    """A tilted plane with coordinates from -0.25 to 1.25 (the clamp) and a texture of
    ``shape`` (1x1 or 2x3) on diffuse and ambient."""
    vertices, faces = transformed(grid_plane(2.0, 4), rotation([1, 0.4, 0], -30))
    write_obj_uv(folder / "plane.obj", vertices, faces,
                 planar_uv(*grid_plane(2.0, 4), scale=(0.75, 0.75)))
    rng = np.random.default_rng(7)
    write_texture(folder / "tiny.exr", rng.uniform(0.1, 0.9, shape + (3,)))
    mat = material(ambient={"texture": "tiny.exr"}, diffuse={"texture": "tiny.exr"})
    return scene_dict([("plane.obj", mat)], width=40, height=32, camera=camera,
                      lights=LIGHTS, shading=shading, ambient_light=0.3,
                      raster=raster or {"mode": "hard"})


def _colours_case(folder, eight_bit, *, shading, camera, raster=None):
    """The coloured icosphere as a PLY (8-bit: binary; float: ASCII), colours on diffuse
    (8-bit also on ambient)."""
    vertices, faces, colours = coloured_sphere(eight_bit)
    write_ply(folder / "sphere.ply", vertices, faces, colors=colours, binary=eight_bit)
    mat = material(diffuse={"vertex_colors": True})
    if eight_bit:
        mat["ambient"] = {"vertex_colors": True}
    _write_back(folder)
    return scene_dict([("sphere.ply", mat), BACK], width=40, height=32, camera=camera,
                      lights=LIGHTS, shading=shading, ambient_light=0.3,
                      raster=raster or {"mode": "hard"})


def _ply_uv_case(folder, *, shading, camera, raster=None):
    """Texture coordinates from a PLY's per-vertex ``s t``, with its normals."""
    vertices, faces = icosphere(2, 0.9)
    uv = np.stack([0.5 + 0.5 * vertices[:, 0], 0.5 + 0.5 * vertices[:, 1]], -1)
    write_ply(folder / "sphere.ply", vertices, faces, normals=vertices, uv=uv,
              uv_names=("s", "t"))
    write_texture(folder / "diffuse.png", _checker(6, 6, (230, 200, 40), (40, 60, 200))
                  .astype(np.uint8))
    return scene_dict([("sphere.ply", material(diffuse={"texture": "diffuse.png"}))],
                      width=40, height=32, camera=camera, lights=LIGHTS, shading=shading,
                      ambient_light=0.3, raster=raster or {"mode": "hard"})


def _grazing_case(folder, *, shading="phong", raster=None, camera=None):
    """Two big triangles receding from a close perspective camera, with an 8x8 checker (EXR)
    on diffuse and ambient: the depths of a triangle's corners differ by a factor of ~5, so
    screen-space interpolation of the coordinates would misplace the checker by texels."""
    vertices, faces = grid_plane(2.0, 1)
    write_obj_uv(folder / "plane.obj", *transformed((vertices, faces), rotation([1, 0, 0], -72)),
                 planar_uv(vertices, faces))
    write_texture(folder / "checker.exr", _checker(8, 8, [0.9, 0.8, 0.1], [0.05, 0.1, 0.6]))
    mat = material(ambient={"texture": "checker.exr"}, diffuse={"texture": "checker.exr"},
                   specular=0.2)
    camera = camera or perspective_camera(eye=(0.0, 0.35, 1.6), target=(0.0, 0.0, -0.2),
                                          fov_y_deg=60.0)
    return scene_dict([("plane.obj", mat)], width=40, height=32, camera=camera,
                      lights=[{"position": [0.5, 2.0, 1.0], "intensity": 3.0}],
                      shading=shading, ambient_light=0.4, raster=raster or {"mode": "hard"})


def _mixed_case(folder, *, shading, camera, raster=None, eight_bit=True):
    """A textured sphere (OBJ vt, PNG on diffuse) beside a vertex-coloured one (8-bit binary
    or float ASCII PLY, on diffuse and specular) and the untextured square: three kinds of
    material at once."""
    vertices, faces, uv = seam_sphere(6, 10)
    write_obj_uv(folder / "left.obj", vertices * 0.6 + [-0.7, 0.1, 0.0], faces, uv)
    write_texture(folder / "diffuse.png", _checker(4, 8, (230, 60, 40), (40, 120, 220))
                  .astype(np.uint8))
    vertices, faces, colours = coloured_sphere(eight_bit)
    write_ply(folder / "right.ply", vertices * 0.6 + [0.7, -0.1, 0.2], faces, colors=colours,
              binary=eight_bit)
    _write_back(folder)
    objects = [("left.obj", material(diffuse={"texture": "diffuse.png"})),
               ("right.ply", material(diffuse={"vertex_colors": True},
                                      specular={"vertex_colors": True}, shininess=30.0)),
               BACK]
    return scene_dict(objects, width=40, height=32, camera=camera, lights=LIGHTS,
                      shading=shading, ambient_light=0.3, raster=raster or {"mode": "hard"})


def _channels_case(folder, *, shading, camera, raster=None):
    """A grey (one-channel) EXR on diffuse, read as grey RGB, and an RGBA PNG on specular
    whose alpha varies: the stored colour is used (not multiplied by alpha), alpha dropped."""
    vertices, faces, uv = seam_sphere()
    write_obj_uv(folder / "sphere.obj", vertices, faces, uv)
    write_texture(folder / "grey.exr", _checker(4, 8, [0.8] * 3, [0.2] * 3)[..., :1])
    rgba = np.concatenate([_checker(4, 8, (250, 200, 150), (30, 60, 90)),
                           _checker(4, 8, [40], [255], cell=2)], -1)
    write_texture(folder / "rgba.png", rgba.astype(np.uint8))
    mat = material(diffuse={"texture": "grey.exr"}, specular={"texture": "rgba.png"})
    return scene_dict([("sphere.obj", mat)], width=40, height=32, camera=camera,
                      lights=LIGHTS, shading=shading, ambient_light=0.3,
                      raster=raster or {"mode": "hard"})


def _floor_case(folder, *, shading, camera=None, raster=None, extensions=False):
    """A checker floor that reaches behind the eye (clipped at the near plane: clipping
    changes what is drawn, never how it is shaded). With ``extensions``: a textured sphere
    on it casting a shadow, supersampling 2, the Blinn lobe on the floor."""
    plane = grid_plane(20.0, 4)
    write_obj_uv(folder / "floor.obj", *transformed(plane, rotation([1, 0, 0], -90),
                                                    (0.0, -0.8, 0.0)),
                 planar_uv(*plane, scale=(0.05, 0.05)))
    write_texture(folder / "floor.exr", _checker(8, 8, [0.9, 0.8, 0.1], [0.05, 0.1, 0.6]))
    floor = material(diffuse={"texture": "floor.exr"}, ambient={"texture": "floor.exr"},
                     specular=0.3)
    objects = [("floor.obj", floor)]
    top = {}
    if extensions:
        floor["specular_model"] = "blinn"
        vertices, faces, uv = seam_sphere(6, 10)
        write_obj_uv(folder / "sphere.obj", vertices * 0.7 + [0.0, -0.1, 0.0], faces, uv)
        write_texture(folder / "diffuse.png", _checker(4, 8, (230, 60, 40), (40, 120, 220))
                      .astype(np.uint8))
        objects.append(("sphere.obj", material(diffuse={"texture": "diffuse.png"})))
        top["shadows"] = {}
        raster = dict(raster or {"mode": "hard"}, supersampling=2)
    return scene_dict(objects, width=40, height=32, camera=camera or PERSPECTIVE,
                      lights=LIGHTS, shading=shading, ambient_light=0.3,
                      raster=raster or {"mode": "hard"}, **top)


def _build(folder, case):
    kind, kwargs = CASES[case]
    return {"sphere": _sphere_case, "tiny": _tiny_case, "colours": _colours_case,
            "ply-uv": _ply_uv_case, "grazing": _grazing_case, "mixed": _mixed_case,
            "channels": _channels_case, "floor": _floor_case}[kind](folder, **kwargs)


CASES = {
    # hard mode
    "diffuse-png-phong-perspective": ("sphere", dict(textures={"diffuse": "diffuse.png"},
                                                     shading="phong", camera=PERSPECTIVE)),
    "diffuse-png-gouraud-orthographic": ("sphere", dict(textures={"diffuse": "diffuse.png"},
                                                        shading="gouraud",
                                                        camera=ORTHOGRAPHIC)),
    "diffuse-png-flat-perspective": ("sphere", dict(textures={"diffuse": "diffuse.png"},
                                                    shading="flat", camera=PERSPECTIVE)),
    "specular-png-phong-orthographic": ("sphere", dict(textures={"specular": "specular.png"},
                                                       shading="phong", camera=ORTHOGRAPHIC)),
    "shininess-exr-phong-perspective": ("sphere", dict(
        textures={"shininess": "shininess.exr"}, shading="phong", camera=PERSPECTIVE)),
    "ambient-exr-flat-orthographic": ("sphere", dict(textures={"ambient": "ambient.exr"},
                                                     shading="flat", camera=ORTHOGRAPHIC)),
    "all-four-gouraud-perspective": ("sphere", dict(
        textures={"ambient": "ambient.exr", "diffuse": "diffuse.png",
                  "specular": "specular.png", "shininess": "shininess.exr"},
        shading="gouraud", camera=PERSPECTIVE)),
    "tiny-1x1-flat-perspective": ("tiny", dict(shape=(1, 1), shading="flat",
                                               camera=PERSPECTIVE)),
    "tiny-2x3-phong-orthographic": ("tiny", dict(shape=(2, 3), shading="phong",
                                                 camera=ORTHOGRAPHIC)),
    "tiny-2x3-gouraud-perspective": ("tiny", dict(shape=(2, 3), shading="gouraud",
                                                  camera=PERSPECTIVE)),
    "colours-8bit-phong-perspective": ("colours", dict(eight_bit=True, shading="phong",
                                                       camera=PERSPECTIVE)),
    "colours-8bit-gouraud-orthographic": ("colours", dict(eight_bit=True, shading="gouraud",
                                                          camera=ORTHOGRAPHIC)),
    "colours-float-flat-perspective": ("colours", dict(eight_bit=False, shading="flat",
                                                       camera=PERSPECTIVE)),
    "colours-float-phong-orthographic": ("colours", dict(eight_bit=False, shading="phong",
                                                         camera=ORTHOGRAPHIC)),
    "ply-uv-phong-perspective": ("ply-uv", dict(shading="phong", camera=PERSPECTIVE)),
    "grazing-checker-phong": ("grazing", dict(shading="phong")),
    "grazing-checker-gouraud": ("grazing", dict(shading="gouraud")),
    "mixed-phong-perspective": ("mixed", dict(shading="phong", camera=PERSPECTIVE)),
    "mixed-gouraud-orthographic": ("mixed", dict(shading="gouraud", camera=ORTHOGRAPHIC)),
    "mixed-float-flat-orthographic": ("mixed", dict(shading="flat", camera=ORTHOGRAPHIC,
                                                    eight_bit=False)),
    "grey-exr-rgba-png-phong-perspective": ("channels", dict(shading="phong",
                                                             camera=PERSPECTIVE)),
    "floor-behind-eye-phong": ("floor", dict(shading="phong")),
    "floor-behind-eye-gouraud": ("floor", dict(shading="gouraud")),
    "floor-shadows-supersampling-blinn-phong": ("floor", dict(shading="phong",
                                                              extensions=True)),
    # soft mode
    "soft-diffuse-png-phong-perspective": ("sphere", dict(
        textures={"diffuse": "diffuse.png"}, shading="phong", camera=PERSPECTIVE,
        raster=SOFT)),
    "soft-all-four-flat-orthographic": ("sphere", dict(
        textures={"ambient": "ambient.exr", "diffuse": "diffuse.png",
                  "specular": "specular.png", "shininess": "shininess.exr"},
        shading="flat", camera=ORTHOGRAPHIC, raster=SOFT)),
    "soft-tiny-2x3-gouraud-perspective": ("tiny", dict(shape=(2, 3), shading="gouraud",
                                                       camera=PERSPECTIVE, raster=SOFT)),
    "soft-colours-8bit-gouraud-orthographic": ("colours", dict(
        eight_bit=True, shading="gouraud", camera=ORTHOGRAPHIC, raster=SOFT)),
    "soft-colours-float-phong-perspective": ("colours", dict(
        eight_bit=False, shading="phong", camera=PERSPECTIVE, raster=SOFT)),
    "soft-grazing-checker-phong": ("grazing", dict(shading="phong", raster=SOFT)),
    "soft-mixed-flat-perspective": ("mixed", dict(shading="flat", camera=PERSPECTIVE,
                                                  raster=SOFT)),
    "soft-floor-behind-eye-phong": ("floor", dict(shading="phong", raster=SOFT)),
}
#: the default run: six scenes (each 4-10 s cold, mostly compiling) that cover each material
#: name, PNG and EXR, each shading mode and projection, the seam, 8-bit (in the loaded-scene
#: test) and float PLY colours mixed with textures, and perspective correctness in hard and
#: soft mode; the hand-derived square covers the clamp and the texel orientation. The rest
#: of the matrix runs in the slow step.
DEFAULT = {"diffuse-png-phong-perspective", "all-four-gouraud-perspective",
           "mixed-float-flat-orthographic", "grazing-checker-phong",
           "soft-grazing-checker-phong"}
SLOW = set(CASES) - DEFAULT


def _params(names):
    return [pytest.param(c, marks=pytest.mark.slow) if c in SLOW else c for c in names]


# --------------------------------------------------------------------------- against the reference


@pytest.mark.parametrize("case", _params([c for c in CASES if not c.startswith("soft-")]))
def test_hard_textures_match_reference(tmp_path, case):
    scene = _build(tmp_path, case)
    path = write_scene(tmp_path, scene, {})
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.shape == (32, 40, 3)
    reference = render_hard(scene, tmp_path)
    background = np.all(reference == np.asarray(scene["image"]["background"]), -1)
    assert 0.05 < background.mean() < 0.95
    assert_matches_reference(image, reference, tolerance=1e-3, max_fraction=0.01,
                             median_max=1e-5)


@pytest.mark.parametrize("case", _params([c for c in CASES if c.startswith("soft-")]))
def test_soft_textures_match_reference(tmp_path, case):
    scene = _build(tmp_path, case)
    path = write_scene(tmp_path, scene, {})
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    reference, ties = render_soft(scene, tmp_path, return_ties=True)
    assert ties.mean() < 0.1
    assert_matches_reference(image[~ties], reference[~ties], tolerance=1e-4, max_fraction=0.0,
                             median_max=1e-6)
    assert np.median(np.abs(image - reference)) < 1e-6


@pytest.mark.slow  # float64 compiles of their own (~5 s each cold)
@pytest.mark.parametrize("case", [
    "grazing-checker-phong", "tiny-2x3-gouraud-perspective", "colours-8bit-gouraud-orthographic",
    "soft-grazing-checker-phong", "diffuse-png-phong-perspective"])
def test_textures_match_reference_in_float64(tmp_path, x64, case):
    """With jax_enable_x64 the renderer agrees with the float64 reference to rounding (as in
    test_hard_vs_reference.py: at most 1% of pixels, those on an edge, off by 1e-9)."""
    scene = _build(tmp_path, case)
    path = write_scene(tmp_path, scene, {})
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert image.dtype == np.float64
    if case.startswith("soft-"):
        reference, ties = render_soft(scene, tmp_path, return_ties=True)
        image, reference = image[~ties], reference[~ties]
    else:
        reference = render_hard(scene, tmp_path)
    assert_matches_reference(image, reference, tolerance=1e-9, max_fraction=0.01,
                             median_max=1e-12)


def test_cases_are_not_vacuous(tmp_path):
    """What the cases rely on shows in the reference: the texture changes the image; the
    seam's vertices are shared (one v, two vt), and its two vt are not blended (a sphere
    whose wrapping corners keep u = 0 looks different); splitting the seam's vertices (so
    that their computed normals see one side's faces only) changes the image; the tiny
    textures' coordinates reach beyond [0, 1], where only the clamp decides."""
    scene = _build(tmp_path, "diffuse-png-phong-perspective")
    textured = render_hard(scene, tmp_path)
    plain = render_hard(dict(scene, objects=[dict(scene["objects"][0], material=material(
        specular=0.5)), scene["objects"][1]]), tmp_path)
    assert (np.abs(textured - plain).max(-1) > 1e-2).mean() > 0.1
    # the seam: rewrite the sphere with u = 0 instead of 1 on the wrapping corners
    vertices, faces, uv = seam_sphere()
    unwrapped = uv.copy()
    unwrapped[..., 0] = np.where(unwrapped[..., 0] == 1.0, 0.0, unwrapped[..., 0])
    write_obj_uv(tmp_path / "sphere.obj", vertices, faces, unwrapped)
    assert (np.abs(render_hard(scene, tmp_path) - textured).max(-1) > 1e-2).mean() > 0.01
    # the seam's vertices are shared (two vt, one v): the OBJ has fewer v than distinct corners
    assert len(vertices) < len({(int(v), *map(float, t))
                                for v, t in zip(faces.ravel(), uv.reshape(-1, 2))})
    split_faces, split_vertices, copies = faces.copy(), list(vertices), {}
    for face, corner in zip(*np.nonzero(uv[..., 0] == 1.0)):
        copies.setdefault(faces[face, corner], len(split_vertices) + len(copies))
        split_faces[face, corner] = copies[faces[face, corner]]
    split_vertices += [vertices[v] for v in copies]
    write_obj_uv(tmp_path / "sphere.obj", np.asarray(split_vertices), split_faces, uv)
    with pytest.raises(AssertionError):
        assert_matches_reference(render_hard(scene, tmp_path), textured, tolerance=1e-3,
                                 max_fraction=0.01, median_max=1e-5)
    uv = planar_uv(*grid_plane(2.0, 4), scale=(0.75, 0.75))
    assert uv.min() == pytest.approx(-0.25) and uv.max() == pytest.approx(1.25)


def test_screen_space_interpolation_would_fail(tmp_path):
    """The grazing checker has teeth: the reference with screen-space (affine) texture
    coordinates fails the very criterion the renderer must meet, in hard mode and at the
    soft case's interior pixels (where the soft colour is the hard one)."""
    scene = _build(tmp_path, "grazing-checker-phong")
    correct = render_hard(scene, tmp_path)
    affine = render_hard(scene, tmp_path, affine_attributes=True)
    with pytest.raises(AssertionError):
        assert_matches_reference(affine, correct, tolerance=1e-3, max_fraction=0.01,
                                 median_max=1e-5)
    assert (np.abs(affine - correct).max(-1) > 0.05).mean() > 0.1
    soft = render_soft(_build(tmp_path, "soft-grazing-checker-phong"), tmp_path)
    interior = np.abs(soft - correct).max(-1) < 1e-6
    assert interior.mean() > 0.3
    assert (np.abs(affine - soft).max(-1)[interior] > 0.05).mean() > 0.1


# --------------------------------------------------------------------------- file variants


def _quad_plane():
    """A tilted 3x3 grid as quads (fanned by the loaders) with planar coordinates."""
    flat, faces = grid_plane(2.0, 3)
    quads = [[a, b, c, d] for (a, b, c), (_, _, d) in zip(faces[0::2], faces[1::2])]
    vertices = transformed((flat, faces), rotation([1, 0.3, 0], -35))[0]
    return vertices, quads, flat[:, :2] * 0.5 + 0.5  # uv per vertex


def _compare_hard(folder, scene):
    path = write_scene(folder, scene, {})
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    assert_matches_reference(image, render_hard(scene, folder), tolerance=1e-3,
                             max_fraction=0.01, median_max=1e-5)


@pytest.mark.slow  # one compile (~5 s cold) for all: the textures share a shape
@pytest.mark.parametrize("file_name", ["t.png", "t.jpg", "t.exr", "t.tif", "t8.tif", "t.hdr",
                                       "shininess.png"])
def test_texture_file_kinds(tmp_path, file_name):
    """The page's file kinds: PNG and JPEG decoded from sRGB, EXR, HDR and TIFF (float or
    8-bit) linear, and a PNG shininess map as stored; on an OBJ of quads whose faces give
    negative vt indices and vt with a third value."""
    vertices, quads, uv = _quad_plane()
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    for quad in quads:
        lines += [f"vt {float(uv[c, 0])!r} {float(uv[c, 1])!r} 0.0" for c in quad]
        lines.append("f " + " ".join(f"{c + 1}/{k - 4}" for k, c in enumerate(quad)))
    (tmp_path / "quads.obj").write_text("\n".join(lines) + "\n")
    rng = np.random.default_rng(4)
    eight_bit = file_name.endswith((".png", ".jpg")) or file_name == "t8.tif"
    texels = (rng.integers(30, 256, (8, 8, 3)).astype(np.uint8) if eight_bit
              else rng.uniform(0.0, 2.0 if file_name.endswith(".hdr") else 1.0, (8, 8, 3)))
    write_texture(tmp_path / file_name, texels)
    key = "shininess" if file_name.startswith("shininess") else "diffuse"
    mat = material(specular=0.8, **{key: {"texture": file_name}})
    _compare_hard(tmp_path, scene_dict([("quads.obj", mat)], width=32, height=24,
                                       camera=PERSPECTIVE, lights=LIGHTS))


def _ply_text(properties, rows, polygons):
    header = ["ply", "format ascii 1.0", f"element vertex {len(rows)}"]
    header += [f"property {kind} {name}" for kind, name in properties]
    header += [f"element face {len(polygons)}", "property list uchar int vertex_index",
               "end_header"]
    return "\n".join(header + [" ".join(map(str, row)) for row in rows]
                     + [f"{len(p)} " + " ".join(map(str, p)) for p in polygons]) + "\n"


@pytest.mark.slow  # a compile per variant (~5 s cold each)
@pytest.mark.parametrize("variant", ["uchar-rgba", "double-rgb", "quads-texture_u"])
def test_ply_variants(tmp_path, variant):
    """ASCII PLYs as other tools write them (`vertex_index` lists): uchar red green blue with
    an alpha (ignored), double colours (linear), quads with texture_u texture_v."""
    xyz = [("float", "x"), ("float", "y"), ("float", "z")]
    rng = np.random.default_rng(9)
    if variant == "quads-texture_u":
        vertices, polygons, uv = _quad_plane()
        rows = [[*map(float, np.float32(p)), *map(float, np.float32(t))]
                for p, t in zip(vertices, uv)]
        properties = xyz + [("float", "texture_u"), ("float", "texture_v")]
        write_texture(tmp_path / "t.exr", rng.uniform(0.1, 0.9, (3, 4, 3)))
        mat = material(diffuse={"texture": "t.exr"})
    else:
        vertices, polygons = transformed(icosphere(1, 0.9), rotation([1, 1, 0], 25))
        polygons = polygons.tolist()
        if variant == "uchar-rgba":
            colours = rng.integers(0, 256, (len(vertices), 4)).tolist()
            properties = xyz + [("uchar", c) for c in ("red", "green", "blue", "alpha")]
        else:
            colours = rng.uniform(0.0, 1.0, (len(vertices), 3)).tolist()
            properties = xyz + [("double", c) for c in ("red", "green", "blue")]
        rows = [[*map(float, np.float32(p)), *c] for p, c in zip(vertices, colours)]
        mat = material(diffuse={"vertex_colors": True})
    (tmp_path / "mesh.ply").write_text(_ply_text(properties, rows, polygons))
    _compare_hard(tmp_path, scene_dict([("mesh.ply", mat)], width=32, height=24,
                                       camera=PERSPECTIVE, lights=LIGHTS))


# --------------------------------------------------------------------------- by hand

#: 2x2 texels, row 0 the top row of the file: top-left red, top-right green,
#: bottom-left blue, bottom-right white
HAND_TEXELS = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
                        [[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]])


def _hand_scene(folder, texture, mode="hard"):
    """Orthographic 32x32 view (ortho_height 2: a pixel is 1/16 wide) of the unit square
    [-0.5, 0.5]^2 at z = 0 with u = x + 0.5, v = y + 0.5; ambient light 1 and no lights, so
    a pixel is the texture's value there. Pixel (i, j) of the square (8 <= i, j <= 23) is at
    u = (j - 8 + 0.5) / 16, v = 1 - (i - 8 + 0.5) / 16."""
    vertices = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0],
                         [-0.5, 0.5, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    write_obj_uv(folder / "square.obj", vertices, faces, vertices[faces][..., :2] + 0.5)
    scene = scene_dict([("square.obj", material(ambient={"texture": texture}, diffuse=0.0,
                                                specular=0.0, shininess=1.0))],
                       width=32, height=32, background=(0.0, 0.0, 0.0),
                       camera=orthographic_camera(eye=(0, 0, 3), ortho_height=2.0),
                       lights=[], ambient_light=1.0, attenuation_k=None,
                       raster={"mode": mode})
    return write_scene(folder, scene, {})


def test_hand_derived_square_exr(tmp_path):
    write_texture(tmp_path / "t.exr", HAND_TEXELS)
    image = np.asarray(diffphong.render(diffphong.load_scene(_hand_scene(tmp_path, "t.exr"))))
    # the square's corner pixels lie within half a texel of the edge: clamped to a texel
    np.testing.assert_allclose(image[8, 8], [1, 0, 0], atol=1e-6)  # top-left: red
    np.testing.assert_allclose(image[8, 23], [0, 1, 0], atol=1e-6)  # top-right: green
    np.testing.assert_allclose(image[23, 8], [0, 0, 1], atol=1e-6)  # bottom-left: blue
    np.testing.assert_allclose(image[23, 23], [1, 1, 1], atol=1e-6)
    # row 11, columns 8..11: v = 0.78125 (clamped to 0.75: row 0), u = 0.03125 .. 0.21875,
    # all left of column 0's centre u = 0.25: pure red
    np.testing.assert_allclose(image[11, 8:12], [[1, 0, 0]] * 4, atol=1e-6)
    # pixel (15, 15): u = 7.5/16 = 0.46875, column coordinate 2u - 0.5 = 0.4375; v = 0.53125,
    # row coordinate 2(1 - v) - 0.5 = 0.4375. Weights: 0.5625^2 = 0.31640625 (red),
    # 0.4375 * 0.5625 = 0.24609375 (green, blue), 0.4375^2 = 0.19140625 (white)
    np.testing.assert_allclose(image[15, 15], [0.5078125, 0.4375, 0.4375], atol=1e-6)
    # pixel (15, 20): u = 12.5/16 = 0.78125 (right of column 1's centre 0.75: column 1 only);
    # rows as above: green 0.5625 + white 0.4375
    np.testing.assert_allclose(image[15, 20], [0.4375, 1.0, 0.4375], atol=1e-6)
    # outside the square: background
    np.testing.assert_array_equal(image[7, 7], [0, 0, 0])
    np.testing.assert_array_equal(image[15, 24], [0, 0, 0])


def test_hand_derived_square_png_is_decoded_from_srgb(tmp_path):
    """8-bit codes 255, 128 and 10: 1, ((128/255 + 0.055)/1.055)^2.4 = 0.21586 and
    10/255/12.92 = 0.0030353 (the linear segment)."""
    codes = np.array([[[255, 128, 10], [128, 128, 128]],
                      [[10, 10, 10], [0, 255, 128]]], np.uint8)
    write_texture(tmp_path / "t.png", codes)
    image = np.asarray(diffphong.render(diffphong.load_scene(_hand_scene(tmp_path, "t.png"))))
    mid, low = ((128 / 255 + 0.055) / 1.055) ** 2.4, 10 / 255 / 12.92
    assert mid == pytest.approx(0.21586050, abs=1e-8)
    np.testing.assert_allclose(image[8, 8], [1.0, mid, low], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(image[8, 23], [mid] * 3, rtol=1e-5)
    np.testing.assert_allclose(image[23, 8], [low] * 3, rtol=1e-5)
    np.testing.assert_allclose(image[23, 23], [0.0, 1.0, mid], rtol=1e-5, atol=1e-7)
    # interpolated after decoding (in linear values), not before: between the top two
    # texels, at v clamped to row 0 (pixel (8, 15): u = 0.46875, weight 0.4375 on column 1)
    np.testing.assert_allclose(image[8, 15], 0.5625 * np.array([1.0, mid, low])
                               + 0.4375 * mid, rtol=1e-5)


@pytest.mark.slow  # a soft compile of its own (~10 s cold); soft mode is in the default run
def test_hand_derived_square_soft_interior(tmp_path):
    """Soft mode at tiny sigma and gamma: interior pixels are the same texture values."""
    write_texture(tmp_path / "t.exr", HAND_TEXELS)
    path = _hand_scene(tmp_path, "t.exr", mode="soft")
    image = np.asarray(diffphong.render(diffphong.load_scene(path)))
    np.testing.assert_allclose(image[15, 15], [0.5078125, 0.4375, 0.4375], atol=1e-5)
    np.testing.assert_allclose(image[15, 20], [0.4375, 1.0, 0.4375], atol=1e-5)


# --------------------------------------------------------------------------- the loaded scene


def test_loaded_scene_holds_texels_coordinates_and_colours(tmp_path):
    """Texture leaves as the file holds them (row 0 the top row; PNG decoded; shininess one
    channel, as stored), coordinates per face corner, colours linear per vertex."""
    scene_dict_ = _sphere_case(tmp_path, {"diffuse": "diffuse.png",
                                          "shininess": "shininess.exr"},
                               shading="phong", camera=PERSPECTIVE, back=False)
    scene = diffphong.load_scene(write_scene(tmp_path, scene_dict_, {}))
    obj = scene.objects[0]
    assert isinstance(obj.material.diffuse, diffphong.Texture)
    codes = _checker(4, 8, (230, 60, 40), (40, 120, 220))
    np.testing.assert_allclose(np.asarray(obj.material.diffuse.texels),
                               srgb_to_linear(codes / 255), rtol=1e-5, atol=1e-7)
    assert obj.material.shininess.texels.shape == (4, 8, 1)
    np.testing.assert_allclose(np.asarray(obj.material.shininess.texels)[..., 0],
                               _checker(4, 8, [3.0] * 3, [80.0] * 3)[..., 0])
    _, faces, uv = seam_sphere()
    np.testing.assert_array_equal(np.asarray(obj.mesh.faces), faces)
    np.testing.assert_allclose(np.asarray(obj.mesh.uv), uv, atol=1e-6)
    np.testing.assert_allclose(np.asarray(obj.material.ambient), [0.1] * 3, rtol=1e-7)

    vertices, faces, codes = coloured_sphere(True)
    write_ply(tmp_path / "c.ply", vertices, faces, colors=codes)
    scene_dict_["objects"] = [{"mesh": "c.ply", "material": material(
        diffuse={"vertex_colors": True})}]
    scene = diffphong.load_scene(write_scene(tmp_path, scene_dict_, {}))
    obj = scene.objects[0]
    assert isinstance(obj.material.diffuse, diffphong.VertexColors)
    np.testing.assert_allclose(np.asarray(obj.mesh.colors)[np.asarray(obj.mesh.faces)],
                               srgb_to_linear(codes / 255)[faces], rtol=1e-5, atol=1e-7)
    assert obj.mesh.uv is None


# --------------------------------------------------------------------------- gradients


def _gradient_scene(folder, mode):
    """A tilted 8-face plane filling most of a 24x24 view, with random 4x4 diffuse and
    shininess textures (EXR) and a light whose highlight falls on it."""
    vertices, faces = grid_plane(2.0, 2)
    write_obj_uv(folder / "plane.obj", *transformed((vertices, faces), rotation([1, 0, 0], -25)),
                 planar_uv(vertices, faces))
    rng = np.random.default_rng(11)
    write_texture(folder / "dif.exr", rng.uniform(0.2, 0.8, (4, 4, 3)))
    write_texture(folder / "shin.exr", rng.uniform(4.0, 30.0, (4, 4, 1)))
    raster = {"mode": "soft", "sigma": 1e-3, "gamma": 1e-2} if mode == "soft" else {"mode": "hard"}
    scene = scene_dict([("plane.obj", material(diffuse={"texture": "dif.exr"}, specular=0.6,
                                               shininess={"texture": "shin.exr"}))],
                       width=24, height=24, camera=perspective_camera(eye=(0.0, 0.2, 2.8)),
                       lights=[{"position": [0.4, 1.2, 2.0], "intensity": 2.0}],
                       raster=raster)
    return write_scene(folder, scene, {})


@pytest.mark.slow  # compiling the float64 gradient takes 10-30 s; in .ci/run's slow step
@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_texel_gradients_match_finite_differences(tmp_path, x64, mode):
    """jax.grad of a pixel-weighted sum of the image with respect to every texel of the 4x4
    diffuse and shininess textures, against float64 central differences."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    scene = diffphong.load_scene(_gradient_scene(tmp_path, mode))
    weights = jnp.asarray(np.random.default_rng(5).uniform(0.5, 1.5, (24, 24, 3)))
    loss = jax.jit(lambda s: jnp.mean(weights * diffphong.render(s)))
    grads = jax.grad(loss, allow_int=True)(scene)
    for name, step in (("diffuse", 1e-5), ("shininess", 1e-4)):
        where = lambda s: getattr(s.objects[0].material, name).texels
        texels = np.asarray(where(scene))
        assert texels.dtype == np.float64
        autodiff = np.asarray(where(grads))
        assert autodiff.shape == texels.shape
        finite = np.zeros_like(texels)
        for index in np.ndindex(texels.shape):
            shifted = []
            for sign in (1, -1):
                values = texels.copy()
                values[index] += sign * step
                shifted.append(float(loss(eqx.tree_at(where, scene, jnp.asarray(values)))))
            finite[index] = (shifted[0] - shifted[1]) / (2 * step)
        np.testing.assert_allclose(autodiff, finite, rtol=1e-4, atol=1e-9, err_msg=name)
        # not vacuous: most texels are seen (the plane fills most of the view)
        assert (np.abs(finite) > 1e-6).mean() > 0.5, name


@pytest.mark.slow  # compiling the float64 gradient takes 10-30 s; in .ci/run's slow step
@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_vertex_colour_gradients_match_finite_differences(tmp_path, x64, mode):
    """jax.grad with respect to every vertex colour of a small float PLY (on diffuse and
    ambient), gouraud shading, against float64 central differences."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    vertices, faces = transformed(icosphere(0, 0.9), rotation([1, 1, 0], 25))  # 12 vertices
    colours = np.random.default_rng(2).uniform(0.2, 0.8, (len(vertices), 3)).astype(np.float32)
    write_ply(tmp_path / "sphere.ply", vertices, faces, colors=colours, binary=False)
    raster = {"mode": "soft", "sigma": 1e-3, "gamma": 1e-2} if mode == "soft" else {"mode": "hard"}
    scene = diffphong.load_scene(write_scene(tmp_path, scene_dict(
        [("sphere.ply", material(diffuse={"vertex_colors": True},
                                 ambient={"vertex_colors": True}))],
        width=24, height=24, camera=PERSPECTIVE, shading="gouraud", raster=raster), {}))
    weights = jnp.asarray(np.random.default_rng(5).uniform(0.5, 1.5, (24, 24, 3)))
    loss = jax.jit(lambda s: jnp.mean(weights * diffphong.render(s)))
    where = lambda s: s.objects[0].mesh.colors
    autodiff = np.asarray(where(jax.grad(loss, allow_int=True)(scene)))
    values = np.asarray(where(scene))
    assert values.dtype == np.float64 and autodiff.shape == values.shape
    finite = np.zeros_like(values)
    step = 1e-5
    for index in np.ndindex(values.shape):
        shifted = []
        for sign in (1, -1):
            changed = values.copy()
            changed[index] += sign * step
            shifted.append(float(loss(eqx.tree_at(where, scene, jnp.asarray(changed)))))
        finite[index] = (shifted[0] - shifted[1]) / (2 * step)
    np.testing.assert_allclose(autodiff, finite, rtol=1e-4, atol=1e-9)
    assert (np.abs(finite) > 1e-6).mean() > 0.3  # the front half of the vertices is seen


# --------------------------------------------------------------------------- loader errors


def _error(path):
    with pytest.raises(diffphong.DiffphongError) as error:
        diffphong.load_scene(path)
    return str(error.value)


def _plain_sphere(folder, mesh_name="sphere.obj", **material_changes):
    write_obj(folder / mesh_name, *icosphere(1))
    scene = scene_dict([(mesh_name, material(**material_changes))], width=16, height=16)
    return write_scene(folder, scene, {})


def test_missing_texture_file(tmp_path):
    vertices, faces, uv = seam_sphere()
    write_obj_uv(tmp_path / "sphere.obj", vertices, faces, uv)
    scene = scene_dict([("sphere.obj", material(specular={"texture": "nothere.png"}))])
    message = _error(write_scene(tmp_path, scene, {}))
    assert "objects[0].material.specular" in message and "nothere.png" in message, message


def test_texture_on_a_mesh_without_coordinates(tmp_path):
    write_texture(tmp_path / "t.exr", HAND_TEXELS)
    message = _error(_plain_sphere(tmp_path, diffuse={"texture": "t.exr"}))
    assert "objects[0].material.diffuse" in message, message
    assert "sphere.obj" in message or "scene.json" in message, message


def test_vertex_colours_on_a_mesh_without_colours(tmp_path):
    vertices, faces = icosphere(1)
    write_ply(tmp_path / "sphere.ply", vertices, faces)
    scene = scene_dict([("sphere.ply", material(ambient={"vertex_colors": True}))])
    message = _error(write_scene(tmp_path, scene, {}))
    assert "objects[0].material.ambient" in message, message
    assert "sphere.ply" in message or "scene.json" in message, message


def test_vt_index_out_of_range(tmp_path):
    (tmp_path / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\n"
                                      "f 1/1 2/2 3/3\n")
    write_texture(tmp_path / "t.exr", HAND_TEXELS)
    scene = scene_dict([("tri.obj", material(diffuse={"texture": "t.exr"}))])
    message = _error(write_scene(tmp_path, scene, {}))
    assert "tri.obj" in message and re.search(r"vt|texture", message), message
