"""Model selection by validation on held-out training subjects (issue 18, item 5: Alg. 1 and the
skinning networks, as the official code keeps its best checkpoint), the skinning networks' frame
cap, and the key under which the networks are cached."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from avatarbench.benchmarks.runner import training_data
from avatarbench.datasets.synthetic import SyntheticCape, synthesize
from avatarbench.geometry import box
from avatarbench.methods.ablations import PoseSiren
from avatarbench.methods.base import TrainData
from avatarbench.methods.canonical_sdf import CanonicalBox, _SubjectFrame, _skinning_samples, hold_out_subjects
from avatarbench.methods.metaavatar import MetaAvatar
from avatarbench.methods.nn.skinning import (SkinningModel, SkinningSample, train_skinning, validation_batches,
                                             validation_loss)
from avatarbench.methods.params import ParameterError
from avatarbench.testing import TINY_DATASET

SMOKE = MetaAvatar.spec.presets["smoke"]


# ----- train_skinning -----------------------------------------------------------------------------

def _samples(n, part, seed):
    """Frames of random points whose target weights all sit on ``part``, under bone transforms
    that differ per bone (so L_r is not trivially 0)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        t = np.tile(np.eye(4, dtype=np.float32), (24, 1, 1))
        t[:, :3, 3] = rng.normal(0, 0.05, (24, 3))
        w = np.full((64, 24), 0.01 / 23, np.float32)
        w[:, part] = 0.99
        out.append(SkinningSample(rng.normal(0, 0.3, (64, 3)).astype(np.float32), w, t))
    return out


def _model():
    torch.manual_seed(0)
    return SkinningModel(width=16, n_hidden=1)


def _state(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_train_skinning_returns_the_state_of_lowest_validation_loss():
    train, val = _samples(6, part=0, seed=0), _samples(3, part=1, seed=1)  # training moves away from val
    args = dict(lr=1e-2, batch_frames=3, n_points=32, seed=5)
    model = _model()
    run = train_skinning(model, train, steps=20, validation=val, eval_every=4, **args)
    assert [s for s, _ in run.validation] == [4, 8, 12, 16, 20]
    values = [v for _, v in run.validation]
    assert run.best_step == run.validation[int(np.argmin(values))][0]
    assert run.best_step < 20  # the opposed targets make the last state not the best
    # the returned weights give the curve's minimum on the fixed validation batch ...
    fixed = validation_batches(val, n_points=32, batch_frames=3, seed=5, body_prior=False)
    assert validation_loss(model, fixed) == pytest.approx(min(values), rel=1e-6)
    # ... and are the state after best_step steps of a run without validation: validating
    # consumes nothing of the training stream
    again = _model()
    train_skinning(again, train, steps=run.best_step, **args)
    for k, v in _state(again).items():
        assert torch.equal(v, model.state_dict()[k]), k


def _reference_training(model, samples, *, steps, lr, batch_frames, n_points, seed):
    """The training loop as it was before validation existed (the rng sequence stored smoke
    results were trained with)."""
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    for _ in range(steps):
        pick = rng.choice(len(samples), size=min(batch_frames, len(samples)), replace=False)
        pts, tw, tr = [], [], []
        for i in pick:
            s = samples[i]
            idx = rng.choice(len(s.points), size=n_points, replace=len(s.points) < n_points)
            pts.append(s.points[idx]), tw.append(s.target_weights[idx]), tr.append(s.transforms)
        as_t = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32)  # noqa: E731
        loss = model.losses(as_t(pts), as_t(tr), as_t(tw))["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


def test_train_skinning_without_validation_trains_as_before():
    samples = _samples(5, part=3, seed=2)
    args = dict(steps=7, lr=1e-2, batch_frames=2, n_points=80, seed=1)  # 80 > 64: with replacement too
    new, old = _model(), _model()
    run = train_skinning(new, samples, **args)
    _reference_training(old, samples, **args)
    assert run.validation == [] and run.best_step is None and len(run.losses) == 7
    for k, v in _state(old).items():
        assert torch.equal(v, new.state_dict()[k]), k


def test_train_skinning_refuses_an_empty_validation_or_no_interval():
    with pytest.raises(ValueError, match="validation is empty"):
        train_skinning(_model(), _samples(2, 0, 0), steps=1, validation=[], eval_every=1)
    with pytest.raises(ValueError, match="eval_every"):
        train_skinning(_model(), _samples(2, 0, 0), steps=1, validation=_samples(1, 0, 1), eval_every=0)


# ----- the cache key ------------------------------------------------------------------------------

def _fake_train():
    subjects = tuple(SimpleNamespace(subject_id=f"s{i}", cloth_type="coat", frames=(None,) * 3) for i in range(3))
    return TrainData(subjects, dataset_version="v1")


def test_skinning_cache_key_is_shared_by_the_family_and_changes_with_every_key_read():
    train = _fake_train()
    # MetaAvatar and an ablation with the same skinning keys share the networks
    assert MetaAvatar(**SMOKE).skinning_cache_key(train) == PoseSiren(**PoseSiren.spec.presets["smoke"]
                                                                      ).skinning_cache_key(train)
    assert MetaAvatar(**SMOKE).skinning_cache_key(train) != MetaAvatar(**SMOKE, seed=1).skinning_cache_key(train)
    base = MetaAvatar(**SMOKE).skinning_cache_key(train)
    on = {"skinning_validation": "subjects"}
    keys = {base}
    for change in ({"skinning_max_frames": None}, {"skinning_max_frames": 200}, {"skinning_steps": 7}, on,
                   {**on, "skinning_val_share": 0.5}, {**on, "skinning_eval_every": 7},
                   {**on, "skinning_val_frames": 5}):
        keys.add(MetaAvatar(**{**SMOKE, **change}).skinning_cache_key(train))
    assert len(keys) == 8
    # without validation its keys are not read, so they do not retrain the networks
    assert MetaAvatar(**{**SMOKE, "skinning_val_share": 0.5}).skinning_cache_key(train) == base
    # MetaAvatar's and the ablations' `official` presets share their skinning networks
    assert MetaAvatar(**MetaAvatar.spec.presets["official"]).skinning_cache_key(train) == \
        PoseSiren(**PoseSiren.spec.presets["official"]).skinning_cache_key(train)


# ----- held-out subjects and the frame cap, on a tiny dataset --------------------------------------

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    data = SyntheticCape(synthesize("smoke", seed=0, data_dir=tmp_path_factory.mktemp("alg1-data"),
                                    overrides=TINY_DATASET, progress=False))
    return data, training_data(data, MetaAvatar, 0)


def _frames_of(samples):
    return {s.transforms.tobytes() for s in samples}  # one set of bone transforms per frame


def test_skinning_validation_subjects_are_training_subjects_never_test_ones(tiny):
    data, train = tiny
    method = MetaAvatar(**{**SMOKE, "skinning_validation": "subjects"})
    fit, val = method.skinning_split(train)
    fit_ids, val_ids = {s.subject_id for s in fit.subjects}, {s.subject_id for s in val.subjects}
    assert val_ids and fit_ids and not fit_ids & val_ids
    assert val_ids <= set(data.train_subjects) and not val_ids & set(data.test_subjects)
    assert fit_ids | val_ids == {s.subject_id for s in train.subjects}
    assert method.skinning_split(train)[1].subjects == val.subjects  # seeded
    assert MetaAvatar(**SMOKE).skinning_split(train) == (train, None)
    # training and validation frames come from their own subjects only
    frames = {s.subject_id: _frames_of(_skinning_samples(TrainData((s,)), 64, 0, max_frames=None))
              for s in train.subjects}
    val_samples = _skinning_samples(val, 64, [0, 2], max_frames=None)
    assert _frames_of(val_samples) <= set().union(*(frames[i] for i in val_ids))
    assert not _frames_of(_skinning_samples(fit, 64, 0, max_frames=None)) & _frames_of(val_samples)


def test_skinning_networks_train_on_held_in_subjects_and_keep_the_best_state(tiny, tmp_path):
    _, train = tiny
    train = TrainData(train.subjects, train.dataset_version, cache_dir=tmp_path)
    params = {**SMOKE, "skinning_width": 16, "skinning_steps": 6, "skinning_points": 64, "skinning_batch": 4,
              "skinning_validation": "subjects", "skinning_eval_every": 2, "skinning_val_frames": 3}
    method = MetaAvatar(**params)
    model = method._skinning_for(train)
    run = method.skinning_run
    assert [s for s, _ in run.validation] == [2, 4, 6]
    assert run.best_step == run.validation[int(np.argmin([v for _, v in run.validation]))][0]
    assert (tmp_path / f"skinning-{method.skinning_cache_key(train)}.pt").exists()
    again = MetaAvatar(**params)
    cached = again._skinning_for(train)  # found in the cache: the same weights, no run
    assert again.skinning_run is None
    assert all(torch.equal(v, cached.state_dict()[k]) for k, v in model.state_dict().items())


def test_the_frame_cap_is_honoured_or_lifted(tiny):
    _, train = tiny
    n_frames = sum(len(s.frames) for s in train.subjects)
    assert n_frames > 5
    assert len(_frames_of(_skinning_samples(train, 64, 0, max_frames=5))) == 5
    assert len(_frames_of(_skinning_samples(train, 64, 0, max_frames=None))) == n_frames
    assert len(_frames_of(_skinning_samples(train, 64, 0))) == n_frames  # 400 by default: all of these
    assert MetaAvatar(**SMOKE).params.skinning_max_frames == 400
    assert MetaAvatar.spec.presets["paper"]["skinning_max_frames"] is None  # every frame, as the official code


def test_hold_out_subjects_is_seeded_and_leaves_subjects_to_train_on():
    ids = [f"s{i}" for i in range(10)] * 2  # two cloth types each
    held = hold_out_subjects(ids, 0.2, seed=0)
    assert len(held) == 2 and held == hold_out_subjects(ids, 0.2, seed=0)
    assert len(hold_out_subjects(ids, 0.99, seed=0)) == 9 and len(hold_out_subjects(ids[:2], 0.01, 0)) == 1
    with pytest.raises(ValueError, match="at least 2 training subjects"):
        hold_out_subjects(["only"], 0.5, 0)


# ----- Alg. 1 -------------------------------------------------------------------------------------

TINY = {"sdf_width": 8, "sdf_hidden": 1, "hyper_hidden": 8, "hyper_layers": 1, "pose_features": 2,
        "n_surface": 16, "n_off": 16, "static_batch": 2, "static_inner_steps": 2, "static_inner_lr": 1e-2,
        "static_outer_lr": 1e-2, "meta_epochs": 0, "meta_points": "surface"}  # the frames have no depth


class Recording(MetaAvatar):
    """MetaAvatar that records the frames each SDF loss of Alg. 1 sees, apart for validation."""

    def __init__(self, **params):
        super().__init__(**params)
        self.trained, self.validated, self.val_sets, self._validating = [], [], [], False

    def static_validation_loss(self, frames):
        self._validating = True
        self.val_sets.append(frames)
        try:
            return super().static_validation_loss(frames)
        finally:
            self._validating = False

    def ground_truth_loss(self, frames, rng, field=None, **kw):
        (self.validated if self._validating else self.trained).extend(fr.task for fr in frames)
        return super().ground_truth_loss(frames, rng, field=field, **kw)


def _alg1_frames():
    mesh = box((0.4, 1.6, 0.3))
    canonical_box = CanonicalBox.of_body(mesh.vertices)
    joints = canonical_box.normalise(np.random.default_rng(1).uniform(-0.5, 0.5, (24, 3)))
    return [_SubjectFrame(f"s{i}/coat", np.random.default_rng(10 * i + j).normal(0, 0.3, (24, 3)), joints, mesh,
                          canonical_box) for i in range(5) for j in range(3)]


def _alg1(**changes):
    torch.manual_seed(0)
    method = Recording(**{**SMOKE, **TINY, **changes})
    method.model = method.build()
    method.meta_learn(_alg1_frames(), np.random.default_rng(0))
    return method


def test_alg1_keeps_the_static_sdf_of_lowest_validation_loss_on_held_out_subjects():
    method = _alg1(static_iterations=7, static_validation="subjects", static_eval_every=3, static_val_share=0.4,
                   static_val_frames=4)
    held = hold_out_subjects([f"s{i}" for i in range(5)], 0.4, 0)
    assert len(held) == 2
    assert method.trained and not {t.split("/")[0] for t in method.trained} & held
    assert method.validated and {t.split("/")[0] for t in method.validated} <= held
    assert len(method.val_sets[0]) == 4 and all(v == method.val_sets[0] for v in method.val_sets)
    curve = method.static_val_curve
    assert [s for s, _ in curve] == [3, 6, 7]
    values = [v for _, v in curve]
    assert method.static_best_step == curve[int(np.argmin(values))][0]
    # the kept phi gives the curve's minimum (the validation batch is fixed), and phi* is it
    assert method.static_validation_loss(method.val_sets[0]) == pytest.approx(min(values), rel=1e-5)
    for (w, b), (w0, b0) in zip(method.model.static.weights(), method.model.hyper.base()):
        assert torch.equal(w, w0) and torch.equal(b, b0)


def test_alg1_without_validation_trains_as_before():
    plain = _alg1(static_iterations=4)
    same = _alg1(static_iterations=4, static_val_share=0.5, static_eval_every=2)  # read only with validation
    assert plain.static_val_curve == [] and plain.static_best_step is None and not plain.validated
    assert plain.static_losses == same.static_losses
    for a, b in zip(plain.model.static.parameters(), same.model.static.parameters()):
        assert torch.equal(a, b)


# ----- keys and presets ---------------------------------------------------------------------------

@pytest.mark.parametrize("key, value, match", [
    ("skinning_val_share", 1.0, "skinning_val_share must be in"),
    ("skinning_val_share", 0.0, "skinning_val_share must be in"),
    ("skinning_eval_every", 0, "skinning_eval_every must be >= 1"),
    ("skinning_val_frames", 0, "skinning_val_frames must be >= 1"),
    ("skinning_max_frames", 0, "skinning_max_frames must be >= 1"),
    ("skinning_validation", "test", "skinning_validation must be one of"),
    ("static_val_share", 1.5, "static_val_share must be in"),
    ("static_eval_every", -1, "static_eval_every must be >= 1"),
    ("static_val_frames", 0, "static_val_frames must be >= 1"),
    ("static_validation", "yes", "static_validation must be one of"),
])
def test_bad_selection_values_are_refused_naming_the_key(key, value, match):
    with pytest.raises(ParameterError, match=match):
        MetaAvatar(**{**SMOKE, key: value})


def test_paper_and_official_presets():
    paper, official = MetaAvatar.spec.presets["paper"], MetaAvatar.spec.presets["official"]
    assert paper["static_iterations"] == 160_000 and "static_validation" not in paper
    assert "skinning_validation" not in paper and paper["skinning_steps"] == 200_000
    assert (official["static_iterations"], official["static_validation"], official["static_eval_every"]) == \
        (20_000, "subjects", 10_000)
    assert (official["skinning_steps"], official["skinning_validation"], official["skinning_eval_every"]) == \
        (200_000, "subjects", 20_000)
    selection = {"static_iterations", "static_validation", "static_eval_every", "skinning_validation",
                 "skinning_eval_every"}
    assert {k: v for k, v in official.items() if k not in selection} == \
        {k: v for k, v in paper.items() if k not in selection}
    for cls in (MetaAvatar, PoseSiren):
        cls(**cls.spec.presets["official"])
    ablation = PoseSiren.spec.presets
    assert {k: v for k, v in ablation["official"].items() if not k.startswith("skinning_val")
            and k != "skinning_eval_every"} == ablation["paper"]
