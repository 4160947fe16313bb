"""Typed method specs and parameters: what is checked when a method is defined, when it is
constructed and when a suite resolves its presets; which keys are training keys; and that a
checkpoint is reused when only inference keys change."""
import dataclasses
from dataclasses import replace
from typing import Literal

import pytest

from avatarbench.methods.base import Method, MethodSpec
from avatarbench.methods.params import (ParameterError, build_params, inference, inference_keys, parameters,
                                        resolve_params, training, training_keys)
from avatarbench.methods.registry import BUILTIN_METHODS, get_method


# ----- MethodSpec --------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, message", [
    ({"task": "avatr"}, "method 'm': task 'avatr' is not one of avatar, registration, image"),
    ({"status": "done"}, "status 'done' is not one of complete, partial, reference"),
    ({"inputs": ("depth", "normals")}, "input 'normals' is not one of depth, scan, image, gt_pose"),
    ({"inputs": "depth"}, r"inputs is a tuple of names, got the string 'depth' \(write inputs=\('depth',\)\)"),
    ({"task": "registration"}, "task 'registration' needs input 'scan'"),
    ({"task": "image", "inputs": ("scan",)}, "task 'image' needs input 'image'"),
    ({"task": "image", "inputs": ("image", "gt_pose")}, "only unranked references"),
    ({"inputs": ("gt_pose",), "ranked": False}, "input 'gt_pose' is for image methods"),
    ({"fits_on": "meshes"}, "fits_on 'meshes' is not one of depth, registered, body, scan, image, ground-truth"),
    ({"fits_on": "depth"}, "fits_on 'depth' needs input 'depth'"),
])
def test_a_bad_spec_is_named_when_defined(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MethodSpec(name="m", title="M", **kwargs)


def test_what_a_method_fits_on_defaults_to_its_task_and_otherwise_to_the_registered_meshes():
    assert MethodSpec(name="m", title="M").fits_on == "registered"  # its frames carry them: the safe claim
    assert MethodSpec(name="m", title="M", task="registration", inputs=("scan",)).fits_on == "scan"
    assert MethodSpec(name="m", title="M", task="image", inputs=("image",)).fits_on == "image"
    assert MethodSpec(name="m", title="M", inputs=("depth",), fits_on="depth").fits_on == "depth"
    assert {name: get_method(name).spec.fits_on for name in ("metaavatar", "leap", "body-lbs", "gt-oracle")} == {
        "metaavatar": "depth", "leap": "registered", "body-lbs": "body", "gt-oracle": "ground-truth"}


def test_specs_of_the_image_methods_have_the_image_task_and_the_split_citation():
    for name in ("lvd-image", "param-regressor", "mean-body"):
        assert get_method(name).spec.task == "image"
    assert get_method("lvd").spec.task == get_method("chamfer-fit").spec.task == "registration"
    spec = get_method("metaavatar").spec
    assert spec.citation == ("Wang, Mihajlovic, Ma, Geiger, Tang. MetaAvatar: Learning Animatable Clothed Human "
                             "Models from Few Depth Images. NeurIPS 2021")
    for name in BUILTIN_METHODS:  # one short sentence each
        description = get_method(name).spec.description
        assert description[0].isupper() and description.endswith(".") and len(description) < 200, name
    assert MethodSpec("m", "M", inputs=["depth"]).inputs == ("depth",)  # a list from a config reads the same
    with pytest.raises(ValueError, match="only unranked references"):
        replace(get_method("mean-body").spec, ranked=True)


# ----- building a method's parameters --------------------------------------------------------

@parameters
class ToyParameters:
    width: int = training()
    lr: float = training(1e-3)
    channels: tuple[int, ...] = training((4, 8))
    mode: Literal["fast", "exact"] = inference("fast")
    verbose: bool = inference(False)
    steps: int | None = inference(None)  # None: width

    def __post_init__(self):
        if self.steps is None:
            object.__setattr__(self, "steps", self.width)
        if self.width < 1:
            raise ValueError(f"width must be positive, got {self.width}")


class Toy(Method):
    spec = MethodSpec(name="toy", title="Toy", presets={"small": {"width": 2}, "big": {"width": 64, "lr": 1}})
    Parameters = ToyParameters


def test_parameters_are_typed_attributes_with_defaults_and_derived_defaults():
    p = Toy(width=3).params
    assert isinstance(p, ToyParameters)
    assert (p.width, p.lr, p.channels, p.mode, p.verbose, p.steps) == (3, 1e-3, (4, 8), "fast", False, 3)
    p = Toy(width=3, lr=1, channels=[1, 2, 3], steps=7).params  # YAML gives an int for 1.0, lists for tuples
    assert type(p.lr) is float and p.lr == 1.0 and p.channels == (1, 2, 3) and p.steps == 7
    with pytest.raises(AttributeError):
        p.width = 4  # frozen: a method cannot change its configuration


@pytest.mark.parametrize("params, message", [
    ({"width": 2, "widht": 3}, r"toy: unknown parameter\(s\) 'widht' \(did you mean 'width'\?\); known: channels, "
                               r"lr, mode, steps, verbose, width"),
    ({}, r"toy: missing parameter\(s\) \['width'\]; start from a preset \(big, small\)"),
    ({"width": "2"}, "toy: parameter 'width' must be int, got str '2'"),
    ({"width": True}, "toy: parameter 'width' must be int, got bool True"),  # a bool is no count
    ({"width": 2.0}, "toy: parameter 'width' must be int, got float 2.0"),
    ({"width": 2, "lr": "1e-3"}, "toy: parameter 'lr' must be float, got str '1e-3'"),  # YAML's 1e-3 is a string
    ({"width": 2, "verbose": 1}, "toy: parameter 'verbose' must be bool, got int 1"),
    ({"width": 2, "channels": [4, "8"]}, r"toy: parameter 'channels' must be tuple\[int, \.\.\.\], got list"),
    ({"width": 2, "steps": "all"}, r"toy: parameter 'steps' must be int \| None, got str 'all'"),
    ({"width": 2, "mode": "slow"}, "toy: mode must be one of 'fast', 'exact', got 'slow'"),
    ({"width": 0}, "toy: width must be positive, got 0"),  # a check across keys, in __post_init__
])
def test_bad_parameters_are_named(params, message):
    with pytest.raises(ParameterError, match=message):
        Toy(**params)


def test_a_method_without_parameters_takes_none():
    cls = get_method("body-lbs")
    assert cls().params == cls.Parameters() and cls.prepare_keys == ()
    with pytest.raises(ParameterError, match=r"body-lbs: takes no parameters, got \['scale'\]"):
        cls(scale=1.0)


# ----- what is checked when a method class is defined ---------------------------------------

def test_a_parameters_class_is_checked_when_defined():
    import dataclasses

    with pytest.raises(TypeError, match=r"Unmarked.width: declare it with training\(...\) or inference\(...\)"):
        @parameters
        class Unmarked:
            width: int = 3
    with pytest.raises(TypeError, match=r"Dicts.table: parameter type dict\[str, int\] is not supported"):
        @parameters
        class Dicts:
            table: dict[str, int] = inference()
    with pytest.raises(TypeError, match=r"Wrong.width: default '3' is not int"):
        @parameters
        class Wrong:
            width: int = training("3")
    with pytest.raises(TypeError, match="default must be immutable"):
        training([1, 2])

    @dataclasses.dataclass(frozen=True)
    class Plain:
        width: int = 3

    with pytest.raises(TypeError, match="Plain.width: declare it"):
        class UsesPlain(Method):
            Parameters = Plain

    @dataclasses.dataclass
    class Mutable:
        width: int = training(3)

    with pytest.raises(TypeError, match="Mutable: a parameters dataclass must be frozen"):
        class UsesMutable(Method):
            Parameters = Mutable
    with pytest.raises(TypeError, match="Parameters must be a dataclass"):
        class UsesDict(Method):
            Parameters = dict
    with pytest.raises(TypeError, match="prepare_keys is derived from Parameters"):
        class HandWritten(Method):
            Parameters = ToyParameters
            prepare_keys = ("width",)


# ----- presets -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(BUILTIN_METHODS))
def test_every_shipped_preset_validates_and_resolves_to_all_its_values(name):
    cls = get_method(name)
    assert cls.spec.presets
    for preset, values in cls.spec.presets.items():
        resolved = resolve_params(cls, preset, {})
        params = build_params(cls, values)
        # every declared key, the defaults included: a changed default is a new cell
        assert set(resolved) == {f.name for f in dataclasses.fields(params)}
        assert all(resolved[k] == v for k, v in values.items())  # the preset's own values as given
        assert build_params(cls, resolved) == params
        for key, value in values.items():  # no value changes on the way in (lists become tuples)
            assert getattr(params, key) == (tuple(value) if isinstance(value, list) else value)
            assert type(getattr(params, key)) is (tuple if isinstance(value, list) else type(value))


def test_resolve_params_merges_the_suites_overrides_and_names_bad_ones():
    lvd = get_method("lvd")
    smoke = lvd.spec.presets["smoke"]
    assert resolve_params(lvd, "smoke", {"width": 64}) == {**resolve_params(lvd, "smoke", {}), "width": 64}
    assert {k: v for k, v in resolve_params(lvd, "smoke", {}).items() if k in smoke} == smoke
    assert resolve_params(lvd, "smoke", {})["fit_target_weight"] == 0.0  # defaults are filled in
    with pytest.raises(ParameterError, match="method 'lvd' has no preset 'smok'; presets: paper, official, cpu, smoke"):
        resolve_params(lvd, "smok", {})
    with pytest.raises(ParameterError, match=r"lvd \(preset 'smoke' with the suite's params\): unknown parameter\(s\) "
                                             r"'epoch' \(did you mean 'epochs'\?\)"):
        resolve_params(lvd, "smoke", {"epoch": 3})
    with pytest.raises(ParameterError, match=r"parameter 'epochs' must be int, got str 'ten'"):
        resolve_params(lvd, "smoke", {"epochs": "ten"})
    with pytest.raises(ParameterError, match="init must be one of 'origin', 'random', 'rest', got 'centre'"):
        resolve_params(lvd, "smoke", {"init": "centre"})
    with pytest.raises(ParameterError, match="image_size 36 must be divisible by 2\\^\\(depth \\+ 1\\) = 8"):
        resolve_params(get_method("lvd-image"), "smoke", {"image_size": 36})


def test_parameter_values_and_defaults_of_the_families():
    meta = get_method("metaavatar")(**get_method("metaavatar").spec.presets["smoke"]).params
    assert meta.meta_batch == meta.finetune_batch == 12  # meta_batch defaults to finetune_batch
    # the body prior is the suite's (`priors:`), off unless a suite turns it on
    assert meta.skinning_body_prior is False and meta.sdf_width == 64 and meta.inner_lr == 1e-5
    mlp = get_method("mlp")(**get_method("mlp").spec.presets["smoke"]).params
    assert (mlp.meta_batch, mlp.activation, mlp.geometric_init) == (3, "softplus", True)
    paper = get_method("posenc")(**get_method("posenc").spec.presets["paper"]).params
    assert (paper.activation, paper.geometric_init, paper.skinning_body_prior) == ("relu", False, False)
    assert get_method("siren")(**get_method("siren").spec.presets["paper"]).params.first_layer_fan_in == "all"
    lvd = get_method("lvd")(**get_method("lvd").spec.presets["cpu"]).params
    assert lvd.fit_target_weight == 0.0 and lvd.encoder_channels == (16, 32, 64, 64) and lvd.fit == "body+d"
    with pytest.raises(ParameterError, match="siren: unknown parameter"):  # SIREN has no activation to set
        get_method("siren")(**{**get_method("siren").spec.presets["smoke"], "activation": "relu"})
    with pytest.raises(ParameterError, match="lvd-image: fit must be one of 'none', 'body', got 'body\\+d'"):
        get_method("lvd-image")(**{**get_method("lvd-image").spec.presets["smoke"], "fit": "body+d"})


# ----- training and inference keys ----------------------------------------------------------

CANONICAL_INFERENCE = {"finetune_epochs", "finetune_lr", "reprojection_threshold_m", "spacing_cm", "components",
                       "coarse", "filtered_points", "extremity_transforms"}
# training-data augmentation and the training points' and Adam's official-code options (issue 18)
AUGMENTATION = {"augment_variants", "augment_pose_noise_rad", "near_points_around", "uniform_extent", "adam_beta1"}
VERTEX_DESCENT_INFERENCE = {"init", "tolerance_m", "max_iterations", "fit", "fit_vertices_steps",
                            "uncertainty_samples", "uncertainty_sigma_m", "spread_inits"}
# both LVD variants: the official absolute clamp and the pose prior are trained, the official fit is not
OFFICIAL_TRAINING = {"clip_absolute", "pose_prior_components"}
OFFICIAL_FIT = {"official_fit_steps", "official_fit_lr", "official_shape_weight"}


def test_training_keys_are_what_prepare_reads():
    for name in ("metaavatar", "mlp", "posenc", "siren"):
        cls = get_method(name)
        assert set(inference_keys(cls)) == CANONICAL_INFERENCE, name
        # finetune_batch is Alg. 2's batch unless meta_batch is given; MetaAvatar's Alg. 2 adapts
        # the pose encoder at pose_lr
        assert {"finetune_batch", "meta_batch", "n_surface", "n_off", "skinning_lr", "sdf_width"} <= set(
            cls.prepare_keys)
    assert "pose_lr" in get_method("metaavatar").prepare_keys
    assert {"activation", "geometric_init"} <= set(get_method("mlp").prepare_keys)
    assert "first_layer_fan_in" in get_method("siren").prepare_keys
    # LVD's variants: the split their hand-written lists had
    assert set(get_method("lvd").prepare_keys) == {
        "grid_resolution", "truncation", "scan_half_size_m", "encoder_channels", "displacement", "width", "epochs",
        "decay_epochs", "batch", "lr", "points_per_scan", "near_surface_share", "near_surface_sigma", "clip_share"
    } | AUGMENTATION | OFFICIAL_TRAINING | {"augment_yaw_step_deg", "voxel_input", "scan_height", "grid_extent",
                                            "network"}
    assert set(inference_keys(get_method("lvd"))) == VERTEX_DESCENT_INFERENCE | OFFICIAL_FIT | {
        "fit_scan_steps", "fit_scan_points", "displacement_steps", "fit_target_weight"}
    assert set(get_method("lvd-image").prepare_keys) == {
        "image_size", "channels", "n_stacks", "depth", "width", "epochs", "decay_epochs", "batch", "lr",
        "points_per_scan", "near_surface_share", "near_surface_sigma", "clip_share", "network", "point_scale"
    } | AUGMENTATION | OFFICIAL_TRAINING
    assert set(inference_keys(get_method("lvd-image"))) == VERTEX_DESCENT_INFERENCE | OFFICIAL_FIT
    regressor = get_method("param-regressor")
    assert set(regressor.prepare_keys) == set(regressor.spec.presets["paper"]) and not inference_keys(regressor)
    assert training_keys(ToyParameters) == Toy.prepare_keys == ("width", "lr", "channels")
    assert Toy(width=2).prepare_keys == Toy.prepare_keys  # the harness reads it on an instance


def test_a_checkpoint_is_reused_when_only_inference_keys_change(tmp_path, monkeypatch):
    from avatarbench.benchmarks import runner
    from avatarbench.methods.base import TrainData
    from avatarbench.methods.metaavatar import MetaAvatar

    events = []

    class Recording(MetaAvatar):  # MetaAvatar's parameters, a prepare that only records
        def prepare(self, train):
            events.append("prepare")

        def prepared_state(self):
            return {}

        def load_prepared_state(self, state):
            events.append("load")

    monkeypatch.setattr(runner, "training_data", lambda *args, **kwargs: TrainData(()))
    smoke = MetaAvatar.spec.presets["smoke"]

    def prepare(**changes):
        params = {**smoke, **changes}
        cell = runner.Cell("metaavatar", "smoke", tuple(sorted(params.items())), "s", "c", 1, 0, "v1", "p")
        runner._prepare(Recording(**params), cell, None, tmp_path, [])
        return events.pop()

    assert prepare() == "prepare"
    assert prepare() == "load"
    assert prepare(spacing_cm=1.0, components="largest", coarse=8, finetune_epochs=2, finetune_lr=1e-4,
                   reprojection_threshold_m=0.05) == "load"
    assert prepare(sdf_width=32) == "prepare"
    assert prepare(finetune_batch=6) == "prepare"  # Alg. 2's batch: MetaAvatar's presets set no meta_batch


def test_a_compute_factor_scales_every_schedule_length_and_nothing_else():
    from avatarbench.methods.params import schedule_keys

    nasa, leap, scanimate, metaavatar = (get_method(n) for n in ("nasa", "leap", "scanimate", "metaavatar"))
    assert schedule_keys(nasa) == ("steps",)
    assert set(schedule_keys(leap)) == {"lbs_steps", "occ_steps", "fit_steps"}
    assert set(schedule_keys(scanimate)) == {"pretrain_epochs", "cycle_epochs", "sdf_epochs"}
    assert {"skinning_steps", "meta_epochs", "finetune_epochs", "static_iterations"} <= set(schedule_keys(metaavatar))
    assert "inner_steps" not in schedule_keys(metaavatar)  # Alg. 2's inner loop is the algorithm, not its length
    for cls in (nasa, leap, scanimate, metaavatar):
        base = resolve_params(cls, "cpu")
        doubled = resolve_params(cls, "cpu", compute=2.0)
        for key, value in base.items():
            if key in schedule_keys(cls):
                assert doubled[key] == (2 * value if isinstance(value, int) else pytest.approx(2 * value)), key
            else:
                assert doubled[key] == value, key  # widths, rates, points, the extraction: unchanged
    # counts round and stay at 1 or more; a stage that is off stays off; fractional epochs stay fractional
    assert resolve_params(nasa, "cpu", compute=1e-6)["steps"] == 1
    assert resolve_params(leap, "cpu", {"bn_recalibration": 0, "fit_steps": 0}, compute=0.5)["fit_steps"] == 0
    assert resolve_params(scanimate, "cpu", compute=0.5)["sdf_epochs"] == pytest.approx(2.8 / 2)
    with pytest.raises(ParameterError, match="compute factor must be a positive number"):
        resolve_params(nasa, "cpu", compute=0)
