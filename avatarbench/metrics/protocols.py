"""Named, versioned metric protocols and `evaluate`.

A protocol fixes everything a number depends on besides the two meshes: which metrics, their
units, sampling counts and seeds, part masks, and the penalty values an empty or failed
prediction receives. Every result row records the protocol's name, so numbers from different
protocols are never compared by accident. A changed definition gets a new version, never an
edit of an old one.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from avatarbench.geometry import Mesh, MeshError
from avatarbench.metrics.distances import chamfer, match_surface_samples, v2s, v2v
from avatarbench.metrics.masks import METAAVATAR_PARTS, part_mask
from avatarbench.metrics.normals import normal_consistency
from avatarbench.metrics.volume import iou

__all__ = [
    "MetricInfo",
    "Protocol",
    "PROTOCOLS",
    "get_protocol",
    "evaluate",
]

M_TO_CM, M_TO_MM = 100.0, 1000.0


@dataclass(frozen=True)
class MetricInfo:
    """One scalar a protocol reports: its key (unit in the name), unit, and direction.

    ``penalty`` is the value given to an empty or failed prediction: a number, or
    ``"gt_diagonal"`` for the ground truth's bounding-box diagonal in the metric's unit (a
    distance no reasonable prediction exceeds).
    """

    key: str
    unit: str
    higher_is_better: bool
    penalty: float | str
    description: str


@dataclass(frozen=True)
class Protocol:
    """A named, versioned evaluation: ``compute(pred, gt, ctx)`` returns the metric values."""

    name: str
    description: str
    metrics: tuple[MetricInfo, ...]
    compute: Callable[[Mesh, Mesh, "_Context"], dict] = field(repr=False)
    seed: int = 0
    uses_part_mask: bool = False
    needs_body: bool = False  # registration: scored against the GT body (`evaluate(gt_body=...)`)
    needs_joint_regressor: bool = False  # joints regressed from body vertices (`evaluate(joint_regressor=...)`)

    @property
    def keys(self) -> list[str]:
        return [m.key for m in self.metrics]

    def penalty_values(self, gt: Mesh) -> dict[str, float]:
        diagonal_m = float(np.linalg.norm(np.ptp(gt.vertices, axis=0)))
        out = {}
        for m in self.metrics:
            if m.penalty == "gt_diagonal":
                out[m.key] = diagonal_m * {"cm": M_TO_CM, "mm": M_TO_MM, "m": 1.0}[m.unit]
            else:
                out[m.key] = float(m.penalty)
        return out


@dataclass(frozen=True)
class _Context:
    seed: int
    gt_mask: np.ndarray | None  # (V_gt,) bool, or None for all vertices
    gt_body: Mesh | None = None  # the fitting target of registration protocols
    joint_regressor: np.ndarray | None = None  # (24, V_body), applied to prediction and target


def _masked(gt: Mesh, mask: np.ndarray | None) -> Mesh:
    """GT restricted to masked vertices, as a vertex set (faces are not needed there)."""
    if mask is None:
        return gt
    return Mesh(gt.vertices[mask], np.zeros((0, 3), dtype=np.int64), name=f"{gt.name} (masked)")


def _occnet_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    vol = iou(pred, gt, method="sampled", n_points=100_000, padding=0.1, seed=ctx.seed)
    # One set of samples serves Chamfer and normal consistency, as in Occupancy Networks.
    match = match_surface_samples(pred, gt, n_samples=100_000, seed=ctx.seed)
    return {
        "iou": vol.iou,
        "chamfer_l1_cm": match.chamfer(order=1).mean() * M_TO_CM,
        "normal_consistency": match.normal_consistency().mean(),
        "iou_method": vol.method,
    }


def _metaavatar_cape_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    gt_points = _masked(gt, ctx.gt_mask)
    ch = chamfer(gt_points, pred, order=1, directions="a_to_b", on="vertices")
    p2s = v2s(gt_points, pred)
    nc = normal_consistency(pred, gt, variant="metaavatar").b_to_a
    if ctx.gt_mask is not None:
        nc = nc[ctx.gt_mask]
    vol = iou(pred, gt, method="exact", seed=ctx.seed, on_failure="fallback")
    return {
        "chamfer_cm": ch.mean() * M_TO_CM,
        "p2s_cm": float(p2s.mean()) * M_TO_CM,
        "normal_consistency": float(nc.mean()),
        "iou": vol.iou,
        "iou_method": vol.method,
    }


def _lvd_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    return {
        "v2v_recon_to_scan_mm": float(v2v(pred, gt, correspondence=False).mean()) * M_TO_MM,
        "v2s_recon_to_scan_mm": float(v2s(pred, gt).mean()) * M_TO_MM,
        "v2v_scan_to_recon_mm": float(v2v(gt, pred, correspondence=False).mean()) * M_TO_MM,
        "v2s_scan_to_recon_mm": float(v2s(gt, pred).mean()) * M_TO_MM,
    }


def _lvd_registration_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    body, regressor = ctx.gt_body, ctx.joint_regressor
    if pred.n_vertices != body.n_vertices:
        raise MeshError(f"{pred.name or 'prediction'}: {pred.n_vertices} vertices, the body topology has "
                        f"{body.n_vertices}; registration is scored by vertex correspondence")
    joint_error = np.linalg.norm(regressor @ pred.vertices - regressor @ body.vertices, axis=1)
    return {
        "joint_error_cm": float(joint_error.mean()) * M_TO_CM,
        "vertex_error_cm": float(v2v(pred, body, correspondence=True).mean()) * M_TO_CM,
        **_lvd_v1(pred, gt, ctx),
    }


def _lvd_image_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    body = ctx.gt_body
    if pred.n_vertices != body.n_vertices:
        raise MeshError(f"{pred.name or 'prediction'}: {pred.n_vertices} vertices, the body topology has "
                        f"{body.n_vertices}; V2V is scored by vertex correspondence")
    return {
        "v2v_mm": float(v2v(pred, body, correspondence=True).mean()) * M_TO_MM,
        "v2s_mm": float(v2s(pred, body).mean()) * M_TO_MM,
    }


_LVD_SCAN_METRICS = tuple(
    MetricInfo(f"{kind}_{direction}_mm", "mm", False, "gt_diagonal", f"{kind.upper()} {direction}")
    for direction in ("recon_to_scan", "scan_to_recon")
    for kind in ("v2v", "v2s")
)
_IOU = MetricInfo("iou", "", True, 0.0, "volumetric intersection over union")

PROTOCOLS: dict[str, Protocol] = {
    p.name: p
    for p in (
        Protocol(
            name="occnet-v1",
            description=(
                "Occupancy Networks evaluation: IoU from 100k uniform points in the union box "
                "padded by 10% (fast winding number >= 0.5); Chamfer-L1 = 0.5*(accuracy + "
                "completeness) between 100k surface samples of each mesh, in cm; normal "
                "consistency = mean |n . n_nn| over both directions. Sampling seed 0."
            ),
            metrics=(
                _IOU,
                MetricInfo("chamfer_l1_cm", "cm", False, "gt_diagonal", "symmetric Chamfer-L1 on samples"),
                MetricInfo("normal_consistency", "", True, -1.0, "mean |cos| of nearest-sample normals"),
            ),
            compute=_occnet_v1,
        ),
        Protocol(
            name="metaavatar-cape-v1",
            description=(
                "MetaAvatar CAPE evaluation on GT vertices of parts {0,1,2,3,4,5,6,9,13,14,16,17,"
                "18,19} (hands, wrists, feet, ankles, neck and head excluded; needs the GT's part "
                "weights): Chamfer = mean distance GT vertex -> nearest predicted vertex, cm; "
                "P2S = mean distance GT vertex -> predicted surface, cm; normal consistency = "
                "1 - mean ||n_pred(nn) - n_gt|| with unit vertex normals; exact IoU "
                "(manifold3d, additivity-checked, 1M-point sampled fallback)."
            ),
            metrics=(
                MetricInfo("chamfer_cm", "cm", False, "gt_diagonal", "GT vertices -> predicted vertices"),
                MetricInfo("p2s_cm", "cm", False, "gt_diagonal", "GT vertices -> predicted surface"),
                MetricInfo("normal_consistency", "", True, -1.0, "1 - mean normal difference"),
                _IOU,
            ),
            compute=_metaavatar_cape_v1,
            uses_part_mask=True,
        ),
        Protocol(
            name="lvd-v1",
            description=(
                "LVD scan-fitting evaluation: V2V (nearest vertex) and V2S (vertex to surface, "
                "libigl AABB) means in mm, reconstruction -> scan and scan -> reconstruction."
            ),
            metrics=_LVD_SCAN_METRICS,
            compute=_lvd_v1,
        ),
        Protocol(
            name="lvd-registration-v1",
            description=(
                "LVD body registration (its Table 2): joint error = mean distance between the 24 "
                "joints the body's part regressor (`part_joint_regressor`) gives from predicted "
                "and ground-truth body vertices, cm; vertex error = mean distance between "
                "corresponding body vertices, cm; and lvd-v1's V2V / V2S in mm between the "
                "reconstruction and the scan surface (the clean clothed mesh), both directions."
            ),
            metrics=(
                MetricInfo("joint_error_cm", "cm", False, "gt_diagonal", "regressed joints, pred vs GT body"),
                MetricInfo("vertex_error_cm", "cm", False, "gt_diagonal", "corresponding body vertices"),
            ) + _LVD_SCAN_METRICS,
            compute=_lvd_registration_v1,
            needs_body=True,
            needs_joint_regressor=True,
        ),
        Protocol(
            name="lvd-image-v1",
            description=(
                "LVD single-view body estimation (its Table 1): V2V = mean distance between "
                "corresponding predicted and ground-truth body vertices, mm; V2S = mean distance "
                "from predicted vertices to the ground-truth body surface (libigl AABB), mm. No "
                "alignment: the view's camera is known (`datasets.views`)."
            ),
            metrics=(
                MetricInfo("v2v_mm", "mm", False, "gt_diagonal", "corresponding body vertices"),
                MetricInfo("v2s_mm", "mm", False, "gt_diagonal", "predicted vertices -> GT body surface"),
            ),
            compute=_lvd_image_v1,
            needs_body=True,
        ),
    )
}


def get_protocol(name: str | Protocol) -> Protocol:
    """The protocol of that name; a `KeyError` lists the known names."""
    if isinstance(name, Protocol):
        return name
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise KeyError(f"unknown protocol {name!r}; known: {', '.join(sorted(PROTOCOLS))}") from None


def evaluate(
    pred: Mesh | None,
    gt: Mesh,
    protocol: str | Protocol,
    *,
    gt_part_weights: np.ndarray | None = None,
    seed: int | None = None,
    gt_body: Mesh | None = None,
    joint_regressor: np.ndarray | None = None,
) -> dict:
    """Score ``pred`` against ``gt`` under ``protocol``; returns a flat dict of scalars.

    Keys: ``protocol``, ``status`` (``"ok"``, ``"empty"`` for a missing or empty prediction,
    ``"failed"`` for an invalid one), ``error`` (None when ok), ``seed``, ``part_mask``
    (protocols that mask parts), and the protocol's metrics with units in their names
    (`Protocol.metrics`). An empty or failed prediction gets the protocol's penalty values, not
    an exception. A broken ground truth raises `MeshError`: that is the dataset's fault.

    ``gt_part_weights``: (V_gt, 24) skinning weights or (V_gt,) part labels of the GT, needed by
    protocols that mask parts; without them all GT vertices are scored and ``part_mask`` says
    ``"none"``.

    Registration protocols (``needs_body``) score a body fit: ``gt`` is the scan surface,
    ``gt_body`` the ground-truth body on the prediction's topology and, where the protocol
    scores joints (``needs_joint_regressor``), ``joint_regressor`` (24, V) the regressor of
    joints from body vertices.
    """
    proto = get_protocol(protocol)
    gt.validate()
    seed = proto.seed if seed is None else int(seed)
    row: dict = {"protocol": proto.name, "status": "ok", "error": None, "seed": seed}
    mask = None
    if proto.uses_part_mask:
        if gt_part_weights is not None:
            mask = part_mask(gt_part_weights, METAAVATAR_PARTS)
            if len(mask) != gt.n_vertices:
                raise ValueError(
                    f"gt_part_weights has {len(mask)} rows but {gt.name} has {gt.n_vertices} vertices"
                )
            if not mask.any():
                raise ValueError("the part mask keeps no GT vertex")
        row["part_mask"] = "metaavatar-14" if mask is not None else "none"
    if proto.needs_body and gt_body is None:
        raise ValueError(f"protocol {proto.name} needs gt_body" + (" and joint_regressor" * proto.needs_joint_regressor))
    if proto.needs_joint_regressor:
        if joint_regressor is None:
            raise ValueError(f"protocol {proto.name} needs gt_body and joint_regressor")
        if joint_regressor.shape != (24, gt_body.n_vertices):
            raise ValueError(f"joint_regressor has shape {joint_regressor.shape}, expected (24, {gt_body.n_vertices})")
    failure = None
    if pred is None or pred.n_vertices == 0 or pred.n_faces == 0:
        failure = ("empty", "prediction is empty")
    else:
        try:
            pred.validate()
        except MeshError as exc:
            failure = ("failed", str(exc))
    if failure is None:
        try:
            row.update(proto.compute(pred, gt, _Context(seed=seed, gt_mask=mask, gt_body=gt_body,
                                                        joint_regressor=joint_regressor)))
            return row
        except MeshError as exc:
            failure = ("failed", str(exc))
    row["status"], row["error"] = failure
    row.update(proto.penalty_values(gt))
    return row
