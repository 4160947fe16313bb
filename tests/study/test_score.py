"""Perceptual-study scores on hand-made study folders whose answers have known counts: PS against
MetaAvatar's formula, the bootstrap, Bradley-Terry, Fleiss' kappa, catch trials, and one source
at a time."""
import json
import math

import numpy as np
import pandas as pd
import pytest

from avatarbench.study.folder import GROUND_TRUTH, HIT_COLUMNS, Study, StudyError, StudyInfo
from avatarbench.study.score import (bradley_terry, catch_report, fleiss_agreement, perceptual_scores, score_study,
                                     store_study_scores)

REF = "metaavatar"


def _hit(clip_id: str, left: str, right: str, kind: str = "study") -> dict:
    row = {c: "" for c in HIT_COLUMNS}
    row.update(clip_id=clip_id, sequence="interpolation/walk", left_method=left, right_method=right, kind=kind,
               split="interpolation", subject="00032", cloth_type="shortlong", action="walk",
               left_cell="" if left == GROUND_TRUTH else f"cell-{left}",
               right_cell="" if right == GROUND_TRUTH else f"cell-{right}", frames="0 1 2",
               video=f"clips/{clip_id}.mp4")
    return row


def _answer(clip_id: str, worker: str, choice: str, source: str = "human") -> dict:
    return {"clip_id": clip_id, "worker_id": worker, "choice": choice, "chosen_method": "", "source": source,
            "origin": "crowd" if source == "human" else "simulate", "answered_at": "2024-01-01T00:00:00Z",
            "position": 1, "assignment_id": ""}


def _study(tmp_path, hits: list[dict], answer_sets: dict[str, list[dict]], raters_per_clip: int = 3) -> Study:
    study = Study(tmp_path / "study")
    (tmp_path / "results").mkdir(parents=True, exist_ok=True)
    methods = sorted({h["left_method"] for h in hits} | {h["right_method"] for h in hits} - {REF, GROUND_TRUTH})
    study.write_info(StudyInfo(suite="tiny", results=str(tmp_path / "results"), results_commit="abc123",
                               reference=REF, methods=tuple(methods), raters_per_clip=raters_per_clip))
    study.write_hits(pd.DataFrame(hits))
    for name, rows in answer_sets.items():
        study.write_answers(name, pd.DataFrame(rows))
    return study


def _side(hit: dict, method: str) -> str:
    return "left" if hit["left_method"] == method else "right"


def _pairs(prefix: str, method: str, picks: list[list[str]]) -> tuple[list[dict], list[dict]]:
    """Clips of ``method`` vs the reference, sides alternating; ``picks[k]`` lists clip k's
    answers by what was picked: "m" the method, "r" the reference, "np" not playing."""
    hits, answers = [], []
    for k, clip_picks in enumerate(picks):
        hit = _hit(f"{prefix}{k:02d}", *((method, REF) if k % 2 else (REF, method)))
        hits.append(hit)
        for w, pick in enumerate(clip_picks):
            choice = {"m": _side(hit, method), "r": _side(hit, REF), "np": "not_playing"}[pick]
            answers.append(_answer(hit["clip_id"], f"w{w}", choice))
    return hits, answers


def test_ps_is_the_supplementarys_formula_with_a_bootstrap_interval(tmp_path):
    picks_a = [["m", "r", "r"], ["m", "m", "np"], ["r", "r", "r"], ["np", "np", "m"], ["m", "r", "r"]]
    picks_b = [["r", "r", "r"], ["m", "r", "np"], ["r", "m", "r"], ["r", "r", "r"]]
    hits_a, answers_a = _pairs("a", "nasa", picks_a)
    hits_b, answers_b = _pairs("b", "leap", picks_b)
    study = _study(tmp_path, hits_a + hits_b, {"batch": answers_a + answers_b})
    scores = score_study(study, n_resamples=500).to_dict()
    for method, picks in (("nasa", picks_a), ("leap", picks_b)):
        flat = [p for clip in picks for p in clip]
        m, n, p = len(picks), flat.count("np"), flat.count("m")
        entry = scores["ps"][method]
        assert set(entry) == {"ps", "ci95", "clips", "answers", "not_playing"}
        assert entry["ps"] == pytest.approx(p / (3 * m - n))
        assert (entry["clips"], entry["answers"], entry["not_playing"]) == (m, 3 * m, n)
        lo, hi = entry["ci95"]
        assert lo <= entry["ps"] <= hi and lo < hi
    assert scores["ps"][REF]["ps"] == 0.5 and scores["ps"][REF]["clips"] == 9
    assert scores["source"] == "human" and scores["simulated"] is False and scores["raters"] == 3
    assert scores["study"]["reference"] == REF and scores["answers"] == 27
    assert scores["answers_per_clip"] == {"min": 3, "max": 3}
    # PS below 0.5: the reference was chosen more often (the formula's reading)
    assert scores["ps"]["leap"]["ps"] < 0.5 and scores["bradley_terry"]["leap"]["log_strength"] < 0


def test_the_bootstrap_interval_holds_the_ps_and_shrinks_with_more_clips():
    pattern = [["m", "r", "r"], ["m", "m", "r"], ["r", "r", "r"], ["m", "np", "r"], ["m", "m", "m"]]
    widths = []
    for repeat in (2, 8, 32):
        hits, answers = _pairs("c", "nasa", pattern * repeat)
        ps = perceptual_scores(pd.DataFrame(answers), pd.DataFrame(hits), REF, n_resamples=1000).set_index("method")
        row = ps.loc["nasa"]
        assert row["ps"] == pytest.approx(7 / 14)  # the pattern: 7 of 14 decisive answers pick the method
        assert row["lo"] <= row["ps"] <= row["hi"]
        widths.append(row["hi"] - row["lo"])
    assert widths[0] > widths[1] > widths[2] > 0
    assert widths[2] < 0.5 * widths[0]  # about 1/sqrt(16) of it


def test_bradley_terry_ranks_the_method_chosen_more_often_higher(tmp_path):
    # nasa picked over the reference 90 of 120 times, leap 30 of 120, never "not playing"
    hits_a, answers_a = _pairs("a", "nasa", ([["m", "m", "m"]] * 10 + [["r", "r", "r"]] * 3 + [["r"]]) * 3)
    hits_b, answers_b = _pairs("b", "leap", ([["r", "r", "r"]] * 10 + [["m", "m", "m"]] * 3 + [["m"]]) * 3)
    answers, hits = pd.DataFrame(answers_a + answers_b), pd.DataFrame(hits_a + hits_b)
    bt = bradley_terry(answers, hits, REF, n_resamples=300).set_index("method")
    assert bt.loc[REF, "log_strength"] == 0.0 and bt.loc["nasa", "log_strength"] > 0 > bt.loc["leap", "log_strength"]
    # two items compared only with each other: the maximum-likelihood log-strength is log(wins / losses)
    assert bt.loc["nasa", "log_strength"] == pytest.approx(math.log(30 / 10), abs=0.02)
    assert bt.loc["leap", "log_strength"] == pytest.approx(math.log(10 / 30), abs=0.02)
    assert (bt.loc["nasa", "comparisons"], bt.loc["nasa", "wins"]) == (120, 90)
    for method in ("nasa", "leap"):
        assert bt.loc[method, "lo"] <= bt.loc[method, "log_strength"] <= bt.loc[method, "hi"]
    assert bt.loc["nasa", "lo"] > 0 > bt.loc["leap", "hi"]


def _kappa_by_hand(table: np.ndarray) -> float:
    """Fleiss (1971): P_i = (sum_j n_ij^2 - n) / (n (n - 1)), p_j = sum_i n_ij / (N n),
    kappa = (mean P_i - sum p_j^2) / (1 - sum p_j^2)."""
    n_subjects, n = table.shape[0], table[0].sum()
    p_i = ((table ** 2).sum(axis=1) - n) / (n * (n - 1))
    p_j = table.sum(axis=0) / (n_subjects * n)
    p_e = (p_j ** 2).sum()
    return (p_i.mean() - p_e) / (1 - p_e)


def test_fleiss_kappa_is_one_for_unanimous_raters_and_the_textbook_value_otherwise():
    hits = pd.DataFrame([_hit(f"k{i}", REF, "nasa") for i in range(6)])
    unanimous = [_answer(f"k{i}", f"w{w}", ("left", "right", "not_playing", "left", "right", "right")[i])
                 for i in range(6) for w in range(3)]
    assert fleiss_agreement(pd.DataFrame(unanimous), hits, 3)["kappa"] == pytest.approx(1.0)
    # clip k5 has 2 answers only (left out); k4 has 4 (its first 3 count)
    choices = {"k0": ["left", "left", "right"], "k1": ["right", "right", "right"],
               "k2": ["left", "not_playing", "right"], "k3": ["left", "left", "left"],
               "k4": ["right", "not_playing", "not_playing", "left"], "k5": ["left", "right"]}
    answers = pd.DataFrame([_answer(c, f"w{w}", ch) for c, chs in choices.items() for w, ch in enumerate(chs)])
    table = np.array([[2, 1, 0], [0, 3, 0], [1, 1, 1], [3, 0, 0], [0, 1, 2]])  # left, right, not playing
    got = fleiss_agreement(answers, hits, 3)
    assert got["kappa"] == pytest.approx(_kappa_by_hand(table))
    assert (got["clips"], got["clips_left_out"], got["raters_per_clip"]) == (5, 1, 3)


def test_catch_trials_flag_the_rater_who_picks_the_catch_method(tmp_path):
    hits = [_hit(f"t{i}", *((GROUND_TRUTH, "body-lbs") if i % 2 else ("body-lbs", GROUND_TRUTH)), kind="catch")
            for i in range(4)]
    answers = []
    for i, hit in enumerate(hits):
        answers.append(_answer(hit["clip_id"], "careless", _side(hit, "body-lbs")))
        answers.append(_answer(hit["clip_id"], "careful", _side(hit, GROUND_TRUTH)))
        answers.append(_answer(hit["clip_id"], "once", _side(hit, "body-lbs" if i == 0 else GROUND_TRUTH)))
    study_hits, study_answers = _pairs("s", "nasa", [["m", "r", "r"], ["r", "r", "m"]])
    renamed = {"w0": "careless", "w1": "careful", "w2": "once"}
    study_answers = [{**a, "worker_id": renamed[a["worker_id"]]} for a in study_answers]
    catch = catch_report(pd.DataFrame(answers), pd.DataFrame(hits)).set_index("worker_id")
    assert catch.loc["careless", "share"] == 1.0 and catch.loc["once", "share"] == 0.25
    assert catch["flagged"].to_dict() == {"careless": True, "careful": False, "once": False}
    study = _study(tmp_path, hits + study_hits, {"batch": answers + study_answers})
    kept = score_study(study, n_resamples=200).to_dict()
    assert kept["catch"]["flagged"] == ["careless"] and kept["catch"]["excluded"] == []
    assert kept["ps"]["nasa"]["ps"] == pytest.approx(2 / 6)
    dropped = score_study(study, n_resamples=200, exclude_flagged=True).to_dict()
    assert dropped["catch"]["excluded"] == ["careless"] and dropped["raters"] == 2
    # careless picked nasa in the first study clip: left are careful's and once's answers, 1 of 4 for nasa
    assert dropped["ps"]["nasa"]["ps"] == pytest.approx(1 / 4) and dropped["ps"]["nasa"]["answers"] == 4


def test_scores_use_human_answers_when_there_are_any_and_never_mix_sources(tmp_path):
    hits, human = _pairs("h", "nasa", [["m", "m", "r"], ["m", "r", "r"]])
    simulated = [_answer(a["clip_id"], f"sim-{k % 3 + 1}", _side(h, REF), source="simulated")
                 for k, (a, h) in enumerate(zip(human, [h for h in hits for _ in range(3)]))]
    study = _study(tmp_path, hits, {"simulated": simulated})
    only_sim = score_study(study, n_resamples=100)
    assert only_sim.simulated and only_sim.to_dict()["ps"]["nasa"]["ps"] == 0.0  # the reference every time
    assert "SIMULATED" in only_sim.to_markdown()
    with pytest.raises(StudyError, match="no human answers"):
        score_study(study, source="human")
    study.write_answers("crowd", pd.DataFrame(human))
    picked = score_study(study, n_resamples=100).to_dict()
    assert picked["source"] == "human" and not picked["simulated"] and picked["answers"] == 6
    assert picked["ps"]["nasa"]["ps"] == pytest.approx(3 / 6)
    forced = score_study(study, source="simulated", n_resamples=100).to_dict()
    assert forced["source"] == "simulated" and forced["simulated"] and forced["ps"]["nasa"]["ps"] == 0.0
    path = store_study_scores(study, score_study(study, n_resamples=100))
    assert path == tmp_path / "results" / "perceptual" / "tiny-human.json"
    assert json.loads(path.read_text()) == picked


def test_answers_that_do_not_fit_the_key_are_refused_by_name(tmp_path):
    hits, answers = _pairs("e", "nasa", [["m", "r", "r"]])
    with pytest.raises(StudyError, match="no answers to score"):
        score_study(_study(tmp_path / "empty", hits, {}))
    unknown = _study(tmp_path / "unknown", hits, {"batch": answers + [_answer("nope", "w9", "left")]})
    with pytest.raises(StudyError, match=r"batch: clip id\(s\) nope are not in hits.csv"):
        score_study(unknown)
    twice = _study(tmp_path / "twice", hits, {"one": answers, "two": answers[:1]})
    with pytest.raises(StudyError, match="one, two: a rater answered the same clip more than once .*w0/e00"):
        score_study(twice)
    wrong = [{**answers[0], "chosen_method": "leap"}, *answers[1:]]
    with pytest.raises(StudyError, match="records method 'leap', hits.csv shows"):
        score_study(_study(tmp_path / "wrong", hits, {"batch": wrong}))
    odd = _study(tmp_path / "odd", hits, {"batch": answers})
    path = odd.answers_dir / "batch.csv"
    path.write_text(path.read_text().replace(",human,", ",robot,"))
    with pytest.raises(StudyError, match="batch: unknown source"):
        score_study(odd)


def test_scores_of_a_suite_file_are_stored_under_the_suites_name(tmp_path):
    hits, answers = _pairs("f", "nasa", [["m", "r", "r"]])
    study = _study(tmp_path, hits, {"batch": answers})
    info = study.info()
    study.write_info(StudyInfo(**{**info.__dict__, "suite": str(tmp_path / "suites" / "my-file.yaml"),
                                  "extra": {"suite_name": "tiny"}}))
    scores = score_study(study, n_resamples=50)
    assert scores.to_dict()["study"]["suite"] == "tiny"
    assert store_study_scores(study, scores) == tmp_path / "results" / "perceptual" / "tiny-human.json"
