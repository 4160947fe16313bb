"""The one report behind `avatarbench table`, `check` and the leaderboard site, on a hand-built
store whose table cells are worked out by hand."""
import contextlib
import hashlib
import io
import re

import pandas as pd
import pytest

from avatarbench.benchmarks.suite import SuiteError, load_suite, stored_suite
from avatarbench.leaderboard.report import ranked_methods, read_results, store_reports, suite_report
from avatarbench.leaderboard.site import build_site
from avatarbench.leaderboard.store import ResultsStore

SUITE = """
name: report-test
description: a hand-built store
dataset: {name: synthetic-cape, preset: smoke, seed: 0}
protocol: metaavatar-cape-v1
registration: {protocol: lvd-registration-v1}
methods: [gt-oracle, body-lbs, nearest-frame, ghost-method, lvd]
tables:
  - {name: main, title: Main, rows: method, columns: split, metrics: [chamfer_cm, iou]}
  - {name: timing, title: Fit time, source: timings, rows: method, columns: subject_cloth, metrics: [fit_s]}
  - {name: spread, title: Spread, rows: method, columns: stage, metrics: [iterations, converged], where: {split: test}}
"""
# a suite on the same data (its cells are this suite's cells too) and one on other data
SIBLING = SUITE.replace("name: report-test", "name: sibling")
OTHER = SUITE.replace("name: report-test", "name: other").replace("seed: 0}", "seed: 1}")


def _cli(*argv) -> tuple[int, str, str]:
    from avatarbench.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _run(method, subject, *, suite_text=SUITE, source="", protocol="metaavatar-cape-v1", revision=2, status="ok"):
    name = re.search(r"name: ([\w-]+)", suite_text).group(1)
    return {"method": method, "preset": "smoke", "subject": subject, "cloth_type": "longshort", "budget": "all",
            "seed": 0, "protocol": protocol, "protocol_revision": revision, "suite": name, "suite_source": source,
            "suite_text": suite_text, "suite_sha256": hashlib.sha256(suite_text.encode()).hexdigest(),
            "status": status, "error": None if status == "ok" else "RuntimeError: boom", "device": "cpu",
            "cpu": "Test CPU", "n_fit_frames": 4, "dataset_path": "", "started": "2024-01-01", "duration_s": 1.0}


def _scores(method, subject, values, *, status=None, **fields) -> pd.DataFrame:
    """Score rows: ``values`` maps (split, metric) to per-frame values. Each row stores the
    wrong direction and no unit: tables read both from the metrics' declarations."""
    rows = []
    for (split, metric), frames in values.items():
        for frame, value in enumerate(frames):
            failed = status is not None and status.get((split, metric, frame)) == "failed"
            rows.append({"method": method, "subject": subject, "cloth_type": "longshort", "budget": "all", "seed": 0,
                         "split": split, "stage": fields.get("stage", ""), "iteration": -1, "view": -1,
                         "action": "walk", "frame": frame, "metric": metric, "value": float(value),
                         "unit": "?", "higher_is_better": metric not in ("iou", "converged"),
                         "frame_status": "failed" if failed else "ok", "iou_method": None, "mesh_sha256": None})
    return pd.DataFrame(rows)


def _timings(fit_s: float) -> pd.DataFrame:
    return pd.DataFrame({"stage": ["fit", "predict"], "wall_s": [fit_s, 0.5], "cpu_s": [fit_s, 0.5],
                         "peak_memory_mb": [1.0, 1.0]})


NO_TIMINGS = pd.DataFrame(columns=["stage", "wall_s", "cpu_s", "peak_memory_mb"])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    suite_path = root / "report.yaml"
    suite_path.write_text(SUITE)
    source = str(suite_path.resolve())
    s = ResultsStore(root / "results")
    for subject in ("s1", "s2"):  # the oracle is best but not ranked
        s.write_cell(f"gt-{subject}", _run("gt-oracle", subject, source=source),
                     _scores("gt-oracle", subject, {("interpolation", "chamfer_cm"): [0.0],
                                                    ("extrapolation", "chamfer_cm"): [0.0],
                                                    ("interpolation", "iou"): [1.0]}), _timings(0.1))
    # body-lbs: s2 stored by the sibling suite on the same data
    s.write_cell("lbs-s1", _run("body-lbs", "s1", source=source),
                 _scores("body-lbs", "s1", {("interpolation", "chamfer_cm"): [1.0, 3.0],
                                            ("extrapolation", "chamfer_cm"): [2.0],
                                            ("interpolation", "iou"): [0.5, 0.7]}), _timings(2.0))
    s.write_cell("lbs-s2", _run("body-lbs", "s2", suite_text=SIBLING, source="elsewhere/sibling.yaml"),
                 _scores("body-lbs", "s2", {("interpolation", "chamfer_cm"): [4.0, 4.0],
                                            ("extrapolation", "chamfer_cm"): [2.0],
                                            ("interpolation", "iou"): [0.8]}), _timings(4.0))
    # left out: an earlier protocol revision, another dataset; counted: a failed cell
    s.write_cell("lbs-stale", _run("body-lbs", "s3", source=source, revision=1),
                 _scores("body-lbs", "s3", {("interpolation", "chamfer_cm"): [100.0]}), _timings(9.0))
    s.write_cell("lbs-other", _run("body-lbs", "s3", suite_text=OTHER, source="elsewhere/other.yaml"),
                 _scores("body-lbs", "s3", {("interpolation", "chamfer_cm"): [50.0]}), _timings(9.0))
    s.write_cell("lbs-failed", _run("body-lbs", "s4", source=source, status="failed"), _scores("x", "s4", {}),
                 NO_TIMINGS)
    s.write_cell("mlp-s1", _run("mlp", "s1", source=source),  # a method the suite no longer lists
                 _scores("mlp", "s1", {("interpolation", "chamfer_cm"): [0.01]}), _timings(1.0))
    # nearest-frame: one of s1's two extrapolation frames failed (penalty 10)
    s.write_cell("nf-s1", _run("nearest-frame", "s1", source=source),
                 _scores("nearest-frame", "s1", {("interpolation", "chamfer_cm"): [1.5],
                                                 ("extrapolation", "chamfer_cm"): [10.0, 1.0],
                                                 ("interpolation", "iou"): [0.9]},
                         status={("extrapolation", "chamfer_cm", 0): "failed"}), _timings(1.0))
    s.write_cell("nf-s2", _run("nearest-frame", "s2", source=source),
                 _scores("nearest-frame", "s2", {("interpolation", "chamfer_cm"): [2.5],
                                                 ("extrapolation", "chamfer_cm"): [1.0],
                                                 ("interpolation", "iou"): [0.7]}), _timings(1.0))
    # a method no registry knows (an uninstalled package): kept and ranked
    for subject, chamfer in (("s1", 1.0), ("s2", 1.4)):
        s.write_cell(f"ghost-{subject}", _run("ghost-method", subject, source=source),
                     _scores("ghost-method", subject, {("interpolation", "chamfer_cm"): [chamfer],
                                                       ("extrapolation", "chamfer_cm"): [3.0],
                                                       ("interpolation", "iou"): [0.6]}), _timings(3.0))
    # a registration: iterations are a mean, converged a share
    lvd = {"s1": {("test", "iterations"): [4, 6], ("test", "converged"): [1, 0]},
           "s2": {("test", "iterations"): [3], ("test", "converged"): [1]}}
    for subject, values in lvd.items():
        s.write_cell(f"lvd-{subject}", _run("lvd", subject, source=source, protocol="lvd-registration-v1", revision=1),
                     _scores("lvd", subject, values, stage="forward"), _timings(0.0).iloc[1:])
    return suite_path, root / "results"


def _cells(md: str, title: str) -> dict[tuple[str, str], str]:
    """A Markdown table's cells by (row, header), the interval left off."""
    block = md.split(f"**{title}**", 1)[1].strip().split("\n\n")[0].splitlines()
    headers = [h.strip() for h in block[0].strip("|").split("|")]
    out = {}
    for line in block[2:]:
        values = [v.strip() for v in line.strip("|").split("|")]
        out.update({(values[0], h): v.split(" [")[0] for h, v in zip(headers[1:], values[1:])})
    return out


def test_tables_hold_the_hand_computed_means_bold_and_notes(store):
    suite_path, results = store
    code, out, err = _cli("table", suite_path, "--results", results)
    assert code == 0, err
    main = _cells(out, "Main")
    rows = [line.split(" |")[0][2:] for line in out.split("**Main**")[1].split("\n\n")[1].splitlines()[2:]]
    assert rows == ["gt-oracle", "body-lbs", "nearest-frame", "ghost-method"]  # the suite's order; lvd has none
    expected = {  # frames averaged within a subject, then subjects
        ("gt-oracle", "chamfer_cm ↓ interpolation"): "0.000",  # best, but the oracle is not ranked
        ("body-lbs", "chamfer_cm ↓ interpolation"): "3.000",  # s1 (1+3)/2 = 2, s2 4: 3
        ("nearest-frame", "chamfer_cm ↓ interpolation"): "2.000",
        ("ghost-method", "chamfer_cm ↓ interpolation"): "**1.200",  # unknown method: ranked
        ("body-lbs", "chamfer_cm ↓ extrapolation"): "**2.000",
        ("nearest-frame", "chamfer_cm ↓ extrapolation"): "3.250*",  # s1 (10+1)/2, a failed frame; s2 1
        ("ghost-method", "chamfer_cm ↓ extrapolation"): "3.000",
        ("gt-oracle", "iou ↑ interpolation"): "1.000",
        ("body-lbs", "iou ↑ interpolation"): "0.700",  # s1 0.6, s2 0.8
        ("nearest-frame", "iou ↑ interpolation"): "**0.800",  # higher is better, as declared
        ("ghost-method", "iou ↑ interpolation"): "0.600",
        ("body-lbs", "iou ↑ extrapolation"): "",
        ("body-lbs", "n"): "2",
    }
    assert {k: main[k] for k in expected} == expected
    # what each row fits on: from the spec, "?" for a method this registry cannot load
    assert {row: main[(row, "fits on")] for row in rows} == {
        "gt-oracle": "ground truth", "body-lbs": "body model only", "nearest-frame": "registered meshes",
        "ghost-method": "?"}
    assert ("gt-oracle, nearest-frame fit on privileged inputs (the frames' registered clothed meshes, or the "
            "ground truth) that MetaAvatar, fitting on depth points, does not get") in out.split("**Fit time")[0]
    assert "some frames failed" in out
    timing = _cells(out, "Fit time (device: cpu; Test CPU)")  # the stale 9 s cell is left out
    assert timing[("body-lbs", "fit_s ↓ s1-longshort")] == "2.000"
    assert timing[("body-lbs", "fit_s ↓ s2-longshort")] == "4.000"
    spread = _cells(out, "Spread")
    assert spread[("lvd", "iterations ↓ forward")] == "**4.000"  # s1 mean 5, s2 3
    assert spread[("lvd", "converged ↑ forward")] == "**0.750"  # s1 a share of 0.5, s2 1
    assert "1 stored cells were scored under an earlier revision of metaavatar-cape-v1" in err
    assert "1 stored cells failed (body-lbs: 1)" in err
    assert "1 stored cells of this suite are not shown: the suite as it is now does not list their method" in err
    assert "method 'ghost-method' is not available here (unknown method 'ghost-method'" in err
    assert "tables keep its 2 stored cells as they are and rank them" in err


def test_the_cli_and_the_site_show_the_same_tables(store, tmp_path):
    suite_path, results = store
    report = suite_report(read_results(results), load_suite(suite_path))
    assert [t.spec.name for t in report.tables] == ["main", "timing", "spread"]
    for fmt in ("md", "tex", "html", "csv"):
        code, out, _ = _cli("table", suite_path, "--results", results, "--format", fmt)
        assert code == 0 and out == "".join(t.render(fmt) + "\n" for t in report.tables), fmt
    _, html_out, _ = _cli("table", suite_path, "--results", results, "--format", "html")
    page = build_site(results, tmp_path / "site", resolve_suite=stored_suite).read_text()
    page_suite = page.split("<h2>Suite report-test</h2>", 1)[1].split("<h2>", 1)[0]

    def tables(text):
        return re.findall(r'<table[^>]*class="dataframe results">.*?</table>', text, re.S)

    assert len(tables(html_out)) == 3 and tables(page_suite) == tables(html_out)
    assert "Note: method &#x27;ghost-method&#x27; is not available here" in page_suite
    # the site's report of the store is the CLI's: same runs, tables and notes
    reports = {r.suite.name: r for r in store_reports(read_results(results), stored_suite)}
    assert set(reports) == {"report-test", "sibling", "other"}
    site_report = reports["report-test"]
    assert site_report.notes == report.notes and site_report.runs.cell.tolist() == report.runs.cell.tolist()
    assert "lbs-s2" in report.runs.cell.tolist() and not {"lbs-stale", "lbs-other"} & set(report.runs.cell)
    assert reports["other"].runs.cell.tolist() == ["lbs-other"]  # its own data only


def test_check_names_stale_cells_and_unknown_methods(store):
    _, results = store
    code, out, err = _cli("check", "--results", results)
    assert code == 0 and "damaged:" not in out
    assert "earlier revision of metaavatar-cape-v1" in err and "'ghost-method' is not available here" in err


def test_an_unknown_method_keeps_the_ranking_its_runs_recorded():
    runs = pd.DataFrame({"method": ["ghost-method", "ghost-method", "ghost-oracle", "body-lbs", "gt-oracle"],
                         "ranked": [True, True, False, None, None]})
    ranked, notes = ranked_methods(runs)
    assert ranked == {"ghost-method", "body-lbs"}  # the registry decides for the methods it knows
    assert len(notes) == 2 and "keep its 1 stored cells as they are and do not rank them" in notes[1]


def test_an_undeclared_metric_in_a_suite_table_is_named(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(SUITE.replace("metrics: [chamfer_cm, iou]", "metrics: [chamfer_cm, chamfer_mm]"))
    with pytest.raises(SuiteError, match=r"bad.yaml: table 'main': undeclared metric 'chamfer_mm'; declared"):
        load_suite(bad)


def test_cells_under_renamed_budgets_are_left_out_with_a_note_and_an_unreadable_suite_is_skipped(tmp_path):
    s = ResultsStore(tmp_path / "results")
    for key, budget, value in (("new", "all", 1.0), ("old", "1", 7.0)):
        s.write_cell(key, {**_run("body-lbs", "s1"), "budget": budget},
                     _scores("body-lbs", "s1", {("interpolation", "chamfer_cm"): [value]}).assign(budget=budget),
                     _timings(1.0))
    old_suite = SUITE.replace("name: report-test", "name: old").replace("protocol: metaavatar", "budgets: [1]\n"
                                                                         "protocol: metaavatar")
    s.write_cell("old-suite", {**_run("body-lbs", "s2", suite_text=old_suite, source="gone/old.yaml"), "budget": "1"},
                 _scores("body-lbs", "s2", {("interpolation", "chamfer_cm"): [9.0]}).assign(budget="1"), _timings(1.0))
    results = read_results(tmp_path / "results")
    report = suite_report(results, load_suite_text_of(SUITE))
    main = report.tables[0].aggregated
    assert main[(main.row == "body-lbs") & (main.metric == "chamfer_cm")]["mean"].tolist() == [1.0]
    # both budget-1 cells (this suite's, and the old suite's on the same data)
    assert any("budget names of an earlier version" in n and n.startswith("2 stored") for n in report.notes)
    skipped: list[str] = []
    names = [r.suite.name for r in store_reports(results, stored_suite, skipped)]
    assert names == ["report-test"] and len(skipped) == 1 and "'1' is now named 'all'" in skipped[0]


def load_suite_text_of(text):
    from avatarbench.benchmarks.suite import load_suite_text

    return load_suite_text(text, "test")


def test_fit_time_puts_each_rows_median_fitting_seconds_beside_its_scores(store, tmp_path):
    _, results = store
    path = tmp_path / "report.yaml"
    path.write_text(SUITE.replace("metrics: [chamfer_cm, iou]}", "metrics: [chamfer_cm, iou], fit_time: true}"))
    report = suite_report(read_results(results), load_suite(path))
    main = _cells(report.tables[0].render(), "Main")
    # body-lbs: cells of 2 s and 4 s (the stale 9 s cell is not the suite's); nearest-frame 1 s and 1 s
    assert {row: main[(row, "fit s")] for row in ("gt-oracle", "body-lbs", "nearest-frame", "ghost-method")} == {
        "gt-oracle": "0.1", "body-lbs": "3.0", "nearest-frame": "1.0", "ghost-method": "3.0"}
    headers = report.tables[0].render().split("**Main**")[1].strip().splitlines()[0]
    assert headers.rstrip(" |").endswith("fit s | n")  # beside the scores, n still last
    path.write_text(SUITE.replace("source: timings, rows: method", "source: timings, fit_time: true, rows: method"))
    with pytest.raises(SuiteError, match="fit_time: true needs rows: method on scores"):
        load_suite(path)


def test_the_fit_time_note_names_the_learned_rows_outside_the_compute_policys_band():
    from avatarbench.benchmarks.suite import load_suite, suite_entries
    from avatarbench.leaderboard.report import fit_time_note

    seconds = {"a": 10.0, "b": 11.0, "c": 12.0, "slow": 14.5, "fast": 7.9, "oracle": 0.1}
    # median of a, b, c, slow, fast is 11 s: the band is 8.8-13.2 s
    note = fit_time_note(seconds, {"a", "b", "c", "slow", "fast"})
    assert "median 11.0 s; outside it: fast 7.9 s (0.72x), slow 14.5 s (1.32x)" in note
    assert "oracle" not in note  # not a learned row: no schedule to hold
    assert fit_time_note(seconds, {"a", "b", "c"}).endswith("span 10.0-12.0 s, within 20% of their median 11.0 s")
    assert fit_time_note(seconds, {"a", "missing"}) is None  # one timed row: nothing to compare
    # the rows held to it: the learned methods at their presets' own schedule, not the references
    entries = {e.label: e for e in suite_entries(load_suite("metaavatar-compute"))}
    held = {label for label, e in entries.items() if e.scheduled and e.compute == 1}
    assert held == {"metaavatar (compute=1)", "siren (compute=1)", "posenc (compute=1)", "mlp (compute=1)",
                    "nasa (compute=1)", "leap (compute=1)", "scanimate (compute=1)", "snarf (compute=1)"}
    assert entries["gt-remeshed"].scheduled is False


def test_the_compute_plot_draws_each_entry_at_its_fitting_seconds_one_line_per_method():
    import matplotlib.pyplot as plt

    from avatarbench.leaderboard.figures import compute_curve, compute_figure, compute_plot, table_plots
    from avatarbench.leaderboard.table_spec import TableSpec

    labels = ["nasa (compute=1)", "nasa (compute=2)", "leap", "body-lbs"]
    agg = pd.DataFrame({"row": labels * 2, "column": ["interpolation"] * 4 + ["extrapolation"] * 4,
                        "metric": "chamfer_cm", "mean": [3.0, 2.0, 1.5, 4.0, 3.5, 2.5, 1.8, 4.2]})
    runs = pd.DataFrame({"cell": list("abcd"), "method": labels, "method_name": ["nasa", "nasa", "leap", "body-lbs"]})
    seconds = {"nasa (compute=1)": 10.0, "nasa (compute=2)": 20.0, "leap": 30.0}  # body-lbs: not timed
    curve = compute_curve(agg, runs, seconds, "chamfer_cm", "interpolation")
    assert curve[["method", "seconds", "value"]].values.tolist() == [["nasa", 10.0, 3.0], ["nasa", 20.0, 2.0],
                                                                      ["leap", 30.0, 1.5]]
    spec = TableSpec(name="q", title="Q", rows="method", columns="split", metrics=("chamfer_cm",), plot="compute")
    rows = pd.DataFrame({"metric": ["chamfer_cm"]})  # non-empty: the plot reads the aggregated table
    plots = table_plots(spec, rows, runs, aggregated=agg, fit_seconds=seconds)
    assert [name for name, _ in plots] == ["q-chamfer_cm-interpolation", "q-chamfer_cm-extrapolation"]
    assert all(png.startswith(b"\x89PNG") for _, png in plots)
    assert table_plots(spec, rows, runs, aggregated=agg, fit_seconds={}) == []  # nothing timed: no plot
    fig = compute_figure(agg, runs, seconds, spec, "chamfer_cm", "interpolation")
    ax = fig.axes[0]
    level, = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert list(level.get_ydata()) == [4.0, 4.0] and [t.get_text() for t in ax.texts] == ["body-lbs"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["nasa", "leap"]  # the reference is a level
    plt.close(fig)
    ordered = compute_figure(agg, runs, seconds, spec, "chamfer_cm", "interpolation",
                             row_order=["leap", "nasa (compute=2)", "nasa (compute=1)"])
    assert [t.get_text() for t in ordered.axes[0].get_legend().get_texts()] == ["leap", "nasa"]  # the table's order
    ordered.canvas.draw()
    labels = [t.get_text() for t in ordered.axes[0].get_xticklabels() if t.get_text()]
    assert labels and all(re.fullmatch(r"\d+(\.\d+)?", t) for t in labels)  # 10, 20, 50: no 10^1, 2x10^1
    assert ordered.axes[0].get_yscale() == "linear"  # 1.5-3 cm: one decade is not spanned
    plt.close(ordered)
    # one method 20x behind the others: the distances go on a log axis, with plain ticks
    far = agg.assign(mean=[30.0 if row == "leap" else mean for row, mean in zip(agg["row"], agg["mean"])])
    wide = compute_figure(far, runs, seconds, spec, "chamfer_cm", "interpolation")
    wide.canvas.draw()
    assert wide.axes[0].get_yscale() == "log"
    ticks = [t.get_text() for t in wide.axes[0].get_yticklabels() if t.get_text()]
    assert ticks and all(re.fullmatch(r"\d+(\.\d+)?", t) for t in ticks)
    plt.close(wide)
    with pytest.raises(ValueError, match="no 'chamfer_cm' values with fitting seconds"):
        compute_plot(agg, runs, {}, spec, "chamfer_cm", "interpolation")
