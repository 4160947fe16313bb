"""The adapter contract: what a method receives and what it must return.

The harness owns data, timing and scoring; an adapter only learns and predicts. A method is a
class with a declarative `MethodSpec`, parameters in its constructor, heavy work in `prepare`
(cross-subject training, optional) and `fit` (per subject), and a pure `predict`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from avatarbench.datasets.frame import Frame
from avatarbench.geometry import Mesh
from avatarbench.methods.params import (EXTRACTION_KEYS, PRIOR_KEYS, NoParameters, build_params,
                                        check_parameters_class, learns_skinning, owns_extraction, training_keys)
from avatarbench.methods.queries import AvatarQuery, ImageQuery, ScanQuery

__all__ = ["MethodSpec", "Method", "SubjectData", "TrainData", "AvatarQuery", "ScanQuery", "ImageQuery",
           "Registration", "REGISTRATION_STAGES", "TASK_NAMES", "STATUSES", "INPUTS", "FIT_INPUTS",
           "PRIVILEGED_FIT_INPUTS"]

# the stages of a registration, in the order of LVD's Table 2: the network's own vertices, a
# body-model fit, and the fit with free per-vertex displacements
# a registration's stages: the method's own output, the body model fitted to it (and refined on
# the scan), that body with free per-vertex offsets, and the body fitted as LVD's official code
# fits it (to the forward vertices only: `body_fitting.fit_to_vertices_official`)
REGISTRATION_STAGES = ("forward", "body", "body+d", "official")

# what a spec may declare, checked when it is defined
TASK_NAMES = ("avatar", "registration", "image")  # the tasks: `avatarbench.benchmarks.tasks`
STATUSES = ("complete", "partial", "reference")
INPUTS = ("depth", "scan", "image", "gt_pose")
# what a method fits a subject on (avatar methods: the fine-tuning frames it reads; registration
# and image methods: the query's observation), as a table's "fits on" column names it.
# "registered" and "ground-truth" are privileged: MetaAvatar fits a test subject on depth points
# only, and real captures come without registered clothed meshes.
FIT_INPUTS = {"depth": "depth points", "registered": "registered meshes", "body": "body model only",
              "scan": "scans", "image": "images", "ground-truth": "ground truth"}
PRIVILEGED_FIT_INPUTS = ("registered", "ground-truth")


@dataclass(frozen=True)
class MethodSpec:
    """Declarative metadata of a method, checked when it is defined.

    ``task`` is ``"avatar"`` (fit a subject's frames, predict the clothed mesh for the poses
    of `AvatarQuery`), ``"registration"`` (learn on the training subjects in `prepare`, then
    register the body model to each test scan of a `ScanQuery`; `fit` is not called) or
    ``"image"`` (the same, from one view of an `ImageQuery`). ``status`` is ``"complete"``,
    ``"partial"`` or ``"reference"`` (a sanity baseline). ``citation`` names the paper
    (authors, title, venue; empty for the harness's own references) and ``description`` says
    in one sentence what the method is.

    ``presets`` map a preset name (``smoke``, ``paper``) to constructor parameters (the keys
    of the method's ``Parameters``); ``ranked=False`` keeps a method (the ground-truth
    oracle) out of rankings. ``inputs`` names observations the harness must render for
    the method's frames and queries: ``"depth"`` gives every fitting / training frame and
    every query MetaAvatar's depth points (`avatarbench.datasets.render.frame_with_depth`);
    ``"scan"`` a simulated scan (`avatarbench.datasets.scan.frame_with_scan`); ``"image"``
    normal-map / silhouette views (`avatarbench.datasets.views.frame_with_views`: LVD's four
    yaws for queries, four seeded yaws per training frame); ``"gt_pose"`` the ground-truth
    pose in image queries (unranked image references only).

    ``fits_on`` (a key of `FIT_INPUTS`) says what the method fits a subject on, for the
    tables' "fits on" column: ``depth`` (depth points only, as MetaAvatar), ``registered``
    (the frames' registered clothed meshes), ``body`` (the body model and pose only), ``scan``,
    ``image``, ``ground-truth`` (oracles). Left empty it is ``scan`` or ``image`` for those
    tasks and ``registered`` for an avatar method: its fitting frames carry the registered
    meshes, so that is the claim to make unless the method declares less.
    """

    name: str
    title: str
    citation: str = ""
    description: str = ""
    version: str = "1"
    presets: dict[str, dict[str, Any]] = field(default_factory=lambda: {"smoke": {}, "paper": {}})
    status: str = "complete"
    ranked: bool = True
    inputs: tuple[str, ...] = ()
    task: str = "avatar"
    fits_on: str = ""

    def __post_init__(self):
        where = f"method {self.name!r}"
        if self.task not in TASK_NAMES:
            raise ValueError(f"{where}: task {self.task!r} is not one of {', '.join(TASK_NAMES)}")
        if self.status not in STATUSES:
            raise ValueError(f"{where}: status {self.status!r} is not one of {', '.join(STATUSES)}")
        if isinstance(self.inputs, str):
            raise ValueError(f"{where}: inputs is a tuple of names, got the string {self.inputs!r} "
                             f"(write inputs=({self.inputs!r},))")
        object.__setattr__(self, "inputs", tuple(self.inputs))  # a list from a config reads the same
        for name in self.inputs:
            if name not in INPUTS:
                raise ValueError(f"{where}: input {name!r} is not one of {', '.join(INPUTS)}")
        # the queries of a task carry what its inputs render: a scan, or a view
        needs = {"registration": "scan", "image": "image"}.get(self.task)
        if needs and needs not in self.inputs:
            raise ValueError(f"{where}: task {self.task!r} needs input {needs!r}, inputs are {self.inputs}")
        if not self.fits_on:
            object.__setattr__(self, "fits_on", {"registration": "scan", "image": "image"}.get(self.task, "registered"))
        if self.fits_on not in FIT_INPUTS:
            raise ValueError(f"{where}: fits_on {self.fits_on!r} is not one of {', '.join(FIT_INPUTS)}")
        if self.fits_on in ("depth", "scan", "image") and self.fits_on not in self.inputs:
            raise ValueError(f"{where}: fits_on {self.fits_on!r} needs input {self.fits_on!r}, inputs are "
                             f"{self.inputs}")
        if "gt_pose" in self.inputs:
            if self.task != "image":
                raise ValueError(f"{where}: input 'gt_pose' is for image methods (task 'image'), task is "
                                 f"{self.task!r}")
            if self.ranked:
                raise ValueError(f"{where}: input 'gt_pose' gives the ground truth; only unranked references "
                                 "(MethodSpec(ranked=False)) may ask for it")


@dataclass(frozen=True, eq=False)
class SubjectData:
    """What `Method.fit` sees for one subject: only the frames the protocol allows.

    Attributes:
        subject_id, cloth_type: identity of the subject and its outfit.
        body: the subject's `BodyModel` (24 parts, ``pose(shape, rotations, transl)``).
        shape: (1, S) the subject's body shape for ``body``.
        skinning_weights: (V, 24); faces: (F, 3) the shared topology.
        frames: the fitting frames (clothed, body, canonical meshes, pose, transl, bone
            transforms, joints, and depth points / normals where the task renders them).
    """

    subject_id: str
    cloth_type: str
    body: Any
    shape: Any
    skinning_weights: np.ndarray
    faces: np.ndarray
    frames: tuple[Frame, ...]

    def posed_body(self, query: AvatarQuery) -> Mesh:
        """The subject's unclothed body in the query's pose and translation (on CPU, float64
        vertices in metres, the shared topology)."""
        import torch

        posed = self.body.pose(self.shape, torch.as_tensor(query.pose)[None], torch.as_tensor(query.transl)[None])
        return Mesh(posed.vertices[0].detach().cpu().numpy(), self.faces)


@dataclass(frozen=True, eq=False)
class TrainData:
    """What `Method.prepare` sees: the training subjects' data (all their frames).

    ``dataset_version`` identifies the data; ``cache_dir``, when set, is a folder where a
    method may keep artefacts shared across methods and configs (e.g. skinning networks
    several methods train identically), keyed by what they depend on.
    """

    subjects: tuple[SubjectData, ...]
    dataset_version: str = ""
    cache_dir: Path | None = None


@dataclass(frozen=True, eq=False)
class Registration:
    """What a registration method's `predict` returns.

    ``stages`` maps stage names of `REGISTRATION_STAGES` to body meshes on the dataset's
    topology; the harness scores each. ``trace`` (a `DescentTrace`: vertices and seconds after
    each iteration) feeds the convergence analysis; ``uncertainty`` (V,) metres is the
    per-vertex spread under perturbed restarts (LVD Eq. 3); ``init_spread_m`` the mean
    per-vertex spread of converged vertices over random initialisations.
    """

    stages: dict[str, Mesh]
    trace: Any = None
    uncertainty: np.ndarray | None = None
    init_spread_m: float | None = None

    def __post_init__(self):
        unknown = set(self.stages) - set(REGISTRATION_STAGES)
        if unknown or not self.stages:
            raise ValueError(f"registration stages must be among {REGISTRATION_STAGES}, got {sorted(self.stages)}")


class _TrainingKeys:
    """`Method.prepare_keys`: the training keys of the class's ``Parameters``, derived."""

    def __get__(self, obj: Any, owner: type) -> tuple[str, ...]:
        return training_keys(owner.Parameters)


class Method:
    """Base class of adapters. Subclasses set ``spec`` and ``Parameters`` and implement `fit`
    and `predict`.

    ``Parameters`` is a dataclass of `avatarbench.methods.params` fields, each a training key
    (read by `prepare`) or an inference key; the constructor validates the given parameters
    against it and keeps them as ``self.params`` (attribute access). The harness keys a cell
    by the method's name, preset parameters, seed, the dataset version and the protocol
    (`avatarbench.benchmarks.runner.Cell.key`), and a prepared checkpoint by the training
    keys only (`prepare_keys`), so changing an inference key reuses it."""

    spec: ClassVar[MethodSpec]
    Parameters: ClassVar[type] = NoParameters
    # the keys `prepare` depends on, derived from ``Parameters``
    prepare_keys: ClassVar[tuple[str, ...]] = _TrainingKeys()  # type: ignore[assignment]

    def __init_subclass__(cls, **kwargs: Any):
        super().__init_subclass__(**kwargs)
        if "prepare_keys" in cls.__dict__:
            raise TypeError(f"{cls.__qualname__}: prepare_keys is derived from Parameters; declare the keys "
                            "`prepare` reads with training(...) and the others with inference(...)")
        check_parameters_class(cls.Parameters)
        spec = cls.__dict__.get("spec")
        groups = ((owns_extraction, EXTRACTION_KEYS, "extraction"), (learns_skinning, PRIOR_KEYS, "priors"))
        for owned, keys, block in groups:
            if spec is None or not owned(cls):  # the suite's `extraction:` and `priors:` set these, never a preset
                continue
            for preset, values in spec.presets.items():
                set_here = sorted(set(values) & set(keys))
                if set_here:
                    raise TypeError(f"{cls.__qualname__}: preset {preset!r} sets {', '.join(set_here)}, which "
                                    f"belong to the harness's {block} (a suite's `{block}:`); remove them from "
                                    "the preset")

    @property
    def registration_stages(self) -> tuple[str, ...]:
        """The stages a registration method's `Registration` holds (`REGISTRATION_STAGES` by
        default): a frame whose `predict` fails gets the protocol's penalties for each."""
        return REGISTRATION_STAGES

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        """``params``: the keys of ``Parameters`` (a preset's, plus overrides); a
        `avatarbench.methods.params.ParameterError` names unknown, missing or mistyped ones."""
        self.seed = seed
        self.device = device
        self.params = build_params(type(self), params)

    @classmethod
    def needs_prepare(cls) -> bool:
        """Whether the method overrides `prepare` (the harness skips it otherwise)."""
        return cls.prepare is not Method.prepare

    def prepare(self, train: TrainData) -> None:
        """Optional cross-subject training (skinning networks, meta-learning, ...).

        The harness runs it once per (method config, dataset version) and keeps the result as
        a checkpoint: implement `prepared_state` and `load_prepared_state` so later cells and
        runs reuse it instead of training again.
        """

    def prepared_state(self) -> Any:
        """What `prepare` learned, as weights only: tensors, Python numbers and strings, ``None``,
        and dicts, lists and tuples of them (`avatarbench.methods.checkpoint`); the harness
        refuses anything else when it saves the checkpoint."""
        return None

    def load_prepared_state(self, state: Any) -> None:
        """Restore what `prepared_state` returned (instead of running `prepare`)."""

    def fit(self, subject: SubjectData) -> None:
        """Per-subject fitting on exactly the frames given."""
        raise NotImplementedError

    def predict(self, query: "AvatarQuery | ScanQuery | ImageQuery") -> "Mesh | Registration":
        """The posed mesh for a query frame (a `Registration` for registration methods). Must
        not change the method's state."""
        raise NotImplementedError

    def extracted_mesh(self, query: AvatarQuery) -> Mesh:
        """For a method whose surface the harness's extraction meshes
        (`avatarbench.methods.params.owns_extraction`): the mesh as marching cubes made it, in
        metres in the frame it was extracted in, before any posing. `check_method` measures its
        grid spacing against the suite's. The default is `predict` (a method that extracts in
        posed space); a method that extracts in a canonical space and then poses the mesh
        returns the canonical one."""
        return self.predict(query)
