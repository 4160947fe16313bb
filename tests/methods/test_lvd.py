"""LVD's parts (voxel features, displacement targets, the descent), body-model fitting, and the
registration adapters under the contract check."""
import numpy as np
import pytest
import torch

from avatarbench.methods.chamfer_fit import ChamferFit
from avatarbench.methods.lvd import LVD, ScanExample, training_points
from avatarbench.methods.nn.vertex_descent import DisplacementField, displacement_targets, vertex_descent
from avatarbench.methods.nn.voxel_encoder import IFNetEncoder, neighbour_offsets, sample_grid
from avatarbench.testing import check_method

pytestmark = pytest.mark.slow  # runs real pipelines end to end; `pytest -m "not slow"` skips it

# a registration method small enough for CI: 16^3 grid, 15 short epochs
TINY_LVD = {"grid_resolution": 16, "encoder_channels": [4, 8, 8], "width": 64, "epochs": 10, "decay_epochs": 5,
            "points_per_scan": 64, "fit_vertices_steps": 30, "fit_scan_steps": 5, "fit_scan_points": 500,
            "displacement_steps": 5, "uncertainty_samples": 2, "spread_inits": 2, "max_iterations": 6,
            "official_fit_steps": 10}


def test_feature_sampling_returns_the_grid_value_at_voxel_centres():
    r = 6
    grid = torch.rand(2, 3, r, r, r)  # (B, C, D=z, H=y, W=x)
    axis = torch.linspace(-1, 1, r)
    idx = torch.tensor([[0, 0, 0], [5, 2, 1], [3, 4, 5], [1, 5, 2]])  # (ix, iy, iz)
    points = axis[idx][None].expand(2, -1, -1)  # (x, y, z) coordinates of those voxel centres
    got = sample_grid(grid, points)
    want = torch.stack([grid[:, :, k[2], k[1], k[0]] for k in idx], dim=1)
    assert torch.allclose(got, want, atol=1e-6)
    # halfway between two voxel centres along x: their mean (trilinear)
    mid = ((axis[1] + axis[2]) / 2).item()
    got = sample_grid(grid, torch.tensor([[[mid, axis[3].item(), axis[0].item()]]]).expand(2, -1, -1))
    assert torch.allclose(got[:, 0], 0.5 * (grid[:, :, 0, 3, 1] + grid[:, :, 0, 3, 2]), atol=1e-6)


def test_ifnet_features_have_the_stated_size_and_read_the_input_at_the_point():
    enc = IFNetEncoder((4, 8, 8), displacement=0.1)
    assert len(neighbour_offsets(0.1)) == 7 and len(neighbour_offsets(0.0)) == 1
    assert enc.feature_size == (1 + 4 + 8 + 8) * 7
    grid = torch.rand(1, 1, 16, 16, 16)
    pts = torch.rand(1, 5, 3) * 1.6 - 0.8
    feats = enc.features(enc(grid), pts)
    assert feats.shape == (1, 5, enc.feature_size)
    # the first block of features is the input grid sampled at the point itself
    assert torch.allclose(feats[..., 0], sample_grid(grid, pts)[..., 0])


def test_displacement_targets_are_the_clipped_offsets_to_every_vertex():
    pts = torch.tensor([[[0.0, 0.0, 0.0], [1.0, -1.0, 0.5]]])
    verts = torch.tensor([[[0.1, -0.2, 0.3], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    t = displacement_targets(pts, verts, clip=0.25)
    assert t.shape == (1, 2, 3, 3)
    assert torch.allclose(t[0, 0, 0], torch.tensor([0.1, -0.2, 0.25]))  # z clipped
    assert torch.allclose(t[0, 1, 1], torch.tensor([0.25, 0.25, -0.25]))  # all clipped
    unclipped = verts[:, None] - pts[:, :, None]
    inside = unclipped.abs() <= 0.25
    assert torch.equal(t[inside], unclipped[inside])
    with pytest.raises(ValueError, match="clip"):
        displacement_targets(pts, verts, clip=0.0)


def test_one_iteration_with_an_oracle_lands_on_the_ground_truth():
    rng = np.random.default_rng(0)
    gt = torch.tensor(rng.uniform(-0.6, 0.6, (1, 50, 3)), dtype=torch.float32)
    v, trace = vertex_descent(lambda v: gt - v, torch.zeros_like(gt), tolerance=1e-6, max_iterations=10)
    assert torch.allclose(v, gt) and trace.mean_update[1] == 0.0 and trace.converged
    assert trace.iterations == 2  # the second update is zero: converged
    # with targets clipped at 0.25 per component, a vertex 0.6 away needs ceil(0.6 / 0.25) = 3 steps
    v, trace = vertex_descent(lambda v: (gt - v).clamp(-0.25, 0.25), torch.zeros_like(gt), tolerance=1e-6,
                              max_iterations=10)
    assert torch.allclose(v, gt, atol=1e-6) and trace.iterations == 4
    assert len(trace.vertices) == len(trace.seconds) == trace.iterations + 1
    _, stopped = vertex_descent(lambda v: torch.full_like(v, 0.1), torch.zeros_like(gt), tolerance=1e-6,
                                max_iterations=3)
    assert not stopped.converged and stopped.iterations == 3 and stopped.max_iterations == 3


def test_the_diagonal_read_equals_the_full_fields_diagonal():
    torch.manual_seed(0)
    field = DisplacementField(in_features=7, n_vertices=9, width=16)
    feats, pts = torch.randn(2, 9, 7), torch.randn(2, 9, 3)
    full = field(feats, pts)  # (B, M, N, 3)
    diag = torch.stack([full[:, i, i] for i in range(9)], dim=1)
    assert torch.allclose(field.diagonal(feats, pts), diag, atol=1e-6)
    with pytest.raises(ValueError, match="one point per vertex"):
        field.diagonal(feats[:, :4], pts[:, :4])


def test_training_points_mix_near_surface_and_uniform_points():
    surface = np.zeros((10, 3), dtype=np.float32)
    pts = training_points(surface, 1000, 0.5, 0.01, np.random.default_rng(0))
    near = np.linalg.norm(pts, axis=1) < 0.06
    assert pts.shape == (1000, 3) and 490 <= near.sum() <= 520  # half near, few uniform ones nearby
    assert np.abs(pts).max() <= 1.0


def test_fitting_the_body_to_its_own_posed_vertices_recovers_them(body):
    from avatarbench.datasets.actions import action_poses
    from avatarbench.methods.body_fitting import fit_to_vertices

    shape = torch.tensor([[0.3, 0.8, 0.6, 0.7, 0.4, 0.3]], dtype=torch.float64)
    rot, _ = action_poses("random_pose", 1, body.rest_joints(shape)[0].numpy(), phase=0.37)
    posed = body.pose(shape, torch.as_tensor(rot), torch.tensor([[0.1, 0.9, -0.2]], dtype=torch.float64))
    target = posed.vertices[0].numpy()
    fit = fit_to_vertices(body, target, steps=500)
    err_mm = np.linalg.norm(fit.vertices - target, axis=1).mean() * 1000
    assert err_mm < 1.0
    assert np.linalg.norm(fit.joints - posed.joints[0].numpy(), axis=1).mean() < 0.005
    with pytest.raises(ValueError, match="vertices"):
        fit_to_vertices(body, target[:10])
    with pytest.raises(ValueError, match="NaN"):
        fit_to_vertices(body, np.full_like(target, np.nan))


def test_chamfer_fit_and_displacements_bring_the_body_onto_its_scan(body):
    from avatarbench.methods.body_fitting import chamfer_squared, fit_displacements, fit_to_scan, initial_params

    shape = body.default_shape()
    posed = body.pose(shape, torch.zeros(1, 24, 3, dtype=torch.float64), torch.tensor([[0.05, 0.0, 0.03]]))
    target = posed.vertices[0].numpy()
    inflated = target + 0.01 * _vertex_normals(target, body.faces)  # a 1 cm "garment"
    start = initial_params(body, target.mean(0) + [0.04, -0.03, 0.0])
    fit = fit_to_scan(body, inflated, init=start, steps=60)

    def chamfer(v):
        ab, ba = chamfer_squared(torch.as_tensor(v), torch.as_tensor(inflated))
        return float(ab.mean() + ba.mean())

    assert chamfer(fit.vertices) < 0.2 * chamfer(start.vertices)
    d = fit_displacements(fit, body.faces, inflated, steps=100)
    assert chamfer(d.vertices) < chamfer(fit.vertices)
    assert d.displacements.shape == target.shape


def _vertex_normals(v, faces):
    from avatarbench.geometry import Mesh

    return Mesh(v, faces).vertex_normals()


def test_scan_example_clips_at_18_percent_of_the_scans_height():
    rng = np.random.default_rng(0)
    scan = rng.uniform([-0.3, 0.0, -0.2], [0.3, 1.8, 0.2], (4000, 3))
    ex = ScanExample(scan, scan[:10], LVD(**LVD.spec.presets["smoke"]).params)
    height_normalised = np.ptp(np.percentile(scan[:, 1], [1, 99])) / 1.2
    assert ex.clip == pytest.approx(0.18 * height_normalised, rel=1e-6)
    assert ex.grid.shape == (1, 32, 32, 32) and ex.grid.min() == pytest.approx(0.0, abs=0.05)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("lvd-data")


def test_registration_adapters_pass_the_contract_check(data_dir):
    check_method(LVD, data_dir=data_dir, overrides=TINY_LVD, max_frames=1)
    check_method(ChamferFit, data_dir=data_dir, overrides={"fit_scan_steps": 10, "displacement_steps": 5,
                                                          "fit_scan_points": 500}, max_frames=1)


def test_bad_registration_inputs_are_named():
    from avatarbench.methods.base import Registration, ScanQuery

    with pytest.raises(ValueError, match="init must be one of"):
        LVD(**{**LVD.spec.presets["smoke"], "init": "centre"})
    with pytest.raises(ValueError, match=r"missing parameter\(s\) \['width'"):
        LVD(**{k: v for k, v in LVD.spec.presets["smoke"].items() if k != "width"})
    with pytest.raises(RuntimeError, match="before prepare"):
        LVD(**LVD.spec.presets["smoke"]).predict(ScanQuery(np.zeros((5, 3)), None))
    fitter = ChamferFit(**ChamferFit.spec.presets["smoke"])
    with pytest.raises(ValueError, match="no body model"):
        fitter.predict(ScanQuery(np.zeros((5, 3)), None))
    with pytest.raises(ValueError, match="stages must be among"):
        Registration({"refined": None})


def test_a_prepared_lvd_names_empty_and_nan_scans(data_dir, body):
    from avatarbench.benchmarks.runner import training_data
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize
    from avatarbench.methods.base import ScanQuery
    from avatarbench.testing import TINY_DATASET

    data = SyntheticCape(synthesize("smoke", seed=0, data_dir=data_dir, overrides=TINY_DATASET, progress=False))
    lvd = LVD(**{**LVD.spec.presets["smoke"], **TINY_LVD})
    train = training_data(data, LVD, 0)
    lvd.prepare(train)
    assert lvd.losses[-1] < lvd.losses[0]  # it learns
    # the official fit's pose prior: fitted to the training poses, it prefers them to random ones
    own = np.stack([f.pose for s in train.subjects for f in s.frames])
    uniform = np.random.default_rng(0).uniform(-np.pi, np.pi, own.shape)
    assert lvd.pose_prior.log_likelihood(own).min() > lvd.pose_prior.log_likelihood(uniform).max()
    assert lvd.registration_stages == ("forward", "body", "body+d", "official")
    for scan, message in ((np.zeros((0, 3)), "scan is empty"), (np.full((100, 3), np.nan), "NaN")):
        with pytest.raises(ValueError, match=message):
            lvd.predict(ScanQuery(scan, body))


def test_the_bodys_joint_regressor_reproduces_its_default_joints(body):
    r = body.joint_regressor()
    rest_v, rest_j = body.rest_state(body.default_shape())
    assert r.shape == (24, body.n_vertices) and np.allclose(r.sum(1), 1.0)
    assert np.allclose(r @ rest_v[0].numpy(), rest_j[0].numpy(), atol=1e-9)


def test_learning_rate_is_constant_then_decays_linearly():
    from avatarbench.methods.nn.schedule import constant_then_linear_decay

    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-3)
    sched = constant_then_linear_decay(opt, constant_epochs=3, decay_epochs=4)
    rates = []
    for _ in range(8):
        rates.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert rates[:3] == [1e-3] * 3
    assert np.allclose(rates[3:7], [1e-3 * (1 - k / 5) for k in range(1, 5)])  # 0.8, 0.6, 0.4, 0.2 of it
    assert rates[7] == 0.0
