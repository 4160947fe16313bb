"""What a table shows: `TableSpec`, one entry of a suite's ``tables:``, checked when made.

Suites (`avatarbench.benchmarks.suite`) read their ``tables:`` entries with
`TableSpec.from_mapping`; the reporting code (`avatarbench.leaderboard.report`) renders them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from avatarbench.metrics.declarations import UnknownMetric, metric_info

__all__ = ["TableSpec", "TableSpecError", "TABLE_FIELDS", "TABLE_KEYS", "TABLE_SOURCES", "PLOTS"]

# what a table's rows, columns and where may name: the fields of score rows (and of timing rows)
TABLE_FIELDS = ("method", "subject", "cloth_type", "budget", "seed", "split", "stage", "iteration", "view", "action",
                "frame", "device", "subject_cloth")
TABLE_KEYS = ("name", "title", "rows", "columns", "metrics", "where", "source", "plot", "average", "reported",
              "column_order", "perceptual", "paired", "fit_time")
TABLE_SOURCES = ("scores", "timings")
PLOTS = ("budget", "convergence", "bars", "compute")


class TableSpecError(ValueError):
    """A table entry that cannot be used; the message names the table and the problem."""


@dataclass(frozen=True)
class TableSpec:
    """A table: ``rows`` and ``columns`` are score fields (method, split, budget, ...);
    one block of columns per metric, each a declared metric
    (`avatarbench.metrics.declarations`); ``where`` filters rows first.

    ``source: timings`` tabulates a harness stage's wall time instead of scores (metric
    ``<stage>_s``, e.g. ``fit_s``; the column ``subject_cloth`` is "subject-cloth type"), as
    MetaAvatar's per-subject fine-tuning-time table. ``plot: budget`` also draws each metric
    against the number of fitting frames, one line per method; ``plot: convergence`` each
    metric against the descent iteration and the seconds (LVD's convergence figure); ``plot:
    bars`` each metric as bars per row; ``plot: compute`` (rows ``method`` on scores) each
    metric per column against each row's median fitting seconds per cell, one line per method
    through its entries (a method listed at several compute factors), the quality-against-
    compute view (`avatarbench table --plots`). ``average: true`` adds
    a column ``avg``: per subject the mean over the other columns (LVD Table 1's average over
    viewing angles). ``reported``
    names a table of `avatarbench.leaderboard.reported` printed beside this one (the paper's
    own numbers on its own data, labelled as such). ``column_order`` lists column values to
    show first, in that order (e.g. the registration stages); others follow as they appear.
    ``perceptual: true`` (rows ``method`` only) adds a column ``ps``: each method's perceptual
    score against the study's reference with its 95% interval, from the study scores stored
    in the results store (``perceptual/<suite>-<source>.json``, `avatarbench study score`;
    human raters' where stored, else simulated raters', never both), its header naming the
    source and the numbers of clips and raters; without stored scores the table is as without.
    ``paired: METHOD`` (rows ``method`` on scores; METHOD is a suite entry's row label) shows
    every other method's per-subject difference from METHOD instead of its value: on each
    subject (and column) the method's value minus METHOD's, then the mean over the subjects
    both have, with the 95% bootstrap interval of those differences and the number of subjects
    on which the method is the better one (``k/n``); METHOD's own row is left out. Subjects differ more from one another than
    two methods do on one subject, so a paired difference can be clear where the two
    methods' own intervals overlap. ``fit_time: true`` (rows ``method`` on scores) adds a
    column ``fit s``: the median over the row's cells (those ``where`` keeps) of the seconds
    `Method.fit` took, so each score is read beside the compute that bought it.

    Making one checks it: a `TableSpecError` names an undeclared metric, an unknown field,
    source, plot or reported table.
    """

    name: str
    title: str
    rows: str
    columns: str
    metrics: tuple[str, ...]
    where: dict = field(default_factory=dict)
    source: str = "scores"
    plot: str | None = None
    average: bool = False
    reported: str | None = None
    column_order: tuple[str, ...] = ()
    perceptual: bool = False
    paired: str | None = None
    fit_time: bool = False

    def __post_init__(self) -> None:
        for key in self.metrics:
            try:
                metric_info(key)
            except UnknownMetric as exc:
                raise TableSpecError(f"table {self.name!r}: {exc}") from None
        for role, names in (("rows", [self.rows]), ("columns", [self.columns]), ("where", list(self.where))):
            bad = [n for n in names if n not in TABLE_FIELDS]
            if bad:
                raise TableSpecError(f"table {self.name!r}: {role} names unknown field(s) {bad}; "
                                     f"fields: {', '.join(TABLE_FIELDS)}")
        self._check_where_values()
        if self.source not in TABLE_SOURCES or self.plot not in (None, *PLOTS):
            raise TableSpecError(f"table {self.name!r}: source is 'scores' or 'timings', "
                                 f"plot is one of {', '.join(PLOTS)} or absent")
        if self.reported is not None:
            from avatarbench.leaderboard.reported import reported_tables

            if self.reported not in reported_tables():
                raise TableSpecError(f"table {self.name!r}: unknown reported table {self.reported!r}; "
                                     f"known: {', '.join(reported_tables())}")
        if self.perceptual and (self.rows != "method" or self.source != "scores"):
            raise TableSpecError(f"table {self.name!r}: perceptual: true needs rows: method on scores (the perceptual "
                                 "score is a method's)")
        if self.plot == "compute" and (self.rows != "method" or self.source != "scores"):
            raise TableSpecError(f"table {self.name!r}: plot: compute needs rows: method on scores (a method's "
                                 "score against its fitting seconds)")
        if self.fit_time and (self.rows != "method" or self.source != "scores"):
            raise TableSpecError(f"table {self.name!r}: fit_time: true needs rows: method on scores (the fit time "
                                 "is a method's, per cell)")
        if self.paired is not None and (self.rows != "method" or self.source != "scores" or self.average
                                        or self.perceptual):
            raise TableSpecError(f"table {self.name!r}: paired: {self.paired} needs rows: method on scores, without "
                                 "average or perceptual (it shows differences between methods)")

    def _check_where_values(self) -> None:
        """A ``where`` on budget or split names a value score rows can hold (the names of
        earlier versions get the new one)."""
        from avatarbench.datasets.dataset import BUDGETS, RENAMED_BUDGETS, SPLITS

        budget, split = self.where.get("budget"), self.where.get("split")
        budgets = (*BUDGETS, "none")  # none: the cells of tasks that fit no per-subject frames
        if budget is not None and budget not in budgets:
            hint = f" (now named {RENAMED_BUDGETS[budget]!r})" if budget in RENAMED_BUDGETS else ""
            raise TableSpecError(f"table {self.name!r}: where budget {budget!r} is no budget{hint}; budgets: "
                                 f"{', '.join(budgets)}")
        if split == "descent":
            raise TableSpecError(f"table {self.name!r}: a registration's descent rows are in split 'test' (the "
                                 "rows with an iteration); write where: {split: test}")
        if split is not None and split not in (*SPLITS, "test"):
            raise TableSpecError(f"table {self.name!r}: where split {split!r} is no split; splits: "
                                 f"{', '.join((*SPLITS, 'test'))}")

    @classmethod
    def from_mapping(cls, entry: dict, position: int = 1) -> TableSpec:
        """A table from one entry of a suite's ``tables:`` (``position`` counts from 1 and
        names an entry without a name); defaults: rows ``method``, columns ``split``, the
        title its name."""
        if not isinstance(entry, dict):
            raise TableSpecError(f"each table is a mapping, got {entry!r}")
        label = f"table {entry.get('name', position)!r}"
        unknown = sorted(set(entry) - set(TABLE_KEYS))
        if unknown:
            raise TableSpecError(f"{label}: unknown key(s) {unknown}; known: {', '.join(TABLE_KEYS)}")
        for required in ("name", "metrics"):
            if required not in entry:
                raise TableSpecError(f"{label}: missing required key {required!r}")
        try:
            return cls(name=entry["name"], title=entry.get("title", entry["name"]), rows=entry.get("rows", "method"),
                       columns=entry.get("columns", "split"), metrics=tuple(entry["metrics"]),
                       where={k: str(v) for k, v in (entry.get("where") or {}).items()},
                       source=entry.get("source", "scores"), plot=entry.get("plot"),
                       average=bool(entry.get("average", False)), reported=entry.get("reported"),
                       column_order=tuple(str(c) for c in entry.get("column_order") or ()),
                       perceptual=bool(entry.get("perceptual", False)),
                       paired=None if entry.get("paired") is None else str(entry["paired"]),
                       fit_time=bool(entry.get("fit_time", False)))
        except (KeyError, TypeError) as exc:
            raise TableSpecError(f"{label}: {exc}") from exc
