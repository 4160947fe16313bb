"""The CI regression gate (`avatarbench.leaderboard.gate`) on a small real store: the tiny suite's
reference methods run end to end. Each test edits a copy of the run's own baseline and expects
the status its edit implies (never one read off the gate's output)."""
import json
import shutil

import pandas as pd
import pytest

from avatarbench.benchmarks.runner import run_suite
from avatarbench.benchmarks.suite import load_suite
from avatarbench.leaderboard.gate import GateError, compare, gate_values, read_baseline, write_baseline
from tests.benchmarks.conftest import plugin_path, write_suite  # noqa: F401 (plugin_path: a fixture)

pytestmark = pytest.mark.slow  # runs a real pipeline end to end; `pytest -m "not slow"` skips it

METHODS = ["gt-oracle", "body-lbs", "nearest-frame"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """The tiny suite's reference methods run into a store; its folder, data and results."""
    root = tmp_path_factory.mktemp("gate")
    run_suite(load_suite(write_suite(root, METHODS)), results_dir=root / "results", data_dir=root / "data",
              progress=False)
    return root


@pytest.fixture(scope="module")
def baseline(store):
    """The run's own baseline file, written once; tests edit copies of it."""
    return write_baseline(store / "results", store / "baseline.json")


def _edited(baseline, tmp_path, edit) -> str:
    """A copy of ``baseline`` after ``edit(doc)`` changed its parsed JSON in place."""
    doc = json.loads(baseline.read_text())
    edit(doc)
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(doc))
    return path


def _entry(doc, method, metric, split, table="main"):
    hits = [v for v in doc["values"] if (v["table"], v["method"], v["metric"], v.get("split")) ==
            (table, method, metric, split)]
    assert len(hits) == 1
    return hits[0]


def _status(result, method, metric, split):
    hits = [r for r in result.rows
            if (r.field("method"), r.field("metric"), r.field("split")) == (method, metric, split)]
    assert len(hits) == 1
    return hits[0].status


def test_values_are_the_tables_means_over_subjects_unrounded(store, baseline):
    values = gate_values(store / "results")
    # the tiny suite's one table: 3 methods x 2 splits x 2 metrics, budget all only (its where)
    assert len(values) == 12 and set(values["method"]) == set(METHODS) and set(values["table"]) == {"main"}
    assert set(values["split"]) == {"interpolation", "extrapolation"} and set(values["suite"]) == {"tiny"}
    # the same number from the raw score rows: one subject, so the mean over its frames
    scores = pd.concat(pd.read_parquet(p) for p in (store / "results" / "scores").glob("*.parquet"))
    raw = scores[(scores.method == "body-lbs") & (scores.budget == "all") & (scores.split == "interpolation")
                 & (scores.metric == "chamfer_cm")]["value"].mean()
    got = values[(values.method == "body-lbs") & (values.split == "interpolation") & (values.metric == "chamfer_cm")]
    assert got["value"].iloc[0] == pytest.approx(raw, rel=1e-12) and 0.5 < raw < 10  # cm: the bare body is off
    oracle = values[(values.method == "gt-oracle") & (values.metric == "chamfer_cm")]["value"]
    assert (oracle == 0.0).all()  # the ground truth against itself
    # the file stores the numbers as they are: they read back to the very same floats
    stored = {(v["method"], v["split"], v["metric"]): v["value"] for v in json.loads(baseline.read_text())["values"]}
    assert stored == {(r.method, r.split, r.metric): r.value for r in values.itertuples()}
    doc = json.loads(baseline.read_text())
    assert doc["format"] == 2 and doc["suite"] == "tiny" and set(doc["tolerances"]) == {"default", "chamfer_cm", "iou"}
    assert {"higher_is_better"} <= set(doc["values"][0]) and doc["created"]


def test_the_runs_own_baseline_passes_with_every_value_unchanged(store, baseline):
    result = compare(store / "results", baseline)
    assert result.passed and result.exit_code == 0 and len(result.rows) == 12
    assert {r.status for r in result.rows} == {"unchanged"}
    md = result.to_markdown()
    assert "passed" in md.splitlines()[0] and "12 unchanged" in md and "### Regressions" not in md


def test_a_baseline_tightened_below_the_run_fails_and_the_summary_names_the_metric(store, baseline, tmp_path):
    def tighten(doc):  # lower is better for Chamfer: a baseline well below the run is a regression
        doc["tolerances"]["chamfer_cm"] = {"abs": 0.01, "rel": 0.0}
        entry = _entry(doc, "body-lbs", "chamfer_cm", "interpolation")
        entry["value"] = entry["value"] - 0.5  # the run is 0.5 cm worse, 50x the allowed 0.01

    result = compare(store / "results", _edited(baseline, tmp_path, tighten))
    assert not result.passed and result.exit_code == 1
    assert [(r.field("method"), r.field("metric"), r.field("split")) for r in result.regressions] == [
        ("body-lbs", "chamfer_cm", "interpolation")]
    assert result.regressions[0].change == pytest.approx(0.5) and result.regressions[0].allowed == 0.01
    md = result.to_markdown()
    assert "1 regression" in md.splitlines()[0]
    regressions = md.split("### Regressions")[1].split("###")[0]
    row = [line for line in regressions.splitlines() if "body-lbs" in line]
    assert len(row) == 1 and "chamfer_cm" in row[0] and "interpolation" in row[0] and "±0.01" in row[0]


def test_a_loosened_baseline_is_better_and_passes(store, baseline, tmp_path):
    def loosen(doc):
        _entry(doc, "nearest-frame", "chamfer_cm", "extrapolation")["value"] += 1.0  # the run is 1 cm better

    result = compare(store / "results", _edited(baseline, tmp_path, loosen))
    assert result.passed and _status(result, "nearest-frame", "chamfer_cm", "extrapolation") == "better"
    assert result.counts()["better"] == 1 and result.counts()["unchanged"] == 11
    assert "### Improvements (1)" in result.to_markdown()


def test_direction_is_the_metrics_own_for_a_higher_is_better_metric(store, baseline, tmp_path):
    def raise_iou(doc):  # the run's IoU 0.2 below a baseline: worse, since higher IoU is better
        doc["tolerances"]["iou"] = {"abs": 0.01, "rel": 0.0}
        _entry(doc, "body-lbs", "iou", "extrapolation")["value"] += 0.2
        _entry(doc, "nearest-frame", "iou", "interpolation")["value"] -= 0.2  # the run 0.2 above: better

    result = compare(store / "results", _edited(baseline, tmp_path, raise_iou))
    assert _status(result, "body-lbs", "iou", "extrapolation") == "regressed"
    assert _status(result, "nearest-frame", "iou", "interpolation") == "better"
    assert not result.passed and len(result.regressions) == 1
    assert "iou ↑" in result.to_markdown().split("### Regressions")[1]


def test_a_change_within_tolerance_passes_and_one_beyond_it_does_not(store, baseline, tmp_path):
    def edit(doc):
        doc["tolerances"]["chamfer_cm"] = {"abs": 0.01, "rel": 0.1}  # allowed: max(0.01, 10% of the baseline)
        within = _entry(doc, "body-lbs", "chamfer_cm", "interpolation")
        within["value"] = within["value"] / 1.05  # the run is 5% of the baseline above it
        beyond = _entry(doc, "body-lbs", "chamfer_cm", "extrapolation")
        beyond["value"] = beyond["value"] / 1.2  # 20%, twice the relative tolerance

    result = compare(store / "results", _edited(baseline, tmp_path, edit))
    assert _status(result, "body-lbs", "chamfer_cm", "interpolation") == "worse-within-tolerance"
    assert _status(result, "body-lbs", "chamfer_cm", "extrapolation") == "regressed"
    assert len(result.regressions) == 1

    def only_within(doc):
        doc["tolerances"]["chamfer_cm"] = {"abs": 0.01, "rel": 0.1}
        entry = _entry(doc, "body-lbs", "chamfer_cm", "interpolation")
        entry["value"] = entry["value"] / 1.05

    result = compare(store / "results", _edited(baseline, tmp_path, only_within))
    assert result.passed and result.counts()["worse-within-tolerance"] == 1
    assert "<details><summary>Worse within tolerance (1)" in result.to_markdown()


def test_a_value_the_baseline_lacks_is_new_and_passes(store, baseline, tmp_path):
    def drop(doc):
        doc["values"].remove(_entry(doc, "gt-oracle", "iou", "interpolation"))

    result = compare(store / "results", _edited(baseline, tmp_path, drop))
    assert result.passed and _status(result, "gt-oracle", "iou", "interpolation") == "new"
    assert result.counts()["new"] == 1 and "### New (1)" in result.to_markdown()


def test_a_value_missing_from_the_run_fails_unless_allowed(store, baseline, tmp_path):
    def add(doc):
        doc["values"].append({**_entry(doc, "body-lbs", "chamfer_cm", "interpolation"), "method": "retired-method"})

    path = _edited(baseline, tmp_path, add)
    result = compare(store / "results", path)
    assert not result.passed and not result.regressions
    assert _status(result, "retired-method", "chamfer_cm", "interpolation") == "missing"
    md = result.to_markdown()
    assert "1 missing value" in md.splitlines()[0] and "retired-method" in md.split("### Missing")[1]
    assert compare(store / "results", path, allow_missing=True).passed


def test_a_failed_cell_regresses_the_values_of_its_method(store, baseline, plugin_path, tmp_path):  # noqa: F811
    results = tmp_path / "results"
    shutil.copytree(store / "results", results)
    suite_path = write_suite(tmp_path, [*METHODS, "broken"])  # `broken` raises in fit
    run_suite(load_suite(suite_path), results_dir=results, data_dir=store / "data", progress=False)

    def broken_had_values(doc):  # the baseline says `broken` once scored as body-lbs does
        doc["values"] += [{**v, "method": "broken"} for v in doc["values"] if v["method"] == "body-lbs"]

    result = compare(results, _edited(baseline, tmp_path, broken_had_values), suite=str(suite_path))
    broken = [r for r in result.rows if r.field("method") == "broken"]
    assert len(broken) == 4 and {r.status for r in broken} == {"regressed"}
    assert all("failed cell" in r.note for r in broken)
    assert not result.passed and len(result.regressions) == 4  # the other methods' values are unchanged
    with pytest.raises(GateError, match="suite 'tiny': 2 cells failed \\(broken\\)"):  # all, one-per-sequence
        write_baseline(results, tmp_path / "from-failed.json", suite=str(suite_path))


def test_the_same_seed_gives_identical_values_in_another_store(store, tmp_path):
    suite = load_suite(write_suite(tmp_path, METHODS))
    run_suite(suite, results_dir=tmp_path / "again", data_dir=store / "data", progress=False)
    first = gate_values(store / "results").drop(columns="suite")
    again = gate_values(tmp_path / "again").drop(columns="suite")
    pd.testing.assert_frame_equal(first, again, check_exact=True)


def test_the_baseline_records_the_data_and_environment_of_the_run(store, baseline):
    from importlib.metadata import version

    from avatarbench.datasets.synthetic import SyntheticCape, frames_content_sha256
    from avatarbench.environment import lock_sha256

    inputs = json.loads(baseline.read_text())["inputs"]
    (folder,) = (store / "data" / "synthetic-cape").iterdir()
    data = SyntheticCape(folder)
    assert inputs["dataset"]["name"] == "synthetic-cape" and inputs["dataset"]["version"] == data.version
    assert inputs["dataset"]["content_sha256"] == frames_content_sha256(data)  # the files' bytes
    assert inputs["dataset"]["made_with"]["anny"] == version("anny")
    assert inputs["versions"]["torch"] == version("torch") and inputs["versions"]["mujoco"] == version("mujoco")
    assert inputs["lock_sha256"] == lock_sha256() and inputs["cpu"]
    import torch

    runs = pd.concat(pd.read_parquet(p) for p in (store / "results" / "runs").glob("*.parquet"))
    assert (runs["torch_threads"] == torch.get_num_threads()).all()  # the default here and in a worker
    assert (~runs["torch_deterministic_algorithms"]).all()


def test_other_data_or_package_versions_fail_first_with_their_own_exit_code(store, baseline, tmp_path):
    from importlib.metadata import version

    from avatarbench.cli import main

    def other_inputs(doc):
        doc["inputs"]["dataset"]["made_with"]["anny"] = "0.0.1"
        doc["inputs"]["dataset"]["content_sha256"] = "0" * 64
        doc["inputs"]["versions"]["torch"] = "1.0.0"
        _entry(doc, "body-lbs", "chamfer_cm", "interpolation")["value"] = 0.0  # a regression, were it compared

    path = _edited(baseline, tmp_path, other_inputs)
    result = compare(store / "results", path)
    assert not result.passed and result.exit_code == 3 and result.rows == ()  # no value compared
    assert set(result.input_differences) == {
        f"data made with anny {version('anny')}, baseline's data with 0.0.1",
        f"data content sha256 {json.loads(baseline.read_text())['inputs']['dataset']['content_sha256']}, "
        f"baseline {'0' * 64}",
        f"run with torch {version('torch')}, baseline with 1.0.0"}
    md = result.to_markdown()
    assert "inputs differ" in md.splitlines()[0] and "### Regressions" not in md
    assert f"run with torch {version('torch')}, baseline with 1.0.0" in md
    assert main(["gate", str(store / "results"), "--baseline", str(path)]) == 3
    # allowed: the values are compared (the edited one regresses) and the differences are notes
    allowed = compare(store / "results", path, allow_input_change=True)
    assert allowed.exit_code == 1 and _status(allowed, "body-lbs", "chamfer_cm", "interpolation") == "regressed"
    assert any("torch" in n for n in allowed.notes)
    assert main(["gate", str(store / "results"), "--baseline", str(path), "--allow-input-change"]) == 1


def test_a_run_at_another_thread_count_is_named_as_an_input_difference(store, baseline, tmp_path):
    import os

    import torch

    from avatarbench.cli import main

    threads, omp = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    try:  # --threads sets this process's torch threads: restored for the tests after this one
        assert main(["run", str(write_suite(tmp_path, METHODS)), "--results", str(tmp_path / "one"), "--data-dir",
                     str(store / "data"), "--threads", "1", "--methods", "body-lbs", "--quiet"]) == 0
    finally:
        torch.set_num_threads(threads)
        if omp is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = omp
    runs = pd.concat(pd.read_parquet(p) for p in (tmp_path / "one" / "runs").glob("*.parquet"))
    assert (runs["torch_threads"] == 1).all()
    result = compare(tmp_path / "one", baseline, allow_missing=True)
    if threads != 1:
        assert result.exit_code == 3
        assert result.input_differences == (f"run with torch threads 1, baseline with {threads}",)
    assert main(["run", str(write_suite(tmp_path, METHODS)), "--results", str(tmp_path / "bad"), "--threads", "0"]) == 2


def test_a_format_1_baseline_without_inputs_is_compared_with_a_note(store, baseline, tmp_path):
    def old_format(doc):
        doc["format"] = 1
        del doc["inputs"]

    result = compare(store / "results", _edited(baseline, tmp_path, old_format))
    assert result.passed and {r.status for r in result.rows} == {"unchanged"}
    assert any("records no inputs" in n for n in result.notes)
    doc = json.loads(baseline.read_text())
    del doc["inputs"]
    (tmp_path / "v2.json").write_text(json.dumps(doc))
    with pytest.raises(GateError, match="needs an 'inputs' mapping"):
        read_baseline(tmp_path / "v2.json")


def test_refreshing_a_baseline_can_keep_its_edited_tolerances(store, baseline, tmp_path):
    from avatarbench.cli import main

    def loosen(doc):
        doc["tolerances"]["iou"] = {"abs": 0.02, "rel": 0.07}
        _entry(doc, "body-lbs", "iou", "interpolation")["value"] = 0.5  # a stale value, refreshed below

    path = _edited(baseline, tmp_path, loosen)
    assert main(["gate", str(store / "results"), "--write-baseline", str(path), "--keep-tolerances"]) == 0
    doc = json.loads(path.read_text())
    assert doc["tolerances"]["iou"] == {"abs": 0.02, "rel": 0.07}
    assert _entry(doc, "body-lbs", "iou", "interpolation")["value"] != 0.5
    assert main(["gate", str(store / "results"), "--write-baseline", str(path)]) == 0  # without: the defaults
    assert json.loads(path.read_text())["tolerances"]["iou"] == {"abs": 0.001, "rel": 0.01}


def test_bad_input_is_a_clear_error(store, baseline, tmp_path):
    with pytest.raises(GateError, match="no such baseline file"):
        compare(store / "results", tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(GateError, match="bad.json: not a readable JSON"):
        read_baseline(tmp_path / "bad.json")
    doc = json.loads(baseline.read_text())
    (tmp_path / "v9.json").write_text(json.dumps({**doc, "format": 9}))
    with pytest.raises(GateError, match="format 9"):
        read_baseline(tmp_path / "v9.json")
    (tmp_path / "tol.json").write_text(json.dumps({**doc, "tolerances": {"iou": {"abs": -1}}}))
    with pytest.raises(GateError, match="'iou': abs must be a number >= 0"):
        read_baseline(tmp_path / "tol.json")
    (tmp_path / "empty").mkdir()
    with pytest.raises(GateError, match="no stored runs"):
        compare(tmp_path / "empty", baseline)
    with pytest.raises(GateError, match="no such results directory"):
        write_baseline(tmp_path / "absent", tmp_path / "b.json")
    with pytest.raises(GateError, match="no stored runs of suite 'smoke'"):
        gate_values(store / "results", suite="smoke")


def test_the_ci_suite_is_small_and_gates_only_scores():
    from avatarbench.methods.canonical_sdf import load_presets
    from avatarbench.methods.registry import get_method

    suite = load_suite("ci")
    assert suite.dataset == load_suite("smoke").dataset == {"name": "synthetic-cape", "preset": "smoke", "seed": 0,
                                                           "source": "shipped"}
    assert {m["name"] for m in suite.methods} >= {"gt-oracle", "body-lbs", "nearest-frame"}
    assert all(m["preset"] == "smoke" for m in suite.methods)
    for m in suite.methods:  # an override may only shorten a smoke preset's training
        preset = load_presets(m["name"])["smoke"] if m["params"] else {}
        assert all(isinstance(v, int) and 0 < v < preset[k] for k, v in m["params"].items()), m
    learned = [m["name"] for m in suite.methods if get_method(m["name"]).spec.status != "reference"]
    assert learned and suite.seeds == (0,) and suite.budgets == ("all",)
    assert {t.source for t in suite.tables} == {"scores"}  # wall seconds vary by machine: never gated


def test_the_workflow_template_caches_the_data_runs_ci_and_gates():
    from pathlib import Path

    import yaml

    path = Path(__file__).resolve().parents[2] / "examples" / "ci" / "github-workflow.yml"
    steps = yaml.safe_load(path.read_text())["jobs"]["gate"]["steps"]
    runs = "\n".join(s.get("run", "") for s in steps)
    uses = {s.get("uses", "").split("@")[0]: s.get("with", {}) for s in steps}
    assert uses["actions/setup-python"]["python-version"] == "3.11"
    assert uses["actions/cache"]["path"] == "~/.cache/avatarbench"
    assert "avatarbench run ci --results results" in runs
    assert "avatarbench gate results --baseline ci/baseline.json --summary gate.md" in runs
    assert "$GITHUB_STEP_SUMMARY" in runs


def test_a_third_party_method_whose_code_moved_is_a_note_not_an_input_difference():
    from avatarbench.leaderboard.gate import input_differences, method_changes

    then = {"methods": {"grown-body": {"distribution": "avatarbench-grown-body", "version": "0.1", "commit": "a1"}}}
    now = {"methods": {"grown-body": {"distribution": "avatarbench-grown-body", "version": "0.2", "commit": "b2"},
                       "new-method": {"distribution": "other", "version": "1.0", "commit": None}}}
    assert method_changes(now, then) == ["method grown-body: version 0.1 -> 0.2, commit a1 -> b2 since the baseline"]
    assert method_changes(then, then) == [] and input_differences(now, then) == []
