"""How much of a dataset's clothing re-posing cannot explain (`avatarbench data stats`).

Per cloth type and split, over the frames of that split:

- ``offset_mean_mm`` / ``offset_p95_mm``: the clothing's offset from the body, the distance
  between a clothed vertex and the same body vertex in the posed frame, over the subject's
  covered vertices (mean offset over its frames above `COVERED_MM`);
- ``pose_dependent_share``: the mean distance between a frame's canonical clothed vertices and
  the subject's mean canonical clothed vertices (over all its frames in that cloth type),
  divided by the mean offset, on the same vertices: 0 for clothing that is a fixed layer;
- for test subjects' interpolation and extrapolation frames, the re-posing residual:
  ``nearest_frame_chamfer_cm``, the Chamfer distance of `nearest-frame` (the canonical clothed
  mesh of the fine-tuning frame with the closest pose, posed by the query's bones) under
  `metaavatar-cape-v1` (GT vertices of its part mask -> nearest predicted vertex, cm), and
  ``body_lbs_chamfer_cm`` for the unclothed posed body.

Frames are weighted equally when subjects are pooled.
"""
from __future__ import annotations

import numpy as np

from avatarbench.datasets.lbs_numpy import pose_distance, repose_canonical
from avatarbench.metrics.protocols import M_TO_CM, M_TO_MM

__all__ = ["dataset_stats", "stats_targets", "COVERED_MM"]

COVERED_MM = 2.0


def _chamfer_cm(gt: np.ndarray, pred: np.ndarray, faces: np.ndarray, mask: np.ndarray) -> float:
    from avatarbench.geometry import Mesh
    from avatarbench.metrics.distances import chamfer

    points = Mesh(gt[mask], np.zeros((0, 3), dtype=np.int64))  # a vertex set, as the protocol masks it
    ch = chamfer(points, Mesh(pred, faces), order=1, directions="a_to_b", on="vertices")
    return float(ch.mean()) * M_TO_CM


def dataset_stats(dataset, *, progress: bool = False) -> dict:
    """Stats of a `SyntheticCape` dataset: ``{"rows": [...], "targets": stats_targets(rows)}``,
    a row per (cloth type, split) with the keys of the module docstring plus ``frames``."""
    from tqdm import tqdm

    from avatarbench.metrics.masks import part_mask

    weights = dataset.skinning_weights
    mask = part_mask(weights)
    faces = dataset.faces
    acc: dict[tuple[str, str], dict[str, list]] = {}

    def add(cloth, split, key, values):
        acc.setdefault((cloth, split), {}).setdefault(key, []).extend(np.atleast_1d(values).tolist())

    groups = sorted({(r.subject, r.cloth_type) for r in dataset.frame_refs()})
    for sid, cloth in tqdm(groups, desc="data stats", disable=not progress):
        info = dataset.subject(sid)
        refs = [r for r in dataset.frame_refs(sid) if r.cloth_type == cloth]
        frames = {r: dataset.load(r) for r in refs}
        offsets = {r: np.linalg.norm(f.clothed.vertices - f.body.vertices, axis=1) for r, f in frames.items()}
        covered = np.mean(list(offsets.values()), axis=0) > COVERED_MM / M_TO_MM
        # the clothing's own pose dependence: the body model's pose blend shapes are taken out
        cano = {r: f.canonical.vertices - (0.0 if f.pose_offsets is None else f.pose_offsets)
                for r, f in frames.items()}
        mean_cano = np.mean(list(cano.values()), axis=0)
        if info["split"] == "test":
            splits = {s: [r for r in dataset.split_frames(sid, s) if r.cloth_type == cloth]
                      for s in ("finetune", "interpolation", "extrapolation")}
        else:
            splits = {info["split"]: refs}
        for split, members in splits.items():
            if not members:
                continue
            off = np.stack([offsets[r][covered] for r in members])
            dev = np.stack([np.linalg.norm(cano[r] - mean_cano, axis=1)[covered] for r in members])
            add(cloth, split, "offset", off.ravel())
            add(cloth, split, "deviation", dev.ravel())
            add(cloth, split, "frames", [1] * len(members))
        if info["split"] != "test":
            continue
        fit = splits["finetune"]
        poses = np.stack([frames[r].pose for r in fit])
        for split in ("interpolation", "extrapolation"):
            for r in splits[split]:
                f = frames[r]
                best = fit[int(np.argmin(pose_distance(f.pose, poses)))]
                reposed = repose_canonical(frames[best].canonical.vertices, weights, f.bone_transforms,
                                           own_offsets=frames[best].pose_offsets, target_offsets=f.pose_offsets)
                add(cloth, split, "nearest", _chamfer_cm(f.clothed.vertices, reposed, faces, mask))
                add(cloth, split, "body", _chamfer_cm(f.clothed.vertices, f.body.vertices, faces, mask))
    rows = []
    order = {"train": 0, "val": 1, "finetune": 2, "interpolation": 3, "extrapolation": 4}
    for (cloth, split), v in sorted(acc.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], 9))):
        off = np.asarray(v["offset"])
        row = {
            "cloth_type": cloth, "split": split, "frames": len(v["frames"]),
            "offset_mean_mm": round(float(off.mean()) * M_TO_MM, 3),
            "offset_p95_mm": round(float(np.percentile(off, 95)) * M_TO_MM, 3),
            "pose_dependent_share": round(float(np.mean(v["deviation"]) / off.mean()), 4),
        }
        if "nearest" in v:
            row["nearest_frame_chamfer_cm"] = round(float(np.mean(v["nearest"])), 4)
            row["body_lbs_chamfer_cm"] = round(float(np.mean(v["body"])), 4)
        rows.append(row)
    return {"rows": rows, "targets": stats_targets(rows)}


def stats_targets(rows: list[dict]) -> dict:
    """The data issue's targets, from the stats rows: nearest-frame extrapolation Chamfer
    averaged over cloth types (>= 0.5 cm on `default`) and over the loose types (>= 1.0 cm;
    >= 0.3 cm on smoke), the loose types' pose-dependent share (>= 0.3), and body-lbs over
    nearest-frame on extrapolation (>= 1.5)."""
    from avatarbench.datasets.cloth import LOOSE_CLOTH_TYPES

    extra = [r for r in rows if r["split"] == "extrapolation"]
    loose = [r for r in extra if r["cloth_type"] in LOOSE_CLOTH_TYPES]
    loose_share = [r["pose_dependent_share"] for r in rows if r["cloth_type"] in LOOSE_CLOTH_TYPES]

    def mean(xs):
        return round(float(np.mean(xs)), 4) if xs else None

    nearest = mean([r["nearest_frame_chamfer_cm"] for r in extra])
    body = mean([r["body_lbs_chamfer_cm"] for r in extra])
    return {
        "nearest_frame_extrapolation_cm": nearest,
        "nearest_frame_extrapolation_loose_cm": mean([r["nearest_frame_chamfer_cm"] for r in loose]),
        "pose_dependent_share_loose": mean(loose_share),
        "body_lbs_over_nearest_frame": round(body / nearest, 3) if nearest else None,
    }
