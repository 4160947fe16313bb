import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from avatarbench.benchmarks.runner import expand_cells, run_suite
from avatarbench.benchmarks.suite import SuiteError, load_suite
from avatarbench.leaderboard.store import ResultsStore
from avatarbench.methods.registry import MethodNotFound, get_method, method_table
from tests.benchmarks.conftest import write_suite

pytestmark = pytest.mark.slow  # runs real pipelines end to end; `pytest -m "not slow"` skips it

BASELINES = ["gt-oracle", "body-lbs", "nearest-frame"]


def _env(plugin_path=None):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    if plugin_path:
        env["PYTHONPATH"] = f"{plugin_path}{os.pathsep}{env.get('PYTHONPATH', '')}"
    return env


def _means(results) -> pd.DataFrame:
    s = ResultsStore(results).read("scores")
    return s[s.budget == "all"].groupby(["method", "metric"])["value"].mean().unstack()


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    suite = load_suite(write_suite(root, BASELINES))
    summary = run_suite(suite, results_dir=root / "results", data_dir=root / "data", progress=False)
    return suite, root, summary


def test_smoke_run_scores_the_reference_baselines(smoke_run):
    suite, root, summary = smoke_run
    assert summary.failed == 0 and summary.ran == summary.total == 3 * 2  # 3 methods x 1 subject x 2 budgets
    m = _means(root / "results")
    assert m.loc["gt-oracle", "chamfer_cm"] == 0.0 and m.loc["gt-oracle", "iou"] == pytest.approx(1.0)
    assert m.loc["body-lbs", "chamfer_cm"] > 0.3  # clothing is 3-30 mm thick
    assert m.loc["body-lbs", "iou"] < m.loc["gt-oracle", "iou"]
    assert m.loc["nearest-frame", "chamfer_cm"] < m.loc["body-lbs", "chamfer_cm"]
    runs = ResultsStore(root / "results").read("runs")
    assert set(runs.status) == {"ok"} and runs.cell.is_unique
    for col in ("package_version", "python", "torch", "cpu", "hostname", "dataset_version", "protocol", "started"):
        assert runs[col].notna().all(), col
    import json
    from importlib.metadata import version

    versions = json.loads(runs.versions.iloc[0])  # everything that can change a score
    for name in ("numpy", "scipy", "torch", "libigl", "manifold3d", "embreex", "trimesh", "anny", "mujoco"):
        assert versions[name] == version(name), name
    timings = ResultsStore(root / "results").read("timings")
    assert set(timings.stage) == {"fit", "predict"} and (timings.wall_s >= 0).all()
    scores = ResultsStore(root / "results").read("scores")
    assert scores.mesh_sha256.notna().all() and set(scores.split) == {"interpolation", "extrapolation"}


def test_rerun_skips_finished_cells_and_overwrite_reruns(smoke_run):
    suite, root, _ = smoke_run
    again = run_suite(suite, results_dir=root / "results", data_dir=root / "data", progress=False)
    assert again.ran == 0 and again.skipped == again.total
    redo = run_suite(suite, results_dir=root / "results", data_dir=root / "data", progress=False,
                     methods=["body-lbs"], overwrite=True)
    assert redo.ran == 2
    assert ResultsStore(root / "results").read("runs").cell.is_unique


def test_the_harness_never_hands_test_frames_to_fit(plugin_path, smoke_run, tmp_path):
    """A method that logs every frame `prepare` and `fit` receive: none is a frame the harness
    queries (interpolation or extrapolation of a test subject), and `prepare` sees only
    training subjects."""
    import json

    from avatarbench.datasets.synthetic import SyntheticCape, synthesize

    _, root, _ = smoke_run
    log = tmp_path / "frames.jsonl"
    suite_path = write_suite(tmp_path, ["recorder"])
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "run", str(suite_path), "--results",
                        str(tmp_path / "res"), "--data-dir", str(root / "data"), "--quiet"],
                       env={**_env(plugin_path), "ABPLUGIN_FRAME_LOG": str(log)}, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    seen = [json.loads(line) for line in log.read_text().splitlines()]
    suite = load_suite(suite_path)
    ds = suite.dataset
    data = SyntheticCape(synthesize(ds["preset"], seed=ds["seed"], data_dir=root / "data", overrides=ds["overrides"],
                                    progress=False))
    queried = {(r.subject, r.cloth_type, r.action, r.index) for subject in data.splits["test_subjects"]
               for split in suite.eval_splits for r in data.split_frames(subject, split)}
    fit = {tuple(f[1:]) for f in seen if f[0] == "fit"}
    prepare = {tuple(f[1:]) for f in seen if f[0] == "prepare"}
    assert fit and prepare and queried
    assert not fit & queried and not prepare & queried
    assert {f[0] for f in prepare} <= set(data.splits["train_subjects"])


def test_jobs_2_gives_the_same_scores_as_jobs_1(smoke_run, tmp_path):
    suite, root, _ = smoke_run
    run_suite(suite, results_dir=tmp_path / "par", data_dir=root / "data", progress=False, jobs=2)
    key = ["method", "budget", "split", "action", "frame", "metric"]
    a = ResultsStore(root / "results").read("scores").sort_values(key).reset_index(drop=True)
    b = ResultsStore(tmp_path / "par").read("scores").sort_values(key).reset_index(drop=True)
    pd.testing.assert_frame_equal(a[key + ["value"]], b[key + ["value"]])


def test_a_killed_run_resumes_without_losing_or_duplicating_cells(smoke_run, tmp_path):
    _, root, _ = smoke_run
    suite_path = write_suite(tmp_path, BASELINES)
    cmd = [sys.executable, "-m", "avatarbench.cli", "run", str(suite_path), "--results", str(tmp_path / "res"),
           "--data-dir", str(root / "data"), "--quiet"]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs_dir = tmp_path / "res" / "runs"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(runs_dir.glob("*.parquet"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list(runs_dir.glob("*.parquet")))
    assert 2 <= done_before < 6, "the run should have been killed part-way"
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"{6 - done_before} run, {done_before} already stored" in r.stderr
    store = ResultsStore(tmp_path / "res")
    runs = store.read("runs")
    assert len(runs) == 6 and runs.cell.is_unique and set(runs.status) == {"ok"}
    scores = store.read("scores")
    assert not scores.duplicated(["cell", "split", "action", "frame", "metric"]).any()
    assert not list((tmp_path / "res").rglob("*.tmp"))


def test_third_party_method_via_entry_point_and_a_failing_method(plugin_path, smoke_run, tmp_path):
    _, root, _ = smoke_run
    assert method_table()["shifted-body"] == "abplugin:ShiftedBody"
    assert get_method("shifted-body").spec.title == "Body shifted 1 cm"
    suite_path = write_suite(tmp_path, ["body-lbs", "shifted-body", "broken"])
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "run", str(suite_path), "--results", str(tmp_path / "res"),
                        "--data-dir", str(root / "data"), "--quiet"], env=_env(plugin_path), capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 1  # some cell failed
    assert "2 failed" in r.stderr
    listing = r.stderr[r.stderr.index("failed cells (2"):].splitlines()[1:]
    assert len(listing) == 2 and all(line.strip().startswith("broken ") and "[cell " in line
                                     and line.endswith("RuntimeError: this method is broken on purpose")
                                     for line in listing), listing
    assert "Warp" not in r.stdout and "initialized" not in r.stdout  # stdout holds only the tables
    runs = ResultsStore(tmp_path / "res").read("runs")
    status = runs.groupby("method").status.agg(set)
    assert status["broken"] == {"failed"} and status["body-lbs"] == {"ok"} and status["shifted-body"] == {"ok"}
    assert runs[runs.method == "broken"].error.str.contains("broken on purpose").all()
    m = _means(tmp_path / "res")
    # the 1 cm shift shows up as about 1 cm of Chamfer on top of the body's
    assert m.loc["shifted-body", "chamfer_cm"] > m.loc["body-lbs", "chamfer_cm"]
    assert "| shifted-body |" in r.stdout


def test_bad_suites_and_methods_give_clear_errors(tmp_path):
    with pytest.raises(SuiteError, match="unknown suite 'nope'; shipped: ci, lvd-image, lvd-registration, "
                                         "lvd-registration-turned, metaavatar, metaavatar-cape, metaavatar-compute, "
                                         "metaavatar-cpu, smoke"):
        load_suite("nope")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nprotocol: occnet-v1\nmethods: [body-lbs]\ndataset: {name: synthetic-cape}\ncolour: red\n")
    with pytest.raises(SuiteError, match=r"bad.yaml: unknown key\(s\) \['colour'\]"):
        load_suite(bad)
    bad.write_text("name: x\nprotocol: cape-2\nmethods: [body-lbs]\ndataset: {name: synthetic-cape}\n")
    with pytest.raises(SuiteError, match="unknown protocol 'cape-2'"):
        load_suite(bad)
    bad.write_text("name: [unclosed\n")
    with pytest.raises(SuiteError, match="invalid YAML"):
        load_suite(bad)
    bad.write_text("name: x\nprotocol: occnet-v1\nmethods: [body-lbs]\n")
    with pytest.raises(SuiteError, match="missing required key 'dataset'"):
        load_suite(bad)
    bad.write_text("name: x\nmethods: [body-lbs]\ndataset: {name: synthetic-cape}\nregistration: {stride: 2}\n")
    with pytest.raises(SuiteError, match=r"unknown registration key\(s\) \['stride'\]"):
        load_suite(bad)
    bad.write_text("name: x\nmethods: [body-lbs]\ndataset: {name: synthetic-cape}\nregistration: {protocol: lvd-v1}\n")
    with pytest.raises(SuiteError, match="does not score body fits"):
        load_suite(bad)
    bad.write_text("name: x\nmethods: [body-lbs]\ndataset: {name: synthetic-cape}\n")
    no_protocol = load_suite(bad)  # a registration-only suite needs none; an avatar method does

    class _Data:
        splits = {"test_subjects": ["s"]}
        manifest = {"version": "v"}

        def subject(self, _):
            return {"cloth_types": ["c"]}

    with pytest.raises(SuiteError, match="'body-lbs' needs the suite's protocol"):
        expand_cells(no_protocol, _Data())
    base = "name: x\nprotocol: occnet-v1\ndataset: {name: synthetic-cape}\n"
    bad.write_text(base + "methods: [{name: body-lbs, prest: smoke}]\n")
    with pytest.raises(SuiteError, match=r"method 'body-lbs': unknown key\(s\) \['prest'\]; known: name, preset, params"):
        load_suite(bad)
    bad.write_text(base + "methods: [body-lbs]\ntables: [{name: t, metircs: [iou]}]\n")
    with pytest.raises(SuiteError, match=r"table 't': unknown key\(s\) \['metircs'\]; known: name, title"):
        load_suite(bad)
    bad.write_text(base + "methods: [body-lbs]\ntables: [{name: t, title: T}]\n")
    with pytest.raises(SuiteError, match="table 't': missing required key 'metrics'"):
        load_suite(bad)
    bad.write_text(base + "methods: [body-lbs]\ntables: [{name: t, rows: methd, metrics: [iou]}]\n")
    with pytest.raises(SuiteError, match=r"table 't': rows names unknown field\(s\) \['methd'\]; fields: method"):
        load_suite(bad)
    bad.write_text(base + "methods: [body-lbs]\ntables: [{name: t, metrics: [iou], paired: nasa}]\n")
    with pytest.raises(SuiteError, match=r"table 't': paired method 'nasa' is not one of the suite's methods \(body-lbs\)"):
        load_suite(bad)
    with pytest.raises(MethodNotFound, match=r"unknown method 'metaavatar-v9' \(did you mean 'metaavatar'\?\); known"):
        get_method("metaavatar-v9")
    with pytest.raises(MethodNotFound, match="unknown method 'zzzz'; known: "):  # nothing close: no guess
        get_method("zzzz")
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "run", str(tmp_path / "missing.yaml")],
                       capture_output=True, text=True, env=_env())
    assert r.returncode == 2 and "missing.yaml: no such suite file" in r.stderr


def test_listing_methods_imports_no_torch():
    code = "import sys; from avatarbench.cli import main; main(['methods']); print('TORCH', 'torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env())
    assert r.returncode == 0, r.stderr
    assert "body-lbs" in r.stdout and "gt-oracle" in r.stdout and "(not ranked)" in r.stdout
    assert "TORCH False" in r.stdout


def test_expand_cells_keys_are_stable_and_distinct(smoke_run):
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize

    suite, root, _ = smoke_run
    ds = suite.dataset
    data = SyntheticCape(synthesize(ds["preset"], seed=ds["seed"], data_dir=root / "data", overrides=ds["overrides"], progress=False))
    a, b = expand_cells(suite, data), expand_cells(suite, data)
    assert [c.key for c in a] == [c.key for c in b]
    assert len({c.key for c in a}) == len(a)
    with pytest.raises(ValueError, match="not in suite"):
        expand_cells(suite, data, ["shifted-body"])


def test_eval_frame_stride_scores_every_kth_frame_of_each_split(smoke_run, tmp_path):
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize

    _, root, _ = smoke_run
    path = write_suite(tmp_path, ["body-lbs"])
    path.write_text(path.read_text() + "eval_frame_stride: 2\n")
    strided = load_suite(path)
    run_suite(strided, results_dir=tmp_path / "res", data_dir=root / "data", progress=False)
    ds = strided.dataset
    data = SyntheticCape(synthesize(ds["preset"], seed=ds["seed"], data_dir=root / "data", overrides=ds["overrides"],
                                    progress=False))
    scores = ResultsStore(tmp_path / "res").read("scores")
    subject = data.splits["test_subjects"][0]
    for split in strided.eval_splits:
        refs = list(data.split_frames(subject, split))
        assert len(refs) >= 2
        got = scores[(scores.split == split) & (scores.budget == "all") & (scores.metric == "chamfer_cm")]
        assert sorted(zip(got.action, got.frame)) == sorted((r.action, r.index) for r in refs[::2])
    # a strided cell is not the cell of every frame
    (tmp_path / "whole").mkdir()
    whole = load_suite(write_suite(tmp_path / "whole", ["body-lbs"]))
    assert {c.key for c in expand_cells(strided, data)}.isdisjoint(c.key for c in expand_cells(whole, data))
    # a lost scores file of a strided cell is rebuilt from the same frames
    from avatarbench.benchmarks.rescore import rescore

    key = ["cell", "split", "action", "frame", "metric"]
    before = scores.sort_values(key).reset_index(drop=True)
    for lost in (tmp_path / "res" / "scores").glob("*.parquet"):
        lost.unlink()
    assert rescore(tmp_path / "res") == len(expand_cells(strided, data))  # every cell, both budgets
    after = ResultsStore(tmp_path / "res").read("scores").sort_values(key).reset_index(drop=True)
    pd.testing.assert_frame_equal(before[key + ["value", "mesh_sha256"]], after[key + ["value", "mesh_sha256"]])
    path.write_text(path.read_text().replace("eval_frame_stride: 2", "eval_frame_stride: 0"))
    with pytest.raises(SuiteError, match="eval_frame_stride must be a positive integer, got 0"):
        load_suite(path)


def test_rescore_recomputes_from_stored_meshes(smoke_run, tmp_path):
    import shutil

    from avatarbench.benchmarks.rescore import rescore
    from avatarbench.leaderboard.store import StoreError

    _, root, _ = smoke_run
    res = tmp_path / "res"
    shutil.copytree(root / "results", res)
    before = ResultsStore(res).read("scores").sort_values(["cell", "split", "action", "frame", "metric"])
    assert rescore(res) == 6
    after = ResultsStore(res).read("scores").sort_values(["cell", "split", "action", "frame", "metric"])
    assert len(before) == len(after)
    assert (before["value"].to_numpy() == after["value"].to_numpy()).all()  # exact: meshes are stored in float64
    assert rescore(res, protocol="lvd-v1") == 6
    scores = ResultsStore(res).read("scores")
    lvd = scores[scores.metric == "v2v_recon_to_scan_mm"]
    assert set(lvd.method) == {"gt-oracle", "body-lbs", "nearest-frame"}
    assert lvd[lvd.method == "gt-oracle"].value.max() == 0.0
    assert lvd[lvd.method == "body-lbs"].value.mean() > 3.0  # millimetres of clothing
    runs = ResultsStore(res).read("runs")
    assert len(runs) == 12 and set(runs.protocol) == {"metaavatar-cape-v1", "lvd-v1"}
    victim = next((res / "meshes").rglob("*.npz"))
    victim.write_bytes(victim.read_bytes()[:-10])
    with pytest.raises(StoreError, match="sha256 differs"):
        rescore(res)


def _cli(*argv) -> tuple[int, str, str]:
    """Run the avatarbench command in this process: exit code, stdout, stderr."""
    import contextlib
    import io

    from avatarbench.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _copy_results(smoke_run, tmp_path):
    import shutil

    _, root, _ = smoke_run
    shutil.copytree(root / "results", tmp_path / "res")
    return tmp_path / "res"


def test_a_damaged_cell_is_listed_skipped_by_tables_and_run_again(smoke_run, tmp_path, capsys):
    suite, root, _ = smoke_run
    res = _copy_results(smoke_run, tmp_path)
    assert _cli("check", "--results", res)[0] == 0
    runs = ResultsStore(res).read("runs")
    # a cell the main table (budget all) does not show, so every method still has a row there
    victim = res / "scores" / f"{sorted(runs[runs.budget == 'one-per-sequence'].cell)[0]}.parquet"
    victim.write_bytes(victim.read_bytes()[:200])
    code, out, err = _cli("check", "--results", res)
    assert code == 1 and out.count("damaged:") == 1 and victim.name in out and "5 ok" in err
    code, out, err = _cli("table", root / "tiny.yaml", "--results", res)
    assert code == 0 and "| gt-oracle |" in out and "| body-lbs |" in out  # the rest still print
    assert err.count("skipping a damaged cell") == 1 and victim.name in err and "avatarbench run" in err
    summary = run_suite(suite, results_dir=res, data_dir=root / "data", progress=False)
    assert summary.ran == 1 and summary.skipped == 5 and len(summary.repaired) == 1
    assert victim.name in summary.repaired[0][1] and "re-running damaged cell" in capsys.readouterr().err
    assert _cli("check", "--results", res)[0] == 0
    before = ResultsStore(root / "results").read("scores").sort_values(["cell", "split", "action", "frame", "metric"])
    after = ResultsStore(res).read("scores").sort_values(["cell", "split", "action", "frame", "metric"])
    assert (before["value"].to_numpy() == after["value"].to_numpy()).all()


def test_rescore_rebuilds_lost_scores_and_names_missing_meshes(smoke_run, tmp_path):
    from avatarbench.benchmarks.rescore import RescoreError, rescore

    _, root, _ = smoke_run
    res = _copy_results(smoke_run, tmp_path)
    key = ["cell", "split", "action", "frame", "metric"]
    before = ResultsStore(res).read("scores").sort_values(key).reset_index(drop=True)
    lost = sorted((res / "scores").glob("*.parquet"))[0]
    lost.unlink()
    assert rescore(res) == 6  # the lost file is rebuilt from the dataset's frames and the meshes
    after = ResultsStore(res).read("scores").sort_values(key).reset_index(drop=True)
    pd.testing.assert_frame_equal(before[key + ["value", "mesh_sha256"]], after[key + ["value", "mesh_sha256"]])
    gone = sorted((res / "meshes" / lost.stem).glob("*.npz"))[0]
    gone.unlink()
    with pytest.raises(RescoreError, match=f"rescored 5 cells; 1 could not be: cell {lost.stem}.*1 stored "
                                           f"prediction\\(s\\) missing, e.g. .*{gone.name}"):
        rescore(res)
    code, _, err = _cli("rescore", "--results", res)
    assert code == 1 and gone.name in err and "rescored 6" not in err


def test_tables_from_a_relative_suite_path_work_anywhere_and_report_an_edited_suite(smoke_run, tmp_path,
                                                                                    monkeypatch):
    _, root, _ = smoke_run
    work = tmp_path / "work"
    work.mkdir()
    write_suite(work, BASELINES)
    monkeypatch.chdir(work)
    code, _, _ = _cli("run", "tiny.yaml", "--results", tmp_path / "res", "--data-dir", root / "data", "--quiet")
    assert code == 0
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    code, out, err = _cli("table", "tiny.yaml", "--results", tmp_path / "res")
    assert code == 0 and "| nearest-frame |" in out, err
    site = tmp_path / "site"
    assert _cli("leaderboard", "--results", tmp_path / "res", "--out", site)[0] == 0
    assert "nearest-frame" in (site / "index.html").read_text()
    # the file edited since the run: a note; the table columns follow the suite's budget order
    (work / "tiny.yaml").write_text((work / "tiny.yaml").read_text().replace("budgets: [all, one-per-sequence]", "budgets: [one-per-sequence, all]")
                                    .replace("columns: split", "columns: budget").replace(', where: {budget: all}', ""))
    monkeypatch.chdir(work)
    code, out, err = _cli("table", "tiny.yaml", "--results", tmp_path / "res")
    assert code == 0 and "changed since 6 of its stored runs" in err
    header = next(line for line in out.splitlines() if line.startswith("| method"))
    assert header.index("chamfer_cm ↓ one-per-sequence") < header.index("chamfer_cm ↓ all ")


def test_reported_numbers_are_labelled_and_complete():
    from avatarbench.leaderboard.reported import render_reported, reported_table, reported_tables

    assert set(reported_tables()) == {"lvd-table1", "lvd-table2", "lvd-table3", "metaavatar-finetune-hours"}
    t1 = reported_table("lvd-table1")
    assert t1.shape == (8, 10) and t1.loc["LVD", "V2S avg"] == 37.87
    # the paper's averages are the means of its four views, to its rounding, except PIFu's
    # printed V2V average (47.18), which is 0.09 below the mean of its views
    views = t1[[c for c in t1.columns if c.startswith("V2V ") and "avg" not in c]]
    gap = abs(views.mean(axis=1) - t1["V2V avg"])
    assert (gap.drop("PIFu") < 0.015).all() and 0.05 < gap["PIFu"] < 0.1
    assert reported_table("metaavatar-finetune-hours").shape == (10, 1)
    md = render_reported("lvd-table2")
    assert md.startswith("**Reported in the paper: LVD") and "| SMPL+D LVD | 2.60 |" in md
    with pytest.raises(KeyError, match="unknown reported table"):
        reported_table("table9")


def test_prepare_runs_once_on_training_subjects_and_its_checkpoint_is_reused(plugin_path, smoke_run, tmp_path, monkeypatch):
    _, root, _ = smoke_run
    log = tmp_path / "prepare.log"
    monkeypatch.setenv("ABPLUGIN_PREPARE_LOG", str(log))
    suite = load_suite(write_suite(tmp_path, ["body-lbs", "mean-offset"]))
    first = run_suite(suite, results_dir=tmp_path / "res", data_dir=root / "data", progress=False)
    assert first.failed == 0
    calls = log.read_text().splitlines()
    assert len(calls) == 1  # two budgets, one cross-subject training
    n_subjects, n_frames = map(int, calls[0].split())
    assert n_subjects == 2 and n_frames > 10  # the two training subjects, all their frames
    assert len(list((tmp_path / "res" / "checkpoints").glob("mean-offset-*.pt"))) == 1
    before = _means(tmp_path / "res")
    stages = ResultsStore(tmp_path / "res").read("timings").groupby("cell").stage.agg(set)
    assert sorted(map(sorted, stages[stages.map(lambda s: "fit" in s and len(s) == 3)])) == \
        [["fit", "load-checkpoint", "predict"], ["fit", "predict", "prepare"]]
    again = run_suite(suite, results_dir=tmp_path / "res", data_dir=root / "data", progress=False, overwrite=True)
    assert again.ran == 4 and len(log.read_text().splitlines()) == 1  # loaded, not retrained
    after = _means(tmp_path / "res")
    pd.testing.assert_frame_equal(before, after)
    # wearing the mean clothing offset beats the bare body
    assert after.loc["mean-offset", "chamfer_cm"] < after.loc["body-lbs", "chamfer_cm"]
    timings = ResultsStore(tmp_path / "res").read("timings")
    assert "prepare" not in set(timings.stage) and "load-checkpoint" in set(timings.stage)
    runs = ResultsStore(tmp_path / "res").read("runs")
    assert runs.method_version.notna().all()
    # a truncated checkpoint, then one that carries a pickled callable under a matching digest:
    # each is refused with a warning, the cell trains again, and the scores stay the same
    from avatarbench.methods.checkpoint import CheckpointWarning, digest_path
    from tests.methods.test_checkpoint import _trap_bytes

    checkpoint, = (tmp_path / "res" / "checkpoints").glob("mean-offset-*.pt")
    marker = tmp_path / "ran"
    for damaged, digest_too in ((checkpoint.read_bytes()[:20], False), (_trap_bytes(marker), True)):
        checkpoint.write_bytes(damaged)
        if digest_too:
            digest_path(checkpoint).write_text(hashlib.sha256(damaged).hexdigest())
        n_calls = len(log.read_text().splitlines())
        with pytest.warns(CheckpointWarning, match=str(checkpoint)):
            retrained = run_suite(suite, results_dir=tmp_path / "res", data_dir=root / "data", progress=False,
                                  overwrite=True)
        assert retrained.failed == 0 and len(log.read_text().splitlines()) == n_calls + 1
        pd.testing.assert_frame_equal(_means(tmp_path / "res"), before)
        assert not marker.exists()
        assert hashlib.sha256(checkpoint.read_bytes()).hexdigest() == digest_path(checkpoint).read_text().strip()


def test_timing_table_and_budget_plot_from_stored_runs(smoke_run, tmp_path):
    from PIL import Image

    from avatarbench.leaderboard.figures import budget_plot
    from avatarbench.leaderboard.table_spec import TableSpec
    from avatarbench.leaderboard.tables import aggregate, render_table, stage_times

    _, root, _ = smoke_run
    store = ResultsStore(root / "results")
    runs, timings, scores = store.read("runs"), store.read("timings"), store.read("scores")
    assert set(runs.device) == {"cpu"}
    assert runs.n_fit_frames[runs.budget == "one-per-sequence"].max() < runs.n_fit_frames[runs.budget == "all"].min()
    rows = stage_times(runs, timings)
    fit = rows[rows.metric == "fit_s"]
    assert len(fit) == len(runs) and (fit.value >= 0).all()
    spec = TableSpec("timing", "Fine-tuning time", rows="method", columns="subject_cloth", metrics=("fit_s",),
                     where={"budget": "all"}, source="timings")
    text = render_table(aggregate(rows, spec), spec, row_order=BASELINES)
    lines = [line for line in text.splitlines() if line.startswith("| ")][1:]
    assert [line.split(" | ")[0].strip("| ") for line in lines] == BASELINES  # in the suite's order
    subject = runs.subject.iloc[0]
    assert f"{subject}-{runs.cloth_type.iloc[0]}" in text
    plot = tmp_path / "budget.png"
    plot.write_bytes(budget_plot(scores, runs, TableSpec("b", "b", "method", "budget", ("chamfer_cm",),
                                                         {"split": "interpolation"}, plot="budget"), "chamfer_cm"))
    image = Image.open(plot)
    assert image.format == "PNG" and image.size[0] > image.size[1] > 200  # the legend beside the axes widens it


def test_shipped_suites_load_and_name_known_methods_and_presets():
    from avatarbench.benchmarks.suite import list_suites

    for name in list_suites():
        suite = load_suite(name)
        for m in suite.methods:
            assert m["preset"] in get_method(m["name"]).spec.presets, (name, m)
    assert {m["name"] for m in load_suite("smoke").methods} >= {"metaavatar", "mlp", "posenc", "siren", "snarf",
                                                               "body-lbs"}
    assert load_suite("metaavatar").budgets == ("all", "every-2", "every-5", "every-10", "every-20", "one-per-sequence")
    assert [t.source for t in load_suite("metaavatar").tables][-1] == "timings"
    # the CPU-scale comparison: every avatar method of the paper's at its `cpu` preset
    cpu = load_suite("metaavatar-cpu")
    assert {m["name"]: m["preset"] for m in cpu.methods if get_method(m["name"]).spec.ranked
            and get_method(m["name"]).spec.status != "reference"} == dict.fromkeys(
        ["metaavatar", "mlp", "posenc", "siren", "nasa", "leap", "scanimate", "snarf"], "cpu")
    assert cpu.eval_frame_stride == 3 and cpu.dataset == load_suite("metaavatar").dataset
    assert {m["name"] for m in load_suite("smoke").methods} >= {"lvd", "chamfer-fit"}
    reg = load_suite("lvd-registration")
    assert reg.dataset["preset"] == "fitting" and reg.registration["protocol"] == "lvd-registration-v1"
    assert [t.plot for t in reg.tables] == [None, "convergence", "bars"] and reg.tables[0].reported == "lvd-table2"
    image = load_suite("lvd-image")
    assert image.registration["protocol"] == "lvd-image-v1" and image.tables[0].average
    assert {m["name"] for m in image.methods} == {"lvd-image", "param-regressor", "mean-body"}


REGISTRATION_SUITE = """
name: tiny-registration
dataset: {name: synthetic-cape, preset: smoke, seed: 0, overrides: {frames_per_action: 5, interpolation_every: 3, interpolation_offset: 1, garments: layer}}
registration: {frame_stride: 10}
methods:
  - {name: lvd, preset: smoke, params: %s}
  - {name: chamfer-fit, preset: smoke, params: {fit_scan_steps: 10, displacement_steps: 5, fit_scan_points: 500}}
  - {name: chamfer-fit, preset: smoke, params: {fit_scan_points: 0}}
tables:
  - {name: registration, title: Registration, rows: method, columns: stage, metrics: [joint_error_cm, vertex_error_cm], where: {split: test}}
  - {name: convergence, title: Convergence, rows: iteration, columns: method, metrics: [descent_vertex_error_cm], where: {split: test}, plot: convergence}
"""


def test_registration_cells_score_every_stage_and_the_descent(tmp_path):
    import json

    from avatarbench.benchmarks.rescore import rescore
    from avatarbench.leaderboard.figures import table_plots
    from avatarbench.leaderboard.tables import aggregate, render_table
    from tests.methods.test_lvd import TINY_LVD

    path = tmp_path / "reg.yaml"
    path.write_text(REGISTRATION_SUITE % json.dumps(TINY_LVD))
    suite = load_suite(path)
    summary = run_suite(suite, results_dir=tmp_path / "res", data_dir=tmp_path / "data", progress=False)
    store = ResultsStore(tmp_path / "res")
    runs, scores = store.read("runs"), store.read("scores")
    # the second chamfer-fit asks for no scan points: every frame fails, so the cell failed,
    # stored with its frames' penalties and the reason
    assert summary.total == 3 and summary.failed == 1 and set(runs.budget) == {"none"}
    (error,) = runs[runs.status == "failed"].error
    assert error.startswith("FailedPrediction: none of the cell's 2 predictions could be scored")
    assert [m["label"] for m in suite.methods] == [
        "lvd", "chamfer-fit (fit_scan_steps=10, displacement_steps=5, fit_scan_points=500)",
        "chamfer-fit (fit_scan_points=0)"]
    assert set(runs.frame_stride) == {10}  # the scan stride is the cell's, not a data budget
    test = scores[scores.split == "test"]
    stages = test.groupby("method")["stage"].unique()
    assert set(stages["lvd"]) == {"forward", "body", "body+d", "official"}
    assert set(stages["chamfer-fit"]) == {"body", "body+d"}
    assert test[test.metric == "joint_error_cm"].groupby(["cell", "stage"]).size().eq(2).all()  # 2 frames each
    failed = test[test.frame_status == "failed"]
    assert len(failed) and failed.cell.nunique() == 1  # the cell with no scan points to fit
    descent = scores[scores.metric == "descent_vertex_error_cm"]
    # every trace padded to the same length: max(10, the method's cap of 6 iterations)
    assert descent.groupby("frame")["iteration"].max().eq(10).all()
    first, last = (descent[descent.iteration == k].value.mean() for k in (0, 10))
    assert last < first  # the descent moves towards the body
    table = render_table(aggregate(scores, suite.tables[0]), suite.tables[0])
    assert "body+d" in table and "lvd" in table
    (name, png), = table_plots(suite.tables[1], scores, runs)
    assert name == "convergence" and png[:4] == b"\x89PNG"
    before = scores[scores.metric == "vertex_error_cm"].sort_values(["cell", "stage", "frame"]).value.to_numpy()
    assert rescore(tmp_path / "res") == 2  # the cells that ran ok
    after = store.read("scores")
    assert (after[after.metric == "vertex_error_cm"].sort_values(["cell", "stage", "frame"]).value.to_numpy()
            == before).all()
    assert len(after) == len(scores)  # descent and spread rows kept


IMAGE_SUITE = """
name: tiny-image
dataset: {name: synthetic-cape, preset: smoke, seed: 0, overrides: {frames_per_action: 5, interpolation_every: 3, interpolation_offset: 1, garments: layer}}
registration: {protocol: lvd-image-v1, frame_stride: 10}
methods:
  - {name: lvd-image, preset: smoke, params: %s}
  - {name: mean-body, preset: smoke}
tables:
  - {name: image, title: Image, rows: method, columns: view, metrics: [v2v_mm, v2s_mm], where: {split: test, stage: body}, average: true}
"""


def test_image_cells_score_every_view_with_an_average_column(tmp_path):
    import json

    from avatarbench.benchmarks.rescore import rescore
    from avatarbench.leaderboard.tables import aggregate, render_table
    from tests.methods.test_lvd_image import TINY_LVD_IMAGE

    path = tmp_path / "img.yaml"
    path.write_text(IMAGE_SUITE % json.dumps({**TINY_LVD_IMAGE, "max_iterations": 12}))
    suite = load_suite(path)
    summary = run_suite(suite, results_dir=tmp_path / "res", data_dir=tmp_path / "data", progress=False)
    store = ResultsStore(tmp_path / "res")
    scores = store.read("scores")
    assert summary.total == 2 and summary.failed == 0
    test = scores[(scores.split == "test") & (scores.metric == "v2v_mm")]
    assert set(test.view) == {0, 90, 180, 270}
    assert set(test[test.method == "lvd-image"].stage) == {"forward", "body"}
    assert set(test[test.method == "mean-body"].stage) == {"body"}
    assert test.groupby(["method", "stage", "frame"]).size().eq(4).all()  # one row per view
    descent = scores[scores.metric == "descent_vertex_error_cm"]
    assert descent.groupby(["frame", "view"])["iteration"].max().eq(12).all()  # padded to the cap of 12
    agg = aggregate(scores, suite.tables[0])
    assert list(dict.fromkeys(agg.column)) == ["0", "90", "180", "270", "avg"]
    for (method, metric), g in agg.groupby(["row", "metric"]):
        per_view = g[g.column != "avg"]["mean"]
        assert g[g.column == "avg"]["mean"].item() == pytest.approx(per_view.mean())  # one subject
    assert "v2v_mm ↓ avg" in render_table(agg, suite.tables[0])
    before = test.sort_values(["cell", "stage", "frame", "view"]).value.to_numpy()
    assert rescore(tmp_path / "res") == 2  # meshes stored per view are found again
    after = store.read("scores")
    after = after[(after.split == "test") & (after.metric == "v2v_mm")]
    assert np.array_equal(after.sort_values(["cell", "stage", "frame", "view"]).value.to_numpy(), before)
    from avatarbench.leaderboard.site import build_site

    page = build_site(tmp_path / "res", tmp_path / "site").read_text()
    assert "lvd-image input: normal map" in page and (tmp_path / "site/img/thumb-lvd-image-input.png").stat().st_size
    assert re.search(r"lvd-image body: test \w+ #\d+, view (0|90|180|270) deg", page)


def test_the_readme_example_package_installs_passes_its_test_and_keeps_exact_iou(smoke_run, tmp_path):
    """`examples/grown-body` as a newcomer uses it: pip-installed (here into a folder), its own
    contract test run by pytest, and the method run by the harness through its entry point."""
    import importlib.util
    import shutil
    from pathlib import Path

    _, root, _ = smoke_run
    repo = Path(__file__).resolve().parents[2]
    example = repo / "examples" / "grown-body"
    copy = tmp_path / "grown-body"
    shutil.copytree(example, copy)
    site = tmp_path / "site"
    isolation = [] if importlib.util.find_spec("setuptools") is None else ["--no-build-isolation"]
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", *isolation, "--target",
                          str(site), str(copy)], capture_output=True, text=True, timeout=600)
    assert pip.returncode == 0, pip.stderr
    assert (site / "grown_body" / "method.py").is_file()
    env = {**_env(site), "PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    test = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"], cwd=copy,
                          env=env, capture_output=True, text=True, timeout=600)
    assert test.returncode == 0 and "1 passed" in test.stdout, test.stdout + test.stderr
    suite_path = write_suite(tmp_path, ["grown-body", "body-lbs"])
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "run", str(suite_path), "--results",
                        str(tmp_path / "res"), "--data-dir", str(root / "data"), "--quiet"], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "fell back to sampling" not in r.stderr, r.stderr
    scores = ResultsStore(tmp_path / "res").read("scores")
    grown = scores[scores.method == "grown-body"]
    assert len(grown) and set(grown.iou_method.dropna()) == {"exact"}
    m = _means(tmp_path / "res")
    assert 0.0 < m.loc["grown-body", "iou"] < 1.0 and m.loc["grown-body", "chamfer_cm"] > 0.0


def _tiny_suite(folder, entries: str, name: str = "tiny.yaml"):
    from tests.benchmarks.conftest import TINY_SUITE

    path = folder / name
    path.write_text(TINY_SUITE % entries)
    return path


def _main_table(results, suite_path):
    """The main table's aggregated values by (row, split) and the report's notes."""
    from avatarbench.leaderboard.report import read_results, suite_report

    report = suite_report(read_results(results), load_suite(suite_path))
    agg = report.tables[0].aggregated
    chamfer = agg[agg.metric == "chamfer_cm"].set_index(["row", "column"])["mean"]
    return chamfer, report


def _own_mean(results, config: dict, split: str) -> float:
    """The mean over subjects of one configuration's chamfer, from its own stored cells."""
    store = ResultsStore(results)
    runs, scores = store.read("runs"), store.read("scores")
    cells = runs[(runs.method == "shift-by") & (runs.method_config.map(json.loads) == config)].cell
    s = scores[scores.cell.isin(cells) & (scores.metric == "chamfer_cm") & (scores.split == split)
               & (scores.budget == "all")]
    return float(s.groupby("subject")["value"].mean().mean())


def test_each_suite_entry_is_its_own_row_and_other_configurations_are_never_pooled(plugin_path, smoke_run, tmp_path,
                                                                                    monkeypatch):
    from avatarbench.leaderboard.gate import compare, write_baseline

    _, root, _ = smoke_run
    data, res = root / "data", tmp_path / "res"
    two = _tiny_suite(tmp_path, "{name: shift-by}, {name: shift-by, params: {shift_cm: 3.0}}")
    assert [m["label"] for m in load_suite(two).methods] == ["shift-by", "shift-by (shift_cm=3.0)"]
    assert run_suite(load_suite(two), results_dir=res, data_dir=data, progress=False).failed == 0
    chamfer, report = _main_table(res, two)
    one_cm, three_cm = _own_mean(res, {"shift_cm": 1.0}, "interpolation"), _own_mean(res, {"shift_cm": 3.0},
                                                                                       "interpolation")
    assert chamfer[("shift-by", "interpolation")] == pytest.approx(one_cm)
    assert chamfer[("shift-by (shift_cm=3.0)", "interpolation")] == pytest.approx(three_cm)
    assert three_cm > one_cm + 1.0  # 2 cm further up: the two rows are two configurations
    assert not any("configuration" in n for n in report.notes)
    rendered = report.tables[0].render("md")
    assert "| shift-by | body model only |" in rendered and "| shift-by (shift_cm=3.0) | body model only |" in rendered
    # the gate keys values the same way: two rows, each its own number
    runs = ResultsStore(res).read("runs")
    assert set(runs.method_distribution) == {"abplugin"} and set(runs.method_distribution_version) == {"0.1"}
    assert set(runs.fits_on) == {"body"}
    baseline = write_baseline(res, tmp_path / "baseline.json")
    assert json.loads(baseline.read_text())["inputs"]["methods"] == {
        label: {"distribution": "abplugin", "version": "0.1", "commit": None}
        for label in ("shift-by", "shift-by (shift_cm=3.0)")}
    gate = compare(res, baseline)
    assert gate.passed and {r.field("method") for r in gate.rows} == {"shift-by", "shift-by (shift_cm=3.0)"}

    # the second entry deleted: its cells leave the table, counted in a note
    one = _tiny_suite(tmp_path, "{name: shift-by}")
    chamfer, report = _main_table(res, one)
    assert set(chamfer.index.get_level_values(0)) == {"shift-by"}
    assert chamfer[("shift-by", "interpolation")] == pytest.approx(one_cm)
    n_cells = len(ResultsStore(res).read("runs")) // 2
    assert any(f"{n_cells} stored cells of the suite's methods were made with a configuration no entry" in n
               for n in report.notes), report.notes

    # the code's default changed (1 -> 2 cm): the old cells are never averaged with the new
    from avatarbench.methods.params import inference, parameters

    @parameters
    class NewDefault:
        shift_cm: float = inference(2.0)

    monkeypatch.setattr(get_method("shift-by"), "Parameters", NewDefault)
    chamfer, report = _main_table(res, one)
    assert chamfer.empty  # nothing of the new configuration is stored yet
    assert any("no stored cells for 1 of the suite's 1 entries" in n and "shift-by" in n for n in report.notes)
    assert run_suite(load_suite(one), results_dir=res, data_dir=data, progress=False).ran == n_cells
    chamfer, _ = _main_table(res, one)
    two_cm = _own_mean(res, {"shift_cm": 2.0}, "interpolation")
    assert chamfer[("shift-by", "interpolation")] == pytest.approx(two_cm)
    assert one_cm < two_cm < three_cm
    # the gate sees the whole change of the value (1 cm -> 2 cm shift), not half of it
    now = compare(res, baseline, suite=str(one), allow_missing=True)
    row = next(r for r in now.rows if r.key == (("table", "main"), ("method", "shift-by"), ("split", "interpolation"),
                                                 ("metric", "chamfer_cm")))
    assert row.status == "regressed" and row.now == pytest.approx(two_cm) and row.baseline == pytest.approx(one_cm)


def test_two_entries_of_one_configuration_and_repeated_labels_are_refused(tmp_path):
    same = _tiny_suite(tmp_path, "{name: body-lbs}, {name: body-lbs, label: again}", "same.yaml")
    with pytest.raises(SuiteError, match="resolve to the same parameters"):
        expand_cells(load_suite(same), None)
    with pytest.raises(SuiteError, match="both labelled 'twin'"):
        load_suite(_tiny_suite(tmp_path, "{name: body-lbs, label: twin}, {name: nearest-frame, label: twin}",
                               "twins.yaml"))


def test_unscorable_predictions_are_failed_frames_and_an_all_failed_cell_is_a_failed_cell(plugin_path, smoke_run,
                                                                                           tmp_path):
    from avatarbench.leaderboard.gate import GateError, compare, write_baseline

    _, root, _ = smoke_run
    suite_path = _tiny_suite(tmp_path, "{name: body-lbs}, {name: nan-body, label: nan-always}, "
                                       "{name: nan-body, label: nan-half, params: {every: 2}}")
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "run", str(suite_path), "--results",
                        str(tmp_path / "res"), "--data-dir", str(root / "data"), "--quiet"], env=_env(plugin_path),
                       capture_output=True, text=True, timeout=600)
    runs = ResultsStore(tmp_path / "res").read("runs")
    configs = runs.method_config.map(lambda text: json.loads(text).get("every"))
    always, half = runs[configs == 1], runs[configs == 2]
    n = len(always)
    assert r.returncode == 1 and f"{n} failed" in r.stderr, r.stderr
    assert set(always.status) == {"failed"} and set(half.status) == {"ok"}
    assert always.error.str.contains("none of the cell's").all() and always.error.str.contains("NaN or inf").all()
    listing = r.stderr[r.stderr.index(f"failed cells ({n}"):].splitlines()[1:n + 1]
    assert all(line.strip().startswith("nan-body ") and "FailedPrediction" in line for line in listing), listing
    assert "nan-body: " in r.stderr and "could not be scored" in r.stderr  # the half-failed cells' frames
    scores = ResultsStore(tmp_path / "res").read("scores")
    half_scores = scores[scores.cell.isin(half.cell)]
    failed = half_scores[half_scores.frame_status == "failed"]
    assert 0 < len(failed) < len(half_scores) and failed.frame_error.str.contains("NaN or inf").all()
    assert half_scores[half_scores.frame_status == "ok"].frame_error.isna().all()
    # check lists each failed cell
    c = subprocess.run([sys.executable, "-m", "avatarbench.cli", "check", "--results", str(tmp_path / "res")],
                       env=_env(plugin_path), capture_output=True, text=True, timeout=300)
    assert sum(line.startswith("failed: cell ") for line in c.stdout.splitlines()) == n, c.stdout
    assert f"{n} failed" in c.stderr
    # a baseline refuses failed values unless told
    with pytest.raises(GateError, match="--allow-failed"):
        write_baseline(tmp_path / "res", tmp_path / "b.json", suite=str(suite_path))
    ok_only = _tiny_suite(tmp_path, "{name: body-lbs}, {name: nan-body, label: nan-half, params: {every: 2}}",
                          "half.yaml")
    with pytest.raises(GateError, match="values have failed frames"):
        write_baseline(tmp_path / "res", tmp_path / "b.json", suite=str(ok_only))
    path = write_baseline(tmp_path / "res", tmp_path / "b.json", suite=str(suite_path), allow_failed=True)
    assert compare(tmp_path / "res", path, suite=str(suite_path)).passed  # the failures it was written with


def test_the_suite_owns_every_implicit_methods_extraction(tmp_path):
    from avatarbench.benchmarks.suite import suite_entries
    from avatarbench.methods.params import EXTRACTION_KEYS, ParameterError, owns_extraction

    implicit = {"metaavatar", "mlp", "posenc", "siren", "nasa", "leap", "scanimate", "snarf", "gt-remeshed"}
    assert {name for name in method_table() if owns_extraction(get_method(name))} == implicit
    for name in implicit:  # no preset sets the grid
        for values in get_method(name).spec.presets.values():
            assert not set(values) & set(EXTRACTION_KEYS), name
    # a suite's extraction reaches every implicit entry's configuration, hence its cell key and its rows
    base = ("name: x\nprotocol: metaavatar-cape-v1\ndataset: {name: synthetic-cape}\n"
            "methods: [{name: nasa}, {name: gt-remeshed}, {name: body-lbs}]\n")
    path = tmp_path / "x.yaml"
    path.write_text(base + "extraction: {spacing_cm: 2.5, components: largest}\n")
    entries = {e.name: e.config for e in suite_entries(load_suite(path))}
    assert entries["nasa"]["spacing_cm"] == entries["gt-remeshed"]["spacing_cm"] == 2.5
    assert entries["nasa"]["components"] == "largest" and entries["nasa"]["coarse"] == 4  # the default
    assert "spacing_cm" not in entries["body-lbs"]
    path.write_text(base)  # no extraction: the harness's default, the same for both
    defaults = {e.name: e.config for e in suite_entries(load_suite(path))}
    assert defaults["nasa"]["spacing_cm"] == defaults["gt-remeshed"]["spacing_cm"] == 1.7
    assert defaults["nasa"]["components"] == "all"
    # an entry may not set its own grid, and a bad extraction is named
    path.write_text(base.replace("{name: nasa}", "{name: nasa, params: {spacing_cm: 1.0}}"))
    with pytest.raises(ParameterError, match="spacing_cm belong to the harness's extraction"):
        expand_cells(load_suite(path), None)
    for bad, message in (("{spacing: 1.0}", "unknown parameter.*'spacing'"), ("{spacing_cm: 0}", "must be positive"),
                         ("{components: biggest}", "components must be one of 'all', 'largest'"),
                         ("[1.7]", "extraction is a mapping")):
        path.write_text(base + f"extraction: {bad}\n")
        with pytest.raises(SuiteError, match=message):
            load_suite(path)
    # every shipped suite with an implicit method declares its grid
    from avatarbench.benchmarks.suite import list_suites

    for name in list_suites():
        suite = load_suite(name)
        if any(m["name"] in implicit for m in suite.methods):
            assert "spacing_cm" in suite.extraction, name


def test_a_suites_compute_factor_scales_its_entries_schedules_and_labels_them(tmp_path):
    from avatarbench.benchmarks.suite import suite_entries

    path = tmp_path / "compute.yaml"
    path.write_text("name: x\nprotocol: metaavatar-cape-v1\ndataset: {name: synthetic-cape}\ncompute: 2\n"
                    "methods: [{name: nasa, preset: cpu}, {name: nasa, preset: cpu, compute: 4},"
                    " {name: body-lbs}]\n")
    suite = load_suite(path)
    entries = suite_entries(suite)
    assert [e.label for e in entries] == ["nasa (compute=1.0)", "nasa (compute=4)", "body-lbs"]
    steps = get_method("nasa").spec.presets["cpu"]["steps"]
    assert [e.config["steps"] for e in entries[:2]] == [2 * steps, 8 * steps]  # the suite's 2 times the entry's
    assert entries[0].config["lr"] == entries[1].config["lr"]
    for bad in ("compute: 0", "compute: [2]", "compute: true"):
        path.write_text(f"name: x\nprotocol: metaavatar-cape-v1\ndataset: {{name: synthetic-cape}}\n{bad}\n"
                        "methods: [nasa]\n")
        with pytest.raises(SuiteError, match="compute is a positive factor"):
            load_suite(path)


def test_test_subjects_runs_the_cells_of_those_held_out_subjects_only(tmp_path):
    class _Data:  # the three things expand_cells reads of a dataset
        test_subjects = ("s1", "s2", "s3")
        version = "v"

        def cloth_types(self, subject):
            return ["coat"]

    path = tmp_path / "subset.yaml"
    base = "name: x\nprotocol: metaavatar-cape-v1\ndataset: {name: synthetic-cape}\nmethods: [body-lbs]\n"
    path.write_text(base + "test_subjects: [s3, s1]\n")
    assert [c.subject for c in expand_cells(load_suite(path), _Data())] == ["s1", "s3"]  # the data's order
    path.write_text(base)
    assert [c.subject for c in expand_cells(load_suite(path), _Data())] == ["s1", "s2", "s3"]
    path.write_text(base + "test_subjects: [s9]\n")
    with pytest.raises(SuiteError, match=r"test_subjects \['s9'\] are not test subjects of the data \(s1, s2, s3\)"):
        expand_cells(load_suite(path), _Data())
    path.write_text(base + "test_subjects: s1\n")
    with pytest.raises(SuiteError, match="test_subjects is a non-empty list"):
        load_suite(path)
    # the quality-against-compute suite: every learned method at four factors on two subjects
    compute = load_suite("metaavatar-compute")
    learned = ["metaavatar", "siren", "posenc", "mlp", "nasa", "leap", "scanimate", "snarf"]
    assert {n: sorted(m["compute"] for m in compute.methods if m["name"] == n) for n in learned} == \
        dict.fromkeys(learned, [0.25, 0.5, 1.0, 2.0])
    assert compute.test_subjects == ("subject10", "subject13") and compute.tables[0].plot == "compute"


def test_the_suite_sets_the_priors_of_every_method_that_learns_skinning(tmp_path):
    from avatarbench.benchmarks.suite import suite_entries
    from avatarbench.methods.params import PRIOR_KEYS, ParameterError, learns_skinning

    learners = {"metaavatar", "mlp", "posenc", "siren", "leap", "scanimate", "snarf"}
    assert {name for name in method_table() if learns_skinning(get_method(name))} == learners
    for name in learners:
        for values in get_method(name).spec.presets.values():
            assert not set(values) & set(PRIOR_KEYS), name
    path = tmp_path / "priors.yaml"
    base = ("name: x\nprotocol: metaavatar-cape-v1\ndataset: {name: synthetic-cape}\n"
            "methods: [{name: metaavatar}, {name: leap}, {name: scanimate}, {name: nasa}]\n")
    path.write_text(base + "priors: {skinning_body_prior: true}\n")
    configs = {e.name: e.config for e in suite_entries(load_suite(path))}
    assert [configs[n]["skinning_body_prior"] for n in ("metaavatar", "leap", "scanimate")] == [True] * 3
    assert "skinning_body_prior" not in configs["nasa"]  # NASA's parts ride their bones: no skinning to learn
    path.write_text(base)
    assert [e.config["skinning_body_prior"] for e in suite_entries(load_suite(path))[:3]] == [False] * 3
    path.write_text(base + "priors: {skinning_body_prior: 1}\n")
    with pytest.raises(SuiteError, match="skinning_body_prior' must be bool"):
        load_suite(path)
    path.write_text(base.replace("[{name: metaavatar}, {name: leap}", "[{name: leap, params: {skinning_body_prior: true}}"))
    with pytest.raises(ParameterError, match="skinning_body_prior belong to the harness's priors"):
        expand_cells(load_suite(path), None)
    # the fair suites set one prior for all; the paper suite none, as the papers
    assert load_suite("metaavatar-cpu").priors == {"skinning_body_prior": True}
    assert load_suite("metaavatar").priors == {"skinning_body_prior": False}
