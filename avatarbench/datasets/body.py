"""Body models: the `BodyModel` interface (24 parts in SMPL order), an SMPL-format reader with
its own torch LBS, and Anny grouped into the same 24 parts (`avatarbench.datasets.anny_body`).

A shape is a tensor (B, S) whose meaning is model-specific (SMPL betas; Anny phenotypes). All
outputs are in metres, Y up, the body facing +Z, in the A- or T-pose of the model's rest state.
"""
from __future__ import annotations

import os
import pickle
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
import torch

from avatarbench.datasets.lbs import PosedBody, axis_angle_to_matrix, forward_kinematics, pose_feature, skin
from avatarbench.datasets.skeleton import N_PARTS, SMPL_PARENTS, SMPL_PART_NAMES

__all__ = ["BodyModel", "LinearBlendBody", "SMPLBody", "BodyModelError", "write_smpl_layout"]

SMPL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")


class BodyModelError(ValueError):
    """A body-model file or argument that cannot be used; the message names it."""


def part_joint_regressor(rest_vertices: np.ndarray, rest_joints: np.ndarray, skinning_weights: np.ndarray
                         ) -> np.ndarray:
    """A linear joint regressor R (24, V), J = R V, in the manner of SMPL's: each joint is an
    affine combination (row sums 1) of the vertices of its own part (argmax of the weights),
    the minimum-norm one that reproduces ``rest_joints`` (24, 3) from ``rest_vertices`` (V, 3)
    exactly. A part's vertices move with its bone, as its joint does, so the regressor stays
    close under pose; it is what scores joint error from predicted vertices."""
    regressor = np.zeros((N_PARTS, len(rest_vertices)))
    labels = skinning_weights.argmax(axis=1)
    for j in range(N_PARTS):
        members = np.flatnonzero(labels == j)
        if members.size == 0:
            members = np.argsort(-skinning_weights[:, j])[:8]
        # min-norm r with [V_m^T; 1^T] r = [joint; 1]
        a = np.vstack([rest_vertices[members].T, np.ones(members.size)])
        r, *_ = np.linalg.lstsq(a, np.append(rest_joints[j], 1.0), rcond=None)
        regressor[j, members] = r
    return regressor


class BodyModel(ABC):
    """24 parts in SMPL order and SMPL's kinematic tree, a fixed mesh topology, and posing.

    Attributes:
        part_names: the 24 SMPL part names; ``parents``: the kinematic tree (root -1).
        faces: (F, 3) int64 triangles shared by every shape and pose.
        skinning_weights: (V, 24) float64, rows sum to 1.
        shape_size: S, the length of a shape vector.
    """

    part_names: tuple[str, ...] = SMPL_PART_NAMES
    parents: tuple[int, ...] = SMPL_PARENTS
    faces: np.ndarray
    skinning_weights: np.ndarray
    shape_size: int

    @property
    def n_vertices(self) -> int:
        return int(self.skinning_weights.shape[0])

    @abstractmethod
    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) vertices of shapes (B, S) in the rest pose."""

    @abstractmethod
    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, 24, 3) joint positions of shapes (B, S) in the rest pose."""

    def rest_state(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices (B, V, 3) and joints (B, 24, 3) together (override to share work)."""
        return self.rest_vertices(shape), self.rest_joints(shape)

    def joint_regressor(self) -> np.ndarray:
        """(24, V) `part_joint_regressor` of the default shape: how registration protocols
        score joints from vertices, the same map for prediction and ground truth."""
        with torch.no_grad():
            rest_v, rest_j = self.rest_state(self.default_shape())
        return part_joint_regressor(rest_v[0].cpu().numpy(), rest_j[0].cpu().numpy(), self.skinning_weights)

    def default_shape(self, batch: int = 1) -> torch.Tensor:
        """(B, S) the model's mean / default shape."""
        return torch.zeros(batch, self.shape_size, dtype=torch.float64)

    def pose_blend_offsets(self, shape: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor | None:
        """(B, V, 3) pose-dependent corrective offsets in the rest pose for rotation matrices
        (B, 24, 3, 3), or None."""
        return None

    def pose_offsets(self, shape, pose) -> np.ndarray | None:
        """(V, 3) float64 pose blend shapes of one axis-angle ``pose`` (24, 3) for ``shape``
        (S,) or (1, S), in the rest pose (what `pose` adds before skinning); None for a model
        without them."""
        with torch.no_grad():
            shape = torch.as_tensor(np.asarray(shape, dtype=np.float64)).reshape(1, -1)
            mats = axis_angle_to_matrix(torch.as_tensor(np.asarray(pose, dtype=np.float64)).reshape(1, N_PARTS, 3))
            offsets = self.pose_blend_offsets(shape, mats)
        return None if offsets is None else offsets[0].detach().cpu().numpy().astype(np.float64)

    def pose(
        self,
        shape: torch.Tensor,
        rotations: torch.Tensor,
        transl: torch.Tensor | None = None,
    ) -> PosedBody:
        """Pose shapes (B, S) with axis-angle part rotations (B, 24, 3) and translations (B, 3).

        Rotations are in each parent's frame (world-aligned at rest), SMPL's convention; the
        result is differentiable in ``rotations``, ``transl`` and (where the model is) ``shape``.
        """
        shape, rotations, transl = self._check_pose_args(shape, rotations, transl)
        mats = axis_angle_to_matrix(rotations)
        rest, rest_joints = self.rest_state(shape)
        offsets = self.pose_blend_offsets(shape, mats)
        if offsets is not None:
            rest = rest + offsets
        transforms, joints = forward_kinematics(mats, rest_joints, self.parents)
        transforms = transforms.clone()
        transforms[..., :3, 3] = transforms[..., :3, 3] + transl[:, None]
        weights = torch.as_tensor(self.skinning_weights, dtype=rest.dtype, device=rest.device)
        return PosedBody(skin(rest, weights, transforms), transforms, joints + transl[:, None])

    def _check_pose_args(self, shape, rotations, transl):
        shape = torch.as_tensor(shape, dtype=torch.float64)
        rotations = torch.as_tensor(rotations, dtype=torch.float64)
        if shape.ndim == 1:
            shape = shape[None]
        if rotations.ndim == 2:
            rotations = rotations[None]
        if rotations.shape[1:] != (N_PARTS, 3):
            raise BodyModelError(f"rotations must have shape (B, {N_PARTS}, 3) axis-angle, got {tuple(rotations.shape)}")
        if shape.shape[-1] != self.shape_size:
            raise BodyModelError(f"shape must have shape (B, {self.shape_size}), got {tuple(shape.shape)}")
        b = rotations.shape[0]
        if shape.shape[0] == 1 and b > 1:
            shape = shape.expand(b, -1)
        if shape.shape[0] != b:
            raise BodyModelError(f"batch sizes differ: shape {shape.shape[0]}, rotations {b}")
        if transl is None:
            transl = torch.zeros(b, 3, dtype=torch.float64, device=rotations.device)
        transl = torch.as_tensor(transl, dtype=torch.float64)
        if transl.ndim == 1:
            transl = transl[None].expand(b, -1)
        if transl.shape != (b, 3):
            raise BodyModelError(f"transl must have shape (B, 3), got {tuple(transl.shape)}")
        for name, t in (("shape", shape), ("rotations", rotations), ("transl", transl)):
            if not torch.isfinite(t).all():
                raise BodyModelError(f"{name} contains NaN or inf")
        return shape, rotations, transl


class LinearBlendBody(BodyModel):
    """A body model in SMPL's linear form: template, shape and pose blend shapes, a joint
    regressor and skinning weights (Loper et al. 2015, without the paper's code).

    ``v(beta, theta) = W(T + S beta + P (R(theta) - I), J(T + S beta), theta)``.
    """

    def __init__(
        self,
        v_template: np.ndarray,
        shapedirs: np.ndarray,
        posedirs: np.ndarray | None,
        j_regressor: np.ndarray,
        weights: np.ndarray,
        faces: np.ndarray,
        parents: tuple[int, ...] = SMPL_PARENTS,
        name: str = "body model",
    ):
        v = np.asarray(v_template, dtype=np.float64)
        n = v.shape[0]
        checks = [
            ("v_template", v.shape == (n, 3)),
            ("shapedirs", np.ndim(shapedirs) == 3 and np.shape(shapedirs)[:2] == (n, 3)),
            ("posedirs", posedirs is None or np.shape(posedirs) == (n, 3, 9 * (N_PARTS - 1))),
            ("J_regressor", np.shape(j_regressor) == (N_PARTS, n)),
            ("weights", np.shape(weights) == (n, N_PARTS)),
            ("f", np.ndim(faces) == 2 and np.shape(faces)[1] == 3),
            ("kintree_table", len(parents) == N_PARTS),
        ]
        for key, ok in checks:
            if not ok:
                raise BodyModelError(f"{name}: {key} has the wrong shape for a {N_PARTS}-part model with {n} vertices")
        w = np.asarray(weights, dtype=np.float64)
        if not np.allclose(w.sum(axis=1), 1.0, atol=1e-6):
            raise BodyModelError(f"{name}: skinning weights do not sum to 1 per vertex")
        f = np.asarray(faces, dtype=np.int64)
        if f.min() < 0 or f.max() >= n:
            raise BodyModelError(f"{name}: face indices out of range [0, {n})")
        self.name = name
        self.parents = tuple(int(p) for p in parents)
        self.faces = f
        self.skinning_weights = w
        self.shape_size = int(np.shape(shapedirs)[2])
        self._template = torch.as_tensor(v)
        self._shapedirs = torch.as_tensor(np.asarray(shapedirs, dtype=np.float64))
        self._posedirs = None if posedirs is None else torch.as_tensor(np.asarray(posedirs, dtype=np.float64))
        self._j_regressor = torch.as_tensor(np.asarray(j_regressor, dtype=np.float64))

    def with_template(self, v_template: np.ndarray, name: str | None = None) -> "LinearBlendBody":
        """The same model on another rest mesh (e.g. a subject's registered minimal shape, as
        CAPE gives it): blend shapes, regressor and weights are shared."""
        import copy

        v = np.asarray(v_template, dtype=np.float64)
        if v.shape != tuple(self._template.shape):
            raise BodyModelError(f"{name or self.name}: template has shape {v.shape}, the model has "
                                 f"{tuple(self._template.shape)}")
        out = copy.copy(self)
        out._template = torch.as_tensor(v)
        out.name = name or self.name
        return out

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        shape = torch.as_tensor(shape, dtype=torch.float64).reshape(-1, self.shape_size)
        return self._template + torch.einsum("vcs,bs->bvc", self._shapedirs, shape)

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        return self.rest_state(shape)[1]

    def rest_state(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        vertices = self.rest_vertices(shape)
        return vertices, torch.einsum("jv,bvc->bjc", self._j_regressor, vertices)

    def pose_blend_offsets(self, shape, rotations):
        if self._posedirs is None:
            return None
        return torch.einsum("vcp,bp->bvc", self._posedirs, pose_feature(rotations))


class _ChumpyStub:
    """Stands in for chumpy arrays when unpickling an SMPL .pkl, keeping only the data."""

    def __init__(self, *args, **kwargs):
        self.state = None

    def __setstate__(self, state):
        self.state = state

    def array(self) -> np.ndarray:
        state = self.state
        if isinstance(state, dict):
            for key in ("x", "a", "_x"):
                if key in state:
                    return np.asarray(state[key])
        raise BodyModelError("cannot read a chumpy array from this SMPL .pkl")


class _SMPLUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.startswith("chumpy"):
            return _ChumpyStub
        if module.startswith(("numpy", "scipy", "copy_reg", "copyreg", "builtins", "__builtin__", "_codecs")):
            return super().find_class(module, name)
        raise BodyModelError(f"refusing to unpickle {module}.{name}: not part of an SMPL model file")


def _as_array(value) -> np.ndarray:
    if isinstance(value, _ChumpyStub):
        return value.array()
    if hasattr(value, "toarray"):  # scipy sparse J_regressor
        return value.toarray()
    return np.asarray(value)


def read_smpl_layout(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the arrays of an SMPL-layout model file (.npz or .pkl; SMPL's own pickles hold
    chumpy objects and a scipy sparse regressor, read here without chumpy)."""
    path = Path(path)
    if not path.is_file():
        raise BodyModelError(f"{path}: no such file")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        elif path.suffix == ".pkl":
            with open(path, "rb") as fh:
                data = _SMPLUnpickler(fh, encoding="latin1").load()
        else:
            raise BodyModelError(f"{path}: an SMPL model file is .npz or .pkl, not {path.suffix!r}")
    except BodyModelError:
        raise
    except Exception as exc:
        raise BodyModelError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from exc
    missing = [k for k in SMPL_KEYS if k not in data and not (k == "posedirs")]
    if missing:
        raise BodyModelError(f"{path}: missing SMPL key(s) {missing}")
    return {k: _as_array(data[k]) for k in SMPL_KEYS if k in data}


class SMPLBody(LinearBlendBody):
    """A body model read from a file in the standard SMPL layout (``v_template``,
    ``shapedirs``, ``posedirs``, ``J_regressor``, ``weights``, ``kintree_table``, ``f``), for
    users who hold SMPL. Nothing is shipped or downloaded. The shape is SMPL's betas."""

    def __init__(self, path: str | os.PathLike, n_betas: int | None = None):
        d = read_smpl_layout(path)
        shapedirs = d["shapedirs"]
        if n_betas is not None:
            shapedirs = shapedirs[:, :, :n_betas]
        kintree = np.asarray(d["kintree_table"]).astype(np.int64)
        parents = tuple(int(p) if i else -1 for i, p in enumerate(kintree[0]))
        if parents != SMPL_PARENTS:
            raise BodyModelError(f"{path}: kintree_table is not SMPL's 24-part tree")
        super().__init__(d["v_template"], shapedirs, d.get("posedirs"), d["J_regressor"], d["weights"],
                         d["f"], parents, name=str(path))


def write_smpl_layout(
    path: str | os.PathLike,
    *,
    v_template: np.ndarray,
    shapedirs: np.ndarray,
    posedirs: np.ndarray,
    j_regressor: np.ndarray,
    weights: np.ndarray,
    faces: np.ndarray,
) -> Path:
    """Write a model in SMPL's file layout (.npz), atomically."""
    import io

    from avatarbench.geometry import atomic_write_bytes

    kintree = np.stack([np.array([2**32 - 1] + list(SMPL_PARENTS[1:]), dtype=np.int64), np.arange(N_PARTS)])
    buf = io.BytesIO()
    np.savez_compressed(buf, v_template=v_template, shapedirs=shapedirs, posedirs=posedirs,
                        J_regressor=j_regressor, weights=weights, kintree_table=kintree, f=faces)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)
