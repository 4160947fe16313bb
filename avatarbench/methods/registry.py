"""Method discovery: a lazy ``"module:Class"`` table of built-in methods plus the entry-point
group ``avatarbench.methods`` for third-party packages. Listing imports no method module
beyond the ones asked for; built-in adapters import torch only when they run."""
from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from avatarbench.methods.base import Method

__all__ = ["BUILTIN_METHODS", "ENTRY_POINT_GROUP", "method_table", "get_method", "MethodNotFound"]

ENTRY_POINT_GROUP = "avatarbench.methods"

BUILTIN_METHODS: dict[str, str] = {
    "body-lbs": "avatarbench.methods.body_lbs:BodyLBS",
    "nearest-frame": "avatarbench.methods.nearest_frame:NearestFrame",
    "gt-oracle": "avatarbench.methods.gt_oracle:GroundTruthOracle",
    "gt-remeshed": "avatarbench.methods.gt_remeshed:GroundTruthRemeshed",
    "metaavatar": "avatarbench.methods.metaavatar:MetaAvatar",
    "mlp": "avatarbench.methods.ablations:PoseMLP",
    "posenc": "avatarbench.methods.ablations:PosEncMLP",
    "siren": "avatarbench.methods.ablations:PoseSiren",
    "nasa": "avatarbench.methods.nasa:NASA",
    "leap": "avatarbench.methods.leap:LEAP",
    "scanimate": "avatarbench.methods.scanimate:SCANimate",
    "snarf": "avatarbench.methods.snarf:SNARF",
    "lvd": "avatarbench.methods.lvd:LVD",
    "chamfer-fit": "avatarbench.methods.chamfer_fit:ChamferFit",
    "lvd-image": "avatarbench.methods.lvd_image:LVDImage",
    "param-regressor": "avatarbench.methods.param_regressor:ParamRegressor",
    "mean-body": "avatarbench.methods.mean_body:MeanBody",
}


class MethodNotFound(KeyError):
    pass


def method_table() -> dict[str, str]:
    """Every known method name -> ``"module:Class"`` (built-ins, then entry points)."""
    table = dict(BUILTIN_METHODS)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        table.setdefault(ep.name, ep.value)
    return table


def get_method(name: str) -> type[Method]:
    """The adapter class registered under ``name``."""
    table = method_table()
    if name not in table:
        import difflib

        close = difflib.get_close_matches(name, table, n=3, cutoff=0.6)
        hint = f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""
        raise MethodNotFound(f"unknown method {name!r}{hint}; known: {', '.join(sorted(table))}")
    module, _, attr = table[name].partition(":")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except Exception as exc:  # a missing module, or a class its definition-time checks refuse
        raise MethodNotFound(f"method {name!r}: cannot load {table[name]} ({type(exc).__name__}: {exc})") from exc
    if not (isinstance(cls, type) and issubclass(cls, Method)):
        raise MethodNotFound(f"method {name!r}: {table[name]} is not an avatarbench Method")
    return cls
