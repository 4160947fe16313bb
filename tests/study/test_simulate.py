"""Simulated raters on a small real results store (gt-oracle, body-lbs, nearest-frame on tiny
data), the HITs written by hand from its stored sequences: raters follow the per-frame errors
more closely as the noise falls, are reproducible, labelled simulated, and score end to end."""
import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from avatarbench.leaderboard.report import read_results
from avatarbench.leaderboard.tables import perceptual_column
from avatarbench.study.folder import ANSWER_COLUMNS, GROUND_TRUTH, HIT_COLUMNS, Study, StudyError, StudyInfo
from avatarbench.study.score import score_study, store_study_scores
from avatarbench.study.simulate import simulate_raters

REF = "nearest-frame"


@pytest.fixture
def sim_store(study_store, tmp_path):
    """A copy of the shared tiny store (tests/study/conftest.py: gt-oracle, body-lbs,
    nearest-frame), so the scores a test stores in it stay this test's."""
    return Path(shutil.copytree(study_store, tmp_path / "results"))


def _hits(results) -> tuple[pd.DataFrame, dict[str, tuple[float, float]]]:
    """One clip per stored sequence and frame: body-lbs and gt-oracle each against nearest-frame
    (sides alternating), and a catch trial of the ground truth against body-lbs; with each
    clip's mean chamfer_cm per side, computed here from the stored scores."""
    stored = read_results(results)
    runs = stored.runs[stored.runs["budget"] == "all"]
    cell = dict(zip(runs["method"], runs["cell"]))
    scores = stored.scores[stored.scores["metric"] == "chamfer_cm"].set_index(["cell", "split", "action", "frame"])
    sequences = scores.loc[cell[REF]].index.unique()
    rows, errors = [], {}
    for split, action, frame in sequences:
        for kind, method, other in (("study", "body-lbs", REF), ("study", "gt-oracle", REF),
                                    ("catch", GROUND_TRUTH, "body-lbs")):
            left, right = (method, other) if len(rows) % 2 else (other, method)
            clip_id = f"clip{len(rows):03d}"
            row = {c: "" for c in HIT_COLUMNS}
            row.update(clip_id=clip_id, sequence=f"{split}/{action}", left_method=left, right_method=right, kind=kind,
                       split=split, subject="any", cloth_type="any", action=action,
                       left_cell=cell.get(left, ""), right_cell=cell.get(right, ""), frames=str(frame),
                       video=f"clips/{clip_id}.mp4")
            rows.append(row)
            errors[clip_id] = tuple(0.0 if m == GROUND_TRUTH else float(scores.loc[(cell[m], split, action, frame),
                                                                                   "value"])
                                    for m in (left, right))
    return pd.DataFrame(rows), errors


@pytest.fixture
def sim_study(sim_store, tmp_path):
    study = Study(tmp_path / "study")
    study.write_info(StudyInfo(suite="tiny", results=str(sim_store), results_commit="test", reference=REF,
                               methods=("body-lbs", "gt-oracle")))
    hits, errors = _hits(sim_store)
    study.write_hits(hits)
    return study, errors


def _agreement(study: Study, errors) -> float:
    """The share of answers picking the side with the lower stored error (tied clips left out)."""
    answers = study.answers("simulated")
    lower = {c: ("left" if a < b else "right") for c, (a, b) in errors.items() if a != b}
    decided = answers[answers["clip_id"].isin(lower)]
    return float((decided["choice"] == decided["clip_id"].map(lower)).mean())


def test_simulated_raters_follow_the_errors_more_closely_as_the_noise_falls(sim_study):
    study, errors = sim_study
    assert sum(a != b for a, b in errors.values()) >= 20  # enough decided clips to tell noise levels apart
    shares = {}
    for noise in (0.0, 0.05, 1.0):
        simulate_raters(study, raters=12, noise=noise, not_playing=0.0, seed=3)
        shares[noise] = _agreement(study, errors)
    assert shares[0.0] == 1.0
    assert shares[0.05] > shares[1.0]
    assert shares[1.0] > 0.5  # still mostly right: body-lbs is far from the others


def test_simulated_answers_are_labelled_reproducible_and_complete(sim_study):
    study, _ = sim_study
    path = simulate_raters(study, raters=3, noise=0.5, not_playing=0.2, seed=7)
    assert path == study.answers_dir / "simulated.csv"
    first = pd.read_csv(path, dtype=str, keep_default_na=False)
    assert list(first.columns) == list(ANSWER_COLUMNS)
    assert set(first["source"]) == {"simulated"} and set(first["origin"]) == {"simulate"}
    assert sorted(set(first["worker_id"])) == ["sim-1", "sim-2", "sim-3"]
    hits = study.hits()
    for _, answers in first.groupby("worker_id"):  # every rater answers every HIT once, in some order
        assert sorted(answers["clip_id"]) == sorted(hits["clip_id"])
        assert sorted(answers["position"].astype(int)) == list(range(1, len(hits) + 1))
    key = hits.set_index("clip_id")
    side = first["choice"].map({"left": "left_method", "right": "right_method"})
    expected = [key.loc[c, s] if isinstance(s, str) else "" for c, s in zip(first["clip_id"], side)]
    assert first["chosen_method"].tolist() == expected
    assert 0 < (first["choice"] == "not_playing").mean() < 0.5
    settings = json.loads((study.answers_dir / "simulated.json").read_text())
    assert (settings["raters"], settings["noise"], settings["not_playing"], settings["seed"]) == (3, 0.5, 0.2, 7)
    simulate_raters(study, raters=3, noise=0.5, not_playing=0.2, seed=7)
    again = pd.read_csv(path, dtype=str, keep_default_na=False)
    same = [c for c in ANSWER_COLUMNS if c != "answered_at"]
    assert again[same].equals(first[same])
    simulate_raters(study, raters=3, noise=0.5, not_playing=0.2, seed=8)
    other = pd.read_csv(path, dtype=str, keep_default_na=False)
    assert not other["choice"].equals(first["choice"])


def test_simulated_scores_are_labelled_and_stored_beside_the_results(sim_study):
    study, _ = sim_study
    simulate_raters(study, raters=3, noise=0.3, not_playing=0.0, seed=0)
    scores = score_study(study, n_resamples=200)
    data = scores.to_dict()
    assert data["source"] == "simulated" and data["simulated"] is True and data["raters"] == 3
    assert data["simulation"]["noise"] == 0.3
    # nearest-frame is far closer to the data than body-lbs: body-lbs's PS is well below 0.5
    assert data["ps"]["body-lbs"]["ps"] < 0.2 and data["ps"][REF]["ps"] == 0.5
    assert data["catch"]["flagged"] == []  # simulated raters see the ground truth's zero error
    path = store_study_scores(study, scores)
    assert path == Path(study.info().results) / "perceptual" / "tiny-simulated.json"
    stored = json.loads(path.read_text())
    assert stored["simulated"] is True
    header, cells, note = perceptual_column(stored)  # what the suite's perceptual tables show
    assert header == f"PS (simulated raters; {int((study.hits()['kind'] == 'study').sum())} clips x 3)"
    assert cells[REF] == "0.50" and cells["body-lbs"].startswith(f"{data['ps']['body-lbs']['ps']:.2f} [")
    assert "not people's judgements" in note


def test_a_study_whose_store_lacks_a_cell_or_metric_is_refused_by_name(sim_study):
    study, _ = sim_study
    hits = study.hits()
    column = "left_cell" if hits.loc[0, "left_method"] != GROUND_TRUTH else "right_cell"
    original = hits.loc[0, column]
    hits.loc[0, column] = "no-such-cell"
    study.write_hits(hits)
    with pytest.raises(StudyError, match=r"clip clip000: the results store .* has no finished cell 'no-such-cell'"):
        simulate_raters(study)
    with pytest.raises(StudyError, match="higher-is-better"):
        simulate_raters(study, metric="iou")
    hits.loc[0, column] = original
    hits.loc[0, "frames"] = "999"
    study.write_hits(hits)
    with pytest.raises(StudyError, match="clip clip000: cell .* has no chamfer_cm scores for .* frame\\(s\\) 999"):
        simulate_raters(study)
    assert not (study.answers_dir / "simulated.csv").exists()
