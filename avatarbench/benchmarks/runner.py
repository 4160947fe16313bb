"""Expand a suite into cells, run them, store the results; resume where a run stopped.

A cell is one method (with its preset) x one held-out subject x cloth type x data budget x seed.
What a cell fits, queries and scores is its method's task (`avatarbench.benchmarks.tasks`:
avatar, scan registration or image registration); the runner opens the dataset, trains
across subjects once per method config (`prepare`, checkpointed), times ``fit`` and every
``predict``, and stores the cell's rows. A cell's key is a hash of the method config (and the
method's version from 2 on), the dataset version, the protocol and the cell's coordinates: a
cell already stored as ok is skipped (``overwrite`` re-runs it); a cell that raises is stored as
failed with its traceback, one none of whose predictions could be scored as failed with their
reasons, and the run goes on.
"""
from __future__ import annotations

import hashlib
import json
import resource
import sys
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from avatarbench.benchmarks.denormals import flush_denormals
from avatarbench.benchmarks.suite import Suite

__all__ = ["Cell", "expand_cells", "run_cell", "run_suite", "store_failed_cell", "RunSummary", "method_facts",
           "last_error_line"]

# a cell's timings table: one row per harness stage
TIMING_COLUMNS = ["stage", "wall_s", "cpu_s", "peak_memory_mb"]


@dataclass(frozen=True)
class Cell:
    """One unit of work: a method at a preset (``params``: all its parameter values, defaults
    included, as sorted items) on one held-out subject in one cloth type, at a data budget
    (`avatarbench.datasets.dataset.BUDGETS`, or ``none`` for tasks that fit no per-subject
    frames) and seed, under a protocol."""

    method: str
    preset: str
    params: tuple
    subject: str
    cloth_type: str
    budget: str
    seed: int
    dataset_version: str
    protocol: str
    frame_stride: int = 1  # every how-many-th frame a cell queries (registration) or scores (avatar)
    method_version: str = "1"  # the spec's version: a method whose numbers changed makes new cells

    @property
    def key(self) -> str:
        fields = {**self.__dict__, "params": list(self.params)}
        if self.method_version == "1":  # version 1 hashes as before, so results stored under it stay valid
            del fields["method_version"]
        # a protocol whose numbers changed (a fix against its reference code) is a new cell;
        # revision 1 hashes as before, so results stored under it stay valid
        revision = _protocol_revision(self.protocol)
        if revision != 1:
            fields["protocol_revision"] = revision
        if self.frame_stride == 1:
            del fields["frame_stride"]
        payload = json.dumps(fields, sort_keys=True, default=str)
        return hashlib.sha256(payload.encode()).hexdigest()[:20]

    def label(self) -> str:
        stride = f" frame-stride={self.frame_stride}" if self.frame_stride != 1 else ""
        return f"{self.method} {self.subject}/{self.cloth_type} budget={self.budget}{stride} seed={self.seed}"


def _protocol_revision(name: str) -> int:
    from avatarbench.metrics.protocols import PROTOCOLS

    return getattr(PROTOCOLS.get(name), "revision", 1)


@dataclass
class RunSummary:
    """What `run_suite` did: cell counts; ``failures`` (method, cell label, key, the last line
    of the error) of the cells that failed; ``repaired`` (cell label, what was damaged) of
    stored cells found damaged and run again."""

    total: int
    skipped: int
    ran: int
    failed: int
    failures: list = field(default_factory=list)
    repaired: list = field(default_factory=list)
    iou_fallbacks: dict = field(default_factory=dict)  # method -> [frames whose exact IoU fell back, frames]
    # method -> [failed frames, frames, the first failed frame's reason] of the cells that ran ok
    failed_frames: dict = field(default_factory=dict)


def expand_cells(suite: Suite, dataset, method_filter: list[str] | None = None) -> list[Cell]:
    """Every cell of ``suite`` on ``dataset`` (a `avatarbench.datasets.dataset.Dataset`), in a
    fixed order."""
    from avatarbench.benchmarks.suite import SuiteError, suite_entries
    from avatarbench.benchmarks.tasks import task_for
    from avatarbench.methods.params import resolve_params
    from avatarbench.methods.registry import get_method

    if method_filter:  # method names (all their entries) or entry labels
        unknown = sorted(set(method_filter) - {m["name"] for m in suite.methods} - {m["label"] for m in suite.methods})
        if unknown:
            raise ValueError(f"method(s) {unknown} are not in suite {suite.name!r}")
    suite_entries(suite)  # two entries of one configuration are refused
    subjects = None
    cells = []
    for m in suite.methods:
        if method_filter and m["name"] not in method_filter and m["label"] not in method_filter:
            continue
        cls = get_method(m["name"])
        # every value, defaults and the suite's extraction included: the key
        params = resolve_params(cls, m["preset"], m["params"], extraction=suite.extraction, priors=suite.priors,
                                compute=suite.entry_compute(m))
        task = task_for(cls.spec)
        protocol = task.protocol_name(suite)
        if protocol is None:
            raise SuiteError(f"suite {suite.name!r}: method {m['name']!r} needs the suite's protocol")
        if subjects is None:
            subjects = suite_test_subjects(suite, dataset)
        for subject in subjects:
            for cloth in dataset.cloth_types(subject):
                for budget in task.budgets(suite):
                    for seed in suite.seeds:
                        cells.append(Cell(m["name"], m["preset"], tuple(sorted(params.items())), subject, cloth,
                                          budget, seed, dataset.version, protocol, task.frame_stride(suite),
                                          str(cls.spec.version)))
    return cells


def suite_test_subjects(suite: Suite, dataset) -> list[str]:
    """The held-out subjects whose cells ``suite`` runs: its ``test_subjects`` (checked against
    the data's), else every test subject of ``dataset``."""
    from avatarbench.benchmarks.suite import SuiteError

    subjects = list(dataset.test_subjects)
    if suite.test_subjects is None:
        return subjects
    unknown = sorted(set(suite.test_subjects) - set(subjects))
    if unknown:
        raise SuiteError(f"suite {suite.name!r}: test_subjects {unknown} are not test subjects of the data "
                         f"({', '.join(subjects)})")
    return [s for s in subjects if s in suite.test_subjects]


def _peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


class _Stage:
    """Wall and CPU seconds of a block, and the process's peak memory after it."""

    def __init__(self, name: str, rows: list):
        self.name, self.rows = name, rows

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.rows.append({"stage": self.name, "wall_s": time.perf_counter() - self.wall,
                          "cpu_s": time.process_time() - self.cpu, "peak_memory_mb": _peak_memory_mb()})
        return False


def training_data(dataset, method_cls, seed: int, cache_dir: Path | None = None):
    """`TrainData` of a dataset's training subjects (every frame of each subject/cloth type),
    with the observations the method asks for."""
    from avatarbench.methods.base import SubjectData, TrainData
    from avatarbench.methods.observations import observe

    subjects = []
    for sid in dataset.train_subjects:
        body, shape = dataset.subject_body(sid)
        for cloth in dataset.cloth_types(sid):
            refs = [r for r in dataset.split_frames(sid, "train") if r.cloth_type == cloth]
            frames = tuple(observe(dataset.load(r), method_cls.spec, seed, test=False) for r in refs)
            subjects.append(SubjectData(sid, cloth, body, shape, dataset.subject_skinning_weights(sid), dataset.faces,
                                        frames))
    return TrainData(tuple(subjects), dataset_version=dataset.version, cache_dir=cache_dir)


def _restore_prepared(method, path: Path, name: str) -> bool:
    """Load checkpoint ``path`` into ``method``; False (with a `CheckpointWarning`) when it is
    not to be trusted or does not restore the method."""
    import warnings

    from avatarbench.methods.checkpoint import CheckpointWarning, load_checkpoint

    state = load_checkpoint(path)
    if state is None:
        return False
    try:
        method.load_prepared_state(state)
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:  # a state of another shape
        warnings.warn(f"checkpoint {path} does not restore {name} ({exc}): training again", CheckpointWarning,
                      stacklevel=2)
        return False
    return True


def _prepare(method, cell: Cell, dataset, results_dir: Path, timings: list) -> None:
    """Cross-subject training on the training subjects, once per method config and dataset
    version: the checkpoint is written weights-only with its sha256 (`avatarbench.methods.checkpoint`)
    and later cells load it. A checkpoint that is damaged, replaced, unverified or refused is
    trained again (with a `CheckpointWarning`), never trusted."""
    from avatarbench.methods.checkpoint import save_checkpoint

    # only what training depends on: changing an inference key reuses the checkpoint
    params = [(k, v) for k, v in cell.params if k in method.prepare_keys]
    key = hashlib.sha256(json.dumps({"params": params, "method": cell.method, "seed": cell.seed,
                                     "version": method.spec.version, "dataset": cell.dataset_version},
                                    sort_keys=True, default=str).encode()).hexdigest()[:20]
    path = results_dir / "checkpoints" / f"{cell.method}-{key}.pt"
    if path.exists():
        with _Stage("load-checkpoint", timings):  # kept when the load fails: the time was spent
            if _restore_prepared(method, path, cell.method):
                return
    train = training_data(dataset, type(method), cell.seed, cache_dir=results_dir / "checkpoints" / "shared")
    with _Stage("prepare", timings):
        method.prepare(train)
    save_checkpoint(path, method.prepared_state())


def run_cell(cell: Cell, dataset_locator: dict, results_dir: str, suite_name: str, eval_splits: tuple[str, ...],
             device: str = "cpu", suite_source: str = "", suite_text: str = "") -> str:
    """Run one cell and store it; returns its status. Safe to call in a worker process.

    ``dataset_locator`` opens the dataset (`avatarbench.datasets.registry.reopen_dataset`).
    The runs row keeps the suite's source (a path or ``avatarbench:<name>``), its YAML text and
    that text's sha256, so tables render from the store alone and a suite file changed since
    the run can be reported."""
    import torch

    from avatarbench.benchmarks.tasks import SCORE_COLUMNS, CellContext, task_for, timed_predict
    from avatarbench.datasets.registry import reopen_dataset
    from avatarbench.leaderboard.store import ResultsStore
    from avatarbench.methods.observations import observe
    from avatarbench.methods.registry import get_method
    from avatarbench.metrics.protocols import get_protocol

    from avatarbench.benchmarks.determinism import deterministic_cuda

    flush_denormals()  # a worker process: before its first torch operation
    deterministic_cuda(device)
    store = ResultsStore(results_dir)
    store.remove_stale_temporaries(cell.key)  # left by an earlier worker of this cell that was killed
    started = datetime.now(timezone.utc)
    t0 = time.perf_counter()
    timings: list[dict] = []
    rows: list[dict] = []
    status, error, n_fit_frames, facts = "ok", None, None, {}
    torch.manual_seed(cell.seed)
    np.random.seed(cell.seed)
    try:
        dataset = reopen_dataset(dataset_locator, expect_version=cell.dataset_version)
        cls = get_method(cell.method)
        facts = method_facts(cls)
        method = cls(seed=cell.seed, device=device, **dict(cell.params))
        task = task_for(cls.spec)

        def observe_frame(ref, test: bool, view_index: int | None = None):
            return observe(dataset.load(ref), cls.spec, cell.seed, test=test, view_index=view_index)

        if cls.needs_prepare():
            _prepare(method, cell, dataset, Path(results_dir), timings)
        ctx = CellContext(cell, dataset, cls, get_protocol(cell.protocol), Path(results_dir) / "meshes" / cell.key,
                          tuple(eval_splits))
        if task.fits_subjects:
            with _Stage("fit", timings):
                n_fit_frames = task.fit(method, ctx, observe_frame)
        clock = {"stage": "predict", "wall_s": 0.0, "cpu_s": 0.0, "peak_memory_mb": 0.0}
        reasons: list[str | None] = []  # per query: why it failed, None when it scored
        for probe in task.probes(ctx, observe_frame):
            prediction, frame_error = timed_predict(method, probe.query, clock)
            probe_rows = task.score(ctx, method, probe, prediction, frame_error)
            reasons.append(_failure_reason(probe_rows, ctx.protocol))
            rows += probe_rows
        clock["peak_memory_mb"] = _peak_memory_mb()
        timings.append(clock)
        if reasons and all(r is not None for r in reasons):
            status, error = "failed", _every_frame_failed(reasons)
    except Exception as exc:
        status, error = "failed", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
    run = _run_row(cell, dataset_locator, suite_name, eval_splits, device, suite_source, suite_text, status=status,
                   error=error, method=facts, n_fit_frames=n_fit_frames, started=started,
                   duration_s=time.perf_counter() - t0)
    scores = pd.DataFrame(rows, columns=SCORE_COLUMNS)
    store.write_cell(cell.key, run, scores, pd.DataFrame(timings, columns=TIMING_COLUMNS))
    return status


def _failure_reason(rows: list[dict], protocol) -> str | None:
    """Why a query's prediction could not be scored (every row of a protocol metric failed),
    or None."""
    scored = [r for r in rows if r["metric"] in protocol.keys]
    if scored and all(r["frame_status"] == "failed" for r in scored):
        return scored[0]["frame_error"] or "failed"
    return None


def _every_frame_failed(reasons: list[str]) -> str:
    """A cell's error when none of its queries could be scored: the commonest reason first."""
    from collections import Counter

    counts = Counter(reasons).most_common()
    text = "; ".join(f"{reason} ({n} frame{'s' if n != 1 else ''})" for reason, n in counts[:3])
    more = f"; {len(counts) - 3} other reasons" if len(counts) > 3 else ""
    return (f"FailedPrediction: none of the cell's {len(reasons)} predictions could be scored (each got the "
            f"protocol's penalties): {text}{more}")


def method_facts(method_cls: type) -> dict:
    """What a runs row records of a method: its spec's ``method_version``, ``ranked`` and
    ``fits_on``, and where its code comes from (`avatarbench.methods.provenance`)."""
    from avatarbench.methods.provenance import method_provenance

    spec = method_cls.spec
    return {"method_version": spec.version, "ranked": spec.ranked, "fits_on": spec.fits_on,
            **method_provenance(method_cls)}


def _run_row(cell: Cell, dataset_locator: dict, suite_name: str, eval_splits: tuple[str, ...], device: str,
             suite_source: str, suite_text: str, *, status: str, error: str | None, method: dict, n_fit_frames,
             started: datetime, duration_s: float) -> dict:
    """A cell's runs row: identity, config, the method's facts (`method_facts`; None where the
    method could not be loaded), the suite, status and provenance."""
    from avatarbench.leaderboard.store import provenance
    from avatarbench.methods.provenance import PROVENANCE_FIELDS

    facts = {**dict.fromkeys(("method_version", "ranked", "fits_on", *PROVENANCE_FIELDS)), **method}
    return {
        "method": cell.method, **facts, "preset": cell.preset,
        "method_config": dict(cell.params),
        "subject": cell.subject, "cloth_type": cell.cloth_type, "budget": str(cell.budget), "seed": cell.seed,
        "frame_stride": cell.frame_stride,
        "dataset": dataset_locator.get("name"), "dataset_version": cell.dataset_version, "protocol": cell.protocol,
        "dataset_locator": json.dumps(dataset_locator, sort_keys=True),
        "protocol_revision": _protocol_revision(cell.protocol),
        "suite": suite_name, "suite_source": suite_source, "suite_text": suite_text,
        "suite_sha256": hashlib.sha256(suite_text.encode()).hexdigest() if suite_text else None,
        "eval_splits": list(eval_splits), "dataset_path": dataset_locator.get("path", dataset_locator.get("root")),
        "status": status, "error": error, "started": started.isoformat(), "device": device,
        "n_fit_frames": n_fit_frames,
        "duration_s": duration_s, **_dataset_inputs(dataset_locator), **provenance(),
    }


def _dataset_inputs(locator: dict) -> dict:
    """The data a cell was scored on, beyond its version: the frames' content sha256 and the
    package versions they were made with (what the gate checks a baseline's inputs against);
    None where the dataset records neither or cannot be opened (a failed cell says why)."""
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.datasets.registry import reopen_dataset

    try:
        dataset = reopen_dataset(locator)
    except (DatasetError, OSError, KeyError, ValueError):
        return {"dataset_content_sha256": None, "dataset_made_with": None}
    return {"dataset_content_sha256": dataset.content_sha256, "dataset_made_with": dataset.made_with or None}


def store_failed_cell(cell: Cell, dataset_locator: dict, results_dir: str, suite_name: str,
                      eval_splits: tuple[str, ...], device: str = "cpu", suite_source: str = "",
                      suite_text: str = "", *, error: str) -> None:
    """Store ``cell`` as failed with ``error`` (same arguments as `run_cell`): for a worker that
    died before `run_cell` could store the cell itself (killed by its scheduler, out of memory),
    so the cell is listed as failed and the next run runs it again."""
    from avatarbench.benchmarks.tasks import SCORE_COLUMNS
    from avatarbench.leaderboard.store import ResultsStore

    facts = {}
    try:
        from avatarbench.methods.registry import get_method

        facts = method_facts(get_method(cell.method))
    except Exception:  # the run row is still worth writing without them
        pass
    run = _run_row(cell, dataset_locator, suite_name, eval_splits, device, suite_source, suite_text, status="failed",
                   error=error, method=facts, n_fit_frames=None, started=datetime.now(timezone.utc), duration_s=0.0)
    ResultsStore(results_dir).write_cell(cell.key, run, pd.DataFrame(columns=SCORE_COLUMNS),
                                         pd.DataFrame(columns=TIMING_COLUMNS))


def run_suite(suite: Suite, *, results_dir: str | Path, data_dir: str | Path | None = None,
              methods: list[str] | None = None, overwrite: bool = False, jobs: int = 1,
              device: str = "cpu", progress: bool = True, executor=None) -> RunSummary:
    """Run every cell of ``suite`` that is not stored yet (all with ``overwrite``).

    ``device`` is handed to each method (``cpu`` or ``cuda``); it is not part of the cell key.
    ``executor`` (an `avatarbench.benchmarks.executors.Executor`: local processes, Ray,
    Slurm) runs the cells; by default ``jobs`` local processes. Whichever runs them, one cell
    per method that trains across subjects runs first, so the others load its checkpoint.
    """
    from tqdm import tqdm

    from avatarbench.benchmarks.executors import LocalExecutor
    from avatarbench.datasets.registry import open_dataset
    from avatarbench.leaderboard.store import ResultsStore

    flush_denormals()  # before data generation starts torch's threads
    dataset = open_dataset(suite.dataset, data_dir=data_dir, base_dir=suite.base_dir, progress=progress)
    for assumption in getattr(dataset, "assumptions", ()):  # e.g. a CAPE subject without a minimal shape
        print(f"note: {dataset.name}: {assumption}", file=sys.stderr)
    cells = expand_cells(suite, dataset, methods)
    store = ResultsStore(results_dir)
    todo = []
    summary = RunSummary(total=len(cells), skipped=0, ran=0, failed=0)
    for c in cells:
        state = store.check(c.key)
        if state is not None and state.status == "damaged":
            summary.repaired.append((c.label(), state.problem))
            print(f"re-running damaged cell {c.label()}: {state.problem}", file=sys.stderr)
        if overwrite or state is None or state.status != "ok":
            todo.append(c)
    summary.skipped = len(cells) - len(todo)
    bar = tqdm(total=len(todo), desc=f"suite {suite.name}", unit="cell", disable=not progress, file=sys.stderr)
    args = (dataset.locator(), str(results_dir), suite.name, suite.eval_splits, device, suite.source, suite.text)

    def done(cell: Cell, status: str) -> None:
        summary.ran += 1
        if status == "ok":
            scores = store.read_cell("scores", cell.key)
            if "iou_method" in scores.columns and len(scores):
                frames = scores.drop_duplicates(["split", "stage", "view", "action", "frame"])
                counts = summary.iou_fallbacks.setdefault(cell.method, [0, 0])
                counts[0] += int((frames["iou_method"] == "sampled-fallback").sum())
                counts[1] += len(frames)
                failed = frames[frames["frame_status"] == "failed"] if "frame_status" in frames.columns else frames[:0]
                tally = summary.failed_frames.setdefault(cell.method, [0, 0, None])
                tally[0], tally[1] = tally[0] + len(failed), tally[1] + len(frames)
                if len(failed) and tally[2] is None and "frame_error" in failed.columns:
                    tally[2] = failed["frame_error"].iloc[0]
        else:
            summary.failed += 1
            state = store.check(cell.key)
            error = state.run["error"].iloc[0] if state is not None and state.run is not None else None
            summary.failures.append((cell.method, cell.label(), cell.key, last_error_line(error)))
        bar.update(1)

    def started(cell: Cell) -> None:
        bar.set_postfix_str(cell.label())

    executor = executor if executor is not None else LocalExecutor(jobs)
    try:
        if executor.prepare_first:
            from avatarbench.methods.registry import get_method

            # One cell per method that trains across subjects runs first, so the workers
            # load its checkpoint instead of all training it at once.
            first_of = {}
            for cell in todo:
                if cell.method not in first_of and get_method(cell.method).needs_prepare():
                    first_of[cell.method] = cell
            for cell, status in executor.run_prepare_wave(list(first_of.values()), args, started):
                done(cell, status)
            todo = [c for c in todo if c not in first_of.values()]
        for cell, status in executor.run(todo, args, started):
            done(cell, status)
    finally:
        executor.close()
        bar.close()
    return summary


def last_error_line(error) -> str:
    """The exception line of a stored error (message, then traceback): its first line."""
    if not isinstance(error, str) or not error.strip():
        return "(no error recorded)"
    return error.strip().splitlines()[0]
