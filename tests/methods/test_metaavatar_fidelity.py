"""MetaAvatar's Alg. 2 and fine-tuning as the official code has them (issue 18, items 1, 3, 4):
the pose encoder's outer rate, the inner loop's passes, the regulariser on the hypernetwork's
output. Tiny networks on a box, no dataset."""
import math

import numpy as np
import pytest
import torch

from avatarbench.geometry import box
from avatarbench.methods.canonical_sdf import CanonicalBox, _SubjectFrame
from avatarbench.methods.metaavatar import MetaAvatar
from avatarbench.methods.nn.hypernetwork import weight_norm_penalty

TINY = {"sdf_width": 8, "sdf_hidden": 1, "hyper_hidden": 8, "hyper_layers": 1, "pose_features": 2,
        "n_surface": 16, "n_off": 16, "meta_points": "surface"}  # these frames carry no depth points


class Recording(MetaAvatar):
    """MetaAvatar that keeps its Alg. 2 outer optimisers and the frames of each SDF loss."""

    def __init__(self, **params):
        super().__init__(**params)
        self.outer_optimizers, self.loss_frames = [], []

    def meta_optimizer(self, outer_lr):
        opt = super().meta_optimizer(outer_lr)
        self.outer_optimizers.append(opt)
        return opt

    def ground_truth_loss(self, frames, rng, field=None, samples=None):
        self.loss_frames.append([fr.pose[1, 0] for fr in frames])  # each test frame's id is in its pose
        return super().ground_truth_loss(frames, rng, field=field, samples=samples)


def _method(cls=MetaAvatar, **changes):
    torch.manual_seed(0)
    method = cls(**{**MetaAvatar.spec.presets["smoke"], **TINY, **changes})
    method.model = method.build()
    return method


def _frames(n, task="subject/cloth"):
    mesh = box((0.4, 1.6, 0.3))
    canonical_box = CanonicalBox.of_body(mesh.vertices)
    joints = canonical_box.normalise(np.random.default_rng(1).uniform(-0.5, 0.5, (24, 3)))
    frames = []
    for i in range(n):
        pose = np.random.default_rng(10 + i).normal(0.0, 0.3, (24, 3))
        pose[1, 0] = float(i)  # an id, read back by Recording; also a rotation the encoder sees
        frames.append(_SubjectFrame(task, pose, joints, mesh, canonical_box))
    return frames


def _group_lr(optimizer, params):
    ids = {id(p) for p in params}
    (lr,) = {g["lr"] for g in optimizer.param_groups if ids & {id(p) for p in g["params"]}}
    return lr


# ----- item 1: the pose encoder's outer learning rate --------------------------------------------

def test_alg2_outer_adam_keeps_the_pose_encoders_rate():
    method = _method(Recording, pose_lr=1e-4, inner_lr=1e-3, outer_lr=1e-6, inner_steps=3)
    pose_params = list(method.model.pose_encoder.parameters())
    start = [p.detach().clone() for p in pose_params]
    # one task of one frame: M = 1, one outer iteration in the epoch
    method.modified_reptile(_frames(1), np.random.default_rng(0), epochs=1, inner_lr=1e-3, outer_lr=1e-6)
    (outer,) = method.outer_optimizers
    assert _group_lr(outer, pose_params) == 1e-4  # pose_lr, not the outer lr
    assert _group_lr(outer, method.model.hyper.parameters()) == 1e-6
    assert all(outer.state[p]["step"] == 1 for p in pose_params)  # one outer step was taken
    # the first Adam step moves a parameter by lr x |g| / (|g| + eps): pose_lr for every entry
    # that the inner loop moved (the outer step restarts from the iteration's start)
    moved = torch.cat([(p.detach() - p0).abs().flatten() for p, p0 in zip(pose_params, start)])
    moved = moved[moved > 0]
    assert len(moved) > 0.5 * sum(p.numel() for p in pose_params)
    assert float(moved.median()) == pytest.approx(1e-4, rel=1e-2)


# ----- item 3: the inner loop's passes ----------------------------------------------------------

def _inner_steps_per_iteration(method, frames, epochs, monkeypatch):
    """Per Alg. 2 outer iteration: (the drawn frames' ids, the frames of each inner Adam step,
    the number of inner Adam steps). Adam steps are counted on the optimiser class; the outer
    optimiser's mark the iterations' ends."""
    events = []
    real_step = torch.optim.Adam.step

    def step(opt, *args, **kwargs):
        events.append("outer" if any(opt is o for o in method.outer_optimizers) else "inner")
        return real_step(opt, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    method.modified_reptile(frames, np.random.default_rng(3), epochs=epochs, inner_lr=1e-5, outer_lr=1e-5)
    monkeypatch.undo()
    iterations, calls = [], iter(method.loss_frames)
    n_inner = 0
    for event in events:
        if event == "inner":
            n_inner += 1
            continue
        batches = [next(calls) for _ in range(n_inner)]
        iterations.append((sorted({i for b in batches for i in b}), batches, n_inner))
        n_inner = 0
    assert next(calls, None) is None and n_inner == 0
    return iterations


def test_alg2_inner_loop_makes_passes_over_the_drawn_frames_in_batches(monkeypatch):
    passes, batch = 2, 2
    method = _method(Recording, inner_steps=passes, inner_unit="passes", meta_batch=batch)
    iterations = _inner_steps_per_iteration(method, _frames(8), epochs=4, monkeypatch=monkeypatch)
    assert max(len(drawn) for drawn, _, _ in iterations) > 2 * batch  # some M needs 3 batches per pass
    for drawn, batches, n_steps in iterations:
        m = len(drawn)
        per_pass = math.ceil(m / batch)
        assert n_steps == passes * per_pass
        for k in range(passes):  # each pass: every drawn frame once, in batches of at most meta_batch
            one_pass = batches[k * per_pass:(k + 1) * per_pass]
            assert sorted(i for b in one_pass for i in b) == drawn
            assert [len(b) for b in one_pass] == [batch] * (per_pass - 1) + [m - batch * (per_pass - 1)]


def test_alg2_inner_steps_as_steps_in_all_is_an_option(monkeypatch):
    method = _method(Recording, inner_steps=2, inner_unit="steps", meta_batch=3)
    iterations = _inner_steps_per_iteration(method, _frames(8), epochs=4, monkeypatch=monkeypatch)
    assert max(len(drawn) for drawn, _, _ in iterations) > 3
    assert all(n_steps == 2 for _, _, n_steps in iterations)


@pytest.mark.parametrize("m", [1, 11, 12, 13, 25, 40])
def test_inner_schedule_of_the_paper_preset(m):
    paper = MetaAvatar(**MetaAvatar.spec.presets["paper"])  # 24 passes in batches of 12
    schedule = paper.inner_schedule(m, np.random.default_rng(0))
    assert len(schedule) == 24 * math.ceil(m / 12)
    assert sorted(np.concatenate(schedule).tolist()) == sorted(list(range(m)) * 24)


# ----- item 4: the regulariser on the hypernetwork's output -------------------------------------

def test_weight_norm_penalty_is_the_mean_norm_of_the_weight_matrices_over_their_count():
    # frame 0: all 8 weight entries 1 (norm sqrt 8); frame 1: all 2 (norm 2 sqrt 8); biases ignored
    scale = torch.tensor([1.0, 2.0])[:, None, None]
    weights = [(scale * torch.ones(2, 2, 3), torch.full((2, 2), 50.0)),
               (scale * torch.ones(2, 1, 2), torch.full((2, 1), -7.0))]
    assert float(weight_norm_penalty(weights)) == pytest.approx(1.5 * math.sqrt(8) / 8)
    # a squared norm (mean 20 / 8) or a sum over the frames (3 sqrt 8 / 8) would differ


def _losses(method, frames, field=None):
    return method.ground_truth_loss(frames, np.random.default_rng(5), field=field).detach()


def test_alg2_and_fine_tuning_losses_add_the_regulariser_of_the_hypernetworks_output():
    regularised = _method(hyper_reg=100.0)
    plain = _method(hyper_reg=0.0)
    plain.model = regularised.model
    frames = _frames(3)
    # at initialisation the hypernetwork outputs the static SIREN's weights for every pose:
    # 100 x ||theta|| / n by hand from them
    theta = torch.cat([layer.weight.detach().flatten() for layer in regularised.model.static.layers])
    expected = 100.0 * float(theta.norm()) / theta.numel()
    assert expected > 0.0
    alg2 = _losses(regularised, frames) - _losses(plain, frames)  # Alg. 2's inner loss
    assert float(alg2) == pytest.approx(expected, rel=1e-4)
    # fine-tuning's form (depth points with a validity mask, no normals) goes through field_loss too
    pose = regularised._tensor(np.stack([fr.pose for fr in frames]))
    joints = regularised._tensor(np.stack([fr.joints for fr in frames]))
    x = torch.rand(3, 20, 3) * 2 - 1
    on_mask = (torch.arange(20) < 10).expand(3, -1)
    valid = torch.rand(3, 20) > 0.2
    finetune = (regularised.field_loss(pose, joints, x, on_mask, valid=valid)
                - plain.field_loss(pose, joints, x, on_mask, valid=valid)).detach()
    assert float(finetune) == pytest.approx(expected, rel=1e-4)
    # Alg. 1 (the static SIREN alone) has no such term
    assert float(_losses(regularised, frames, field=regularised.static_field)) == pytest.approx(
        float(_losses(plain, frames, field=plain.static_field)), rel=1e-6)


def test_the_regulariser_follows_the_pose_dependent_output():
    method = _method(hyper_reg=100.0)
    with torch.no_grad():  # give the heads a non-zero, pose-dependent residual
        for head in method.model.hyper.heads:
            head[-1].weight.normal_(0.0, 0.1)
    frames = _frames(2)
    pose = method._tensor(np.stack([fr.pose for fr in frames]))
    joints = method._tensor(np.stack([fr.joints for fr in frames]))
    weights = method.model.weights(pose, joints)
    per_frame = [torch.cat([w[b].flatten() for w, _ in weights]) for b in range(2)]
    assert not torch.equal(per_frame[0], per_frame[1])
    by_hand = 100.0 * (per_frame[0].norm() + per_frame[1].norm()) / 2 / per_frame[0].numel()
    _, penalty = method.field_and_regulariser(pose, joints)
    assert penalty.item() == pytest.approx(by_hand.item(), rel=1e-5)
    assert _method(hyper_reg=0.0).field_and_regulariser(pose, joints)[1] is None
