"""Benchmark suites: YAML files (shipped as package data) that list the dataset, protocol,
methods with presets, budgets, seeds, evaluation splits and the tables to render."""
from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import yaml

from avatarbench.leaderboard.table_spec import TableSpec, TableSpecError

__all__ = ["Suite", "SuiteEntry", "TableSpec", "load_suite", "load_suite_text", "list_suites", "stored_suite",
           "SuiteError", "default_label", "suite_entries"]

_KNOWN_KEYS = {"name", "description", "dataset", "protocol", "methods", "budgets", "seeds", "eval_splits",
               "eval_frame_stride", "tables", "registration", "extraction", "priors", "compute", "test_subjects"}
# registration methods (LVD, chamfer-fit): their protocol and every how-many-th frame of each
# test subject they register (fitting every frame of a long sequence adds little)
_REGISTRATION_DEFAULTS = {"protocol": "lvd-registration-v1", "frame_stride": 1}
_METHOD_KEYS = ("name", "preset", "params", "label", "compute")


class SuiteError(ValueError):
    """A suite file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    dataset: dict
    protocol: str | None  # of avatar methods; registration methods use registration["protocol"]
    # each {name, preset, params (the suite's overrides), label (its row), compute (its factor)}
    methods: tuple[dict, ...]
    budgets: tuple
    seeds: tuple[int, ...]
    eval_splits: tuple[str, ...]
    tables: tuple[TableSpec, ...]
    source: str
    registration: dict = field(default_factory=lambda: dict(_REGISTRATION_DEFAULTS))
    # avatar methods are scored on every how-many-th query frame of each split (1: all), so a
    # CPU-sized suite spends its time on more subjects and budgets rather than neighbouring frames
    eval_frame_stride: int = 1
    # the mesh extraction of every implicit-surface method (keys of
    # `avatarbench.methods.params.ExtractionParameters`; those left out take its defaults)
    extraction: dict = field(default_factory=dict)
    # the priors of every method that learns skinning (keys of
    # `avatarbench.methods.params.PriorParameters`; those left out take its defaults)
    priors: dict = field(default_factory=dict)
    # the factor on every learned method's schedule (`avatarbench.methods.params.scale_schedule`);
    # an entry's own ``compute`` multiplies it
    compute: float = 1.0
    # the held-out subjects whose cells run (None: every test subject of the dataset), so a
    # suite of many configurations can run them on a few subjects
    test_subjects: tuple[str, ...] | None = None
    text: str = ""  # the YAML as read, stored with every run

    @property
    def base_dir(self) -> Path | None:
        """The folder of the suite's file, against which relative dataset paths are taken
        (None for a shipped suite)."""
        if self.source.startswith("avatarbench:"):
            return None
        return Path(self.source).resolve().parent

    @property
    def sha256(self) -> str:
        import hashlib

        return hashlib.sha256(self.text.encode()).hexdigest()

    def entry_compute(self, entry: dict) -> float:
        """The compute factor of one of the suite's method entries: the suite's times the
        entry's own."""
        return float(self.compute) * float(entry.get("compute", 1.0))

    def order(self, field_name: str) -> list[str]:
        """The suite's own order of a table field's values (methods, budgets, splits), for
        rows and columns; empty for other fields."""
        if field_name == "method":  # a table's rows are the suite's entries, by label
            return [m["label"] for m in self.methods]
        if field_name == "budget":
            return [str(b) for b in self.budgets]
        if field_name == "split":
            return list(self.eval_splits)
        return []


@dataclass(frozen=True)
class SuiteEntry:
    """One entry of a suite's ``methods:`` as the harness reads it now: its row ``label``, the
    method's ``name`` and ``preset``, ``config`` (every parameter's value: the preset, the
    suite's overrides and the code's defaults, as `avatarbench.methods.params.resolve_params`
    gives them), the method's spec ``version`` and ``fits_on``. All three are None where the
    method cannot be loaded here: its stored cells are matched by name and preset only.
    ``scheduled``: whether the method declares a schedule (`methods.params.schedule_keys`: a
    learned method, which the compute policy holds to one fit time); ``compute``: the entry's
    own factor on it."""

    label: str
    name: str
    preset: str
    config: dict | None
    version: str | None
    fits_on: str | None = None
    scheduled: bool | None = None
    compute: float = 1.0

    def same_config(self, stored: dict) -> bool:
        """Whether a stored cell's parameters (its runs row's ``method_config``) are this
        entry's; True where either side is unknown."""
        return self.config is None or stored is None or stored == self.config


def suite_entries(suite: "Suite") -> list[SuiteEntry]:
    """The suite's entries with their configurations resolved (`SuiteEntry`). A
    `SuiteError` names two entries that resolve to one configuration: they would be one cell."""
    from avatarbench.methods.params import ParameterError, resolve_params, schedule_keys
    from avatarbench.methods.registry import MethodNotFound, get_method

    entries = []
    for m in suite.methods:
        try:
            cls = get_method(m["name"])
            config = resolve_params(cls, m["preset"], m["params"], extraction=suite.extraction, priors=suite.priors,
                                    compute=suite.entry_compute(m))
            version, fits_on, scheduled = cls.spec.version, cls.spec.fits_on, bool(schedule_keys(cls))
        except (MethodNotFound, ParameterError):
            config = version = fits_on = scheduled = None
        entries.append(SuiteEntry(m["label"], m["name"], m["preset"], config, version, fits_on, scheduled,
                                  float(m.get("compute", 1.0))))
    for i, a in enumerate(entries):
        for b in entries[i + 1:]:
            if a.name == b.name and a.preset == b.preset and a.config is not None and a.config == b.config:
                raise SuiteError(f"{suite.source}: methods {a.label!r} and {b.label!r} resolve to the same parameters "
                                 "(one configuration is one set of cells); give one of them other params")
    return entries


def list_suites() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("avatarbench.benchmarks.suites").iterdir()
                  if p.name.endswith(".yaml"))


def load_suite(name_or_path: str | Path) -> Suite:
    """A shipped suite by name (``smoke``) or a YAML file by path."""
    if isinstance(name_or_path, str) and name_or_path.startswith("avatarbench:"):
        name_or_path = name_or_path.split(":", 1)[1]
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise SuiteError(f"{path}: no such suite file")
        text, source = path.read_text(), str(path.resolve())  # absolute: tables run from anywhere
    else:
        res = resources.files("avatarbench.benchmarks.suites") / f"{name_or_path}.yaml"
        if not res.is_file():
            raise SuiteError(f"unknown suite {name_or_path!r}; shipped: {', '.join(list_suites())}")
        text, source = res.read_text(), f"avatarbench:{name_or_path}"
    return load_suite_text(text, source)


def stored_suite(name_or_path: str, runs) -> tuple[Suite, str | None]:
    """The suite a table is asked for, given the runs of a results store (a DataFrame).

    The suite as it loads now (a shipped name or a file), or else the text stored with runs
    whose suite name or source file matches (a suite given by a relative path, elsewhere).
    Returns it and a note when the stored runs used another version of its text."""
    matches = runs.iloc[0:0] if runs is None or runs.empty else runs
    try:
        suite = load_suite(name_or_path)
    except SuiteError:
        if "suite_text" in matches.columns:
            name = Path(name_or_path).name
            same_name = matches["suite"].astype(str) == name_or_path
            same_file = matches["suite_source"].astype(str).map(lambda s: Path(s).name == name)
            has_text = matches["suite_text"].fillna("").astype(str) != ""
            hit = matches[(same_name | same_file) & has_text]
            if len(hit):
                row = hit.iloc[-1]
                return load_suite_text(row["suite_text"], f"{row['suite_source']} (as stored with its runs)"), None
        raise
    note = None
    if "suite_sha256" in matches.columns:
        mine = matches[matches["suite"] == suite.name]["suite_sha256"].dropna()
        other = sorted(set(mine) - {suite.sha256})
        if other:
            note = (f"suite {suite.name!r} ({suite.source}) changed since {len(mine[mine != suite.sha256])} of its "
                    f"stored runs (their text has sha256 {other[0][:12]}, the file now {suite.sha256[:12]})")
    return suite, note


def _check_keys(source: str, what: str, entry: dict, known: tuple[str, ...]) -> None:
    unknown = sorted(set(entry) - set(known))
    if unknown:
        raise SuiteError(f"{source}: {what}: unknown key(s) {unknown}; known: {', '.join(known)}")


def _yaml_value(value) -> str:
    """A parameter value as a label shows it: as YAML writes it (``false``, ``0.01``, ``[1, 2]``)."""
    return yaml.safe_dump(value, default_flow_style=True, width=10**6).strip().removesuffix("...").strip()


def default_label(entry: dict, others: list[dict]) -> str:
    """The row label of a suite entry without ``label:``: the method's name when the suite
    lists it once; otherwise the name plus what sets this entry apart from the method's other
    entries (a preset they do not all share, its overrides that differ), e.g.
    ``leap (use_pose=false)``."""
    same = [o for o in others if o["name"] == entry["name"]]
    if len(same) < 2:
        return entry["name"]
    parts = []
    if len({o["preset"] for o in same}) > 1:
        parts.append(f"preset={entry['preset']}")
    if len({o.get("compute", 1.0) for o in same}) > 1:
        parts.append(f"compute={_yaml_value(entry.get('compute', 1.0))}")
    for key, value in entry["params"].items():
        if any(key not in o["params"] or o["params"][key] != value for o in same):
            parts.append(f"{key}={_yaml_value(value)}")
    return f"{entry['name']} ({', '.join(parts)})" if parts else entry["name"]


def _label_entries(methods: list[dict], source: str) -> None:
    """Give every entry its row label (``label:``, else `default_label`); labels are unique,
    as each names one row of every table and one set of the gate's values."""
    for m in methods:
        m.setdefault("label", default_label(m, methods))
    seen: dict[str, int] = {}
    for i, m in enumerate(methods, start=1):
        if m["label"] in seen:
            raise SuiteError(f"{source}: methods {seen[m['label']]} and {i} are both labelled {m['label']!r}; give "
                             "one a `label:` of its own (each entry is a row of the tables)")
        seen[m["label"]] = i


def _check_group(values, source: str, block: str) -> dict:
    """A suite's `extraction:` or `priors:` checked as `ExtractionParameters` or
    `PriorParameters` checks it (known keys, types, ranges); returns the keys as given (the
    others keep their defaults)."""
    import dataclasses
    from types import SimpleNamespace

    from avatarbench.methods.params import ExtractionParameters, ParameterError, PriorParameters, build_params

    group = {"extraction": ExtractionParameters, "priors": PriorParameters}[block]
    if not isinstance(values, dict):
        keys = ", ".join(f.name for f in dataclasses.fields(group))
        raise SuiteError(f"{source}: {block} is a mapping ({keys}), got {values!r}")
    owner = SimpleNamespace(Parameters=group, spec=SimpleNamespace(name=block, presets={}))
    try:
        build_params(owner, values)
    except ParameterError as exc:
        raise SuiteError(f"{source}: {exc}") from exc
    return dict(values)


def _check_compute(value, where: str) -> float:
    """A compute factor: a positive number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise SuiteError(f"{where}: compute is a positive factor on the schedules (1: the presets'), got {value!r}")
    return float(value)


def load_suite_text(text: str, source: str) -> Suite:
    """A suite from its YAML ``text``; ``source`` names it in errors and in stored runs."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SuiteError(f"{source}: invalid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise SuiteError(f"{source}: a suite is a YAML mapping")
    unknown = sorted(set(data) - _KNOWN_KEYS)
    if unknown:
        raise SuiteError(f"{source}: unknown key(s) {unknown}; known: {', '.join(sorted(_KNOWN_KEYS))}")
    for key in ("name", "dataset", "methods"):
        if key not in data:
            raise SuiteError(f"{source}: missing required key {key!r}")
    from avatarbench.metrics.protocols import PROTOCOLS

    registration = {**_REGISTRATION_DEFAULTS, **(data.get("registration") or {})}
    unknown = sorted(set(registration) - set(_REGISTRATION_DEFAULTS))
    if unknown:
        raise SuiteError(f"{source}: unknown registration key(s) {unknown}; known: {', '.join(_REGISTRATION_DEFAULTS)}")
    for proto in (data.get("protocol"), registration["protocol"]):
        if proto is not None and proto not in PROTOCOLS:
            raise SuiteError(f"{source}: unknown protocol {proto!r}; known: {', '.join(PROTOCOLS)}")
    if not PROTOCOLS[registration["protocol"]].needs_body:
        raise SuiteError(f"{source}: registration protocol {registration['protocol']!r} does not score body fits")
    if not isinstance(registration["frame_stride"], int) or registration["frame_stride"] < 1:
        raise SuiteError(f"{source}: registration frame_stride must be a positive integer")
    eval_stride = data.get("eval_frame_stride", 1)
    if not isinstance(eval_stride, int) or isinstance(eval_stride, bool) or eval_stride < 1:
        raise SuiteError(f"{source}: eval_frame_stride must be a positive integer, got {eval_stride!r}")
    methods = []
    for m in data["methods"]:
        m = {"name": m} if isinstance(m, str) else m
        if not isinstance(m, dict) or "name" not in m:
            raise SuiteError(f"{source}: each method needs a name, got {m!r}")
        _check_keys(source, f"method {m['name']!r}", m, _METHOD_KEYS)
        if not isinstance(m.get("params", {}), dict):
            raise SuiteError(f"{source}: method {m['name']!r}: params is a mapping, got {m['params']!r}")
        if "label" in m and (not isinstance(m["label"], str) or not m["label"].strip()):
            raise SuiteError(f"{source}: method {m['name']!r}: label is a non-empty string, got {m['label']!r}")
        _check_compute(m.get("compute", 1.0), f"{source}: method {m['name']!r}")
        methods.append({"preset": "smoke", "params": {}, "compute": 1.0, **m})
    _label_entries(methods, source)
    extraction = _check_group(data.get("extraction") or {}, source, "extraction")
    priors = _check_group(data.get("priors") or {}, source, "priors")
    compute = _check_compute(data.get("compute", 1.0), source)
    subjects = data.get("test_subjects")
    if subjects is not None and (not isinstance(subjects, list) or not subjects
                                 or not all(isinstance(x, str) for x in subjects)):
        raise SuiteError(f"{source}: test_subjects is a non-empty list of subject ids, got {subjects!r}")
    tables = []
    for t in data.get("tables", []):
        try:
            tables.append(TableSpec.from_mapping(t, position=len(tables) + 1))
        except TableSpecError as exc:
            raise SuiteError(f"{source}: {exc}") from exc
    labels = [m["label"] for m in methods]
    for table in tables:
        if table.paired is not None and table.paired not in labels:
            raise SuiteError(f"{source}: table {table.name!r}: paired method {table.paired!r} is not one of the "
                             f"suite's methods ({', '.join(labels)})")
    from avatarbench.datasets.dataset import check_budget
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.datasets.registry import check_dataset_spec

    try:
        budgets = tuple(check_budget(b) for b in data.get("budgets", ["all"]))
        check_dataset_spec(data["dataset"], source)
    except DatasetError as exc:
        raise SuiteError(f"{source}: {exc}" if not str(exc).startswith(source) else str(exc)) from exc
    return Suite(name=data["name"], description=data.get("description", ""), dataset=data["dataset"],
                 protocol=data.get("protocol"), methods=tuple(methods), budgets=budgets,
                 seeds=tuple(int(s) for s in data.get("seeds", [0])),
                 eval_splits=tuple(data.get("eval_splits", ["interpolation", "extrapolation"])),
                 tables=tuple(tables), source=source, registration=registration, eval_frame_stride=eval_stride,
                 extraction=extraction, priors=priors, compute=compute,
                 test_subjects=None if subjects is None else tuple(subjects), text=text)
