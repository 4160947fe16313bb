"""Matplotlib figures for tables and the site, rendered off-screen to PNG bytes: a table's
plots (`table_plots`: metric against the fitting frames, convergence of a descent, bars,
metric against fitting seconds) and
the helpers that lay them out. Units come from the metrics' declarations
(`avatarbench.metrics.declarations`)."""
from __future__ import annotations

import numpy as np
import pandas as pd

from avatarbench.leaderboard.table_spec import TableSpec
from avatarbench.metrics.declarations import metric_info

__all__ = ["new_figure", "figure_png", "budget_curve", "budget_plot", "off_scale_limit", "convergence_plot", "bar_plot",
           "compute_curve", "compute_plot", "table_plots"]


def new_figure(width: float, height: float, ncols: int = 1):
    """A figure and axes (an array of ``ncols`` side by side) on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, ncols, figsize=(width, height), dpi=100)


def figure_png(fig, ax, ylabel: str, title: str, title_size: int = 10) -> bytes:
    """Label, lay out, encode and close ``fig``; with several axes the first gets the label and
    the figure the title, the last the legend."""
    import io

    import matplotlib.pyplot as plt

    axes = np.atleast_1d(ax)
    axes[0].set_ylabel(ylabel)
    if len(axes) == 1:
        axes[0].set_title(title, fontsize=title_size)
    else:
        fig.suptitle(title, fontsize=title_size)
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def budget_curve(rows: pd.DataFrame, runs: pd.DataFrame, spec: TableSpec, metric: str) -> pd.DataFrame:
    """The points of a budget plot: one row per (method, budget) with ``frames``, the mean over
    subjects of the fitting frames the budget kept (subjects keep different numbers of frames
    under one budget), and ``value``, the mean over subjects of each subject's mean ``metric``
    (as the tables weigh subjects); the table's ``where`` applies, but for the budget."""
    df = rows[rows["metric"] == metric]
    for key, value in spec.where.items():
        if key != "budget":
            df = df[df[key].astype(str) == value]
    frames = runs[runs["status"] == "ok"][["cell", "n_fit_frames"]] if "n_fit_frames" in runs.columns else None
    if frames is None or df.empty:
        raise ValueError(f"{spec.name}: no scores of {metric!r} with fitting-frame counts to plot")
    df = df.merge(frames, on="cell")
    per_subject = (df.groupby(["method", "budget", "subject"], sort=False)
                   .agg(value=("value", "mean"), frames=("n_fit_frames", "mean")).reset_index())
    return (per_subject.groupby(["method", "budget"], sort=False)
            .agg(frames=("frames", "mean"), value=("value", "mean")).reset_index())


OFF_SCALE = 4.0  # a plot's y axis stops at this many times the median of its values


def off_scale_limit(values) -> float | None:
    """The top of a plot's y axis when some ``values`` lie beyond `OFF_SCALE` times the median
    of the finite ones (so that one failed method does not flatten every other line), else
    None; a limit with 10% headroom over the largest value kept."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if v.size == 0:
        return None
    cap = OFF_SCALE * abs(float(np.median(v)))
    if cap <= 0 or v.max() <= cap:
        return None
    return 1.1 * float(v[v <= cap].max())


def budget_plot(rows: pd.DataFrame, runs: pd.DataFrame, spec: TableSpec, metric: str) -> bytes:
    """PNG: ``metric`` (mean over subjects) against the number of fitting frames (mean over
    subjects), one point per budget and one line per method (`budget_curve`). A method whose
    values run off the scale (`off_scale_limit`) says its largest value in the legend."""
    curve = budget_curve(rows, runs, spec, metric)
    fig, ax = new_figure(6, 3.6)
    top = off_scale_limit(curve["value"])
    markers = "os^Dv"  # with ten colours, more than ten methods still get distinct lines
    for i, (method, g) in enumerate(curve.groupby("method", sort=False)):
        g = g.sort_values("frames")
        label = method if top is None or g["value"].max() <= top else \
            f"{method} (off the scale: up to {g['value'].max():.3g})"
        ax.plot(g["frames"], g["value"], marker=markers[i // 10 % len(markers)], color=f"C{i % 10}", label=label)
    if top is not None:
        ax.set_ylim(min(0.0, float(np.nanmin(curve["value"]))) - 0.05 * top, top)
    ax.set_xscale("log")
    ticks = sorted(set(curve["frames"].round().astype(int)))
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("fitting frames per subject/cloth type (mean over subjects)")
    unit = metric_info(metric).unit
    return figure_png(fig, ax, f"{metric} [{unit}]" if unit else metric, spec.title, title_size=9)


def convergence_plot(scores: pd.DataFrame, spec: TableSpec) -> bytes:
    """PNG: each of the table's error metrics (mean over subjects) against the descent
    iteration, one line per method and metric (LVD's convergence figure: all vertices and each
    body region); a table's ``where`` filter applies. When the table has a metric in seconds
    (``descent_seconds``), a second panel draws the same errors against the mean seconds at
    each iteration (LVD's error-vs-time plot)."""
    df = scores[scores["metric"].isin(spec.metrics)]
    for key, value in spec.where.items():
        df = df[df[key].astype(str) == value]
    if df.empty or "iteration" not in df.columns:
        raise ValueError(f"{spec.name}: no per-iteration scores to plot")
    df = df.assign(unit=df["metric"].map(lambda m: metric_info(m).unit))
    per_subject = df.groupby(["method", "metric", "unit", "iteration", "subject"], sort=False)["value"].mean()
    mean = per_subject.groupby(["method", "metric", "unit", "iteration"], sort=False).mean().reset_index()
    seconds = mean[mean["unit"] == "s"]
    errors = mean[mean["unit"] != "s"]
    if errors.empty:
        raise ValueError(f"{spec.name}: no per-iteration errors to plot")
    fig, axes = new_figure(10 if len(seconds) else 6, 3.6, ncols=2 if len(seconds) else 1)
    axes = np.atleast_1d(axes)
    for (method, metric), g in errors.groupby(["method", "metric"], sort=False):
        g = g.sort_values("iteration")
        region = metric.rsplit("_cm_", 1)[1] if "_cm_" in metric else "all vertices"
        style = {"marker": "o", "markersize": 3, "linewidth": 2.0 if region == "all vertices" else 1.0}
        axes[0].plot(g["iteration"], g["value"], label=f"{method}: {region}", **style)
        t = seconds[seconds["method"] == method].set_index("iteration")["value"]
        if len(seconds) and len(t):
            axes[1].plot(t.reindex(g["iteration"]).to_numpy(), g["value"], label=f"{method}: {region}", **style)
    axes[0].set_xlabel("iteration")
    if len(seconds):
        axes[1].set_xlabel("seconds since the input arrived (mean)")
    unit = errors["unit"].iloc[0]
    return figure_png(fig, axes, f"error [{unit}]" if unit else "error", spec.title, title_size=9)


def bar_plot(agg: pd.DataFrame, metric: str, title: str) -> bytes:
    """PNG: bars of ``metric`` per table row, one bar per column, with the 95% intervals, from
    `aggregate`'s output."""
    d = agg[agg["metric"] == metric]
    if d.empty:
        raise ValueError(f"no aggregated values of {metric!r} to plot")
    rows, cols = list(dict.fromkeys(d["row"])), list(dict.fromkeys(d["column"]))
    fig, ax = new_figure(7, 3.2)
    width = 0.8 / max(len(cols), 1)
    for k, col in enumerate(cols):
        sub = d[d["column"] == col].set_index("row").reindex(rows)
        x = np.arange(len(rows)) + k * width
        err = np.vstack([sub["mean"] - sub["lo"], sub["hi"] - sub["mean"]])
        ax.bar(x, sub["mean"], width, yerr=err, capsize=3, label=str(col))
    ax.set_xticks(np.arange(len(rows)) + width * (len(cols) - 1) / 2, [str(r) for r in rows])
    unit = metric_info(metric).unit
    return figure_png(fig, ax, f"{metric}" + (f" [{unit}]" if unit else ""), title)


def compute_curve(aggregated: pd.DataFrame, runs: pd.DataFrame, fit_seconds: dict[str, float], metric: str,
                  column) -> pd.DataFrame:
    """The points of a compute plot: one row per table row (a suite entry) with its method's
    registered name (``method``, from the runs' ``method_name``), ``seconds`` (its median
    fitting seconds per cell, `report.fit_seconds_by_row`) and ``value`` (the table's mean of
    ``metric`` in ``column``); rows without fitting seconds are left out."""
    d = aggregated[(aggregated["metric"] == metric) & (aggregated["column"].astype(str) == str(column))]
    names = (runs.drop_duplicates("method").set_index("method")["method_name"]
             if "method_name" in runs.columns else pd.Series(dtype=str))
    out = pd.DataFrame({"row": d["row"].astype(str), "value": d["mean"].to_numpy()})
    out["method"] = [str(names.get(r, r)) for r in out["row"]]
    out["seconds"] = [fit_seconds.get(r, np.nan) for r in out["row"]]
    return out.dropna(subset=["seconds", "value"])


def compute_plot(aggregated: pd.DataFrame, runs: pd.DataFrame, fit_seconds: dict[str, float], spec: TableSpec,
                 metric: str, column) -> bytes:
    """PNG: ``metric`` (the table's mean over subjects) in ``column`` against the median
    fitting seconds per cell, one point per suite entry and one line per method through its
    entries in order of seconds (ann-benchmarks' quality-against-speed view); log seconds."""
    curve = compute_curve(aggregated, runs, fit_seconds, metric, column)
    if curve.empty:
        raise ValueError(f"{spec.name}: no {metric!r} values with fitting seconds to plot")
    fig, ax = new_figure(6, 3.6)
    markers = "os^Dv"
    for i, (method, g) in enumerate(curve.groupby("method", sort=False)):
        g = g.sort_values("seconds")
        ax.plot(g["seconds"], g["value"], marker=markers[i // 10 % len(markers)], color=f"C{i % 10}", label=method)
    ax.set_xscale("log")
    ax.set_xlabel("fitting seconds per cell (median)")
    unit = metric_info(metric).unit
    label = f"{metric} [{unit}]" if unit else metric
    return figure_png(fig, ax, f"{label} {metric_info(metric).arrow} {column}", spec.title, title_size=9)


def table_plots(spec: TableSpec, rows: pd.DataFrame, runs: pd.DataFrame, *, aggregated: pd.DataFrame | None = None,
                fit_seconds: dict[str, float] | None = None) -> list[tuple[str, bytes]]:
    """The plots a table asks for, from the rows it aggregates (`tables.table_rows`) and the
    runs, as (name, PNG bytes): one per metric for ``plot: budget`` and ``plot: bars`` (the
    table's values as bars), one for ``plot: convergence``, one per metric and column for
    ``plot: compute`` (with the ``aggregated`` table and each row's ``fit_seconds``; pairs
    without a timed row are left out); none without a plot or rows."""
    from avatarbench.leaderboard.tables import aggregate

    if spec.plot is None or rows.empty:
        return []
    if spec.plot == "compute":  # metric and column pairs with no timed row (nothing fitted) draw nothing
        agg = aggregate(rows, spec) if aggregated is None else aggregated
        pairs = [(m, c) for m in spec.metrics for c in dict.fromkeys(agg["column"])
                 if len(compute_curve(agg, runs, fit_seconds or {}, m, c))]
        return [(f"{spec.name}-{m}-{c}", compute_plot(agg, runs, fit_seconds or {}, spec, m, c)) for m, c in pairs]
    if spec.plot == "bars":
        agg = aggregate(rows, spec)
        return [(f"{spec.name}-{m}", bar_plot(agg, m, spec.title)) for m in spec.metrics if (agg["metric"] == m).any()]
    if spec.plot == "budget":
        return [(f"{spec.name}-{metric}", budget_plot(rows, runs, spec, metric)) for metric in spec.metrics]
    return [(spec.name, convergence_plot(rows, spec))]
