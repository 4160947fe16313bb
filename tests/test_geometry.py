import numpy as np
import pytest

from avatarbench.geometry import (
    Mesh, MeshError, NormalisingCube, atomic_write_bytes, box, icosphere, load_mesh, sample_surface, save_mesh,
)
from avatarbench.metrics.distances import point_to_surface


def test_mesh_coerces_dtypes_and_is_read_only():
    m = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 5.0


@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (np.zeros((3, 2)), [[0, 1, 2]], r"vertices must have shape \(V, 3\)"),
        (np.zeros((3, 3)), [[0, 1]], r"faces must have shape \(F, 3\)"),
        (np.zeros((3, 3)), [[0.5, 1, 2]], "integer"),
    ],
)
def test_mesh_rejects_wrong_shapes(vertices, faces, message):
    with pytest.raises(MeshError, match=message):
        Mesh(vertices, faces, name="bad")


def test_validate_names_mesh_and_problem():
    tri = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    with pytest.raises(MeshError, match="pred: empty mesh"):
        Mesh(np.zeros((0, 3)), np.zeros((0, 3)), name="pred").validate()
    with pytest.raises(MeshError, match="no faces"):
        Mesh(tri, np.zeros((0, 3)), name="pred").validate()
    with pytest.raises(MeshError, match="1 vertices have NaN or inf.*vertex 1"):
        Mesh([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]], [[0, 1, 2]], name="pred").validate()
    with pytest.raises(MeshError, match=r"out of range \[0, 3\): min 0, max 7"):
        Mesh(tri, [[0, 1, 7]], name="pred").validate()


def test_validate_counts_degenerate_faces_and_open_edges():
    v = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]]
    # face 1 repeats an index, face 2 is collinear (zero area)
    report = Mesh(v, [[0, 1, 2], [0, 0, 1], [0, 1, 3]]).validate()
    assert report.n_degenerate_faces == 2
    assert not report.is_watertight
    closed = icosphere(1.0, 2).validate()
    assert closed.is_watertight and closed.n_degenerate_faces == 0


def test_normals_of_sphere_point_outwards():
    s = icosphere(2.0, 3)
    n = s.vertex_normals()
    radial = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", n, radial) > 0.99).all()
    centroids = s.triangles().mean(axis=1)
    assert (np.einsum("ij,ij->i", s.face_normals(), centroids) > 0).all()


def test_box_area():
    b = box((1.0, 2.0, 3.0))
    assert b.face_areas().sum() == pytest.approx(2 * (1 * 2 + 2 * 3 + 1 * 3))


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".npz"])
def test_save_load_round_trip_is_exact(tmp_path, random_mesh, suffix):
    path = save_mesh(random_mesh, tmp_path / f"m{suffix}")
    back = load_mesh(path)
    # No processing on load: vertex order, count and float64 values survive.
    np.testing.assert_array_equal(back.vertices, random_mesh.vertices)
    np.testing.assert_array_equal(back.faces, random_mesh.faces)
    assert back.name == str(path)
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


def test_load_keeps_unreferenced_and_duplicate_vertices(tmp_path):
    # Registered meshes must keep their vertex numbering even with duplicates / unused vertices.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0], [5, 5, 5]], dtype=float)
    m = Mesh(v, [[0, 1, 2], [1, 3, 0]])
    back = load_mesh(save_mesh(m, tmp_path / "dup.ply"))
    np.testing.assert_array_equal(back.vertices, v)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(MeshError, match="nope.ply: no such file"):
        load_mesh(tmp_path / "nope.ply")
    (tmp_path / "m.stl").write_text("solid x\nendsolid x\n")
    with pytest.raises(MeshError, match="m.stl: unsupported mesh format"):
        load_mesh(tmp_path / "m.stl")
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    with pytest.raises(MeshError, match="garbage.npz: cannot read NPZ"):
        load_mesh(tmp_path / "garbage.npz")
    np.savez(tmp_path / "wrongkeys.npz", v=np.zeros((3, 3)))
    with pytest.raises(MeshError, match=r"wrongkeys.npz: NPZ lacks key\(s\) \['vertices', 'faces'\]"):
        load_mesh(tmp_path / "wrongkeys.npz")
    (tmp_path / "cloud.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshError, match="cloud.obj: no faces"):
        load_mesh(tmp_path / "cloud.obj")
    np.savez(tmp_path / "nan.npz", vertices=np.full((3, 3), np.nan), faces=[[0, 1, 2]])
    with pytest.raises(MeshError, match="nan.npz: 3 vertices have NaN"):
        load_mesh(tmp_path / "nan.npz")
    assert load_mesh(tmp_path / "nan.npz", validate=False).n_vertices == 3


def test_atomic_write_keeps_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "result.bin"
    atomic_write_bytes(target, b"old")

    with pytest.raises(TypeError):
        atomic_write_bytes(target, object())  # fails inside the write
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["result.bin"]


def test_sample_surface_lies_on_surface_and_is_deterministic(random_mesh):
    p1, f1 = sample_surface(random_mesh, 5000, seed=7)
    p2, f2 = sample_surface(random_mesh, 5000, seed=7)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(f1, f2)
    assert point_to_surface(p1, random_mesh).max() < 1e-12
    p3, _ = sample_surface(random_mesh, 5000, seed=8)
    assert not np.array_equal(p1, p3)


def test_sample_surface_is_area_uniform():
    # Box 1 x 1 x 4: the four long sides hold 16 of the 18 m^2 of area.
    b = box((1.0, 1.0, 4.0))
    p, _ = sample_surface(b, 200_000, seed=0)
    on_caps = np.isclose(np.abs(p[:, 2]), 2.0).mean()
    assert on_caps == pytest.approx(2 / 18, abs=0.005)


def test_normalising_cube_maps_its_corners_to_the_unit_cube_and_round_trips():
    cube = NormalisingCube(np.array([1.0, 2.0, 3.0]), 0.5)
    corners = np.array([[1.5, 2.5, 3.5], [0.5, 1.5, 2.5], [1.0, 2.0, 3.0]])
    assert np.allclose(cube.normalise(corners), [[1, 1, 1], [-1, -1, -1], [0, 0, 0]])
    x = np.random.default_rng(0).normal(size=(50, 3))
    assert np.allclose(cube.denormalise(cube.normalise(x)), x)


def test_canonical_box_pads_the_largest_side_of_the_body():
    from avatarbench.methods.canonical_sdf import CanonicalBox

    body = box(extents=(0.4, 1.6, 0.2), center=(0.1, 0.9, 0.0)).vertices
    cube = CanonicalBox.of_body(body, pad=1.25)
    assert np.allclose(cube.centre, [0.1, 0.9, 0.0]) and np.isclose(cube.half_size, 1.25 * 0.8)
    n = cube.normalise(body)
    assert np.isclose(np.abs(n[:, 1]).max(), 1 / 1.25) and np.abs(n).max() <= 1.0
