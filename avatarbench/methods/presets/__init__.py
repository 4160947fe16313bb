"""Hyperparameter presets of method families, one YAML file each (package data)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["load_presets"]


def load_presets(family: str, method: str) -> dict[str, dict[str, Any]]:
    """The presets (name -> constructor parameters) of ``method`` in ``<family>.yaml``."""
    import yaml

    path = Path(__file__).parent / f"{family}.yaml"
    with open(path) as f:
        data = yaml.safe_load(f)
    if method not in data:
        raise KeyError(f"{path.name}: no presets for method {method!r}; it has {', '.join(data)}")
    return {k: dict(v) for k, v in data[method].items()}
