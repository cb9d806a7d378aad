"""diffphong.mesh: OBJ and PLY loading, validation, and saving."""

import dataclasses
import struct
import warnings

import numpy as np
import pytest

from diffphong.errors import DiffphongError
from diffphong.mesh import MeshData, load_mesh, save_obj

SQUARE = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def _rotated(triangles):
    """Each triangle rotated to start at its smallest index: same triangle, same winding."""
    out = []
    for t in np.asarray(triangles).tolist():
        k = t.index(min(t))
        out.append(tuple(t[k:] + t[:k]))
    return sorted(out)


def _load_quietly(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a well-formed mesh loads without warnings
        return load_mesh(path)


# ----------------------------------------------------------------------------------- OBJ


def test_obj_without_normals_keeps_order_and_fans_polygons(tmp_path):
    text = SQUARE + "v 2 0 0\nv 5 5 5\n" + "f 1 2 3 4\nf 2 5 3\n"  # vertex 6 is unused
    mesh = _load_quietly(_write(tmp_path, "a.obj", text))
    assert isinstance(mesh, MeshData) and mesh.path == str(tmp_path / "a.obj")
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int32
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [5, 5, 5]]
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]
    assert mesh.normals is None


def test_obj_pentagon_is_fanned_from_its_first_vertex(tmp_path):
    text = SQUARE + "v 0.5 2 0\nf 2 3 5 4 1\n"
    mesh = _load_quietly(_write(tmp_path, "p.obj", text))
    assert mesh.faces.tolist() == [[1, 2, 4], [1, 4, 3], [1, 3, 0]]


def test_obj_normals_are_the_files_and_not_renormalized(tmp_path):
    text = SQUARE + "vn 0 0 2\nvn 0 1 1\n" + "f 1//1 2//1 3//2\nf 1//1 3//2 4//2\n"
    mesh = _load_quietly(_write(tmp_path, "n.obj", text))
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert mesh.normals.tolist() == [[0, 0, 2], [0, 0, 2], [0, 1, 1], [0, 1, 1]]


def test_obj_vertex_with_two_normals_is_split(tmp_path):
    # vertex 1 is used with normal 1 in the first face and normal 2 in the second: the first
    # pair keeps index 0, the second becomes a new vertex 4 at the same position.
    text = SQUARE + "vt 0 0\nvn 0 0 1\nvn 1 0 0\n" + "f 1/1/1 2/1/1 3/1/1\nf 1/1/2 3/1/2 4/1/2\n"
    mesh = _load_quietly(_write(tmp_path, "s.obj", text))
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0], [1, 1, 0]]
    assert mesh.faces.tolist() == [[0, 1, 2], [4, 5, 3]]
    assert mesh.normals.tolist() == [[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0], [1, 0, 0], [1, 0, 0]]


def test_obj_negative_indices_and_comments(tmp_path):
    text = "# a comment\n" + SQUARE + "vn 0 0 1\nf -4//-1 -3//-1 -2//-1  # trailing comment\n"
    mesh = _load_quietly(_write(tmp_path, "neg.obj", text))
    assert mesh.faces.tolist() == [[0, 1, 2]]
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0]]  # vertex 4 unused
    assert mesh.normals.tolist() == [[0, 0, 1]] * 3


def test_obj_with_normals_on_some_faces_only_warns_and_uses_none(tmp_path):
    text = SQUARE + "vn 0 0 1\nf 1//1 2//1 3//1\nf 1 3 4\n"
    with pytest.warns(UserWarning, match=r"m\.obj: 3 of 6 face corners have no normal"):
        mesh = load_mesh(_write(tmp_path, "m.obj", text))
    assert mesh.normals is None and len(mesh.faces) == 2


@pytest.mark.parametrize(
    "body, message",
    [
        ("f 1 2 5\n", r"line 5: vertex index 5 is out of range; 4 vertices"),
        ("f 1 2 0\n", r"line 5: vertex index 0 is out of range"),
        ("f 1 2 -5\n", r"line 5: vertex index -5 is out of range"),
        ("vn 0 0 1\nf 1//1 2//2 3//1\n", r"line 6: normal index 2 is out of range"),
        ("f 1 2\n", r"line 5: face has 2 vertices; at least 3"),
        ("f 1 2 x\n", r"line 5: vertex index 'x' is not an integer"),
        ("v 1 2\nf 1 2 3\n", r"line 5: 'v' has 2 numbers; 3 are needed"),
        ("v 1 2 abc\nf 1 2 3\n", r"line 5: 'v': could not convert"),
        ("", r"mesh has no faces"),
        ("v nan 0 0\nf 1 2 5\n", r"1 vertices have NaN or infinite coordinates \(first: vertex 4"),
        ("v 0 inf 0\nf 1 2 5\n", r"1 vertices have NaN or infinite"),
        ("vn 0 0 0\nf 1//1 2//1 3//1\n", r"3 vertex normals are zero or not finite"),
        ("vn 0 nan 1\nf 1//1 2//1 3//1\n", r"3 vertex normals are zero or not finite"),
    ],
)
def test_bad_obj_files(tmp_path, body, message):
    path = _write(tmp_path, "bad.obj", SQUARE + body)
    with pytest.raises(DiffphongError, match=rf"^{tmp_path / 'bad.obj'}: .*{message}"):
        load_mesh(path)


def test_degenerate_faces_warn_once_and_are_kept(tmp_path):
    # a repeated vertex and three collinear vertices: two zero-area faces
    text = SQUARE + "v 2 0 0\nf 1 2 3\nf 1 1 2\nf 1 2 5\n"
    with pytest.warns(UserWarning) as record:
        mesh = load_mesh(_write(tmp_path, "d.obj", text))
    assert len(record) == 1
    assert str(record[0].message).startswith(f"{tmp_path / 'd.obj'}: 2 of 3 faces are degenerate")
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 0, 1], [0, 1, 4]]


def test_tiny_but_proper_faces_are_not_degenerate(tmp_path):
    text = "v 0 0 0\nv 1e-9 0 0\nv 0 1e-9 0\nf 1 2 3\n"
    assert len(_load_quietly(_write(tmp_path, "tiny.obj", text)).faces) == 1


def test_missing_file(tmp_path):
    with pytest.raises(DiffphongError, match=r"nothing\.obj: mesh file does not exist"):
        load_mesh(tmp_path / "nothing.obj")


def test_mesh_data_is_frozen(tmp_path):
    mesh = _load_quietly(_write(tmp_path, "a.obj", SQUARE + "f 1 2 3\n"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        mesh.faces = None


# ----------------------------------------------------------------------------------- PLY

PLY_HEADER = (
    "ply\nformat ascii 1.0\nelement vertex 4\n"
    "property float x\nproperty float y\nproperty float z\n{normals}"
    "element face {faces}\nproperty list uchar int vertex_indices\nend_header\n"
)
PLY_NORMALS = "property float nx\nproperty float ny\nproperty float nz\n"


def test_ply_without_normals_fans_quads(tmp_path):
    text = PLY_HEADER.format(normals="", faces=1) + "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"
    mesh = _load_quietly(_write(tmp_path, "q.ply", text))
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    # two counter-clockwise triangles covering the quad, whichever diagonal the fan uses
    assert _rotated(mesh.faces) in ([(0, 1, 2), (0, 2, 3)], [(0, 1, 3), (1, 2, 3)])
    assert mesh.normals is None  # trimesh would compute some; they are not the file's


def test_ply_normals_come_from_the_file(tmp_path):
    text = (PLY_HEADER.format(normals=PLY_NORMALS, faces=2)
            + "0 0 0 0 0 1\n1 0 0 0 0 3\n1 1 0 0 1 1\n0 1 0 1 0 1\n3 0 1 2\n3 0 2 3\n")
    mesh = _load_quietly(_write(tmp_path, "n.ply", text))
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert mesh.normals.tolist() == [[0, 0, 1], [0, 0, 3], [0, 1, 1], [1, 0, 1]]


def test_binary_ply(tmp_path):
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
              "property double x\nproperty double y\nproperty double z\n"
              "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    vertices = [0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    body = struct.pack("<9d", *vertices) + struct.pack("<B3i", 3, 0, 1, 2)
    (tmp_path / "b.ply").write_bytes(header.encode() + body)
    mesh = _load_quietly(tmp_path / "b.ply")
    assert mesh.vertices.ravel().tolist() == vertices
    assert mesh.faces.tolist() == [[0, 1, 2]]


def test_ply_face_index_out_of_range(tmp_path):
    text = PLY_HEADER.format(normals="", faces=1) + "0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 9\n"
    with pytest.raises(DiffphongError, match=r"o\.ply: face 0 has vertex indices \[0, 1, 9\]; allowed are 0\.\.3"):
        load_mesh(_write(tmp_path, "o.ply", text))


def test_ply_zero_normal(tmp_path):
    text = (PLY_HEADER.format(normals=PLY_NORMALS, faces=1)
            + "0 0 0 0 0 1\n1 0 0 0 0 0\n1 1 0 0 1 1\n0 1 0 1 0 1\n3 0 1 2\n")
    with pytest.raises(DiffphongError, match=r"z\.ply: 1 vertex normals are zero .*first: vertex 1"):
        load_mesh(_write(tmp_path, "z.ply", text))


def test_ply_point_cloud_is_not_a_mesh(tmp_path):
    text = ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n0 0 0\n1 1 1\n")
    with pytest.raises(DiffphongError, match=r"pc\.ply: file holds no triangle mesh"):
        load_mesh(_write(tmp_path, "pc.ply", text))


@pytest.mark.parametrize("name", ["garbage.ply", "garbage.stl", "garbage.xyz"])
def test_unreadable_files(tmp_path, name):
    (tmp_path / name).write_bytes(b"\x00\x01 definitely not a mesh \xff" * 4)
    with pytest.raises(DiffphongError, match=rf"{name}: (cannot read mesh file|file holds no)"):
        load_mesh(tmp_path / name)


# -------------------------------------------------------------------------------- saving


def test_save_obj_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(5, 3))
    faces = np.array([[0, 1, 2], [2, 3, 4], [0, 2, 4]])
    normals = rng.normal(size=(5, 3))
    save_obj(tmp_path / "n.obj", vertices, faces, normals)
    save_obj(tmp_path / "p.obj", vertices, faces)
    with_normals, plain = _load_quietly(tmp_path / "n.obj"), _load_quietly(tmp_path / "p.obj")
    for mesh in (with_normals, plain):
        assert np.array_equal(mesh.vertices, vertices)
        assert np.array_equal(mesh.faces, faces)
    assert np.array_equal(with_normals.normals, normals) and plain.normals is None


def test_save_obj_refuses_bad_input_and_missing_folder(tmp_path):
    vertices = np.zeros((3, 3))
    with pytest.raises(DiffphongError, match=r"x\.obj: face indices span 0\.\.3; allowed are 0\.\.2"):
        save_obj(tmp_path / "x.obj", vertices, [[0, 1, 3]])
    with pytest.raises(DiffphongError, match=r"x\.obj: normals have shape \(2, 3\)"):
        save_obj(tmp_path / "x.obj", vertices, [[0, 1, 2]], np.ones((2, 3)))
    with pytest.raises(DiffphongError, match=r"x\.obj: vertices contain NaN"):
        save_obj(tmp_path / "x.obj", [[0, 0, 0], [1, 0, 0], [0, np.nan, 0]], [[0, 1, 2]])
    with pytest.raises(DiffphongError, match="output folder .* does not exist"):
        save_obj(tmp_path / "no" / "x.obj", vertices, [[0, 1, 2]])
    assert list(tmp_path.iterdir()) == []
