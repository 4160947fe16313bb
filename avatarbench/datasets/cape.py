"""Reader for CAPE-style data that a user holds (avatarbench ships none).

CAPE keeps one npz per frame, ``<root>/<subject>/<sequence>/<sequence>.<frame:06d>.npz``, with
``pose`` (72,) SMPL axis-angle, ``transl`` (3,) and the clothed mesh as ``v_posed`` (6890, 3)
and/or ``v_cano`` (canonical pose). Faces and skinning come from the user's own SMPL model
file through `SMPLBody`. `CapeDataset` runs suites on such a folder
(``dataset: {name: cape, root: ..., smpl_model: ...}``).
"""
from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import ClassVar, Iterator

import numpy as np
import torch

from avatarbench.datasets.body import BodyModel
from avatarbench.datasets.dataset import Dataset, FrameRef, SplitProtocol
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.frame import Frame
from avatarbench.geometry import Mesh

__all__ = ["CapeDataset", "read_cape_sequence", "read_cape_frame", "cape_frame_files", "split_sequence_name"]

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
    transforms = posed.bone_transforms[0]
    blended = torch.einsum("vj,jrc->vrc", torch.as_tensor(body.skinning_weights), transforms)
    if v_posed is None:
        v_posed = ((blended[:, :3, :3] @ torch.as_tensor(v_cano)[..., None])[..., 0] + blended[:, :3, 3]).numpy()
    if v_cano is None:
        inv = torch.linalg.inv(blended)
        v_cano = ((inv[:, :3, :3] @ torch.as_tensor(v_posed)[..., None])[..., 0] + inv[:, :3, 3]).numpy()
    index = int(_FRAME_RE.search(path.name).group(1))
    name = f"{subject}/{action}/{index}"
    return Frame(
        subject, cloth_type, action, index,
        clothed=Mesh(v_posed, body.faces, name=f"{name} clothed"),
        body=Mesh(posed.vertices[0].numpy(), body.faces, name=f"{name} body"),
        canonical=Mesh(v_cano, body.faces, name=f"{name} canonical"),
        pose=pose.reshape(24, 3), transl=transl, bone_transforms=transforms.numpy(),
        joints=posed.joints[0].numpy(),
    )


def read_cape_sequence(sequence_dir: str | Path, body: BodyModel, shape: torch.Tensor | None = None,
                       *, cloth_type: str = "unknown") -> list[Frame]:
    """Read a CAPE sequence folder into frames.

    The body is posed by ``body`` (an `SMPLBody`, or any 24-part model of the same topology)
    with ``shape`` and each frame's pose; the clothed canonical mesh is ``v_cano`` when the
    file has it, else ``v_posed`` unposed by inverting the blended bone transforms.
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


class CapeDataset(Dataset):
    """CAPE as the user holds it, read in place, under MetaAvatar's split protocol.

    Layout: ``<root>/<subject>/<cloth>_<action>/<cloth>_<action>.<frame:06d>.npz`` (CAPE's
    ``sequences`` folder); the body model is the user's SMPL-layout file ``smpl_model``; a
    subject's minimally clothed shape is its registered template
    ``<minimal_shapes>/<subject>/<subject>_minimal.npy`` (CAPE's ``minimal_body_shape``
    folder; default ``<root>/../minimal_body_shape``) posed by SMPL's blend skinning, or, for a
    subject without one, SMPL's template shaped by ``betas[subject]`` (zeros by default).

    The version hashes the options, the model file, the minimal shapes and every frame file's
    name and size (not their bytes: CAPE is tens of gigabytes).
    """

    name: ClassVar[str] = "cape"

    def __init__(self, root: str | Path, smpl_model: str | Path, *, train_subjects, test_subjects,
                 finetune_actions, test_actions, interpolation_every: int, interpolation_offset: int = 0,
                 minimal_shapes: str | Path | None = None, betas: dict | None = None):
        from avatarbench.datasets.body import SMPLBody

        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such CAPE folder (the one holding the subject folders)")
        self.smpl_path = Path(smpl_model).expanduser()
        self.smpl = SMPLBody(self.smpl_path)
        self.faces = self.smpl.faces
        self.minimal_shapes = (self.root.parent / "minimal_body_shape" if minimal_shapes is None
                               else Path(minimal_shapes).expanduser())
        self.betas = {str(k): list(v) for k, v in (betas or {}).items()}
        def names(key, value):  # YAML reads an unquoted 00032 as the number 32: say so
            if isinstance(value, str) or not isinstance(value, (list, tuple)):
                raise DatasetError(f"cape: {key} must be a list, got {value!r}")
            return tuple(str(v) for v in value)

        self.split_protocol = SplitProtocol(
            names("train_subjects", train_subjects), names("test_subjects", test_subjects),
            names("finetune_actions", finetune_actions), names("test_actions", test_actions),
            interpolation_every, interpolation_offset)
        self._paths: dict[FrameRef, Path] = {}
        for subject in self.split_protocol.train_subjects + self.split_protocol.test_subjects:
            folder = self.root / subject
            if not folder.is_dir():
                hint = " (quote subject ids in YAML: '00032', not 00032)" if subject.isdigit() else ""
                raise DatasetError(f"{folder}: no folder for subject {subject!r}{hint}")
            for seq in sorted(p for p in folder.iterdir() if p.is_dir()):
                cloth, action = split_sequence_name(seq.name)
                for path in cape_frame_files(seq):
                    ref = FrameRef(subject, cloth, action, int(_FRAME_RE.search(path.name).group(1)))
                    self._paths[ref] = path
            if not any(r.subject == subject for r in self._paths):
                raise DatasetError(f"{folder}: subject {subject!r} has no sequences")
        self._refs = sorted(self._paths, key=lambda r: (r.subject, r.cloth_type, r.action, r.index))
        found = {r.action for r in self._refs}
        absent = [a for a in self.split_protocol.finetune_actions + self.split_protocol.test_actions if a not in found]
        if absent:
            raise DatasetError(f"{self.root}: no sequence of action(s) {absent}; actions found: "
                               f"{', '.join(sorted(found))}")
        self._options = {"root": str(self.root), "smpl_model": str(self.smpl_path),
                         "minimal_shapes": str(self.minimal_shapes), "betas": self.betas,
                         "train_subjects": list(self.train_subjects), "test_subjects": list(self.test_subjects),
                         "finetune_actions": list(finetune_actions), "test_actions": list(test_actions),
                         "interpolation_every": int(interpolation_every),
                         "interpolation_offset": int(interpolation_offset)}
        self._bodies: dict[str, tuple] = {}
        self._version = self._hash_version()

    def _minimal_shape_path(self, subject: str) -> Path:
        return self.minimal_shapes / subject / f"{subject}_minimal.npy"

    def _hash_version(self) -> str:
        h = hashlib.sha256(json.dumps(self._options, sort_keys=True).encode())
        h.update(hashlib.sha256(self.smpl_path.read_bytes()).digest())
        for subject in self.train_subjects + self.test_subjects:
            path = self._minimal_shape_path(subject)
            if path.is_file():
                h.update(subject.encode() + hashlib.sha256(path.read_bytes()).digest())
        for ref in self._refs:
            path = self._paths[ref]
            h.update(f"{path.relative_to(self.root)}:{path.stat().st_size}".encode())
        return h.hexdigest()[:16]

    @property
    def version(self) -> str:
        return self._version

    @property
    def skinning_weights(self) -> np.ndarray:
        return self.smpl.skinning_weights

    @property
    def body_model(self) -> BodyModel:
        return self.smpl

    def subject_body(self, subject: str):
        if subject not in self._bodies:
            path = self._minimal_shape_path(subject)
            if path.is_file():
                template = np.load(path, allow_pickle=False)
                body = self.smpl.with_template(template, name=f"{self.smpl_path.name} on {path.name}")
                shape = torch.zeros((1, body.shape_size), dtype=torch.float64)
            else:
                betas = np.zeros(self.smpl.shape_size)
                given = np.asarray(self.betas.get(subject, []), dtype=np.float64)[: self.smpl.shape_size]
                betas[: len(given)] = given
                body, shape = self.smpl, torch.as_tensor(betas)[None]
            self._bodies[subject] = (body, shape)
        return self._bodies[subject]

    def cloth_types(self, subject: str) -> list[str]:
        return sorted({r.cloth_type for r in self._refs if r.subject == subject})

    def frame_refs(self, subject: str | None = None) -> Iterator[FrameRef]:
        return (r for r in self._refs if subject is None or r.subject == subject)

    def load(self, ref: FrameRef) -> Frame:
        if ref not in self._paths:
            raise DatasetError(f"{self.root}: no frame {ref.subject}/{ref.cloth_type}_{ref.action}/{ref.index}")
        body, shape = self.subject_body(ref.subject)
        return read_cape_frame(self._paths[ref], body, shape, subject=ref.subject, cloth_type=ref.cloth_type,
                               action=ref.action)

    def locator(self) -> dict:
        return {"name": self.name, **self._options}
