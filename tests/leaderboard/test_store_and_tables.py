import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from avatarbench.benchmarks.suite import TableSpec
from avatarbench.leaderboard.store import ResultsStore, StoreError
from avatarbench.leaderboard.tables import aggregate, bootstrap_interval, render_table


def _scores(values: dict[tuple[str, str], list[float]], metric="chamfer_cm", higher=False) -> pd.DataFrame:
    rows = []
    for (method, split), per_subject in values.items():
        for i, v in enumerate(per_subject):
            for frame in range(2):  # two frames per subject, same value
                rows.append({"method": method, "split": split, "subject": f"s{i}", "budget": "1", "metric": metric,
                             "value": v, "unit": "cm", "higher_is_better": higher, "frame": frame})
    return pd.DataFrame(rows)


def test_store_round_trip_and_completion_marker(tmp_path):
    store = ResultsStore(tmp_path)
    assert store.read("runs").empty and not store.finished("abc")
    scores = pd.DataFrame({"metric": ["iou"], "value": [0.5]})
    timings = pd.DataFrame({"stage": ["fit"], "wall_s": [1.0]})
    store.write_cell("abc", {"status": "ok", "method_config": {"a": 1}}, scores, timings)
    assert store.finished("abc")
    assert store.read("scores").value.tolist() == [0.5] and store.read("scores").cell.tolist() == ["abc"]
    assert store.read("runs").method_config.tolist() == ['{"a": 1}']
    store.write_cell("bad", {"status": "failed"}, scores.iloc[:0], timings.iloc[:0])
    assert not store.finished("bad")
    with pytest.raises(StoreError, match="unknown results table"):
        store.read("predictions")


def test_foreign_and_other_version_files_give_clear_errors(tmp_path):
    store = ResultsStore(tmp_path)
    (tmp_path / "runs").mkdir()
    pq.write_table(pa.table({"x": [1]}), tmp_path / "runs" / "foreign.parquet")
    with pytest.raises(StoreError, match="foreign.parquet: not an avatarbench results file"):
        store.read("runs")
    t = pa.table({"x": [1]}).replace_schema_metadata({b"avatarbench_schema": b"0"})
    (tmp_path / "runs" / "foreign.parquet").unlink()
    pq.write_table(t, tmp_path / "runs" / "old.parquet")
    with pytest.raises(StoreError, match="old.parquet: results schema version 0"):
        store.read("runs")
    (tmp_path / "runs" / "old.parquet").write_bytes(b"garbage")
    with pytest.raises(StoreError, match="not a readable Parquet file"):
        store.read("runs")


def test_bootstrap_interval_contains_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(0)
    small, large = rng.normal(1.0, 0.2, 5), rng.normal(1.0, 0.2, 200)
    lo_s, hi_s = bootstrap_interval(small)
    lo_l, hi_l = bootstrap_interval(large)
    assert lo_s <= small.mean() <= hi_s and lo_l <= large.mean() <= hi_l
    assert hi_l - lo_l < hi_s - lo_s
    # about 1.96 standard errors each side for a large sample
    assert (hi_l - lo_l) / 2 == pytest.approx(1.96 * large.std(ddof=1) / np.sqrt(200), rel=0.15)
    assert bootstrap_interval(np.array([2.0])) == (2.0, 2.0)
    assert bootstrap_interval(small) == bootstrap_interval(small)  # fixed seed


def test_aggregate_weights_subjects_equally_and_marks_the_best():
    spec = TableSpec(name="t", title="T", rows="method", columns="split", metrics=("chamfer_cm",))
    scores = _scores({("a", "interp"): [1.0, 3.0], ("b", "interp"): [0.5, 0.7], ("oracle", "interp"): [0.0, 0.0]})
    agg = aggregate(scores, spec)
    a = agg[agg.row == "a"].iloc[0]
    assert a["mean"] == 2.0 and a["n"] == 2 and a["lo"] >= 1.0 and a["hi"] <= 3.0
    md = render_table(agg, spec, fmt="md", ranked={"a", "b"})
    assert "| b | **0.600 [" in md  # best among ranked rows, lower is better
    assert "**0.000" not in md  # the oracle is not ranked
    tex = render_table(agg, spec, fmt="tex", ranked={"a", "b"})
    assert r"\textbf{0.600" in tex and r"\begin{tabular}" in tex
    html = render_table(agg, spec, fmt="html", ranked={"a", "b"})
    assert "<b>0.600" in html and "<table" in html
    csv = render_table(agg, spec, fmt="csv", ranked={"a", "b"})
    assert csv.splitlines()[0].startswith("method,chamfer_cm") and "**" not in csv
    with pytest.raises(ValueError, match="unknown table format"):
        render_table(agg, spec, fmt="xlsx")


def test_where_filters_rows_and_higher_is_better_flips_the_best():
    spec = TableSpec(name="t", title="T", rows="method", columns="split", metrics=("iou",), where={"budget": "1"})
    scores = _scores({("a", "x"): [0.9], ("b", "x"): [0.7]}, metric="iou", higher=True)
    scores = pd.concat([scores, scores.assign(budget="one", value=0.1)])
    agg = aggregate(scores, spec)
    assert agg.set_index("row")["mean"].to_dict() == {"a": 0.9, "b": 0.7}
    assert "| a | **0.900** |" in render_table(agg, spec, fmt="md")


def test_average_column_is_each_subjects_mean_over_the_columns():
    spec = TableSpec(name="t", title="T", rows="method", columns="split", metrics=("chamfer_cm",), average=True)
    # subject s0: 1 and 3 over the two columns (mean 2); s1: 5 and 9 (mean 7)
    scores = _scores({("a", "v0"): [1.0, 5.0], ("a", "v90"): [3.0, 9.0]})
    agg = aggregate(scores, spec).set_index("column")
    assert list(agg.index) == ["v0", "v90", "avg"]
    assert agg.loc["avg", "mean"] == 4.5 and agg.loc["avg", "n"] == 2
    assert agg.loc["avg", "lo"] >= 2.0 and agg.loc["avg", "hi"] <= 7.0  # resampled over subject means
    assert "chamfer_cm ↓ avg" in render_table(aggregate(scores, spec), spec)
    from dataclasses import replace

    ordered = replace(spec, column_order=("avg", "v90"))
    header = render_table(aggregate(scores, ordered), ordered).splitlines()[2]
    assert header.index("↓ avg") < header.index("↓ v90") < header.index("↓ v0")  # listed first, then as seen


def _descent_scores(with_seconds: bool) -> pd.DataFrame:
    rows = []
    for k in range(4):
        rows.append({"method": "lvd", "subject": "s0", "split": "descent", "iteration": k, "metric": "err_cm",
                     "value": 10.0 / (k + 1), "unit": "cm", "higher_is_better": False})
        if with_seconds:
            rows.append({"method": "lvd", "subject": "s0", "split": "descent", "iteration": k,
                         "metric": "descent_seconds", "value": 0.1 * k, "unit": "s", "higher_is_better": False})
    return pd.DataFrame(rows)


def test_convergence_plot_adds_a_seconds_panel_when_the_table_has_seconds():
    import struct

    from avatarbench.leaderboard.tables import convergence_plot

    spec = TableSpec(name="c", title="C", rows="iteration", columns="method", metrics=("err_cm", "descent_seconds"),
                     where={"split": "descent"}, plot="convergence")
    widths = []
    for with_seconds in (False, True):
        png = convergence_plot(_descent_scores(with_seconds), spec)
        assert png[:4] == b"\x89PNG"
        widths.append(struct.unpack(">I", png[16:20])[0])  # IHDR width
    assert widths == [600, 1000]  # 6 in, then 10 in for two panels, at 100 dpi
    with pytest.raises(ValueError, match="no per-iteration errors"):
        convergence_plot(_descent_scores(True).query("unit == 's'"), spec)


def test_a_table_may_show_reported_numbers_and_unknown_ones_are_named(tmp_path):
    from avatarbench.benchmarks.suite import SuiteError, load_suite

    text = ("name: t\ndataset: {name: synthetic-cape, preset: smoke}\nprotocol: lvd-v1\nmethods: [body-lbs]\n"
            "tables:\n  - {name: a, rows: method, columns: split, metrics: [v2s_recon_to_scan_mm], reported: %s}\n")
    (tmp_path / "ok.yaml").write_text(text % "lvd-table2")
    assert load_suite(tmp_path / "ok.yaml").tables[0].reported == "lvd-table2"
    (tmp_path / "bad.yaml").write_text(text % "lvd-table9")
    with pytest.raises(SuiteError, match="unknown reported table 'lvd-table9'"):
        load_suite(tmp_path / "bad.yaml")
