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

__all__ = ["MethodSpec", "Method", "SubjectData", "TrainData", "Query", "Registration", "REGISTRATION_STAGES"]

# the stages of a registration, in the order of LVD's Table 2: the network's own vertices, a
# body-model fit, and the fit with free per-vertex displacements
REGISTRATION_STAGES = ("forward", "body", "body+d")


@dataclass(frozen=True)
class MethodSpec:
    """Declarative metadata of a method.

    ``presets`` map a preset name (``smoke``, ``paper``) to constructor parameters;
    ``status`` is ``"complete"``, ``"partial"`` or ``"reference"`` (a sanity baseline);
    ``ranked=False`` keeps a method (the ground-truth oracle) out of rankings; ``reported``
    holds numbers the paper prints, by table, for display beside reproduced ones.
    ``inputs`` names observations the harness must render for the method's frames and
    queries: ``"depth"`` gives every fitting / training frame and every query MetaAvatar's
    depth points (`avatarbench.datasets.render.frame_with_depth`); ``"scan"`` a simulated scan
    (`avatarbench.datasets.scan.frame_with_scan`); ``"image"`` normal-map / silhouette views
    (`avatarbench.datasets.views.frame_with_views`: LVD's four yaws for queries, four seeded
    yaws per training frame); ``"gt_pose"`` the ground-truth pose in image queries (unranked
    references only). ``task`` is ``"avatar"`` (fit a subject's
    frames, predict the clothed mesh for query poses) or ``"registration"`` (learn on the
    training subjects in `prepare`, then predict the body mesh from each test scan alone;
    `fit` is not called).
    """

    name: str
    title: str
    paper: str = ""
    version: str = "1"
    presets: dict[str, dict[str, Any]] = field(default_factory=lambda: {"smoke": {}, "paper": {}})
    status: str = "complete"
    ranked: bool = True
    reported: dict[str, Any] = field(default_factory=dict)
    inputs: tuple[str, ...] = ()
    task: str = "avatar"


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

    def posed_body(self, query: "Query") -> Mesh:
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
class Query:
    """What `Method.predict` sees for one test frame: the pose, never the ground truth.

    ``pose`` (24, 3) axis-angle, ``transl`` (3,), ``bone_transforms`` (24, 4, 4), ``joints``
    (24, 3); ``depth_points`` / ``depth_normals`` (N, 3) where the task gives an observation;
    ``scan_points`` (N, 3) the scan to register, for body-fitting methods (whose queries carry
    no pose: ``pose``, ``bone_transforms`` and ``joints`` are then None); ``view`` (a
    `avatarbench.datasets.views.ViewImage`) the single image of image-based body estimation.
    ``oracle_mesh`` is set only for methods whose spec is not ranked (the ground-truth oracle).
    """

    pose: np.ndarray | None
    transl: np.ndarray | None
    bone_transforms: np.ndarray | None
    joints: np.ndarray | None
    depth_points: np.ndarray | None = None
    depth_normals: np.ndarray | None = None
    oracle_mesh: Mesh | None = None
    scan_points: np.ndarray | None = None
    body: Any = None
    view: Any = None

    @classmethod
    def from_frame(cls, frame: Frame, *, oracle: bool = False) -> "Query":
        """The query for a test frame: its pose and observations; the ground truth only for
        an oracle."""
        return cls(frame.pose, frame.transl, frame.bone_transforms, frame.joints, frame.depth_points,
                   frame.depth_normals, oracle_mesh=frame.clothed if oracle else None, scan_points=frame.scan_points)

    @classmethod
    def scan_of_frame(cls, frame: Frame, body: Any) -> "Query":
        """A registration query: the frame's scan and the body model to fit (its topology and
        parameterisation, not the subject's shape), no pose or skeleton."""
        if frame.scan_points is None:
            raise ValueError(f"{frame.subject}/{frame.action}/{frame.index}: frame has no scan")
        return cls(None, None, None, None, scan_points=frame.scan_points, body=body)

    @classmethod
    def registration_queries(cls, frame: Frame, body: Any, spec: "MethodSpec") -> list[tuple[int, "Query"]]:
        """A registration method's queries of a frame, as (view, query): one per view (yaw in
        degrees) for image methods, one scan query (view -1) otherwise."""
        if "image" not in spec.inputs:
            return [(-1, cls.scan_of_frame(frame, body))]
        with_pose = "gt_pose" in spec.inputs
        if with_pose and spec.ranked:
            raise ValueError(f"{spec.name}: input 'gt_pose' gives the ground truth; only unranked references "
                             "(MethodSpec(ranked=False)) may ask for it")
        return [(int(round(yaw)), cls.view_of_frame(frame, body, yaw, with_pose=with_pose))
                for yaw in sorted(frame.views or ())]

    @classmethod
    def view_of_frame(cls, frame: Frame, body: Any, yaw_deg: float, *, with_pose: bool = False) -> "Query":
        """An image query: one view of the frame and the body model to fit. ``with_pose`` also
        gives the ground-truth pose and translation, for unranked references only (the mean
        body posed like the subject)."""
        if not frame.views or float(yaw_deg) not in frame.views:
            raise ValueError(f"{frame.subject}/{frame.action}/{frame.index}: frame has no view at yaw {yaw_deg}")
        pose = (frame.pose, frame.transl) if with_pose else (None, None)
        return cls(*pose, None, None, body=body, view=frame.views[float(yaw_deg)])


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


class Method:
    """Base class of adapters. Subclasses set ``spec`` and implement `fit` and `predict`.

    The harness keys a cell by the method's name, preset parameters, seed, the dataset
    version and the protocol (`avatarbench.benchmarks.runner.Cell.key`)."""

    spec: ClassVar[MethodSpec]
    # the parameters `prepare` depends on; None: all of them. Naming them lets the harness reuse
    # a checkpoint when only inference settings change.
    prepare_keys: ClassVar[tuple[str, ...] | None] = None

    @property
    def registration_stages(self) -> tuple[str, ...]:
        """The stages a registration method's `Registration` holds (`REGISTRATION_STAGES` by
        default): a frame whose `predict` fails gets the protocol's penalties for each."""
        return REGISTRATION_STAGES

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        self.seed = seed
        self.device = device
        self.params = params

    def require_params(self, params: dict, required) -> dict:
        """``params`` as a dict, or a clear error naming the ``required`` keys it lacks and the
        presets to start from."""
        missing = [k for k in required if k not in params]
        if missing:
            raise ValueError(f"{self.spec.name}: missing parameter(s) {missing}; start from a preset "
                             f"({sorted(self.spec.presets)})")
        return dict(params)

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
        """What `prepare` learned, in a form ``torch.save`` can write (tensors, dicts)."""
        return None

    def load_prepared_state(self, state: Any) -> None:
        """Restore what `prepared_state` returned (instead of running `prepare`)."""

    def fit(self, subject: SubjectData) -> None:
        """Per-subject fitting on exactly the frames given."""
        raise NotImplementedError

    def predict(self, query: Query) -> "Mesh | Registration":
        """The posed mesh for a query frame (a `Registration` for registration methods). Must
        not change the method's state."""
        raise NotImplementedError
