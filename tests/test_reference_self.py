"""The oracle checked against hand-derived values, so that comparisons with it mean something.

Scenes with an odd image size put the centre pixel's ray exactly through the camera target.
"""

import math

import numpy as np
import pytest

from reference import (clip_triangle, load_obj, render_hard, render_soft,
                       vertex_normals)
from scenes import (grid_plane, icosphere, material, orthographic_camera,
                    perspective_camera, rotation, scene_dict, transformed, with_changes,
                    write_obj, write_scene)

TIGHT = 1e-12

AMBIENT_LIGHT = np.array([0.2, 0.3, 0.4])
INTENSITY = np.array([0.9, 0.6, 0.3])
R_AMB = np.array([0.1, 0.2, 0.3])
R_DIF = np.array([0.7, 0.5, 0.3])
R_SPEC = np.array([0.4, 0.3, 0.2])
SHININESS = 7.0
BACKGROUND = (0.05, 0.1, 0.15)


def _material(**changes):
    values = dict(ambient=R_AMB.tolist(), diffuse=R_DIF.tolist(), specular=R_SPEC.tolist(),
                  shininess=SHININESS)
    values.update(changes)
    return material(**values)


def _single(tmp_path, mesh, light_position, camera, *, width=21, height=15, k=1.0,
            mat=None, **top_level):
    """A one-object, one-light scene written to tmp_path: (scene dict, folder)."""
    scene = scene_dict([("mesh.obj", mat if mat is not None else _material())],
                       width=width, height=height, background=BACKGROUND, camera=camera,
                       lights=[{"position": list(light_position),
                                "intensity": INTENSITY.tolist()}],
                       ambient_light=AMBIENT_LIGHT.tolist(), attenuation_k=k, **top_level)
    write_scene(tmp_path, scene, {"mesh.obj": mesh})
    return scene, tmp_path


def _centre(image):
    return image[image.shape[0] // 2, image.shape[1] // 2]


def _pixel_screen(width, height):
    """Screen-space (x_ndc * aspect, y_ndc) of every pixel centre, by the page's formula."""
    j, i = np.meshgrid(np.arange(width), np.arange(height))
    return (2 * (j + 0.5) / width - 1) * width / height, 1 - 2 * (i + 0.5) / height


# --------------------------------------------------------------------------- mesh input


@pytest.mark.parametrize("style", ["v", "v/vt", "v//vn", "v/vt/vn"])
def test_obj_corner_forms_and_polygon_fan(tmp_path, style):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [-1, 0.5, 0]], float)
    file_normals = np.array([[0, 0, 1], [0, 1, 1], [1, 0, 1], [0, 0, 2], [1, 1, 1]], float)
    path = write_obj(tmp_path / "poly.obj", vertices, [[0, 1, 2, 3, 4]],
                     normals=file_normals if "vn" in style else None, style=style)
    loaded, faces, normals = load_obj(path)
    np.testing.assert_array_equal(loaded, vertices)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    if "vn" in style:
        np.testing.assert_array_equal(normals, file_normals[faces])
    else:
        assert normals is None


def test_vertex_normals_are_the_normalized_sum_of_unnormalized_face_normals():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 3]], float)
    # face normals by hand: (0, 0, 1) and (0, 1, 0) x (0, 0, 3) = (3, 0, 0)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    normals = vertex_normals(vertices, faces)
    shared = np.array([3, 0, 1]) / math.sqrt(10)
    np.testing.assert_allclose(normals, [shared, [0, 0, 1], shared, [1, 0, 0]], atol=TIGHT)


def test_file_normals_are_used_for_shading(tmp_path):
    """A plane whose file normals tilt by 60 degrees: diffuse goes with cos 60."""
    vertices, faces = grid_plane(4.0, 3)
    tilted = np.tile([0.0, math.sin(math.radians(60)), math.cos(math.radians(60))],
                     (len(vertices), 1))
    scene, folder = _single(tmp_path, (vertices, faces, tilted), (0, 0, 3),
                            perspective_camera(eye=(0, 0, 3)), k=None,
                            mat=_material(specular=0.0))
    scene["objects"][0]["mesh"] = "n.obj"
    write_obj(folder / "n.obj", vertices, faces, normals=tilted, style="v//vn")
    expected = R_AMB * AMBIENT_LIGHT + INTENSITY * R_DIF * 0.5
    np.testing.assert_allclose(_centre(render_hard(scene, folder)), expected, atol=TIGHT)


# --------------------------------------------------------------------------- the Phong model


@pytest.mark.parametrize("k", [0.0, 0.5, 2.0, None])
def test_head_on_plane_centre(tmp_path, k):
    """Light at the eye, 3 from the plane: N.L = 1 and R = V, so diffuse and specular are
    both full, divided by (3 + k) (or 1)."""
    scene, folder = _single(tmp_path, grid_plane(6.0, 3), (0, 0, 3),
                            perspective_camera(eye=(0, 0, 3)), k=k)
    divisor = 1.0 if k is None else 3.0 + k
    expected = R_AMB * AMBIENT_LIGHT + INTENSITY * (R_DIF + R_SPEC) / divisor
    np.testing.assert_allclose(_centre(render_hard(scene, folder)), expected, atol=TIGHT)


def test_attenuation_uses_the_distance_to_the_light_not_the_eye(tmp_path):
    scene, folder = _single(tmp_path, grid_plane(6.0, 3), (0, 0, 1.5),
                            perspective_camera(eye=(0, 0, 3)), k=0.25)
    expected = R_AMB * AMBIENT_LIGHT + INTENSITY * (R_DIF + R_SPEC) / (1.5 + 0.25)
    np.testing.assert_allclose(_centre(render_hard(scene, folder)), expected, atol=TIGHT)


def test_head_on_plane_whole_image(tmp_path):
    """Every pixel of the plane z = 0 seen and lit from (0, 0, 3): the hit is
    3 tan(fov/2) * screen, N.L = 3 / d, and with V = L, R.V = 2 (N.L)^2 - 1."""
    fov, k = 40.0, 0.5
    scene, folder = _single(tmp_path, grid_plane(6.0, 3), (0, 0, 3),
                            perspective_camera(eye=(0, 0, 3), fov_y_deg=fov), k=k,
                            width=24, height=17)
    sx, sy = _pixel_screen(24, 17)
    scale = 3 * math.tan(math.radians(fov) / 2)
    d = np.sqrt((scale * sx) ** 2 + (scale * sy) ** 2 + 9)[..., None]
    n_dot_l = 3 / d
    r_dot_v = 2 * n_dot_l**2 - 1
    expected = R_AMB * AMBIENT_LIGHT + INTENSITY * (
        R_DIF * n_dot_l + R_SPEC * np.maximum(r_dot_v, 0) ** SHININESS) / (d + k)
    np.testing.assert_allclose(render_hard(scene, folder), expected, atol=TIGHT)


def test_specular_is_full_where_the_reflection_points_at_the_eye(tmp_path):
    """Eye and light mirrored at 45 degrees about the normal: R.V = 1, N.L = 1/sqrt 2."""
    k = 0.3
    scene, folder = _single(tmp_path, grid_plane(8.0, 3), (2, 0, 2),
                            perspective_camera(eye=(-2, 0, 2)), k=k)
    expected = R_AMB * AMBIENT_LIGHT + INTENSITY * (
        R_DIF / math.sqrt(2) + R_SPEC) / (2 * math.sqrt(2) + k)
    np.testing.assert_allclose(_centre(render_hard(scene, folder)), expected, atol=TIGHT)


@pytest.mark.parametrize("degrees", [0.0, 20.0, 40.0, 50.0, 70.0, 85.0])
def test_cosine_law_on_a_tilted_plane(tmp_path, degrees):
    """Plane tilted by theta, eye and light on its original normal: N.L = cos theta,
    R.V = cos 2 theta (specular only below 45 degrees)."""
    k = 0.5
    mesh = transformed(grid_plane(6.0, 3), rotation([1, 0, 0], degrees))
    scene, folder = _single(tmp_path, mesh, (0, 0, 2), perspective_camera(eye=(0, 0, 3)), k=k)
    theta = math.radians(degrees)
    expected = R_AMB * AMBIENT_LIGHT + INTENSITY * (
        R_DIF * math.cos(theta) + R_SPEC * max(math.cos(2 * theta), 0) ** SHININESS) / (2 + k)
    np.testing.assert_allclose(_centre(render_hard(scene, folder)), expected, atol=TIGHT)


def test_orthographic_view_direction_is_constant(tmp_path):
    """Orthographic: V = -f = (0, 0, 1) everywhere, so on the plane z = 0 lit from
    (0, 0, 2), R.V = 2 (N.L) N.V - L.V = N.L at every pixel."""
    k, height = 0.5, 3.0
    scene, folder = _single(tmp_path, grid_plane(8.0, 3), (0, 0, 2),
                            orthographic_camera(eye=(0, 0, 3), ortho_height=height), k=k,
                            width=24, height=17)
    sx, sy = _pixel_screen(24, 17)
    x, y = sx * height / 2, sy * height / 2
    d = np.sqrt(x**2 + y**2 + 4)[..., None]
    n_dot_l = 2 / d
    expected = R_AMB * AMBIENT_LIGHT + INTENSITY * (
        R_DIF * n_dot_l + R_SPEC * n_dot_l**SHININESS) / (d + k)
    image = render_hard(scene, folder)
    np.testing.assert_allclose(image, expected, atol=TIGHT)
    # the same view in perspective has R.V != N.L away from the centre
    perspective = render_hard(with_changes(scene, camera=perspective_camera(eye=(0, 0, 3))),
                              folder)
    assert np.abs(perspective - image)[0, 0].max() > 1e-3


def test_shading_modes_on_one_triangle(tmp_path):
    """Orthographic view of one triangle with hand-set vertex normals: Gouraud mixes the
    vertex colours with the hit's barycentrics, Phong shades the mixed normal, flat the
    centroid with the face normal."""
    corners = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    normals = np.array([[0.3, 0.0, 1.0], [0.0, 0.5, 1.0], [-0.4, -0.2, 1.0]])
    light = np.array([0.5, 0.8, 2.0])
    mat = _material(ambient=0.0, specular=0.0)
    scene, folder = _single(tmp_path, (corners, np.array([[0, 1, 2]]), normals), light,
                            orthographic_camera(eye=(0, 0, 3), ortho_height=2.4), k=None,
                            mat=mat, width=31, height=31)
    scene["objects"][0]["mesh"] = "tri.obj"
    write_obj(folder / "tri.obj", corners, [[0, 1, 2]], normals=normals, style="v//vn")
    unit = lambda v: v / np.linalg.norm(v)
    lambert = lambda point, normal: INTENSITY * R_DIF * max(unit(normal) @ unit(light - point), 0)
    i, j = 18, 17  # a pixel inside the triangle: its hit point and barycentrics by hand
    x, y = (2 * (j + 0.5) / 31 - 1) * 1.2, (1 - 2 * (i + 0.5) / 31) * 1.2
    b = np.linalg.solve(np.vstack([corners[:, :2].T, np.ones(3)]), [x, y, 1])
    assert (b > 0).all()
    point = b @ corners
    images = {mode: render_hard(with_changes(scene, shading=mode), folder)[i, j]
              for mode in ("phong", "gouraud", "flat")}
    np.testing.assert_allclose(images["phong"], lambert(point, b @ [unit(n) for n in normals]),
                               atol=TIGHT)
    np.testing.assert_allclose(
        images["gouraud"], sum(b[c] * lambert(corners[c], normals[c]) for c in range(3)),
        atol=TIGHT)
    np.testing.assert_allclose(images["flat"], lambert(corners.mean(0), np.array([0, 0, 1.0])),
                               atol=TIGHT)


# --------------------------------------------------------------------------- clipping, culling


def test_near_plane_opens_a_sphere(tmp_path):
    """A unit sphere 3 in front of the eye, near = 2.2: the centre ray's front hit (depth 2)
    is clipped; with culling off it sees the inside of the far side, whose outward normal
    faces away from the light at the eye, so only the ambient term is left."""
    camera = perspective_camera(eye=(0, 0, 3), near=2.2)
    scene, folder = _single(tmp_path, icosphere(2), (0, 0, 3), camera, cull_backfaces=False)
    inside = render_hard(scene, folder)
    np.testing.assert_allclose(_centre(inside), R_AMB * AMBIENT_LIGHT, atol=TIGHT)
    culled = render_hard(with_changes(scene, cull_backfaces=True), folder)
    np.testing.assert_array_equal(_centre(culled), BACKGROUND)
    unclipped = render_hard(with_changes(scene, camera__near=0.1), folder)
    assert (_centre(unclipped) > R_AMB * AMBIENT_LIGHT + 0.03).all()
    # the ring of the front beyond the near plane (z < 0.8) is drawn lit in both
    ring = inside[7, 4]
    assert (ring > R_AMB * AMBIENT_LIGHT + 0.01).all()
    np.testing.assert_array_equal(ring, culled[7, 4])


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_depth_window_on_an_oblique_plane(tmp_path, projection):
    """A large plane at 70 degrees through the target: exactly the pixels whose hit depth
    (computed here by ray-plane intersection) lies in [near, far] are drawn."""
    near, far = 2.0, 4.0
    if projection == "perspective":
        camera = perspective_camera(eye=(0, 0, 3), near=near, far=far, fov_y_deg=50)
    else:
        camera = orthographic_camera(eye=(0, 0, 3), near=near, far=far, ortho_height=1.0)
    mesh = transformed(grid_plane(30.0, 3), rotation([1, 0, 0], -70))
    scene, folder = _single(tmp_path, mesh, (0, 0, 3), camera, width=32, height=24)
    image = render_hard(scene, folder)
    sx, sy = _pixel_screen(32, 24)
    normal = rotation([1, 0, 0], -70) @ [0, 0, 1]
    if projection == "perspective":
        t = math.tan(math.radians(25))
        # ray eye + depth * (sx t, sy t, -1) meets normal . p = 0
        depth = -(normal @ [0, 0, 3]) / (normal[0] * sx * t + normal[1] * sy * t - normal[2])
    else:
        y = sy * 0.5  # ray (x, y, 3) - depth (0, 0, 1): normal . p = 0 (normal has no x part)
        depth = (normal[1] * y + normal[2] * 3) / normal[2]
    drawn = (depth >= near) & (depth <= far)
    assert 0.2 < drawn.mean() < 0.8
    background = np.all(image == BACKGROUND, axis=-1)
    margin = np.minimum(np.abs(depth - near), np.abs(depth - far)) > 1e-9
    np.testing.assert_array_equal(background[margin], ~drawn[margin])


def test_clip_triangle_pieces():
    """One corner in front of the near plane leaves a quad (two pieces), two leave a
    triangle; the pieces lie in [near, far], their barycentrics map back onto the face,
    and they cover exactly the part beyond the near plane."""
    near, far = 1.0, 10.0
    face = np.array([[0.0, 0.0, -0.5], [1.0, 0.0, -2.0], [0.0, 1.0, -2.0]])
    other = np.array([[0.0, 0.0, -3.0], [1.0, 0.0, -0.5], [0.0, 1.0, -0.5]])
    for corners, count in [(face, 2), (face[[1, 2, 0]], 2), (other, 1)]:
        pieces = clip_triangle(corners, near, far)
        assert len(pieces) == count
        for view, bary in pieces:
            np.testing.assert_allclose(bary @ corners, view, atol=TIGHT)
            assert np.all(-view[:, 2] >= near - TIGHT) and np.all(-view[:, 2] <= far + TIGHT)
            np.testing.assert_allclose(bary.sum(1), 1, atol=TIGHT)
    area = lambda v: 0.5 * np.linalg.norm(np.cross(v[1] - v[0], v[2] - v[0]))
    total = lambda pieces: sum(area(v) for v, _ in pieces)
    # depth 0.5 -> 2 crosses 1 at a third of both edges from the near corner
    assert total(clip_triangle(face, near, far)) == pytest.approx(area(face) * (1 - 1 / 9))
    # depth 3 -> 0.5 crosses 1 at 4/5 of both edges from the far corner
    assert total(clip_triangle(other, near, far)) == pytest.approx(area(other) * 0.64)
    # far = 1.5: only the near corner's triangle, cut at 2/3 of both edges, is left
    assert total(clip_triangle(face, 0.1, 1.5)) == pytest.approx(area(face) * 4 / 9)
    assert clip_triangle(face, 3.0, far) == []


# --------------------------------------------------------------------------- soft mode


def _soft(scene, sigma, gamma, faces_per_pixel=8):
    return with_changes(scene, raster={"mode": "soft", "sigma": sigma, "gamma": gamma,
                                       "faces_per_pixel": faces_per_pixel})


def _edge_scene(tmp_path, sigma, gamma, faces_per_pixel=8, second_plane=False):
    """Orthographic 20x20 view (a pixel is 0.1 wide in screen space, centres at
    -0.95 + 0.1 j) of a triangle whose right edge is the line x = 0.02, at depth 5 of
    [1, 11]; ambient-only, so its colour is the constant r_amb I_A."""
    corners = np.array([[-3.0, -3.0, 0.0], [0.02, -3.0, 0.0], [0.02, 3.0, 0.0]])
    meshes = {"tri.obj": (corners, np.array([[0, 1, 2]]))}
    objects = [("tri.obj", _material(diffuse=0.0, specular=0.0))]
    if second_plane:  # a bigger triangle 1 behind, another colour
        meshes["back.obj"] = (corners * [2, 2, 1] + [0, 0, -1], np.array([[0, 1, 2]]))
        objects.append(("back.obj", _material(ambient=[0.9, 0.1, 0.5], diffuse=0.0,
                                               specular=0.0)))
    scene = scene_dict(objects, width=20, height=20, background=BACKGROUND,
                       camera=orthographic_camera(eye=(0, 0, 5), ortho_height=2.0, near=1.0,
                                                  far=11.0),
                       ambient_light=AMBIENT_LIGHT.tolist(), attenuation_k=None)
    scene = _soft(scene, sigma, gamma, faces_per_pixel)
    write_scene(tmp_path, scene, meshes)
    return scene


def _blend(colours_coverages_depths, gamma, near=1.0, far=11.0):
    """The page's aggregation, written out directly."""
    numerator = np.exp(1e-10 / gamma) * np.asarray(BACKGROUND)
    denominator = np.exp(1e-10 / gamma)
    for colour, coverage, depth in colours_coverages_depths:
        weight = coverage * np.exp((far - depth) / (far - near) / gamma)
        numerator = numerator + weight * np.asarray(colour)
        denominator += weight
    return numerator / denominator


def test_soft_coverage_and_background_near_an_edge(tmp_path):
    sigma, gamma = 1e-3, 1.0
    scene = _edge_scene(tmp_path, sigma, gamma)
    image = render_soft(scene, tmp_path)
    colour = R_AMB * AMBIENT_LIGHT
    sigmoid = lambda x: 1 / (1 + math.exp(-x))
    # row 9 (y = 0.05): column 10 (x = 0.05) is 0.03 outside, column 9 is 0.07 inside
    outside = _blend([(colour, sigmoid(-0.03**2 / sigma), 5.0)], gamma)
    inside = _blend([(colour, sigmoid(0.07**2 / sigma), 5.0)], gamma)
    np.testing.assert_allclose(image[9, 10], outside, atol=TIGHT)
    np.testing.assert_allclose(image[9, 9], inside, atol=TIGHT)
    # column 11 is 0.13 away: coverage sigmoid(-16.9) < 1e-4, so the pixel is background
    np.testing.assert_array_equal(image[9, 11], BACKGROUND)


@pytest.mark.parametrize("faces_per_pixel", [1, 2])
def test_soft_depth_blending_of_two_layers(tmp_path, faces_per_pixel):
    sigma, gamma = 1e-3, 0.05
    scene = _edge_scene(tmp_path, sigma, gamma, faces_per_pixel, second_plane=True)
    image = render_soft(scene, tmp_path)
    front = (R_AMB * AMBIENT_LIGHT, 1.0, 5.0)  # pixel (9, 2) is deep inside both
    back = (np.array([0.9, 0.1, 0.5]) * AMBIENT_LIGHT, 1.0, 6.0)
    expected = _blend([front, back][:faces_per_pixel], gamma)
    np.testing.assert_allclose(image[9, 2], expected, atol=TIGHT)


def _two_object_scene(tmp_path, camera, shading, cull=True):
    sphere = icosphere(2, 0.8)
    box = transformed(grid_plane(1.6, 2), rotation([0, 1, 0], 35), (0.4, 0.1, 0.5))
    scene = scene_dict([("sphere.obj", _material()), ("quad.obj", _material(
        diffuse=[0.2, 0.6, 0.3]))], width=36, height=28, background=BACKGROUND,
        camera=camera, lights=[{"position": [2, 2, 3], "intensity": [1.0, 0.8, 0.6]},
                               {"position": [-3, 1, 1], "intensity": [0.2, 0.4, 1.0]}],
        ambient_light=AMBIENT_LIGHT.tolist(), shading=shading, cull_backfaces=cull)
    write_scene(tmp_path, scene, {"sphere.obj": sphere, "quad.obj": box})
    return scene


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
@pytest.mark.parametrize("camera", [
    perspective_camera(eye=(0.3, 0.5, 3.0)),
    orthographic_camera(eye=(0.3, 0.5, 3.0), ortho_height=2.2),
    perspective_camera(eye=(0.0, 0.0, 2.6), near=2.0),  # the near plane cuts the sphere
], ids=["perspective", "orthographic", "near-cut"])
def test_soft_tends_to_hard(tmp_path, shading, camera):
    """Tiny sigma and gamma: the soft image equals the hard one except at pixels within
    the (tiny) coverage band of an edge or where two surfaces' depths nearly tie."""
    scene = _two_object_scene(tmp_path, camera, shading, cull=camera["near"] < 1)
    hard = render_hard(scene, tmp_path)
    soft = render_soft(_soft(scene, 1e-9, 1e-9), tmp_path)
    differ = np.abs(hard - soft).max(-1) > 1e-9
    assert differ.mean() < 0.01, differ.sum()


# --------------------------------------------------------------------------- textures


def test_srgb_decode_by_hand():
    from reference import srgb_to_linear

    codes = np.array([0, 10, 128, 255]) / 255
    # 10/255 = 0.0392 <= 0.04045 is on the linear segment; 128/255 on the power segment
    expected = [0.0, 10 / 255 / 12.92, ((128 / 255 + 0.055) / 1.055) ** 2.4, 1.0]
    np.testing.assert_allclose(srgb_to_linear(codes), expected, rtol=0, atol=TIGHT)
    assert srgb_to_linear(128 / 255) == pytest.approx(0.2158605, abs=1e-7)
    # the two segments meet at 0.04045 (to the standard's 4 digits)
    assert srgb_to_linear(0.04045) == pytest.approx(((0.04045 + 0.055) / 1.055) ** 2.4,
                                                    rel=1e-4)


def test_texture_lookup_by_hand():
    """Texel (i, j) of a 2 x 3 texture is centred at u = (j + 0.5) / 3, v = 1 - (i + 0.5) / 2:
    exact there, linear between centres, constant beyond the edge texels' centres."""
    from reference import texture_lookup

    texels = np.arange(2 * 3 * 3, dtype=np.float64).reshape(2, 3, 3) ** 1.5
    centres = [((j + 0.5) / 3, 1 - (i + 0.5) / 2) for i in range(2) for j in range(3)]
    np.testing.assert_allclose(texture_lookup(texels, np.array(centres)),
                               texels.reshape(6, 3), atol=TIGHT)
    # a quarter of the way from column 0's centre to column 1's, on row 1 (v = 0.25)
    u = 0.5 / 3 + 0.25 / 3
    np.testing.assert_allclose(texture_lookup(texels, np.array([[u, 0.25]]))[0],
                               0.75 * texels[1, 0] + 0.25 * texels[1, 1], atol=TIGHT)
    # midway between the four centres of columns 1-2, rows 0-1
    np.testing.assert_allclose(texture_lookup(texels, np.array([[2 / 3, 0.5]]))[0],
                               texels[:, 1:].reshape(4, 3).mean(0), atol=TIGHT)
    # clamped: far outside [0, 1] and inside the half-texel border give the corner texels
    for uv, texel in [((-3.0, 7.0), texels[0, 0]), ((0.1, 0.9), texels[0, 0]),
                      ((1.2, -0.5), texels[1, 2]), ((0.95, 0.1), texels[1, 2])]:
        np.testing.assert_allclose(texture_lookup(texels, np.array([uv]))[0], texel,
                                   atol=TIGHT)
    one = np.full((1, 1, 3), 0.3)
    np.testing.assert_allclose(texture_lookup(one, np.array([[0.2, 0.7], [5, -5]])), 0.3,
                               atol=TIGHT)


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "ascii"])
@pytest.mark.parametrize("uv_names", [("u", "v"), ("s", "t"), ("texture_u", "texture_v")])
def test_ply_reads_as_the_obj_does(tmp_path, binary, uv_names):
    from reference import read_obj, read_ply, srgb_to_linear
    from scenes import write_obj_uv, write_ply

    vertices, faces = icosphere(1)
    rng = np.random.default_rng(3)
    uv = rng.random((len(vertices), 2))
    codes = rng.integers(0, 256, (len(vertices), 3)).astype(np.uint8)
    ply = read_ply(write_ply(tmp_path / "m.ply", vertices, faces, normals=vertices, uv=uv,
                             colors=codes, binary=binary, uv_names=uv_names))
    obj = read_obj(write_obj_uv(tmp_path / "m.obj", vertices, faces, uv[faces], vertices))
    np.testing.assert_array_equal(ply.faces, obj.faces)
    for name in ("vertices", "file_normals", "uv"):  # the PLY holds float32
        np.testing.assert_allclose(getattr(ply, name), getattr(obj, name), atol=1e-6)
    np.testing.assert_allclose(ply.colors, srgb_to_linear(codes / 255), atol=TIGHT)
    linear = rng.random((len(vertices), 3)).astype(np.float32)
    ply = read_ply(write_ply(tmp_path / "f.ply", vertices, faces, colors=linear,
                             binary=binary))
    assert ply.uv is None and ply.file_normals is None
    np.testing.assert_array_equal(ply.colors, linear)


def test_obj_texture_coordinates_per_corner(tmp_path):
    """`f v/vt/vn` gives each face corner its own vt (a seam: one vertex, two vt), negative
    indices count back from the last record, and a vt index past the end is an error."""
    from reference import read_obj

    path = tmp_path / "seam.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0.1 0.2\nvt 0.3 0.4\n"
                    "vt 0.5 0.6 0.0\nvt 0.7 0.8\nvn 0 0 1\n"
                    "f 1/1/1 2/2/1 3/3/1\nf 2/4/1 4/-1/1 3/-4/1\n")
    mesh = read_obj(path)
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [1, 3, 2]])
    np.testing.assert_array_equal(mesh.uv, [[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]],
                                            [[0.7, 0.8], [0.7, 0.8], [0.1, 0.2]]])
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n")
    with pytest.raises(ValueError, match="out of range"):
        read_obj(path)


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_constant_texture_and_vertex_colours_render_as_the_constant(tmp_path, shading, mode):
    """A 1x1 texture, a uniform 2x3 one and vertex colours all equal to a constant render
    exactly as that constant, wherever the material is evaluated."""
    from scenes import planar_uv, write_obj_uv, write_ply, write_texture

    vertices, faces = transformed(icosphere(1, 0.9), rotation([1, 1, 0], 20))
    write_ply(tmp_path / "mesh.ply", vertices, faces,
              colors=np.tile(np.float32(R_DIF), (len(vertices), 1)), binary=False)
    write_texture(tmp_path / "dif.exr", np.float32(R_DIF).reshape(1, 1, 3))
    write_texture(tmp_path / "spec.exr", np.tile(np.float32(R_SPEC), (2, 3, 1)))
    write_texture(tmp_path / "shin.exr", np.full((2, 2, 1), SHININESS, np.float32))
    raster = {"mode": mode, "sigma": 3e-3, "gamma": 1e-2}
    render = render_hard if mode == "hard" else render_soft
    camera = perspective_camera(eye=(0.3, 0.5, 3.0))
    scene, _ = _single(tmp_path, (vertices, faces), (2, 2, 3), camera, shading=shading,
                       raster=raster, mat=_material(diffuse=np.float32(R_DIF).tolist(),
                                                    specular=np.float32(R_SPEC).tolist()))
    write_obj_uv(tmp_path / "mesh.obj", vertices, faces, planar_uv(vertices, faces))
    constant = render(scene, tmp_path)
    textured = with_changes(scene)
    textured["objects"][0]["material"].update(
        diffuse={"texture": "dif.exr"}, specular={"texture": "spec.exr"},
        shininess={"texture": "shin.exr"})
    np.testing.assert_allclose(render(textured, tmp_path), constant, atol=TIGHT)
    coloured = with_changes(scene)
    coloured["objects"][0].update(mesh="mesh.ply")
    coloured["objects"][0]["material"].update(diffuse={"vertex_colors": True},
                                              ambient={"vertex_colors": True})
    expected = render(with_changes(scene, objects=[{
        "mesh": "mesh.obj", "material": dict(scene["objects"][0]["material"],
                                             ambient=np.float32(R_DIF).tolist())}]),
        tmp_path)
    # the PLY holds float32 positions: equal to float32 rounding
    np.testing.assert_allclose(render(coloured, tmp_path), expected, atol=1e-6)
