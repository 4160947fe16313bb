"""The whole study path through the command line, on the shared tiny store: build, simulate,
score, and the suite's main table gaining its PS column, labelled simulated."""
import json
import shutil
import subprocess
import sys

import pandas as pd
import pytest

pytestmark = pytest.mark.slow  # renders real clips from a real results store


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "avatarbench.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def test_build_simulate_score_then_the_table_shows_simulated_ps(study_suite, study_store, tmp_path):
    results = shutil.copytree(study_store, tmp_path / "results")
    suite = tmp_path / "tiny.yaml"  # the stored suite, its main table asking for the PS column
    text = study_suite.read_text()
    assert "where: {budget: all}}" in text
    suite.write_text(text.replace("where: {budget: all}}", "where: {budget: all}, perceptual: true}"))
    before = _cli("table", suite, "--results", results)
    assert before.returncode == 0 and "PS (" not in before.stdout  # no study stored yet: table unchanged

    study = tmp_path / "study"
    built = _cli("study", "build", suite, "--results", results, "--reference", "nearest-frame", "--out", study,
                 "--size", "64", "--quiet")
    assert built.returncode == 0, built.stderr
    hits = pd.read_csv(study / "hits.csv")
    assert set(hits.loc[hits["kind"] == "study", ["left_method", "right_method"]].stack()) == {"nearest-frame",
                                                                                               "body-lbs"}
    simulated = _cli("study", "simulate", study, "--raters", "3", "--noise", "0")
    assert simulated.returncode == 0, simulated.stderr
    scored = _cli("study", "score", study, "--json")
    assert scored.returncode == 0, scored.stderr
    report = json.loads(scored.stdout)
    assert report["simulated"] is True and report["source"] == "simulated"

    # PS of body-lbs from the stored answers by the supplementary's formula, P / (3M - N)
    answers = pd.read_csv(study / "answers" / "simulated.csv", keep_default_na=False)
    on_study = answers[answers["clip_id"].isin(hits.loc[hits["kind"] == "study", "clip_id"])]
    m = on_study["clip_id"].nunique()
    n = int((on_study["choice"] == "not_playing").sum())
    p = int((on_study["chosen_method"] == "body-lbs").sum())
    assert len(on_study) == 3 * m
    ps = report["ps"]["body-lbs"]
    assert ps["clips"] == m and ps["not_playing"] == n
    assert ps["ps"] == pytest.approx(p / (3 * m - n))
    assert report["ps"]["nearest-frame"]["ps"] == 0.5
    # noise 0: every decisive answer picks the lower-error side; nearest-frame's chamfer is far below
    # body-lbs' on clothed frames, so body-lbs is (almost) never chosen
    assert ps["ps"] <= 0.05

    table = _cli("table", suite, "--results", results)
    assert table.returncode == 0, table.stderr
    header = next(line for line in table.stdout.splitlines() if "PS (" in line)
    assert "simulated" in header and f"{int((hits['kind'] == 'study').sum())} clips" in header
    row = next(line for line in table.stdout.splitlines() if line.startswith("| body-lbs"))
    assert f"{ps['ps']:.2f}" in row
