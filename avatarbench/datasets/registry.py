"""Datasets by name: what a suite's ``dataset: {name: ..., ...}`` opens.

``synthetic-cape`` generates (or reuses) the open synthetic data; ``cape`` reads CAPE where the
user keeps it, with the user's SMPL-layout model file. A dataset's `locator` opens it again in a
worker process or for rescoring (`reopen_dataset`).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from avatarbench.datasets.dataset import Dataset
from avatarbench.datasets.errors import DatasetError

__all__ = ["DATASET_OPTIONS", "check_dataset_spec", "open_dataset", "reopen_dataset"]

# the keys a suite's dataset entry may hold, by dataset name (required keys first)
DATASET_OPTIONS: dict[str, dict[str, tuple[str, ...]]] = {
    "synthetic-cape": {"required": (), "optional": ("preset", "seed", "overrides")},
    "cape": {"required": ("root", "smpl_model", "train_subjects", "test_subjects", "finetune_actions",
                          "test_actions", "interpolation_every"),
             "optional": ("interpolation_offset", "minimal_shapes", "betas")},
}
_PATH_KEYS = ("root", "smpl_model", "minimal_shapes")


def check_dataset_spec(spec: Any, where: str = "suite") -> dict:
    """``spec`` (a suite's dataset entry) checked: a known name, no unknown or missing keys."""
    if not isinstance(spec, dict) or "name" not in spec:
        raise DatasetError(f"{where}: dataset must be a mapping with a name ({', '.join(DATASET_OPTIONS)})")
    name = spec["name"]
    if name not in DATASET_OPTIONS:
        raise DatasetError(f"{where}: unknown dataset {name!r}; datasets: {', '.join(DATASET_OPTIONS)}")
    opts = DATASET_OPTIONS[name]
    unknown = sorted(set(spec) - {"name", *opts["required"], *opts["optional"]})
    if unknown:
        raise DatasetError(f"{where}: dataset {name!r} has unknown key(s) {unknown}; it takes "
                           f"{', '.join(opts['required'] + opts['optional'])}")
    missing = [k for k in opts["required"] if k not in spec]
    if missing:
        raise DatasetError(f"{where}: dataset {name!r} needs key(s) {missing}")
    return dict(spec)


def _path(value: Any, base_dir: Path | None) -> Path:
    path = Path(os.path.expandvars(str(value))).expanduser()
    return path if path.is_absolute() or base_dir is None else base_dir / path


def open_dataset(spec: dict, *, data_dir: str | Path | None = None, base_dir: str | Path | None = None,
                 progress: bool = True) -> Dataset:
    """The dataset a suite names. ``data_dir`` is where synthetic data are generated;
    relative paths of a ``cape`` entry are taken from ``base_dir`` (the suite file's folder),
    and ``$VARS`` / ``~`` in them are expanded."""
    spec = check_dataset_spec(spec)
    if spec["name"] == "synthetic-cape":
        from avatarbench.datasets.synthetic import SyntheticCape, synthesize

        return SyntheticCape(synthesize(spec.get("preset", "smoke"), seed=int(spec.get("seed", 0)),
                                        data_dir=data_dir, overrides=spec.get("overrides"), progress=progress))
    from avatarbench.datasets.cape import CapeDataset

    base = Path(base_dir) if base_dir is not None else None
    options = {k: (_path(v, base) if k in _PATH_KEYS else v) for k, v in spec.items() if k != "name"}
    return CapeDataset(**options)


def reopen_dataset(locator: dict) -> Dataset:
    """The dataset a `Dataset.locator` describes (paths in it are absolute)."""
    name = locator.get("name")
    if name == "synthetic-cape":
        from avatarbench.datasets.synthetic import SyntheticCape

        return SyntheticCape(locator["path"])
    if name == "cape":
        from avatarbench.datasets.cape import CapeDataset

        return CapeDataset(**{k: v for k, v in locator.items() if k != "name"})
    raise DatasetError(f"unknown dataset {name!r} in a stored locator; datasets: {', '.join(DATASET_OPTIONS)}")
