"""Datasets by name: what a suite's ``dataset: {name: ..., ...}`` opens.

``synthetic-cape`` generates (or reuses) the open synthetic data, or with ``source: shipped`` reads
the reference copy the package ships of a preset (`avatarbench.datasets.synthetic.shipped_dataset`:
the same bytes on every machine); ``cape`` reads CAPE where the
user keeps it, with the user's SMPL-layout model file. A dataset's `locator` opens it again in a
worker process or for rescoring (`reopen_dataset`).
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Any

from avatarbench.datasets.dataset import Dataset
from avatarbench.datasets.errors import DatasetError

__all__ = ["DATASET_OPTIONS", "check_dataset_spec", "open_dataset", "reopen_dataset", "dataset_of_run"]

# where synthetic-cape data come from: generated here (reused when the version matches), or
# the copy shipped with the package
SYNTHETIC_SOURCES = ("generated", "shipped")
# the keys a suite's dataset entry may hold, by dataset name (required keys first)
DATASET_OPTIONS: dict[str, dict[str, tuple[str, ...]]] = {
    "synthetic-cape": {"required": (), "optional": ("preset", "seed", "overrides", "source")},
    "cape": {"required": ("root", "train_subjects", "test_subjects"),
             "optional": ("smpl_model", "smpl_models", "genders", "protocol", "finetune_actions", "test_actions",
                          "interpolation_every", "interpolation_offset", "actions", "subsample", "minimal_shapes",
                          "betas")},
}
# options that name files or folders: relative ones are taken from the suite's folder
_PATH_KEYS = ("root", "smpl_model", "smpl_models", "genders", "minimal_shapes")
# the types of the options that have one: (types, as an error names them)
_OPTION_TYPES = {
    **dict.fromkeys(("train_subjects", "test_subjects", "finetune_actions", "test_actions"), ((list,), "a list")),
    **dict.fromkeys(("interpolation_every", "interpolation_offset", "subsample", "seed"), ((int,), "an integer")),
    **dict.fromkeys(("root", "smpl_model", "minimal_shapes", "preset", "source", "protocol"), ((str,), "a string")),
    **dict.fromkeys(("smpl_models", "genders"), ((str, dict), "a path or a mapping")),
    **dict.fromkeys(("betas", "overrides", "actions"), ((dict,), "a mapping")),
}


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
    for key, value in spec.items():
        expected = _OPTION_TYPES.get(key)
        if expected is not None and (not isinstance(value, expected[0]) or isinstance(value, bool)):
            raise DatasetError(f"{where}: dataset {name!r}: {key} must be {expected[1]}, got {value!r}")
    source = spec.get("source", "generated")
    if source not in SYNTHETIC_SOURCES:
        raise DatasetError(f"{where}: dataset {name!r}: source must be one of {', '.join(SYNTHETIC_SOURCES)}, "
                           f"got {source!r}")
    if source == "shipped" and spec.get("overrides"):
        raise DatasetError(f"{where}: dataset {name!r}: shipped data are a preset as it is; overrides need "
                           "source: generated")
    return dict(spec)


def _path(value: Any, base_dir: Path | None) -> Path:
    expanded = os.path.expandvars(str(value))
    if "$" in expanded:  # expandvars leaves an unset variable as it is
        raise DatasetError(f"dataset path {value!r}: environment variable not set")
    path = Path(expanded).expanduser()
    return path if path.is_absolute() or base_dir is None else base_dir / path


def open_dataset(spec: dict, *, data_dir: str | Path | None = None, base_dir: str | Path | None = None,
                 progress: bool = True) -> Dataset:
    """The dataset a suite names. ``data_dir`` is where synthetic data are generated (shipped
    data are read where the package keeps them);
    relative paths of a ``cape`` entry are taken from ``base_dir`` (the suite file's folder),
    and ``$VARS`` / ``~`` in them are expanded."""
    spec = check_dataset_spec(spec)
    if spec["name"] == "synthetic-cape":
        from avatarbench.datasets.synthetic import SyntheticCape, shipped_dataset, synthesize

        if spec.get("source") == "shipped":
            return SyntheticCape(shipped_dataset(spec.get("preset", "smoke"), seed=int(spec.get("seed", 0))))
        return SyntheticCape(synthesize(spec.get("preset", "smoke"), seed=int(spec.get("seed", 0)),
                                        data_dir=data_dir, overrides=spec.get("overrides"), progress=progress))
    from avatarbench.datasets.cape import CapeDataset

    base = Path(base_dir) if base_dir is not None else None
    options = {k: _paths(k, v, base) for k, v in spec.items() if k != "name"}
    return CapeDataset(**options)


def _paths(key: str, value: Any, base: Path | None) -> Any:
    """A ``cape`` option with its paths resolved (`_path`): a path key's string, or the values
    of ``smpl_models: {male: ..., ...}``; ``minimal_shapes: mean`` and a genders mapping are
    not paths."""
    if key not in _PATH_KEYS or (key == "minimal_shapes" and value == "mean") or \
            (key == "genders" and isinstance(value, dict)):
        return value
    if isinstance(value, dict):
        return {k: _path(v, base) for k, v in value.items()}
    return _path(value, base)


def reopen_dataset(locator: dict, *, expect_version: str | None = None) -> Dataset:
    """The dataset a `Dataset.locator` describes (paths in it are absolute). With
    ``expect_version``, data that changed since (another version) are an error, so nothing is
    scored against other ground truth under an old cell key."""
    import json

    name = locator.get("name")
    dataset = _opened(json.dumps(locator, sort_keys=True))
    if expect_version is not None and dataset.version != expect_version:
        raise DatasetError(f"{name} at {locator.get('path', locator.get('root'))}: version {dataset.version}, "
                           f"expected {expect_version}: the data changed since the cell was made")
    return dataset


@lru_cache(maxsize=4)
def _opened(locator_json: str) -> Dataset:
    """One open dataset per locator and process: the cells of a run, a rescore and the site's
    thumbnails share it (a CAPE version hash reads the model and lists every frame file)."""
    import json

    locator = json.loads(locator_json)
    name = locator.get("name")
    if name == "synthetic-cape":
        from avatarbench.datasets.synthetic import SyntheticCape

        return SyntheticCape(locator["path"])
    if name == "cape":
        from avatarbench.datasets.cape import CapeDataset

        return CapeDataset(**{k: v for k, v in locator.items() if k != "name"})
    raise DatasetError(f"unknown dataset {name!r} in a stored locator; datasets: {', '.join(DATASET_OPTIONS)}")


def dataset_of_run(run) -> Dataset:
    """The dataset a stored runs row was scored on (its ``dataset_locator``; runs stored before
    locators name a synthetic-cape folder), checked against the row's dataset version."""
    import json

    locator = run.get("dataset_locator")
    locator = json.loads(locator) if isinstance(locator, str) and locator else \
        {"name": "synthetic-cape", "path": run["dataset_path"]}
    version = run.get("dataset_version")
    return reopen_dataset(locator, expect_version=version if isinstance(version, str) else None)
