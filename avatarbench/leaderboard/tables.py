"""Paper-style tables from the results store: mean over subjects with a 95% bootstrap interval
(subjects resampled, fixed seed), n shown, best ranked value in bold; Markdown, LaTeX, HTML, CSV."""
from __future__ import annotations

import numpy as np
import pandas as pd

from avatarbench.benchmarks.suite import TableSpec

__all__ = ["aggregate", "current_revision_runs", "warn_stale_revisions", "render_table", "bootstrap_interval", "stage_times", "table_rows",
           "budget_plot", "convergence_plot", "bar_plot", "suite_plots", "FORMATS", "FAILED_MARK", "FAILED_NOTE"]

FORMATS = ("md", "tex", "html", "csv")


def current_revision_runs(runs: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, int]]:
    """The runs scored under their protocol's current revision, and per protocol how many were
    scored under an earlier one (left out: their numbers are not comparable; `avatarbench
    run` runs them again). Runs stored before revisions were recorded count as revision 1."""
    from avatarbench.metrics.protocols import PROTOCOLS

    if runs.empty or "protocol" not in runs.columns:
        return runs, {}
    stored = runs["protocol_revision"] if "protocol_revision" in runs.columns else pd.Series(1, index=runs.index)
    current = runs["protocol"].map(lambda p: getattr(PROTOCOLS.get(p), "revision", 1))
    stale = stored.fillna(1).astype(int) != current
    return runs[~stale], runs[stale].groupby("protocol").size().to_dict()


def warn_stale_revisions(stale: dict[str, int]) -> None:
    """Say on stderr which stored cells `current_revision_runs` left out, and the remedy."""
    import sys

    for protocol, n in stale.items():
        print(f"note: {n} stored cells were scored under an earlier revision of {protocol} and are left out; "
              "`avatarbench run` runs them again", file=sys.stderr)


def bootstrap_interval(values: np.ndarray, *, n_resamples: int = 2000, seed: int = 0,
                       level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (one per subject)."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return float(values.mean()), float(values.mean())
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (n_resamples, len(values)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def aggregate(scores: pd.DataFrame, spec: TableSpec) -> pd.DataFrame:
    """One row per (row value, column value, metric): mean, interval, n subjects, direction.

    Frames are averaged within each subject first (all its cloth types and frames), then
    subjects are averaged, so every subject weighs the same. ``failed`` is the share of
    failed frames (scored with the protocol's penalties), averaged the same way.
    """
    if scores.empty:
        return pd.DataFrame(columns=["row", "column", "metric", "mean", "lo", "hi", "n", "higher_is_better", "unit",
                                     "failed"])
    df = scores[scores["metric"].isin(spec.metrics)]
    for key, value in spec.where.items():
        df = df[df[key].astype(str) == value]
    failed = df["frame_status"].eq("failed") if "frame_status" in df.columns else pd.Series(False, index=df.index)
    per_subject = (df.assign(failed=failed.astype(float))
                   .groupby([spec.rows, spec.columns, "metric", "subject"], sort=False)
                   .agg(value=("value", "mean"), higher_is_better=("higher_is_better", "first"), unit=("unit", "first"),
                        failed=("failed", "mean"))
                   .reset_index())
    if spec.average and len(per_subject):  # a subject's mean over the columns, as one more column
        avg = (per_subject.groupby([spec.rows, "metric", "subject"], sort=False)
               .agg(value=("value", "mean"), higher_is_better=("higher_is_better", "first"), unit=("unit", "first"),
                    failed=("failed", "mean"))
               .reset_index().assign(**{spec.columns: "avg"}))
        per_subject = pd.concat([per_subject.astype({spec.columns: str}), avg], ignore_index=True)
    out = []
    for (row, col, metric), g in per_subject.groupby([spec.rows, spec.columns, "metric"], sort=False):
        lo, hi = bootstrap_interval(g["value"].to_numpy())
        out.append({"row": row, "column": col, "metric": metric, "mean": g["value"].mean(), "lo": lo, "hi": hi,
                    "n": len(g), "higher_is_better": bool(g["higher_is_better"].iloc[0]), "unit": g["unit"].iloc[0],
                    "failed": float(g["failed"].mean())})
    return pd.DataFrame(out)


FAILED_MARK = "*"
FAILED_NOTE = (f"{FAILED_MARK} some frames failed and are scored with the protocol's penalties; "
               "'failed': every frame failed")


def _ordered(values: list, order) -> list:
    """``values`` with those ``order`` names first, in its order; the rest as they come."""
    order = [str(o) for o in (order or [])]
    first = sorted((v for v in values if str(v) in order), key=lambda v: order.index(str(v)))
    return first + [v for v in values if str(v) not in order]


def _wide(agg: pd.DataFrame, spec: TableSpec, ranked: set[str], digits: int,
          row_order: list | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Formatted cells and a same-shaped mask of the best ranked cells."""
    rows = _ordered(list(dict.fromkeys(agg["row"])), row_order)
    columns = _ordered(list(dict.fromkeys(agg["column"])), spec.column_order)
    cols = [(m, c) for m in spec.metrics for c in columns]
    text = pd.DataFrame("", index=rows, columns=pd.MultiIndex.from_tuples(cols))
    best = pd.DataFrame(False, index=rows, columns=text.columns)
    failed = agg["failed"] if "failed" in agg.columns else pd.Series(0.0, index=agg.index)
    for (metric, col), g in agg.groupby(["metric", "column"], sort=False):
        for i, r in g.iterrows():
            interval = f" [{r['lo']:.{digits}f}, {r['hi']:.{digits}f}]" if r["n"] > 1 else ""
            mark = FAILED_MARK if failed[i] > 0 else ""
            value = f"{r['mean']:.{digits}f}{mark}{interval}"
            text.loc[r["row"], (metric, col)] = "failed" if failed[i] >= 1 else value
        candidates = g[g["row"].isin(ranked) & (failed[g.index] < 1)]
        if len(candidates):
            idx = candidates["mean"].idxmax() if candidates["higher_is_better"].iloc[0] else candidates["mean"].idxmin()
            best.loc[candidates.loc[idx, "row"], (metric, col)] = True
    n = agg.groupby("row")["n"].max()
    text[("n", "")] = [str(int(n[r])) for r in rows]
    best[("n", "")] = False
    return text, best


def render_table(agg: pd.DataFrame, spec: TableSpec, *, fmt: str = "md", ranked: set[str] | None = None,
                 digits: int = 3, row_order: list | None = None) -> str:
    """Render an aggregated table; ``ranked`` names the rows that may be marked best;
    ``row_order`` (e.g. the suite's method order) orders the rows it names first."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown table format {fmt!r}; use one of {', '.join(FORMATS)}")
    if agg.empty:
        return f"{spec.title}: no results yet\n"
    ranked = set(agg["row"]) if ranked is None else ranked
    text, best = _wide(agg, spec, ranked, digits, row_order)
    arrows = {m: ("↑" if agg[agg["metric"] == m]["higher_is_better"].iloc[0] else "↓")
              for m in spec.metrics if (agg["metric"] == m).any()}
    headers = [f"{m} {arrows.get(m, '')} {c}".strip() if m != "n" else "n" for m, c in text.columns]
    if fmt == "csv":
        flat = text.copy()
        flat.columns = headers
        return flat.rename_axis(spec.rows).to_csv()
    bold = {"md": "**{}**", "tex": r"\textbf{{{}}}", "html": "<b>{}</b>"}[fmt]
    shown = text.copy()
    for col in text.columns:
        shown[col] = [bold.format(v) if b else v for v, b in zip(text[col], best[col])]
    shown.columns = headers
    shown = shown.rename_axis(spec.rows).reset_index()
    any_failed = "failed" in agg.columns and bool((agg["failed"] > 0).any())
    if fmt == "md":
        lines = ["| " + " | ".join(shown.columns) + " |", "|" + "---|" * len(shown.columns)]
        lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in shown.itertuples(index=False)]
        note = f"\n{FAILED_NOTE}\n" if any_failed else ""
        return f"**{spec.title}**\n\n" + "\n".join(lines) + "\n" + note
    if fmt == "tex":
        tex = shown.to_latex(index=False, escape=False, caption=spec.title, label=f"tab:{spec.name}")
        return tex + (f"% {FAILED_NOTE}\n" if any_failed else "")
    import html

    table = shown.to_html(index=False, escape=False, border=0, classes="results")
    table = table.replace(">", f"><caption>{html.escape(spec.title)}</caption>", 1)
    return table + (f"<p class='note'>{html.escape(FAILED_NOTE)}</p>" if any_failed else "")


def stage_times(runs: pd.DataFrame, timings: pd.DataFrame) -> pd.DataFrame:
    """Harness stage timings as score-like rows: metric ``<stage>_s`` (wall seconds) per cell,
    with the cell's method, subject, cloth type, budget, seed, device and a ``subject_cloth``
    column, for tables in the layout of MetaAvatar's fine-tuning-time table."""
    cols = ["method", "subject", "cloth_type", "budget", "seed", "device", "subject_cloth", "split", "metric", "value",
            "unit", "higher_is_better"]
    if runs.empty or timings.empty:
        return pd.DataFrame(columns=cols)
    ok = runs[runs["status"] == "ok"]
    keep = [c for c in ("cell", "method", "subject", "cloth_type", "budget", "seed", "device") if c in ok.columns]
    df = timings.merge(ok[keep], on="cell")
    if "device" not in df.columns:
        df["device"] = "cpu"
    return df.assign(subject_cloth=df["subject"] + "-" + df["cloth_type"], split="all", metric=df["stage"] + "_s",
                     value=df["wall_s"], unit="s", higher_is_better=False)[cols]


def table_rows(spec: TableSpec, scores: pd.DataFrame, runs: pd.DataFrame, timings: pd.DataFrame) -> pd.DataFrame:
    """The rows a table aggregates: scores, or stage timings for ``source: timings``."""
    return stage_times(runs, timings) if spec.source == "timings" else scores


def budget_plot(scores: pd.DataFrame, runs: pd.DataFrame, spec: TableSpec, metric: str) -> bytes:
    """PNG: ``metric`` (mean over subjects) against the number of fitting frames, one line per
    method; a table's ``where`` filter applies (e.g. one evaluation split)."""
    from avatarbench.leaderboard.figures import figure_png, new_figure

    df = scores[scores["metric"] == metric]
    for key, value in spec.where.items():
        if key != "budget":
            df = df[df[key].astype(str) == value]
    frames = runs[runs["status"] == "ok"][["cell", "n_fit_frames"]] if "n_fit_frames" in runs.columns else None
    if frames is None or df.empty:
        raise ValueError(f"{spec.name}: no scores of {metric!r} with fitting-frame counts to plot")
    df = df.merge(frames, on="cell")
    per_subject = df.groupby(["method", "n_fit_frames", "subject"])["value"].mean().reset_index()
    mean = per_subject.groupby(["method", "n_fit_frames"])["value"].mean().reset_index()
    fig, ax = new_figure(6, 3.6)
    for method, g in mean.groupby("method", sort=False):
        g = g.sort_values("n_fit_frames")
        ax.plot(g["n_fit_frames"], g["value"], marker="o", label=method)
    ax.set_xscale("log")
    ticks = sorted(set(mean["n_fit_frames"].astype(int)))
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("fitting frames per subject/cloth type")
    unit = df["unit"].iloc[0]
    return figure_png(fig, ax, f"{metric} [{unit}]" if unit else metric, spec.title, title_size=9)


def convergence_plot(scores: pd.DataFrame, spec: TableSpec) -> bytes:
    """PNG: each of the table's error metrics (mean over subjects) against the descent
    iteration, one line per method and metric (LVD's convergence figure: all vertices and each
    body region); a table's ``where`` filter applies. When the table has a metric in seconds
    (``descent_seconds``), a second panel draws the same errors against the mean seconds at
    each iteration (LVD's error-vs-time plot)."""
    from avatarbench.leaderboard.figures import figure_png, new_figure

    df = scores[scores["metric"].isin(spec.metrics)]
    for key, value in spec.where.items():
        df = df[df[key].astype(str) == value]
    if df.empty or "iteration" not in df.columns:
        raise ValueError(f"{spec.name}: no per-iteration scores to plot")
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
    from avatarbench.leaderboard.figures import figure_png, new_figure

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
    unit = d["unit"].iloc[0]
    return figure_png(fig, ax, f"{metric}" + (f" [{unit}]" if unit else ""), title)


def suite_plots(spec: TableSpec, scores: pd.DataFrame, runs: pd.DataFrame) -> list[tuple[str, bytes]]:
    """The plots a table asks for, as (name, PNG bytes): one per metric for ``plot: budget``
    and ``plot: bars`` (the table's values as bars), one for ``plot: convergence``; none
    without a plot or scores."""
    if spec.plot is None or scores.empty:
        return []
    if spec.plot == "bars":
        agg = aggregate(scores, spec)
        return [(f"{spec.name}-{m}", bar_plot(agg, m, spec.title)) for m in spec.metrics if (agg["metric"] == m).any()]
    if spec.plot == "budget":
        return [(f"{spec.name}-{metric}", budget_plot(scores, runs, spec, metric)) for metric in spec.metrics]
    return [(spec.name, convergence_plot(scores, spec))]
