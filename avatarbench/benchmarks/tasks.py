"""The benchmark tasks: what a cell of each kind fits, which queries it makes, how it scores a
prediction and which score rows it writes.

- `AvatarTask` (``task="avatar"``: MetaAvatar and its baselines): fit the method on a held-out
  subject's fine-tuning frames for the cell's data budget, query the pose of every frame of
  the suite's evaluation splits (every ``eval_frame_stride``-th), score each predicted clothed
  mesh under the suite's protocol.
- `ScanRegistrationTask` (``task="registration"``: LVD, chamfer-fit): register the body model
  to the scan of every ``frame_stride``-th frame of the subject; score each stage of the
  result (forward / body / body+d) under the registration protocol, plus the descent trace
  (error after each iteration, by body region) and the spread of the result.
- `ImageRegistrationTask` (``task="image"``: LVD's image variant and its baselines): the same
  for one image per query, one query per viewing angle (LVD Table 1's yaws).

The runner (`avatarbench.benchmarks.runner.run_cell`) owns timing and storage: it asks the
task for its queries, times ``method.predict`` on each and hands the prediction back to the
task to score. A query is an `avatarbench.methods.queries` object; a `Probe` pairs it with the
frame that scores it.
"""
from __future__ import annotations

import hashlib
import io
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar, Iterator

import numpy as np

from avatarbench.leaderboard.store import prediction_name
from avatarbench.methods.queries import AvatarQuery, ImageQuery, ScanQuery

__all__ = ["Task", "AvatarTask", "ScanRegistrationTask", "ImageRegistrationTask", "TASKS", "task_for", "Probe",
           "CellContext", "protocol_rows", "SCORE_COLUMNS"]

SCORE_COLUMNS = ["method", "subject", "cloth_type", "budget", "seed", "split", "stage", "iteration", "view", "action",
                 "frame", "metric", "value", "unit", "higher_is_better", "frame_status", "frame_error", "iou_method",
                 "mesh_sha256"]

_TRACE_LENGTH = 10  # the least a descent trace is reported over (LVD: converged within 10)


@dataclass(frozen=True, eq=False)
class CellContext:
    """What a task needs to run and score one cell: the cell, its dataset and method class,
    the protocol and where predicted meshes go."""

    cell: Any  # avatarbench.benchmarks.runner.Cell
    dataset: Any  # avatarbench.datasets.dataset.Dataset
    method_cls: type
    protocol: Any  # avatarbench.metrics.protocols.Protocol
    mesh_dir: Path
    eval_splits: tuple[str, ...] = ()

    @cached_property
    def joint_regressor(self) -> np.ndarray:
        """(24, V) joints from body vertices of the dataset's body model."""
        return self.dataset.body_model.joint_regressor()

    @cached_property
    def body_regions(self) -> dict[str, np.ndarray]:
        """Vertex masks of the body regions the descent trace is reported by."""
        from avatarbench.metrics.masks import BODY_REGIONS, part_mask

        return {name: part_mask(self.dataset.skinning_weights, parts) for name, parts in BODY_REGIONS.items()}


@dataclass(frozen=True, eq=False)
class Probe:
    """One query of a cell: the split and view its rows carry, the observed test frame (the
    ground truth, never shown to the method) and the query the method sees."""

    split: str
    view: int
    frame: Any  # avatarbench.datasets.frame.Frame
    query: Any

    @property
    def name(self) -> str:
        """The stem of the stored prediction (after its split or stage)."""
        return prediction_name(self.frame.action, self.frame.index, self.view)


def save_prediction(mesh, path: Path, **extras: np.ndarray) -> str:
    """Store a predicted mesh (NPZ, atomically; ``extras`` are per-vertex arrays such as a
    registration's uncertainty) and return the file's sha256, so metrics can be recomputed
    without re-running the method."""
    from avatarbench.geometry import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=mesh.vertices, faces=mesh.faces, **extras)  # float64: rescoring is exact
    atomic_write_bytes(path, buf.getvalue())
    return hashlib.sha256(buf.getvalue()).hexdigest()


def score_row(coords: dict, metric: str, value: float, *, status: str = "ok", error: str | None = None,
              iou_method: str | None = None, sha: str | None = None) -> dict:
    """One score row: the cell and frame ``coords`` (method ... frame), a metric and its value
    with the metric's declared unit and direction; ``status`` ``failed`` with the ``error``
    that says why for a frame scored with the protocol's penalties."""
    from avatarbench.metrics.declarations import metric_info

    return {**coords, **metric_info(metric).row_fields(), "value": float(value), "frame_status": status,
            "frame_error": error, "iou_method": iou_method, "mesh_sha256": sha}


def frame_coords(cell, split: str, frame, *, stage: str = "", iteration: int = -1, view: int = -1) -> dict:
    """The coordinates of a score row: the cell's method, subject, cloth type, budget and seed,
    and the frame's split, stage, iteration, view, action and index."""
    return {"method": cell.method, "subject": cell.subject, "cloth_type": cell.cloth_type,
            "budget": str(cell.budget), "seed": cell.seed, "split": split, "stage": stage, "iteration": iteration,
            "view": view, "action": frame.action, "frame": frame.index}


def protocol_rows(coords: dict, protocol, prediction, gt_frame, *, seed: int, gt_part_weights=None,
                  joint_regressor=None, error: str | None = None, sha: str | None = None) -> list[dict]:
    """Score ``prediction`` (a mesh, or None for a missing one) against ``gt_frame`` under
    ``protocol``: one row per protocol metric. A registration protocol scores the body fit
    against the frame's clothed surface and its body. The frame failed, its rows carry the
    protocol's penalties and its reason, when ``error`` says predict failed, or when the
    prediction cannot be scored: missing or empty (the method owed a mesh), NaN or inf
    coordinates, faces out of range, a point cloud."""
    from avatarbench.metrics.protocols import evaluate

    context = {"gt_body": gt_frame.body, "joint_regressor": joint_regressor} if protocol.needs_body else \
        {"gt_part_weights": gt_part_weights}
    row = evaluate(prediction, gt_frame.clothed, protocol, seed=seed, **context)
    reason = error or row["error"] or (None if row["status"] == "ok" else f"prediction {row['status']}")
    status = "ok" if reason is None else "failed"
    return [score_row(coords, m.key, row[m.key], status=status, error=reason, iou_method=row.get("iou_method"),
                      sha=sha) for m in protocol.metrics]


class Task(ABC):
    """One kind of benchmark task; see the module docstring. Subclasses name the method spec's
    ``task`` value they run and the query type their methods receive."""

    name: ClassVar[str]
    query_type: ClassVar[type]

    # -- cells -------------------------------------------------------------------------------
    @abstractmethod
    def budgets(self, suite) -> tuple[str, ...]:
        """The data budgets the suite's cells of this task run at."""

    @abstractmethod
    def protocol_name(self, suite) -> str | None:
        """The suite's protocol for this task."""

    def frame_stride(self, suite) -> int:
        """Every how-many-th frame of a subject the task queries (1: every frame)."""
        return 1

    # -- running -----------------------------------------------------------------------------
    fits_subjects: ClassVar[bool] = False  # whether `fit` runs per cell (timed as the fit stage)

    def fit(self, method, ctx: CellContext, observe_frame) -> int:
        """Per-subject fitting before the queries (tasks with ``fits_subjects``); returns the
        number of frames given to ``method.fit``. ``observe_frame(ref, test, view_index=None)``
        loads a frame with the method's observations (``view_index``: a fitting frame's depth
        view, `avatarbench.methods.observations.observe`)."""
        raise NotImplementedError

    @abstractmethod
    def probes(self, ctx: CellContext, observe_frame) -> Iterator[Probe]:
        """The cell's queries, in a fixed order."""

    @abstractmethod
    def score(self, ctx: CellContext, method, probe: Probe, prediction, error: str | None) -> list[dict]:
        """The score rows of one prediction (None with ``error`` when predict raised), after
        storing its meshes under ``ctx.mesh_dir``."""


class AvatarTask(Task):
    """Fit a subject's frames, animate to the query poses, score the clothed meshes."""

    name = "avatar"
    fits_subjects = True

    query_type = AvatarQuery

    def budgets(self, suite) -> tuple[str, ...]:
        return tuple(suite.budgets)

    def protocol_name(self, suite) -> str | None:
        return suite.protocol

    def frame_stride(self, suite) -> int:
        return int(suite.eval_frame_stride)

    def fit(self, method, ctx: CellContext, observe_frame) -> int:
        from avatarbench.methods.base import SubjectData

        cell, dataset = ctx.cell, ctx.dataset
        refs = [r for r in dataset.split_frames(cell.subject, "finetune", cell.budget)
                if r.cloth_type == cell.cloth_type]
        body, shape = dataset.subject_body(cell.subject)
        # the k-th fitting frame's depth view turns 45 k degrees, as MetaAvatar's fine-tuning loader
        # turns it (data/cape_corr.py:195-196)
        frames = tuple(observe_frame(r, test=False, view_index=k) for k, r in enumerate(refs, start=1))
        weights = dataset.subject_skinning_weights(cell.subject)
        method.fit(SubjectData(cell.subject, cell.cloth_type, body, shape, weights, dataset.faces, frames))
        return len(refs)

    def probes(self, ctx: CellContext, observe_frame) -> Iterator[Probe]:
        cell = ctx.cell
        oracle = not ctx.method_cls.spec.ranked
        for split in ctx.eval_splits:
            refs = [r for r in ctx.dataset.split_frames(cell.subject, split) if r.cloth_type == cell.cloth_type]
            for ref in refs[::cell.frame_stride]:  # the suite's eval_frame_stride, per split
                frame = observe_frame(ref, test=True)
                yield Probe(split, -1, frame, AvatarQuery.of_frame(frame, oracle=oracle))

    def score(self, ctx: CellContext, method, probe: Probe, prediction, error: str | None) -> list[dict]:
        from avatarbench.geometry import Mesh

        if prediction is not None and not isinstance(prediction, Mesh):
            prediction, error = None, (f"TypeError: {ctx.cell.method}.predict returned {type(prediction).__name__}, "
                                       "not a Mesh")
        sha = None
        if prediction is not None and prediction.n_vertices:
            sha = save_prediction(prediction, ctx.mesh_dir / f"{probe.split}-{probe.name}.npz")
        coords = frame_coords(ctx.cell, probe.split, probe.frame)
        return protocol_rows(coords, ctx.protocol, prediction, probe.frame, seed=ctx.cell.seed,
                             gt_part_weights=ctx.dataset.subject_skinning_weights(ctx.cell.subject), error=error,
                             sha=sha)


class ScanRegistrationTask(Task):
    """Register the body model to each test scan; score stages, descent and spread."""

    name = "registration"
    budget = "none"  # registration fits no per-subject frames: the method learns in `prepare`

    query_type = ScanQuery

    def budgets(self, suite) -> tuple[str, ...]:
        return (self.budget,)

    def protocol_name(self, suite) -> str | None:
        return suite.registration["protocol"]

    def frame_stride(self, suite) -> int:
        return int(suite.registration["frame_stride"])

    def _frames(self, ctx: CellContext, observe_frame):
        cell = ctx.cell
        refs = [r for r in ctx.dataset.split_frames(cell.subject, "all") if r.cloth_type == cell.cloth_type]
        for ref in refs[::cell.frame_stride]:
            yield observe_frame(ref, test=True)

    def probes(self, ctx: CellContext, observe_frame) -> Iterator[Probe]:
        body = ctx.dataset.body_model
        for frame in self._frames(ctx, observe_frame):
            yield Probe("test", -1, frame, ScanQuery.of_frame(frame, body))

    def score(self, ctx: CellContext, method, probe: Probe, prediction, error: str | None) -> list[dict]:
        from avatarbench.methods.base import Registration

        cell, frame = ctx.cell, probe.frame
        if prediction is not None and not isinstance(prediction, Registration):
            prediction, error = None, (f"TypeError: {cell.method}.predict returned {type(prediction).__name__}, "
                                       "not a Registration")
        stages = prediction.stages if prediction is not None else dict.fromkeys(method.registration_stages)
        rows = []
        for stage, mesh in stages.items():
            sha = None
            if mesh is not None and mesh.n_vertices:
                extras = {}
                if stage == "forward" and prediction.uncertainty is not None:
                    extras["uncertainty"] = np.asarray(prediction.uncertainty, dtype=np.float64)
                sha = save_prediction(mesh, ctx.mesh_dir / f"{stage}-{probe.name}.npz", **extras)
            rows += protocol_rows(frame_coords(cell, "test", frame, stage=stage, view=probe.view), ctx.protocol, mesh,
                                  frame, seed=cell.seed, joint_regressor=ctx.joint_regressor, error=error, sha=sha)
        if prediction is None:
            return rows
        forward = frame_coords(cell, "test", frame, stage="forward", view=probe.view)
        if prediction.uncertainty is not None:
            rows.append(score_row(forward, "uncertainty_mm", float(np.mean(prediction.uncertainty)) * 1000))
        if prediction.init_spread_m is not None:
            rows.append(score_row(forward, "init_spread_mm", prediction.init_spread_m * 1000))
        trace = prediction.trace
        if trace is None:
            return rows
        rows.append(score_row(forward, "iterations", trace.iterations))
        rows.append(score_row(forward, "converged", float(trace.converged)))
        # a converged descent stays where it stopped: pad to the method's iteration cap so every
        # frame contributes to every iteration's mean
        pad = max(0, max(_TRACE_LENGTH, trace.max_iterations) + 1 - len(trace.vertices))
        steps = list(zip(trace.vertices, trace.seconds)) + [(trace.vertices[-1], trace.seconds[-1])] * pad
        for k, (verts, seconds) in enumerate(steps):
            at = frame_coords(cell, "test", frame, stage="forward", iteration=k, view=probe.view)
            err = np.linalg.norm(verts - frame.body.vertices, axis=1) * 100
            rows.append(score_row(at, "descent_vertex_error_cm", err.mean()))
            for region, mask in ctx.body_regions.items():
                rows.append(score_row(at, f"descent_vertex_error_cm_{region}", err[mask].mean()))
            rows.append(score_row(at, "descent_seconds", seconds))
        return rows


class ImageRegistrationTask(ScanRegistrationTask):
    """Estimate the body from one image of each test frame, one query per viewing angle."""

    name = "image"

    query_type = ImageQuery

    def probes(self, ctx: CellContext, observe_frame) -> Iterator[Probe]:
        with_pose = "gt_pose" in ctx.method_cls.spec.inputs  # unranked references only (`MethodSpec`)
        body = ctx.dataset.body_model
        for frame in self._frames(ctx, observe_frame):
            for yaw in sorted(frame.views or ()):
                yield Probe("test", int(round(yaw)), frame, ImageQuery.of_frame(frame, body, yaw, with_pose=with_pose))


TASKS: dict[str, Task] = {t.name: t for t in (AvatarTask(), ScanRegistrationTask(), ImageRegistrationTask())}


def task_for(spec) -> Task:
    """The task a method spec names (``spec.task``)."""
    if spec.task not in TASKS:
        raise ValueError(f"{spec.name}: unknown task {spec.task!r}; tasks: {', '.join(TASKS)}")
    return TASKS[spec.task]


def timed_predict(method, query, clock: dict) -> tuple[Any, str | None]:
    """``method.predict(query)`` and the error line when it raised; adds its wall and CPU
    seconds to ``clock``."""
    w, c = time.perf_counter(), time.process_time()
    try:
        prediction, error = method.predict(query), None
    except Exception as exc:  # a failed frame gets the protocol's penalties
        prediction, error = None, f"{type(exc).__name__}: {exc}"
    clock["wall_s"] += time.perf_counter() - w
    clock["cpu_s"] += time.process_time() - c
    return prediction, error
