"""Every metric a scores or timings table can show, declared once: its unit, its direction and
how tables aggregate it, in the style of lm-evaluation-harness's ``metric_list`` (``metric``,
``aggregation``, ``higher_is_better``).

Protocols (`avatarbench.metrics.protocols`) refer to these declarations for the metrics they
compute, the runner for the ones it measures itself (a registration's uncertainty, spread,
iterations and descent trace; the wall seconds of each harness stage), and tables read the
direction (the arrows, which value is best) and the aggregation from here rather than from
what a stored row says. A table that names an undeclared key is an error naming it.
"""
from __future__ import annotations

from dataclasses import dataclass

from avatarbench.metrics.masks import BODY_REGIONS

__all__ = ["MetricInfo", "UnknownMetric", "AGGREGATIONS", "METRICS", "TIMED_STAGES", "metric_info", "stage_metric"]

# How a table reduces a metric's values: over the frames of a subject (all its cloth types,
# frames, views), then over subjects, every subject weighing the same; the interval is a
# bootstrap over the subjects' values.
AGGREGATIONS: dict[str, str] = {
    "mean": "mean over frames, then over subjects",
    "share": "share of frames where a 0/1 flag is 1 (its mean over frames), then the mean over subjects",
}

# the harness stages whose wall seconds the timings table holds (metric ``<stage>_s``)
TIMED_STAGES = ("prepare", "load-checkpoint", "fit", "predict")


class UnknownMetric(KeyError):
    """A metric key without a declaration; the message names it."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


@dataclass(frozen=True)
class MetricInfo:
    """One metric: ``key`` (the unit at the end of its name where it has one), ``unit`` (``""``
    for unitless ratios and counts), ``higher_is_better``, ``aggregation`` (a key of
    `AGGREGATIONS`) and a short ``description``."""

    key: str
    unit: str
    higher_is_better: bool
    aggregation: str = "mean"
    description: str = ""

    def __post_init__(self) -> None:
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"metric {self.key}: aggregation {self.aggregation!r} is not one of "
                             f"{', '.join(AGGREGATIONS)}")

    @property
    def arrow(self) -> str:
        """The direction as a table header shows it: ↑ higher is better, ↓ lower is better."""
        return "↑" if self.higher_is_better else "↓"

    def row_fields(self) -> dict:
        """The fields a stored score row takes from the declaration: metric, unit, direction."""
        return {"metric": self.key, "unit": self.unit, "higher_is_better": self.higher_is_better}


def _distance(key: str, unit: str, description: str) -> MetricInfo:
    """A distance: lower is better, averaged."""
    return MetricInfo(key, unit, False, "mean", description)


def stage_metric(stage: str) -> str:
    """The timings-table metric key of a harness stage's wall seconds: ``<stage>_s``."""
    return f"{stage}_s"


_DECLARED = (
    # surface and volume agreement (MetaAvatar, Occupancy Networks)
    MetricInfo("iou", "", True, "mean", "volumetric intersection over union"),
    MetricInfo("normal_consistency", "", True, "mean", "agreement of nearest surface normals"),
    _distance("chamfer_cm", "cm", "Chamfer distance between vertices"),
    _distance("chamfer_l1_cm", "cm", "symmetric Chamfer-L1 between surface samples"),
    _distance("p2s_cm", "cm", "point-to-surface distance, GT vertices to the predicted surface"),
    # LVD: scan fitting, registration and single-view body estimation
    *(_distance(f"{kind}_{direction}_mm", "mm", f"{kind.upper()} {direction.replace('_', ' ')}")
      for direction in ("recon_to_scan", "scan_to_recon") for kind in ("v2v", "v2s")),
    _distance("joint_error_cm", "cm", "distance between regressed joints of the predicted and GT bodies"),
    _distance("vertex_error_cm", "cm", "distance between corresponding body vertices"),
    _distance("v2v_mm", "mm", "distance between corresponding body vertices"),
    _distance("v2s_mm", "mm", "distance from predicted vertices to the GT body surface"),
    # a registration's own measurements (the runner's, not a protocol's)
    _distance("uncertainty_mm", "mm", "mean per-vertex uncertainty of the forward pass (LVD Eq. 3)"),
    _distance("init_spread_mm", "mm", "spread of the result over random initialisations"),
    MetricInfo("iterations", "", False, "mean", "descent iterations until convergence"),
    MetricInfo("converged", "", True, "share", "whether the descent converged within its cap"),
    _distance("descent_vertex_error_cm", "cm", "vertex error after each descent iteration, all vertices"),
    *(_distance(f"descent_vertex_error_cm_{region}", "cm", f"vertex error after each descent iteration, {region}")
      for region in BODY_REGIONS),
    MetricInfo("descent_seconds", "s", False, "mean", "seconds from the input to each descent iteration"),
    # the harness's stage timings (the timings table)
    *(MetricInfo(stage_metric(stage), "s", False, "mean", f"wall seconds of the {stage} stage")
      for stage in TIMED_STAGES),
)

METRICS: dict[str, MetricInfo] = {m.key: m for m in _DECLARED}


def metric_info(key: str) -> MetricInfo:
    """The declaration of ``key``; `UnknownMetric` (a `KeyError`) names an undeclared key."""
    try:
        return METRICS[key]
    except KeyError:
        raise UnknownMetric(f"undeclared metric {key!r}; declared in avatarbench.metrics.declarations: "
                            f"{', '.join(METRICS)}") from None
