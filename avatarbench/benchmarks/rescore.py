"""Recompute metrics from the predicted meshes a run stored, without re-running any method:
after a metric fix (same protocol, same cells) or under another protocol (new cells)."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["rescore"]


def rescore(results_dir: str | Path, *, protocol: str | None = None) -> int:
    """Rescore every finished cell; returns how many cells were written.

    A stored mesh whose sha256 no longer matches its score row is an error (the file changed).
    Registration cells are rescored stage by stage under registration protocols only; their
    descent and spread rows are kept as they are.
    """
    from avatarbench.benchmarks.runner import prediction_name
    from avatarbench.datasets.synthetic import FrameRef, SyntheticCape
    from avatarbench.geometry import Mesh
    from avatarbench.leaderboard.store import ResultsStore, StoreError
    from avatarbench.metrics.protocols import evaluate, get_protocol

    results_dir = Path(results_dir)
    store = ResultsStore(results_dir)
    runs, scores, timings = store.read("runs"), store.read("scores"), store.read("timings")
    if runs.empty:
        raise StoreError(f"{results_dir}: no runs to rescore")
    if "stage" not in scores.columns:  # stored before registration existed
        scores = scores.assign(stage="", iteration=-1)
    if "view" not in scores.columns:  # stored before image queries existed
        scores = scores.assign(view=-1)
    written = 0
    for _, run in runs[runs["status"] == "ok"].iterrows():
        registration = get_protocol(run["protocol"]).needs_body
        proto = get_protocol(protocol or run["protocol"])
        if proto.needs_body != registration:
            continue  # avatar cells and body registrations are scored by different protocols
        dataset = SyntheticCape(run["dataset_path"])
        weights = dataset.skinning_weights
        cell_scores = scores[scores["cell"] == run["cell"]]
        scored = cell_scores["metric"].isin(get_protocol(run["protocol"]).keys)
        frames = cell_scores[scored].drop_duplicates(["split", "stage", "view", "action", "frame"])
        rows = cell_scores[~scored].drop(columns=["cell"]).to_dict("records") if registration else []
        context = {}
        if registration:
            from avatarbench.datasets.anny_body import AnnyBody

            context["joint_regressor"] = AnnyBody(dataset.manifest["body_model"]["topology"]).joint_regressor()
        for _, f in frames.iterrows():
            prefix = f["stage"] if registration else f["split"]
            name = prediction_name(f["action"], int(f["frame"]), int(f["view"]))
            path = results_dir / "meshes" / run["cell"] / f"{prefix}-{name}.npz"
            pred = None
            if isinstance(f["mesh_sha256"], str):
                data = path.read_bytes()
                if hashlib.sha256(data).hexdigest() != f["mesh_sha256"]:
                    raise StoreError(f"{path}: sha256 differs from the one stored with its scores")
                with np.load(path) as z:
                    pred = Mesh(z["vertices"], z["faces"])
            frame = dataset.load(FrameRef(run["subject"], run["cloth_type"], f["action"], int(f["frame"])))
            if registration:
                context["gt_body"] = frame.body
            row = evaluate(pred, frame.clothed, proto, gt_part_weights=weights, seed=int(run["seed"]), **context)
            base = f[["method", "subject", "cloth_type", "budget", "seed", "split", "stage", "iteration", "view",
                      "action", "frame"]].to_dict()
            for m in proto.metrics:
                rows.append({**base, "metric": m.key, "value": float(row[m.key]), "unit": m.unit,
                             "higher_is_better": m.higher_is_better, "frame_status": row["status"],
                             "iou_method": row.get("iou_method"), "mesh_sha256": f["mesh_sha256"]})
        new_run = run.drop(labels=["cell"]).to_dict()
        key = run["cell"]
        if proto.name != run["protocol"]:
            key = hashlib.sha256(f"{run['cell']}|{proto.name}".encode()).hexdigest()[:20]
            new_run["protocol"] = proto.name
            mesh_dir = results_dir / "meshes" / key
            if not mesh_dir.exists():  # the new cell shares the stored meshes
                mesh_dir.symlink_to((results_dir / "meshes" / run["cell"]).resolve(), target_is_directory=True)
        new_run["rescored_from"] = run["cell"]
        cell_timings = timings[timings["cell"] == run["cell"]].drop(columns=["cell"])
        store.write_cell(key, new_run, pd.DataFrame(rows), cell_timings)
        written += 1
    return written
