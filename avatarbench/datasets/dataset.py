"""The interface the harness reads a dataset through, and the split protocol of the synthetic data.

A dataset has training and held-out (test) subjects, each in one or more cloth types, each doing
actions (sequences of frames) on one body-model topology. For a held-out subject the
MetaAvatar protocol splits the frames three ways: ``finetune`` (the fine-tuning actions without
the interpolation frames, subsampled by a data budget), ``interpolation`` (every
``interpolation_every``-th frame of the fine-tuning actions, from ``interpolation_offset``) and
``extrapolation`` (the unseen test actions). ``train`` / ``val`` are every frame of a training /
validation subject, ``all`` every frame of any subject (registration scores a test subject's
every frame).

Data budgets are named by the frames they keep: ``all`` (every fine-tuning frame), ``every-<k>``
(every k-th frame of each sequence) and ``one-per-sequence`` (the first frame of each).
MetaAvatar's own selection on CAPE (every 5th frame first, list positions, the middle frame)
is `avatarbench.datasets.metaavatar_split.MetaAvatarSplit`, which the ``cape`` dataset uses
with ``protocol: metaavatar``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Iterator

import numpy as np

from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.frame import Frame

__all__ = ["Dataset", "FrameRef", "SplitProtocol", "BUDGETS", "RENAMED_BUDGETS", "SPLITS", "check_budget", "check_split",
           "check_subject_splits", "subject_split"]

BUDGETS = ("all", "every-2", "every-5", "every-10", "every-20", "one-per-sequence")
# the names budgets had before they were named by what they keep: for a helpful error, and to
# leave cells stored under them out of tables
RENAMED_BUDGETS = {"1": "all", "2": "every-2", "5": "every-5", "10": "every-10", "20": "every-20",
                    "one": "one-per-sequence"}

_SPLIT_WORDS = {"train": "training", "val": "validation", "test": "test"}
SPLITS = ("train", "val", "all", "finetune", "interpolation", "extrapolation")


def check_budget(budget: Any) -> str:
    """``budget`` as one of `BUDGETS`, or a `DatasetError` naming it and the known ones."""
    name = str(budget)
    if name in BUDGETS:
        return name
    hint = f" ({name!r} is now named {RENAMED_BUDGETS[name]!r})" if name in RENAMED_BUDGETS else ""
    raise DatasetError(f"unknown data budget {budget!r}{hint}; budgets: {', '.join(BUDGETS)}")


@dataclass(frozen=True)
class FrameRef:
    """Where a frame lives in a dataset."""

    subject: str
    cloth_type: str
    action: str
    index: int


def check_subject_splits(protocol) -> None:
    """A split protocol's ``train_subjects``, ``val_subjects`` and ``test_subjects`` are
    disjoint and there is a test subject; else a `DatasetError` naming the problem."""
    subjects = protocol.train_subjects + protocol.val_subjects + protocol.test_subjects
    twice = sorted({s for s in subjects if subjects.count(s) > 1})
    if twice:
        raise DatasetError(f"subject(s) {twice} are in more than one of train, val and test subjects")
    if not protocol.test_subjects:
        raise DatasetError("no test subjects")


def check_split(protocol, subject: str, split: str) -> None:
    """A `DatasetError` unless ``split`` is a known split that applies to ``subject``: ``all``
    to any subject, ``train`` / ``val`` to their own subjects, the test splits to test subjects."""
    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; splits: {', '.join(SPLITS)}")
    if split == "all":
        return
    own = subject_split(protocol, subject)
    if split in ("train", "val") and own != split:
        raise DatasetError(f"{subject} is a {_SPLIT_WORDS[own]} subject, not a {_SPLIT_WORDS[split]} one")
    if split not in ("train", "val") and own != "test":
        raise DatasetError(f"{subject} is a {_SPLIT_WORDS[own]} subject; only split {own!r} applies")


def subject_split(protocol, subject: str) -> str:
    """``train``, ``val`` or ``test``: the split protocol's group ``subject`` is in."""
    for name, ids in (("train", protocol.train_subjects), ("val", protocol.val_subjects),
                      ("test", protocol.test_subjects)):
        if subject in ids:
            return name
    raise DatasetError(f"subject {subject!r} is in no split")


@dataclass(frozen=True)
class SplitProtocol:
    """Which subjects and actions a dataset's splits hold (see the module docstring)."""

    train_subjects: tuple[str, ...]
    test_subjects: tuple[str, ...]
    finetune_actions: tuple[str, ...]
    test_actions: tuple[str, ...]
    interpolation_every: int
    interpolation_offset: int
    val_subjects: tuple[str, ...] = ()

    def __post_init__(self):
        groups = {"train_subjects": self.train_subjects, "val_subjects": self.val_subjects,
                  "test_subjects": self.test_subjects, "finetune_actions": self.finetune_actions,
                  "test_actions": self.test_actions}
        for key, names in groups.items():
            if isinstance(names, str) or not all(isinstance(n, str) for n in names):
                raise DatasetError(f"{key} must be a list of names, got {names!r}")
        check_subject_splits(self)
        both = sorted(set(self.finetune_actions) & set(self.test_actions))
        if both:  # a test action's frames would reach fit
            raise DatasetError(f"action(s) {both} are both fine-tuning and test actions")
        every, offset = self.interpolation_every, self.interpolation_offset
        if not (isinstance(every, int) and isinstance(offset, int) and every >= 2 and 0 <= offset < every):
            raise DatasetError(f"interpolation holds out frames t % every == offset: every must be an integer >= 2 "
                               f"and 0 <= offset < every, got every={every!r}, offset={offset!r}")

    def subject_split(self, subject: str) -> str:
        return subject_split(self, subject)

    def select(self, subject: str, refs: list[FrameRef], split: str, budget: str = "all") -> list[FrameRef]:
        """The frames of ``refs`` (one subject's, in order) that ``split`` holds."""
        check_split(self, subject, split)
        if split in ("all", "train", "val"):
            return list(refs)
        if split == "extrapolation":
            return [r for r in refs if r.action in self.test_actions]
        every, offset = self.interpolation_every, self.interpolation_offset
        if split == "interpolation":
            return [r for r in refs if r.action in self.finetune_actions and r.index % every == offset]
        pool = [r for r in refs if r.action in self.finetune_actions and r.index % every != offset]
        budget = check_budget(budget)
        if budget == "one-per-sequence":
            firsts: dict = {}
            for r in pool:
                firsts.setdefault((r.cloth_type, r.action), r)
            return list(firsts.values())
        stride = 1 if budget == "all" else int(budget.split("-", 1)[1])
        out = []
        for key in dict.fromkeys((r.cloth_type, r.action) for r in pool):
            out += [r for r in pool if (r.cloth_type, r.action) == key][::stride]
        return out


class Dataset(ABC):
    """A dataset the harness runs suites on: subjects, their body shapes and frames.

    Subclasses set ``name`` (the suite's ``dataset: {name: ...}``), ``faces`` (F, 3) and
    ``split_protocol``, and implement the abstract members. `locator` returns what a worker
    process needs to open the same data again (`avatarbench.datasets.registry.reopen_dataset`).
    """

    name: ClassVar[str]
    faces: np.ndarray
    split_protocol: SplitProtocol

    @property
    @abstractmethod
    def version(self) -> str:
        """Identifies the data: a new version is new cells."""

    @property
    def content_sha256(self) -> str | None:
        """sha256 of the frames' bytes where the dataset records one (the gate compares it),
        else None. A version names how data were made; this names what they are."""
        return None

    @property
    def made_with(self) -> dict:
        """The package versions (``packages``), Python and CPU the data were made with, where
        the dataset records them (generated data do), else empty."""
        return {}

    @property
    @abstractmethod
    def skinning_weights(self) -> np.ndarray:
        """(V, 24) per-vertex part weights of the shared topology; rows sum to 1."""

    def subject_skinning_weights(self, subject: str) -> np.ndarray:
        """(V, 24) the part weights of ``subject``'s own body model (a gendered model's, on
        CAPE): what its frames are skinned with and its metric part masks come from."""
        return self.skinning_weights

    @property
    @abstractmethod
    def body_model(self) -> Any:
        """The `BodyModel` a registration fits (its topology and parameterisation)."""

    @abstractmethod
    def subject_body(self, subject: str) -> tuple[Any, Any]:
        """(body model, shape (1, S) tensor) that pose the subject's minimally clothed body."""

    @abstractmethod
    def cloth_types(self, subject: str) -> list[str]:
        """The cloth types the subject is recorded in."""

    @abstractmethod
    def frame_refs(self, subject: str | None = None) -> Iterator[FrameRef]:
        """Every frame (of one subject), in a fixed order: subject, cloth type, action, index."""

    @abstractmethod
    def load(self, ref: FrameRef) -> Frame:
        """The frame ``ref`` names; a `DatasetError` naming the file when it is missing or bad."""

    @abstractmethod
    def locator(self) -> dict:
        """JSON-able description that opens this dataset again (name, path, options)."""

    @property
    def train_subjects(self) -> tuple[str, ...]:
        return self.split_protocol.train_subjects

    @property
    def test_subjects(self) -> tuple[str, ...]:
        return self.split_protocol.test_subjects

    def split_frames(self, subject: str, split: str, budget: str = "all") -> list[FrameRef]:
        """Frames of one subject for a split (see the module docstring); ``budget`` applies to
        ``finetune``."""
        return self.split_protocol.select(subject, list(self.frame_refs(subject)), split, budget)
