"""Expand a suite into cells, run them, store the results; resume where a run stopped.

A cell is one method (with its preset) x one held-out subject x cloth type x data budget x seed.
An avatar method's cell fits the method on the subject's fine-tuning frames for that budget,
predicts every frame of the suite's evaluation splits, and scores each prediction under the
suite's protocol. A registration method's cell (budget ``all``, split ``test``) registers the
body to the scan of every ``frame_stride``-th frame of the subject and scores each stage of the
result (forward / body / body+d) under the suite's registration protocol, with the descent's
error after each iteration (split ``descent``) for the convergence analysis. Its key
is a hash of the method config, the dataset version, the protocol and the cell's coordinates:
a cell already stored as ok is skipped (``overwrite`` re-runs it); a cell that raises is
stored as failed with its traceback and the run goes on.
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

__all__ = ["Cell", "expand_cells", "run_suite", "RunSummary"]


@dataclass(frozen=True)
class Cell:
    method: str
    preset: str
    params: tuple
    subject: str
    cloth_type: str
    budget: int | str
    seed: int
    dataset_version: str
    protocol: str

    @property
    def key(self) -> str:
        fields = {**self.__dict__, "params": list(self.params)}
        # a protocol whose numbers changed (a fix against its reference code) is a new cell;
        # revision 1 hashes as before, so results stored under it stay valid
        revision = _protocol_revision(self.protocol)
        if revision != 1:
            fields["protocol_revision"] = revision
        payload = json.dumps(fields, sort_keys=True, default=str)
        return hashlib.sha256(payload.encode()).hexdigest()[:20]

    def label(self) -> str:
        return f"{self.method} {self.subject}/{self.cloth_type} budget={self.budget} seed={self.seed}"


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


def _method_params(method_cls, preset: str, params: dict) -> dict:
    presets = method_cls.spec.presets
    if preset not in presets:
        raise ValueError(f"method {method_cls.spec.name!r} has no preset {preset!r}; presets: {', '.join(presets)}")
    return {**presets[preset], **params}


def expand_cells(suite: Suite, dataset, method_filter: list[str] | None = None) -> list[Cell]:
    """Every cell of ``suite`` on ``dataset`` (a `SyntheticCape`), in a fixed order."""
    from avatarbench.methods.registry import get_method

    from avatarbench.benchmarks.suite import SuiteError

    cells = []
    for m in suite.methods:
        if method_filter and m["name"] not in method_filter:
            continue
        cls = get_method(m["name"])
        params = _method_params(cls, m["preset"], m["params"])
        registration = cls.spec.task == "registration"
        protocol = suite.registration["protocol"] if registration else suite.protocol
        if protocol is None:
            raise SuiteError(f"suite {suite.name!r}: method {m['name']!r} needs the suite's protocol")
        for subject in dataset.splits["test_subjects"]:
            for cloth in dataset.subject(subject)["cloth_types"]:
                for budget in ((_registration_budget(suite),) if registration else suite.budgets):
                    for seed in suite.seeds:
                        cells.append(Cell(m["name"], m["preset"], tuple(sorted(params.items())), subject, cloth,
                                          budget, seed, dataset.manifest["version"], protocol))
    if method_filter:
        unknown = sorted(set(method_filter) - {m["name"] for m in suite.methods})
        if unknown:
            raise ValueError(f"method(s) {unknown} are not in suite {suite.name!r}")
    return cells


def _registration_budget(suite: Suite) -> str:
    """A registration cell's budget names the frames it registers: ``all``, or ``every-<k>``
    for every k-th frame (part of the cell key, so a changed stride is a new cell)."""
    k = suite.registration["frame_stride"]
    return "all" if k == 1 else f"every-{k}"


def _frame_stride(budget: str) -> int:
    return 1 if budget == "all" else int(str(budget).split("-", 1)[1])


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


def _save_prediction(mesh, path: Path, **extras: np.ndarray) -> str:
    """Store a predicted mesh (NPZ, atomically; ``extras`` are per-vertex arrays such as a
    registration's uncertainty) and return the file's sha256, so metrics can be recomputed
    without re-running the method."""
    import io

    from avatarbench.geometry import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=mesh.vertices, faces=mesh.faces, **extras)  # float64: rescoring is exact
    atomic_write_bytes(path, buf.getvalue())
    return hashlib.sha256(buf.getvalue()).hexdigest()


def training_data(dataset, body, weights, method_cls, seed: int, cache_dir: Path | None = None):
    """`TrainData` of a dataset's training subjects (every frame of each subject/cloth type),
    with the observations the method asks for."""
    import torch

    from avatarbench.methods.base import SubjectData, TrainData
    from avatarbench.methods.observations import observe

    subjects = []
    for sid in dataset.splits["train_subjects"]:
        info = dataset.subject(sid)
        for cloth in info["cloth_types"]:
            refs = [r for r in dataset.split_frames(sid, "train") if r.cloth_type == cloth]
            frames = tuple(observe(dataset.load(r), method_cls.spec, seed, test=False) for r in refs)
            subjects.append(SubjectData(sid, cloth, body, torch.tensor([info["shape"]], dtype=torch.float64), weights,
                                        dataset.faces, frames))
    return TrainData(tuple(subjects), dataset_version=dataset.version, cache_dir=cache_dir)


def _prepare(method, cell: Cell, dataset, body, weights, results_dir: Path, timings: list) -> None:
    """Cross-subject training on the training subjects, once per method config and dataset
    version: the checkpoint is written atomically and later cells load it."""
    import io

    import torch

    from avatarbench.geometry import atomic_write_bytes

    params = list(cell.params)
    if method.prepare_keys is not None:  # only what training depends on: inference settings reuse it
        params = [(k, v) for k, v in params if k in method.prepare_keys]
    key = hashlib.sha256(json.dumps({"params": params, "method": cell.method, "seed": cell.seed,
                                     "version": method.spec.version, "dataset": cell.dataset_version},
                                    sort_keys=True, default=str).encode()).hexdigest()[:20]
    path = results_dir / "checkpoints" / f"{cell.method}-{key}.pt"
    if path.exists():
        with _Stage("load-checkpoint", timings):
            method.load_prepared_state(torch.load(path, weights_only=False))
        return
    train = training_data(dataset, body, weights, type(method), cell.seed,
                          cache_dir=results_dir / "checkpoints" / "shared")
    with _Stage("prepare", timings):
        method.prepare(train)
    buf = io.BytesIO()
    torch.save(method.prepared_state(), buf)
    atomic_write_bytes(path, buf.getvalue())


SCORE_COLUMNS = ["method", "subject", "cloth_type", "budget", "seed", "split", "stage", "iteration", "view", "action",
                 "frame",
                 "metric", "value", "unit", "higher_is_better", "frame_status", "iou_method", "mesh_sha256"]


def prediction_name(action: str, index: int, view: int = -1) -> str:
    """The stem of a stored prediction's file (after its split or stage): action, frame and,
    for image queries, the view's yaw."""
    return f"{action}-{index:04d}" + (f"-yaw{view:03d}" if view >= 0 else "")


_TRACE_LENGTH = 10  # the least a descent trace is reported over (LVD: converged within 10)


def _registration_rows(cell: Cell, method, cls, dataset, body, weights, protocol, mesh_dir: Path,
                       predict_stage: dict) -> list[dict]:
    """Register the frames of the cell's subject its budget names (`_registration_budget`) and
    score each stage, the descent trace (error per iteration and body region) and the spread of
    the result."""
    from functools import partial

    from avatarbench.methods.base import Query
    from avatarbench.methods.observations import observe
    from avatarbench.metrics.masks import BODY_REGIONS, part_mask

    regressor = body.joint_regressor()
    regions = {name: part_mask(weights, parts) for name, parts in BODY_REGIONS.items()}
    refs = [r for r in dataset.split_frames(cell.subject, "all")
            if r.cloth_type == cell.cloth_type][::_frame_stride(cell.budget)]
    rows = []

    def add(view, split, stage, iteration, ref, metric, value, unit, status="ok", sha=None, higher=False):
        rows.append({"method": cell.method, "subject": cell.subject, "cloth_type": cell.cloth_type,
                     "budget": str(cell.budget), "seed": cell.seed, "split": split, "stage": stage,
                     "iteration": iteration, "view": view, "action": ref.action, "frame": ref.index,
                     "metric": metric, "value": float(value), "unit": unit, "higher_is_better": higher,
                     "frame_status": status, "iou_method": None, "mesh_sha256": sha})

    for ref in refs:
        frame = observe(dataset.load(ref), cls.spec, cell.seed, test=True)
        # image methods: one query per view (LVD Table 1's yaws); scan methods: one per frame
        for view, query in Query.registration_queries(frame, body, cls.spec):
            _score_registration(method, cell, query, frame, protocol, regressor, regions, mesh_dir,
                                prediction_name(ref.action, ref.index, view), predict_stage, partial(add, view))
    return rows


def _score_registration(method, cell: Cell, query, frame, protocol, regressor, regions, mesh_dir: Path, name: str,
                        predict_stage: dict, add) -> None:
    """Predict one registration query and ``add`` the rows of its stages, descent and spread
    (``frame`` names the rows and is the ground truth)."""
    from avatarbench.methods.base import Registration
    from avatarbench.metrics.protocols import evaluate

    w, c = time.perf_counter(), time.process_time()
    try:
        result = method.predict(query)
        if not isinstance(result, Registration):
            raise TypeError(f"{cell.method}.predict returned {type(result).__name__}, not a Registration")
        frame_error = None
    except Exception as exc:  # every stage of a failed frame gets the protocol's penalties
        result, frame_error = None, f"{type(exc).__name__}: {exc}"
    predict_stage["wall_s"] += time.perf_counter() - w
    predict_stage["cpu_s"] += time.process_time() - c
    stages = result.stages if result is not None else dict.fromkeys(method.registration_stages)
    for stage, mesh in stages.items():
        row = evaluate(mesh, frame.clothed, protocol, gt_body=frame.body, joint_regressor=regressor, seed=cell.seed)
        status = "failed" if frame_error else row["status"]
        sha = None
        if mesh is not None and mesh.n_vertices:
            extras = {}
            if stage == "forward" and result.uncertainty is not None:
                extras["uncertainty"] = np.asarray(result.uncertainty, dtype=np.float64)
            sha = _save_prediction(mesh, mesh_dir / f"{stage}-{name}.npz", **extras)
        for m in protocol.metrics:
            add("test", stage, -1, frame, m.key, row[m.key], m.unit, status, sha)
    if result is None:
        return
    if result.uncertainty is not None:
        add("test", "forward", -1, frame, "uncertainty_mm", float(np.mean(result.uncertainty)) * 1000, "mm")
    if result.init_spread_m is not None:
        add("test", "forward", -1, frame, "init_spread_mm", result.init_spread_m * 1000, "mm")
    trace = result.trace
    if trace is not None:
        add("test", "forward", -1, frame, "iterations", trace.iterations, "")
        add("test", "forward", -1, frame, "converged", float(trace.converged), "", higher=True)
        # a converged descent stays where it stopped: pad to the method's iteration cap so
        # every frame contributes to every iteration's mean
        pad = max(0, max(_TRACE_LENGTH, trace.max_iterations) + 1 - len(trace.vertices))
        steps = list(zip(trace.vertices, trace.seconds)) + [(trace.vertices[-1], trace.seconds[-1])] * pad
        for k, (verts, seconds) in enumerate(steps):
            err = np.linalg.norm(verts - frame.body.vertices, axis=1) * 100
            add("descent", "forward", k, frame, "descent_vertex_error_cm", err.mean(), "cm")
            for region, mask in regions.items():
                add("descent", "forward", k, frame, f"descent_vertex_error_cm_{region}", err[mask].mean(), "cm")
            add("descent", "forward", k, frame, "descent_seconds", seconds, "s")


def run_cell(cell: Cell, dataset_path: str, results_dir: str, suite_name: str, eval_splits: tuple[str, ...],
             device: str = "cpu", suite_source: str = "", suite_text: str = "") -> str:
    """Run one cell and store it; returns its status. Safe to call in a worker process.

    The runs row keeps the suite's source (a path or ``avatarbench:<name>``), its YAML text and
    that text's sha256, so tables render from the store alone and a suite file changed since
    the run can be reported."""
    import torch

    from avatarbench.datasets.anny_body import AnnyBody
    from avatarbench.datasets.synthetic import SyntheticCape
    from avatarbench.leaderboard.store import ResultsStore, provenance
    from avatarbench.methods.base import Query, SubjectData
    from avatarbench.methods.observations import observe
    from avatarbench.methods.registry import get_method
    from avatarbench.metrics.protocols import evaluate, get_protocol

    flush_denormals()  # a worker process: before its first torch operation
    store = ResultsStore(results_dir)
    started = datetime.now(timezone.utc)
    t0 = time.perf_counter()
    timings: list[dict] = []
    rows: list[dict] = []
    status, error, method_version, n_fit_frames = "ok", None, None, None
    torch.manual_seed(cell.seed)
    np.random.seed(cell.seed)
    try:
        dataset = SyntheticCape(dataset_path)
        cls = get_method(cell.method)
        method_version = cls.spec.version
        method = cls(seed=cell.seed, device=device, **dict(cell.params))
        info = dataset.subject(cell.subject)
        body = AnnyBody(dataset.manifest["body_model"]["topology"])
        shape = torch.tensor([info["shape"]], dtype=torch.float64)
        weights = dataset.skinning_weights

        def subject_data(refs):
            return SubjectData(cell.subject, cell.cloth_type, body, shape, weights, dataset.faces,
                               tuple(observe(dataset.load(r), cls.spec, cell.seed, test=False) for r in refs))

        if cls.needs_prepare():
            _prepare(method, cell, dataset, body, weights, Path(results_dir), timings)
        protocol = get_protocol(cell.protocol)
        mesh_dir = Path(results_dir) / "meshes" / cell.key
        predict_stage = {"stage": "predict", "wall_s": 0.0, "cpu_s": 0.0, "peak_memory_mb": 0.0}
        if cls.spec.task == "registration":
            rows = _registration_rows(cell, method, cls, dataset, body, weights, protocol, mesh_dir, predict_stage)
        else:
            fit_refs = [r for r in dataset.split_frames(cell.subject, "finetune", cell.budget)
                        if r.cloth_type == cell.cloth_type]
            n_fit_frames = len(fit_refs)
            with _Stage("fit", timings):
                method.fit(subject_data(fit_refs))
            for split in eval_splits:
                for ref in dataset.split_frames(cell.subject, split):
                    if ref.cloth_type != cell.cloth_type:
                        continue
                    frame = observe(dataset.load(ref), cls.spec, cell.seed, test=True)
                    query = Query.from_frame(frame, oracle=not cls.spec.ranked)
                    w, c = time.perf_counter(), time.process_time()
                    try:
                        pred = method.predict(query)
                    except Exception as exc:  # a failed frame gets the protocol's penalties
                        pred, frame_error = None, f"{type(exc).__name__}: {exc}"
                    else:
                        frame_error = None
                    predict_stage["wall_s"] += time.perf_counter() - w
                    predict_stage["cpu_s"] += time.process_time() - c
                    row = evaluate(pred, frame.clothed, protocol, gt_part_weights=weights, seed=cell.seed)
                    if frame_error:
                        row["status"], row["error"] = "failed", frame_error
                    sha = None
                    if pred is not None and pred.n_vertices:
                        sha = _save_prediction(pred, mesh_dir / f"{split}-{prediction_name(ref.action, ref.index)}.npz")
                    for m in protocol.metrics:
                        rows.append({"method": cell.method, "subject": cell.subject, "cloth_type": cell.cloth_type,
                                     "budget": str(cell.budget), "seed": cell.seed, "split": split, "stage": "",
                                     "iteration": -1, "view": -1, "action": ref.action, "frame": ref.index, "metric": m.key,
                                     "value": float(row[m.key]), "unit": m.unit,
                                     "higher_is_better": m.higher_is_better, "frame_status": row["status"],
                                     "iou_method": row.get("iou_method"), "mesh_sha256": sha})
        predict_stage["peak_memory_mb"] = _peak_memory_mb()
        timings.append(predict_stage)
    except Exception as exc:
        status, error = "failed", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
    run = {
        "method": cell.method, "method_version": method_version, "preset": cell.preset,
        "method_config": dict(cell.params),
        "subject": cell.subject, "cloth_type": cell.cloth_type, "budget": str(cell.budget), "seed": cell.seed,
        "dataset": "synthetic-cape", "dataset_version": cell.dataset_version, "protocol": cell.protocol,
        "protocol_revision": _protocol_revision(cell.protocol),
        "suite": suite_name, "suite_source": suite_source, "suite_text": suite_text,
        "suite_sha256": hashlib.sha256(suite_text.encode()).hexdigest() if suite_text else None,
        "eval_splits": list(eval_splits), "dataset_path": dataset_path,
        "status": status, "error": error, "started": started.isoformat(), "device": device,
        "n_fit_frames": n_fit_frames,
        "duration_s": time.perf_counter() - t0, **provenance(),
    }
    scores = pd.DataFrame(rows, columns=SCORE_COLUMNS)
    store.write_cell(cell.key, run, scores, pd.DataFrame(timings, columns=["stage", "wall_s", "cpu_s", "peak_memory_mb"]))
    return status


def run_suite(suite: Suite, *, results_dir: str | Path, data_dir: str | Path | None = None,
              methods: list[str] | None = None, overwrite: bool = False, jobs: int = 1,
              device: str = "cpu", progress: bool = True) -> RunSummary:
    """Run every cell of ``suite`` that is not stored yet (all with ``overwrite``).

    ``device`` is handed to each method (``cpu`` or ``cuda``); it is not part of the cell key.
    """
    from tqdm import tqdm

    from avatarbench.datasets.synthetic import SyntheticCape, synthesize
    from avatarbench.leaderboard.store import ResultsStore

    flush_denormals()  # before data generation starts torch's threads
    ds = suite.dataset
    if ds.get("name") != "synthetic-cape":
        raise ValueError(f"suite {suite.name!r}: dataset {ds.get('name')!r} is not supported yet (synthetic-cape is)")
    dataset = SyntheticCape(synthesize(ds.get("preset", "smoke"), seed=int(ds.get("seed", 0)), data_dir=data_dir,
                                       overrides=ds.get("overrides"), progress=progress))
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
    args = (str(dataset.path), str(results_dir), suite.name, suite.eval_splits, device, suite.source, suite.text)

    def done(cell: Cell, status: str) -> None:
        summary.ran += 1
        if status == "ok":
            scores = store.read_cell("scores", cell.key)
            if "iou_method" in scores.columns and len(scores):
                frames = scores.drop_duplicates(["split", "stage", "view", "action", "frame"])
                counts = summary.iou_fallbacks.setdefault(cell.method, [0, 0])
                counts[0] += int((frames["iou_method"] == "sampled-fallback").sum())
                counts[1] += len(frames)
        else:
            summary.failed += 1
            state = store.check(cell.key)
            error = state.run["error"].iloc[0] if state is not None and state.run is not None else None
            summary.failures.append((cell.method, cell.label(), cell.key, _last_error_line(error)))
        bar.update(1)

    if jobs <= 1:
        for cell in todo:
            bar.set_postfix_str(cell.label())
            done(cell, run_cell(cell, *args))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from avatarbench.methods.registry import get_method

        # One cell per method that trains across subjects runs first, here, so the workers
        # load its checkpoint instead of all training it at once.
        first_of = {}
        for cell in todo:
            if cell.method not in first_of and get_method(cell.method).needs_prepare():
                first_of[cell.method] = cell
        for cell in first_of.values():
            bar.set_postfix_str(cell.label())
            done(cell, run_cell(cell, *args))
        todo = [c for c in todo if c not in first_of.values()]

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(run_cell, cell, *args): cell for cell in todo}
            for fut in as_completed(futures):
                bar.set_postfix_str(futures[fut].label())
                done(futures[fut], fut.result())
    bar.close()
    return summary


def _last_error_line(error) -> str:
    """The exception line of a stored error (message, then traceback): its first line."""
    if not isinstance(error, str) or not error.strip():
        return "(no error recorded)"
    return error.strip().splitlines()[0]
