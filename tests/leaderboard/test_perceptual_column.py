"""The ``ps`` column of a ``perceptual: true`` table: perceptual-study scores stored by hand in a
real results store show in Markdown, LaTeX, HTML and the leaderboard site, human raters' before
simulated ones, never both, and nothing changes without them."""
import hashlib
import json
import re

import pandas as pd
import pytest

from avatarbench.benchmarks.suite import load_suite, stored_suite
from avatarbench.leaderboard.report import perceptual_path, read_results, suite_report
from avatarbench.leaderboard.site import build_site
from avatarbench.leaderboard.store import ResultsStore
from avatarbench.leaderboard.table_spec import TableSpec, TableSpecError

SUITE = """
name: ps-test
description: a hand-built store with a perceptual study
dataset: {name: synthetic-cape, preset: smoke, seed: 0}
protocol: metaavatar-cape-v1
methods: [gt-oracle, body-lbs, nearest-frame]
tables:
  - {name: main, title: Main, rows: method, columns: split, metrics: [chamfer_cm], perceptual: true}
  - {name: other, title: Other, rows: method, columns: split, metrics: [iou]}
"""
CHAMFER = {"gt-oracle": 0.0, "body-lbs": 1.1, "nearest-frame": 0.4}


def _run(method: str) -> dict:
    return {"method": method, "preset": "smoke", "subject": "s1", "cloth_type": "longshort", "budget": "all",
            "seed": 0, "protocol": "metaavatar-cape-v1", "protocol_revision": 2, "suite": "ps-test",
            "suite_source": "", "suite_text": SUITE, "suite_sha256": hashlib.sha256(SUITE.encode()).hexdigest(),
            "status": "ok", "error": None, "device": "cpu", "cpu": "Test CPU", "n_fit_frames": 4,
            "dataset_path": "", "started": "2024-01-01", "duration_s": 1.0}


def _scores(method: str) -> pd.DataFrame:
    rows = [{"method": method, "subject": "s1", "cloth_type": "longshort", "budget": "all", "seed": 0,
             "split": "interpolation", "stage": "", "iteration": -1, "view": -1, "action": "walk", "frame": 0,
             "metric": metric, "value": value, "unit": "", "higher_is_better": metric == "iou",
             "frame_status": "ok", "iou_method": None, "mesh_sha256": None}
            for metric, value in (("chamfer_cm", CHAMFER[method]), ("iou", 0.5))]
    return pd.DataFrame(rows)


@pytest.fixture
def store(tmp_path):
    suite_path = tmp_path / "ps.yaml"
    suite_path.write_text(SUITE)
    results = tmp_path / "results"
    s = ResultsStore(results)
    for method in CHAMFER:
        s.write_cell(f"{method}-s1", _run(method), _scores(method),
                     pd.DataFrame({"stage": ["fit"], "wall_s": [1.0], "cpu_s": [1.0], "peak_memory_mb": [1.0]}))
    return suite_path, results


def _write_scores(results, source: str, ps: dict, clips: int, raters: int, answers: int | None = None) -> None:
    """A study's scores as `avatarbench study score` stores them (only what tables read matters):
    ``clips`` clips with ``raters`` answers each, or ``answers`` answers in all, unevenly."""
    answers = clips * raters if answers is None else answers
    entries = {m: {"ps": v[0], "ci95": [v[1], v[2]], "clips": clips if m == "nearest-frame" else clips // 2,
                   "answers": answers if m == "nearest-frame" else answers // 2, "not_playing": 0}
               for m, v in ps.items()}
    spread = {"min": raters, "max": raters} if answers == clips * raters else {"min": 1, "max": raters}
    data = {"study": {"suite": "ps-test", "reference": "nearest-frame", "raters_per_clip": raters},
            "source": source, "simulated": source == "simulated", "raters": raters, "answers_per_clip": spread,
            "ps": entries}
    path = perceptual_path(results, "ps-test", source)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _md_cells(md: str, title: str) -> dict[tuple[str, str], str]:
    block = md.split(f"**{title}**", 1)[1].strip().split("\n\n")[0].splitlines()
    headers = [h.strip() for h in block[0].strip("|").split("|")]
    out = {}
    for line in block[2:]:
        values = [v.strip() for v in line.strip("|").split("|")]
        out.update({(values[0], h): v for h, v in zip(headers[1:], values[1:])})
    return out


def _tables(suite_path, results):
    return {t.spec.name: t for t in suite_report(read_results(results), load_suite(suite_path)).tables}


SIMULATED = {"nearest-frame": (0.5, 0.5, 0.5), "body-lbs": (0.4321, 0.3104, 0.5549)}
HUMAN = {"nearest-frame": (0.5, 0.5, 0.5), "body-lbs": (0.2, 0.1, 0.35)}


def test_a_perceptual_table_shows_the_stored_ps_with_its_source_and_counts(store, tmp_path):
    suite_path, results = store
    _write_scores(results, "simulated", SIMULATED, clips=24, raters=3)
    tables = _tables(suite_path, results)
    header = "PS (simulated raters; 24 clips x 3)"
    md = tables["main"].render("md")
    cells = _md_cells(md, "Main")
    assert cells[("body-lbs", header)] == "0.43 [0.31, 0.55]"
    assert cells[("nearest-frame", header)] == "0.50"
    assert cells[("gt-oracle", header)] == "-"  # not in the study
    assert cells[("body-lbs", "chamfer_cm ↓ interpolation")] == "1.100"  # the metric columns as before
    assert list(dict.fromkeys(h for _, h in cells))[-2:] == [header, "n"]
    assert "simulated raters: answers computed from the per-frame errors" in md
    assert "PS" not in tables["other"].render("md")  # only the table that asks for it
    for fmt in ("tex", "html", "csv"):
        text = tables["main"].render(fmt)
        assert header in text and "0.43 [0.31, 0.55]" in text and "0.50" in text, fmt
    page = build_site(results, tmp_path / "site", resolve_suite=stored_suite).read_text()
    table = re.search(r"<caption>Main</caption>.*?</table>", page, re.S).group(0)
    assert header in table and "<td>0.43 [0.31, 0.55]</td>" in table and "<td>-</td>" in table
    assert "simulated raters: answers computed" in page


def test_uneven_answers_per_clip_are_counted_not_multiplied(store):
    suite_path, results = store
    _write_scores(results, "simulated", SIMULATED, clips=24, raters=3, answers=70)
    assert "PS (simulated raters; 24 clips, 70 answers)" in _tables(suite_path, results)["main"].render("md")


def test_human_scores_are_shown_instead_of_simulated_ones_never_beside_them(store):
    suite_path, results = store
    _write_scores(results, "simulated", SIMULATED, clips=24, raters=3)
    _write_scores(results, "human", HUMAN, clips=10, raters=5)
    for fmt in ("md", "tex", "html", "csv"):
        text = _tables(suite_path, results)["main"].render(fmt)
        assert "PS (human raters; 10 clips x 5)" in text and "0.20 [0.10, 0.35]" in text, fmt
        assert "simulated" not in text and "0.43" not in text, fmt


def test_without_stored_study_scores_the_table_is_unchanged(store, tmp_path):
    suite_path, results = store
    plain_path = tmp_path / "plain.yaml"
    plain_path.write_text(SUITE.replace(", perceptual: true", ""))
    with_key = _tables(suite_path, results)["main"]
    without_key = suite_report(read_results(results), load_suite(plain_path)).tables[0]
    assert with_key.perceptual is None
    for fmt in ("md", "tex", "html", "csv"):
        assert with_key.render(fmt) == without_key.render(fmt) and "PS" not in with_key.render(fmt)


def test_an_unreadable_scores_file_is_named_and_shows_nothing(store):
    suite_path, results = store
    _write_scores(results, "simulated", SIMULATED, clips=24, raters=3)
    perceptual_path(results, "ps-test", "human").write_text("{not json")
    report = suite_report(read_results(results), load_suite(suite_path))
    assert "PS" not in report.tables[0].render("md")
    assert any("ps-test-human.json cannot be read" in note for note in report.notes)


def test_perceptual_needs_method_rows():
    with pytest.raises(TableSpecError, match="perceptual: true needs rows: method"):
        TableSpec.from_mapping({"name": "t", "rows": "split", "columns": "method", "metrics": ["chamfer_cm"],
                                "perceptual": True})
    assert TableSpec.from_mapping({"name": "t", "metrics": ["chamfer_cm"], "perceptual": True}).perceptual
