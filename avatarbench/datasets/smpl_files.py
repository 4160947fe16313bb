"""Where a user's SMPL model files and CAPE's subject genders are, under the names they ship with.

SMPL comes as ``SMPL_{MALE,FEMALE,NEUTRAL}.pkl`` (smplx's layout, also ``.npz``), as
``basicmodel_{m,f,neutral}_lbs_10_207_0_v1.x.x.pkl`` (the original release and SMPLify) and in
MetaAvatar's ``smpl/<gender>/model.pkl`` (its ``body_models/smpl`` folder). CAPE records each
subject's gender in ``cape_release/misc/subj_genders.pkl``, a Python-2 pickle of
``{subject: "male" | "female"}``. Nothing here is shipped: these read what the user holds.
"""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Mapping

from avatarbench.datasets.errors import DatasetError

__all__ = ["GENDERS", "smpl_model_candidates", "find_smpl_model", "resolve_smpl_models", "read_genders",
           "genders_file_candidates", "find_genders_file"]

GENDERS = ("male", "female", "neutral")
_SHORT = {"male": "m", "female": "f", "neutral": "neutral"}


def smpl_model_candidates(folder: Path, gender: str) -> list[Path]:
    """The file names a ``gender`` model goes by in ``folder``, in the order they are tried."""
    g = gender.upper()
    names = [f"SMPL_{g}.pkl", f"SMPL_{g}.npz", f"smpl/{gender}/model.pkl", f"{gender}/model.pkl",
             f"smpl/SMPL_{g}.pkl", f"models/SMPL_{g}.pkl"]
    out = [folder / n for n in names]
    short = _SHORT[gender]
    # the original release's names differ in case between genders (basicModel_f, basicmodel_m)
    out += sorted(p for p in folder.glob("*.pkl") if p.name.lower().startswith(f"basicmodel_{short}_lbs_"))
    return out


def find_smpl_model(folder: str | Path, gender: str) -> Path:
    """The ``gender`` model file in a folder of SMPL models (see the module docstring); a
    `DatasetError` naming the folder and every name tried when there is none."""
    if gender not in GENDERS:
        raise DatasetError(f"unknown gender {gender!r}; genders: {', '.join(GENDERS)}")
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such folder of SMPL models")
    candidates = smpl_model_candidates(folder, gender)
    for path in candidates:
        if path.is_file():
            return path
    tried = ", ".join(str(p.relative_to(folder)) for p in candidates) or "-"
    raise DatasetError(f"{folder}: no {gender} SMPL model (tried {tried}, basicmodel_{_SHORT[gender]}_lbs_*.pkl)")


def resolve_smpl_models(models: str | Path | Mapping[str, str | Path], genders: set[str]) -> dict[str, Path]:
    """``{gender: model file}`` for each of ``genders``: ``models`` is a folder (each gender's
    file found by `find_smpl_model`) or a mapping of gender to a file or folder."""
    out = {}
    for gender in sorted(genders):
        if isinstance(models, Mapping):
            unknown = sorted(set(models) - set(GENDERS))
            if unknown:
                raise DatasetError(f"smpl_models: unknown gender(s) {unknown}; genders: {', '.join(GENDERS)}")
            if gender not in models:
                raise DatasetError(f"smpl_models: no {gender} model, and subjects of that gender are listed "
                                   f"(smpl_models has {', '.join(sorted(models)) or 'none'})")
            given = Path(models[gender])
        else:
            given = Path(models)
        if given.is_dir():
            out[gender] = find_smpl_model(given, gender)
        elif given.is_file():
            out[gender] = given
        else:
            raise DatasetError(f"{given}: no such SMPL model file or folder ({gender})")
    return out


class _GendersUnpickler(pickle.Unpickler):
    """A genders pickle holds a dict of strings; nothing else is unpickled."""

    def find_class(self, module, name):
        raise DatasetError(f"refusing to unpickle {module}.{name}: a genders file holds only names")


def read_genders(path: str | Path) -> dict[str, str]:
    """``{subject: gender}`` from CAPE's ``subj_genders.pkl`` (Python-2 pickles read with
    latin-1, as CAPE ships them) or from a two-column text file ``<subject> <gender>``;
    genders are lower-cased and must be one of `GENDERS`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such genders file")
    try:
        if path.suffix == ".pkl":
            with open(path, "rb") as fh:
                raw = _GendersUnpickler(fh, encoding="latin1").load()
        else:
            raw = dict(line.split()[:2] for line in path.read_text().splitlines()
                       if line.strip() and not line.lstrip().startswith("#"))
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(f"{path}: cannot read genders ({type(exc).__name__}: {exc})") from exc
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: a genders file maps subjects to genders, got {type(raw).__name__}")
    out = {}
    for subject, gender in raw.items():
        subject = subject.decode() if isinstance(subject, bytes) else str(subject)
        gender = (gender.decode() if isinstance(gender, bytes) else str(gender)).lower()
        if gender not in GENDERS:
            raise DatasetError(f"{path}: subject {subject!r} has gender {gender!r}; genders: {', '.join(GENDERS)}")
        out[subject] = gender
    return out


def genders_file_candidates(root: Path) -> list[Path]:
    """Where CAPE's genders file sits relative to the folder of subject folders: the release's
    ``cape_release/sequences`` (``../misc``) or MetaAvatar's ``${CAPE_ROOT}`` (``cape_release/misc``)."""
    return [root.parent / "misc" / "subj_genders.pkl", root / "cape_release" / "misc" / "subj_genders.pkl"]


def find_genders_file(root: str | Path) -> Path | None:
    """The first of `genders_file_candidates` that exists, else None."""
    return next((p for p in genders_file_candidates(Path(root)) if p.is_file()), None)
