"""The report of a results store, one for every reader: `avatarbench table` (and the tables
`avatarbench run` prints at its end), `avatarbench check` and the leaderboard site. For a suite
it says which tables there are, the rows each aggregates and its rendered content, which
methods are ranked, and the notes on what was left out or needs a look.

Which stored runs a suite's tables show: a table row is one entry of the suite's ``methods:``
(its ``label``), and shows the cells of exactly that entry's configuration as the suite reads
now: the method, its preset, every parameter's value (the suite's overrides and the code's
defaults included) and the method's version, scored under one of the suite's protocols
(``protocol``, ``registration.protocol``), stored by this suite or by another suite on the
same dataset. Cells of the suite's methods in another configuration (an edited entry, a
changed default) are left out with a note counting them, never averaged in; entries without
cells are named in a note. A cell's key does not include the suite, so a cell another suite
stored on the same data is this suite's cell too (`avatarbench run` skips it as stored). Runs
scored under an earlier revision of their protocol are left out, with a note
(`current_revision_runs`); failed cells are counted in a note; damaged cells are skipped by the
store, with a warning (`StoredResults.warnings`). A table whose rows are methods shows what
each fits a subject on (`fits_on_labels`), and names the rows that fit on privileged inputs.

Ranking (which rows may be bold): a method the registry knows is ranked as its spec says
(``ranked=False`` keeps the ground-truth oracle out). A method the registry does not know or
cannot load (a third-party package uninstalled since the run, an import that fails) keeps its
rows and is ranked, unless its stored runs record ``ranked`` false, and a note names it.

Perceptual scores: a table with ``perceptual: true`` shows the PS of the suite's perceptual
study stored in the store (`stored_perceptual`: ``perceptual/<suite>-<source>.json``, written
by `avatarbench study score`), human raters' where stored, else simulated raters'; never both.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import pandas as pd

from avatarbench.leaderboard.table_spec import TableSpec
from avatarbench.leaderboard.tables import aggregate, perceptual_column, render_table, table_rows

__all__ = ["SuiteDefinition", "StoredResults", "ReportTable", "SuiteReport", "read_results", "suite_runs",
           "current_revision_runs", "ranked_methods", "suite_report", "store_reports", "store_notes",
           "perceptual_path", "stored_perceptual", "PERCEPTUAL_SOURCES"]

# the answer sources of a perceptual study, the one a table prefers first
PERCEPTUAL_SOURCES = ("human", "simulated")


class SuiteDefinition(Protocol):
    """What the report reads of a suite (`avatarbench.benchmarks.suite.Suite` has it)."""

    name: str
    description: str
    dataset: dict
    protocol: str | None
    registration: dict
    methods: tuple[dict, ...]
    tables: tuple[TableSpec, ...]

    def order(self, field_name: str) -> list[str]: ...


# (suite name or source, the store's runs) -> (the suite, a note when its runs used other text);
# `avatarbench.benchmarks.suite.stored_suite` is one
SuiteResolver = Callable[[str, pd.DataFrame], tuple[SuiteDefinition, str | None]]


@dataclass(frozen=True)
class StoredResults:
    """Everything a store holds, read once: its complete cells' runs, scores and timings, and
    ``warnings``, one sentence per damaged cell the store skipped (with the remedy)."""

    root: Path
    runs: pd.DataFrame
    scores: pd.DataFrame
    timings: pd.DataFrame
    warnings: tuple[str, ...] = ()


def read_results(results_dir: str | Path) -> StoredResults:
    """Read the store under ``results_dir``; damaged cells are left out and named in
    ``warnings`` rather than printed."""
    from avatarbench.leaderboard.store import ResultsStore

    warnings: list[str] = []
    store = ResultsStore(results_dir, warn=warnings.append)
    runs, scores, timings = store.read("runs"), store.read("scores"), store.read("timings")
    return StoredResults(Path(results_dir), runs, scores, timings, tuple(warnings))


@dataclass(frozen=True)
class ReportTable:
    """One table of a suite as shown: ``spec`` (the suite's order of its columns filled in, a
    timing table's title naming the device), the ``rows`` it aggregates (scores, or stage
    timings), the suite's ``runs``, ``aggregated`` (`tables.aggregate`), the ``ranked`` rows
    and the suite's ``row_order``."""

    spec: TableSpec
    rows: pd.DataFrame
    runs: pd.DataFrame
    aggregated: pd.DataFrame
    ranked: frozenset[str]
    row_order: tuple[str, ...]
    perceptual: dict | None = None
    fits_on: dict[str, str] | None = None  # row label -> what it fits on (tables whose rows are methods)
    fit_seconds: dict[str, float] | None = None  # row label -> median fit seconds per cell (``fit_time``)
    fit_parity_rows: frozenset[str] = frozenset()  # the rows the compute policy holds to one fit time

    def render(self, fmt: str = "md") -> str:
        """The table in Markdown, LaTeX, HTML or CSV (`tables.FORMATS`), with a ``ps`` column
        when it has ``perceptual`` scores and a "fits on" column when its rows are methods."""
        shown = set(self.aggregated["row"].astype(str)) if len(self.aggregated) else set()
        fits_on = {row: text for row, text in self.fits_on.items() if row in shown} if self.fits_on else None
        return render_table(self.aggregated, self.spec, fmt=fmt, ranked=set(self.ranked),
                            row_order=list(self.row_order), perceptual=self.perceptual, fits_on=fits_on,
                            fits_on_note=_fits_on_note(fits_on),
                            fit_seconds=self.fit_seconds if self.spec.fit_time else None,
                            fit_seconds_note=(fit_time_note(self.fit_seconds, self.fit_parity_rows & shown)
                                              if self.spec.fit_time and self.fit_seconds else None))

    def render_reported(self, fmt: str = "md") -> str | None:
        """The paper's own numbers printed beside this table (``reported``), or None."""
        if self.spec.reported is None:
            return None
        from avatarbench.leaderboard.reported import render_reported

        return render_reported(self.spec.reported, fmt)

    def plots(self) -> list[tuple[str, bytes]]:
        """The plots the table asks for (`figures.table_plots`), as (name, PNG bytes)."""
        from avatarbench.leaderboard.figures import table_plots

        return table_plots(self.spec, self.rows, self.runs, aggregated=self.aggregated, fit_seconds=self.fit_seconds,
                           row_order=list(self.row_order))


@dataclass(frozen=True)
class SuiteReport:
    """A suite's part of a store: its ``runs`` (current protocol revisions), ``scores`` and
    ``timings``, its ``tables`` in the suite's order, and ``notes``, one sentence each, for
    whoever reads the tables (a changed suite file, stale, failed or unknown-method cells)."""

    suite: SuiteDefinition
    runs: pd.DataFrame
    scores: pd.DataFrame
    timings: pd.DataFrame
    tables: tuple[ReportTable, ...]
    notes: tuple[str, ...]


def _dataset_of(suite_text) -> dict | None:
    """The ``dataset`` mapping of a suite's stored YAML text, None without one."""
    import yaml

    if not isinstance(suite_text, str) or not suite_text.strip():
        return None
    try:
        data = yaml.safe_load(suite_text)
    except yaml.YAMLError:
        return None
    return data.get("dataset") if isinstance(data, dict) else None


def _stored_config(text) -> dict | None:
    """A runs row's ``method_config`` (JSON text) as a mapping; None where the row has none."""
    import json

    if not isinstance(text, str) or not text:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, dict) else None


def _candidate_runs(runs: pd.DataFrame, suite: SuiteDefinition) -> pd.DataFrame:
    """The stored runs scored under one of the suite's protocols and stored by this suite or
    by another on the same dataset, whatever their method and configuration."""
    keep = pd.Series(True, index=runs.index)
    if "protocol" in runs.columns:
        keep &= runs["protocol"].isin({suite.protocol, (suite.registration or {}).get("protocol")} - {None})
    if "suite" in runs.columns:
        same_data = pd.Series(False, index=runs.index)
        if "suite_text" in runs.columns:
            datasets = {text: _dataset_of(text) == suite.dataset for text in runs["suite_text"].dropna().unique()}
            same_data = runs["suite_text"].map(lambda text: datasets.get(text, False)).astype(bool)
        keep &= (runs["suite"] == suite.name) | same_data
    return runs[keep]


def _entry_labels(runs: pd.DataFrame, entries) -> pd.Series:
    """Per stored run, the label of the suite entry whose configuration it is (method, preset,
    every parameter's value, method version), or None. A condition on a column an old store
    lacks, or on an entry whose method cannot be loaded here, is not applied."""
    configs = {text: _stored_config(text) for text in runs["method_config"].dropna().unique()} \
        if "method_config" in runs.columns else {}
    column = {name: runs[name] if name in runs.columns else pd.Series(None, index=runs.index, dtype=object)
              for name in ("preset", "method_config", "method_version")}
    labels = []
    for method, preset, config, version in zip(runs["method"], column["preset"], column["method_config"],
                                               column["method_version"]):
        stored = configs.get(config) if isinstance(config, str) else None
        label = None
        for e in entries:
            if (e.name == method and (pd.isna(preset) or preset == e.preset) and e.same_config(stored)
                    and (e.version is None or pd.isna(version) or str(version) == e.version)):
                label = e.label
                break
        labels.append(label)
    return pd.Series(labels, index=runs.index, dtype=object)


def suite_runs(runs: pd.DataFrame, suite: SuiteDefinition, entries=None) -> pd.DataFrame:
    """The stored runs whose cells ``suite``'s tables show (see the module's docstring), each
    with the label of its suite entry in column ``entry``: only cells whose configuration is
    an entry's as the suite reads now (`avatarbench.benchmarks.suite.suite_entries`, or the
    given ``entries``)."""
    from avatarbench.benchmarks.suite import suite_entries

    if runs.empty or "method" not in runs.columns:
        return runs.assign(entry=pd.Series(dtype=object))
    candidates = _candidate_runs(runs, suite)
    labels = _entry_labels(candidates, suite_entries(suite) if entries is None else entries)
    return candidates[labels.notna()].assign(entry=labels[labels.notna()])


def _other_config_runs(runs: pd.DataFrame, shown: pd.DataFrame, suite: SuiteDefinition) -> pd.DataFrame:
    """The stored runs of the suite's methods, on its data and protocols, that the tables leave
    out because no entry has their configuration (other parameters, a changed default, another
    preset or method version)."""
    if runs.empty or "method" not in runs.columns or "cell" not in runs.columns:
        return runs.iloc[0:0]
    candidates = _candidate_runs(runs, suite)
    return candidates[candidates["method"].isin([m["name"] for m in suite.methods])
                      & ~candidates["cell"].isin(shown["cell"])]


def _other_config_note(other: pd.DataFrame) -> list[str]:
    """A note counting `_other_config_runs`: never averaged with the entries' cells."""
    if other.empty:
        return []
    counts = ", ".join(f"{method}: {n}" for method, n in other.groupby("method", sort=False).size().items())
    return [f"{len(other)} stored cells of the suite's methods were made with a configuration no entry of the suite "
            f"has now (other parameters, defaults, preset or method version) and are left out ({counts})"]


def _entries_without_rows(shown: pd.DataFrame, suite: SuiteDefinition) -> list[str]:
    """A note naming the suite's entries that have no stored cell in the tables (a run with
    ``--methods`` on a subset, cells not run yet, an entry added since)."""
    have = set(shown["entry"]) if "entry" in shown.columns else set()
    missing = [m["label"] for m in suite.methods if m["label"] not in have]
    if not missing:
        return []
    return [f"no stored cells for {len(missing)} of the suite's {len(suite.methods)} entries, so the tables have no "
            f"row for them: {', '.join(missing)} (`avatarbench run` on the suite runs them)"]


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


def current_budget_runs(runs: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """The runs whose budget has its current name, and how many were stored under the names of
    earlier versions (``1``, ``one``, ..., and a registration's ``every-<k>`` stride): left out,
    since their cells are new cells now and `avatarbench run` runs them again."""
    from avatarbench.datasets.dataset import RENAMED_BUDGETS
    from avatarbench.metrics.protocols import PROTOCOLS

    if runs.empty or "budget" not in runs.columns:
        return runs, 0
    budget = runs["budget"].astype(str)
    protocol = runs["protocol"] if "protocol" in runs.columns else pd.Series(None, index=runs.index)
    registration = protocol.map(lambda p: bool(getattr(PROTOCOLS.get(p), "needs_body", False)))
    old = budget.isin(list(RENAMED_BUDGETS)) | (registration & budget.str.startswith("every-"))
    return runs[~old], int(old.sum())


def _budget_note(n_old: int) -> list[str]:
    return [f"{n_old} stored cells were made under the budget names of an earlier version (1, one, every-<k> "
            "scans) and are left out; `avatarbench run` runs them again"] if n_old else []


def _revision_notes(stale: dict[str, int]) -> list[str]:
    return [f"{n} stored cells were scored under an earlier revision of {protocol} and are left out; "
            "`avatarbench run` runs them again" for protocol, n in stale.items()]


def ranked_methods(runs: pd.DataFrame) -> tuple[frozenset[str], list[str]]:
    """Which methods of ``runs`` may be marked best, and a note for each method the registry
    does not know or cannot load: such a method is ranked unless its runs record ``ranked``
    false."""
    from avatarbench.methods.registry import MethodNotFound, get_method

    ranked, notes = set(), []
    if runs.empty or "method" not in runs.columns:
        return frozenset(), notes
    for method, group in runs.groupby("method", sort=False):
        try:
            known = get_method(method).spec.ranked
        except MethodNotFound as exc:
            stored = group["ranked"].dropna().astype(bool) if "ranked" in group.columns else pd.Series(dtype=bool)
            known = bool(stored.all()) if len(stored) else True
            ranking = "rank them" if known else "do not rank them, as its runs recorded"
            notes.append(f"method {method!r} is not available here ({exc.args[0]}); tables keep its {len(group)} "
                         f"stored cells as they are and {ranking}")
        if known:
            ranked.add(method)
    return frozenset(ranked), notes


def _failed_note(runs: pd.DataFrame) -> list[str]:
    if runs.empty or "status" not in runs.columns:
        return []
    failed = runs[runs["status"] != "ok"].groupby("method", sort=False).size()
    if failed.empty:
        return []
    counts = ", ".join(f"{method}: {n}" for method, n in failed.items())
    return [f"{failed.sum()} stored cells failed ({counts}); `avatarbench run` runs them again and prints their errors"]


def _unlisted_note(runs: pd.DataFrame, shown: pd.DataFrame, other_config: pd.DataFrame,
                   suite: SuiteDefinition) -> list[str]:
    """A note on the cells this suite stored that its tables do not show because the suite as
    it is now lists neither their method nor their protocol (an edited file, a rescore under
    another protocol); cells of a listed method in another configuration (``other_config``)
    have their own note."""
    if runs.empty or "suite" not in runs.columns or "cell" not in runs.columns:
        return []
    hidden = runs[(runs["suite"] == suite.name) & ~runs["cell"].isin(shown["cell"])
                  & ~runs["cell"].isin(other_config["cell"])]
    if hidden.empty:
        return []
    return [f"{len(hidden)} stored cells of this suite are not shown: the suite as it is now does not list their "
            f"method or protocol ({', '.join(sorted(set(hidden['method'].astype(str))))})"]


def _shown_spec(spec: TableSpec, suite: SuiteDefinition, runs: pd.DataFrame) -> TableSpec:
    """The spec as a table shows it: the suite's order of its column values where the table
    gives none; a timing table's title names the devices and the CPU its numbers come from."""
    title = spec.title
    if spec.source == "timings" and "device" in runs.columns and len(runs):
        devices = sorted(set(runs["device"].dropna().astype(str)))
        cpu = runs["cpu"].dropna().iloc[0] if "cpu" in runs.columns and runs["cpu"].notna().any() else ""
        title = f"{spec.title} (device: {', '.join(devices)}{'; ' + cpu if cpu else ''})"
    return replace(spec, title=title, column_order=spec.column_order or tuple(suite.order(spec.columns)))


def perceptual_path(results_dir: str | Path, suite: str, source: str) -> Path:
    """Where a suite's perceptual-study scores from one answer source lie in a results store."""
    return Path(results_dir) / "perceptual" / f"{suite}-{source}.json"


def stored_perceptual(results_dir: str | Path, suite: str) -> tuple[dict | None, list[str]]:
    """The study scores a suite's ``perceptual: true`` tables show: human raters' where stored,
    else simulated raters' (the other source is never shown beside them), or None; and a
    note for a scores file that cannot be used (then none is shown, so a broken human file
    never lets simulated numbers stand in for it)."""
    import json

    for source in PERCEPTUAL_SOURCES:
        path = perceptual_path(results_dir, suite, source)
        if not path.is_file():
            continue
        try:
            scores = json.loads(path.read_text())
            if scores["source"] != source or scores["study"]["suite"] != suite:
                raise ValueError(f"it holds suite {scores['study']['suite']!r}, source {scores['source']!r}")
            perceptual_column(scores)  # everything the column shows is there
        except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError) as exc:
            return None, [f"perceptual scores {path} cannot be read ({type(exc).__name__}: {exc}) and are not shown; "
                          "`avatarbench study score` writes them again"]
        return scores, []
    return None, []


def fit_seconds_by_row(spec, runs: pd.DataFrame, timings: pd.DataFrame) -> dict[str, float]:
    """Row label -> the median over its cells of `Method.fit`'s wall seconds, for a table
    with ``fit_time``: the cells of ``runs`` (rows labelled by entry) that the table's
    ``where`` keeps on the fields runs carry (budget, seed, ...; a split selects no cells)."""
    if runs.empty or timings.empty or "stage" not in timings.columns:
        return {}
    cells = runs
    for key, value in spec.where.items():
        if key in cells.columns:
            cells = cells[cells[key].astype(str) == str(value)]
    fit = timings[(timings["stage"] == "fit") & timings["cell"].isin(cells["cell"])]
    seconds = fit.groupby("cell")["wall_s"].sum()
    label = cells.drop_duplicates("cell").set_index("cell")["method"]
    by_row = seconds.groupby(label.reindex(seconds.index)).median()
    return {str(k): float(v) for k, v in by_row.items()}


FIT_TIME_TOLERANCE = 0.2  # the compute policy's share either side of the learned rows' median fit time


def fit_time_note(fit_seconds: dict[str, float], rows, tolerance: float = FIT_TIME_TOLERANCE) -> str | None:
    """What a ``fit_time`` table's "fit s" column says about the compute policy
    (docs/metrics.md, "Compute policy"): whether ``rows`` (the learned methods at their
    presets' schedule) fit in the same wall time per cell, within ``tolerance`` either side of
    their median, naming each row outside it. None with fewer than two such rows timed."""
    timed = {r: fit_seconds[r] for r in sorted(rows) if r in fit_seconds}
    if len(timed) < 2:
        return None
    median = float(np.median(list(timed.values())))
    outside = {r: s for r, s in timed.items() if abs(s - median) > tolerance * median}
    head = (f"fit s: each row's median seconds of fitting per cell; the compute policy holds the learned rows "
            f"({', '.join(timed)}) to one fit time")
    if not outside:
        return (f"{head}: they span {min(timed.values()):.1f}-{max(timed.values()):.1f} s, within "
                f"{tolerance:.0%} of their median {median:.1f} s")
    named = ", ".join(f"{r} {s:.1f} s ({s / median:.2f}x)" for r, s in outside.items())
    return f"{head}, within {tolerance:.0%} of their median {median:.1f} s; outside it: {named}"


def fits_on_labels(entries, runs: pd.DataFrame) -> dict[str, str]:
    """Per suite entry label, what its method fits a subject on, as the "fits on" column
    shows it (`avatarbench.methods.base.FIT_INPUTS`): from the method's spec (the entry's
    ``fits_on``), or for a method that cannot be loaded here from its stored runs, else ``?``."""
    from avatarbench.methods.base import FIT_INPUTS

    out = {}
    for e in entries:
        key = e.fits_on
        if key is None:
            stored = runs.loc[runs["method"] == e.name, "fits_on"].dropna() if "fits_on" in runs.columns else ()
            key = stored.iloc[0] if len(stored) else None
        out[e.label] = FIT_INPUTS.get(key, "?")
    return out


def _fits_on_note(fits_on: dict[str, str] | None) -> str | None:
    """What a table's "fits on" column says, naming the rows that fit on privileged inputs."""
    from avatarbench.methods.base import FIT_INPUTS, PRIVILEGED_FIT_INPUTS

    if not fits_on:
        return None
    privileged = {FIT_INPUTS[k] for k in PRIVILEGED_FIT_INPUTS}
    rows = [label for label, text in fits_on.items() if text in privileged]
    if not rows:
        return None
    return (f"fits on: what each method fits a test subject on; {', '.join(rows)} fit on privileged inputs (the "
            "frames' registered clothed meshes, or the ground truth) that MetaAvatar, fitting on depth points, "
            "does not get")


def _as_entries(runs: pd.DataFrame, scores: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Runs and scores with ``method`` set to each cell's suite entry label (a table's rows,
    the gate's keys), the registered method name kept in ``method_name``."""
    label = dict(zip(runs["cell"], runs["entry"])) if "cell" in runs.columns else {}
    runs = runs.assign(method_name=runs["method"], method=runs["entry"]) if "method" in runs.columns else runs
    if not scores.empty and "method" in scores.columns:
        scores = scores.assign(method_name=scores["method"], method=scores["cell"].map(label))
    return runs, scores


def suite_report(results: StoredResults, suite: SuiteDefinition, *, suite_note: str | None = None) -> SuiteReport:
    """``suite``'s tables from ``results``; ``suite_note`` says the suite file changed since
    its runs (`stored_suite`'s note) and leads the notes. A table row is one suite entry (its
    label): the cells of its exact configuration only. The report's ``runs`` and ``scores``
    carry the entry label in ``method`` and the registered name in ``method_name``."""
    from avatarbench.benchmarks.suite import suite_entries

    entries = suite_entries(suite)
    listed = suite_runs(results.runs, suite, entries)
    runs, stale = current_revision_runs(listed)
    runs, n_old_budgets = current_budget_runs(runs)
    ranked, unknown = ranked_methods(runs)
    cells = runs["cell"] if "cell" in runs.columns else pd.Series(dtype=str)
    scores = results.scores[results.scores["cell"].isin(cells)] if not results.scores.empty else results.scores
    timings = results.timings[results.timings["cell"].isin(cells)] if not results.timings.empty else results.timings
    ranked = frozenset(e.label for e in entries if e.name in ranked)
    fits_on = fits_on_labels(entries, runs)
    runs, scores = _as_entries(runs, scores)
    perceptual, perceptual_notes = (stored_perceptual(results.root, suite.name)
                                    if any(spec.perceptual for spec in suite.tables) else (None, []))
    tables = []
    for spec in suite.tables:
        spec = _shown_spec(spec, suite, runs)
        rows = table_rows(spec, scores, runs, timings)
        tables.append(ReportTable(spec, rows, runs, aggregate(rows, spec), ranked, tuple(suite.order(spec.rows)),
                                  perceptual if spec.perceptual else None,
                                  fits_on if spec.rows == "method" else None,
                                  fit_seconds_by_row(spec, runs, timings) if spec.fit_time or spec.plot == "compute"
                                  else None,
                                  frozenset(e.label for e in entries if e.scheduled and e.compute == 1)))
    notes = ([f"{suite_note}; the tables follow the file as it is now"] if suite_note else [])
    notes += perceptual_notes
    other_config = _other_config_runs(results.runs, listed, suite)
    notes += (_unlisted_note(results.runs, listed, other_config, suite) + _other_config_note(other_config)
              + _revision_notes(stale) + _budget_note(n_old_budgets) + unknown + _failed_note(runs)
              + _entries_without_rows(runs, suite))
    return SuiteReport(suite, runs, scores, timings, tuple(tables), tuple(notes))


def store_reports(results: StoredResults, resolve_suite: SuiteResolver,
                  skipped: list[str] | None = None) -> list[SuiteReport]:
    """A report for every suite that stored runs, in the order they appear: each suite loaded
    by ``resolve_suite`` from the source its runs recorded (a shipped name or a file), or else
    by its name (the text stored with its runs). A suite that cannot be loaded either way
    (stored text an earlier version wrote) is left out, with a sentence in ``skipped``."""
    runs = results.runs
    if runs.empty or "suite" not in runs.columns:
        return []
    reports = []
    for name, group in runs.groupby("suite", sort=False):
        source = group["suite_source"].iloc[0] if "suite_source" in group.columns else name
        try:
            try:
                suite, note = resolve_suite(source, runs)
            except ValueError:  # a suite file moved or gone: the text stored under its name
                suite, note = resolve_suite(name, runs)
        except ValueError as exc:  # stored text this version cannot read: the other suites still show
            if skipped is not None:
                skipped.append(f"suite {name!r} is left out: {exc}")
            continue
        try:
            reports.append(suite_report(results, suite, suite_note=note))
        except ValueError as exc:  # entries the registry resolves to one configuration
            if skipped is not None:
                skipped.append(f"suite {name!r} is left out: {exc}")
    return reports


def store_notes(runs: pd.DataFrame) -> list[str]:
    """The notes on a store's ``runs``, whatever their suites: cells of earlier protocol
    revisions (tables leave them out) and methods the registry does not know."""
    runs, stale = current_revision_runs(runs)
    runs, n_old_budgets = current_budget_runs(runs)
    return _revision_notes(stale) + _budget_note(n_old_budgets) + ranked_methods(runs)[1]
