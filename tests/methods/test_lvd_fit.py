"""LVD's body fit after the descent (`LVD._fit_body`): by default LVD's vertices only start the
Chamfer stage (the paper's Sec. 5.3); ``fit_target_weight`` > 0 adds a pull towards them."""
import numpy as np
import pytest
import torch

from avatarbench.methods.lvd import LVD

FIT = {"fit_vertices_steps": 20, "fit_scan_steps": 10, "fit_scan_points": 600, "displacement_steps": 5}


@pytest.fixture(scope="module")
def case(body):
    """A scan (a posed body, inflated 1 cm along its normals) and "LVD's vertices" that
    disagree with it: the same body 6% too large about its centroid, 3 cm to the side."""
    from avatarbench.datasets.actions import action_poses
    from avatarbench.geometry import Mesh

    shape = torch.tensor([[0.4, 0.7, 0.5, 0.6, 0.5, 0.4]], dtype=torch.float64)
    rot, _ = action_poses("random_pose", 1, body.rest_joints(shape)[0].numpy(), phase=0.21)
    transl = torch.tensor([[0.0, 0.9, 0.1]], dtype=torch.float64)
    gt = body.pose(shape, torch.as_tensor(rot), transl).vertices[0].numpy()
    scan = gt + 0.01 * Mesh(gt, body.faces).vertex_normals()
    centre = gt.mean(0)
    lvd_vertices = centre + 1.06 * (gt - centre) + [0.03, 0.0, 0.0]
    return scan, lvd_vertices


@pytest.fixture(scope="module")
def free_fit(body, case):
    """LVD's stages at the default parameters."""
    scan, lvd_vertices = case
    return _lvd()._fit_body(body, lvd_vertices, scan, np.random.default_rng(5))


def _lvd(preset="smoke", **params):
    return LVD(**{**LVD.spec.presets[preset], **FIT, **params})


def _by_hand(body, lvd_vertices, scan, seed, **pull):
    """The stages called directly: the fit to LVD's vertices, then the Chamfer fit started from
    it (with ``pull``'s target and weight, if any), then +D, on the scan subsampled as LVD does."""
    from avatarbench.datasets.scan import subsample_points
    from avatarbench.methods.body_fitting import fit_displacements, fit_to_scan, fit_to_vertices

    sub = subsample_points(scan, FIT["fit_scan_points"], np.random.default_rng(seed))
    start = fit_to_vertices(body, lvd_vertices, steps=FIT["fit_vertices_steps"])
    fit = fit_to_scan(body, sub, init=start, steps=FIT["fit_scan_steps"], **pull)
    return fit, fit_displacements(fit, body.faces, sub, steps=FIT["displacement_steps"])


def _chamfer(v, scan):
    from avatarbench.methods.body_fitting import chamfer_squared

    ab, ba = chamfer_squared(torch.tensor(v), torch.tensor(scan))
    return float(ab.mean() + ba.mean())


def test_by_default_lvds_vertices_only_start_the_chamfer_fit(body, case, free_fit):
    scan, lvd_vertices = case
    assert all(_lvd(preset=name).params.fit_target_weight == 0.0 for name in LVD.spec.presets)
    fit, plus_d = _by_hand(body, lvd_vertices, scan, 5)  # no target: the scan alone
    np.testing.assert_array_equal(free_fit["body"].vertices, fit.vertices)
    np.testing.assert_array_equal(free_fit["body+d"].vertices, plus_d.vertices)


def test_the_pull_option_keeps_the_fit_nearer_lvds_vertices(body, case, free_fit):
    scan, lvd_vertices = case
    free = free_fit["body"].vertices
    pulled = _lvd(fit_target_weight=1.0)._fit_body(body, lvd_vertices, scan, np.random.default_rng(5))
    fit, _ = _by_hand(body, lvd_vertices, scan, 5, target=lvd_vertices, target_weight=1.0)
    np.testing.assert_array_equal(pulled["body"].vertices, fit.vertices)
    p = pulled["body"].vertices
    assert np.linalg.norm(p - free, axis=1).mean() > 0.005  # a different body, by more than 5 mm
    # with the pull the body stays nearer LVD's (wrong) vertices and fits the scan less well
    assert np.linalg.norm(p - lvd_vertices, axis=1).mean() < np.linalg.norm(free - lvd_vertices, axis=1).mean()
    assert _chamfer(free, scan) < _chamfer(p, scan)


def test_a_negative_pull_is_named():
    from avatarbench.methods.params import ParameterError

    with pytest.raises(ParameterError, match="fit_target_weight must be >= 0, got -0.5"):
        _lvd(fit_target_weight=-0.5)
