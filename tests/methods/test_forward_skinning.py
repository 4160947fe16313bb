"""SNARF's parts (`methods.nn.forward_skinning`) on known answers: the hierarchical softmax,
Broyden's method, the correspondence search of an analytic two-bone skinning field (near the
joint too), the implicit gradient against a finite difference, and the root aggregation."""
import math

import numpy as np
import pytest
import torch
from torch import nn

from avatarbench.datasets.skeleton import SMPL_PARENTS
from avatarbench.methods.nn.forward_skinning import (ForwardSkinning, ImplicitNetwork, aggregate_occupancy, broyden,
                                                     hierarchical_logits, hierarchical_softmax)


def test_the_hierarchical_softmax_splits_mass_down_the_tree():
    assert hierarchical_logits(SMPL_PARENTS) == 25  # 24 parts and spine3's gate
    w = hierarchical_softmax(torch.zeros(2, 25, dtype=torch.float64), SMPL_PARENTS)
    assert w.shape == (2, 24) and torch.allclose(w.sum(-1), torch.ones(2, dtype=torch.float64))
    # zero logits: the root keeps half; its three children share the other half, each keeps half of its sixth
    assert float(w[0, 0]) == pytest.approx(0.5) and float(w[0, 1]) == pytest.approx(1 / 12)
    assert float(w[0, 4]) == pytest.approx(1 / 24)  # knee: half of what the hip passed on
    # feet, head and hands keep all they receive: half of what their parent got, as much as it keeps
    for leaf in (10, 11, 15, 22, 23):
        assert float(w[0, leaf]) == pytest.approx(float(w[0, SMPL_PARENTS[leaf]])) and float(w[0, leaf]) > 0
    rng = np.random.default_rng(0)
    logits = torch.as_tensor(rng.normal(0, 3, (100, 25)))
    w = hierarchical_softmax(logits, SMPL_PARENTS)
    assert torch.allclose(w.sum(-1), torch.ones(100, dtype=torch.float64)) and bool((w >= 0).all())
    # a strongly closed root gate keeps everything at the pelvis
    closed = torch.zeros(1, 25, dtype=torch.float64)
    closed[0, 0] = -50
    assert float(hierarchical_softmax(closed, SMPL_PARENTS)[0, 0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="needs 25 logits"):
        hierarchical_softmax(torch.zeros(1, 24), SMPL_PARENTS)


def test_broyden_solves_a_linear_system_in_one_step_and_a_cubic_to_tolerance():
    torch.manual_seed(0)
    a = torch.randn(5, 3, 3, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    b = torch.randn(5, 3, dtype=torch.float64)

    def linear(x, active):
        return (a[active] @ x[..., None])[..., 0] - b[active]

    out = broyden(linear, torch.zeros(5, 3, dtype=torch.float64), torch.linalg.inv(a), tolerance=1e-10)
    want = torch.linalg.solve(a, b)
    assert bool(out.converged.all()) and torch.allclose(out.x, want, atol=1e-9)

    c = torch.tensor([[2.0, -1.0, 10.0]], dtype=torch.float64)

    def cubic(x, active):  # x^3 + x - c per coordinate: one real root each
        return x ** 3 + x - c.expand(len(active), -1)[active]

    x0 = torch.ones(1, 3, dtype=torch.float64)  # the inverse Jacobian there: 1 / (3 x^2 + 1)
    out = broyden(cubic, x0, torch.diag_embed(1.0 / (3 * x0 ** 2 + 1)), tolerance=1e-9, divergence=1e3, max_steps=100)
    roots = [np.real(r[np.abs(np.imag(r)) < 1e-9][0]) for r in (np.roots([1, 0, 1, -v]) for v in c[0].numpy())]
    assert bool(out.converged.all()) and np.allclose(out.x[0].numpy(), roots, atol=1e-8)


class TwoBoneField(nn.Module):
    """Logits of two bones along x: bone 1's weight sigmoid(2 k (x - c)), a smooth joint at x = c."""

    def __init__(self, sharpness: float = 8.0, centre: float = 0.0):
        super().__init__()
        self.sharpness = nn.Parameter(torch.tensor(sharpness, dtype=torch.float64))
        self.centre = nn.Parameter(torch.tensor(centre, dtype=torch.float64))

    def forward(self, x):
        s = self.sharpness * (x[..., :1] - self.centre)
        return torch.cat([-s, s], dim=-1)


def _bend(angle_deg: float) -> torch.Tensor:
    """Bone 0 at rest, bone 1 turned about z through the joint at the origin: (1, 2, 4, 4)."""
    t = math.radians(angle_deg)
    rot = torch.eye(4, dtype=torch.float64)
    rot[:2, :2] = torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    return torch.stack([torch.eye(4, dtype=torch.float64), rot])[None]


def test_root_finding_recovers_canonical_points_of_an_analytic_two_bone_field():
    skin = ForwardSkinning(TwoBoneField(), parents=(-1, 0), softmax="plain", logit_scale=1.0, tolerance=1e-9)
    tfs = _bend(60.0)
    rng = np.random.default_rng(1)
    far = np.c_[rng.uniform(-1, 1, 200), rng.uniform(-0.3, 0.3, 200), rng.uniform(-0.3, 0.3, 200)]
    near = np.c_[rng.uniform(-0.08, 0.08, 100), rng.uniform(-0.05, 0.05, 100), rng.uniform(-0.1, 0.1, 100)]
    xc = torch.as_tensor(np.concatenate([far, near]))[None]
    with torch.no_grad():
        xd = skin.forward_skin(xc, tfs)
    # where the bend folds space (far from the bone axis at the joint) d(x_c) = x_d has several roots
    det = torch.linalg.det(skin.jacobian(xc, tfs))[0]
    well_posed = det > 0.1
    assert float(well_posed.double().mean()) > 0.9 and bool((~well_posed).any())
    for exact in (True, False):
        roots, valid = skin.correspondences(xd, tfs, bones=(0, 1), exact_jacobian=exact, differentiable=False)
        assert roots.shape == (1, 300, 2, 3) and valid.shape == (1, 300, 2)
        assert bool(valid.any(-1).all())  # every point has a converged root
        # every converged root is a correspondence: it maps onto its posed point
        with torch.no_grad():
            back = skin.forward_skin(roots.reshape(1, -1, 3), tfs).reshape(1, 300, 2, 3)
        miss = (back - xd[:, :, None]).norm(dim=-1)
        assert float(miss[valid].max()) < 1e-9
        # the true canonical point is among the roots wherever it is well posed, near the joint too
        err = (roots - xc[:, :, None]).norm(dim=-1).masked_fill(~valid, math.inf).min(-1).values[0]
        assert float(err[well_posed].max()) < 1e-5
        assert float(err[200:][well_posed[200:]].max()) < 1e-5 and bool(well_posed[200:].all())
        # and the starts from the two bones find distinct roots of one posed point where it folds
        both = valid[0].all(-1)
        spread = (roots[0, :, 0] - roots[0, :, 1]).norm(dim=-1)
        assert bool((both & (spread > 1e-3) & ~well_posed).any())


def test_the_implicit_gradient_of_a_root_equals_a_finite_difference():
    tfs = _bend(45.0)
    xd = torch.tensor([[[0.4, 0.3, 0.1], [-0.5, 0.05, 0.0], [0.03, 0.02, -0.1]]], dtype=torch.float64)

    masks = []

    def root_sum(sharpness: float, centre: float, grad: bool):
        field = TwoBoneField(sharpness, centre)
        skin = ForwardSkinning(field, parents=(-1, 0), softmax="plain", logit_scale=1.0, tolerance=1e-12,
                               max_steps=200)
        roots, valid = skin.correspondences(xd, tfs, bones=(0, 1), exact_jacobian=True, differentiable=grad)
        masks.append(valid)
        assert bool(valid.any(-1).all()) and torch.equal(valid, masks[0])  # the same roots converge each time
        weights = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        return (roots * weights).sum(-1)[valid].sum(), field

    value, field = root_sum(8.0, 0.05, grad=True)
    value.backward()
    h = 1e-5
    for name, (s, c) in {"sharpness": ((8.0 + h, 0.05), (8.0 - h, 0.05)),
                         "centre": ((8.0, 0.05 + h), (8.0, 0.05 - h))}.items():
        plus = float(root_sum(*s, grad=False)[0])
        minus = float(root_sum(*c, grad=False)[0])
        numeric = (plus - minus) / (2 * h)
        analytic = float(getattr(field, name).grad)
        assert analytic == pytest.approx(numeric, rel=1e-4, abs=1e-7), name
    # the value is the root itself: the correction is zero in value
    assert float(value.detach()) == pytest.approx(float(root_sum(8.0, 0.05, grad=False)[0]), abs=1e-12)


def test_roots_aggregate_to_the_best_valid_one_or_a_soft_blend():
    logits = torch.tensor([[[2.0, -1.0, 5.0], [0.5, 0.5, 0.5], [1.0, 3.0, -2.0]]])
    valid = torch.tensor([[[True, True, False], [True, True, True], [False, False, False]]])
    best = aggregate_occupancy(logits, valid, mode="max")
    assert best[0, 0] == 2.0 and best[0, 1] == 0.5 and best[0, 2] == -math.inf  # no valid root: outside
    soft = aggregate_occupancy(logits, valid, mode="softmax", soft_blend=5.0)
    assert float(soft[0, 1]) == pytest.approx(0.5, abs=1e-5)  # equal roots: their own logit
    p = torch.sigmoid(torch.tensor([2.0, -1.0]))
    share = torch.softmax(5.0 * p, 0)
    want = float(torch.logit((share * p).sum()))
    assert float(soft[0, 0]) == pytest.approx(want, abs=1e-5)
    assert float(soft[0, 2]) < -10  # no valid root: probability ~0
    with pytest.raises(ValueError, match="mode"):
        aggregate_occupancy(logits, valid, mode="mean")


def test_the_geometrically_initialised_network_starts_as_a_sphere_and_conditions_where_asked():
    torch.manual_seed(0)
    net = ImplicitNetwork(1, width=256, depth=8, n_frequencies=4, skip_layers=(4,), cond_layers=(0,), cond_dim=69,
                          geometric_init=True, bias=1.0)
    directions = torch.nn.functional.normalize(torch.randn(1, 64, 3), dim=-1)
    cond = torch.zeros(1, 69)
    with torch.no_grad():
        inner = net(0.2 * directions, cond)[0, :, 0]
        outer = net(2.0 * directions, cond)[0, :, 0]
    assert bool((inner > 0).all()) and bool((outer < 0).all())  # positive inside, as an occupancy logit
    with pytest.raises(ValueError, match="condition"):
        net(directions)
    plain = ImplicitNetwork(25, width=128, depth=4)
    assert plain(torch.rand(2, 7, 3)).shape == (2, 7, 25)
    linears = [m for m in plain.modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 128), (128, 128), (128, 128), (128, 128),
                                                                   (128, 25)]
