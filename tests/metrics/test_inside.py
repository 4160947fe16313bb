"""`inside`: the winding number, the nearest crossing by embree rays, and what "auto" picks.

Analytic shapes give the answers away from a thin shell around the surface (the tessellated
surface lies slightly inside the smooth one); no test is timed (see `avatarbench bench metrics`).
"""
import numpy as np
import pytest
import trimesh

from avatarbench.geometry import Mesh, MeshError, box, icosphere, sample_surface
from avatarbench.metrics.volume import (
    _RAY_CACHE,
    _RAY_CACHE_SIZE,
    _RAY_DIRECTIONS,
    _auto_method,
    _RayInside,
    inside,
    self_intersecting_vertices,
)

METHODS = ("auto", "ray", "winding")


def _uniform(lo, hi, n, seed=0):
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 3))


def _inner_radius(sphere: Mesh) -> float:
    """Distance from the centre (origin) to the nearest face plane of an icosphere."""
    t = sphere.triangles()
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return float(np.min(np.einsum("ij,ij->i", n, t[:, 0]) / np.linalg.norm(n, axis=1)))


def _torus(major=1.0, minor=0.3) -> Mesh:
    t = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=96,
                               minor_sections=48)
    return Mesh(t.vertices, t.faces, name="torus")


def _torus_sdf(p, major=1.0, minor=0.3):
    return np.hypot(np.hypot(p[:, 0], p[:, 1]) - major, p[:, 2]) - minor


def _merge(*meshes: Mesh, name="merged") -> Mesh:
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
    return Mesh(np.vstack([m.vertices for m in meshes]),
                np.vstack([m.faces + o for m, o in zip(meshes, offsets)]), name=name)


def _folded_sphere() -> Mesh:
    """A connected sphere whose cap (x > 0.3) is pushed 0.8 into the body, crossing it."""
    s = icosphere(1.0, 4)
    v = s.vertices.copy()
    v[v[:, 0] > 0.3, 0] -= 0.8
    return s.with_vertices(v, name="folded")


@pytest.mark.parametrize("method", METHODS)
def test_sphere_is_the_ball_away_from_its_shell(method):
    r = 0.7
    s = icosphere(r, 5)
    r_in = _inner_radius(s)
    assert 0.999 * r < r_in < r
    p = _uniform(-1.0, 1.0, 50_000)  # some outside the bounding box too
    d = np.linalg.norm(p, axis=1)
    away = (d < r_in) | (d > r)
    got = inside(s, p, method=method)
    np.testing.assert_array_equal(got[away], d[away] < r_in)
    assert _auto_method(s) == "ray"


@pytest.mark.parametrize("method", METHODS)
def test_box_is_the_box(method):
    half, centre = np.array([1.0, 0.5, 0.25]), np.array([0.3, -0.2, 0.1])
    b = box(tuple(2 * half), center=tuple(centre))
    p = _uniform(centre - 1.5 * half, centre + 1.5 * half, 50_000, seed=1)
    q = np.abs(p - centre)
    away = (np.abs(q - half) > 1e-9).all(axis=1)  # a box's faces are exact: no shell
    np.testing.assert_array_equal(inside(b, p, method=method)[away], (q < half).all(axis=1)[away])


@pytest.mark.parametrize("method", ["auto", "ray"])
def test_rays_through_a_vertex_or_along_an_edge_are_settled(method):
    # points on the line of the first ray direction through a corner and an edge's midpoint of a
    # box: one of the first pair of rays hits the vertex or edge exactly, so another decides
    b = box((2.0, 1.0, 0.5))
    d = _RAY_DIRECTIONS[0]
    targets = np.array([[1.0, 0.5, 0.25], [0.0, 0.5, 0.25], [1.0, 0.0, -0.25], [-1.0, -0.5, 0.0]])
    t = np.array([-0.6, -0.2, -0.01, 0.01, 0.2, 0.6])
    p = (targets[:, None, :] + t[None, :, None] * d).reshape(-1, 3)
    expected = (np.abs(p) < [1.0, 0.5, 0.25]).all(axis=1)
    assert expected.any() and not expected.all()
    np.testing.assert_array_equal(inside(b, p, method=method), expected)


@pytest.mark.parametrize("method", METHODS)
def test_torus_is_the_torus_and_its_hole_is_outside(method):
    # genus 1: a ray from inside the tube or from the hole crosses the surface up to 4 times
    t = _torus()
    assert _auto_method(t) == "ray"
    p = _uniform([-1.4, -1.4, -0.35], [1.4, 1.4, 0.35], 50_000, seed=2)
    sdf = _torus_sdf(p)
    away = np.abs(sdf) > 2e-3  # the tessellation lies within ~1e-3 m of the smooth torus
    got = inside(t, p, method=method)
    np.testing.assert_array_equal(got[away], sdf[away] < 0)
    ring = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    tube = np.stack([np.cos(ring), np.sin(ring), np.zeros_like(ring)], axis=1)
    assert inside(t, tube, method=method).all()
    hole = np.stack([0.5 * np.cos(ring), 0.5 * np.sin(ring), 0.1 * np.sin(3 * ring)], axis=1)
    assert not inside(t, np.vstack([hole, [[0.0, 0.0, 0.0]]]), method=method).any()


@pytest.mark.parametrize("make", [lambda: icosphere(0.5, 4), lambda: box((1.0, 2.0, 0.3)), _torus],
                         ids=["sphere", "box", "torus"])
def test_rays_agree_with_the_winding_number_on_uniform_points(make):
    m = make()
    p = _uniform(*m.bounds(), 100_000, seed=3)
    rays, winding = inside(m, p, method="ray"), inside(m, p, method="winding")
    assert np.count_nonzero(rays != winding) == 0
    np.testing.assert_array_equal(inside(m, p), rays)


def test_rays_are_exact_just_off_the_surface():
    # offsets of 1e-6 m along the face normal of a convex mesh: the side is known exactly,
    # while the points' float32 copies may lie on the other side
    s = icosphere(0.5, 5)
    pts, face = sample_surface(s, 20_000, seed=4)
    n = s.face_normals()[face]
    for delta in (1e-4, 1e-6):
        np.testing.assert_array_equal(inside(s, pts - delta * n, method="ray"), True)
        np.testing.assert_array_equal(inside(s, pts + delta * n, method="ray"), False)
        np.testing.assert_array_equal(inside(s, pts - delta * n), True)


def test_auto_uses_the_winding_number_on_a_mesh_with_a_hole():
    s = icosphere(1.0, 3)
    holey = Mesh(s.vertices, s.faces[10:], name="holey")
    assert _auto_method(holey) == "winding"
    p = _uniform(-1.2, 1.2, 20_000, seed=5)
    np.testing.assert_array_equal(inside(holey, p), inside(holey, p, method="winding"))
    assert inside(holey, [[0.0, 0.0, 0.0]])[0]  # the winding number bridges the hole
    with pytest.raises(MeshError, match="holey: method='ray' needs a closed.*boundary edges"):
        inside(holey, p, method="ray")


def test_auto_uses_the_winding_number_on_two_overlapping_spheres():
    # one mesh, two closed bodies overlapping in a lens: the lens has winding number 2 and is
    # inside; ray parity would call it outside (two crossings), and the nearest crossing errs
    # next to the lens (a point in one sphere whose ray enters the other first)
    a = icosphere(1.0, 4)
    both = _merge(a, a.with_vertices(a.vertices + [1.0, 0.0, 0.0]), name="two spheres")
    assert _auto_method(both) == "winding"
    p = _uniform([-1.1, -1.1, -1.1], [2.1, 1.1, 1.1], 50_000, seed=6)
    winding = inside(both, p, method="winding")
    np.testing.assert_array_equal(inside(both, p), winding)
    lens = np.array([[0.5, 0.0, 0.0], [0.5, 0.3, -0.2], [0.2, 0.1, 0.1]])
    assert inside(both, lens).all()
    assert np.count_nonzero(inside(both, p, method="ray") != winding) > 0


def test_auto_uses_rays_on_separate_bodies_and_winding_on_nested_ones():
    a = icosphere(0.5, 4)
    apart = _merge(a, a.with_vertices(a.vertices + [1.5, 0.0, 0.0]))
    assert _auto_method(apart) == "ray"
    p = _uniform([-0.6, -0.6, -0.6], [2.1, 0.6, 0.6], 50_000, seed=7)
    d = np.minimum(np.linalg.norm(p, axis=1), np.linalg.norm(p - [1.5, 0.0, 0.0], axis=1))
    r_in = _inner_radius(a)
    away = (d < r_in) | (d > 0.5)
    np.testing.assert_array_equal(inside(apart, p)[away], d[away] < r_in)
    # a hollow ball: the inner sphere faces inwards, so the cavity is outside; nested bounding
    # boxes make "auto" use the winding number, while explicit rays are right too
    inner = icosphere(0.25, 4)
    hollow = _merge(a, Mesh(inner.vertices, inner.faces[:, ::-1]), name="hollow")
    assert _auto_method(hollow) == "winding"
    q = _uniform(-0.6, 0.6, 50_000, seed=8)
    r = np.linalg.norm(q, axis=1)
    away = ((r < 0.99 * 0.25) | (r > 0.25)) & ((r < r_in) | (r > 0.5))
    expected = (r > 0.25) & (r < r_in)
    for method in METHODS:
        np.testing.assert_array_equal(inside(hollow, q, method=method)[away], expected[away])


def test_inverted_or_inconsistently_oriented_meshes_are_not_ray_cast():
    s = icosphere(1.0, 3)
    inverted = Mesh(s.vertices, s.faces[:, ::-1], name="inverted")
    assert _auto_method(inverted) == "winding"
    flipped = Mesh(s.vertices, np.vstack([s.faces[:1, ::-1], s.faces[1:]]), name="one face flipped")
    with pytest.raises(MeshError, match="one face flipped: .*oriented oppositely"):
        inside(flipped, np.zeros((1, 3)), method="ray")
    p = _uniform(-1.2, 1.2, 5_000, seed=9)
    assert not inside(inverted, p).any()  # winding number -1 inside
    with pytest.raises(MeshError, match="inverted: .*enclosed volume"):
        inside(inverted, p, method="ray")


def test_auto_detects_a_sphere_folded_through_itself_and_keeps_the_winding_number():
    folded = _folded_sphere()
    assert _auto_method(folded) == "ray"  # connected, closed, positive volume: not caught up front
    p = _uniform(-1.1, 1.1, 100_000, seed=10)
    winding = inside(folded, p, method="winding")
    np.testing.assert_array_equal(inside(folded, p), winding)  # some point's rays disagreed
    assert _auto_method(folded) == "winding"  # and later queries use the winding number
    np.testing.assert_array_equal(inside(folded, p[:100]), winding[:100])


def test_self_intersection_probes_stay_on_the_winding_number():
    clean = icosphere(1.0, 4)
    assert not self_intersecting_vertices(clean).any()
    assert _RayInside.cached(clean) is None  # no embree scene was built for the probes
    inside(clean, np.zeros((1, 3)))
    assert _RayInside.cached(clean) is not None


def test_ray_scenes_are_cached_for_a_few_live_meshes_only():
    meshes = [icosphere(0.5, 1) for _ in range(_RAY_CACHE_SIZE + 3)]
    for m in meshes:
        assert inside(m, [[0.0, 0.0, 0.0]])[0]
    assert all(_RayInside.cached(m) is None for m in meshes[:3])  # the least recently used
    assert all(_RayInside.cached(m) is not None for m in meshes[3:])
    kept = _RayInside.cached(meshes[-1])
    assert inside(meshes[-1], [[0.0, 0.0, 0.0]])[0] and _RayInside.cached(meshes[-1]) is kept
    before = len(_RAY_CACHE)
    del meshes[3]  # the only reference
    assert len(_RAY_CACHE) == before - 1  # a freed mesh's scene goes with it


def test_inside_arguments():
    s = icosphere(1.0, 2)
    with pytest.raises(ValueError, match="must be one of 'auto', 'winding', 'ray'; got 'parity'"):
        inside(s, np.zeros((1, 3)), method="parity")
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        inside(s, np.zeros(3))
    with pytest.raises(ValueError, match="threshold"):
        inside(s, np.zeros((1, 3)), method="ray", threshold=1.5)
    p = _uniform(-1.2, 1.2, 2_000, seed=11)
    # a threshold rays cannot answer: "auto" asks the winding number (w <= 1 on a sphere)
    assert not inside(s, p, threshold=1.5).any()
    for method in METHODS:
        assert inside(s, np.zeros((0, 3)), method=method).shape == (0,)
        got = inside(s, [[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [2.0, 0.0, 0.0]], method=method)
        np.testing.assert_array_equal(got, [True, False, False])
