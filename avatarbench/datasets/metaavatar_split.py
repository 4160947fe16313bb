"""MetaAvatar's CAPE split, as its released code selects frames (taconite/MetaAvatar-release).

- Every frame list is a sequence's frame files in name order; positions in it are what every
  rule below counts, not frame numbers (CAPE's release has gaps in its numbering).
- ``preprocess/build_dataset.sh`` keeps every 5th position first (``cape_lite.py``,
  ``--sampling_rate 5``): the *subsampled* list. Training subjects train on it.
- Each held-out (subject, cloth type) has its own fine-tuning and test actions
  (``jobs/splits``). A data budget of rate k fine-tunes on the subsampled list's
  ``[::k]``, or, when k exceeds half its length, on ``[len // 2::k]``: the middle frame
  (``depth2mesh/data/cape_corr.py`` 162-170). MetaAvatar's rates 1, 2, 5, 10, 20 and 10000 are
  the budgets ``all``, ``every-2`` ... ``every-20`` and ``one-per-sequence``.
- Extrapolation scores the test actions' subsampled lists (``fine_tune_avatar.py`` with
  ``--test-subsampling-rate 1 --test-start-offset 0``).
- Interpolation scores the fine-tuning actions at full frame rate, positions 5, 15, 25, ...
  (``run_single_evaluation.sh``: ``--test-subsampling-rate 10 --test-start-offset 5`` on
  ``CAPE_test_sampling-rate-1``; the same loader rule takes the middle frame of a sequence
  shorter than 20 frames). These are the odd positions 1, 3, 5, ... of the subsampled list,
  so with budgets ``all`` and ``every-5`` (and ``one-per-sequence`` when the middle position is
  odd) some interpolation frames are also fine-tuning frames: that is the released protocol,
  kept so its numbers can be reproduced.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from avatarbench.datasets.dataset import FrameRef, check_budget, check_split, check_subject_splits, subject_split
from avatarbench.datasets.errors import DatasetError

__all__ = ["MetaAvatarSplit", "BUDGET_RATES", "budget_positions"]

# MetaAvatar's subsampling rates (jobs/splits, fifth column) by the budget names of this toolkit
BUDGET_RATES = {"all": 1, "every-2": 2, "every-5": 5, "every-10": 10, "every-20": 20, "one-per-sequence": 10000}


def budget_positions(n: int, rate: int, offset: int = 0) -> list[int]:
    """Positions of a list of ``n`` frames that MetaAvatar's loader keeps at ``rate`` from
    ``offset``: ``[offset::rate]``, or ``[n // 2::rate]`` when ``rate`` exceeds half the list
    (``cape_corr.py`` 162-170; for a budget, the subsampled list from 0)."""
    return list(range(n // 2, n, rate)) if rate > n // 2 else list(range(offset, n, rate))


@dataclass(frozen=True)
class MetaAvatarSplit:
    """The split above for one dataset. ``actions[subject][cloth] = (finetune, test)``; a test
    subject's cloth types are the ones listed; training subjects use every sequence."""

    train_subjects: tuple[str, ...]
    test_subjects: tuple[str, ...]
    actions: Mapping[str, Mapping[str, tuple[tuple[str, ...], tuple[str, ...]]]]
    subsample: int = 5
    interpolation_every: int = 10
    interpolation_offset: int = 5
    val_subjects: tuple[str, ...] = field(default=())

    def __post_init__(self):
        check_subject_splits(self)
        unlisted = [s for s in self.test_subjects if not self.actions.get(s)]
        if unlisted:
            raise DatasetError(f"the MetaAvatar split lists fine-tuning and test actions per test subject and cloth "
                               f"type; none for {unlisted}")
        for subject, cloths in self.actions.items():
            if subject not in self.test_subjects:
                raise DatasetError(f"actions are listed for {subject!r}, which is not a test subject")
            for cloth, (finetune, test) in cloths.items():
                both = sorted(set(finetune) & set(test))
                if both:
                    raise DatasetError(f"{subject}/{cloth}: action(s) {both} are both fine-tuning and test actions")
                if not finetune:
                    raise DatasetError(f"{subject}/{cloth}: no fine-tuning actions")
        for key in ("subsample", "interpolation_every"):
            if not (isinstance(getattr(self, key), int) and getattr(self, key) >= 1):
                raise DatasetError(f"{key} must be a positive integer, got {getattr(self, key)!r}")
        if not 0 <= self.interpolation_offset < self.interpolation_every:
            raise DatasetError(f"interpolation_offset must be in [0, {self.interpolation_every}), "
                               f"got {self.interpolation_offset!r}")

    def subject_split(self, subject: str) -> str:
        return subject_split(self, subject)

    def cloth_types(self, subject: str, present: list[str]) -> list[str]:
        """A test subject's listed cloth types (each must be among ``present``); every cloth
        type ``present`` for another subject."""
        if subject not in self.test_subjects:
            return list(present)
        listed = sorted(self.actions[subject])
        absent = [c for c in listed if c not in present]
        if absent:
            raise DatasetError(f"{subject}: cloth type(s) {absent} of the split have no sequences; found "
                               f"{', '.join(present) or 'none'}")
        return listed

    def select(self, subject: str, refs: list[FrameRef], split: str, budget: str = "all") -> list[FrameRef]:
        """The frames of ``refs`` (one subject's, in order) that ``split`` holds."""
        check_split(self, subject, split)
        if split == "all":
            return list(refs)
        if split in ("train", "val"):
            return [r for seq in _sequences(refs).values() for r in seq[::self.subsample]]
        rate = BUDGET_RATES[check_budget(budget)]
        out = []
        for (cloth, action), seq in _sequences(refs).items():
            if cloth not in self.actions[subject]:
                continue
            finetune, test = self.actions[subject][cloth]
            sub = seq[::self.subsample]
            if split == "extrapolation" and action in test:
                out += sub
            elif split == "interpolation" and action in finetune:
                out += [seq[i] for i in budget_positions(len(seq), self.interpolation_every,
                                                         self.interpolation_offset)]
            elif split == "finetune" and action in finetune:
                out += [sub[i] for i in budget_positions(len(sub), rate)]
        return out


def _sequences(refs: list[FrameRef]) -> dict[tuple[str, str], list[FrameRef]]:
    """``refs`` grouped by (cloth type, action), each in frame order (list positions)."""
    out: dict[tuple[str, str], list[FrameRef]] = {}
    for r in sorted(refs, key=lambda r: (r.cloth_type, r.action, r.index)):
        out.setdefault((r.cloth_type, r.action), []).append(r)
    return out
