"""Named, versioned metric protocols and `evaluate`.

A protocol fixes everything a number depends on besides the two meshes: which metrics, their
units, sampling counts and seeds, part masks, and the penalty values an empty or failed
prediction receives. Every result row records the protocol's name, so numbers from different
protocols are never compared by accident. A changed definition gets a new version, never an
edit of an old one; a correction that makes a protocol more faithful to its reference
implementation keeps the name and raises `Protocol.revision`, so stored numbers of an older
revision are told apart (and rescored) rather than mixed with new ones.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from avatarbench.geometry import Mesh, MeshError
from avatarbench.metrics.declarations import MetricInfo, metric_info
from avatarbench.metrics.distances import SurfaceIndex, match_surface_samples, nearest_neighbor, v2s, v2v
from avatarbench.metrics.masks import METAAVATAR_PARTS, part_mask
from avatarbench.metrics.volume import iou

__all__ = [
    "MetricInfo",
    "ProtocolMetric",
    "Protocol",
    "PROTOCOLS",
    "get_protocol",
    "evaluate",
]

M_TO_CM, M_TO_MM = 100.0, 1000.0


@dataclass(frozen=True)
class ProtocolMetric:
    """One scalar a protocol reports: its declaration (`avatarbench.metrics.declarations`:
    key, unit, direction, aggregation), the penalty and what this protocol measures.

    ``penalty`` is the value given to an empty or failed prediction: a number, or
    ``"gt_diagonal"`` for the ground truth's bounding-box diagonal in the metric's unit (a
    distance no reasonable prediction exceeds).
    """

    info: MetricInfo
    penalty: float | str
    description: str

    @property
    def key(self) -> str:
        return self.info.key

    @property
    def unit(self) -> str:
        return self.info.unit

    @property
    def higher_is_better(self) -> bool:
        return self.info.higher_is_better


def _metric(key: str, penalty: float | str, description: str) -> ProtocolMetric:
    """A declared metric as a protocol reports it."""
    return ProtocolMetric(metric_info(key), penalty, description)


@dataclass(frozen=True)
class Protocol:
    """A named, versioned evaluation: ``compute(pred, gt, ctx)`` returns the metric values.

    ``revision`` (an int >= 1) counts corrections of this protocol's definition made under the
    same name, each bringing it closer to the reference implementation it reproduces; numbers
    of different revisions are not comparable, so stored results carry both name and revision.
    Revision 2 of ``metaavatar-cape-v1`` takes angle-weighted vertex normals for normal
    consistency (revision 1: area-weighted); revision 2 of ``occnet-v1`` draws its IoU points in
    the ground truth's 1.1 cube (revision 1: the union box of both meshes padded by 10%).
    """

    name: str
    description: str
    metrics: tuple[ProtocolMetric, ...]
    compute: Callable[[Mesh, Mesh, "_Context"], dict] = field(repr=False)
    seed: int = 0
    uses_part_mask: bool = False
    needs_body: bool = False  # registration: scored against the GT body (`evaluate(gt_body=...)`)
    needs_joint_regressor: bool = False  # joints regressed from body vertices (`evaluate(joint_regressor=...)`)
    revision: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.revision, bool) or not isinstance(self.revision, int) or self.revision < 1:
            raise ValueError(f"protocol {self.name}: revision must be an int >= 1, got {self.revision!r}")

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


def _occnet_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    # Occupancy Networks' IoU points: uniform in the GT's cube of side 1.1 x its longest side.
    vol = iou(pred, gt, method="sampled", n_points=100_000, domain="gt-cube", padding=0.1, seed=ctx.seed)
    # One set of samples serves Chamfer and normal consistency, as in Occupancy Networks.
    match = match_surface_samples(pred, gt, n_samples=100_000, seed=ctx.seed)
    return {
        "iou": vol.iou,
        "chamfer_l1_cm": match.chamfer(order=1).mean() * M_TO_CM,
        "normal_consistency": match.normal_consistency().mean(),
        "iou_method": vol.method,
        "iou_reason": vol.reason,
    }


def _metaavatar_cape(pred: Mesh, gt: Mesh, ctx: _Context, *, bidirectional: bool) -> dict:
    """MetaAvatar's evaluation script (``eval_chamfer_distance_and_normal_consistency.py``),
    one-directional as its run script calls it, or with its ``--bi-directional`` flag."""
    gt_mask = np.ones(gt.n_vertices, dtype=bool) if ctx.gt_mask is None else ctx.gt_mask
    gt_points = gt.vertices[gt_mask]
    g2p, g2p_index = nearest_neighbor(gt_points, pred.vertices)  # GT vertex -> nearest predicted vertex
    g2p_surface = SurfaceIndex(pred).distance(gt_points)
    chamfer_m, p2s_m = float(g2p.mean()), float(g2p_surface.mean())
    if bidirectional:
        # The predicted vertices scored are those whose nearest GT vertex is in the part mask.
        p2g, p2g_index = nearest_neighbor(pred.vertices, gt.vertices)
        pred_mask = gt_mask[p2g_index]
        if not pred_mask.any():
            raise MeshError(f"{pred.name or 'prediction'}: no predicted vertex is nearest to a GT vertex "
                            "of the part mask; the prediction -> GT direction is undefined")
        p2g_surface = SurfaceIndex(gt).distance(pred.vertices[pred_mask])
        chamfer_m = 0.5 * (chamfer_m + float(p2g[pred_mask].mean()))
        p2s_m = 0.5 * (p2s_m + float(p2g_surface.mean()))
    # Normal consistency is one-directional in both modes, with trimesh's (angle-weighted)
    # vertex normals of the whole meshes, as MetaAvatar computes it.
    n_pred = pred.vertex_normals(weighting="angle")
    n_gt = gt.vertex_normals(weighting="angle")[gt_mask]
    nc = 1.0 - np.linalg.norm(n_pred[g2p_index] - n_gt, axis=1)
    vol = iou(pred, gt, method="exact", seed=ctx.seed, on_failure="fallback")
    return {
        "chamfer_cm": chamfer_m * M_TO_CM,
        "p2s_cm": p2s_m * M_TO_CM,
        "normal_consistency": float(nc.mean()),
        "iou": vol.iou,
        "iou_method": vol.method,
        "iou_reason": vol.reason,
    }


def _metaavatar_cape_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    return _metaavatar_cape(pred, gt, ctx, bidirectional=False)


def _metaavatar_cape_bidirectional_v1(pred: Mesh, gt: Mesh, ctx: _Context) -> dict:
    return _metaavatar_cape(pred, gt, ctx, bidirectional=True)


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
    _metric(f"{kind}_{direction}_mm", "gt_diagonal", f"{kind.upper()} {direction}")
    for direction in ("recon_to_scan", "scan_to_recon")
    for kind in ("v2v", "v2s")
)
_IOU = _metric("iou", 0.0, "volumetric intersection over union")
_METAAVATAR_MASK = (
    "{0,1,2,3,4,5,6,9,13,14,16,17,18,19} (hands, wrists, feet, ankles, neck and head excluded; "
    "needs the GT's part weights)"
)
_METAAVATAR_NC_AND_IOU = (
    "normal consistency = 1 - mean ||n_pred(nn) - n_gt|| over the masked GT vertices, nn their "
    "nearest predicted vertex, with unit vertex normals weighted by corner angle (trimesh's "
    "vertex_normals, which MetaAvatar's evaluation uses); exact IoU (manifold3d, "
    "additivity-checked, 1M-point sampled fallback)."
)
_METAAVATAR_NC_METRIC = _metric("normal_consistency", -1.0, "1 - mean difference of angle-weighted vertex normals")

PROTOCOLS: dict[str, Protocol] = {
    p.name: p
    for p in (
        Protocol(
            name="occnet-v1",
            description=(
                "Occupancy Networks evaluation: IoU from 100k points uniform in the ground "
                "truth's cube (side 1.1 x its longest bounding-box side, centred on its box: "
                "Occupancy Networks' 1.1 cube in the frame where that side is 1; independent of "
                "the prediction, whose parts outside it are ignored), inside by fast winding "
                "number >= 0.5; Chamfer-L1 = 0.5*(accuracy + completeness) between 100k surface "
                "samples of each mesh, in cm; normal consistency = mean |n . n_nn| over both "
                "directions. Sampling seed 0. An empty prediction scores IoU 0 and normal "
                "consistency -1 as in Occupancy Networks, and Chamfer-L1 the GT's bounding-box "
                "diagonal, where Occupancy Networks leaves it undefined and its means skip it. "
                "Revision 2 (revision 1 sampled IoU in the union box padded by 10%)."
            ),
            metrics=(
                _IOU,
                _metric("chamfer_l1_cm", "gt_diagonal", "symmetric Chamfer-L1 on samples"),
                _metric("normal_consistency", -1.0, "mean |cos| of nearest-sample normals"),
            ),
            compute=_occnet_v1,
            revision=2,
        ),
        Protocol(
            name="metaavatar-cape-v1",
            description=(
                "MetaAvatar CAPE evaluation, one-directional (its evaluation script's default, "
                "which its run_evaluation.sh uses; the mode our tables report), on GT vertices of parts "
                + _METAAVATAR_MASK + ": Chamfer = mean distance GT vertex -> nearest predicted "
                "vertex, cm; P2S = mean distance GT vertex -> predicted surface, cm; "
                + _METAAVATAR_NC_AND_IOU + " Revision 2 (revision 1 weighted vertex normals by area)."
            ),
            metrics=(
                _metric("chamfer_cm", "gt_diagonal", "GT vertices -> predicted vertices"),
                _metric("p2s_cm", "gt_diagonal", "GT vertices -> predicted surface"),
                _METAAVATAR_NC_METRIC,
                _IOU,
            ),
            compute=_metaavatar_cape_v1,
            uses_part_mask=True,
            revision=2,
        ),
        Protocol(
            name="metaavatar-cape-bidirectional-v1",
            description=(
                "MetaAvatar CAPE evaluation with its evaluation script's --bi-directional flag (an "
                "option; the tables report the one-directional metaavatar-cape-v1): GT vertices of parts "
                + _METAAVATAR_MASK + ", and predicted vertices whose nearest GT vertex is one of them. "
                "Chamfer = 0.5*(mean distance masked GT vertex -> nearest predicted vertex + mean distance masked predicted "
                "vertex -> nearest GT vertex), cm; P2S = 0.5*(mean distance masked GT vertex -> "
                "predicted surface + mean distance masked predicted vertex -> GT surface), cm; "
                "normal consistency and IoU as in metaavatar-cape-v1 (one-directional there too): "
                + _METAAVATAR_NC_AND_IOU
            ),
            metrics=(
                _metric("chamfer_cm", "gt_diagonal", "mean of both vertex directions"),
                _metric("p2s_cm", "gt_diagonal", "mean of both vertex-to-surface directions"),
                _METAAVATAR_NC_METRIC,
                _IOU,
            ),
            compute=_metaavatar_cape_bidirectional_v1,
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
                _metric("joint_error_cm", "gt_diagonal", "regressed joints, pred vs GT body"),
                _metric("vertex_error_cm", "gt_diagonal", "corresponding body vertices"),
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
                _metric("v2v_mm", "gt_diagonal", "corresponding body vertices"),
                _metric("v2s_mm", "gt_diagonal", "predicted vertices -> GT body surface"),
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
    if pred is None or pred.n_vertices == 0:
        failure = ("empty", "prediction is empty")
    elif pred.n_faces == 0:  # a method that returned points: nothing to score as a surface
        failure = ("failed", f"prediction is a point cloud ({pred.n_vertices} vertices, no faces); "
                             "the metrics need a triangle mesh")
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
