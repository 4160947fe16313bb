"""The `snarf` adapter: the body prior's grid on known answers (a linear field, nodes, the
border), a zero-initialised correction that starts as the prior, the canonical pose, bad
input, and end to end on the tiny data: the contract check, the roots of the fitted model's own
forward skinning, and that it learns a surface."""
import math

import numpy as np
import pytest
import torch

from avatarbench.datasets.skeleton import SMPL_PARENTS
from avatarbench.methods.base import SubjectData
from avatarbench.methods.nn.forward_skinning import BodyWeightsGrid, ForwardSkinning, ImplicitNetwork
from avatarbench.methods.queries import AvatarQuery
from avatarbench.methods.snarf import SNARF, canonical_pose

LO, HI = np.array([-0.4, -1.0, -0.2]), np.array([0.6, 0.8, 0.3])


def _linear_weights(points: np.ndarray) -> np.ndarray:
    """Two weights linear in the point, summing to 1 inside the box: trilinear interpolation
    reproduces them exactly."""
    s = (points - LO) / (HI - LO)
    a = 0.2 * s[:, 0] + 0.5 * s[:, 1] + 0.3 * s[:, 2]
    return np.stack([a, 1 - a], 1)


def test_the_weight_grid_is_exact_at_nodes_and_for_a_linear_field_and_holds_its_border():
    grid = BodyWeightsGrid.from_function(_linear_weights, LO, HI, 0.1)
    assert tuple(grid.values.shape) == (1, 2, 6, 19, 11)  # (1, J, Z, Y, X): 0.5 / 1.8 / 1.0 in 0.1 steps
    rng = np.random.default_rng(0)
    inside = LO + rng.random((500, 3)) * (HI - LO)
    got = grid(torch.as_tensor(inside, dtype=torch.float32).reshape(2, 250, 3)).reshape(500, 2).numpy()
    assert np.allclose(got, _linear_weights(inside), atol=1e-5)
    # an asymmetric field exposes swapped axes: x, y and z carry different slopes
    node = np.array([[LO[0] + 0.3, LO[1] + 1.1, LO[2] + 0.4]])
    assert np.allclose(grid(torch.as_tensor(node, dtype=torch.float32)[None])[0].numpy(), _linear_weights(node),
                       atol=1e-6)
    # the derivative of the interpolated weight is the field's slope (autograd, used by the Jacobians)
    x = torch.as_tensor(inside[:10], dtype=torch.float32)[None].requires_grad_(True)
    grid(x)[..., 0].sum().backward()
    want = np.array([0.2, 0.5, 0.3]) / (HI - LO)
    assert np.allclose(x.grad[0].numpy(), np.tile(want, (10, 1)), rtol=1e-4)
    # outside the box the border's values: a point beyond the high corner reads the corner
    far = torch.as_tensor(HI + 1.0, dtype=torch.float32)[None, None]
    assert np.allclose(grid(far)[0].numpy(), _linear_weights(HI[None]), atol=1e-6)
    with pytest.raises(ValueError, match="hi > lo"):
        BodyWeightsGrid(torch.zeros(2, 3, 3, 3), LO, LO)


def test_a_zero_initialised_correction_starts_as_the_prior_and_still_learns():
    net = ImplicitNetwork(24, 32, 3, zero_last=True)
    x = torch.randn(1, 40, 3)
    assert float(net(x).detach().abs().max()) == 0.0
    net(x).sum().backward()
    last = net.layers[-1]
    assert float(last.parametrizations.weight.original0.grad.abs().sum()) > 0  # the weight norm g moves
    rng = np.random.default_rng(1)
    raw = rng.random((7 * 7 * 7, 24)) ** 4

    def prior_of(points):  # any weights summing to 1, a different mix at every node
        return raw[:len(points)] / raw[:len(points)].sum(1, keepdims=True)

    grid = BodyWeightsGrid.from_function(prior_of, [-1, -1, -1], [1, 1, 1], 1 / 3)
    skinning = ForwardSkinning(ImplicitNetwork(24, 32, 3, zero_last=True), SMPL_PARENTS, softmax="plain", prior=grid)
    pts = torch.rand(1, 30, 3) * 2 - 1
    p = grid(pts)
    want = (p + 1e-4) / (p + 1e-4).sum(-1, keepdim=True)  # softmax(0 + log(prior + 1e-4))
    assert torch.allclose(skinning.weights(pts), want, atol=1e-6)
    with pytest.raises(ValueError, match="plain softmax"):
        ForwardSkinning(ImplicitNetwork(25, 8, 2), SMPL_PARENTS, softmax="hierarchical", prior=grid)


def test_the_canonical_pose_spreads_the_legs_apart(body):
    pose = canonical_pose(30.0)
    assert pose.shape == (24, 3) and np.count_nonzero(pose) == 2
    assert pose[1, 2] == pytest.approx(math.pi / 6) and pose[2, 2] == pytest.approx(-math.pi / 6)
    shape = body.default_shape()
    rest = body.pose(shape, torch.zeros(1, 24, 3, dtype=torch.float64)).joints[0].numpy()
    spread = body.pose(shape, torch.as_tensor(pose)[None]).joints[0].numpy()
    left_ankle, right_ankle, left_hip = 7, 8, 1
    gap = lambda j: abs(j[left_ankle, 0] - j[right_ankle, 0])  # noqa: E731  (x: the body's left-right axis)
    # each leg turns 30 degrees outwards about its hip: the ankles part by about 2 sin(30) leg lengths
    leg = np.linalg.norm(rest[left_ankle] - rest[left_hip])
    assert gap(spread) - gap(rest) == pytest.approx(2 * leg * math.sin(math.pi / 6), rel=0.15)
    assert abs(spread[left_ankle, 1] - rest[left_ankle, 1]) < 0.2 * leg  # and rise a little, not swing forwards


def test_bad_requests_are_named():
    m = SNARF(**SNARF.spec.presets["smoke"])
    with pytest.raises(ValueError, match="has no fitting frames"):
        m.fit(SubjectData("s", "coat", None, None, np.zeros((10, 24)), np.zeros((0, 3), int), ()))
    with pytest.raises(RuntimeError, match="predict before fit"):
        m.predict(AvatarQuery(np.zeros((24, 3)), np.zeros(3), np.tile(np.eye(4), (24, 1, 1)), np.zeros((24, 3))))
    with pytest.raises(ValueError, match="train_bones must be distinct part indices"):
        SNARF(**{**SNARF.spec.presets["smoke"], "train_bones": [0, 0]})
    with pytest.raises(ValueError, match="occ_cond_layer"):
        SNARF(**{**SNARF.spec.presets["smoke"], "occ_cond_layer": 99})


# ----- end to end (slow) -------------------------------------------------------------------------

def _subject(tiny):
    subject = tiny.test_subjects[0]
    body, shape = tiny.subject_body(subject)
    frames = tuple(tiny.load(r) for r in tiny.split_frames(subject, "finetune"))
    return SubjectData(subject, tiny.cloth_types(subject)[0], body, shape, tiny.skinning_weights, tiny.faces, frames)


@pytest.fixture(scope="module")
def fitted(tiny):
    """SNARF fitted on the tiny data's first test subject at its smoke preset with 150 steps
    (about 50 s; the preset's own are too few for a surface, docs/methods/snarf.md), with the
    body prior the suites give it."""
    m = SNARF(seed=0, **{**SNARF.spec.presets["smoke"], "skinning_body_prior": True, "spacing_cm": 3.0, "steps": 150})
    m.fit(_subject(tiny))
    return m


@pytest.mark.slow
def test_a_short_schedule_labels_only_the_frames_it_draws(tiny):
    subject = _subject(tiny)
    assert len(subject.frames) >= 4
    params = {**SNARF.spec.presets["smoke"], "skinning_body_prior": True, "steps": 2, "batch": 1}
    m = SNARF(seed=0, **params)
    m.fit(subject)
    assert 1 <= m.labelled_frames <= 2
    # a longer schedule labels more frames and its first steps are the short run's: the frames
    # it labels later do not change what the first steps drew
    longer = SNARF(seed=0, **{**params, "steps": 12})
    longer.fit(subject)
    assert longer.labelled_frames > m.labelled_frames and longer.losses[:2] == m.losses


@pytest.mark.slow
def test_snarf_passes_the_contract_check(data_dir, tiny):
    from avatarbench.testing import check_method

    check_method(SNARF, data_dir=data_dir, overrides={"steps": 40, "spacing_cm": 4.0, "skinning_body_prior": True})


@pytest.mark.slow
def test_the_fitted_model_finds_the_canonical_points_of_its_own_posed_points(fitted, tiny):
    # pose canonical body points with the model's own learned weights; the search from every bone
    # must find them again (Broyden to 1e-5 m), and the converged root of largest occupancy among
    # the starts that agree is the point itself
    frame = tiny.load(tiny.split_frames(tiny.test_subjects[0], "extrapolation")[0])
    tfs, _ = fitted._query_tensors(AvatarQuery.of_frame(frame))
    rng = np.random.default_rng(0)
    xc = torch.as_tensor(fitted._canonical_body[rng.choice(len(fitted._canonical_body), 200, replace=False)],
                         dtype=torch.float32)[None]
    with torch.no_grad():
        xd = fitted.skinning.forward_skin(xc, tfs)
        roots, valid = fitted.skinning.correspondences(xd, tfs, tuple(range(24)), exact_jacobian=False,
                                                       differentiable=False)
    assert float(valid.any(-1).float().mean()) > 0.95
    error = (roots - xc[:, :, None]).norm(dim=-1).masked_fill(~valid, math.inf).min(-1).values[0]
    # a converged root with residual below 1e-5 m lies within ~1e-5 m of the point where J is a
    # near-rotation; a few points near a fold may have converged only to another root
    assert float((error < 1e-4).float().mean()) > 0.9, error


@pytest.mark.slow
def test_snarf_learns_a_surface_that_moves_with_the_pose(fitted, tiny):
    from avatarbench.methods.body_lbs import BodyLBS
    from avatarbench.metrics.volume import iou

    lbs = BodyLBS()
    lbs.fit(_subject(tiny))
    scores = {"snarf": [], "body-lbs": []}
    for ref in tiny.split_frames(tiny.test_subjects[0], "extrapolation"):  # poses never seen in fitting
        frame = tiny.load(ref)
        query = AvatarQuery.of_frame(frame)
        scores["snarf"].append(iou(fitted.predict(query), frame.clothed).iou)
        scores["body-lbs"].append(iou(lbs.predict(query), frame.clothed).iou)
    mean = {k: float(np.mean(v)) for k, v in scores.items()}
    assert fitted.losses[-1] < fitted.losses[0], fitted.losses
    assert mean["snarf"] >= 0.5 * mean["body-lbs"], mean
