"""The shared neural parts, each on a problem with a known answer."""
import math

import numpy as np
import pytest
import torch

from avatarbench.datasets.skeleton import SMPL_PARENTS
from avatarbench.geometry import icosphere, sample_surface
from avatarbench.methods.nn.encoding import encoded_size, positional_encoding
from avatarbench.methods.nn.extraction import ExtractionError, evaluate_grid, extract_mesh, grid_box, lattice_spacing
from avatarbench.methods.nn.hypernetwork import HyperNetwork
from avatarbench.methods.nn.pose import HierarchicalPoseEncoder, relative_quaternions
from avatarbench.methods.nn.reptile import modified_reptile_step, reptile_step
from avatarbench.methods.nn.sdf_loss import SIREN_SDF_WEIGHTS, sdf_and_gradient, sdf_loss
from avatarbench.methods.nn.siren import Siren, siren_forward
from avatarbench.metrics.distances import point_to_surface
from avatarbench.metrics.volume import mesh_volume


def test_siren_initialisation_bounds():
    torch.manual_seed(0)
    net = Siren(3, 256, 5, 1)
    assert len(net.layers) == 7
    assert net.layers[0].weight.abs().max() <= 1 / 3
    assert net.layers[0].weight.abs().max() > 0.9 / 3  # uniform over the whole range
    for layer in net.layers[1:]:
        bound = math.sqrt(6 / layer.in_features) / 30
        assert layer.weight.abs().max() <= bound and layer.weight.abs().max() > 0.9 * bound
    x = torch.randn(5, 3)
    manual = x
    for i, layer in enumerate(net.layers):
        manual = layer(manual)
        if i < 6:
            manual = torch.sin(30 * manual)
    torch.testing.assert_close(net(x), manual)


def test_batched_functional_forward_matches_per_sample():
    torch.manual_seed(0)
    net = Siren(3, 16, 2, 1)
    scale = torch.tensor([1.0, 0.5])[:, None, None]
    w = [(wi[None].repeat(2, 1, 1) * scale, bi[None].repeat(2, 1)) for wi, bi in net.weights()]
    x = torch.randn(2, 7, 3)
    out = siren_forward(x, w)
    for s in range(2):
        torch.testing.assert_close(out[s], siren_forward(x[s], [(a[s], b[s]) for a, b in w]))


def test_positional_encoding_values():
    x = torch.tensor([[0.25, -0.5, 1.0]])
    g = positional_encoding(x, 8)
    assert g.shape == (1, 51) == (1, encoded_size(3, 8))
    torch.testing.assert_close(g[0, :3], x[0])
    # sin(2^1 pi * 0.25) = sin(pi/2) = 1 is the first channel of frequency 1 (after 3 inputs + 3 of frequency 0)
    assert g[0, 3 + 3].item() == pytest.approx(1.0)
    assert g[0, 3 + 24 + 0].item() == pytest.approx(math.cos(math.pi * 0.25))  # first cosine


def test_relative_quaternions_are_unit_and_sign_fixed():
    pose = torch.zeros(2, 24, 3)
    pose[1, 5] = torch.tensor([0.0, 0.0, 3.0])
    pose[1, 0] = torch.tensor([1.0, 0.0, 0.0])  # the root is left out
    q = relative_quaternions(pose).reshape(2, 23, 4)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(2, 23))
    assert (q[..., 0] >= 0).all()
    torch.testing.assert_close(q[0], torch.tensor([1.0, 0, 0, 0]).expand(23, 4))
    torch.testing.assert_close(q[1, 4], torch.tensor([math.cos(1.5), 0, 0, math.sin(1.5)]))


def test_hierarchical_encoder_ignores_root_orientation_and_follows_the_tree():
    torch.manual_seed(0)
    enc = HierarchicalPoseEncoder()
    with torch.no_grad():  # the root's parent feature reads every joint; silence it to see the tree
        enc.global_feature.weight.zero_()
    joints = torch.randn(1, 24, 3)
    pose = torch.zeros(1, 24, 3)
    base = enc(pose, joints)
    assert base.shape == (1, 144)
    rotated_root = pose.clone()
    rotated_root[0, 0] = torch.tensor([0.3, 0.2, 0.1])
    torch.testing.assert_close(enc(rotated_root, joints), base)
    bent = pose.clone()
    bent[0, 4] = torch.tensor([1.0, 0.0, 0.0])  # a knee
    diff = (enc(bent, joints) - base).reshape(24, 6).abs().sum(-1)
    below = {4}
    for j, p in enumerate(SMPL_PARENTS):
        if p in below:
            below.add(j)
    assert below == {4, 7, 10}  # knee, ankle, foot
    assert all(diff[j] > 0 for j in below)
    assert diff[[j for j in range(24) if j not in below]].max() == 0


def test_hypernetwork_reproduces_the_base_network_at_initialisation():
    torch.manual_seed(0)
    base = Siren(3, 32, 2, 1)
    hyper = HyperNetwork(base.weights(), code_dim=10, hidden=16)
    code = torch.randn(4, 10)
    x = torch.randn(4, 50, 3)
    weights = hyper(code)
    for (w, b), (w0, b0) in zip(weights, base.weights()):  # exactly the base weights, for every code
        assert torch.equal(w, w0.expand_as(w)) and torch.equal(b, b0.expand_as(b))
    torch.testing.assert_close(siren_forward(x, weights), base(x), rtol=0, atol=1e-6)  # bmm vs linear rounding
    # ... and learns: a step changes the output for a code, with gradients reaching every head
    loss = siren_forward(x, weights).square().mean()
    loss.backward()
    assert all(h[-1].weight.grad.abs().sum() > 0 for h in hyper.heads)
    assert not any(b.requires_grad for b in hyper.buffers())


def test_sdf_loss_terms_on_an_exact_sphere_sdf():
    x_on = torch.nn.functional.normalize(torch.randn(100, 3), dim=-1) * 0.5
    x_off = torch.rand(100, 3) * 2 - 1
    x = torch.cat([x_on, x_off])
    on = torch.cat([torch.ones(100, dtype=torch.bool), torch.zeros(100, dtype=torch.bool)])
    f, g = sdf_and_gradient(lambda p: p.norm(dim=-1) - 0.5, x)
    t = sdf_loss(f, g, on, normals=torch.nn.functional.normalize(x, dim=-1))
    assert t["sdf"] < 1e-3 and t["normal"] < 1e-5 and t["grad"] < 1e-5  # the exact SDF is a minimiser
    expected_inter = SIREN_SDF_WEIGHTS["inter"] * torch.exp(-100 * f[100:].abs()).sum() / 200
    torch.testing.assert_close(t["inter"], expected_inter)
    # a mask removes points from every term and from the count
    valid = on.clone()
    t2 = sdf_loss(f + 0.1, g, on, valid=valid)
    assert t2["sdf"].item() == pytest.approx(3e3 * 0.1, rel=1e-4) and t2["inter"] == 0


def test_siren_fits_a_sphere_sdf_to_a_millimetre():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    sphere = icosphere(0.5, 5)
    net = Siren(3, 64, 2, 1)
    opt = torch.optim.Adam(net.parameters(), lr=5e-5)
    for step in range(400):
        pts, fi = sample_surface(sphere, 1000, seed=rng)
        on_x = torch.as_tensor(pts, dtype=torch.float32)
        normals = torch.as_tensor(sphere.face_normals()[fi], dtype=torch.float32)
        x = torch.cat([on_x, torch.rand(1000, 3) * 2 - 1])
        on = torch.arange(2000) < 1000
        f, g = sdf_and_gradient(net, x)
        loss = sdf_loss(f, g, on, normals=torch.cat([normals, torch.zeros(1000, 3)]))["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    mesh = extract_mesh(net, spacing=1 / 64, coarse=4, components="largest")  # 400 steps leave floaters far out
    assert mesh.validate().is_watertight
    err = point_to_surface(mesh.vertices, sphere)  # the icosphere is within 0.2 mm of the exact sphere
    assert err.mean() < 1e-3
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(radius.mean() - 0.5) < 1e-3


def test_reptile_outer_step_equals_its_formula_on_a_quadratic():
    # task j: loss 0.5 ||phi - c_j||^2; inner Adam steps from phi; SGD outer with lr beta gives
    # phi + beta * mean_j (phi_m^(j) - phi)
    centres = [torch.tensor([1.0, -2.0]), torch.tensor([3.0, 0.5])]
    phi = torch.nn.Parameter(torch.tensor([0.2, 0.1]))

    def expected_adapted(c):
        p = torch.nn.Parameter(phi.detach().clone())
        opt = torch.optim.Adam([p], lr=0.1)
        for _ in range(5):
            opt.zero_grad()
            (0.5 * (p - c).square().sum()).backward()
            opt.step()
        return p.detach()

    start = phi.detach().clone()
    mean_delta = sum(expected_adapted(c) - start for c in centres) / 2
    tasks = [lambda k, c=c: 0.5 * (phi - c).square().sum() for c in centres]
    reptile_step([phi], tasks, inner_steps=5, inner_lr=0.1, outer_optimizer=torch.optim.SGD([phi], lr=0.3))
    torch.testing.assert_close(phi.detach(), start + 0.3 * mean_delta)
    # Alg. 2: one task, psi <- psi_0 + beta (psi_m - psi_0)
    start = phi.detach().clone()
    adapted = expected_adapted(centres[0])
    modified_reptile_step([phi], tasks[0], inner_steps=5, inner_lr=0.1,
                          outer_optimizer=torch.optim.SGD([phi], lr=0.5))
    torch.testing.assert_close(phi.detach(), start + 0.5 * (adapted - start))


def test_extraction_of_an_analytic_sdf_is_watertight_and_in_place():
    def sdf(x):  # a sphere of radius 0.4 centred at (0.2, -0.1, 0.05), plus a small far blob
        main = (x - torch.tensor([0.2, -0.1, 0.05])).norm(dim=-1) - 0.4
        blob = (x - torch.tensor([-0.8, 0.8, 0.8])).norm(dim=-1) - 0.08
        return torch.minimum(main, blob)

    for backend in ("vtk", "igl"):
        mesh = extract_mesh(sdf, spacing=1 / 64, coarse=4, backend=backend, components="largest")
        assert mesh.validate().is_watertight
        centre = mesh.vertices.mean(0)
        np.testing.assert_allclose(centre, [0.2, -0.1, 0.05], atol=2e-3)  # the blob was dropped
        assert mesh_volume(mesh) == pytest.approx(4 / 3 * math.pi * 0.4 ** 3, rel=0.01)  # outward faces
        radii = np.linalg.norm(mesh.vertices - [0.2, -0.1, 0.05], axis=1)
        assert np.abs(radii - 0.4).max() < 2e-3
        # components="all" (the official NASA, LEAP and SCANimate extraction) keeps the blob as a
        # second closed piece
        both = extract_mesh(sdf, spacing=1 / 64, coarse=4, backend=backend, components="all")
        assert both.validate().is_watertight
        assert mesh_volume(both) == pytest.approx(4 / 3 * math.pi * (0.4 ** 3 + 0.08 ** 3), rel=0.01)
        near_blob = np.linalg.norm(both.vertices - [-0.8, 0.8, 0.8], axis=1) < 0.1
        assert near_blob.any() and len(both.vertices) == len(mesh.vertices) + near_blob.sum()
    # coarse-to-fine matches dense evaluation and saves queries
    dense, n_dense = evaluate_grid(sdf, shape=65, coarse=1)
    sparse, n_sparse = evaluate_grid(sdf, shape=65, coarse=4)
    np.testing.assert_array_equal(np.sign(dense), np.sign(sparse))
    assert n_sparse < 0.5 * n_dense
    # a learned SDF negative at the box's edge closes against the border into a larger surface: the object wins
    corner = torch.tensor([1.0, 1.0, 1.0])
    shelled = extract_mesh(lambda x: torch.minimum(x.norm(dim=-1) - 0.4, (x - corner).norm(dim=-1) - 0.9),
                           spacing=1 / 32)
    assert np.abs(np.linalg.norm(shelled.vertices, axis=1) - 0.4).max() < 5e-3
    # ... while a surface that merely grazes the border is kept
    grazing = extract_mesh(lambda x: (x - torch.tensor([0.0, 0.0, 0.5])).norm(dim=-1) - 0.55, spacing=1 / 32)
    assert grazing.vertices[:, 2].max() > 0.97 and grazing.validate().is_watertight
    with pytest.raises(ExtractionError, match="no zero crossing"):
        extract_mesh(lambda x: x.norm(dim=-1) + 1.0, spacing=1 / 8)


def test_coarse_to_fine_keeps_parts_thinner_than_a_coarse_cell():
    # a sphere with a finger: a capsule of radius 0.02, a sixth of the coarsest cell (0.125 at
    # 129 samples with coarse 8), out to x = 0.82, its axis between the coarse samples (y = z =
    # 0.06), so that no coarse sample is inside it
    def sdf(x):
        ball = x.norm(dim=-1) - 0.3
        t = x[:, 0].clamp(0.0, 0.8)[:, None]
        axis = torch.cat([t, torch.full_like(x[:, 1:], 0.06)], dim=-1)
        finger = (x - axis).norm(dim=-1) - 0.02
        return torch.minimum(ball, finger)

    dense, n_dense = evaluate_grid(sdf, shape=129, coarse=1)
    for coarse in (4, 8):
        sparse, n_sparse = evaluate_grid(sdf, shape=129, coarse=coarse)
        np.testing.assert_array_equal(np.sign(dense), np.sign(sparse))
        assert n_sparse < 0.2 * n_dense
    mesh = extract_mesh(sdf, spacing=1 / 64, coarse=8)
    assert mesh.validate().is_watertight
    assert mesh.vertices[:, 0].max() == pytest.approx(0.82, abs=0.01)  # the finger's tip


def test_grid_box_gives_cubic_cells_of_the_spacing_on_every_axis():
    # a standing body's box: 0.6 x 0.3 x 1.8 m at 1.7 cm, coarse 4
    lo, hi, shape = grid_box([-0.3, -0.15, 0.0], [0.3, 0.15, 1.8], 0.017, coarse=4)
    steps = (hi - lo) / (np.array(shape) - 1)
    np.testing.assert_allclose(steps, 0.017, rtol=1e-12)
    assert all((n - 1) % 4 == 0 for n in shape)
    assert (lo <= [-0.3, -0.15, 0.0]).all() and (hi >= [0.3, 0.15, 1.8]).all()
    assert ((hi - lo) - [0.6, 0.3, 1.8] < 4 * 0.017 + 1e-12).all()  # grown by less than one coarse cell
    np.testing.assert_allclose(0.5 * (lo + hi), [0.0, 0.0, 0.9])  # about the same centre
    with pytest.raises(ValueError, match="spacing must be positive"):
        grid_box([0, 0, 0], [1, 1, 1], 0.0)
    with pytest.raises(ValueError, match="lo < hi"):
        grid_box([0, 0, 0], [1, 0, 1], 0.1)


def test_extraction_on_a_box_that_is_not_a_cube_keeps_the_spacing_and_the_shape():
    # an axis-aligned ellipsoid with semi-axes (0.1, 0.2, 0.5) in a box of its own proportions:
    # the volume is 4/3 pi abc and marching-cubes vertices lie on the 1 cm lattice
    axes = torch.tensor([0.1, 0.2, 0.5], dtype=torch.float64)

    def sdf(x):  # negative inside, zero exactly on the ellipsoid, a distance-like scale
        return ((x / axes).norm(dim=-1) - 1.0) * 0.1

    for spacing in (0.01, 0.015):
        mesh = extract_mesh(sdf, lo=[-0.15, -0.25, -0.55], hi=[0.15, 0.25, 0.55], spacing=spacing, coarse=4)
        assert mesh.validate().is_watertight
        assert mesh_volume(mesh) == pytest.approx(4 / 3 * math.pi * 0.1 * 0.2 * 0.5, rel=0.02)
        np.testing.assert_allclose(lattice_spacing(mesh.vertices), spacing, rtol=0.01)


def test_component_policy_is_checked():
    with pytest.raises(ValueError, match="unknown component policy 'biggest'"):
        extract_mesh(lambda x: x.norm(dim=-1) - 0.5, spacing=0.1, components="biggest")


def test_skinning_networks_with_a_body_prior_start_as_the_prior():
    from avatarbench.methods.nn.leap_networks import ForwardLBS, InverseLBS
    from avatarbench.methods.nn.scanimate_networks import SkinningField

    torch.manual_seed(0)
    points = torch.rand(2, 50, 3) - 0.5
    prior = torch.softmax(5 * torch.randn(2, 50, 24), dim=-1)
    field = SkinningField(32, 2, 8, zero_last=True)
    w = field(points, torch.randn(2, 8), prior)
    # softmax(0 + log(prior + 1e-4)): the prior, renormalised after the 1e-4 floor
    torch.testing.assert_close(w, (prior + 1e-4) / (prior + 1e-4).sum(-1, keepdim=True), atol=1e-6, rtol=0)
    body = torch.rand(2, 30, 3)
    fwd = ForwardLBS(24, 32, 16, zero_last=True).eval()
    torch.testing.assert_close(fwd(points, body, prior), (prior + 1e-4) / (prior + 1e-4).sum(-1, keepdim=True),
                               atol=1e-6, rtol=0)
    inv = InverseLBS(24, 32, 16, 8, zero_last=True).eval()
    w_inv, _ = inv(points, body, body, torch.eye(4).expand(2, 24, 4, 4), prior)
    torch.testing.assert_close(w_inv, (prior + 1e-4) / (prior + 1e-4).sum(-1, keepdim=True), atol=1e-6, rtol=0)
    # without a prior, from scratch: not the prior
    assert not torch.allclose(SkinningField(32, 2, 8)(points, torch.randn(2, 8)), prior, atol=0.05)


def test_the_clothing_reach_is_the_largest_overhang_per_axis_and_side():
    from types import SimpleNamespace

    from avatarbench.geometry import Mesh
    from avatarbench.methods.nn.extraction import clothing_reach

    def box(lo, hi):  # a mesh's bounds are its vertices' min and max: two corners suffice
        return Mesh(np.array([lo, hi], dtype=float), np.zeros((0, 3), dtype=int))

    body = box([0, 0, 0], [1, 2, 1])
    frames = [SimpleNamespace(body=body, clothed=box([-0.1, 0.0, 0.2], [1.0, 2.3, 1.0])),
              SimpleNamespace(body=body, clothed=box([0.0, -0.05, 0.0], [1.2, 2.0, 0.9]))]
    # x: 0.1 past the low side in frame 1, 0.2 past the high side in frame 2; y: 0.3 (frame 1); z: never past (0)
    assert np.allclose(clothing_reach(frames), [0.2, 0.3, 0.0])
