"""MetaAvatar, its ablations and the skinning networks they share, on tiny synthetic data."""
import numpy as np
import pytest
import torch

from avatarbench.benchmarks.runner import training_data
from avatarbench.datasets.anny_body import AnnyBody
from avatarbench.methods.ablations import PosEncMLP, PoseMLP, PoseSiren
from avatarbench.methods.canonical_sdf import _skinning_samples
from avatarbench.methods.metaavatar import MetaAvatar
from avatarbench.methods.nn.skinning import BodyWeightsPrior, SkinningModel, train_skinning
from avatarbench.testing import check_method

pytestmark = pytest.mark.slow  # runs real pipelines end to end; `pytest -m "not slow"` skips it

# enough steps for a surface near the body, few enough for CI
# the body prior, as the CPU suites give it (`priors:`): 20 skinning steps learn little from scratch
TINY_TRAINING = {"skinning_steps": 20, "static_iterations": 10, "meta_epochs": 2, "finetune_epochs": 2,
                 "n_surface": 400, "n_off": 400, "spacing_cm": 4.7, "skinning_body_prior": True}


# the ablations learn from scratch: they keep their smoke meta-learning schedule
# (the SIREN ablation, the least stable, for longer: the tiny data make short epochs)
SMOKE_SCHEDULE = {"skinning_steps": 20, "n_surface": 400, "n_off": 400, "spacing_cm": 3.5, "finetune_epochs": 8,
                  "skinning_body_prior": True}


@pytest.mark.parametrize("cls, overrides", [(MetaAvatar, TINY_TRAINING), (PoseMLP, SMOKE_SCHEDULE),
                                            (PosEncMLP, SMOKE_SCHEDULE),
                                            (PoseSiren, {**SMOKE_SCHEDULE, "meta_epochs": 100.0, "finetune_epochs": 16})])
def test_learned_adapters_pass_the_contract_check(cls, overrides, data_dir):
    check_method(cls, data_dir=data_dir, overrides=overrides)


def test_presets_name_every_parameter_and_bad_params_are_named():
    for cls in (MetaAvatar, PoseMLP, PosEncMLP, PoseSiren):
        assert set(cls.spec.presets) == {"smoke", "cpu", "paper", "official"}
        for preset in cls.spec.presets.values():
            cls(**preset)  # constructs without error
    paper = MetaAvatar.spec.presets["paper"]  # the supplementary's values
    assert (paper["static_outer_lr"], paper["static_inner_lr"], paper["static_inner_steps"], paper["static_batch"],
            paper["static_iterations"]) == (1e-5, 1e-4, 24, 3, 160_000)
    assert (paper["outer_lr"], paper["inner_lr"], paper["inner_steps"], paper["meta_epochs"]) == (1e-6, 1e-6, 24, 50)
    assert (paper["n_surface"], paper["n_off"], paper["finetune_epochs"], paper["reprojection_threshold_m"]) == \
        (5000, 5000, 256, 0.02)
    ablation = PoseSiren.spec.presets["paper"]
    assert (ablation["outer_lr"], ablation["inner_lr"], ablation["meta_epochs"]) == (1e-5, 1e-4, 100)
    with pytest.raises(ValueError, match=r"missing parameter\(s\) \['n_surface'"):
        MetaAvatar(**{k: v for k, v in paper.items() if k != "n_surface"})


def _posed_body_points(frames):
    as_t = lambda a: torch.tensor(a, dtype=torch.float32)[None]  # noqa: E731
    return [(as_t(f.body.vertices), as_t(f.bone_transforms), f) for f in frames]


def test_skinning_networks_learn_weights_and_round_trip_body_vertices(tiny):
    body = AnnyBody(tiny.manifest["body_model"]["topology"])
    weights = tiny.skinning_weights
    train = training_data(tiny, MetaAvatar, 0)
    samples = _skinning_samples(train, 512, 0)
    test_subject = tiny.splits["test_subjects"][0]
    held_out = [tiny.load(r) for r in tiny.split_frames(test_subject, "extrapolation")[:3]]

    def weight_error(model, prior_of=None):
        errors = []
        with torch.no_grad():
            for x, t, f in _posed_body_points(held_out):
                prior = torch.tensor(prior_of(f)(f.body.vertices), dtype=torch.float32)[None] if prior_of else None
                errors.append((model.inverse(x, t, prior)[0].numpy() - weights).__abs__().sum(1).mean())
        return float(np.mean(errors))

    # from scratch (the paper's setting): the weight error falls well below its initial value
    torch.manual_seed(0)
    scratch = SkinningModel(width=64)
    before = weight_error(scratch)
    train_skinning(scratch, samples, steps=300, lr=1e-3, batch_frames=4, n_points=512)
    assert weight_error(scratch) < 0.85 * before

    # with the body prior (smoke preset): L1 weight error below 0.05 on held-out poses, and
    # canonicalise -> re-pose of posed body vertices within 1 cm
    torch.manual_seed(0)
    model = SkinningModel(width=64, body_prior=True)
    train_skinning(model, samples, steps=30, lr=1e-3, batch_frames=4, n_points=512)
    shape = torch.tensor([tiny.subject(test_subject)["shape"]], dtype=torch.float64)
    rest_v = body.rest_state(shape)[0][0].numpy()
    rest_prior = BodyWeightsPrior(rest_v, tiny.faces, weights)
    assert weight_error(model, lambda f: BodyWeightsPrior(f.body.vertices, tiny.faces, weights)) < 0.05
    with torch.no_grad():
        for x, t, f in _posed_body_points(held_out):
            prior = torch.tensor(BodyWeightsPrior(f.body.vertices, tiny.faces, weights)(f.body.vertices),
                                 dtype=torch.float32)[None]
            canonical, dist = model.reprojection_distance(x, t, prior=prior, canonical_prior=rest_prior.of_tensor)
            assert np.linalg.norm(canonical[0].numpy() - rest_v, axis=1).max() < 0.01
            assert dist.max() < 0.01
    with pytest.raises(ValueError, match="body-prior"):
        model.canonicalize(x, t)


def test_fit_keeps_reprojecting_depth_points_and_names_frames_without_any(tiny):
    # the ablations have no Alg. 1: an unknown key would be refused
    params = {**PosEncMLP.spec.presets["smoke"], **{k: v for k, v in TINY_TRAINING.items() if k != "static_iterations"}}
    method = PosEncMLP(**params)
    train = training_data(tiny, PosEncMLP, 0)
    method.prepare(train)
    subject = train.subjects[0]
    method.fit(subject)
    assert method.kept_share > 0.95  # real depth points of a clothed body re-project within 2 cm
    strict = PosEncMLP(**{**params, "reprojection_threshold_m": -1.0})
    strict.load_prepared_state(method.prepared_state())
    with pytest.raises(ValueError, match="no depth point that re-projects"):
        strict.fit(subject)
    from dataclasses import replace

    with pytest.raises(ValueError, match="without depth_points"):
        method.fit(replace(subject, frames=tuple(replace(f, depth_points=None) for f in subject.frames)))


def test_siren_first_layer_fan_in_sets_the_bound_of_the_point_columns():
    smoke = PoseSiren.spec.presets["smoke"]
    torch.manual_seed(0)
    faithful = PoseSiren(**{**smoke, "first_layer_fan_in": "all"}).build().layers[0].weight.detach()
    point = PoseSiren(**{**smoke, "first_layer_fan_in": "point"}).build().layers[0].weight.detach()
    assert faithful.shape == point.shape == (smoke["sdf_width"], 3 + 92)
    assert faithful.abs().max() <= 1 / 95  # SIREN's 1/n over every input
    assert 1 / 95 < point[:, :3].abs().max() <= 1 / 3 and point[:, 3:].abs().max() <= 1 / 95
    with pytest.raises(ValueError, match="first_layer_fan_in"):  # named when constructed, not at prepare
        PoseSiren(**{**smoke, "first_layer_fan_in": "xyz"})
