import numpy as np
import pytest

from avatarbench.geometry import Mesh, icosphere
from avatarbench.metrics.normals import normal_consistency


def _flipped(mesh: Mesh) -> Mesh:
    return Mesh(mesh.vertices, mesh.faces[:, ::-1], name="flipped")


def test_mesh_with_itself_is_perfectly_consistent(random_mesh):
    occ = normal_consistency(random_mesh, random_mesh, variant="occnet", n_samples=20_000)
    assert occ.a_to_b.shape == (20_000,) and occ.b_to_a.shape == (20_000,)
    assert occ.mean() > 0.99  # different samples on the same faces; nearest is mostly same face
    meta = normal_consistency(random_mesh, random_mesh, variant="metaavatar")
    assert meta.a_to_b is None and meta.b_to_a.shape == (random_mesh.n_vertices,)
    np.testing.assert_allclose(meta.b_to_a, 1.0)


def test_flipped_orientation_separates_the_variants():
    s = icosphere(1.0, 3)
    # occnet takes |cos|, so it ignores orientation; metaavatar's ||n_p - n_g|| = 2 gives -1
    assert normal_consistency(_flipped(s), s, variant="occnet", n_samples=20_000).mean() > 0.99
    np.testing.assert_allclose(normal_consistency(_flipped(s), s, variant="metaavatar").b_to_a, -1.0)


def test_scaled_sphere_keeps_vertex_normals():
    inner, outer = icosphere(1.0, 3), icosphere(1.3, 3)
    np.testing.assert_allclose(normal_consistency(outer, inner, variant="metaavatar").b_to_a, 1.0, atol=1e-12)


def test_perpendicular_planes_have_zero_consistency():
    # A thin plate lying in XY against one lying in XZ: every nearest normal is perpendicular.
    xy = Mesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    xz = Mesh([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], [[0, 1, 2], [0, 2, 3]])
    assert normal_consistency(xy, xz, variant="occnet", n_samples=2000).mean() == pytest.approx(0.0, abs=1e-12)


def test_unknown_variant():
    s = icosphere(1.0, 1)
    with pytest.raises(ValueError, match="variant must be"):
        normal_consistency(s, s, variant="pifu")


# -- angle-weighted vertex normals (MetaAvatar's trimesh normals) ------------------------------
def _angle_weighted_normals_by_loop(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Reference: for every corner of every face, add (interior angle by arccos) x (unit face
    normal) to the corner's vertex, then normalise. A different angle formula (arccos of the
    normalised dot product) and accumulation from the library's."""
    acc = np.zeros((len(vertices), 3))
    for face in faces:
        p = vertices[face]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        if np.linalg.norm(n) == 0:
            continue
        n = n / np.linalg.norm(n)
        for k in range(3):
            u, w = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
            cos = u @ w / (np.linalg.norm(u) * np.linalg.norm(w))
            acc[face[k]] += np.arccos(np.clip(cos, -1.0, 1.0)) * n
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


def _sliver_fan() -> Mesh:
    """An open fan around an apex at the origin: 12 ring vertices at irregular angles, radii
    from 0.05 to 8 and heights, several of them a hair apart in angle, so the fan mixes wide
    triangles with long slivers (sharp at the apex or at the ring)."""
    rng = np.random.default_rng(7)
    angles = np.sort(np.concatenate([rng.uniform(0, 2 * np.pi, 8), [1.0, 1.0005, 4.0, 4.0002]]))
    radii = np.array([0.05, 8.0, 0.3, 6.0, 1.0, 0.07, 5.0, 2.0, 0.4, 7.5, 0.1, 3.0])
    ring = np.stack([radii * np.cos(angles), radii * np.sin(angles), rng.uniform(-0.5, 0.5, 12) * radii], 1)
    faces = [[0, 1 + i, 1 + (i + 1) % 12] for i in range(12)]
    return Mesh(np.vstack([[0.0, 0.0, 0.0], ring]), faces, name="sliver fan")


def _angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def test_angle_weighted_normal_of_two_faces_is_known():
    # Vertex 0 has a right-angled face in z = 0 (normal +z, corner angle pi/2, area 1/2) and a
    # sliver in x = 0 (normal -x, corner angle 2 atan(1/10), area 10).
    mesh = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 10, 1], [0, 10, -1]], [[0, 1, 2], [0, 3, 4]])
    theta_sliver = 2 * np.arctan(0.1)
    angle = mesh.vertex_normals(weighting="angle")
    area = mesh.vertex_normals(weighting="area")
    np.testing.assert_allclose(angle[0], np.array([-theta_sliver, 0, np.pi / 2]) / np.hypot(theta_sliver, np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(area[0], np.array([-10.0, 0, 0.5]) / np.hypot(10.0, 0.5), atol=1e-15)
    assert _angle_between_deg(angle[:1], area[:1])[0] > 75  # 7.2 deg vs 87.1 deg from +z
    # a vertex of one face only gets that face's normal under either weighting
    np.testing.assert_allclose(angle[[1, 2, 3, 4]], [[0, 0, 1], [0, 0, 1], [-1, 0, 0], [-1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(area, mesh.vertex_normals(), atol=0)  # area stays the default


@pytest.mark.parametrize("which", ["fan", "stretched sphere"])
def test_angle_weighted_normals_match_a_per_corner_loop(which, random_mesh):
    if which == "fan":
        mesh = _sliver_fan()
    else:  # a closed mesh whose faces become slivers when stretched 6:1
        mesh = random_mesh.with_vertices(random_mesh.vertices * [6.0, 1.0, 0.7])
    angle = mesh.vertex_normals(weighting="angle")
    np.testing.assert_allclose(angle, _angle_weighted_normals_by_loop(mesh.vertices, mesh.faces), atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(angle, axis=1), 1.0, atol=1e-12)
    # the test discriminates: the weightings disagree clearly on these meshes
    assert _angle_between_deg(angle, mesh.vertex_normals(weighting="area")).max() > 10


def test_angle_weighted_normals_ignore_degenerate_faces():
    # a zero-area face (repeated vertex, and a collinear one) adds nothing at its corners
    base = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], [[0, 1, 2]])
    with_degenerate = Mesh(base.vertices, [[0, 1, 2], [0, 1, 3], [1, 1, 2]])
    np.testing.assert_allclose(with_degenerate.vertex_normals(weighting="angle")[:3], [[0, 0, 1]] * 3, atol=1e-15)
    np.testing.assert_array_equal(with_degenerate.vertex_normals(weighting="angle")[3], [0, 0, 0])


def test_vertex_normal_weighting_is_checked():
    with pytest.raises(ValueError, match="weighting must be 'area' or 'angle', got 'mean'"):
        icosphere(1.0, 1).vertex_normals(weighting="mean")
