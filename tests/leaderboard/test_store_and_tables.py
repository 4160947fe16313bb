import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from avatarbench.leaderboard.store import ResultsStore, StoreError
from avatarbench.leaderboard.table_spec import TableSpec
from avatarbench.leaderboard.tables import aggregate, bootstrap_interval, render_table


def _scores(values: dict[tuple[str, str], list[float]], metric="chamfer_cm", higher=False) -> pd.DataFrame:
    rows = []
    for (method, split), per_subject in values.items():
        for i, v in enumerate(per_subject):
            for frame in range(2):  # two frames per subject, same value
                rows.append({"method": method, "split": split, "subject": f"s{i}", "budget": "all", "metric": metric,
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


def _store_with_cell(tmp_path, key="good", n_scores=3):
    messages = []
    store = ResultsStore(tmp_path, warn=messages.append)
    scores = pd.DataFrame({"metric": ["iou"] * n_scores, "value": np.arange(n_scores, dtype=float)})
    store.write_cell(key, {"status": "ok"}, scores, pd.DataFrame({"stage": ["fit"], "wall_s": [1.0]}))
    return store, messages


def test_foreign_and_other_version_files_are_skipped_with_a_warning_naming_them(tmp_path):
    store, messages = _store_with_cell(tmp_path)
    pq.write_table(pa.table({"x": [1]}), tmp_path / "runs" / "foreign.parquet")
    assert store.read("runs").cell.tolist() == ["good"]
    assert any("foreign.parquet: not an avatarbench results file" in m and "avatarbench run" in m for m in messages)
    t = pa.table({"x": [1]}).replace_schema_metadata({b"avatarbench_schema": b"0"})
    (tmp_path / "runs" / "foreign.parquet").unlink()
    pq.write_table(t, tmp_path / "runs" / "old.parquet")
    assert store.read("scores").cell.unique().tolist() == ["good"]
    assert any("old.parquet: results schema version 0" in m for m in messages)
    (tmp_path / "runs" / "old.parquet").write_bytes(b"garbage")
    assert {c.key: c.status for c in store.checks()} == {"good": "ok", "old": "damaged"}
    assert "not a readable Parquet file" in store.check("old").problem


@pytest.mark.parametrize("damage, problem", [
    ("truncate", "not a readable Parquet file"),
    ("delete", "missing (its runs row is stored)"),
    ("short", "2 rows, its runs row recorded 3"),
])
def test_a_cell_with_a_damaged_scores_file_is_not_stored(tmp_path, damage, problem):
    store, messages = _store_with_cell(tmp_path)
    _store_with_cell(tmp_path, key="other")
    path = tmp_path / "scores" / "good.parquet"
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    elif damage == "delete":
        path.unlink()
    else:  # a consistent Parquet file that holds fewer rows than the cell wrote
        store._write("scores", "good", pd.DataFrame({"metric": ["iou"] * 2, "value": [0.0, 1.0], "cell": "good"}))
    assert not store.finished("good") and store.finished("other")
    state = store.check("good")
    assert state.status == "damaged" and problem in state.problem and "good.parquet" in state.problem
    assert [c.key for c in store.damaged()] == ["good"]
    # tables still get the intact cell, with one warning naming the file and the remedy
    assert store.read("scores").cell.unique().tolist() == ["other"]
    assert store.read("runs").cell.tolist() == ["other"]
    assert len(messages) == 1 and "good.parquet" in messages[0] and "avatarbench run" in messages[0]


def test_a_cell_that_never_wrote_its_runs_row_is_ignored(tmp_path):
    store, messages = _store_with_cell(tmp_path)
    store._write("scores", "killed", pd.DataFrame({"metric": ["iou"], "value": [9.0], "cell": "killed"}))
    assert store.check("killed") is None and not store.finished("killed")
    assert store.read("scores").cell.unique().tolist() == ["good"] and not messages


def test_restarting_a_cell_removes_only_its_own_half_written_files(tmp_path):
    import os
    import tempfile

    store, _ = _store_with_cell(tmp_path)

    def leftover(folder, target):  # what a writer killed inside atomic_write_bytes leaves behind
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{target}.", suffix=".tmp", dir=folder)
        os.close(fd)
        return name

    mine = [leftover(tmp_path / "meshes" / "killed", "test-walk-0001.npz"),
            leftover(tmp_path / "scores", "killed.parquet"), leftover(tmp_path / "runs", "killed.parquet")]
    others = [leftover(tmp_path / "meshes" / "good", "test-walk-0001.npz"),
              leftover(tmp_path / "scores", "killed2.parquet")]
    removed = store.remove_stale_temporaries("killed")
    assert sorted(map(str, removed)) == sorted(mine)
    assert all(os.path.exists(p) for p in others) and not any(os.path.exists(p) for p in mine)
    assert store.finished("good") and store.remove_stale_temporaries("never-ran") == []


def test_results_files_get_the_users_umask(tmp_path):
    import os

    from avatarbench.geometry import atomic_write_bytes

    old = os.umask(0o027)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        os.umask(0o002)
        atomic_write_bytes(tmp_path / "b.bin", b"y")
    finally:
        os.umask(old)
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "b.bin").stat().st_mode & 0o777 == 0o664
    assert not list(tmp_path.glob("*.tmp"))


def test_tables_follow_the_given_orders_and_flag_failed_frames():
    spec = TableSpec(name="t", title="T", rows="method", columns="budget", metrics=("chamfer_cm",),
                     column_order=("10", "2", "one"))
    rows = []
    for method in ("b", "a", "dead"):
        for budget in ("one", "2", "10"):
            for frame, status in enumerate(("ok", "failed")):
                failed = method == "dead" or (method == "a" and budget == "2" and status == "failed")
                rows.append({"method": method, "budget": budget, "subject": "s0", "metric": "chamfer_cm",
                             "value": 5.0 if failed else 1.0, "unit": "cm", "higher_is_better": False,
                             "frame": frame, "frame_status": "failed" if failed else "ok"})
    agg = aggregate(pd.DataFrame(rows), spec)
    md = render_table(agg, spec, fmt="md", ranked={"a", "b", "dead"}, row_order=["a", "b"])
    lines = md.splitlines()
    header = next(line for line in lines if line.startswith("| method"))
    assert header.index(" 10") < header.index(" 2") < header.index(" one")
    body = [line.split(" |")[0] for line in lines if line.startswith("| ") and not line.startswith("| method")]
    assert body == ["| a", "| b", "| dead"]
    dead = next(line for line in lines if line.startswith("| dead"))
    assert dead.count("failed") == 3 and "5.000" not in dead  # every frame failed: flagged, not penalties
    a_row = next(line for line in lines if line.startswith("| a"))
    assert "3.000*" in a_row  # half its frames failed at budget 2: marked
    assert "some frames failed" in md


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


def test_strings_from_the_store_are_escaped_in_every_format_and_the_best_mark_is_added_after():
    spec = TableSpec(name="t", title="T <i>&</i>", rows="method", columns="split", metrics=("chamfer_cm",))
    row, column = "<img src=x onerror=alert(1)>", "a|b_%&"
    agg = aggregate(_scores({(row, column): [0.5], ("b", column): [0.9]}), spec)
    html_table = render_table(agg, spec, fmt="html")
    assert "<img" not in html_table and "&lt;img src=x onerror=alert(1)&gt;" in html_table
    assert "<b>0.500</b>" in html_table and "a|b_%&amp;" in html_table and "T &lt;i&gt;&amp;&lt;/i&gt;" in html_table
    md = render_table(agg, spec, fmt="md")
    assert "| &lt;img src=x onerror=alert(1)&gt; | **0.500** |" in md and r"a\|b_%&amp;" in md
    assert all(line.count(" | ") == 2 for line in md.splitlines() if line.startswith("| "))  # no cell split
    tex = render_table(agg, spec, fmt="tex")
    assert r"a|b\_\%\&" in tex and r"\textbf{0.500}" in tex


def test_where_filters_rows_and_higher_is_better_flips_the_best():
    spec = TableSpec(name="t", title="T", rows="method", columns="split", metrics=("iou",), where={"budget": "all"})
    scores = _scores({("a", "x"): [0.9], ("b", "x"): [0.7]}, metric="iou", higher=True)
    scores = pd.concat([scores, scores.assign(budget="one-per-sequence", value=0.1)])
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


def test_paired_table_shows_per_subject_differences_and_who_is_better():
    spec = TableSpec(name="p", title="P", rows="method", columns="split", metrics=("chamfer_cm", "iou"),
                     paired="ref")
    # subjects far apart, methods close: "a" is 0.1 worse than "ref" on every subject, "b" 0.2 better on two
    chamfer = _scores({("ref", "x"): [1.0, 2.0, 3.0, 4.0], ("a", "x"): [1.1, 2.1, 3.1, 4.1],
                       ("b", "x"): [0.8, 1.8, 3.5, 4.5]})
    iou = _scores({("ref", "x"): [0.5, 0.6, 0.7, 0.8], ("a", "x"): [0.6, 0.7, 0.8, 0.9],
                   ("b", "x"): [0.5, 0.6, 0.7, 0.8]}, metric="iou", higher=True)
    agg = aggregate(pd.concat([chamfer, iou]), spec).set_index(["row", "metric"])
    assert "ref" not in agg.index.get_level_values("row")  # the paired method's own row is left out
    a = agg.loc[("a", "chamfer_cm")]
    assert a["mean"] == pytest.approx(0.1) and a["lo"] == pytest.approx(0.1) and a["hi"] == pytest.approx(0.1)
    assert a["better"] == 0 and a["n"] == 4
    b = agg.loc[("b", "chamfer_cm")]  # -0.2, -0.2, +0.5, +0.5
    assert b["mean"] == pytest.approx(0.15) and b["better"] == 2 and b["lo"] < 0 < b["hi"]
    assert agg.loc[("a", "iou"), "better"] == 4 and agg.loc[("b", "iou"), "better"] == 0  # higher is better
    md = render_table(aggregate(pd.concat([chamfer, iou]), spec), spec, ranked={"a", "b"})
    assert "+0.100 [0.100, 0.100] 0/4" in md and "Differences from ref" in md
    # a subject the paired method lacks is left out of the differences
    agg3 = aggregate(pd.concat([chamfer[chamfer.subject != "s3"].query("method == 'ref'"),
                                chamfer.query("method != 'ref'")]), spec).set_index("row")
    assert agg3.loc["b", "n"] == 3 and agg3.loc["b", "mean"] == pytest.approx(0.1 / 3)
    assert aggregate(chamfer.query("method != 'ref'"), spec).empty  # nothing to pair with
    with pytest.raises(ValueError, match="paired: ref needs rows: method"):
        TableSpec(name="p", title="P", rows="budget", columns="split", metrics=("chamfer_cm",), paired="ref")


def test_budget_curve_has_one_point_per_budget_though_subjects_keep_different_frame_counts():
    from avatarbench.leaderboard.figures import budget_curve, budget_plot

    # two subjects: under "all" they keep 100 and 110 frames, under one-per-sequence 6 and 8
    frames = {("s0", "all"): 100, ("s1", "all"): 110, ("s0", "one-per-sequence"): 6, ("s1", "one-per-sequence"): 8}
    values = {("s0", "all"): [1.0, 3.0], ("s1", "all"): [4.0], ("s0", "one-per-sequence"): [5.0],
              ("s1", "one-per-sequence"): [7.0, 9.0]}
    rows = pd.DataFrame([{"method": "m", "subject": s, "budget": b, "split": "interpolation", "metric": "chamfer_cm",
                          "value": v, "cell": f"{s}-{b}"} for (s, b), vs in values.items() for v in vs])
    runs = pd.DataFrame([{"cell": f"{s}-{b}", "status": "ok", "n_fit_frames": n} for (s, b), n in frames.items()])
    spec = TableSpec("b", "B", "method", "budget", ("chamfer_cm",), {"split": "interpolation"}, plot="budget")
    curve = budget_curve(rows, runs, spec, "chamfer_cm").set_index("budget")
    assert len(curve) == 2
    assert curve.loc["all", "frames"] == 105 and curve.loc["all", "value"] == 3.0  # subjects' means 2 and 4
    assert curve.loc["one-per-sequence", "frames"] == 7 and curve.loc["one-per-sequence", "value"] == 6.5
    assert budget_plot(rows, runs, spec, "chamfer_cm").startswith(b"\x89PNG")
    with pytest.raises(ValueError, match="no scores of 'iou'"):
        budget_curve(rows, runs, spec, "iou")


def test_plots_draw_references_grey_and_dashed_methods_in_distinct_colours_and_the_legend_beside_the_axes():
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_hex

    from avatarbench.leaderboard.figures import PALETTE, budget_figure, line_styles

    methods = [f"method{i}" for i in range(10)]  # ten methods: more than the palette's eight colours
    references = ["body-lbs", "gt-oracle"]  # registered references: a sanity baseline and the oracle
    budgets = {"all": 100, "one-per-sequence": 6}
    rows = pd.DataFrame([{"method": m, "subject": "s0", "budget": b, "split": "interpolation", "metric": "chamfer_cm",
                          "value": 1.0 + i + (b == "all"), "cell": f"{m}-{b}"}
                         for i, m in enumerate(methods + references) for b in budgets])
    runs = pd.DataFrame([{"cell": f"{m}-{b}", "method": m, "method_name": m, "status": "ok", "n_fit_frames": n}
                         for m in methods + references for b, n in budgets.items()])
    spec = TableSpec("b", "B", "method", "budget", ("chamfer_cm",), {"split": "interpolation"}, plot="budget")
    fig = budget_figure(rows, runs, spec, "chamfer_cm")
    ax = fig.axes[0]
    lines = {line.get_label().lstrip("_"): line for line in ax.get_lines()}
    for name in references:
        assert lines[name].get_linestyle() == "--" and to_hex(lines[name].get_color()) == "#737373"
        assert name in [t.get_text() for t in ax.texts]  # labelled where the line ends ...
    legend = ax.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == methods  # ... and not in the legend
    looks = [(to_hex(lines[m].get_color()), lines[m].get_linestyle(), lines[m].get_marker()) for m in methods]
    assert len(set(looks)) == 10 and {c for c, _, _ in looks} == {c.lower() for c in PALETTE}
    fig.canvas.draw()
    box, axes_box = legend.get_window_extent(), ax.get_window_extent()
    assert box.x0 >= axes_box.x1  # the legend sits right of the axes: it covers no line
    plt.close(fig)
    assert line_styles(["a", "b"], references={"b"})["b"]["label"] == "_b"  # out of the legend


def test_a_value_far_beyond_the_others_stops_the_axis_and_not_the_other_lines():
    from avatarbench.leaderboard.figures import off_scale_limit

    # median 1.0: anything past 4.0 is off the scale; the axis tops 10% above the largest kept
    assert off_scale_limit([0.9, 1.0, 1.1, 22.0]) == pytest.approx(1.1 * 1.1)
    assert off_scale_limit([0.0, 0.9, 1.0, 1.1, 3.9]) is None  # within 4x of the median
    assert off_scale_limit([0.0, 0.0, 0.0, 5.0]) is None  # a zero median sets no scale
    assert off_scale_limit([np.nan, 1.0, 1.0, 9.0]) == pytest.approx(1.1)
    assert off_scale_limit([]) is None


def _descent_scores(with_seconds: bool) -> pd.DataFrame:
    rows = []  # no stored unit or direction: plots take them from the metrics' declarations
    for k in range(4):
        rows.append({"method": "lvd", "subject": "s0", "split": "test", "iteration": k,
                     "metric": "descent_vertex_error_cm", "value": 10.0 / (k + 1)})
        if with_seconds:
            rows.append({"method": "lvd", "subject": "s0", "split": "test", "iteration": k,
                         "metric": "descent_seconds", "value": 0.1 * k})
    return pd.DataFrame(rows)


def test_convergence_plot_adds_a_seconds_panel_when_the_table_has_seconds():
    import matplotlib.pyplot as plt

    from avatarbench.leaderboard.figures import convergence_figure, convergence_plot

    spec = TableSpec(name="c", title="C", rows="iteration", columns="method",
                     metrics=("descent_vertex_error_cm", "descent_seconds"),
                     where={"split": "test"}, plot="convergence")
    panels = []
    for with_seconds in (False, True):
        fig = convergence_figure(_descent_scores(with_seconds), spec)
        panels.append([ax.get_xlabel() for ax in fig.axes])
        plt.close(fig)
        assert convergence_plot(_descent_scores(with_seconds), spec)[:4] == b"\x89PNG"
    assert panels == [["iteration"], ["iteration", "seconds since the input arrived (mean)"]]
    with pytest.raises(ValueError, match="no per-iteration errors"):
        convergence_plot(_descent_scores(True).query("metric == 'descent_seconds'"), spec)


def test_a_table_may_show_reported_numbers_and_unknown_ones_are_named(tmp_path):
    from avatarbench.benchmarks.suite import SuiteError, load_suite

    text = ("name: t\ndataset: {name: synthetic-cape, preset: smoke}\nprotocol: lvd-v1\nmethods: [body-lbs]\n"
            "tables:\n  - {name: a, rows: method, columns: split, metrics: [v2s_recon_to_scan_mm], reported: %s}\n")
    (tmp_path / "ok.yaml").write_text(text % "lvd-table2")
    assert load_suite(tmp_path / "ok.yaml").tables[0].reported == "lvd-table2"
    (tmp_path / "bad.yaml").write_text(text % "lvd-table9")
    with pytest.raises(SuiteError, match="unknown reported table 'lvd-table9'"):
        load_suite(tmp_path / "bad.yaml")


def test_cells_scored_under_an_earlier_protocol_revision_are_left_out():
    from avatarbench.leaderboard.report import current_revision_runs
    from avatarbench.metrics.protocols import get_protocol

    now = get_protocol("metaavatar-cape-v1").revision
    assert now >= 2  # angle-weighted normals
    runs = pd.DataFrame({"cell": ["old", "legacy", "new", "lvd"],
                         "protocol": ["metaavatar-cape-v1", "metaavatar-cape-v1", "metaavatar-cape-v1", "lvd-v1"],
                         "protocol_revision": [1, None, now, 1]})
    kept, stale = current_revision_runs(runs)
    assert kept.cell.tolist() == ["new", "lvd"] and stale == {"metaavatar-cape-v1": 2}


def test_a_where_on_a_renamed_budget_or_the_old_descent_split_names_the_new_one():
    with pytest.raises(ValueError, match="where budget '1' is no budget \\(now named 'all'\\)"):
        TableSpec(name="t", title="T", rows="method", columns="split", metrics=("iou",), where={"budget": "1"})
    with pytest.raises(ValueError, match="descent rows are in split 'test'"):
        TableSpec(name="t", title="T", rows="iteration", columns="method", metrics=("descent_vertex_error_cm",),
                  where={"split": "descent"})
    with pytest.raises(ValueError, match="where split 'interp' is no split"):
        TableSpec(name="t", title="T", rows="method", columns="split", metrics=("iou",), where={"split": "interp"})
    assert TableSpec(name="t", title="T", rows="method", columns="split", metrics=("iou",),
                     where={"budget": "none", "split": "test"}).where == {"budget": "none", "split": "test"}
