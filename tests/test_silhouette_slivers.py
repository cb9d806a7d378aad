"""Hard mode at grazing silhouette slivers, against the ray-casting reference (tests/reference.py).

With `cull_backfaces: false`, the front faces at a sphere's outline are slivers in screen space
(tiny area, huge affine barycentric coefficients), and the back faces behind them lie a hair
farther. In float32 those barycentrics need not sum to 1 (0.9957 for the front face at pixel
(203, 168) of the fov 90 view, evaluated in NumPy float32), and a depth key interpolated from
them unnormalised is off by that factor, enough to let a back face win. The case is the one an
outside check found against PyTorch3D's shader test images: a 512x512 ico-sphere of 5
subdivisions (20,480 faces), eye at distance 2.7, elevation 45 and azimuth 45 degrees
(PyTorch3D's `look_at_view_transform`), fov 90 and 60. Before the fix, on the development
machine, fov 60 drew the back face at pixel (246, 432) (PyTorch3D's pixel too), depth 2.32914,
over the front face at 2.32898, and the orthographic view below one at (246, 488); whether
fov 90 shows it depends on how XLA compiles the sums (it did not there).

The reference ray-casts only a band of pixels around the outline (every face against every
pixel of a 512x512 image would take minutes in NumPy): each 16x16 block of band pixels is cast
against the faces whose screen box meets the block, which cannot leave out a face that a ray
through one of its pixels hits.
"""
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import diffphong
from diffphong import counted_capacities
from diffphong.caches import TRACE_COUNTS
from reference import _intersect, drawn_faces, parse_scene
from scenes import icosphere, material, scene_dict, with_changes, write_scene

SIZE = 512
DIST, ELEV, AZIM = 2.7, 45.0, 45.0
BLOCK = 16
#: relative depth agreement with the float64 reference: float32 vertices and screen positions
#: of a sliver move its plane by about 1e-5 of the depth (2.8e-5 the largest seen here, in the
#: orthographic view); the back faces the defect drew were 7e-5 (fov 60), 4.5e-4 (orthographic)
#: and, in PyTorch3D's report, 7e-4 (fov 90) farther than the front face
DEPTH_RTOL = 5e-5


def _eye(dist, elev, azim):
    """PyTorch3D's look_at_view_transform(dist, elev, azim) camera position (up +y)."""
    e, a = math.radians(elev), math.radians(azim)
    return [dist * math.cos(e) * math.sin(a), dist * math.sin(e), dist * math.cos(e) * math.cos(a)]


def _scene_dict(camera):
    camera = {"eye": _eye(DIST, ELEV, AZIM), "target": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0],
              "near": 0.1, "far": 100.0, **camera}
    return scene_dict([("sphere.obj", material())], width=SIZE, height=SIZE, camera=camera,
                      cull_backfaces=False)


def _perspective(fov):
    return _scene_dict({"projection": "perspective", "fov_y_deg": fov})


def _band(camera, inner_radius):
    """Pixels whose ray passes between the mesh's inscribed sphere and its circumscribed unit
    sphere, widened by two pixels: every silhouette sliver lies in there."""
    distance = np.linalg.norm(camera.eye)
    if camera.perspective:  # the angle off the axis
        radius = np.arctan(np.linalg.norm(camera.pixel_centres()[:, :, 0], axis=-1) * camera.tan_half_fov)
        lo, hi = math.asin(inner_radius / distance), math.asin(1.0 / distance)
        pixel = 2 * camera.tan_half_fov / SIZE  # about the angle of one pixel near the axis
    else:  # the distance from the axis
        radius = np.linalg.norm(camera.pixel_centres()[:, :, 0], axis=-1) * camera.half_height
        lo, hi, pixel = inner_radius, 1.0, 2 * camera.half_height / SIZE
    return (radius >= lo - 2 * pixel) & (radius <= hi + 2 * pixel)


def _reference_band(ref, band):
    """Nearest hit (face, depth) of the reference's rays at the band's pixels (-1, inf: none)."""
    camera, triangles = ref.camera, ref.triangles
    origins, directions = (x.reshape(SIZE, SIZE, 3) for x in camera.rays())
    screen = camera.view_to_screen(camera.to_view(triangles))  # (F, 3, 2), all in front
    column = (screen[..., 0] / camera.aspect + 1) * SIZE / 2 - 0.5
    row = (1 - screen[..., 1]) * SIZE / 2 - 0.5
    box = [column.min(1) - 1, column.max(1) + 1, row.min(1) - 1, row.max(1) + 1]
    face = np.full((SIZE, SIZE), -1)
    depth = np.full((SIZE, SIZE), np.inf)
    for i0 in range(0, SIZE, BLOCK):
        for j0 in range(0, SIZE, BLOCK):
            pixels = np.argwhere(band[i0:i0 + BLOCK, j0:j0 + BLOCK]) + (i0, j0)
            if len(pixels) == 0:
                continue
            near = np.flatnonzero((box[0] <= j0 + BLOCK) & (box[1] >= j0)
                                  & (box[2] <= i0 + BLOCK) & (box[3] >= i0))
            i, j = pixels.T
            hit, bary = _intersect(origins[i, j], directions[i, j], triangles[near],
                                   camera.near, camera.far)
            found = hit >= 0
            points = np.einsum("nc,ncx->nx", bary, triangles[near[np.maximum(hit, 0)]])
            face[i, j] = np.where(found, near[np.maximum(hit, 0)], -1)
            # the rays' direction has f-part 1, so the depth is the distance along f
            depth[i, j] = np.where(found, (points - camera.eye) @ camera.forward, np.inf)
    return face, depth


def _mesh():
    vertices, faces = icosphere(5)
    assert len(faces) == 20480
    inner_radius = np.min(np.linalg.norm(vertices[faces].mean(1), axis=-1))  # below the planes'
    return (vertices, faces), inner_radius


def _check(fragments, scene, folder, inner_radius, label):
    """The drawn faces are front faces, and at the outline's pixels the drawn depth is the
    reference's nearest hit."""
    drawn = np.asarray(fragments.valid[..., 0])
    drawn_face = np.where(drawn, np.asarray(fragments.face[..., 0]), -1)
    drawn_depth = np.where(drawn, np.asarray(fragments.depth[..., 0]), np.inf)
    ref = parse_scene(scene, folder)
    front = drawn_faces(parse_scene(with_changes(scene, cull_backfaces=True), folder))
    # a closed convex mesh seen from outside: the nearest hit is a front face everywhere
    back = np.argwhere(drawn & ~front[np.maximum(drawn_face, 0)])
    assert len(back) == 0, (f"{label}: back faces drawn at {back[:10].tolist()}, depths "
                            f"{drawn_depth[tuple(back[:10].T)].tolist()}")

    band = _band(ref.camera, inner_radius)
    assert 0.3 < drawn[band].mean() < 0.9  # the outline is in the band
    face, depth = _reference_band(ref, band)
    assert np.all(front[face[band & (face >= 0)]])
    # coverage: pixel centres within float32 rounding of the outline may go either way
    assert np.sum(band & (drawn != (face >= 0))) <= 2, label
    both = band & drawn & (face >= 0)
    error = np.abs(drawn_depth[both] - depth[both]) / depth[both]
    worst = tuple(np.argwhere(both)[np.argmax(error)])
    assert error.max() <= DEPTH_RTOL, (
        f"{label}: pixel {worst} drawn face {drawn_face[worst]} at depth {drawn_depth[worst]}, "
        f"reference face {face[worst]} at {depth[worst]}")


def test_silhouette_slivers_draw_the_front_face(tmp_path):
    """PyTorch3D's case: fov 60 and 90, one compiled program for both."""
    mesh, inner_radius = _mesh()
    scene = diffphong.load_scene(write_scene(tmp_path, _perspective(60.0), {"sphere.obj": mesh}))
    with_fov = lambda fov: eqx.tree_at(lambda s: s.camera.fov_y_deg, scene,
                                       jnp.asarray(fov, jnp.float32))
    # binning capacities that fit both cameras (fov 60 needs more pairs, fov 90 more faces
    # per tile), so that neither overflows and recompiles
    caps = [counted_capacities(with_fov(fov)) for fov in (60.0, 90.0)]
    caps = caps[0]._replace(pairs=max(c.pairs for c in caps),
                            per_tile=max(c.per_tile for c in caps))
    traces = None
    for fov in (60.0, 90.0):
        fragments = diffphong.rasterize(with_fov(fov), capacities=caps)
        if traces is None:
            traces = TRACE_COUNTS["rasterize"]
        else:  # the fov is a value leaf: the second camera reuses the compiled program
            assert TRACE_COUNTS["rasterize"] == traces
        _check(fragments, _perspective(fov), tmp_path, inner_radius, f"fov {fov}")


def test_silhouette_slivers_draw_the_front_face_orthographic(tmp_path):
    """The same view through an orthographic window 2.2 high: without the renormalisation the
    back face won at pixel (246, 488), 4.5e-4 farther."""
    mesh, inner_radius = _mesh()
    scene = _scene_dict({"projection": "orthographic", "ortho_height": 2.2})
    fragments = diffphong.rasterize(diffphong.load_scene(
        write_scene(tmp_path, scene, {"sphere.obj": mesh})))
    _check(fragments, scene, tmp_path, inner_radius, "orthographic")
