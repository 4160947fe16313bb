import numpy as np
import pytest

from avatarbench.geometry import Mesh, MeshError, box, icosphere
from avatarbench.metrics.masks import METAAVATAR_PARTS
from avatarbench.metrics.protocols import PROTOCOLS, evaluate, get_protocol


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_mesh_against_itself_is_perfect(name):
    s = icosphere(0.3, 3)
    body = {"gt_body": s, "joint_regressor": np.full((24, s.n_vertices), 1.0 / s.n_vertices)}
    row = evaluate(s, s, name, **(body if PROTOCOLS[name].needs_body else {}))
    assert row["protocol"] == name and row["status"] == "ok" and row["error"] is None
    for m in PROTOCOLS[name].metrics:
        if m.key in ("iou", "normal_consistency"):
            assert row[m.key] == pytest.approx(1.0, abs=0.01), m.key
        elif m.key == "chamfer_l1_cm":
            # Two independent uniform sample sets of density rho = N / area on one surface are
            # a mean nearest-neighbour distance 1 / (2 sqrt(rho)) apart (planar Poisson process).
            rho = 100_000 / s.face_areas().sum()
            assert row[m.key] == pytest.approx(100 / (2 * np.sqrt(rho)), rel=0.03)
        else:  # vertex-based distances are exactly zero
            assert row[m.key] == 0.0, m.key


def test_units_in_names_are_right():
    inner, outer = icosphere(0.30, 3), icosphere(0.31, 3)  # 1 cm apart, radially twinned vertices
    lvd = evaluate(outer, inner, "lvd-v1")
    assert lvd["v2v_recon_to_scan_mm"] == pytest.approx(10.0)
    assert lvd["v2v_scan_to_recon_mm"] == pytest.approx(10.0)
    assert 10.0 <= lvd["v2s_recon_to_scan_mm"] < 12.0
    meta = evaluate(outer, inner, "metaavatar-cape-v1")
    assert meta["chamfer_cm"] == pytest.approx(1.0)
    assert 0.9 < meta["p2s_cm"] <= 1.0  # GT (inner) vertices to the outer faces
    assert meta["normal_consistency"] == pytest.approx(1.0)
    assert meta["iou"] == pytest.approx((0.30 / 0.31) ** 3, rel=0.01)
    occ = evaluate(outer, inner, "occnet-v1")
    assert 0.8 < occ["chamfer_l1_cm"] < 1.5


def test_metaavatar_mask_scores_only_body_parts():
    gt = icosphere(0.3, 3)
    labels = np.zeros(gt.n_vertices, dtype=int)  # pelvis
    head = gt.vertices[:, 1] > 0.2
    labels[head] = 15  # head: excluded by MetaAvatar's mask
    v = gt.vertices.copy()
    v[head] += v[head] * 0.2  # the prediction is wrong only on the head
    pred = gt.with_vertices(v)
    masked = evaluate(pred, gt, "metaavatar-cape-v1", gt_part_weights=labels)
    unmasked = evaluate(pred, gt, "metaavatar-cape-v1")
    assert masked["part_mask"] == "metaavatar-14" and unmasked["part_mask"] == "none"
    assert masked["chamfer_cm"] == 0.0 and unmasked["chamfer_cm"] > 0.0
    assert 15 not in METAAVATAR_PARTS
    with pytest.raises(ValueError, match="rows but"):
        evaluate(pred, gt, "metaavatar-cape-v1", gt_part_weights=labels[:10])


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_empty_and_broken_predictions_get_penalties_not_crashes(name):
    gt = icosphere(0.3, 2)
    proto = get_protocol(name)
    diagonal = np.linalg.norm(np.ptp(gt.vertices, axis=0))
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3)))
    nan = gt.with_vertices(np.where(np.arange(gt.n_vertices)[:, None] == 3, np.nan, gt.vertices))
    body = {"gt_body": gt, "joint_regressor": np.full((24, gt.n_vertices), 1.0 / gt.n_vertices)}
    for pred, status in [(None, "empty"), (empty, "empty"), (nan, "failed")]:
        row = evaluate(pred, gt, name, **(body if proto.needs_body else {}))
        assert row["status"] == status
        assert row["error"]
        for m in proto.metrics:
            if m.penalty == "gt_diagonal":
                scale = {"cm": 100, "mm": 1000}[m.unit]
                assert row[m.key] == pytest.approx(diagonal * scale)
            else:
                assert row[m.key] == m.penalty
    assert "NaN" in evaluate(nan, gt, name, **(body if proto.needs_body else {}))["error"]


def test_penalties_are_worse_than_any_real_score():
    gt = icosphere(0.3, 2)
    bad = gt.with_vertices(gt.vertices * 0.2 + [0.25, 0, 0])  # small, off-centre, overlapping
    body = {"gt_body": gt, "joint_regressor": np.full((24, gt.n_vertices), 1.0 / gt.n_vertices)}
    for name, proto in PROTOCOLS.items():
        kw = body if proto.needs_body else {}
        real, penalty = evaluate(bad, gt, name, **kw), evaluate(None, gt, name, **kw)
        for m in proto.metrics:
            if m.higher_is_better:
                assert penalty[m.key] <= real[m.key], (name, m.key)
            else:
                assert penalty[m.key] >= real[m.key], (name, m.key)


def test_broken_ground_truth_raises_and_unknown_protocol_is_named():
    s = icosphere(0.3, 1)
    with pytest.raises(MeshError, match="NaN"):
        evaluate(s, s.with_vertices(np.full((s.n_vertices, 3), np.nan), name="gt"), "lvd-v1")
    with pytest.raises(KeyError, match="unknown protocol 'cape'; known: lvd-image-v1, lvd-registration-v1, lvd-v1, metaavatar-cape-bidirectional-v1, metaavatar-cape-v1, occnet-v1"):
        evaluate(s, s, "cape")


def test_seed_is_recorded_and_changes_sampled_metrics():
    a, b = icosphere(0.3, 3), icosphere(0.3, 3).with_vertices(icosphere(0.3, 3).vertices + [0.05, 0, 0])
    r0, r0b, r1 = evaluate(a, b, "occnet-v1"), evaluate(a, b, "occnet-v1", seed=0), evaluate(a, b, "occnet-v1", seed=1)
    assert r0["seed"] == 0 and r1["seed"] == 1
    assert r0 == r0b
    assert r0["iou"] != r1["iou"]


def test_registration_protocol_scores_body_correspondences_and_the_scan():
    body = icosphere(0.30, 3)
    scan = icosphere(0.31, 3)  # a 1 cm "garment" over the body, radially twinned vertices
    rng = np.random.default_rng(0)
    regressor = rng.uniform(0, 1, (24, body.n_vertices)) * (rng.uniform(size=(1, body.n_vertices)) < 0.05)
    regressor /= regressor.sum(1, keepdims=True)  # affine rows: a translation moves joints as much
    shifted = body.with_vertices(body.vertices + [0.0, 0.02, 0.0])  # 2 cm up
    row = evaluate(shifted, scan, "lvd-registration-v1", gt_body=body, joint_regressor=regressor)
    assert row["vertex_error_cm"] == pytest.approx(2.0) and row["joint_error_cm"] == pytest.approx(2.0)
    exact = evaluate(body, scan, "lvd-registration-v1", gt_body=body, joint_regressor=regressor)
    assert exact["vertex_error_cm"] == 0.0 and exact["joint_error_cm"] == 0.0
    assert exact["v2v_recon_to_scan_mm"] == pytest.approx(10.0) and exact["v2v_scan_to_recon_mm"] == pytest.approx(10.0)
    with pytest.raises(ValueError, match="needs gt_body"):
        evaluate(body, scan, "lvd-registration-v1")
    other = icosphere(0.3, 2)  # another topology: no correspondences to score
    failed = evaluate(other, scan, "lvd-registration-v1", gt_body=body, joint_regressor=regressor)
    assert failed["status"] == "failed" and "vertices" in failed["error"]
    assert failed["vertex_error_cm"] == pytest.approx(np.linalg.norm(np.ptp(scan.vertices, axis=0)) * 100)
    empty = evaluate(None, scan, "lvd-registration-v1", gt_body=body, joint_regressor=regressor)
    assert empty["status"] == "empty"


def test_image_protocol_scores_vertex_and_surface_distances_to_the_body():
    body = icosphere(0.30, 3)
    regressor = np.full((24, body.n_vertices), 1.0 / body.n_vertices)
    scan = icosphere(0.31, 3)  # the clothed surface plays no part in single-view body scores
    # every vertex 1 cm out along its radius: V2V 10 mm; to the body's (chordal) surface at most that
    grown = body.with_vertices(body.vertices * (0.31 / 0.30))
    row = evaluate(grown, scan, "lvd-image-v1", gt_body=body, joint_regressor=regressor)
    assert row["v2v_mm"] == pytest.approx(10.0)
    assert 9.0 < row["v2s_mm"] <= 10.0 + 1e-9
    # sliding vertices along the surface costs V2V but not V2S
    rot = np.array([[np.cos(0.05), -np.sin(0.05), 0], [np.sin(0.05), np.cos(0.05), 0], [0, 0, 1]])
    turned = body.with_vertices(body.vertices @ rot.T)
    row = evaluate(turned, scan, "lvd-image-v1", gt_body=body, joint_regressor=regressor)
    assert row["v2v_mm"] > 5 * row["v2s_mm"] and row["v2s_mm"] < 1.0
    failed = evaluate(icosphere(0.3, 2), scan, "lvd-image-v1", gt_body=body, joint_regressor=regressor)
    assert failed["status"] == "failed" and "correspondence" in failed["error"]


def test_part_joint_regressor_reproduces_rest_joints_and_follows_rigid_parts():
    from avatarbench.datasets.body import part_joint_regressor

    rng = np.random.default_rng(1)
    labels = np.repeat(np.arange(24), 20)
    weights = np.eye(24)[labels]
    verts = rng.normal(size=(480, 3))
    joints = np.stack([verts[labels == j].mean(0) + rng.normal(0, 0.01, 3) for j in range(24)])
    r = part_joint_regressor(verts, joints, weights)
    assert np.allclose(r @ verts, joints) and np.allclose(r.sum(1), 1.0)
    assert np.all(r[labels[None, :] != np.arange(24)[:, None]] == 0)  # a joint reads only its part
    # a rigid motion of every part (here one for the whole body) moves the joints with it
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    assert np.allclose(r @ (verts @ q.T + 1.0), joints @ q.T + 1.0)


# -- fidelity to the reference implementations (issue #16, items 11-14) ------------------------
def _convex_volume(mesh: Mesh) -> float:
    """Volume of a closed outward mesh as a sum of tetrahedra from the origin."""
    t = mesh.vertices[mesh.faces]
    return float(np.linalg.det(t).sum() / 6.0)


def _distance_inside_convex(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Exact distance from points inside a convex closed mesh to its surface: the nearest of
    its face planes (the largest ball about the point inside every half-space touches one)."""
    t = mesh.vertices[mesh.faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    offset = np.einsum("ij,ij->i", n, t[:, 0])
    gap = offset[None, :] - points @ n.T
    assert (gap > 0).all()  # every point is inside
    return gap.min(axis=1)


def test_protocol_revisions_mark_the_changed_definitions():
    revisions = {name: p.revision for name, p in PROTOCOLS.items()}
    assert revisions == {"occnet-v1": 2, "metaavatar-cape-v1": 2, "metaavatar-cape-bidirectional-v1": 1,
                         "lvd-v1": 1, "lvd-registration-v1": 1, "lvd-image-v1": 1}
    from dataclasses import replace
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="revision must be an int >= 1"):
            replace(PROTOCOLS["lvd-v1"], revision=bad)


def test_metaavatar_directions_on_concentric_spheres():
    # GT: a sphere of radius r1; prediction: one of radius r2 > r1 with a coarser tessellation
    # whose vertex directions are a subset of the GT's (icospheres nest when subdivided).
    r1, r2 = 0.30, 0.32
    gt, pred = icosphere(r1, 3), icosphere(r2, 2)
    u, v = gt.vertices / r1, pred.vertices / r2
    cos = u @ v.T
    assert np.allclose(cos.max(axis=0), 1.0)  # each predicted vertex has a GT twin direction
    # GT vertex -> nearest predicted vertex: |r1 u - r2 v| = sqrt(r1^2 + r2^2 - 2 r1 r2 u.v)
    g2p_vertex = np.sqrt(r1**2 + r2**2 - 2 * r1 * r2 * cos.max(axis=1)).mean()
    g2p_surface = _distance_inside_convex(gt.vertices, pred).mean()
    # predicted vertex -> GT: its twin is r2 - r1 away, and no GT point is nearer (all lie in
    # the ball of radius r1); the same for the GT surface
    p2g = r2 - r1
    one = evaluate(pred, gt, "metaavatar-cape-v1")
    both = evaluate(pred, gt, "metaavatar-cape-bidirectional-v1")
    assert one["chamfer_cm"] == pytest.approx(100 * g2p_vertex, rel=1e-9)
    assert one["p2s_cm"] == pytest.approx(100 * g2p_surface, rel=1e-9)
    assert both["chamfer_cm"] == pytest.approx(100 * 0.5 * (g2p_vertex + p2g), rel=1e-9)
    assert both["p2s_cm"] == pytest.approx(100 * 0.5 * (g2p_surface + p2g), rel=1e-9)
    assert one["chamfer_cm"] > both["chamfer_cm"] + 0.1 and both["p2s_cm"] > one["p2s_cm"] + 0.1
    # normal consistency and IoU are one-directional in both modes
    assert both["normal_consistency"] == one["normal_consistency"] and both["iou"] == one["iou"]
    assert both["protocol"] == "metaavatar-cape-bidirectional-v1" and both["status"] == "ok"


def test_metaavatar_bidirectional_scores_predicted_vertices_nearest_the_mask():
    gt = icosphere(0.3, 3)
    labels = np.zeros(gt.n_vertices, dtype=int)
    head = gt.vertices[:, 1] > 0.2
    labels[head] = 15  # excluded by MetaAvatar's mask
    v = gt.vertices.copy()
    v[head] *= 1.2  # wrong on the head only: 6 cm out, still nearest their own GT vertex
    pred = gt.with_vertices(v)
    masked = evaluate(pred, gt, "metaavatar-cape-bidirectional-v1", gt_part_weights=labels)
    assert masked["part_mask"] == "metaavatar-14"
    assert masked["chamfer_cm"] == 0.0 and masked["p2s_cm"] == 0.0
    unmasked = evaluate(pred, gt, "metaavatar-cape-bidirectional-v1")
    # prediction -> GT: each moved vertex is 6 cm from its twin, nearer than any other GT vertex
    # (the nearest other one is an edge, about 0.16 rad, away: sqrt(0.36^2 + 0.3^2 - 2 0.36 0.3
    # cos 0.16) > 7.5 cm); GT -> prediction by brute force (an unmoved neighbour may be nearer)
    g2p = np.linalg.norm(gt.vertices[:, None] - pred.vertices[None], axis=-1).min(axis=1).mean()
    assert unmasked["chamfer_cm"] == pytest.approx(100 * 0.5 * (g2p + 0.06 * head.mean()), rel=1e-9)


def test_metaavatar_bidirectional_without_predicted_vertices_near_the_mask_fails():
    gt = icosphere(0.3, 3)
    labels = np.where(gt.vertices[:, 1] > 0.0, 0, 15)  # only the upper half is scored
    pred = icosphere(0.05, 2).with_vertices(icosphere(0.05, 2).vertices + [0, -0.3, 0])  # near the lower half
    row = evaluate(pred, gt, "metaavatar-cape-bidirectional-v1", gt_part_weights=labels)
    assert row["status"] == "failed" and "no predicted vertex is nearest" in row["error"]
    assert evaluate(pred, gt, "metaavatar-cape-v1", gt_part_weights=labels)["status"] == "ok"


def test_metaavatar_normal_consistency_uses_angle_weighted_normals(random_mesh):
    from tests.metrics.test_normals import _angle_weighted_normals_by_loop

    # stretched 10:1, the faces become slivers, where angle and area weighting disagree; the
    # prediction tessellates the same ellipsoid differently, as a method's output would
    stretch = np.array([0.6, 0.06, 0.3])
    gt = random_mesh.with_vertices(random_mesh.vertices * stretch, name="gt")
    sphere = icosphere(1.0, 2)
    jitter = np.random.default_rng(8).uniform(0.9, 1.1, (sphere.n_vertices, 1))
    pred = sphere.with_vertices(sphere.vertices * jitter * stretch, name="pred")
    nearest = np.argmin(((gt.vertices[:, None] - pred.vertices[None]) ** 2).sum(-1), axis=1)

    def nc(n_pred, n_gt):
        return 1.0 - np.linalg.norm(n_pred[nearest] - n_gt, axis=1).mean()

    by_angle = nc(_angle_weighted_normals_by_loop(pred.vertices, pred.faces),
                  _angle_weighted_normals_by_loop(gt.vertices, gt.faces))
    by_area = nc(pred.vertex_normals(weighting="area"), gt.vertex_normals(weighting="area"))
    assert abs(by_angle - by_area) > 0.01  # the weighting matters on this pair
    for name in ("metaavatar-cape-v1", "metaavatar-cape-bidirectional-v1"):
        assert evaluate(pred, gt, name)["normal_consistency"] == pytest.approx(by_angle, abs=1e-12)


def test_occnet_iou_samples_the_ground_truths_cube():
    # A prediction enclosing the whole cube: inside the cube every point is in the union, so
    # the cube-restricted IoU is vol(GT) / side^3, not the true IoU vol(GT) / vol(pred).
    gt, pred = icosphere(0.3, 4), box((0.7, 0.7, 0.7))
    side = 1.1 * np.ptp(gt.vertices, axis=0).max()
    assert side < 0.7  # the cube lies inside the prediction
    expected = _convex_volume(gt) / side**3
    row = evaluate(pred, gt, "occnet-v1")
    sigma = np.sqrt(expected * (1 - expected) / 100_000)
    assert row["iou"] == pytest.approx(expected, abs=4 * sigma)
    assert row["iou_method"] == "sampled"
    assert expected > 1.15 * _convex_volume(gt) / _convex_volume(pred)  # the true IoU


def test_protocol_metrics_are_the_declared_ones():
    from avatarbench.metrics.declarations import METRICS, metric_info

    for proto in PROTOCOLS.values():
        for m in proto.metrics:
            assert m.info is metric_info(m.key), (proto.name, m.key)  # one declaration, not a copy
            assert (m.unit, m.higher_is_better) == (METRICS[m.key].unit, METRICS[m.key].higher_is_better)


def test_declarations_give_each_key_once_with_the_unit_its_name_ends_in():
    from avatarbench.metrics import declarations
    from avatarbench.metrics.declarations import AGGREGATIONS, METRICS, MetricInfo

    assert len(METRICS) == len(declarations._DECLARED)  # no key declared twice
    suffix_units = {"cm": "cm", "mm": "mm", "s": "s", "seconds": "s"}
    for key, info in METRICS.items():
        assert info.key == key and info.aggregation in AGGREGATIONS and info.description
        tail = key.rsplit("_", 1)[-1] if "_" in key else ""
        if key.startswith("descent_vertex_error_cm"):
            tail = "cm"  # the region follows the unit
        assert info.unit == suffix_units.get(tail, ""), key
    assert METRICS["converged"].aggregation == "share" and METRICS["converged"].higher_is_better
    assert METRICS["iterations"].aggregation == "mean" and not METRICS["iterations"].higher_is_better
    assert {"fit_s", "predict_s", "prepare_s", "descent_seconds", "descent_vertex_error_cm_torso"} <= set(METRICS)
    assert METRICS["iou"].arrow == "↑" and METRICS["chamfer_cm"].arrow == "↓"
    assert METRICS["uncertainty_mm"].row_fields() == {"metric": "uncertainty_mm", "unit": "mm",
                                                      "higher_is_better": False}
    with pytest.raises(ValueError, match="aggregation 'median'"):
        MetricInfo("x", "", False, "median")


def test_an_undeclared_metric_is_named():
    from avatarbench.metrics.declarations import UnknownMetric, metric_info

    with pytest.raises(UnknownMetric, match="undeclared metric 'chamfer_mm'") as err:
        metric_info("chamfer_mm")
    assert isinstance(err.value, KeyError) and str(err.value).startswith("undeclared")  # no KeyError quotes
