"""Matplotlib figures for tables and the site, rendered off-screen to PNG bytes: a table's
plots (`table_plots`: metric against the fitting frames, convergence of a descent, bars,
metric against fitting seconds) and the helpers that style and lay them out. Every plot draws
methods in a colour-blind-safe palette and references (sanity baselines, oracles) as grey dashed
lines labelled at their end, with the legend outside the axes (`line_styles`, `finish_figure`).
Each ``*_figure`` returns the matplotlib figure and each ``*_plot`` its PNG. Units come from the
metrics' declarations (`avatarbench.metrics.declarations`)."""
from __future__ import annotations

import numpy as np
import pandas as pd

from avatarbench.leaderboard.table_spec import TableSpec
from avatarbench.metrics.declarations import metric_info

__all__ = ["PALETTE", "REFERENCE_COLOR", "is_reference", "line_styles", "new_figure", "finish_figure", "figure_png",
           "budget_curve", "budget_figure", "budget_plot", "off_scale_limit", "convergence_figure", "convergence_plot",
           "bar_figure", "bar_plot", "compute_curve", "compute_figure", "compute_plot", "table_plots"]

# Okabe and Ito's colour-blind-safe palette ("Color Universal Design"), its yellow and black
# last: yellow is the faintest on white, and black reads as an axis
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")
# more methods than colours: the palette again with another marker and dash
_MARKERS = "os^Dv"
_DASHES = ("-", "-.", ":")
# references (sanity baselines, oracles) are context, not competitors: grey, dashed, labelled
# where their line ends instead of in the legend
REFERENCE_COLOR = "0.45"
# a compute plot draws a distance on a log axis when its values span more than this factor
LOG_SPAN = 10.0


def is_reference(name: str) -> bool:
    """Whether registered method ``name`` is a reference row of a plot: its spec's status is
    ``"reference"`` (a sanity baseline) or it is unranked (an oracle). A method the registry
    does not know here (a plugin not installed) is drawn as a method."""
    from avatarbench.methods.registry import MethodNotFound, get_method

    try:
        spec = get_method(name).spec
    except MethodNotFound:
        return False
    return spec.status == "reference" or not spec.ranked


def line_styles(lines, references=()) -> dict[str, dict]:
    """Matplotlib keyword arguments for each of ``lines`` (names, in drawing order): a name in
    ``references`` is grey and dashed with no legend entry (label it with `label_line_end`);
    the others take `PALETTE`'s colours in order, with the next marker and dash each time the
    colours run out, and a legend label of their name."""
    styles, k = {}, 0
    for name in dict.fromkeys(lines):
        if name in references:
            styles[name] = {"color": REFERENCE_COLOR, "linestyle": "--", "linewidth": 1.2, "marker": ".",
                            "label": "_" + name}  # a leading underscore keeps a line out of the legend
            continue
        round_ = k // len(PALETTE)
        styles[name] = {"color": PALETTE[k % len(PALETTE)], "linestyle": _DASHES[round_ % len(_DASHES)],
                        "marker": _MARKERS[round_ % len(_MARKERS)], "label": name}
        k += 1
    return styles


END_LABEL = "end-label"  # the gid of `label_line_end`'s texts, which `finish_figure` spreads apart


def label_line_end(ax, x: float, y: float, text: str, *, axes_x: bool = False) -> None:
    """Write ``text`` in the reference grey just right of the right end (``x``, ``y``) of a
    line; with ``axes_x``, ``x`` is a fraction of the axes' width (a horizontal reference
    level). `finish_figure` moves labels that would overlap apart and the legend beyond them."""
    coords = ("axes fraction", "data") if axes_x else "data"
    ax.annotate(text, xy=(x, y), xycoords=coords, xytext=(4, 0), textcoords="offset points", ha="left",
                va="center", fontsize=7, color=REFERENCE_COLOR, annotation_clip=False, gid=END_LABEL)


def _spread_end_labels(fig, ax) -> float:
    """Move the end labels of ``ax`` apart vertically until none overlaps another, keeping their
    mean height; returns how far past the axes' right edge they reach, as a fraction of its
    width (0 when they do not)."""
    labels = [t for t in ax.texts if t.get_gid() == END_LABEL]
    if not labels:
        return 0.0
    renderer = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(renderer) for t in labels]
    order = np.argsort([b.y0 + b.y1 for b in boxes])
    centres = np.array([(boxes[i].y0 + boxes[i].y1) / 2 for i in order])
    gap = 1.1 * max(b.height for b in boxes)
    placed = centres.copy()
    for k in range(1, len(placed)):
        placed[k] = max(placed[k], placed[k - 1] + gap)
    placed -= (placed - centres).mean()
    points_per_pixel = 72.0 / fig.dpi
    for k, i in enumerate(order):
        dx, dy = labels[i].xyann
        labels[i].xyann = (dx, dy + (placed[k] - centres[k]) * points_per_pixel)
    axes_box = ax.get_window_extent(renderer)
    reach = max(t.get_window_extent(renderer).x1 for t in labels) - axes_box.x1
    return max(0.0, reach / axes_box.width)


def _registered_names(runs: pd.DataFrame) -> dict[str, str]:
    """Each table row label of ``runs`` (``method``: a suite entry) to its registered method
    name (``method_name``; the label itself where the runs do not record one)."""
    if "method" not in runs.columns:
        return {}
    if "method_name" not in runs.columns:
        return {str(m): str(m) for m in runs["method"].unique()}
    pairs = runs.drop_duplicates("method")[["method", "method_name"]]
    return {str(m): str(n if isinstance(n, str) else m) for m, n in pairs.itertuples(index=False)}


def _in_order(df: pd.DataFrame, column: str, order) -> pd.DataFrame:
    """``df`` with its rows sorted (stably) by where ``column``'s value comes in ``order`` (a
    table's row order: lines and legend entries follow the suite), values not in it last."""
    if not order:
        return df
    rank = {str(v): i for i, v in enumerate(order)}
    return df.iloc[np.argsort([rank.get(str(v), len(rank)) for v in df[column]], kind="stable")]


def _reference_rows(labels, runs: pd.DataFrame) -> set[str]:
    names = _registered_names(runs)
    return {label for label in labels if is_reference(names.get(str(label), str(label)))}


def new_figure(width: float, height: float, ncols: int = 1):
    """A figure and axes (an array of ``ncols`` side by side) on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, ncols, figsize=(width, height), dpi=100)


def finish_figure(fig, ax, ylabel: str, title: str, title_size: int = 10):
    """Label and lay out ``fig``: with several axes the first gets the label and the figure the
    title; the legend (the labelled lines of every axes) goes outside the last axes, on its
    right beyond the references' end labels, so it never covers a line. Returns ``fig``."""
    axes = np.atleast_1d(ax)
    axes[0].set_ylabel(ylabel)
    if len(axes) == 1:
        axes[0].set_title(title, fontsize=title_size)
    else:
        fig.suptitle(title, fontsize=title_size)
    handles, labels = {}, []
    for a in axes:
        for handle, label in zip(*a.get_legend_handles_labels()):
            if label not in handles:
                handles[label] = handle
                labels.append(label)
    fig.tight_layout()
    fig.canvas.draw()  # the end labels' sizes are known only once drawn
    reach = [_spread_end_labels(fig, a) for a in axes][-1]
    if labels:
        axes[-1].legend([handles[label] for label in labels], labels, fontsize=8, loc="upper left",
                        bbox_to_anchor=(1.03 + reach, 1.0), borderaxespad=0.0, frameon=False)
    return fig


def figure_png(fig) -> bytes:
    """Encode a finished figure (`finish_figure`) as PNG, its outside legend included, and close it."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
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


def budget_figure(rows: pd.DataFrame, runs: pd.DataFrame, spec: TableSpec, metric: str, row_order=None):
    """The figure of `budget_plot`: ``metric`` (mean over subjects) against the number of
    fitting frames (mean over subjects), one point per budget and one line per method
    (`budget_curve`), in ``row_order`` (the table's), references grey and dashed
    (`line_styles`). A method whose values run off the scale (`off_scale_limit`) says its
    largest value in its label."""
    curve = _in_order(budget_curve(rows, runs, spec, metric), "method", row_order)
    fig, ax = new_figure(6, 3.6)
    top = off_scale_limit(curve["value"])
    styles = line_styles(curve["method"], _reference_rows(curve["method"].unique(), runs))
    for method, g in curve.groupby("method", sort=False):
        g = g.sort_values("frames")
        style = dict(styles[method])
        off = top is not None and g["value"].max() > top
        text = f"{method} (off the scale: up to {g['value'].max():.3g})" if off else method
        reference = style["label"].startswith("_")
        style["label"] = "_" + text if reference else text
        ax.plot(g["frames"], g["value"], **style)
        if reference:
            keep = g[g["value"] <= top] if top is not None else g
            end = (keep if len(keep) else g).iloc[-1]
            label_line_end(ax, float(end["frames"]), float(min(end["value"], top) if top else end["value"]), text)
    if top is not None:
        ax.set_ylim(min(0.0, float(np.nanmin(curve["value"]))) - 0.05 * top, top)
    ax.set_xscale("log")
    ticks = sorted(set(curve["frames"].round().astype(int)))
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("fitting frames per subject/cloth type (mean over subjects)")
    unit = metric_info(metric).unit
    return finish_figure(fig, ax, f"{metric} [{unit}]" if unit else metric, spec.title, title_size=9)


def budget_plot(rows: pd.DataFrame, runs: pd.DataFrame, spec: TableSpec, metric: str, row_order=None) -> bytes:
    """PNG of `budget_figure`."""
    return figure_png(budget_figure(rows, runs, spec, metric, row_order))


def convergence_figure(scores: pd.DataFrame, spec: TableSpec, runs: pd.DataFrame | None = None):
    """The figure of `convergence_plot`: each of the table's error metrics (mean over subjects)
    against the descent iteration, one colour per method (references grey and dashed, given
    the ``runs`` that name their registered methods) and one marker per body region, all
    vertices drawn thicker (LVD's convergence figure); a table's ``where`` filter applies.
    When the table has a metric in seconds (``descent_seconds``), a second panel draws the
    same errors against the mean seconds at each iteration (LVD's error-vs-time plot)."""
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
    methods = list(dict.fromkeys(errors["method"]))
    styles = line_styles(methods, _reference_rows(methods, runs) if runs is not None else ())
    regions = list(dict.fromkeys(m.rsplit("_cm_", 1)[1] if "_cm_" in m else "all vertices" for m in errors["metric"]))
    for (method, metric), g in errors.groupby(["method", "metric"], sort=False):
        g = g.sort_values("iteration")
        region = metric.rsplit("_cm_", 1)[1] if "_cm_" in metric else "all vertices"
        base = styles[method]
        style = {"color": base["color"], "linestyle": base["linestyle"], "markersize": 3,
                 "marker": _MARKERS[regions.index(region) % len(_MARKERS)],
                 "linewidth": 2.0 if region == "all vertices" else 1.0, "label": f"{method}: {region}"}
        axes[0].plot(g["iteration"], g["value"], **style)
        t = seconds[seconds["method"] == method].set_index("iteration")["value"]
        if len(seconds) and len(t):
            axes[1].plot(t.reindex(g["iteration"]).to_numpy(), g["value"], **style)
    axes[0].set_xlabel("iteration")
    if len(seconds):
        axes[1].set_xlabel("seconds since the input arrived (mean)")
    unit = errors["unit"].iloc[0]
    return finish_figure(fig, axes, f"error [{unit}]" if unit else "error", spec.title, title_size=9)


def convergence_plot(scores: pd.DataFrame, spec: TableSpec, runs: pd.DataFrame | None = None) -> bytes:
    """PNG of `convergence_figure`."""
    return figure_png(convergence_figure(scores, spec, runs))


def bar_figure(agg: pd.DataFrame, metric: str, title: str):
    """The figure of `bar_plot`: bars of ``metric`` per table row, one bar per column in
    `PALETTE`'s colours, with the 95% intervals, from `aggregate`'s output."""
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
        ax.bar(x, sub["mean"], width, yerr=err, capsize=3, label=str(col), color=PALETTE[k % len(PALETTE)])
    ax.set_xticks(np.arange(len(rows)) + width * (len(cols) - 1) / 2, [str(r) for r in rows])
    unit = metric_info(metric).unit
    return finish_figure(fig, ax, f"{metric}" + (f" [{unit}]" if unit else ""), title)


def bar_plot(agg: pd.DataFrame, metric: str, title: str) -> bytes:
    """PNG of `bar_figure`."""
    return figure_png(bar_figure(agg, metric, title))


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


def compute_figure(aggregated: pd.DataFrame, runs: pd.DataFrame, fit_seconds: dict[str, float], spec: TableSpec,
                   metric: str, column, row_order=None):
    """The figure of `compute_plot`: ``metric`` (the table's mean over subjects) in ``column``
    against the median fitting seconds per cell, one point per suite entry and one line per
    method through its entries in order of seconds (ann-benchmarks' quality-against-speed
    view), log seconds, the methods in ``row_order`` (the table's); a reference row
    (`is_reference`: the grid's floor, an oracle) is a grey dashed level across the plot,
    labelled at its right end. A distance (a metric with a unit) whose plotted values span
    more than ``LOG_SPAN`` times is drawn on a log axis too, so that one method far behind does
    not flatten the others' curves."""
    curve = _in_order(compute_curve(aggregated, runs, fit_seconds, metric, column), "row", row_order)
    # the curve's ``method`` is the registered name: a reference is drawn as a level, below
    curve_methods = curve[~curve["method"].map(is_reference).astype(bool)]
    if curve_methods.empty:
        raise ValueError(f"{spec.name}: no {metric!r} values with fitting seconds to plot")
    fig, ax = new_figure(6, 3.6)
    styles = line_styles(curve_methods["method"])
    for method, g in curve_methods.groupby("method", sort=False):
        g = g.sort_values("seconds")
        ax.plot(g["seconds"], g["value"], **styles[method])
    names = _registered_names(runs)
    d = aggregated[(aggregated["metric"] == metric) & (aggregated["column"].astype(str) == str(column))]
    for row, value in zip(d["row"].astype(str), d["mean"]):
        if np.isfinite(value) and is_reference(names.get(row, row)):
            ax.axhline(float(value), color=REFERENCE_COLOR, linestyle="--", linewidth=1.2)
            label_line_end(ax, 1.0, float(value), row, axes_x=True)
    ax.set_xscale("log")
    _plain_log_ticks(ax.xaxis)
    ax.set_xlabel("fitting seconds per cell (median)")
    unit = metric_info(metric).unit
    values = curve_methods["value"].to_numpy(dtype=float)
    if unit and (values > 0).all() and values.max() > LOG_SPAN * values.min():
        ax.set_yscale("log")
        _plain_log_ticks(ax.yaxis)
    label = f"{metric} [{unit}]" if unit else metric
    return finish_figure(fig, ax, f"{label} {metric_info(metric).arrow} {column}", spec.title, title_size=9)


def compute_plot(aggregated: pd.DataFrame, runs: pd.DataFrame, fit_seconds: dict[str, float], spec: TableSpec,
                 metric: str, column, row_order=None) -> bytes:
    """PNG of `compute_figure`."""
    return figure_png(compute_figure(aggregated, runs, fit_seconds, spec, metric, column, row_order))


def _plain_log_ticks(axis) -> None:
    """Ticks at 1, 2 and 5 times the powers of ten of a log ``axis`` (``ax.xaxis`` or
    ``ax.yaxis``), written as plain numbers (10, 20, 50 rather than 10^1, 2 x 10^1)."""
    from matplotlib.ticker import LogLocator, NullFormatter, StrMethodFormatter

    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(StrMethodFormatter("{x:g}"))
    axis.set_minor_formatter(NullFormatter())


def table_plots(spec: TableSpec, rows: pd.DataFrame, runs: pd.DataFrame, *, aggregated: pd.DataFrame | None = None,
                fit_seconds: dict[str, float] | None = None, row_order=None) -> list[tuple[str, bytes]]:
    """The plots a table asks for, from the rows it aggregates (`tables.table_rows`) and the
    runs, as (name, PNG bytes): one per metric for ``plot: budget`` and ``plot: bars`` (the
    table's values as bars), one for ``plot: convergence``, one per metric and column for
    ``plot: compute`` (with the ``aggregated`` table and each row's ``fit_seconds``; pairs
    without a timed row are left out); none without a plot or rows. Lines follow ``row_order``
    (the table's rows in the suite's order) where given."""
    from avatarbench.leaderboard.tables import aggregate

    if spec.plot is None or rows.empty:
        return []
    if spec.plot == "compute":  # metric and column pairs with no timed method (nothing fitted) draw nothing
        agg = aggregate(rows, spec) if aggregated is None else aggregated
        pairs = [(m, c) for m in spec.metrics for c in dict.fromkeys(agg["column"])
                 if (~compute_curve(agg, runs, fit_seconds or {}, m, c)["method"].map(is_reference).astype(bool)).any()]
        return [(f"{spec.name}-{m}-{c}", compute_plot(agg, runs, fit_seconds or {}, spec, m, c, row_order))
                for m, c in pairs]
    if spec.plot == "bars":
        agg = aggregate(rows, spec)
        return [(f"{spec.name}-{m}", bar_plot(agg, m, spec.title)) for m in spec.metrics if (agg["metric"] == m).any()]
    if spec.plot == "budget":
        return [(f"{spec.name}-{metric}", budget_plot(rows, runs, spec, metric, row_order)) for metric in spec.metrics]
    return [(spec.name, convergence_plot(rows, spec, runs))]
