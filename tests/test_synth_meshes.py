"""data_synth.meshes: outward winding, closedness, topology and sizes, checked by hand."""

from collections import Counter

import numpy as np
import pytest

import data_synth
from diffphong.errors import DiffphongError


def face_normals(vertices, faces):
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    return np.cross(v1 - v0, v2 - v0)


def signed_volume(vertices, faces):
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    return np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6


def directed_edges(faces):
    return Counter((int(a), int(b)) for f in faces for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])))


def is_closed_and_consistent(faces):
    """Every edge is shared by exactly two faces that traverse it in opposite directions."""
    directed = directed_edges(faces)
    return all(count == 1 and directed.get((b, a)) == 1 for (a, b), count in directed.items())


def euler_characteristic(vertices, faces):
    edges = {tuple(sorted(e)) for e in directed_edges(faces)}
    return len(vertices) - len(edges) + len(faces)


CLOSED = {
    "icosphere": lambda: data_synth.icosphere(2),
    "uv_sphere": lambda: data_synth.uv_sphere(7, 11),
    "cube": lambda: data_synth.cube(),
    "blob": lambda: data_synth.blob(3, amplitude=0.3, seed=5),
    "torus": lambda: data_synth.torus(1.0, 0.35, 20, 9),
}
ALL = {**CLOSED, "plane": lambda: data_synth.plane(2.0, 3)}


@pytest.mark.parametrize("name", ALL)
def test_dtypes_and_no_degenerate_faces(name):
    vertices, faces = ALL[name]()
    assert vertices.dtype == np.float64 and vertices.shape[1] == 3
    assert faces.dtype == np.int32 and faces.shape[1] == 3
    assert faces.min() == 0 and faces.max() == len(vertices) - 1  # every vertex used
    assert np.all(np.linalg.norm(face_normals(vertices, faces), axis=1) > 1e-6)


@pytest.mark.parametrize("name", CLOSED)
def test_closed_meshes_are_watertight_and_wound_outward(name):
    vertices, faces = CLOSED[name]()
    assert is_closed_and_consistent(faces)
    assert signed_volume(vertices, faces) > 0


@pytest.mark.parametrize("name", ["icosphere", "uv_sphere", "cube", "blob"])
def test_face_normals_point_away_from_the_centre(name):
    vertices, faces = CLOSED[name]()
    centroids = vertices[faces].mean(axis=1)
    # star-shaped around the origin: every normal has a positive outward component
    assert np.all(np.einsum("ij,ij->i", face_normals(vertices, faces), centroids) > 0)


def test_torus_normals_point_away_from_the_core_circle():
    major = 1.0
    vertices, faces = data_synth.torus(major, 0.35, 20, 9)
    centroids = vertices[faces].mean(axis=1)
    radial = centroids[:, :2] / np.linalg.norm(centroids[:, :2], axis=1, keepdims=True)
    core = np.concatenate([major * radial, np.zeros((len(faces), 1))], axis=1)
    assert np.all(np.einsum("ij,ij->i", face_normals(vertices, faces), centroids - core) > 0)


@pytest.mark.parametrize(
    "name, expected",
    [("icosphere", 2), ("uv_sphere", 2), ("cube", 2), ("blob", 2), ("torus", 0), ("plane", 1)],
)
def test_euler_characteristic(name, expected):
    assert euler_characteristic(*ALL[name]()) == expected


@pytest.mark.parametrize("subdivisions", [0, 1, 3])
def test_icosphere_counts_and_radius(subdivisions):
    vertices, faces = data_synth.icosphere(subdivisions, radius=2.5)
    assert len(vertices) == 10 * 4**subdivisions + 2
    assert len(faces) == 20 * 4**subdivisions
    np.testing.assert_allclose(np.linalg.norm(vertices, axis=1), 2.5, rtol=1e-14)


def test_icosphere_volume_approaches_the_sphere_from_below():
    exact = 4 / 3 * np.pi
    volumes = [signed_volume(*data_synth.icosphere(s)) for s in (1, 2, 4)]
    assert volumes[0] < volumes[1] < volumes[2] < exact
    assert volumes[2] > 0.995 * exact


@pytest.mark.parametrize("n_lat, n_lon", [(2, 3), (7, 11), (16, 32)])
def test_uv_sphere_counts_radius_and_poles(n_lat, n_lon):
    vertices, faces = data_synth.uv_sphere(n_lat, n_lon, radius=0.5)
    assert len(vertices) == (n_lat - 1) * n_lon + 2
    assert len(faces) == 2 * n_lon * (n_lat - 1)
    np.testing.assert_allclose(np.linalg.norm(vertices, axis=1), 0.5, rtol=1e-14)
    assert vertices[0].tolist() == [0, 0.5, 0] and vertices[-1].tolist() == [0, -0.5, 0]
    assert is_closed_and_consistent(faces) and signed_volume(vertices, faces) > 0


def test_uv_sphere_octahedron_by_hand():
    # 2 bands x 4 segments is the octahedron with vertices at +-0.5 on the axes:
    # volume = 8 tetrahedra of r^3 / 6
    vertices, faces = data_synth.uv_sphere(2, 4, radius=0.5)
    assert np.isclose(signed_volume(vertices, faces), 8 * 0.5**3 / 6, rtol=1e-14)


@pytest.mark.parametrize("n_major, n_minor", [(3, 3), (20, 9), (48, 24)])
def test_torus_counts_and_tube(n_major, n_minor):
    major, minor = 2.0, 0.5
    vertices, faces = data_synth.torus(major, minor, n_major, n_minor)
    assert len(vertices) == n_major * n_minor and len(faces) == 2 * n_major * n_minor
    rho = np.linalg.norm(vertices[:, :2], axis=1)
    np.testing.assert_allclose(np.hypot(rho - major, vertices[:, 2]), minor, rtol=1e-13)
    assert is_closed_and_consistent(faces)


def test_torus_volume_tends_to_pappus():
    exact = 2 * np.pi**2 * 1.0 * 0.35**2  # area of the tube section times the path of its centre
    volume = signed_volume(*data_synth.torus(1.0, 0.35, 96, 48))
    assert 0.99 * exact < volume < exact


@pytest.mark.parametrize("size", [2.0, 3.0])
def test_cube_by_hand(size):
    vertices, faces = data_synth.cube(size)
    assert len(vertices) == 8 and len(faces) == 12
    assert set(np.abs(vertices).ravel().tolist()) == {size / 2}
    assert signed_volume(vertices, faces) == pytest.approx(size**3, rel=1e-14)
    # each face's unit normal is one of the six axis directions, each used by two faces
    unit = face_normals(vertices, faces) / size**2
    assert Counter(map(tuple, unit.round(12).tolist())) == Counter(
        {(1, 0, 0): 2, (-1, 0, 0): 2, (0, 1, 0): 2, (0, -1, 0): 2, (0, 0, 1): 2, (0, 0, -1): 2}
    )


@pytest.mark.parametrize("n", [1, 2, 5])
def test_plane_by_hand(n):
    size = 3.0
    vertices, faces = data_synth.plane(size, n)
    assert len(vertices) == (n + 1) ** 2 and len(faces) == 2 * n * n
    assert np.all(vertices[:, 2] == 0)
    assert vertices[:, :2].min() == -1.5 and vertices[:, :2].max() == 1.5
    normals = face_normals(vertices, faces)
    cell_area = (size / n) ** 2
    np.testing.assert_allclose(normals, [[0, 0, cell_area]] * len(faces), atol=1e-12)
    # an open sheet: 4 n boundary edges used once, every inner edge twice in opposite ways
    directed = directed_edges(faces)
    boundary = [e for e in directed if (e[1], e[0]) not in directed]
    assert len(boundary) == 4 * n and all(c == 1 for c in directed.values())


def test_blob_is_deterministic_bounded_and_seed_dependent():
    amplitude = 0.2
    a, faces = data_synth.blob(3, amplitude=amplitude, seed=1)
    b, _ = data_synth.blob(3, amplitude=amplitude, seed=1)
    c, _ = data_synth.blob(3, amplitude=amplitude, seed=2)
    sphere, sphere_faces = data_synth.icosphere(3)
    assert np.array_equal(a, b) and not np.allclose(a, c)
    assert np.array_equal(faces, sphere_faces)
    radius = np.linalg.norm(a, axis=1)
    assert radius.min() >= 1 - amplitude and radius.max() <= 1 + amplitude
    assert radius.max() - radius.min() > amplitude / 2  # it is visibly displaced
    # displaced along the normals: same directions as the icosphere's vertices
    np.testing.assert_allclose(a / radius[:, None], sphere, atol=1e-14)
    assert np.array_equal(data_synth.blob(2, amplitude=0.0)[0], data_synth.icosphere(2)[0])


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: data_synth.uv_sphere(1, 8), r"uv_sphere: n_lat: 1 .*integer >= 2"),
        (lambda: data_synth.uv_sphere(4, 2.5), r"uv_sphere: n_lon: 2.5"),
        (lambda: data_synth.torus(1.0, 1.0), r"torus: minor: 1.0 .*< major"),
        (lambda: data_synth.icosphere(-1), r"icosphere: subdivisions: -1"),
        (lambda: data_synth.cube(0.0), r"cube: size: 0.0"),
        (lambda: data_synth.plane(2.0, 0), r"plane: n: 0"),
        (lambda: data_synth.blob(2, amplitude=1.0), r"blob: amplitude: 1.0"),
    ],
)
def test_bad_parameters(call, message):
    with pytest.raises(DiffphongError, match=message):
        call()
