"""The CI regression gate: a run's table values against a stored baseline.

`gate_values` reads the numbers a suite's score tables show (one per table cell: the mean over
subjects, as `avatarbench.leaderboard.tables.aggregate` computes it, not rounded), keyed by the
table, the value of its row field and of its column field (``method`` and ``split``, or ``stage``,
``budget``, ... as the table has them) and the metric. `write_baseline` stores them in a JSON
file with the tolerances beside them; `compare` reads a baseline and a run and says per value
whether it got better, worse within its tolerance, regressed, stayed the same, is new or is
missing, and `GateResult.to_markdown` writes the summary for a pull-request comment.

A value regresses when it is worse than the baseline, in its metric's declared direction
(`avatarbench.metrics.declarations`), by more than ``max(abs, rel * |baseline|)`` of its
metric's tolerance; when a cell of its method failed in the run (a failed cell's scores are
penalties or partial), unless the baseline (written ``--allow-failed``) had at least as many
failed frames; when more of its frames failed than in the baseline; or when it was a number and
is NaN now. A value in the baseline but not in the run is missing, and fails the
gate unless missing values are allowed (a suite run with ``--methods`` on a subset, say).
Timing tables are not compared: wall seconds vary with the machine.

A baseline also records the run's **inputs** (`run_inputs`): the dataset's name, version and
content sha256 and the package versions it was made with, the package versions, Python, lock
file and torch thread count the cells ran with, and (not compared) the CPU and, per row of a
method from another distribution than avatarbench, that distribution's name, version and git
commit (``methods``: a changed one is a note, as the method is what the gate tests). Before
any value is compared, the gate checks the run's inputs against the baseline's; where they
differ it names each difference ("data made with mujoco 4.2.0, baseline's data with 4.1.0") and
fails with exit code 3, without a list of regressions: other data or libraries are no
regression of the method. ``allow_input_change``
compares the values anyway, with the differences as notes.

The baseline file (``format`` 2; format 1, without ``inputs``, is still read)::

    {"format": 2, "suite": "ci", "commit": "<git commit of the runs>", "created": "<UTC, ISO 8601>",
     "inputs": {"dataset": {"name": "synthetic-cape", "version": "...", "content_sha256": "...",
                            "made_with": {"mujoco": "4.1.0", ...}},
                "versions": {"torch": "2.15.0", ...}, "python": "3.11.7", "lock_sha256": "...", "torch_threads": 2,
                "cpu": "..."},
     "tolerances": {"default": {"abs": 0.001, "rel": 0.01}, "chamfer_cm": {"abs": 0.001, "rel": 0.01}, ...},
     "values": [{"table": "main", "method": "body-lbs", "split": "interpolation", "metric": "chamfer_cm",
                 "value": 2.7593..., "higher_is_better": false, "unit": "cm", "n": 1, "failed": 0.0}, ...]}

Numbers are stored as Python writes a float (its shortest repr, which reads back to the same
float), NaN as null. A metric without an entry in ``tolerances`` takes ``default``; an entry may
give only one of ``abs`` and ``rel``, the other comes from ``default``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Mapping

import pandas as pd

__all__ = ["GateError", "Tolerance", "GateRow", "GateResult", "Baseline", "DEFAULT_TOLERANCE", "BASELINE_FORMAT",
           "STATUSES", "EXIT_INPUTS_DIFFER", "gate_values", "run_inputs", "input_differences", "method_changes",
           "write_baseline",
           "read_baseline", "compare"]

BASELINE_FORMAT = 2
READABLE_FORMATS = (1, 2)  # format 1 has no inputs
EXIT_INPUTS_DIFFER = 3  # the run's data or environment are not the baseline's
# abs: the tables' last printed digit (0.001 cm, mm or IoU); rel: 1% of the baseline. Loose
# enough for float noise across machines and library versions, tight enough to catch a method
# that got worse.
DEFAULT_TOLERANCE = {"abs": 0.001, "rel": 0.01}
STATUSES = ("regressed", "missing", "worse-within-tolerance", "better", "unchanged", "new")
# the fields of a value that are not part of its key
_VALUE_FIELDS = ("value", "higher_is_better", "unit", "n", "failed")
# the run fields a failed cell is matched on against a value's key and its table's where
_CELL_FIELDS = ("method", "subject", "cloth_type", "budget", "seed")


class GateError(ValueError):
    """Input the gate cannot use (a missing or malformed baseline, a store without runs, an
    unknown suite); the message names the file and the problem. The CLI exits 2 on it."""


@dataclass(frozen=True)
class Tolerance:
    """How much worse than its baseline a value may get: ``max(abs, rel * |baseline|)``."""

    abs: float
    rel: float

    def allowed(self, baseline: float) -> float:
        """The largest change for the worse that still passes, for this ``baseline`` value."""
        return max(self.abs, self.rel * abs(baseline)) if math.isfinite(baseline) else self.abs


@dataclass(frozen=True)
class GateRow:
    """One compared value: its ``key`` ((field, value) pairs: table, the row and column fields
    and metric), ``baseline`` and ``now`` (None where absent, NaN where the table shows none),
    the ``allowed`` change for the worse, the metric's direction, a ``status`` of `STATUSES`
    and a ``note`` (why a value regressed when its number alone does not say)."""

    key: tuple[tuple[str, str], ...]
    baseline: float | None
    now: float | None
    allowed: float | None
    higher_is_better: bool
    status: str
    note: str = ""

    def field(self, name: str) -> str | None:
        """The value of one key field (``method``, ``metric``, ``split``, ...), or None."""
        return dict(self.key).get(name)

    @property
    def change(self) -> float | None:
        """``now - baseline`` (None unless both are numbers)."""
        if self.baseline is None or self.now is None:
            return None
        return self.now - self.baseline


@dataclass(frozen=True)
class GateResult:
    """The gate's verdict on a run: every compared value (``rows``, `GateRow`), the
    ``suite``, where the baseline and the run came from, and ``notes`` (the store's and the
    report's sentences: damaged or stale cells, a changed suite file). ``passed`` is false
    on a regression, and on a missing value unless ``allow_missing``."""

    suite: str
    baseline_path: Path
    results_dir: Path
    rows: tuple[GateRow, ...]
    baseline_commit: str | None = None
    run_commit: str | None = None
    allow_missing: bool = False
    notes: tuple[str, ...] = ()
    input_differences: tuple[str, ...] = ()  # the run's inputs against the baseline's
    allow_input_change: bool = False

    @property
    def inputs_differ(self) -> bool:
        """The run's inputs differ from the baseline's and that is not allowed: no value was
        compared, and the gate fails with `EXIT_INPUTS_DIFFER`."""
        return bool(self.input_differences) and not self.allow_input_change

    def with_status(self, status: str) -> list[GateRow]:
        """The rows of one status."""
        return [r for r in self.rows if r.status == status]

    @property
    def regressions(self) -> list[GateRow]:
        return self.with_status("regressed")

    @property
    def missing(self) -> list[GateRow]:
        return self.with_status("missing")

    @property
    def passed(self) -> bool:
        return not self.inputs_differ and not self.regressions and (self.allow_missing or not self.missing)

    @property
    def exit_code(self) -> int:
        """0 when the gate passed, 1 on a regression or missing value, `EXIT_INPUTS_DIFFER` (3)
        when the run's inputs are not the baseline's (the CLI's 2 is for a `GateError`)."""
        if self.inputs_differ:
            return EXIT_INPUTS_DIFFER
        return 0 if self.passed else 1

    def counts(self) -> dict[str, int]:
        """How many values have each status, every status named."""
        return {s: len(self.with_status(s)) for s in STATUSES}

    def to_frame(self) -> pd.DataFrame:
        """The rows as a table: key fields, baseline, now, change, allowed, status, note."""
        return pd.DataFrame([{**dict(r.key), "baseline": r.baseline, "now": r.now, "change": r.change,
                              "allowed": r.allowed, "higher_is_better": r.higher_is_better, "status": r.status,
                              "note": r.note} for r in self.rows])

    def headline(self) -> str:
        """One line: passed, or how many regressions (and missing values) failed the gate."""
        n_reg, n_miss = len(self.regressions), len(self.missing)
        if self.inputs_differ:
            n = len(self.input_differences)
            return (f"avatarbench gate: failed, the run's inputs differ from the baseline's in {n} "
                    f"thing{'s' if n != 1 else ''}; no value was compared")
        if self.passed:
            extra = f" ({n_miss} missing, allowed)" if n_miss else ""
            return f"avatarbench gate: passed{extra}"
        parts = [f"{n_reg} regression{'s' if n_reg != 1 else ''}"] if n_reg else []
        if n_miss and not self.allow_missing:
            parts.append(f"{n_miss} missing value{'s' if n_miss != 1 else ''}")
        return f"avatarbench gate: failed, {' and '.join(parts)}"

    def to_markdown(self) -> str:
        """A summary for a pull-request comment or a job summary: the headline, what was
        compared, a table of the regressions (method, metric, split or stage, baseline, now,
        change, allowed), then the missing values, improvements, new values and those worse
        within their tolerance."""
        counts = self.counts()
        mark = "✅" if self.passed else "❌"
        lines = [f"## {mark} {self.headline()}", ""]
        if self.inputs_differ:
            lines += [f"The run in `{self.results_dir}` was not made on the inputs of the baseline "
                      f"`{self.baseline_path}`:", "", *[f"- {d}" for d in self.input_differences], "",
                      "Run the suite under the lock file (`pip install -c requirements.lock ...`) on the "
                      "suite's data, or refresh the baseline on the new inputs (docs/reproducibility.md); "
                      "`--allow-input-change` compares the values anyway.", ""]
            if self.notes:
                lines += ["### Notes", "", *[f"- {n}" for n in self.notes], ""]
            return "\n".join(lines)
        commits = f" (commit {_short(self.baseline_commit)})" if self.baseline_commit else ""
        now = f" (commit {_short(self.run_commit)})" if self.run_commit else ""
        lines.append(f"Suite `{self.suite}`: the run in `{self.results_dir}`{now} against the baseline "
                     f"`{self.baseline_path}`{commits}; {len(self.rows)} values: "
                     + ", ".join(f"{n} {s}" for s, n in counts.items() if n) + ".")
        lines.append("")
        sections = [
            ("regressed", "Regressions", "worse than the baseline by more than the allowed tolerance, "
             "max(abs, rel × |baseline|), or from a failed cell"),
            ("missing", "Missing", "in the baseline, not in this run: "
             + ("allowed by this gate" if self.allow_missing else "these fail the gate")),
            ("better", "Improvements", "better than the baseline; refresh the baseline to keep them "
             "(docs/gate.md)"),
            ("new", "New", "in this run, not in the baseline; not gated until the baseline is refreshed"),
            ("worse-within-tolerance", "Worse within tolerance", "worse than the baseline, by no more than "
             "the allowed tolerance"),
        ]
        for status, title, says in sections:
            rows = self.with_status(status)
            if not rows:
                continue
            table = _markdown_rows(rows)
            if status == "worse-within-tolerance":  # rarely worth reading in a comment: folded
                lines += [f"<details><summary>{title} ({len(rows)}): {says}</summary>", "", *table, "",
                          "</details>", ""]
            else:
                lines += [f"### {title} ({len(rows)})", "", f"{says[0].upper()}{says[1:]}.", "", *table, ""]
        if self.notes:
            lines += ["### Notes", "", *[f"- {n}" for n in self.notes], ""]
        return "\n".join(lines)


def _short(commit: str | None) -> str:
    return commit[:12] if commit else "unknown"


def _number(value: float | None, digits: int = 5) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and math.isnan(value):
        return "NaN"
    return f"{value:.{digits}g}"


def _change_text(row: GateRow) -> str:
    change = row.change
    if change is None or math.isnan(change):
        return "-"
    if change == 0:
        return "0"
    rel = f" ({100 * change / abs(row.baseline):+.2g}%)" if row.baseline else ""
    return f"{change:+.3g}{rel}"


def _markdown_rows(rows: list[GateRow]) -> list[str]:
    """A Markdown table of ``rows``: table, method, metric with its arrow, the other key
    fields (split, stage, budget, ...) in one column, the numbers and a note."""
    others = list(dict.fromkeys(name for r in rows for name, _ in r.key if name not in ("table", "method", "metric")))
    notes = any(r.note for r in rows)  # a note column only where a row has one
    header = ("| table | method | metric | " + " / ".join(others or ["where"])
              + " | baseline | now | change | allowed |" + (" note |" if notes else ""))
    out = [header, "|---" * (8 + notes) + "|"]
    for r in rows:
        arrow = "↑" if r.higher_is_better else "↓"
        where = ", ".join(str(r.field(name)) for name in others if r.field(name) is not None)
        allowed = f"±{_number(r.allowed, 3)}" if r.allowed is not None else "-"
        out.append(f"| {r.field('table')} | {r.field('method')} | {r.field('metric')} {arrow} | {where} | "
                   f"{_number(r.baseline)} | {_number(r.now)} | {_change_text(r)} | {allowed} |"
                   + (f" {r.note} |" if notes else ""))
    return out


# ---- the run's values ----------------------------------------------------------------------

def _suite_reports(results_dir: str | Path, suite: str | None, *, prefer: str | None = None):
    """The stored results and the report of the one suite the gate compares: ``suite`` (a
    shipped name or a file), else the stored suite named ``prefer`` (a baseline's), else the
    only suite the store holds. A stored suite loads from the source its runs recorded."""
    from avatarbench.benchmarks.suite import SuiteError, stored_suite
    from avatarbench.leaderboard.report import read_results, store_reports, suite_report

    root = Path(results_dir)
    if not root.is_dir():
        raise GateError(f"{root}: no such results directory")
    results = read_results(root)
    if results.runs.empty or "suite" not in results.runs.columns:
        raise GateError(f"{root}: no stored runs (run a suite into it first: avatarbench run SUITE --results {root})")
    names = list(dict.fromkeys(results.runs["suite"].astype(str)))
    if suite is None:
        wanted = prefer if prefer in names else names[0]
        if prefer not in names and len(names) > 1:
            raise GateError(f"{root}: holds runs of several suites ({', '.join(names)}); name the one to gate")
        skipped: list[str] = []
        reports = [r for r in store_reports(results, stored_suite, skipped) if r.suite.name == wanted]
        if not reports:
            raise GateError(f"{root}: suite {wanted!r} cannot be loaded: {'; '.join(skipped) or 'no report'}")
        return results, reports[0]
    try:
        definition, note = stored_suite(suite, results.runs)
    except (SuiteError, ValueError) as exc:
        raise GateError(f"suite {suite!r}: {exc}") from exc
    if definition.name not in names:
        raise GateError(f"{root}: no stored runs of suite {definition.name!r} (it holds {', '.join(names)})")
    try:
        return results, suite_report(results, definition, suite_note=note)
    except SuiteError as exc:
        raise GateError(str(exc)) from exc


def _records(report) -> list[dict]:
    """One record per score-table cell of ``report``: key fields, then the value fields."""
    out = []
    for table in report.tables:
        spec = table.spec
        if spec.source != "scores":  # wall seconds: no thing to gate on
            continue
        for r in table.aggregated.itertuples(index=False):
            out.append({"table": spec.name, spec.rows: str(r.row), spec.columns: str(r.column), "metric": r.metric,
                        "value": float(r.mean), "higher_is_better": bool(r.higher_is_better), "unit": r.unit,
                        "n": int(r.n), "failed": float(r.failed)})
    return out


def _key(record: Mapping) -> tuple[tuple[str, str], ...]:
    """A value's key: table, then its other key fields in a fixed order, metric last."""
    names = [k for k in record if k not in _VALUE_FIELDS and k not in ("table", "metric", "suite")]
    ordered = (["method"] if "method" in names else []) + sorted(n for n in names if n != "method")
    return (("table", str(record["table"])), *((n, str(record[n])) for n in ordered),
            ("metric", str(record["metric"])))


def gate_values(results_dir: str | Path, *, suite: str | None = None) -> pd.DataFrame:
    """The values the gate compares, from the store under ``results_dir``: one row per cell
    of the suite's score tables (``suite``: a shipped name or a YAML file; by default the only
    suite the store holds), with columns ``suite``, ``table``, the table's row and column
    fields (``method``, ``split``, ``stage``, ``budget``, ...; empty where a table has no such
    field), ``metric``, ``value`` (the mean over subjects the table shows, unrounded),
    ``higher_is_better``, ``unit``, ``n`` (subjects) and ``failed`` (share of failed frames).
    A `GateError` names a missing directory, a store without runs or an unknown suite."""
    _, report = _suite_reports(results_dir, suite)
    records = [{"suite": report.suite.name, **r} for r in _records(report)]
    frame = pd.DataFrame(records)
    keys = [c for c in frame.columns if c not in ("suite", "table", "metric", *_VALUE_FIELDS)]
    return frame[["suite", "table", *keys, "metric", *_VALUE_FIELDS]] if len(frame) else frame


# ---- the run's inputs ----------------------------------------------------------------------

def _json_field(value):
    """A runs cell as plain JSON: JSON text parsed, a NumPy scalar as a Python number, NaN as None."""
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, str) and value[:1] in "{[":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else value


def run_inputs(runs: pd.DataFrame) -> dict:
    """What a suite's stored runs were made on: ``dataset`` (name, version, content_sha256,
    made_with: the data's package versions), ``versions`` (the packages the cells ran with),
    ``python``, ``lock_sha256``, ``torch_threads`` and ``cpu``. A field on which the cells
    disagree holds the list of their values (`input_differences` names it). Rows stored before a field was recorded
    leave it None."""
    def field(name: str):
        if name not in runs.columns:
            return None
        values = []
        for v in runs[name]:
            v = _json_field(v)
            if v is not None and v not in values:
                values.append(v)
        return None if not values else values[0] if len(values) == 1 else values

    made_with = field("dataset_made_with")
    methods = _third_party_methods(runs)
    return {
        "dataset": {"name": field("dataset"), "version": field("dataset_version"),
                    "content_sha256": field("dataset_content_sha256"),
                    "made_with": made_with.get("packages") if isinstance(made_with, dict) else made_with},
        "versions": field("versions"), "python": field("python"), "lock_sha256": field("lock_sha256"),
        "torch_threads": field("torch_threads"), "cpu": field("cpu"),
        **({"methods": methods} if methods else {}),
    }


def _third_party_methods(runs: pd.DataFrame) -> dict[str, dict]:
    """Per row label of a method from another distribution than avatarbench: its
    ``distribution``, ``version`` and ``commit`` (`avatarbench.methods.provenance`; a list
    where the cells differ). avatarbench's own methods are covered by the baseline's commit."""
    names = {"distribution": "method_distribution", "version": "method_distribution_version",
             "commit": "method_commit"}
    if runs.empty or "method_distribution" not in runs.columns:
        return {}
    out = {}
    for label, group in runs.groupby("method", sort=False):
        dist = group["method_distribution"].dropna()
        if dist.empty or set(dist) == {"avatarbench"}:
            continue
        entry = {}
        for key, column in names.items():
            values = list(dict.fromkeys(_json_field(v) for v in group[column])) if column in group.columns else []
            values = [v for v in values if v is not None]
            entry[key] = None if not values else values[0] if len(values) == 1 else values
        out[str(label)] = entry
    return out


def method_changes(now: Mapping, baseline: Mapping) -> list[str]:
    """One sentence per third-party method whose distribution, version or commit differs from
    the baseline's (`run_inputs`' ``methods``): notes, since the method is what the gate tests."""
    out = []
    before = baseline.get("methods") or {}
    for label, entry in (now.get("methods") or {}).items():
        then = before.get(label)
        if not isinstance(then, Mapping):
            continue
        moved = [f"{key} {then.get(key)} -> {entry.get(key)}" for key in ("distribution", "version", "commit")
                 if then.get(key) is not None and entry.get(key) is not None and then.get(key) != entry.get(key)]
        if moved:
            out.append(f"method {label}: {', '.join(moved)} since the baseline")
    return out


def input_differences(now: Mapping, baseline: Mapping) -> list[str]:
    """One sentence per way the run's inputs (`run_inputs`) differ from a baseline's: the
    dataset, its content, the packages it was made with, the packages, Python, lock and torch
    thread count the cells ran with; a field that one side lacks is not compared, and the CPU
    never is (the shipped data and the measured tolerances cover another CPU)."""
    from avatarbench.environment import version_differences

    out: list[str] = []
    mixed = [name for name, v in [*now.get("dataset", {}).items(), *now.items()]
             if isinstance(v, list) and name != "cpu"]  # cells of one run may run on several machines
    out += [f"the run's cells differ among themselves in {name}" for name in dict.fromkeys(mixed)]
    data_now, data_base = now.get("dataset") or {}, baseline.get("dataset") or {}
    for name, what in (("name", "dataset"), ("version", "data version"), ("content_sha256", "data content sha256")):
        a, b = data_now.get(name), data_base.get(name)
        if a is not None and b is not None and a != b and not isinstance(a, list):
            out.append(f"{what} {a}, baseline {b}")
    made_now, made_base = data_now.get("made_with"), data_base.get("made_with")
    if isinstance(made_now, dict) and isinstance(made_base, dict):
        out += version_differences(made_now, made_base, what_now="data made", what_then="baseline's data")
    if isinstance(now.get("versions"), dict) and isinstance(baseline.get("versions"), dict):
        out += version_differences(now["versions"], baseline["versions"], what_now="run", what_then="baseline")
    for name, what in (("python", "Python"), ("lock_sha256", "lock file sha256"),
                       ("torch_threads", "torch threads")):
        a, b = now.get(name), baseline.get(name)
        if a is not None and b is not None and a != b and not isinstance(a, list):
            out.append(f"run with {what} {a}, baseline with {b}")
    return out


# ---- the baseline file ---------------------------------------------------------------------

def _run_commit(runs: pd.DataFrame) -> str | None:
    """The git commit the suite's runs were made at (the latest run's, where they differ)."""
    if runs.empty or "git_commit" not in runs.columns or not runs["git_commit"].notna().any():
        return None
    runs = runs[runs["git_commit"].notna()]
    if "started" in runs.columns:
        runs = runs.sort_values("started")
    return str(runs["git_commit"].iloc[-1])


def _tolerance_entry(name: str, entry, source: str) -> dict:
    if not isinstance(entry, Mapping) or not entry or set(entry) - {"abs", "rel"}:
        raise GateError(f"{source}: tolerance {name!r} must be a mapping with 'abs' and/or 'rel', got {entry!r}")
    for k, v in entry.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise GateError(f"{source}: tolerance {name!r}: {k} must be a number >= 0, got {v!r}")
    return {k: float(v) for k, v in entry.items()}


def _check_tolerances(tolerances: Mapping | None, source: str) -> dict[str, dict]:
    """Tolerances as stored: ``default`` filled in from `DEFAULT_TOLERANCE`; each entry
    checked (``abs`` and ``rel`` numbers >= 0; a metric's key declared or present)."""
    tolerances = dict(tolerances or {})
    if not isinstance(tolerances, dict):
        raise GateError(f"{source}: tolerances must be a mapping of metric -> {{abs, rel}}")
    out = {"default": {**DEFAULT_TOLERANCE, **_tolerance_entry("default", tolerances.pop("default", DEFAULT_TOLERANCE),
                                                               source)}}
    for name, entry in tolerances.items():
        out[str(name)] = _tolerance_entry(str(name), entry, source)
    return out


def _tolerance(tolerances: Mapping[str, Mapping], metric: str) -> Tolerance:
    merged = {**tolerances["default"], **tolerances.get(metric, {})}
    return Tolerance(abs=float(merged["abs"]), rel=float(merged["rel"]))


def _json_number(value: float) -> float | None:
    return None if isinstance(value, float) and math.isnan(value) else value


def write_baseline(results_dir: str | Path, path: str | Path, *, suite: str | None = None,
                   tolerances: Mapping[str, Mapping[str, float]] | None = None, allow_failed: bool = False) -> Path:
    """Write the baseline of the run under ``results_dir`` to ``path`` (JSON, atomically) and
    return the path: the suite's `gate_values`, numbers as they are, and the tolerances
    beside them: ``default`` (`DEFAULT_TOLERANCE`, or the one ``tolerances`` gives) and an
    entry per metric of the run (``tolerances``' entry for it, else the default's numbers),
    so each can be edited in the file. A `GateError` names a bad input, and refuses a run
    with failed values (a failed cell, or a value with failed frames: penalties, not the
    method's numbers) unless ``allow_failed``."""
    from avatarbench.geometry import atomic_write_bytes

    _, report = _suite_reports(results_dir, suite)
    failed = _failed_cells(report)
    records = _records(report)
    with_failed_frames = [r for r in records if r["failed"] > 0]
    if (len(failed) or with_failed_frames) and not allow_failed:
        problems = []
        if len(failed):
            names = ", ".join(sorted(set(failed["method"].astype(str)))) if "method" in failed.columns else "?"
            problems.append(f"{len(failed)} cells failed ({names})")
        if with_failed_frames:
            names = ", ".join(dict.fromkeys(str(r.get("method", r["table"])) for r in with_failed_frames))
            problems.append(f"{len(with_failed_frames)} values have failed frames ({names})")
        raise GateError(f"{results_dir}: suite {report.suite.name!r}: {' and '.join(problems)}; their numbers are "
                        "the protocol's penalties, so a baseline is written from a run without failures "
                        "(`avatarbench run` runs failed cells again; `avatarbench check` lists them), or with "
                        "--allow-failed to store them as they are")
    if not records:
        raise GateError(f"{results_dir}: suite {report.suite.name!r} has no score-table values to store "
                        "(no finished cells, or no score tables)")
    given = _check_tolerances(tolerances, "tolerances")
    stored = {"default": given["default"]}
    for metric in dict.fromkeys(r["metric"] for r in records):
        stored[metric] = {**given["default"], **given.get(metric, {})}
    for name, entry in given.items():  # tolerances for metrics this run lacks are kept too
        stored.setdefault(name, {**given["default"], **entry})
    inputs = run_inputs(report.runs)
    mixed = [d for d in input_differences(inputs, {}) if d.startswith("the run's cells")]
    if mixed:  # a baseline names one set of inputs
        raise GateError(f"{results_dir}: {'; '.join(mixed)}; a baseline is written from cells made on one "
                        "dataset and environment (run the suite again into a fresh results directory)")
    head = {"format": BASELINE_FORMAT, "suite": report.suite.name, "commit": _run_commit(report.runs),
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"), "inputs": inputs}
    path = Path(path)
    atomic_write_bytes(path, _baseline_text(head, stored, [{**r, "value": _json_number(r["value"])}
                                                           for r in records]).encode())
    return path


def _baseline_text(head: dict, tolerances: dict, values: list[dict]) -> str:
    """The baseline's JSON with one line per tolerance and per value, so that a refreshed
    baseline's diff in a pull request shows exactly the values that moved."""
    def dump(obj) -> str:  # allow_nan=False: a NaN that slipped through fails here, not in a reader
        return json.dumps(obj, allow_nan=False, ensure_ascii=False)

    lines = ["{"] + [f" {dump(k)}: {dump(v)}," for k, v in head.items()]
    lines += [' "tolerances": {', ",\n".join(f"  {dump(k)}: {dump(v)}" for k, v in tolerances.items()), " },"]
    lines += [' "values": [', ",\n".join(f"  {dump(v)}" for v in values), " ]", "}"]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Baseline:
    """A baseline file as read: its suite, commit, tolerances and values (keyed)."""

    path: Path
    suite: str | None
    commit: str | None
    tolerances: dict[str, dict]
    values: dict[tuple, dict] = field(default_factory=dict)
    inputs: dict | None = None  # None: a format-1 file, which records none


def read_baseline(path: str | Path) -> Baseline:
    """Read and check a baseline file; a `GateError` names the file and what is wrong with
    it (missing, not JSON, another format, a value without its key fields or number)."""
    path = Path(path)
    if not path.is_file():
        raise GateError(f"{path}: no such baseline file (write one with `avatarbench gate RESULTS "
                        f"--write-baseline {path}`)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GateError(f"{path}: not a readable JSON file ({exc})") from exc
    if not isinstance(doc, dict) or "format" not in doc:
        raise GateError(f"{path}: not an avatarbench baseline (no 'format' key)")
    if doc["format"] not in READABLE_FORMATS:
        raise GateError(f"{path}: baseline format {doc['format']!r}, this avatarbench reads formats "
                        f"{', '.join(map(str, READABLE_FORMATS))}")
    inputs = doc.get("inputs")
    if doc["format"] >= 2 and not isinstance(inputs, dict):
        raise GateError(f"{path}: a format-{doc['format']} baseline needs an 'inputs' mapping")
    if not isinstance(doc.get("values"), list):
        raise GateError(f"{path}: 'values' must be a list of values")
    tolerances = _check_tolerances(doc.get("tolerances"), str(path))
    values: dict[tuple, dict] = {}
    for i, v in enumerate(doc["values"]):
        if not isinstance(v, dict) or any(k not in v for k in ("table", "metric", "value")):
            raise GateError(f"{path}: value {i + 1} needs 'table', 'metric' and 'value', got {v!r}")
        number = v["value"]
        if number is None:
            number = math.nan
        elif isinstance(number, bool) or not isinstance(number, (int, float)):
            raise GateError(f"{path}: value {i + 1} ({v.get('method')}, {v['metric']}): 'value' must be a number "
                            f"or null, got {number!r}")
        key = _key(v)
        if key in values:
            raise GateError(f"{path}: value {i + 1} repeats the key {dict(key)}")
        values[key] = {**v, "value": float(number)}
    return Baseline(path, doc.get("suite"), doc.get("commit"), tolerances, values,
                    inputs if isinstance(inputs, dict) else None)


# ---- comparing -----------------------------------------------------------------------------

def _direction(metric: str, stored: bool | None, notes: list[str]) -> bool:
    """A metric's direction from its declaration; the stored one for an undeclared metric."""
    from avatarbench.metrics.declarations import UnknownMetric, metric_info

    try:
        return metric_info(metric).higher_is_better
    except UnknownMetric:
        note = f"metric {metric!r} is not declared here; its direction is taken from the baseline file"
        if note not in notes:
            notes.append(note)
        return bool(stored)


def _failed_cells(report) -> pd.DataFrame:
    runs = report.runs
    if runs.empty or "status" not in runs.columns:
        return runs.iloc[0:0]
    return runs[runs["status"] != "ok"]


def _failed_cell_note(failed: pd.DataFrame, key: Mapping[str, str], where: Mapping[str, str]) -> str:
    """A note naming the run's failed cells behind a value (its method, and the table's
    ``where`` and the value's key fields where a run records them), or ''."""
    if failed.empty or ("method" not in key and "method" not in where):
        return ""
    hit = pd.Series(True, index=failed.index)
    for name in _CELL_FIELDS:
        wanted = key.get(name, where.get(name))
        if wanted is not None and name in failed.columns:
            hit &= failed[name].astype(str) == str(wanted)
    n = int(hit.sum())
    if not n:
        return ""
    cells = ", ".join(f"{r.subject}/{r.cloth_type}/{r.budget}" for r in failed[hit].head(3).itertuples())
    return f"{n} failed cell{'s' if n != 1 else ''} ({cells}{', ...' if n > 3 else ''})"


def _status(base: float, now: float, allowed: float, higher: bool) -> str:
    if base == now or (math.isnan(base) and math.isnan(now)):
        return "unchanged"
    if math.isnan(now):
        return "regressed"
    if math.isnan(base):
        return "better"
    worse_by = (base - now) if higher else (now - base)
    if worse_by <= 0:
        return "better"
    return "worse-within-tolerance" if worse_by <= allowed else "regressed"


def compare(results_dir: str | Path, baseline_path: str | Path, *, suite: str | None = None,
            allow_missing: bool = False, allow_input_change: bool = False) -> GateResult:
    """Compare the run under ``results_dir`` with the baseline file ``baseline_path``: the
    suite is ``suite``, else the baseline's, else the store's only one. Returns a
    `GateResult` (``passed``, ``to_markdown``); raises `GateError` on bad input. See the
    module's docstring for what regresses; ``allow_missing`` lets values missing from the run
    pass (they are still listed). First the run's inputs are checked against the baseline's:
    where they differ, no value is compared and the result fails with `EXIT_INPUTS_DIFFER`,
    unless ``allow_input_change`` (then the differences are notes)."""
    baseline = read_baseline(baseline_path)
    results, report = _suite_reports(results_dir, suite, prefer=baseline.suite)
    notes: list[str] = [*results.warnings, *report.notes]
    if baseline.suite and report.suite.name != baseline.suite:
        notes.append(f"the baseline is of suite {baseline.suite!r}, the run of {report.suite.name!r}")
    differences: tuple[str, ...] = ()
    if baseline.inputs is None:
        notes.append("the baseline records no inputs (data hash, package versions), so they were not checked; "
                     "refresh it with --write-baseline")
    else:
        inputs = run_inputs(report.runs)
        differences = tuple(input_differences(inputs, baseline.inputs))
        notes += method_changes(inputs, baseline.inputs)
    common = dict(suite=report.suite.name, baseline_path=Path(baseline_path), results_dir=Path(results_dir),
                  baseline_commit=baseline.commit, run_commit=_run_commit(report.runs), allow_missing=allow_missing,
                  input_differences=differences, allow_input_change=allow_input_change)
    if differences and not allow_input_change:
        return GateResult(rows=(), notes=tuple(notes), **common)
    if differences:
        notes += [f"input changed (allowed): {d}" for d in differences]
    wheres = {spec.name: dict(spec.where) for spec in report.suite.tables}
    failed = _failed_cells(report)
    run = {_key(r): r for r in _records(report)}
    rows: list[GateRow] = []
    for key, base in baseline.values.items():
        fields = dict(key)
        metric = fields["metric"]
        higher = _direction(metric, base.get("higher_is_better"), notes)
        b = base["value"]
        allowed = _tolerance(baseline.tolerances, metric).allowed(b)
        now = run.get(key)
        cell_note = _failed_cell_note(failed, fields, wheres.get(fields["table"], {}))
        if now is None:
            status = "regressed" if cell_note else "missing"
            rows.append(GateRow(key, b, None, allowed, higher, status, cell_note))
            continue
        n = now["value"]
        status, note = _status(b, n, allowed, higher), ""
        base_failed = float(base.get("failed") or 0.0)
        if cell_note and not 0 < now["failed"] <= base_failed:  # a baseline written --allow-failed knew of it
            status, note = "regressed", cell_note
        elif cell_note:
            note = f"{cell_note}, as in the baseline"
        elif now["failed"] > base_failed:
            status, note = "regressed", f"failed frames {base_failed:.0%} -> {now['failed']:.0%}"
        elif status == "regressed" and math.isnan(n):
            note = "no number now"
        if "n" in base and base["n"] is not None and int(base["n"]) != now["n"]:
            note = "; ".join(filter(None, [note, f"subjects {int(base['n'])} -> {now['n']}"]))
        rows.append(GateRow(key, b, n, allowed, higher, status, note))
    for key, now in run.items():
        if key not in baseline.values:
            rows.append(GateRow(key, None, now["value"], None, now["higher_is_better"], "new"))
    order = {s: i for i, s in enumerate(STATUSES)}
    rows.sort(key=lambda r: order[r.status])  # stable: each status keeps the tables' order
    return GateResult(rows=tuple(rows), notes=tuple(notes), **common)

