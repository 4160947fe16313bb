"""Paper-style tables from the results store: mean over subjects with a 95% bootstrap interval
(subjects resampled, fixed seed), n shown, best ranked value in bold; Markdown, LaTeX, HTML, CSV.

Each metric's direction (the arrow, which value is best), unit and aggregation come from its
declaration (`avatarbench.metrics.declarations`), not from the stored rows. Which tables a
suite has, and their rows and ranking, is `avatarbench.leaderboard.report`'s business; plots
are in `avatarbench.leaderboard.figures`.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from avatarbench.leaderboard.table_spec import TableSpec
from avatarbench.metrics.declarations import metric_info, stage_metric

__all__ = ["aggregate", "render_table", "bootstrap_interval", "stage_times", "table_rows", "perceptual_column",
           "FORMATS", "FAILED_MARK", "FAILED_NOTE"]

FORMATS = ("md", "tex", "html", "csv")
# how a declared aggregation reduces a subject's frames; a share is the mean of 0/1 flags
_FRAME_REDUCERS = {"mean": "mean", "share": "mean"}
_AGGREGATE_COLUMNS = ["row", "column", "metric", "mean", "lo", "hi", "n", "higher_is_better", "unit", "failed"]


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


def _per_subject(df: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    """One row per ``keys`` group (which include metric and subject), in order of first
    appearance: ``value``, the frames reduced by the metric's declared aggregation, and
    ``failed``, the share of failed frames."""
    how = df["metric"].map(lambda m: _FRAME_REDUCERS[metric_info(m).aggregation])
    parts = [g.groupby(keys, sort=False).agg(value=("value", reducer), failed=("failed", "mean"))
             for reducer, g in df.groupby(how, sort=False)]
    order = df.groupby(keys, sort=False).size().index
    return pd.concat(parts).reindex(order).reset_index()


def aggregate(scores: pd.DataFrame, spec: TableSpec) -> pd.DataFrame:
    """One row per (row value, column value, metric): mean, interval, n subjects, and the
    metric's declared direction and unit.

    Frames are reduced within each subject first (all its cloth types and frames; by the
    metric's declared aggregation: a mean, or for a 0/1 flag the share of frames), then
    subjects are averaged, so every subject weighs the same. ``failed`` is the share of
    failed frames (scored with the protocol's penalties), averaged the same way.
    """
    if scores.empty:
        return pd.DataFrame(columns=_AGGREGATE_COLUMNS)
    df = scores[scores["metric"].isin(spec.metrics)]
    for key, value in spec.where.items():
        df = df[df[key].astype(str) == value]
    if df.empty:
        return pd.DataFrame(columns=_AGGREGATE_COLUMNS)
    failed = df["frame_status"].eq("failed") if "frame_status" in df.columns else pd.Series(False, index=df.index)
    per_subject = _per_subject(df.assign(failed=failed.astype(float)), [spec.rows, spec.columns, "metric", "subject"])
    if spec.paired is not None:
        return _paired_differences(per_subject, spec)
    if spec.average:  # a subject's mean over the columns, as one more column
        avg = (per_subject.groupby([spec.rows, "metric", "subject"], sort=False)
               .agg(value=("value", "mean"), failed=("failed", "mean"))
               .reset_index().assign(**{spec.columns: "avg"}))
        per_subject = pd.concat([per_subject.astype({spec.columns: str}), avg], ignore_index=True)
    out = []
    for (row, col, metric), g in per_subject.groupby([spec.rows, spec.columns, "metric"], sort=False):
        info = metric_info(metric)
        lo, hi = bootstrap_interval(g["value"].to_numpy())
        out.append({"row": row, "column": col, "metric": metric, "mean": g["value"].mean(), "lo": lo, "hi": hi,
                    "n": len(g), "higher_is_better": info.higher_is_better, "unit": info.unit,
                    "failed": float(g["failed"].mean())})
    return pd.DataFrame(out, columns=_AGGREGATE_COLUMNS)


def _paired_differences(per_subject: pd.DataFrame, spec: TableSpec) -> pd.DataFrame:
    """`aggregate` of a ``paired`` table: per (method, column, metric) the mean over subjects of
    the method's value minus the paired method's on the same subject, its bootstrap interval,
    and ``better``, the number of those subjects on which the method is the better one."""
    key = [spec.columns, "metric", "subject"]
    reference = per_subject[per_subject[spec.rows].astype(str) == spec.paired]
    if reference.empty:
        return pd.DataFrame(columns=[*_AGGREGATE_COLUMNS, "better"])
    both = per_subject[per_subject[spec.rows].astype(str) != spec.paired].merge(
        reference[key + ["value", "failed"]], on=key, suffixes=("", "_ref"))
    out = []
    for (row, col, metric), g in both.groupby([spec.rows, spec.columns, "metric"], sort=False):
        info = metric_info(metric)
        diff = (g["value"] - g["value_ref"]).to_numpy()
        lo, hi = bootstrap_interval(diff)
        better = int((diff > 0).sum() if info.higher_is_better else (diff < 0).sum())
        out.append({"row": row, "column": col, "metric": metric, "mean": float(diff.mean()), "lo": lo, "hi": hi,
                    "n": len(g), "higher_is_better": info.higher_is_better, "unit": info.unit,
                    "failed": float(np.maximum(g["failed"], g["failed_ref"]).mean()), "better": better})
    return pd.DataFrame(out, columns=[*_AGGREGATE_COLUMNS, "better"])


def paired_note(spec: TableSpec) -> str:
    """What a ``paired`` table's cells are."""
    return (f"Differences from {spec.paired}: per subject, the method's value minus {spec.paired}'s, averaged over "
            f"the n subjects both have, with the 95% bootstrap interval of those differences; k/n: the subjects on "
            f"which the method is better than {spec.paired} (lower for ↓ metrics, higher for ↑)")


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
            if spec.paired is not None:  # a signed difference, and on how many subjects the method is better
                value = f"{r['mean']:+.{digits}f}{mark}{interval} {int(r['better'])}/{int(r['n'])}"
            text.loc[r["row"], (metric, col)] = "failed" if failed[i] >= 1 else value
        candidates = g[g["row"].isin(ranked) & (failed[g.index] < 1)]
        if len(candidates):
            idx = candidates["mean"].idxmax() if metric_info(metric).higher_is_better else candidates["mean"].idxmin()
            best.loc[candidates.loc[idx, "row"], (metric, col)] = True
    n = agg.groupby("row")["n"].max()
    text[("n", "")] = [str(int(n[r])) for r in rows]
    best[("n", "")] = False
    return text, best


def perceptual_column(scores: dict) -> tuple[str, dict[str, str], str]:
    """A table's ``ps`` column from a study's stored scores (`avatarbench.study.score`'s JSON):
    its header naming the raters (simulated or human) and the numbers of clips and of answers
    (clips x raters where every clip has as many, ``answers_per_clip``), the
    cell of each method in the study ("0.43 [0.31, 0.55]", the reference's "0.50"), and the note
    saying what the numbers are."""
    reference, simulated = scores["study"]["reference"], bool(scores.get("simulated"))
    raters = "simulated raters" if simulated else "human raters"
    ref = scores["ps"][reference]
    clips, answers = int(ref["clips"]), int(ref["answers"])
    spread = scores.get("answers_per_clip") or {}
    if clips and spread.get("min") == spread.get("max") is not None:  # the same number of raters on every clip
        per_clip = f"{clips} clips x {int(spread['max'])}"
    else:
        per_clip = f"{clips} clips, {answers} answers"
    cells = {}
    for method, entry in scores["ps"].items():
        lo, hi = entry["ci95"]
        if method == reference:
            cells[method] = f"{entry['ps']:.2f}"
        elif entry["ps"] is None:
            cells[method] = "-"
        else:
            interval = f" [{lo:.2f}, {hi:.2f}]" if lo is not None and hi is not None else ""
            cells[method] = f"{entry['ps']:.2f}{interval}"
    note = (f"PS: perceptual score against {reference} from {raters} (MetaAvatar supp. Sec. 5, P / (A - N): the "
            "share of answers choosing the method over the reference, 'not playing' left out); the reference's is "
            "0.5 and below 0.5 the reference looked more realistic; 95% bootstrap interval over clips; '-': not in "
            "the study")
    if simulated:
        note += ("; simulated raters: answers computed from the per-frame errors with noise (`avatarbench study "
                 "simulate`), not people's judgements")
    return f"PS ({raters}; {per_clip})", cells, note


FITS_ON = "fits on"  # the column naming what each method row fits a subject on
FIT_SECONDS = "fit s"  # the column of each method row's median fitting seconds per cell


def markdown_cell(text: str) -> str:
    """``text`` as one Markdown table cell that shows as written: a ``|`` (which would end the
    cell) is backslash-escaped, ``<``, ``>`` and ``&`` (which a renderer would pass on as HTML)
    become entities, and a newline a space."""
    import html

    return html.escape(text.replace("\n", " "), quote=False).replace("|", "\\|")


def latex_text(text: str) -> str:
    """``text`` as LaTeX body text that prints as written (its special characters escaped)."""
    specials = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}
    return "".join(specials.get(c, c) for c in text)


def _html_text(text: str) -> str:
    import html

    return html.escape(text, quote=True)


_ESCAPE = {"md": markdown_cell, "tex": latex_text, "html": _html_text}


def render_table(agg: pd.DataFrame, spec: TableSpec, *, fmt: str = "md", ranked: set[str] | None = None,
                 digits: int = 3, row_order: list | None = None, perceptual: dict | None = None,
                 fits_on: dict[str, str] | None = None, fits_on_note: str | None = None,
                 fit_seconds: dict[str, float] | None = None, fit_seconds_note: str | None = None) -> str:
    """Render an aggregated table; ``ranked`` names the rows that may be marked best;
    ``row_order`` (e.g. the suite's method order) orders the rows it names first;
    ``perceptual`` (a study's stored scores) adds the ``ps`` column (`perceptual_column`);
    ``fits_on`` (row -> what it fits on) adds the first column, "fits on", and
    ``fits_on_note`` says what it means beneath; ``fit_seconds`` (row -> median fitting
    seconds per cell) adds the column "fit s" before ``n``, and ``fit_seconds_note`` says
    beneath whether the learned rows kept the compute policy (`report.fit_time_note`)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown table format {fmt!r}; use one of {', '.join(FORMATS)}")
    if agg.empty:
        return f"{spec.title}: no results yet\n"
    ranked = set(agg["row"]) if ranked is None else ranked
    text, best = _wide(agg, spec, ranked, digits, row_order)
    if fits_on is not None:
        text.insert(0, (FITS_ON, ""), [fits_on.get(str(r), "?") for r in text.index])
        best.insert(0, (FITS_ON, ""), False)
    if fit_seconds is not None:  # before n, never bold: fewer seconds is no score
        n_text = text.pop(("n", ""))
        text[(FIT_SECONDS, "")] = [f"{fit_seconds[str(r)]:.1f}" if str(r) in fit_seconds else "-" for r in text.index]
        text[("n", "")] = n_text
        best = best.reindex(columns=text.columns, fill_value=False)
    ps_header, notes = None, [fits_on_note] if fits_on is not None and fits_on_note else []
    if perceptual is not None:  # before n; never bold, as the best-value marks are the metrics' own
        ps_header, ps_cells, ps_note = perceptual_column(perceptual)
        n_text = text.pop(("n", ""))
        text[("ps", "")] = [ps_cells.get(str(r), "-") for r in text.index]
        text[("n", "")] = n_text
        best = best.reindex(columns=text.columns, fill_value=False)
        notes.append(ps_note)
    if spec.paired is not None:
        notes.append(paired_note(spec))
    if fit_seconds is not None and fit_seconds_note:
        notes.append(fit_seconds_note)
    headers = [ps_header if m == "ps" else m if m in ("n", FITS_ON, FIT_SECONDS)
               else f"{m} {metric_info(m).arrow} {c}".strip() for m, c in text.columns]
    if fmt == "csv":
        flat = text.copy()
        flat.columns = headers
        return flat.rename_axis(spec.rows).to_csv()
    # every string a store, suite or plugin brought is escaped first; the best value's mark after
    escape, bold = _ESCAPE[fmt], {"md": "**{}**", "tex": r"\textbf{{{}}}", "html": "<b>{}</b>"}[fmt]
    shown = text.copy()
    for col in text.columns:
        shown[col] = [bold.format(escape(str(v))) if b else escape(str(v)) for v, b in zip(text[col], best[col])]
    shown.columns = [escape(str(h)) for h in headers]
    shown.index = [escape(str(i)) for i in shown.index]
    shown = shown.rename_axis(escape(str(spec.rows))).reset_index()
    if "failed" in agg.columns and bool((agg["failed"] > 0).any()):
        notes.insert(0, FAILED_NOTE)
    if fmt == "md":
        lines = ["| " + " | ".join(shown.columns) + " |", "|" + "---|" * len(shown.columns)]
        lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in shown.itertuples(index=False)]
        note = "".join(f"\n{n}\n" for n in notes)
        return f"**{markdown_cell(spec.title)}**\n\n" + "\n".join(lines) + "\n" + note
    if fmt == "tex":
        tex = shown.to_latex(index=False, escape=False, caption=latex_text(spec.title), label=f"tab:{spec.name}")
        return tex + "".join(f"% {n}\n" for n in notes)
    import html

    table = shown.to_html(index=False, escape=False, border=0, classes="results")
    table = table.replace(">", f"><caption>{html.escape(spec.title)}</caption>", 1)
    return table + "".join(f"<p class='note'>{html.escape(n)}</p>" for n in notes)


def stage_times(runs: pd.DataFrame, timings: pd.DataFrame) -> pd.DataFrame:
    """Harness stage timings as score-like rows: metric ``<stage>_s`` (wall seconds) per ok
    cell, with the cell and its method, subject, cloth type, budget, seed, device and a
    ``subject_cloth`` column, for tables in the layout of MetaAvatar's fine-tuning-time table."""
    cols = ["cell", "method", "subject", "cloth_type", "budget", "seed", "device", "subject_cloth", "split", "metric",
            "value"]
    if runs.empty or timings.empty:
        return pd.DataFrame(columns=cols)
    ok = runs[runs["status"] == "ok"]
    keep = [c for c in ("cell", "method", "subject", "cloth_type", "budget", "seed", "device") if c in ok.columns]
    df = timings.merge(ok[keep], on="cell")
    if "device" not in df.columns:
        df["device"] = "cpu"
    return df.assign(subject_cloth=df["subject"] + "-" + df["cloth_type"], split="all",
                     metric=df["stage"].map(stage_metric), value=df["wall_s"])[cols]


def table_rows(spec: TableSpec, scores: pd.DataFrame, runs: pd.DataFrame, timings: pd.DataFrame) -> pd.DataFrame:
    """The rows a table aggregates: scores, or stage timings for ``source: timings``."""
    return stage_times(runs, timings) if spec.source == "timings" else scores
