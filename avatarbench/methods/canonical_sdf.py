"""The pipeline MetaAvatar and its ablations share: a pose-conditioned SDF in the canonical pose.

* ``prepare``: skinning networks on the training subjects (shared by every method of the
  family with the same skinning settings, through `TrainData.cache_dir`), then the method's
  meta-learning of its pose-conditioned SDF on ground-truth canonical frames (``meta_points:
  depth``, the official code's: each frame's depth points carried to the canonical surface by
  the registration, `canonical_depth`; ``surface``: samples of the whole canonical mesh);
* ``fit``: canonicalise the subject's depth points with the inverse skinning network, drop
  points whose re-projection is farther than the threshold, fine-tune on the rest;
* ``predict``: the SDF for the query pose -> marching cubes in the canonical cube -> forward
  skinning weights -> posed by LBS with the query's bone transforms (the hands and feet with
  their parents', `posing_transforms`).

Canonical points are normalised per subject to the cube [-1, 1]^3 by the bounding box of the
subject's rest (canonical, unclothed) body, its largest side padded by 10 % as the official
code pads it (data/cape_corr.py:620-633, the registered minimal body's coordinate range x
1.1). A subclass supplies the network (`build`, `field`, `adapt_groups`), may add a regulariser
to the losses of Alg. 2 and fine-tuning (`field_and_regulariser`) and may replace the
meta-learning (`meta_learn`).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Literal, Sequence

import numpy as np

from avatarbench.geometry import Mesh, NormalisingCube, sample_surface
from avatarbench.methods.base import Method, SubjectData, TrainData
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import ExtractionParameters, PriorParameters, inference, parameters, training
from avatarbench.methods.queries import AvatarQuery

if TYPE_CHECKING:
    import torch

__all__ = ["CanonicalBox", "CanonicalSDFAvatar", "CanonicalSDFParameters", "load_presets", "hold_out_subjects",
           "check_selection_keys", "skinning_config", "CanonicalDepth", "canonical_depth", "posing_transforms",
           "epoch_batches", "grouped_epoch", "EXTREMITIES"]

Field = Callable[["torch.Tensor"], "torch.Tensor"]  # (B, N, 3) normalised canonical points -> (B, N) SDF


def load_presets(method: str) -> dict[str, dict[str, Any]]:
    """The ``smoke`` / ``paper`` presets of a method from ``methods/presets/metaavatar.yaml``."""
    from avatarbench.methods.presets import load_presets as load

    return load("metaavatar", method)


@parameters
class CanonicalSDFParameters(ExtractionParameters, PriorParameters):
    """The keys MetaAvatar and its ablations share (``methods/presets/metaavatar.yaml`` says
    what each is). Training keys are those `CanonicalSDFAvatar.prepare` reads: the networks,
    the skinning networks, the samples per frame and Alg. 2; the per-subject fine-tuning keys
    are inference keys, so changing them reuses the checkpoint. The mesh extraction
    (`ExtractionParameters`) and the skinning prior (`PriorParameters`) are the suite's."""

    sdf_width: int = training()
    sdf_hidden: int = training()
    skinning_width: int = training()
    skinning_steps: int = training(schedule=True)
    skinning_batch: int = training()
    skinning_points: int = training()
    skinning_lr: float = training()
    skinning_max_frames: int | None = training(400)  # training frames sampled for them; None: every one
    skinning_validation: Literal["none", "subjects"] = training("none")  # model selection: `_skinning_for`
    skinning_val_share: float = training(0.2)  # share of the training subjects held out for it
    skinning_eval_every: int = training(1000, schedule=True)  # Adam steps between validations
    skinning_val_frames: int = training(48)  # held-out frames in the fixed validation batch
    n_surface: int = training()  # meta-learning reads them as well as fine-tuning
    n_off: int = training()
    meta_points: Literal["depth", "surface"] = training("depth")  # Alg. 1 / 2's data: `ground_truth_samples`
    # with meta_points: depth, a new random view on every visit of a training frame (the official
    # augmentation) or the frame's one seeded view: `_SubjectFrame`
    training_views: Literal["per-visit", "fixed"] = training("per-visit")
    # Alg. 2's passes over the training frames; a fraction runs the first part of one more
    # epoch's draws, so a compute factor can scale a 1-epoch schedule down (`modified_reptile`)
    meta_epochs: float = training(schedule=True)
    inner_steps: int = training()
    inner_unit: Literal["passes", "steps"] = training()  # what inner_steps counts: see `inner_schedule`
    inner_lr: float = training()
    outer_lr: float = training()
    meta_batch: int | None = training(None)  # None: finetune_batch
    finetune_batch: int = training()  # training: Alg. 2's frames per inner step unless meta_batch is given
    finetune_epochs: int = inference(schedule=True)
    finetune_lr: float = inference()
    reprojection_threshold_m: float = inference()
    filtered_points: Literal["off_surface", "dropped"] = inference("off_surface")  # see `fit`
    extremity_transforms: Literal["parent", "own"] = inference("parent")  # see `posing_transforms`

    def __post_init__(self):
        super().__post_init__()
        if self.meta_batch is None:
            object.__setattr__(self, "meta_batch", self.finetune_batch)
        check_selection_keys(self, "skinning")
        if self.skinning_max_frames is not None and self.skinning_max_frames < 1:
            raise ValueError(f"skinning_max_frames must be >= 1 or null (every frame), got {self.skinning_max_frames}")


def check_selection_keys(params: Any, prefix: str) -> None:
    """Raise ValueError naming the key unless ``<prefix>_val_share`` is in (0, 1) and
    ``<prefix>_eval_every`` and ``<prefix>_val_frames`` are >= 1 (model selection by
    validation on held-out training subjects, `hold_out_subjects`)."""
    share = getattr(params, f"{prefix}_val_share")
    if not 0.0 < share < 1.0:
        raise ValueError(f"{prefix}_val_share must be in (0, 1) (a share of the training subjects), got {share}")
    for key in (f"{prefix}_eval_every", f"{prefix}_val_frames"):
        if getattr(params, key) < 1:
            raise ValueError(f"{key} must be >= 1, got {getattr(params, key)}")


def hold_out_subjects(subject_ids: Sequence[str], share: float, seed: int) -> set[str]:
    """The training subjects held out for model selection: round(``share`` x the distinct ids),
    at least one and at least one left to train on, drawn with ``seed`` (every cloth type of a
    subject goes with it, so a validation subject is never a training subject). The test
    subjects never reach `prepare`, so they are never among them."""
    ids = sorted(set(subject_ids))
    if len(ids) < 2:
        raise ValueError(f"model selection on held-out training subjects needs at least 2 training subjects, "
                         f"got {len(ids)}")
    n = min(max(1, round(share * len(ids))), len(ids) - 1)
    rng = np.random.default_rng([seed, 0x5E1EC7])  # a stream of its own: the training draws stay as they were
    return {ids[i] for i in rng.choice(len(ids), size=n, replace=False)}


class CanonicalBox(NormalisingCube):
    """Normalisation of a subject's canonical space: x_n = (x - centre) / half_size."""

    @classmethod
    def of_body(cls, rest_vertices: np.ndarray, pad: float = 1.1) -> "CanonicalBox":
        """The cube around the rest body's bounding box, its largest side padded by ``pad``."""
        lo, hi = rest_vertices.min(0), rest_vertices.max(0)
        return cls(0.5 * (lo + hi), float(pad * 0.5 * (hi - lo).max()))


@dataclass(frozen=True, eq=False)
class CanonicalDepth:
    """A frame's depth points carried to its canonical mesh: ``points`` (N, 3) metres on the
    canonical surface, ``normals`` (N, 3) the canonical face normals there, ``faces`` (N,) and
    ``barycentric`` (N, 3) where each point lies (the same on the posed and the canonical mesh)."""

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray


def canonical_depth(posed: Mesh, canonical: Mesh, depth_points: np.ndarray) -> CanonicalDepth:
    """Depth points (N, 3) of the posed mesh ``posed`` carried to ``canonical``, the same
    mesh (vertex i <-> vertex i) in the canonical pose, as the official code does it
    (data/cape_corr.py:225-257, 541, 556): the closest point on ``posed`` (libigl's AABB tree;
    a depth point lies on it, so that is the point itself), its face and barycentric
    coordinates, the same barycentric combination of the face's canonical corners, and that
    canonical face's unit normal."""
    import igl

    from avatarbench.datasets.render import barycentric_coordinates

    if posed.faces.shape != canonical.faces.shape or not np.array_equal(posed.faces, canonical.faces) \
            or posed.vertices.shape != canonical.vertices.shape:
        raise ValueError(f"{posed.name} and {canonical.name}: depth points map between registered meshes only "
                         "(the same faces and vertex count)")
    pts = np.ascontiguousarray(depth_points, dtype=np.float64)
    _, faces, closest = igl.point_mesh_squared_distance(pts, np.ascontiguousarray(posed.vertices, dtype=np.float64),
                                                        np.ascontiguousarray(posed.faces, dtype=np.int64))
    faces = np.asarray(faces, dtype=np.int64).reshape(-1)
    bary = barycentric_coordinates(np.asarray(closest, dtype=np.float64), posed.vertices[posed.faces[faces]])
    points = np.einsum("nk,nkd->nd", bary, canonical.vertices[canonical.faces[faces]])
    return CanonicalDepth(points, canonical.face_normals()[faces], faces, bary)


# the hands and feet, whose transforms `posing_transforms` replaces by their parents' (the
# ankles and wrists), as the official code does (fine_tune_avatar.py:437-439, 569-571)
EXTREMITIES: tuple[int, ...] = (10, 11, 22, 23)  # left_foot, right_foot, left_hand, right_hand


def posing_transforms(bone_transforms: np.ndarray, mode: Literal["parent", "own"] = "parent") -> np.ndarray:
    """The bone transforms (24, 4, 4) that pose an extracted canonical mesh: ``parent`` (the
    official code's) gives the feet and hands (`EXTREMITIES`) their parents' transforms, the
    ankles' and wrists', so they follow them rigidly (the official code's reason: CAPE
    registers them poorly); ``own`` leaves every transform as given. Returns a copy."""
    from avatarbench.datasets.skeleton import SMPL_PARENTS

    out = np.array(bone_transforms, dtype=np.float64, copy=True)
    if mode == "parent":
        out[list(EXTREMITIES)] = out[[SMPL_PARENTS[j] for j in EXTREMITIES]]
    elif mode != "own":
        raise ValueError(f"extremity_transforms must be 'parent' or 'own', got {mode!r}")
    return out


def epoch_batches(n: int, batch: int, rng: np.random.Generator):
    """Batches of indices into ``n`` items, forever: each epoch a new permutation cut into
    batches of ``batch`` (the last of an epoch smaller), as a shuffling PyTorch DataLoader
    gives them (the official Alg. 1 loader, train.py:131-136): each item once per epoch."""
    while True:
        order = rng.permutation(n)
        for s in range(0, n, batch):
            yield order[s:s + batch]


def grouped_epoch(group_sizes: Sequence[int], rng: np.random.Generator) -> list[tuple[int, np.ndarray]]:
    """One epoch of Alg. 2's task draws, as the official sampler makes them
    (utils/sampler.py:46-99 with ``max_batch_size`` 0, the stage-2 config's ``batch_size``):
    every group's members shuffled; then, until every member is drawn, a group chosen
    uniformly among those with members left, M uniform in 1..(its members left), and its next
    M members. Returns (group, member indices) per draw: each member exactly once."""
    orders = [rng.permutation(size) for size in group_sizes]
    taken = [0] * len(group_sizes)
    left = [g for g, size in enumerate(group_sizes) if size > 0]
    draws = []
    while left:
        g = left[int(rng.integers(len(left)))]
        m = int(rng.integers(1, group_sizes[g] - taken[g] + 1))
        draws.append((g, orders[g][taken[g]:taken[g] + m]))
        taken[g] += m
        if taken[g] == group_sizes[g]:
            left.remove(g)
    return draws


@dataclass(frozen=True, eq=False)
class _SubjectFrame:
    """A frame as the SDF training sees it: the task it belongs to, its pose, the subject's
    normalised rest joints, the ground-truth canonical mesh, the subject's box, and (for
    ``meta_points: depth``) its posed clothed mesh, which each visit renders from a new view
    (``training_views: per-visit``), or its one seeded view's depth points on the canonical
    surface (``fixed``)."""

    task: str
    pose: np.ndarray
    joints: np.ndarray
    canonical: Mesh
    box: CanonicalBox
    depth: CanonicalDepth | None = None
    posed: Mesh | None = None


class CanonicalSDFAvatar(Method):
    """Base of MetaAvatar-style adapters (see the module docstring). Parameters:
    `CanonicalSDFParameters`, extended by each method."""

    Parameters = CanonicalSDFParameters
    params: CanonicalSDFParameters

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        import torch

        super().__init__(seed=seed, device=device, **params)
        self.torch_device = torch.device(device)
        self.skinning = None
        self.model: torch.nn.Module | None = None

    # ----- what a subclass provides -------------------------------------------------------

    def build(self) -> torch.nn.Module:
        """Create the SDF model (all trainable and buffer state in one module)."""
        raise NotImplementedError

    def field(self, pose: torch.Tensor, joints: torch.Tensor) -> Field:
        """The SDF for poses (B, 24, 3) of subjects with normalised rest joints (B, 24, 3)."""
        raise NotImplementedError

    def adapt_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups adapted by Alg. 2 and fine-tuning (``lr`` where not overridden).
        Alg. 2's inner and outer optimisers and the fine-tuning optimiser are each built from
        them, so a group with its own rate keeps it in all three."""
        raise NotImplementedError

    def field_and_regulariser(self, pose: torch.Tensor, joints: torch.Tensor
                              ) -> tuple[Field, torch.Tensor | None]:
        """`field`, and the regulariser added to the loss of each inner step of Alg. 2 and of
        each fine-tuning step (None: none, the default)."""
        return self.field(pose, joints), None

    def meta_learn(self, frames: list[_SubjectFrame], rng: np.random.Generator) -> None:
        """Cross-subject learning of the SDF model: by default Alg. 2 (modified Reptile)."""
        self.modified_reptile(frames, rng, epochs=self.params.meta_epochs, inner_lr=self.params.inner_lr,
                              outer_lr=self.params.outer_lr)

    # ----- prepare ------------------------------------------------------------------------

    def prepare(self, train: TrainData) -> None:
        import torch

        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        self.skinning = self._skinning_for(train)
        frames = []
        for subject in train.subjects:
            box, joints = self._subject_frame_info(subject)
            task = f"{subject.subject_id}/{subject.cloth_type}"
            for f in subject.frames:
                per_visit = self.params.meta_points == "depth" and self.params.training_views == "per-visit"
                frames.append(_SubjectFrame(task, f.pose, joints, f.canonical, box,
                                            None if per_visit else self._frame_depth(subject, f),
                                            f.clothed if per_visit else None))
        if not frames:
            raise ValueError(f"{self.spec.name}: no training frames")
        self.model = self.build().to(self.torch_device)
        self.meta_learn(frames, rng)
        self._remember_meta_state()

    def _frame_depth(self, subject: SubjectData, frame) -> CanonicalDepth | None:
        """``meta_points: depth``: the frame's depth points on its canonical mesh."""
        if self.params.meta_points != "depth":
            return None
        if frame.depth_points is None:
            raise ValueError(f"{self.spec.name}: meta_points: depth needs the training frames' depth points; "
                             f"{subject.subject_id}/{subject.cloth_type} frame {frame.index} has none")
        return canonical_depth(frame.clothed, frame.canonical, frame.depth_points)

    def prepared_state(self) -> dict:
        return {"skinning": self.skinning.state_dict(), "model": self.model.state_dict()}

    def load_prepared_state(self, state: dict) -> None:
        self.skinning = self._new_skinning()
        self.skinning.load_state_dict(state["skinning"])
        self.model = self.build().to(self.torch_device)
        self.model.load_state_dict(state["model"])
        self._remember_meta_state()

    def _remember_meta_state(self) -> None:
        self._meta_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}

    def _new_skinning(self):
        from avatarbench.methods.nn.skinning import SkinningModel

        return SkinningModel(width=self.params.skinning_width, body_prior=self.params.skinning_body_prior
                             ).to(self.torch_device)

    def _skinning_for(self, train: TrainData):
        """Train the skinning networks, or load them from the shared cache when another method
        (or an earlier run) trained them with the same settings on the same data.

        ``skinning_validation: subjects``: the official code's model selection (it keeps the
        checkpoint of best validation metric) on subjects held out of the training subjects
        (`hold_out_subjects`, seeded), which then train nothing; `train_skinning` returns the
        state of lowest validation loss. ``self.skinning_run`` keeps the curves (None when
        loaded from the cache)."""
        from avatarbench.methods.checkpoint import load_checkpoint, save_checkpoint

        p = self.params
        key = self.skinning_cache_key(train)
        path = Path(train.cache_dir) / f"skinning-{key}.pt" if train.cache_dir and train.dataset_version else None
        model = self._new_skinning()
        self.skinning_run = None
        cached = load_checkpoint(path, map_location=self.torch_device) if path is not None else None
        if cached is not None:
            model.load_state_dict(cached)
            model.eval()
            return model
        from avatarbench.methods.nn.skinning import train_skinning

        fit_part, val_part = self.skinning_split(train)
        validation = None if val_part is None else \
            _skinning_samples(val_part, p.skinning_points, [self.seed, 2], max_frames=p.skinning_val_frames)
        samples = _skinning_samples(fit_part, p.skinning_points, self.seed, max_frames=p.skinning_max_frames)
        self.skinning_run = train_skinning(model, samples, steps=p.skinning_steps, lr=p.skinning_lr,
                                           batch_frames=p.skinning_batch, n_points=p.skinning_points, seed=self.seed,
                                           device=self.device, validation=validation,
                                           eval_every=p.skinning_eval_every)
        if path is not None:
            save_checkpoint(path, model.state_dict())
        return model

    def skinning_cache_key(self, train: TrainData) -> str:
        """The key of the skinning networks in the shared cache: their settings
        (`skinning_config`), the data and the seed."""
        subjects = [(s.subject_id, s.cloth_type, len(s.frames)) for s in train.subjects]
        return hashlib.sha256(json.dumps({"config": skinning_config(self.params), "dataset": train.dataset_version,
                                          "seed": self.seed, "subjects": subjects, "version": "2"},
                                         sort_keys=True).encode()).hexdigest()[:20]

    def skinning_split(self, train: TrainData) -> tuple[TrainData, TrainData | None]:
        """The training subjects the skinning networks train on and those held out to validate
        them (None unless ``skinning_validation: subjects``; `hold_out_subjects`)."""
        p = self.params
        if p.skinning_validation == "none":
            return train, None
        held = hold_out_subjects([s.subject_id for s in train.subjects], p.skinning_val_share, self.seed)
        return (TrainData(tuple(s for s in train.subjects if s.subject_id not in held), train.dataset_version),
                TrainData(tuple(s for s in train.subjects if s.subject_id in held), train.dataset_version))

    @staticmethod
    def _subject_frame_info(subject: SubjectData, rest: tuple[np.ndarray, np.ndarray] | None = None
                            ) -> tuple[CanonicalBox, np.ndarray]:
        """The subject's canonical box and its normalised rest joints (``rest``: its rest body,
        when already computed)."""
        rest_v, rest_j = rest if rest is not None else _rest_body(subject)
        box = CanonicalBox.of_body(rest_v)
        return box, box.normalise(rest_j)

    # ----- the SDF losses -----------------------------------------------------------------

    def _tensor(self, a) -> torch.Tensor:
        import torch

        return torch.as_tensor(np.array(a, dtype=np.float32), device=self.torch_device)

    def _off_surface(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(batch, self.params.n_off, 3))

    def ground_truth_samples(self, frames: list[_SubjectFrame], rng: np.random.Generator
                             ) -> tuple[np.ndarray, np.ndarray]:
        """Alg. 1 / 2's points for ``frames``: x (B, n_surface + n_off, 3) in each frame's
        normalised cube, the first n_surface on its canonical surface, and their normals (B,
        n_surface + n_off, 3), zero off the surface.

        ``meta_points: depth`` (the official code's, data/cape_corr.py:474-485, 541, 556,
        580-583): n_surface of the frame's depth points on the canonical surface
        (`canonical_depth`), drawn without replacement (all of them, reordered, when n_surface
        is their number), with the canonical face normals; ``surface``: n_surface samples of
        the whole canonical mesh, uniform by area, with its face normals. Off the surface:
        n_off points uniform in the cube [-1, 1]^3 (models/__init__.py:141-150 draws as many
        as there are surface points)."""
        on, normals = [], []
        for fr in frames:
            if self.params.meta_points == "depth":
                depth = fr.depth if fr.posed is None else self._visit_depth(fr, rng)
                if depth is None:
                    raise ValueError(f"{self.spec.name}: meta_points: depth, but a frame of {fr.task} has no depth "
                                     "points on its canonical mesh (`canonical_depth`)")
                n = len(depth.points)
                pick = rng.choice(n, self.params.n_surface, replace=n < self.params.n_surface)
                pts, nrm = depth.points[pick], depth.normals[pick]
            else:
                pts, face = sample_surface(fr.canonical, self.params.n_surface, seed=rng)
                nrm = fr.canonical.face_normals()[face]
            on.append(fr.box.normalise(pts))
            normals.append(nrm)
        x = np.concatenate([np.stack(on), self._off_surface(len(frames), rng)], axis=1)
        normals = np.concatenate([np.stack(normals), np.zeros((len(frames), self.params.n_off, 3))], axis=1)
        return x, normals

    @staticmethod
    def _visit_depth(frame: _SubjectFrame, rng: np.random.Generator) -> CanonicalDepth:
        """A new depth view of a training frame (``training_views: per-visit``): its posed
        clothed mesh turned by MetaAvatar's training augmentation
        (`avatarbench.datasets.render.training_view_rotation`), rendered, and the points carried
        to the canonical mesh through the triangles they hit."""
        from avatarbench.datasets.render import rotated_view_hits, training_view_rotation

        hits = rotated_view_hits(frame.posed, training_view_rotation(rng), seed=int(rng.integers(2 ** 31)))
        points = np.einsum("nk,nkd->nd", hits.barycentric, frame.canonical.vertices[frame.canonical.faces[hits.faces]])
        return CanonicalDepth(points, frame.canonical.face_normals()[hits.faces], hits.faces, hits.barycentric)

    def fixed_samples(self, frames: list[_SubjectFrame], rng: np.random.Generator
                      ) -> tuple[np.ndarray, np.ndarray] | None:
        """The points of ``frames`` for a whole inner loop, or None to draw new ones at every
        inner step. ``meta_points: depth``: drawn once (`ground_truth_samples`), as the official
        code computes a batch's points once per outer iteration and reuses them in every inner
        step (metaavatar/training.py:184-203 in Alg. 1, 268-291 in Alg. 2); ``surface``: None."""
        return self.ground_truth_samples(frames, rng) if self.params.meta_points == "depth" else None

    def ground_truth_loss(self, frames: list[_SubjectFrame], rng: np.random.Generator,
                          field: Callable | None = None,
                          samples: tuple[np.ndarray, np.ndarray] | None = None) -> torch.Tensor:
        """IGR loss (with normals) on ground-truth canonical points of ``frames``
        (`ground_truth_samples`, or the given ``samples`` of these frames), for the method's
        field plus its regulariser, or for another ``field`` with `field`'s signature (see
        `field_loss`)."""
        import torch

        x, normals = samples if samples is not None else self.ground_truth_samples(frames, rng)
        x, normals = self._tensor(x), self._tensor(normals)
        on_mask = (torch.arange(x.shape[1], device=x.device) < self.params.n_surface).expand(len(frames), -1)
        return self.field_loss(self._tensor(np.stack([fr.pose for fr in frames])),
                               self._tensor(np.stack([fr.joints for fr in frames])), x, on_mask, field=field,
                               normals=normals)

    def field_loss(self, pose: torch.Tensor, joints: torch.Tensor, x: torch.Tensor, on_mask: torch.Tensor, *,
                   field: Callable | None = None, **terms: Any) -> torch.Tensor:
        """The SDF loss (`sdf_loss`'s total; ``terms``: its ``normals`` / ``valid``) at points
        ``x`` (B, N, 3) for poses and joints (B, 24, 3): of the method's field plus its
        regulariser (`field_and_regulariser`), or of another ``field`` with `field`'s
        signature, unregularised."""
        from avatarbench.methods.nn.sdf_loss import sdf_and_gradient, sdf_loss

        penalty = None
        if field is None:
            fn, penalty = self.field_and_regulariser(pose, joints)
        else:
            fn = field(pose, joints)
        f, g = sdf_and_gradient(fn, x)
        loss = sdf_loss(f, g, on_mask, **terms)["total"]
        return loss if penalty is None else loss + penalty

    def meta_optimizer(self, outer_lr: float) -> torch.optim.Optimizer:
        """Alg. 2's outer optimiser: Adam over `adapt_groups` (``outer_lr`` where a group sets
        no rate of its own)."""
        import torch

        return torch.optim.Adam(self.adapt_groups(outer_lr))

    def inner_schedule(self, m: int, rng: np.random.Generator) -> list[np.ndarray]:
        """The frames (indices into the M = ``m`` drawn frames) of each inner Adam step of Alg. 2,
        in batches of ``meta_batch`` (the last one smaller). ``inner_unit: passes`` (the official
        code): ``inner_steps`` passes over the M frames, each in a new random order, so
        inner_steps x ceil(M / meta_batch) steps; ``steps``: ``inner_steps`` steps in all,
        cycling over the batches in the order drawn."""
        p = self.params
        batch = p.meta_batch
        if p.inner_unit == "passes":
            out = []
            for _ in range(p.inner_steps):
                order = rng.permutation(m)
                out += [order[s:s + batch] for s in range(0, m, batch)]
            return out
        n_batches = -(-m // batch)
        return [np.arange(m)[(k % n_batches) * batch:(k % n_batches + 1) * batch] for k in range(p.inner_steps)]

    def modified_reptile(self, frames: list[_SubjectFrame], rng: np.random.Generator, *, epochs: float,
                         inner_lr: float, outer_lr: float) -> list[float]:
        """Alg. 2: per outer iteration a random subject/cloth-type task, a random number M of its
        frames, the inner Adam steps of `inner_schedule` on mini-batches of them, then the outer
        Adam step (`meta_optimizer`, per-group rates kept) towards the result. The draws of an
        epoch are `grouped_epoch`'s, the official sampler's: each frame once per epoch. The
        frames' points are `fixed_samples` for the iteration (``meta_points: depth``) or drawn
        at every inner step. A fractional ``epochs`` ends with the first share of one more
        epoch's draws (at least one)."""
        from avatarbench.methods.nn.reptile import modified_reptile_step

        tasks: dict[str, list[_SubjectFrame]] = {}
        for fr in frames:
            tasks.setdefault(fr.task, []).append(fr)
        names = sorted(tasks)
        groups = self.adapt_groups(inner_lr)
        outer = self.meta_optimizer(outer_lr)
        history = []
        whole = int(math.floor(epochs))
        share = epochs - whole
        for epoch in progress(range(whole + (share > 0)), f"{self.spec.name}: Alg. 2 epochs"):
            draws = grouped_epoch([len(tasks[name]) for name in names], rng)
            if epoch == whole:  # the fractional epoch
                draws = draws[:max(1, round(share * len(draws)))]
            for g, members in draws:
                chosen = [tasks[names[g]][i] for i in members]
                schedule = self.inner_schedule(len(chosen), rng)
                fixed = self.fixed_samples(chosen, rng)

                def loss(k, chosen=chosen, schedule=schedule, fixed=fixed):
                    rows = schedule[k]
                    return self.ground_truth_loss([chosen[i] for i in rows], rng,
                                                  samples=None if fixed is None else (fixed[0][rows], fixed[1][rows]))

                history.append(modified_reptile_step(groups, loss, inner_steps=len(schedule),
                                                     inner_lr=inner_lr, outer_optimizer=outer))
        return history

    # ----- fit ----------------------------------------------------------------------------

    def fit(self, subject: SubjectData) -> None:
        """Fine-tune the meta-learned model on the subject's canonicalised depth points.

        Points whose re-projection is farther than ``reprojection_threshold_m`` leave the
        surface term; with ``filtered_points: off_surface`` (the official code's
        ``sdf_with_mask``, utils/loss_functions.py:74-102) they still count in the off-surface
        and eikonal terms, with ``dropped`` in no term (`sdf_loss`'s ``filtered``)."""
        import torch

        if self.model is None:
            raise RuntimeError(f"{self.spec.name}: fit before prepare (no meta-learned model)")
        if not subject.frames:
            raise ValueError(f"{subject.subject_id}: no fitting frames")
        if any(f.depth_points is None for f in subject.frames):
            raise ValueError(f"{self.spec.name} fits depth frames: frames without depth_points were given")
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        self.model.load_state_dict(self._meta_state)  # every subject starts from the meta-learned model
        rest = _rest_body(subject)
        self.box, self.joints = self._subject_frame_info(subject, rest)
        self.rest_prior = None
        if self.skinning.body_prior:
            from avatarbench.methods.nn.skinning import BodyWeightsPrior

            self.rest_prior = BodyWeightsPrior(rest[0], subject.faces, subject.skinning_weights)
        canonical, valid = self.canonicalize(subject)
        self.kept_share = float(valid.mean())
        if not valid.any(axis=1).all():
            raise ValueError(f"{subject.subject_id}: a frame has no depth point that re-projects within "
                             f"{self.params.reprojection_threshold_m} m")
        poses = np.stack([f.pose for f in subject.frames])
        opt = torch.optim.Adam(self.adapt_groups(self.params.finetune_lr))
        n, batch, n_on = len(subject.frames), self.params.finetune_batch, self.params.n_surface
        self.finetune_losses = []
        for _ in progress(range(self.params.finetune_epochs), f"{self.spec.name}: fine-tuning epochs"):
            order = rng.permutation(n)
            for s in range(0, n, batch):
                idx = order[s:s + batch]
                pick = np.stack([rng.choice(canonical.shape[1], n_on, replace=canonical.shape[1] < n_on) for _ in idx])
                on = canonical[idx[:, None], pick]
                x = self._tensor(np.concatenate([self.box.normalise(on), self._off_surface(len(idx), rng)], axis=1))
                keep = np.concatenate([valid[idx[:, None], pick], np.ones((len(idx), self.params.n_off), bool)], axis=1)
                on_mask = (torch.arange(x.shape[1], device=x.device) < n_on).expand(len(idx), -1)
                joints = self._tensor(np.repeat(self.joints[None], len(idx), 0))
                loss = self.field_loss(self._tensor(poses[idx]), joints, x, on_mask,
                                       valid=torch.as_tensor(keep, device=x.device),
                                       filtered=self.params.filtered_points)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                self.finetune_losses.append(float(loss.detach()))

    def canonicalize(self, subject: SubjectData) -> tuple[np.ndarray, np.ndarray]:
        """Depth points of each frame in canonical space (F, N, 3) metres, and whether each
        re-projects within the threshold (F, N)."""
        import torch

        from avatarbench.methods.nn.skinning import BodyWeightsPrior

        out, valid = [], []
        with torch.no_grad():
            for f in subject.frames:
                extra = {}
                if self.skinning.body_prior:  # the frame's body registration gives the posed prior
                    posed_prior = BodyWeightsPrior(f.body.vertices, subject.faces, subject.skinning_weights)
                    extra = {"prior": self._tensor(posed_prior(f.depth_points))[None],
                             "canonical_prior": self.rest_prior.of_tensor}
                canonical, dist = self.skinning.reprojection_distance(self._tensor(f.depth_points)[None],
                                                                      self._tensor(f.bone_transforms)[None], **extra)
                out.append(canonical[0].double().cpu().numpy())
                valid.append(dist[0].cpu().numpy() <= self.params.reprojection_threshold_m)
        return np.stack(out), np.stack(valid)

    # ----- predict ------------------------------------------------------------------------

    def canonical_mesh(self, pose: np.ndarray) -> Mesh:
        """The SDF's surface for ``pose`` in the subject's canonical space (metres)."""
        import torch

        from avatarbench.methods.nn.extraction import extract_mesh

        with torch.no_grad():
            sdf = self.field(self._tensor(pose)[None], self._tensor(self.joints)[None])
            # the normalised cube [-1, 1]^3, at the suite's spacing converted from metres
            mesh = extract_mesh(lambda x: sdf(x[None])[0], spacing=self.params.spacing_m / self.box.half_size,
                                coarse=self.params.coarse, components=self.params.components,
                                device=self.torch_device, name=f"{self.spec.name} canonical")
        return Mesh(self.box.denormalise(mesh.vertices), mesh.faces, name=mesh.name)

    def extracted_mesh(self, query: AvatarQuery) -> Mesh:
        """The canonical surface as the grid extracts it for the query (metres)."""
        return self.canonical_mesh(query.pose)

    def predict(self, query: AvatarQuery) -> Mesh:
        import torch

        from avatarbench.datasets.lbs import skin

        canonical = self.canonical_mesh(query.pose)
        v = self._tensor(canonical.vertices)[None]
        with torch.no_grad():
            w = self.skinning.forward_weights(v, self.rest_prior.of_tensor(v) if self.rest_prior else None)
            transforms = posing_transforms(query.bone_transforms, self.params.extremity_transforms)
            posed = skin(v, w, self._tensor(transforms)[None])[0]
        return Mesh(posed.double().cpu().numpy(), canonical.faces, name=self.spec.name)


def skinning_config(params: CanonicalSDFParameters) -> dict[str, Any]:
    """The skinning keys that decide the skinning networks (their cache key, `_skinning_for`).
    The validation keys enter only when validation is on, as only then are they read."""
    config = {f.name: getattr(params, f.name) for f in fields(params) if f.name.startswith("skinning_")}
    if config["skinning_validation"] == "none":
        for k in ("skinning_validation", "skinning_val_share", "skinning_eval_every", "skinning_val_frames"):
            del config[k]
    return config


def _skinning_samples(train: TrainData, n_points: int, seed: int | Sequence[int], max_frames: int | None = 400):
    """Skinning-network training data: for up to ``max_frames`` training frames (None: every
    frame), the depth points (when rendered) and surface samples of the posed clothed mesh, with
    the weights of the nearest posed-body point."""
    from avatarbench.methods.nn.skinning import BodyWeightsPrior, SkinningSample

    rng = np.random.default_rng(seed)
    rest_priors = {id(s): BodyWeightsPrior(_rest_body(s)[0], s.faces, s.skinning_weights) for s in train.subjects}
    frames = [(s, f) for s in train.subjects for f in s.frames]
    if max_frames is not None and len(frames) > max_frames:
        frames = [frames[i] for i in np.sort(rng.choice(len(frames), max_frames, replace=False))]
    samples = []
    for subject, f in frames:
        clouds = [sample_surface(f.clothed, max(n_points, 2048), seed=rng)[0]]
        if f.depth_points is not None:
            clouds.append(f.depth_points)
        posed_prior = BodyWeightsPrior(f.body.vertices, f.body.faces, subject.skinning_weights)  # one tree per frame
        for pts in clouds:
            w = posed_prior(pts)
            samples.append(SkinningSample(pts.astype(np.float32), w.astype(np.float32),
                                          f.bone_transforms.astype(np.float32), rest_priors[id(subject)]))
    return samples


def _rest_body(subject: SubjectData) -> tuple[np.ndarray, np.ndarray]:
    """The subject's canonical (rest) body vertices (V, 3) and joints (24, 3), metres."""
    import torch

    with torch.no_grad():
        rest_v, rest_j = subject.body.rest_state(torch.as_tensor(subject.shape))
    return rest_v[0].double().cpu().numpy(), rest_j[0].double().cpu().numpy()
