import numpy as np
import pytest

from avatarbench.geometry import Mesh, MeshError, box, icosphere
from avatarbench.metrics.volume import FALLBACK_POINTS, inside, iou, mesh_volume, repair_watertight
from tests.reference import lens_volume, sphere_volume


def _two_spheres(r=1.0, d=1.0, subdivisions=5):
    a = icosphere(r, subdivisions)
    return a, a.with_vertices(a.vertices + [d, 0.0, 0.0], name="shifted")


def _tessellated_lens_iou(r, d):
    # The tessellated sphere has a smaller volume than the true sphere; compare IoU of the
    # true spheres with a tolerance set by that relative volume deficit.
    lens = lens_volume(r, d)
    return lens / (2 * sphere_volume(r) - lens)


def test_exact_iou_of_offset_spheres_matches_lens_formula():
    a, b = _two_spheres(1.0, 1.0, 6)
    deficit = 1 - mesh_volume(a) / sphere_volume(1.0)
    res = iou(a, b, method="exact")
    assert res.method == "exact"
    assert res.iou == pytest.approx(_tessellated_lens_iou(1.0, 1.0), rel=3 * deficit)
    assert res.volume_union == pytest.approx(2 * mesh_volume(a) - res.volume_intersection, rel=1e-9)


def test_sampled_iou_of_offset_spheres_within_sampling_error():
    a, b = _two_spheres(1.0, 0.8, 5)
    expected = _tessellated_lens_iou(1.0, 0.8)
    res = iou(a, b, method="sampled", n_points=200_000, seed=0)
    assert res.method == "sampled" and res.n_points == 200_000 and res.seed == 0
    # union covers ~half of the padded box; binomial std of the ratio is below 0.002
    assert res.iou == pytest.approx(expected, abs=0.01)
    assert iou(a, b, method="sampled", n_points=200_000, seed=0).iou == res.iou
    assert iou(a, b, method="sampled", n_points=200_000, seed=1).iou != res.iou


@pytest.mark.parametrize("method", ["exact", "sampled"])
def test_iou_of_mesh_with_itself_is_one(method, random_mesh):
    assert iou(random_mesh, random_mesh, method=method).iou == pytest.approx(1.0)


def test_exact_iou_of_boxes_by_hand():
    a = box((2.0, 1.0, 1.0))
    b = box((1.0, 3.0, 1.0), center=(0.5, 0.0, 0.0))
    # overlap: x in [0, 1] (a spans [-1, 1], b spans [0, 1]), y in [-0.5, 0.5], z full
    inter = 1.0 * 1.0 * 1.0
    union = 2.0 + 3.0 - inter
    assert iou(a, b).iou == pytest.approx(inter / union, rel=1e-9)


@pytest.mark.parametrize("shift", [0.1, 0.25, 0.5, 0.9])
def test_cube_shifted_along_x(shift):
    a = box()
    b = box(center=(shift, 0.0, 0.0))
    expected = (1 - shift) / (1 + shift)
    assert iou(a, b).iou == pytest.approx(expected, rel=1e-9)
    assert iou(a, b, method="sampled", n_points=100_000).iou == pytest.approx(expected, abs=0.01)


def test_disjoint_meshes_have_zero_iou():
    assert iou(box(), box(center=(3.0, 0.0, 0.0))).iou == 0.0


def test_overlapping_bodies_of_one_mesh_are_counted_once():
    # One mesh made of two overlapping spheres (like eyeballs through a face).
    a, b = _two_spheres(1.0, 1.0, 4)
    both = Mesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + a.n_vertices]))
    assert mesh_volume(both) == pytest.approx(2 * mesh_volume(a))  # naive volume double-counts
    union_volume = 2 * mesh_volume(a) - iou(a, b).volume_intersection
    res = iou(both, a)
    assert res.method == "exact"
    assert res.iou == pytest.approx(mesh_volume(a) / union_volume, rel=1e-6)


def _self_intersecting_sphere():
    """A connected sphere whose cap (x > 0.3) is pushed 0.8 into the body, crossing it."""
    s = icosphere(1.0, 4)
    v = s.vertices.copy()
    cap = v[:, 0] > 0.3
    v[cap, 0] -= 0.8
    return s.with_vertices(v, name="folded")


def test_self_intersection_falls_back_to_sampling_or_raises():
    folded, clean = _self_intersecting_sphere(), icosphere(1.0, 4)
    res = iou(folded, clean, method="exact")
    assert res.method == "sampled-fallback"
    assert res.n_points == FALLBACK_POINTS
    assert "not additive" in res.reason
    with pytest.raises(MeshError, match="not additive"):
        iou(folded, clean, method="exact", on_failure="raise")


def test_open_mesh_is_not_silently_scored_exactly():
    s = icosphere(1.0, 3)
    open_mesh = Mesh(s.vertices, s.faces[10:], name="holey")
    with pytest.raises(MeshError, match="holey: not a closed oriented 2-manifold"):
        iou(open_mesh, s, method="exact", on_failure="raise")
    res = iou(open_mesh, s, method="exact")
    assert res.method == "sampled-fallback"
    # winding numbers still classify points inside a sphere with a small hole
    assert res.iou > 0.98


def test_inverted_mesh_is_rejected_for_exact_iou():
    s = icosphere(1.0, 2)
    inverted = Mesh(s.vertices, s.faces[:, ::-1], name="inverted")
    with pytest.raises(MeshError, match="inverted: .*"):
        iou(inverted, s, on_failure="raise")


def test_inside_by_winding_number():
    s = icosphere(1.0, 4)
    pts = np.array([[0, 0, 0], [0.9, 0, 0], [1.1, 0, 0], [0, 0, -2.0]])
    np.testing.assert_array_equal(inside(s, pts), [True, True, False, False])


def test_repair_closes_a_holey_sphere():
    s = icosphere(1.0, 2)
    holey = Mesh(s.vertices, s.faces[4:], name="scan")
    assert not holey.validate().is_watertight
    fixed = repair_watertight(holey)
    report = fixed.validate()
    assert report.is_watertight
    assert mesh_volume(fixed) == pytest.approx(mesh_volume(s), rel=0.05)
    assert iou(fixed, s, on_failure="raise").iou > 0.95


def test_folded_sphere_has_positive_volume_so_only_additivity_catches_it():
    folded = _self_intersecting_sphere()
    assert mesh_volume(folded) > 0  # orientation checks alone would accept it


def test_self_intersection_detectors_agree_on_a_folded_sphere():
    from avatarbench.metrics.volume import self_intersecting_vertices, self_overlap_share

    clean, folded = icosphere(1.0, 4), _self_intersecting_sphere()
    assert not self_intersecting_vertices(clean).any()
    assert self_overlap_share(clean) < 1e-6
    crossing = self_intersecting_vertices(folded)
    cap = icosphere(1.0, 4).vertices[:, 0] > 0.3  # the vertices that were pushed through
    assert crossing[cap].sum() > 20
    assert crossing.mean() < 0.5  # most of the sphere is untouched
    assert self_overlap_share(folded) > 1e-3


# -- IoU sampling domains: Occupancy Networks' ground-truth cube and the union box -------------
def _binomial_tolerance(expected_iou: float, n_points: int, union_share: float) -> float:
    """4 standard deviations of a sampled IoU: ``sqrt(iou (1 - iou) / n_union)``, with
    ``n_union = n_points * union_share`` points in the union."""
    return 4 * np.sqrt(expected_iou * (1 - expected_iou) / (n_points * union_share))


def test_gt_cube_iou_of_offset_unit_spheres_is_restricted_to_the_cube():
    # GT: unit sphere at the origin; prediction: unit sphere at x = 1. The GT's cube (side
    # 1.1 x its longest side, centred on its box) holds all of the GT and the lens, but cuts
    # the prediction at the plane x = c_x + h, a = c_x + h - 1 past the prediction's centre.
    gt, pred = _two_spheres(1.0, 1.0, 5)
    lo, hi = gt.vertices.min(axis=0), gt.vertices.max(axis=0)
    c, h = 0.5 * (lo + hi), 0.55 * np.max(hi - lo)
    assert np.all(np.abs(c) + 1.0 <= h) and 0.0 < c[0] + h - 1.0 < 1.0  # as just described
    a = c[0] + h - 1.0
    lens = lens_volume(1.0, 1.0)
    pred_in_cube = 2 * np.pi / 3 + np.pi * (a - a**3 / 3)  # half ball + slab 0 <= x - 1 <= a
    union_in_cube = sphere_volume(1.0) + pred_in_cube - lens
    expected = lens / union_in_cube
    n = 200_000
    deficit = 1 - mesh_volume(gt) / sphere_volume(1.0)  # tessellated spheres lie inside the true ones
    tol = _binomial_tolerance(expected, n, union_in_cube / (2 * h) ** 3) + 3 * deficit
    res = iou(pred, gt, method="sampled", domain="gt-cube", n_points=n, seed=0)
    assert res.method == "sampled" and res.n_points == n
    assert res.iou == pytest.approx(expected, abs=tol)
    # not the IoU of the whole spheres, which the union box estimates
    assert abs(expected - _tessellated_lens_iou(1.0, 1.0)) > 5 * tol


def test_union_box_iou_of_offset_unit_spheres_matches_the_lens_formula():
    gt, pred = _two_spheres(1.0, 1.0, 5)
    expected = _tessellated_lens_iou(1.0, 1.0)
    n = 200_000
    # the union box [-1, 2] x [-1, 1]^2 grown by 10%
    union_share = (2 * sphere_volume(1.0) - lens_volume(1.0, 1.0)) / (3.3 * 2.2 * 2.2)
    deficit = 1 - mesh_volume(gt) / sphere_volume(1.0)
    res = iou(pred, gt, method="sampled", domain="union-box", n_points=n, seed=0)
    assert res.iou == pytest.approx(expected, abs=_binomial_tolerance(expected, n, union_share) + 3 * deficit)
    assert res.iou == iou(pred, gt, method="sampled", n_points=n, seed=0).iou  # the default domain


def test_gt_cube_ignores_predicted_parts_outside_it():
    # A far-away extra body grows the union box (fewer points near the spheres, so a different
    # estimate) but leaves the GT's cube, and every sample in it, unchanged.
    gt, pred = _two_spheres(1.0, 1.0, 3)
    far = icosphere(0.5, 2)
    with_far_part = Mesh(np.vstack([pred.vertices, far.vertices + [10.0, 0, 0]]),
                         np.vstack([pred.faces, far.faces + pred.n_vertices]), name="with far part")
    def run(p, domain):
        return iou(p, gt, method="sampled", domain=domain, n_points=20_000, seed=3).iou

    assert run(with_far_part, "gt-cube") == run(pred, "gt-cube")
    assert run(with_far_part, "union-box") != run(pred, "union-box")


def test_iou_domain_arguments_are_checked():
    a, b = _two_spheres(1.0, 1.0, 2)
    with pytest.raises(ValueError, match="domain must be 'union-box' or 'gt-cube', got 'cube'"):
        iou(a, b, method="sampled", domain="cube")
    with pytest.raises(ValueError, match="exact IoU is over all of space"):
        iou(a, b, method="exact", domain="gt-cube")
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="padding must be a finite number >= 0"):
            iou(a, b, method="sampled", padding=bad)
