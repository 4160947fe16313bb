"""Reader for CAPE-style data that a user holds (avatarbench ships none).

CAPE keeps one npz per frame, ``<root>/<subject>/<sequence>/<sequence>.<frame:06d>.npz``, with
``pose`` (72,) SMPL axis-angle, ``transl`` (3,) and the clothed mesh as ``v_posed`` (6890, 3)
and/or ``v_cano``: the clothed template in the canonical pose without SMPL's pose blend shapes,
so that ``v_posed = LBS(v_cano + posedirs term of the pose) + transl`` (SMPL's own posing, which
MetaAvatar's ``preprocess/cape_lite.py`` applies to it). Faces, skinning and blend shapes come
from the user's own SMPL model files through `SMPLBody`. `CapeDataset` runs suites on such a
folder (``dataset: {name: cape, root: ..., smpl_models: ...}``).
"""
from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import ClassVar, Iterator

import numpy as np
import torch

from avatarbench.datasets.augmentation import unskin
from avatarbench.datasets.body import BodyModel
from avatarbench.datasets.dataset import Dataset, FrameRef, SplitProtocol
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.frame import Frame
from avatarbench.datasets.lbs_numpy import skin_numpy
from avatarbench.geometry import Mesh

__all__ = ["CapeDataset", "cape_inventory", "read_cape_sequence", "read_cape_frame", "cape_frame_files",
           "split_sequence_name", "minimal_shape_candidates"]

_FRAME_RE = re.compile(r"\.(\d+)\.npz$")


def cape_frame_files(sequence_dir: str | Path) -> list[Path]:
    """The frame files of a CAPE sequence folder, in frame order."""
    folder = Path(sequence_dir)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such CAPE sequence folder")
    files = sorted((p for p in folder.glob("*.npz") if _FRAME_RE.search(p.name)),
                   key=lambda p: int(_FRAME_RE.search(p.name).group(1)))
    if not files:
        raise DatasetError(f"{folder}: no CAPE frame files (<sequence>.<frame>.npz)")
    return files


def read_cape_frame(path: str | Path, body: BodyModel, shape: torch.Tensor, *, subject: str, cloth_type: str,
                    action: str) -> Frame:
    """Read one CAPE frame file (see `read_cape_sequence`)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such CAPE frame file")
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            if "pose" not in keys or "transl" not in keys or not keys & {"v_posed", "v_cano"}:
                raise DatasetError(f"{path}: a CAPE frame needs pose, transl and v_posed or v_cano; has {sorted(keys)}")
            pose = np.asarray(z["pose"], dtype=np.float64).reshape(-1)
            transl = np.asarray(z["transl"], dtype=np.float64).reshape(3)
            v_posed = np.asarray(z["v_posed"], dtype=np.float64) if "v_posed" in keys else None
            v_cano = np.asarray(z["v_cano"], dtype=np.float64) if "v_cano" in keys else None
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(f"{path}: cannot read CAPE frame ({type(exc).__name__}: {exc})") from exc
    if pose.shape != (72,):
        raise DatasetError(f"{path}: pose must have 72 values (24 x 3 axis-angle), has {pose.shape[0]}")
    for name, v in (("v_posed", v_posed), ("v_cano", v_cano)):
        if v is not None and v.shape != (body.n_vertices, 3):
            raise DatasetError(f"{path}: {name} has shape {v.shape}, the body model has {body.n_vertices} vertices")
    posed = body.pose(shape, torch.as_tensor(pose.reshape(1, 24, 3)), torch.as_tensor(transl)[None])
    transforms = posed.bone_transforms[0].numpy()
    # CAPE poses a clothed template as SMPL poses its own: LBS(v_cano + pose blend shapes) + transl
    offsets = body.pose_offsets(shape, pose.reshape(24, 3))
    if v_cano is not None:
        canonical = v_cano if offsets is None else v_cano + offsets
    if v_posed is None:
        v_posed = skin_numpy(canonical, body.skinning_weights, transforms)
    if v_cano is None:
        canonical = unskin(v_posed, body.skinning_weights, transforms)
    index = int(_FRAME_RE.search(path.name).group(1))
    name = f"{subject}/{action}/{index}"
    return Frame(
        subject, cloth_type, action, index,
        clothed=Mesh(v_posed, body.faces, name=f"{name} clothed"),
        body=Mesh(posed.vertices[0].numpy(), body.faces, name=f"{name} body"),
        canonical=Mesh(canonical, body.faces, name=f"{name} canonical"),
        pose=pose.reshape(24, 3), transl=transl, bone_transforms=transforms,
        joints=posed.joints[0].numpy(), pose_offsets=offsets,
    )


def read_cape_sequence(sequence_dir: str | Path, body: BodyModel, shape: torch.Tensor | None = None,
                       *, cloth_type: str = "unknown") -> list[Frame]:
    """Read a CAPE sequence folder into frames.

    The body is posed by ``body`` (an `SMPLBody`, or any 24-part model of the same topology)
    with ``shape`` and each frame's pose. The frame's canonical mesh is ``v_cano`` plus the
    body's pose blend shapes of the frame's pose (`Frame.canonical`: what plain skinning maps to
    the posed mesh), or, without ``v_cano``, ``v_posed`` unposed by inverting the blended bone
    transforms; ``v_posed``, when missing, is that canonical mesh skinned.
    """
    folder = Path(sequence_dir)
    shape = body.default_shape() if shape is None else torch.as_tensor(shape, dtype=torch.float64).reshape(1, -1)
    return [read_cape_frame(path, body, shape, subject=folder.parent.name, cloth_type=cloth_type, action=folder.name)
            for path in cape_frame_files(folder)]


def split_sequence_name(sequence: str) -> tuple[str, str]:
    """CAPE names a sequence ``<cloth type>_<action>`` (``longshort_ATUsquat``): (cloth type,
    action); a name without an underscore is action of cloth type ``unknown``."""
    cloth, sep, action = sequence.partition("_")
    return (cloth, action) if sep and action else ("unknown", sequence)


def minimal_shape_candidates(root: Path, subject: str) -> list[Path]:
    """Where a subject's registered minimal shape sits relative to the folder of subject
    folders: CAPE's release (``cape_release/sequences`` -> ``../minimal_body_shape``) and
    MetaAvatar's ``${CAPE_ROOT}`` (``cape_release/minimal_body_shape``)."""
    name = f"{subject}/{subject}_minimal.npy"
    return [root.parent / "minimal_body_shape" / name, root / "cape_release" / "minimal_body_shape" / name]


PROTOCOLS = ("avatarbench", "metaavatar")


class CapeDataset(Dataset):
    """CAPE as the user holds it, read in place.

    Layout: ``<root>/<subject>/<cloth>_<action>/<cloth>_<action>.<frame:06d>.npz`` (CAPE's
    ``cape_release/sequences`` folder, or MetaAvatar's ``${CAPE_ROOT}``).

    Body models: one SMPL-layout file for every subject (``smpl_model``), or gendered models
    (``smpl_models``: a folder holding them under their usual names, `find_smpl_model`, or
    ``{male: ..., female: ..., neutral: ...}``) with each subject's gender from ``genders``
    (CAPE's ``subj_genders.pkl``, found next to the release by default, or a mapping). A
    subject is posed, skinned, its joints regressed and its metric part mask taken with its own
    gender's model.

    Minimal shapes: a subject's registered template ``<subject>/<subject>_minimal.npy``, in
    ``minimal_shapes`` or, by default, where CAPE's release or MetaAvatar's layout keeps it
    (`minimal_shape_candidates`); a missing one is an error. ``minimal_shapes: mean`` poses
    subjects without one on the model's template shaped by ``betas[subject]`` (zeros by
    default), which `assumptions` records.

    Splits (``protocol``): ``avatarbench`` (one list of fine-tuning and test actions for every
    subject, interpolation on frame numbers ``t % interpolation_every == interpolation_offset``,
    budgets over every frame; `SplitProtocol`), or ``metaavatar`` (per subject and cloth type
    ``actions``, every ``subsample``-th frame first, interpolation and budgets by list position;
    `MetaAvatarSplit`).

    The version hashes the options, the model files, the genders, the minimal shapes and every
    frame file's name and size (not their bytes: CAPE is tens of gigabytes).
    """

    name: ClassVar[str] = "cape"

    def __init__(self, root: str | Path, smpl_model: str | Path | None = None, *, train_subjects, test_subjects,
                 smpl_models=None, genders=None, protocol: str = "avatarbench", finetune_actions=None,
                 test_actions=None, interpolation_every: int | None = None, interpolation_offset: int | None = None,
                 actions: dict | None = None, subsample: int = 5, minimal_shapes: str | Path | None = None,
                 betas: dict | None = None):
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such CAPE folder (the one holding the subject folders)")
        if protocol not in PROTOCOLS:
            raise DatasetError(f"cape: unknown protocol {protocol!r}; protocols: {', '.join(PROTOCOLS)}")
        train, test = _names("train_subjects", train_subjects), _names("test_subjects", test_subjects)
        self.split_protocol = self._split(protocol, train, test, finetune_actions, test_actions,
                                          interpolation_every, interpolation_offset, actions, subsample)
        subjects = train + test
        self.assumptions: list[str] = []
        self._open_models(smpl_model, smpl_models, genders, subjects)
        self.betas = {str(k): list(v) for k, v in (betas or {}).items()}
        self._paths: dict[FrameRef, Path] = {}
        for subject in subjects:
            folder = self.root / subject
            if not folder.is_dir():
                hint = " (quote subject ids in YAML: '00032', not 00032)" if subject.isdigit() else ""
                raise DatasetError(f"{folder}: no folder for subject {subject!r}{hint}")
            for seq in sorted(p for p in folder.iterdir() if p.is_dir()):
                cloth, action = split_sequence_name(seq.name)
                for path in cape_frame_files(seq):
                    self._paths[FrameRef(subject, cloth, action, int(_FRAME_RE.search(path.name).group(1)))] = path
            if not any(r.subject == subject for r in self._paths):
                raise DatasetError(f"{folder}: subject {subject!r} has no sequences")
        self._refs = sorted(self._paths, key=lambda r: (r.subject, r.cloth_type, r.action, r.index))
        self._check_actions()
        self._minimal = self._find_minimal_shapes(minimal_shapes, subjects)
        self._options = {"root": str(self.root), "smpl_model": None if smpl_model is None else str(smpl_model),
                         "smpl_models": _jsonable(smpl_models), "genders": _jsonable(genders),
                         "protocol": protocol, "train_subjects": list(train), "test_subjects": list(test),
                         "finetune_actions": None if finetune_actions is None else list(finetune_actions),
                         "test_actions": None if test_actions is None else list(test_actions),
                         "interpolation_every": interpolation_every, "interpolation_offset": interpolation_offset,
                         "actions": _jsonable(actions), "subsample": int(subsample),
                         "minimal_shapes": None if minimal_shapes is None else str(minimal_shapes),
                         "betas": self.betas}
        self._bodies: dict[str, tuple] = {}
        self._version = self._hash_version()

    # -- construction ------------------------------------------------------------------------

    @staticmethod
    def _split(protocol, train, test, finetune_actions, test_actions, every, offset, actions, subsample):
        if protocol == "avatarbench":
            if actions is not None:
                raise DatasetError("cape: per-subject actions belong to protocol: metaavatar; protocol avatarbench "
                                   "takes finetune_actions and test_actions")
            missing = [k for k, v in (("finetune_actions", finetune_actions), ("test_actions", test_actions),
                                      ("interpolation_every", every)) if v is None]
            if missing:
                raise DatasetError(f"cape: protocol avatarbench needs {', '.join(missing)}")
            return SplitProtocol(train, test, _names("finetune_actions", finetune_actions),
                                 _names("test_actions", test_actions), every, 0 if offset is None else offset)
        from avatarbench.datasets.metaavatar_split import MetaAvatarSplit

        given = [k for k, v in (("finetune_actions", finetune_actions), ("test_actions", test_actions))
                 if v is not None]
        if given:
            raise DatasetError(f"cape: protocol metaavatar lists actions per subject and cloth type (actions:); "
                               f"drop {', '.join(given)}")
        if not isinstance(actions, dict):
            raise DatasetError("cape: protocol metaavatar needs actions: {subject: {cloth type: {finetune: [...], "
                               "test: [...]}}}")
        table = {}
        for subject, cloths in actions.items():
            if not isinstance(cloths, dict):
                raise DatasetError(f"cape: actions[{subject!r}] must map cloth types to their actions")
            table[str(subject)] = {}
            for cloth, lists in cloths.items():
                if not isinstance(lists, dict) or set(lists) != {"finetune", "test"}:
                    raise DatasetError(f"cape: actions[{subject!r}][{cloth!r}] must be "
                                       "{finetune: [...], test: [...]}")
                table[str(subject)][str(cloth)] = (_names(f"{subject}/{cloth} finetune", lists["finetune"]),
                                                   _names(f"{subject}/{cloth} test", lists["test"]))
        return MetaAvatarSplit(train, test, table, subsample=subsample,
                               interpolation_every=10 if every is None else every,
                               interpolation_offset=5 if offset is None else offset)

    def _open_models(self, smpl_model, smpl_models, genders, subjects) -> None:
        from avatarbench.datasets.body import SMPLBody
        from avatarbench.datasets.smpl_files import find_genders_file, read_genders, resolve_smpl_models

        if (smpl_model is None) == (smpl_models is None):
            raise DatasetError("cape: give one SMPL-layout model for every subject (smpl_model) or gendered ones "
                               "(smpl_models), not both and not neither")
        if isinstance(genders, dict):
            self.genders, self.genders_file = {str(k): str(v).lower() for k, v in genders.items()}, None
        else:
            path = Path(genders).expanduser() if genders is not None else find_genders_file(self.root)
            self.genders_file = path
            self.genders = read_genders(path) if path is not None else {}
        if smpl_model is not None:
            self.model_files = {"any": Path(smpl_model).expanduser()}
            self.subject_gender = {s: "any" for s in subjects}
        else:
            missing = [s for s in subjects if s not in self.genders]
            if missing:
                where = (self.genders_file or ("the genders mapping" if isinstance(genders, dict) else
                                               "genders (none given, and no subj_genders.pkl by the release)"))
                raise DatasetError(f"cape: no gender for subject(s) {missing} in {where}; gendered models need "
                                   "each subject's gender")
            self.subject_gender = {s: self.genders[s] for s in subjects}
            self.model_files = resolve_smpl_models(smpl_models, set(self.subject_gender.values()))
        self.models = {g: SMPLBody(p) for g, p in self.model_files.items()}
        first = next(iter(self.models.values()))
        for g, m in self.models.items():
            if m.n_vertices != first.n_vertices or not np.array_equal(m.faces, first.faces):
                raise DatasetError(f"cape: the {g} model ({self.model_files[g]}) has another topology than "
                                   f"{next(iter(self.model_files.values()))}")
        self.faces = first.faces

    def _find_minimal_shapes(self, option, subjects) -> dict[str, Path | None]:
        out = {}
        for s in subjects:
            places = ([Path(option).expanduser() / s / f"{s}_minimal.npy"]
                      if option not in (None, "mean") else minimal_shape_candidates(self.root, s))
            out[s] = next((p for p in places if p.is_file()), None)
            if out[s] is not None:
                continue
            if option != "mean":
                raise DatasetError(f"cape: no minimal shape for subject {s!r}: looked for "
                                   f"{' and '.join(str(p) for p in places)} (minimal_shapes: mean poses it on the "
                                   "model's template shaped by betas instead)")
            self.assumptions.append(f"{s}: no minimal shape; posed on the model's template with betas "
                                    f"{self.betas.get(s, 'zero')}")
        return out

    def _check_actions(self) -> None:
        sp = self.split_protocol
        found = {(r.subject, r.cloth_type, r.action) for r in self._refs}
        if isinstance(sp, SplitProtocol):
            actions = {a for _, _, a in found}
            absent = [a for a in sp.finetune_actions + sp.test_actions if a not in actions]
            if absent:
                raise DatasetError(f"{self.root}: no sequence of action(s) {absent}; actions found: "
                                   f"{', '.join(sorted(actions))}")
            return
        for subject, cloths in sp.actions.items():
            for cloth, (finetune, test) in cloths.items():
                absent = [a for a in finetune + test if (subject, cloth, a) not in found]
                if absent:
                    names = ", ".join(f"{cloth}_{a}" for a in absent)
                    raise DatasetError(f"{self.root / subject}: no sequence {names}")

    def _hash_version(self) -> str:
        h = hashlib.sha256(json.dumps(self._options, sort_keys=True).encode())
        for gender, path in sorted(self.model_files.items()):
            h.update(gender.encode() + hashlib.sha256(path.read_bytes()).digest())
        h.update(json.dumps(self.subject_gender, sort_keys=True).encode())
        for subject, path in sorted(self._minimal.items()):
            if path is not None:
                h.update(subject.encode() + hashlib.sha256(path.read_bytes()).digest())
        for ref in self._refs:
            path = self._paths[ref]
            h.update(f"{path.relative_to(self.root)}:{path.stat().st_size}".encode())
        return h.hexdigest()[:16]

    # -- the Dataset interface ---------------------------------------------------------------

    @property
    def version(self) -> str:
        return self._version

    @property
    def body_model(self) -> BodyModel:
        """The neutral model where one is given (what a registration fits), else the first."""
        return self.models.get("neutral", self.models.get("any", next(iter(self.models.values()))))

    @property
    def skinning_weights(self) -> np.ndarray:
        return self.body_model.skinning_weights

    def subject_skinning_weights(self, subject: str) -> np.ndarray:
        return self.subject_model(subject).skinning_weights

    def subject_model(self, subject: str):
        """The SMPL-layout model of ``subject``'s gender (the one model when not gendered)."""
        if subject not in self.subject_gender:
            raise DatasetError(f"cape: subject {subject!r} is in no split")
        return self.models[self.subject_gender[subject]]

    def subject_body(self, subject: str):
        if subject not in self._bodies:
            model, path = self.subject_model(subject), self._minimal.get(subject)
            if path is not None:
                body = model.with_template(np.load(path, allow_pickle=False), name=f"{model.name} on {path.name}")
                shape = torch.zeros((1, body.shape_size), dtype=torch.float64)
            else:
                betas = np.zeros(model.shape_size)
                given = np.asarray(self.betas.get(subject, []), dtype=np.float64)[: model.shape_size]
                betas[: len(given)] = given
                body, shape = model, torch.as_tensor(betas)[None]
            self._bodies[subject] = (body, shape)
        return self._bodies[subject]

    def cloth_types(self, subject: str) -> list[str]:
        present = sorted({r.cloth_type for r in self._refs if r.subject == subject})
        if isinstance(self.split_protocol, SplitProtocol):
            return present
        return self.split_protocol.cloth_types(subject, present)

    def frame_refs(self, subject: str | None = None) -> Iterator[FrameRef]:
        return (r for r in self._refs if subject is None or r.subject == subject)

    def load(self, ref: FrameRef) -> Frame:
        if ref not in self._paths:
            raise DatasetError(f"{self.root}: no frame {ref.subject}/{ref.cloth_type}_{ref.action}/{ref.index}")
        body, shape = self.subject_body(ref.subject)
        return read_cape_frame(self._paths[ref], body, shape, subject=ref.subject, cloth_type=ref.cloth_type,
                               action=ref.action)

    def locator(self) -> dict:
        return {"name": self.name, **{k: v for k, v in self._options.items() if v is not None}}


def _names(key: str, value) -> tuple[str, ...]:
    """A list option as names; YAML reads an unquoted 00032 as the number 32: say so."""
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise DatasetError(f"cape: {key} must be a list, got {value!r}")
    return tuple(str(v) for v in value)


def _jsonable(value):
    """Paths in an option as strings, for the locator."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return str(value) if isinstance(value, Path) else value


def cape_inventory(root: str | Path, genders: str | Path | None = None) -> dict:
    """What a CAPE folder holds, without a body model or a split: ``{"root", "genders_file",
    "subjects": [{"id", "gender", "minimal_shape", "sequences": [{"name", "cloth_type",
    "action", "frames", "first", "last", "missing"}]}], "warnings": [...]}``. A subject folder
    is any folder of ``root`` with a sequence folder of frame files; ``missing`` counts frame
    numbers absent between a sequence's first and last (positions, not numbers, are what
    MetaAvatar's selection counts). ``warnings`` name what a run would have to assume."""
    from avatarbench.datasets.smpl_files import find_genders_file, genders_file_candidates, read_genders

    root = Path(root).expanduser()
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder")
    warnings: list[str] = []
    path = Path(genders).expanduser() if genders is not None else find_genders_file(root)
    table = read_genders(path) if path is not None else {}
    if path is None:
        warnings.append("no genders file (looked for " + " and ".join(map(str, genders_file_candidates(root))) +
                        "): gendered models need each subject's gender")
    subjects = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        sequences = []
        for seq in sorted(p for p in folder.iterdir() if p.is_dir()):
            numbers = [int(_FRAME_RE.search(p.name).group(1)) for p in seq.glob("*.npz") if _FRAME_RE.search(p.name)]
            if not numbers:
                continue
            numbers.sort()
            cloth, action = split_sequence_name(seq.name)
            if cloth == "unknown":
                warnings.append(f"{folder.name}/{seq.name}: not named <cloth type>_<action>; cloth type 'unknown'")
            sequences.append({"name": seq.name, "cloth_type": cloth, "action": action, "frames": len(numbers),
                              "first": numbers[0], "last": numbers[-1],
                              "missing": numbers[-1] - numbers[0] + 1 - len(numbers)})
        if not sequences:
            continue
        sid = folder.name
        minimal = next((p for p in minimal_shape_candidates(root, sid) if p.is_file()), None)
        if minimal is None:
            warnings.append(f"{sid}: no minimal shape (looked for " +
                            " and ".join(map(str, minimal_shape_candidates(root, sid))) +
                            "); a run needs minimal_shapes: mean to pose it on the model's template")
        if path is not None and sid not in table:
            warnings.append(f"{sid}: no gender in {path}")
        gaps = [s["name"] for s in sequences if s["missing"]]
        if gaps:
            warnings.append(f"{sid}: {len(gaps)} sequence(s) with gaps in their frame numbers ({', '.join(gaps[:3])}"
                            f"{', ...' if len(gaps) > 3 else ''}); budgets by position and by frame number differ")
        subjects.append({"id": sid, "gender": table.get(sid),
                         "minimal_shape": None if minimal is None else str(minimal), "sequences": sequences})
    if not subjects:
        raise DatasetError(f"{root}: no subject folders with CAPE sequences (<subject>/<cloth>_<action>/"
                           "<cloth>_<action>.<frame>.npz)")
    return {"root": str(root), "genders_file": None if path is None else str(path), "subjects": subjects,
            "warnings": warnings}
