"""Recompute metrics from the predicted meshes a run stored, without re-running any method:
after a metric fix (same protocol, same cells), under another protocol (new cells), or to
rebuild a cell whose scores file was lost or damaged."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["rescore", "RescoreError"]

_DEFAULT_EVAL_SPLITS = ("interpolation", "extrapolation")  # runs stored before the splits were recorded
_FRAME_KEYS = ["method", "subject", "cloth_type", "budget", "seed", "split", "stage", "iteration", "view", "action",
               "frame"]


class RescoreError(ValueError):
    """Some cells could not be rescored; the message names each and what is missing.
    ``written`` is how many cells were rescored before."""

    def __init__(self, message: str, written: int):
        super().__init__(message)
        self.written = written


def _stored_scores(store, key: str) -> pd.DataFrame | None:
    """The cell's score rows, or None when the file is missing, unreadable or short."""
    from avatarbench.leaderboard.store import StoreError

    state = store.check(key)
    if state is None or state.problem is not None:
        return None
    try:
        return store.read_cell("scores", key)
    except StoreError:
        return None


def _frames_from_dataset(run, dataset) -> pd.DataFrame:
    """The (split, action, frame) rows an avatar cell scored, from the dataset: every frame of
    its evaluation splits (every ``frame_stride``-th of each), as the runner visits them. Every
    one had a mesh unless it failed."""
    splits = json.loads(run["eval_splits"]) if isinstance(run.get("eval_splits"), str) else _DEFAULT_EVAL_SPLITS
    stride = run.get("frame_stride")
    stride = 1 if stride is None or pd.isna(stride) else int(stride)
    rows = []
    for split in splits:
        refs = [r for r in dataset.split_frames(run["subject"], split) if r.cloth_type == run["cloth_type"]]
        for ref in refs[::stride]:
            rows.append({"method": run["method"], "subject": run["subject"], "cloth_type": run["cloth_type"],
                         "budget": str(run["budget"]), "seed": int(run["seed"]), "split": split, "stage": "",
                         "iteration": -1, "view": -1, "action": ref.action, "frame": ref.index,
                         "mesh_sha256": None})
    return pd.DataFrame(rows)


def rescore(results_dir: str | Path, *, protocol: str | None = None) -> int:
    """Rescore every finished cell; returns how many cells were written.

    Each prediction is read from ``meshes/<cell>/`` and scored again against its ground truth.
    A stored mesh whose sha256 no longer matches its score row is an error (the file changed).
    An avatar cell whose scores file is missing or damaged is rebuilt from the dataset's frames
    and the stored meshes, which then must all be present. Registration cells are rescored
    stage by stage under registration protocols only; their descent and spread rows, which
    exist only in the scores file, are kept as they are (so that file must be intact).

    Raises `RescoreError` naming each cell that could not be rescored and the missing files,
    after writing the others; `StoreError` if the store holds no finished cell.
    """
    from avatarbench.benchmarks.tasks import protocol_rows
    from avatarbench.datasets.dataset import FrameRef
    from avatarbench.datasets.registry import dataset_of_run
    from avatarbench.geometry import Mesh
    from avatarbench.leaderboard.store import ResultsStore, StoreError, prediction_name
    from avatarbench.metrics.protocols import get_protocol

    results_dir = Path(results_dir)
    store = ResultsStore(results_dir)
    cells = [c for c in store.checks() if c.run is not None and (c.run["status"] == "ok").all()]
    if not cells:
        raise StoreError(f"{results_dir}: no finished cells to rescore")
    written, problems = 0, []
    for state in cells:
        run = state.run.iloc[0]
        registration = get_protocol(run["protocol"]).needs_body
        proto = get_protocol(protocol or run["protocol"])
        if proto.needs_body != registration:
            continue  # avatar cells and body registrations are scored by different protocols
        cell_scores = _stored_scores(store, state.key)
        if cell_scores is None and registration:
            problems.append(f"cell {state.key} ({run['method']}): {state.problem or 'scores unreadable'}; a "
                            "registration's descent traces are stored only there: re-run the cell")
            continue
        dataset = dataset_of_run(run)
        if cell_scores is None:
            frames, rows = _frames_from_dataset(run, dataset), []
        else:
            for col, default in (("stage", ""), ("iteration", -1), ("view", -1)):  # stored before they existed
                if col not in cell_scores.columns:
                    cell_scores = cell_scores.assign(**{col: default})
            scored = cell_scores["metric"].isin(get_protocol(run["protocol"]).keys)
            frames = cell_scores[scored].drop_duplicates(["split", "stage", "view", "action", "frame"])
            rows = cell_scores[~scored].drop(columns=["cell"]).to_dict("records") if registration else []
        if frames.empty:
            problems.append(f"cell {state.key} ({run['method']}): no frames to score")
            continue
        context = {"joint_regressor": dataset.body_model.joint_regressor()} if registration else \
            {"gt_part_weights": dataset.subject_skinning_weights(str(run["subject"]))}
        missing = []
        for _, f in frames.iterrows():
            prefix = f["stage"] if registration else f["split"]
            name = prediction_name(f["action"], int(f["frame"]), int(f["view"]))
            path = results_dir / "meshes" / state.key / f"{prefix}-{name}.npz"
            pred, sha = None, f["mesh_sha256"] if isinstance(f["mesh_sha256"], str) else None
            if sha is not None or cell_scores is None:
                if not path.exists():  # rebuilding, a frame without a mesh may have failed or been lost
                    missing.append(path)
                    continue
                data = path.read_bytes()
                if sha is not None and hashlib.sha256(data).hexdigest() != sha:
                    raise StoreError(f"{path}: sha256 differs from the one stored with its scores")
                sha = hashlib.sha256(data).hexdigest()
                with np.load(path) as z:
                    pred = Mesh(z["vertices"], z["faces"])
            frame = dataset.load(FrameRef(run["subject"], run["cloth_type"], f["action"], int(f["frame"])))
            # a frame whose predict raised stored no mesh: it stays failed, with the penalties
            stored = f.get("frame_error")
            stored = stored if isinstance(stored, str) else "predict failed (as stored)"
            error = stored if pred is None and f.get("frame_status") == "failed" else None
            rows += protocol_rows(f[_FRAME_KEYS].to_dict(), proto, pred, frame, seed=int(run["seed"]), sha=sha,
                                  error=error, **context)
        if missing:
            problems.append(f"cell {state.key} ({run['method']} {run['subject']}/{run['cloth_type']}): "
                            f"{len(missing)} stored prediction(s) missing, e.g. {missing[0]}")
            continue
        new_run = run.drop(labels=["cell", "n_score_rows", "n_timing_rows"], errors="ignore").to_dict()
        key = state.key
        if proto.name != run["protocol"]:
            key = hashlib.sha256(f"{state.key}|{proto.name}".encode()).hexdigest()[:20]
            new_run["protocol"] = proto.name
            mesh_dir = results_dir / "meshes" / key
            if not mesh_dir.exists():  # the new cell shares the stored meshes
                mesh_dir.symlink_to((results_dir / "meshes" / state.key).resolve(), target_is_directory=True)
        new_run["rescored_from"] = state.key
        new_run["protocol_revision"] = proto.revision
        try:
            cell_timings = store.read_cell("timings", state.key).drop(columns=["cell"])
        except StoreError:
            cell_timings = pd.DataFrame(columns=["stage", "wall_s", "cpu_s", "peak_memory_mb"])  # lost with the file
        store.write_cell(key, new_run, pd.DataFrame(rows), cell_timings)
        written += 1
    if problems:
        raise RescoreError(f"rescored {written} cells; {len(problems)} could not be: " + "; ".join(problems), written)
    return written
