"""Typed method parameters: one frozen dataclass per method family.

A method declares its parameters as a dataclass whose every field is a `training` key (read by
`Method.prepare` or anything it calls, so it changes the checkpoint) or an `inference` key
(read only by `fit` / `predict`: changing it reuses the checkpoint)::

    @parameters
    class GrownParameters:
        scale: float = inference(1.02)      # factor about the body's centre
        width: int = training()             # required: no default

    class Grown(Method):
        Parameters = GrownParameters

``Method.__init__(seed, device, **params)`` builds ``self.params`` (an instance, attribute
access) through `build_params`, which names unknown, missing and wrongly typed keys;
`resolve_params` does the same for a suite's preset plus overrides and returns every value,
defaults included (the harness hashes them into the cell key). Types: ``int``, ``float`` (an
``int`` is accepted), ``str``, ``bool`` (never an ``int``), ``Literal[...]``, ``tuple[...]``
(a list is accepted, as YAML gives lists), ``list[...]`` and ``X | None``.
"""
from __future__ import annotations

import dataclasses
import difflib
import numbers
import sys
import types
import typing
from dataclasses import MISSING
from typing import Any, Literal, Mapping, Union, get_args, get_origin

__all__ = ["ParameterError", "parameters", "training", "inference", "TRAINING", "INFERENCE", "NoParameters",
           "check_parameters_class", "parameter_types", "training_keys", "inference_keys", "build_params",
           "resolve_params", "ExtractionParameters", "EXTRACTION_KEYS", "owns_extraction", "schedule_keys",
           "scale_schedule", "PriorParameters", "PRIOR_KEYS", "learns_skinning"]

TRAINING, INFERENCE = "training", "inference"
_KIND = "avatarbench.kind"  # the field metadata key holding TRAINING or INFERENCE
_SCHEDULE = "avatarbench.schedule"  # the field metadata key marking a length of the optimisation schedule

if sys.version_info >= (3, 11):
    from typing import dataclass_transform
else:  # Python 3.10: type checkers then see a plain class decorator
    def dataclass_transform(**_kwargs):
        return lambda f: f


class ParameterError(ValueError):
    """A method's parameters are unknown, missing, of the wrong type or inconsistent."""


def _field(kind: str, default: Any, schedule: bool) -> Any:
    if isinstance(default, (list, dict, set)):
        raise TypeError(f"a {kind} parameter's default must be immutable (a tuple, not a {type(default).__name__})")
    return dataclasses.field(default=default, metadata={_KIND: kind, _SCHEDULE: schedule})


def training(default: Any = MISSING, *, schedule: bool = False) -> Any:
    """A parameter that `prepare` (or anything it calls) reads: it changes the prepared
    checkpoint. Without ``default`` the key is required. ``schedule=True`` marks a length of
    the optimisation (steps, epochs, iterations; learning-rate milestones are fractions of it),
    which a suite's ``compute`` factor scales (`scale_schedule`)."""
    return _field(TRAINING, default, schedule)


def inference(default: Any = MISSING, *, schedule: bool = False) -> Any:
    """A parameter that only `fit` / `predict` read: changing it reuses the prepared
    checkpoint. Without ``default`` the key is required. ``schedule``: as for `training`."""
    return _field(INFERENCE, default, schedule)


@dataclass_transform(kw_only_default=True, frozen_default=True, field_specifiers=(training, inference))
def parameters(cls: type) -> type:
    """Class decorator: ``cls`` as a frozen, keyword-only dataclass, checked by
    `check_parameters_class` (every field a `training` or `inference` key of a supported type).
    Keyword-only, so a subclass may add required keys after inherited defaults."""
    out = dataclasses.dataclass(frozen=True, kw_only=True)(cls)
    check_parameters_class(out)
    return out


# ----- types --------------------------------------------------------------------------------

_LEAVES = (int, float, str, bool, type(None))


def _check_supported(tp: Any, where: str) -> None:
    origin = get_origin(tp)
    if tp is Any or tp in _LEAVES or origin is Literal:
        return
    if origin in (tuple, list, Union, types.UnionType):
        for arg in get_args(tp):
            if arg is not Ellipsis:
                _check_supported(arg, where)
        return
    raise TypeError(f"{where}: parameter type {_type_name(tp)} is not supported; use int, float, str, bool, "
                    "Literal[...], tuple[...], list[...] or X | None")


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if tp is type(None):
        return "None"
    if isinstance(tp, type) and not get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


class _Mismatch(Exception):
    pass


def _convert(value: Any, tp: Any) -> Any:
    """``value`` as type ``tp`` (an int as a float, a list as a tuple), or `_Mismatch`."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        for allowed in get_args(tp):  # by type too: True is not 1
            if type(value) is type(allowed) and value == allowed:
                return allowed
        raise _Mismatch
    if origin in (Union, types.UnionType):
        for arg in get_args(tp):
            try:
                return _convert(value, arg)
            except _Mismatch:
                pass
        raise _Mismatch
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        args = get_args(tp)
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            items = [_convert(v, args[0]) for v in value] if args else list(value)
        else:
            if len(value) != len(args):
                raise _Mismatch
            items = [_convert(v, a) for v, a in zip(value, args)]
        return tuple(items) if origin is tuple else items
    if tp is type(None):
        if value is None:
            return None
        raise _Mismatch
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if isinstance(value, bool):  # bool subclasses int, but True is no count
        raise _Mismatch
    if tp is int and isinstance(value, numbers.Integral):
        return int(value)
    if tp is float and isinstance(value, numbers.Real):
        return float(value)
    if tp is str and isinstance(value, str):
        return value
    raise _Mismatch


# ----- the dataclass --------------------------------------------------------------------------

def parameter_types(cls: type) -> dict[str, Any]:
    """Field name -> resolved type of a parameters dataclass (string annotations evaluated)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def check_parameters_class(cls: type) -> None:
    """Raise TypeError unless ``cls`` is a frozen dataclass whose every field is marked
    `training` or `inference`, has a supported type and a default of that type."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"Parameters must be a dataclass (decorate it with avatarbench.methods.params.parameters), "
                        f"got {cls!r}")
    if not cls.__dataclass_params__.frozen:  # a method must not change its configuration
        raise TypeError(f"{cls.__qualname__}: a parameters dataclass must be frozen (decorate it with "
                        "avatarbench.methods.params.parameters)")
    try:
        hints = parameter_types(cls)
    except Exception as exc:  # an annotation naming something not imported
        raise TypeError(f"{cls.__qualname__}: cannot resolve the parameter types ({exc})") from None
    for f in dataclasses.fields(cls):
        where = f"{cls.__qualname__}.{f.name}"
        if f.metadata.get(_KIND) not in (TRAINING, INFERENCE):
            raise TypeError(f"{where}: declare it with training(...) or inference(...) from "
                            "avatarbench.methods.params, so the harness knows whether it changes the checkpoint")
        _check_supported(hints[f.name], where)
        if f.default is not MISSING:
            try:
                _convert(f.default, hints[f.name])
            except _Mismatch:
                raise TypeError(f"{where}: default {f.default!r} is not {_type_name(hints[f.name])}") from None


@parameters
class NoParameters:
    """The parameters of a method that takes none."""


def _keys(cls: type, kind: str) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get(_KIND) == kind)


def training_keys(cls: type) -> tuple[str, ...]:
    """The training keys of a parameters dataclass (or of a method class's ``Parameters``), in
    declaration order."""
    return _keys(getattr(cls, "Parameters", cls), TRAINING)


def inference_keys(cls: type) -> tuple[str, ...]:
    """The inference keys of a parameters dataclass (or of a method class's ``Parameters``)."""
    return _keys(getattr(cls, "Parameters", cls), INFERENCE)


def schedule_keys(cls: type) -> tuple[str, ...]:
    """The keys of a parameters dataclass (or of a method class's ``Parameters``) declared with
    ``schedule=True``: the lengths of its optimisation, which `scale_schedule` scales."""
    return tuple(f.name for f in dataclasses.fields(getattr(cls, "Parameters", cls)) if f.metadata.get(_SCHEDULE))


def scale_schedule(method_cls: type, values: Mapping[str, Any], factor: float) -> dict[str, Any]:
    """``values`` (a method's parameters) with every schedule key (`schedule_keys`) times
    ``factor``: the whole optimisation longer or shorter, every stage alike, and the
    learning-rate milestones with it (methods place them at fractions of each stage). An
    integer count is rounded and kept at 1 or more (0 stays 0: a stage that is off stays off);
    None (no such stage) stays None."""
    if not (isinstance(factor, numbers.Real) and not isinstance(factor, bool) and factor > 0):
        raise ParameterError(f"{_method_name(method_cls)}: the compute factor must be a positive number, "
                             f"got {factor!r}")
    out = dict(values)
    if factor == 1:
        return out
    types_ = parameter_types(getattr(method_cls, "Parameters", NoParameters))
    for key in schedule_keys(method_cls):
        value = out.get(key)
        if value is None or isinstance(value, bool) or not isinstance(value, numbers.Real):
            continue
        if int in _leaf_types(types_[key]):  # a count of steps, epochs or iterations
            out[key] = 0 if value == 0 else max(1, round(value * factor))
        else:  # a fractional count (epochs of a float key)
            out[key] = float(value) * factor
    return out


def _leaf_types(tp: Any) -> set:
    """The leaf types of ``X | None`` style annotations (``int | None`` -> {int, NoneType})."""
    if get_origin(tp) in (Union, types.UnionType):
        return set().union(*(_leaf_types(a) for a in get_args(tp)))
    return {tp}


def _method_name(method_cls: type) -> str:
    spec = getattr(method_cls, "spec", None)
    return getattr(spec, "name", None) or method_cls.__name__


def build_params(method_cls: type, params: Mapping[str, Any], *, where: str = "") -> Any:
    """``method_cls.Parameters`` built from ``params``: raises `ParameterError` naming an
    unknown key (with the known ones and a close match), the missing required keys (and the
    presets to start from) or a key of the wrong type (expected and given). ``where`` (e.g.
    ``"preset 'smoke'"``) is added to the messages."""
    cls = getattr(method_cls, "Parameters", NoParameters)
    name = _method_name(method_cls) + (f" ({where})" if where else "")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in params if k not in fields]
    if unknown:
        if not fields:
            raise ParameterError(f"{name}: takes no parameters, got {sorted(unknown)}; declare them in a Parameters "
                                 "dataclass (avatarbench.methods.params)")
        hints = []
        for k in unknown:
            close = difflib.get_close_matches(k, list(fields), n=1)
            hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise ParameterError(f"{name}: unknown parameter(s) {', '.join(hints)}; known: {', '.join(sorted(fields))}")
    missing = [k for k, f in fields.items() if k not in params and f.default is MISSING]
    if missing:
        presets = sorted(getattr(getattr(method_cls, "spec", None), "presets", None) or ())
        raise ParameterError(f"{name}: missing parameter(s) {missing}; start from a preset ({', '.join(presets)})")
    types_ = parameter_types(cls)
    values = {}
    for k, v in params.items():
        tp = types_[k]
        try:
            values[k] = _convert(v, tp)
        except _Mismatch:
            if get_origin(tp) is Literal:
                raise ParameterError(f"{name}: {k} must be {_type_name(tp)}, got {v!r}") from None
            raise ParameterError(f"{name}: parameter {k!r} must be {_type_name(tp)}, got "
                                 f"{type(v).__name__} {v!r}") from None
    try:
        return cls(**values)
    except ValueError as exc:  # a constraint across keys, checked by the dataclass's __post_init__
        raise ParameterError(f"{name}: {exc}") from None


def resolve_params(method_cls: type, preset: str, overrides: Mapping[str, Any] | None = None, *,
                   extraction: Mapping[str, Any] | None = None, priors: Mapping[str, Any] | None = None,
                   compute: float = 1.0) -> dict[str, Any]:
    """A suite's parameters of a method: preset ``preset`` of ``method_cls.spec.presets`` with
    ``overrides`` on top, validated as `build_params` does. Returns every parameter's value,
    the declared defaults included (tuples as lists, as YAML writes them): a cell key hashed
    from them changes when a default does, so a changed default is never a stored result.

    The harness owns two groups of keys, which neither the preset nor ``overrides`` may set, so
    that every method of a suite gets them alike: ``extraction`` (the suite's `extraction:`,
    keys of `ExtractionParameters`) for a method whose surface it extracts (`owns_extraction`),
    and ``priors`` (the suite's `priors:`, keys of `PriorParameters`) for a method that learns
    skinning (`learns_skinning`). ``compute`` scales the schedule keys (`scale_schedule`) of the
    merged values, so the returned values are what the method runs."""
    presets = method_cls.spec.presets
    if preset not in presets:
        raise ParameterError(f"method {method_cls.spec.name!r} has no preset {preset!r}; "
                             f"presets: {', '.join(presets)}")
    merged = {**presets[preset], **(overrides or {})}
    for keys, values, owned, block in ((EXTRACTION_KEYS, extraction, owns_extraction, "extraction"),
                                       (PRIOR_KEYS, priors, learns_skinning, "priors")):
        if not owned(method_cls):
            continue
        for where, given in ((f"preset {preset!r}", presets[preset]), ("the suite's params", overrides or {})):
            set_here = sorted(set(given) & set(keys))
            if set_here:
                raise ParameterError(f"method {method_cls.spec.name!r} ({where}): {', '.join(set_here)} belong to the "
                                     f"harness's {block}; set them in the suite's `{block}:`, which every method of "
                                     "the suite shares")
        merged.update(values or {})
    defaults = {f.name: f.default for f in dataclasses.fields(getattr(method_cls, "Parameters", NoParameters))
                if f.default is not MISSING}
    scheduled = schedule_keys(method_cls)  # their defaults are scaled too
    merged = {**{k: v for k, v in defaults.items() if k in scheduled}, **merged}
    merged = scale_schedule(method_cls, merged, compute)
    built = build_params(method_cls, merged, where=f"preset {preset!r}" + (" with the suite's params" if overrides
                                                                          else ""))
    return {f.name: _as_yaml(getattr(built, f.name)) for f in dataclasses.fields(built)}


@parameters
class ExtractionParameters:
    """The mesh extraction of an implicit-surface method, which the harness owns so that every
    method's mesh has the same resolution: a suite's `extraction:` sets these keys for all its
    implicit methods (presets may not), and the values here are the default.

    ``spacing_cm``: the side of the grid's cubic cells in world units (the method converts its
    own normalisation); ``components``: ``all`` (every connected component, as the official
    NASA, LEAP and SCANimate code) or ``largest``
    (`avatarbench.methods.nn.extraction.select_components`); ``coarse``: the coarse-to-fine
    factor (the first grid is ``coarse`` times coarser)."""

    spacing_cm: float = inference(1.7)
    components: Literal["all", "largest"] = inference("all")
    coarse: int = inference(4)

    def __post_init__(self):
        if not self.spacing_cm > 0:
            raise ValueError(f"spacing_cm must be positive, got {self.spacing_cm}")
        if self.coarse < 1:
            raise ValueError(f"coarse must be >= 1, got {self.coarse}")

    @property
    def spacing_m(self) -> float:
        return self.spacing_cm / 100.0


EXTRACTION_KEYS = tuple(f.name for f in dataclasses.fields(ExtractionParameters))


@parameters
class PriorParameters:
    """The priors the harness gives every method that learns skinning weights, so that no
    method is ahead because of a prior the others lack: a suite's `priors:` sets these keys for
    all of them (presets may not), and the values here are the default.

    ``skinning_body_prior``: the skinning networks learn a correction of the weights of the
    closest point on the body model's surface (`avatarbench.methods.nn.skinning.BodyWeightsPrior`,
    softmax(network + log prior), the last layer zero at the start) instead of the weights
    from scratch (False, as the MetaAvatar, LEAP and SCANimate papers)."""

    skinning_body_prior: bool = training(False)


PRIOR_KEYS = tuple(f.name for f in dataclasses.fields(PriorParameters))


def learns_skinning(method_cls: type) -> bool:
    """Whether the harness sets the method's priors (its ``Parameters`` derive from
    `PriorParameters`)."""
    cls = getattr(method_cls, "Parameters", None)
    return isinstance(cls, type) and issubclass(cls, PriorParameters)


def owns_extraction(method_cls: type) -> bool:
    """Whether the harness sets the method's mesh extraction (its ``Parameters`` derive from
    `ExtractionParameters`)."""
    cls = getattr(method_cls, "Parameters", None)
    return isinstance(cls, type) and issubclass(cls, ExtractionParameters)


def _as_yaml(value: Any) -> Any:
    return [_as_yaml(v) for v in value] if isinstance(value, (tuple, list)) else value
