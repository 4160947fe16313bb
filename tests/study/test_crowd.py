"""Crowd-sourcing: the upload batch and question template, and importing a batch's results."""
from html.parser import HTMLParser

import pandas as pd
import pytest

from avatarbench.study.crowd import export_batch, import_results
from avatarbench.study.folder import ANSWER_COLUMNS, StudyError
from tests.study.conftest import needs_browser


class _Inputs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.inputs, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "input":
            self.inputs.append(dict(attrs))


def test_export_lists_every_clip_with_its_url_and_a_template_with_three_choices(built_study):
    hits = built_study.hits()
    assert (hits["kind"] == "catch").any()
    for base in ("https://example.org/s1", "https://example.org/s1/"):
        batch_path, question_path = export_batch(built_study, base)
        batch = pd.read_csv(batch_path, dtype=str)
        assert list(batch.columns) == ["clip_id", "video_url"]
        assert sorted(batch["clip_id"]) == sorted(hits["clip_id"])  # catch trials too
        assert all(url == f"https://example.org/s1/clips/{c}.mp4" for c, url in zip(batch["clip_id"],
                                                                                      batch["video_url"]))
    assert batch_path == built_study.root / "crowd" / "batch.csv"
    page = question_path.read_text()
    parser = _Inputs()
    parser.feed(page)
    radios = [i for i in parser.inputs if i.get("type") == "radio"]
    assert [(r["name"], r["value"]) for r in radios] == [("choice", "left"), ("choice", "right"),
                                                          ("choice", "not_playing")]
    hidden = [i for i in parser.inputs if i.get("type") == "hidden"]
    assert hidden == [{"type": "hidden", "name": "clip_id", "value": "${clip_id}"}]
    assert "video" in parser.tags and 'src="${video_url}"' in page
    assert "Cloth-deformation Evaluation" in page and "Not playing" in page and "more realistic" in page
    assert 'form-action="submit"' in page
    for name in ("body-lbs", "nearest-frame", "ground-truth"):
        assert name not in page and name not in batch_path.read_text()  # nothing says which side is which


def test_export_refuses_a_relative_base_url(built_study):
    with pytest.raises(StudyError, match="not an absolute URL"):
        export_batch(built_study, "clips")


def _results(rows: list[tuple], extra: bool = True) -> pd.DataFrame:
    """A batch results file as a crowd platform writes it (with columns the import ignores)."""
    frame = pd.DataFrame(rows, columns=["HITId", "AssignmentId", "WorkerId", "Input.clip_id", "Answer.choice",
                                        "SubmitTime"])
    if extra:
        frame.insert(0, "Title", "Cloth-deformation Evaluation")
        frame["Input.video_url"] = "https://example.org/x.mp4"
        frame["Reward"] = "$0.05"
    return frame


@pytest.fixture
def answered(built_study, tmp_path):
    """A hand-made results file: 3 good answers, a duplicate, an unknown clip and a bad choice."""
    hits = built_study.hits().set_index("clip_id")
    a, b = list(hits.index[:2])
    rows = [
        ("H1", "A1", "W1", a, "left", "Wed Dec 16 06:40:00 PST 2026"),     # line 2
        ("H2", "A2", "W1", b, "right", "Wed Dec 16 06:30:10 PST 2026"),    # line 3: W1's first answer
        ("H1", "A3", "W2", a, "not_playing", "Wed Dec 16 07:00:00 PST 2026"),  # line 4
        ("H1", "A4", "W2", a, "right", "Wed Dec 16 07:05:00 PST 2026"),    # line 5: W2 answers clip a again
        ("H9", "A5", "W3", "0000000000", "left", ""),                      # line 6: no such clip
        ("H2", "A6", "W3", b, "maybe", ""),                                # line 7: not a choice
    ]
    path = tmp_path / "batch1.csv"
    _results(rows).to_csv(path, index=False)
    return built_study, path, hits, a, b


def test_import_accepts_good_answers_and_reports_the_rest(answered):
    study, path, hits, a, b = answered
    report = import_results(study, path)
    assert (len(report.accepted), len(report.duplicates), len(report.unknown_clips), len(report.invalid)) == \
        (3, 1, 1, 1)
    assert [r.line for r in report.duplicates] == [5] and report.duplicates[0].worker_id == "W2"
    assert [r.line for r in report.unknown_clips] == [6] and report.unknown_clips[0].clip_id == "0000000000"
    assert [r.line for r in report.invalid] == [7] and report.invalid[0].choice == "maybe"
    assert report.path == study.root / "answers" / "crowd-batch1.csv" and report.name == "crowd-batch1"
    stored = pd.read_csv(report.path, dtype=str, keep_default_na=False)
    assert list(stored.columns) == list(ANSWER_COLUMNS)
    got = {(r.worker_id, r.clip_id): r for r in stored.itertuples()}
    assert set(got) == {("W1", a), ("W1", b), ("W2", a)}
    assert got[("W1", a)].choice == "left" and got[("W1", a)].chosen_method == hits.loc[a, "left_method"]
    assert got[("W1", b)].choice == "right" and got[("W1", b)].chosen_method == hits.loc[b, "right_method"]
    assert got[("W2", a)].choice == "not_playing" and got[("W2", a)].chosen_method == ""
    assert hits.loc[a, "left_method"] != hits.loc[a, "right_method"]
    assert {r.source for r in got.values()} == {"human"} and {r.origin for r in got.values()} == {"crowd"}
    assert got[("W1", b)].answered_at == "2026-12-16T14:30:10+00:00"  # PST is UTC-8
    assert (got[("W1", b)].position, got[("W1", a)].position, got[("W2", a)].position) == ("1", "2", "1")
    assert got[("W2", a)].assignment_id == "A3"  # the first of W2's two answers is kept
    assert len(study.answers(source="human")) == 3
    text = report.summary()
    assert "accepted 3" in text and "1 duplicate" in text and "1 unknown clip" in text and "1 invalid" in text
    assert "line 5" in text and "line 6" in text and "line 7" in text


def test_reimport_replaces_its_set_and_other_sets_duplicates_are_rejected(answered):
    study, path, _, a, b = answered
    first = pd.read_csv(import_results(study, path).path, dtype=str)
    again = import_results(study, path)
    assert len(again.accepted) == 3 and not any(r.reason.startswith("this worker's answer") for r in again.duplicates)
    pd.testing.assert_frame_equal(pd.read_csv(again.path, dtype=str), first)
    assert [p.name for p in study.answer_files()] == ["crowd-batch1.csv"]
    other = import_results(study, path, name="second")
    assert other.path.name == "crowd-second.csv" and len(other.accepted) == 0
    assert sorted(r.line for r in other.duplicates) == [2, 3, 4, 5]
    assert all("answer set 'crowd-batch1'" in r.reason for r in other.duplicates)  # W2 answered clip a there
    assert len(study.answers(source="human")) == 3


def test_a_results_file_missing_a_column_is_refused(answered, tmp_path):
    study, path, *_ = answered
    frame = pd.read_csv(path, dtype=str)
    bad = tmp_path / "bad.csv"
    frame.drop(columns=["WorkerId"]).to_csv(bad, index=False)
    with pytest.raises(StudyError, match=r"bad.csv: missing required column\(s\) WorkerId"):
        import_results(study, bad)
    frame.drop(columns=["Answer.choice"]).to_csv(bad, index=False)
    with pytest.raises(StudyError, match=r"bad.csv: no answer column: .*Answer.choice, Answer.choice.<value>, "
                                         r"Answer.taskAnswers"):
        import_results(study, bad)
    assert study.answer_files() == []


def test_a_results_file_of_another_study_is_refused(built_study, tmp_path):
    path = tmp_path / "foreign.csv"
    _results([("H1", "A1", "W1", "aaaaaaaaaa", "left", ""), ("H2", "A2", "W1", "bbbbbbbbbb", "right", "")],
             extra=False).to_csv(path, index=False)
    with pytest.raises(StudyError, match="none of its 2 answers' clips"):
        import_results(built_study, path)


def _platform_file(path, study, rows: list[dict]) -> None:
    """A batch results file in Mechanical Turk's full layout: every platform column, the batch's
    ``Input.*`` and the flattened form's ``Answer.*`` columns (in alphabetical order, one
    true/false column per choice), ``Approve`` and ``Reject``, every field quoted (a title and
    a feedback with commas, a feedback across two lines)."""
    import csv

    from avatarbench.study.crowd import PLATFORM_COLUMNS

    flags = ["Answer.choice.left", "Answer.choice.not_playing", "Answer.choice.right"]
    header = [*PLATFORM_COLUMNS, "Input.clip_id", "Input.video_url", *flags, "Answer.clip_id", "Approve", "Reject"]
    with open(path, "w", newline="") as f:
        writer = csv.writer(f, quoting=csv.QUOTE_ALL)
        writer.writerow(header)
        for k, row in enumerate(rows):
            base = {c: "" for c in header}
            base.update({"HITId": f"H{row['clip']}", "HITTypeId": "T1", "Title": "Cloth-deformation Evaluation, left or right",
                         "Reward": "$0.05", "AssignmentId": f"A{k}", "AssignmentStatus": "Approved",
                         "AcceptTime": "Wed Dec 16 06:29:00 PST 2026", "WorkTimeInSeconds": "70",
                         "SubmitTime": f"Wed Dec 16 06:{30 + k:02d}:10 PST 2026",
                         "LifetimeApprovalRate": "100% (12/12)", "Input.clip_id": row["clip"],
                         "Input.video_url": f"https://example.org/clips/{row['clip']}.mp4",
                         "Answer.clip_id": row["clip"]})
            base.update({k2: v for k2, v in row.items() if k2 not in ("clip", "choice")})
            base.update({f: str(f == f"Answer.choice.{row['choice']}").lower() for f in flags})
            writer.writerow([base[c] for c in header])


def test_the_platforms_full_results_file_stores_only_accepted_answers_and_reports_the_rest(built_study, tmp_path):
    hits = built_study.hits()
    study_clips = hits.loc[hits["kind"] == "study", "clip_id"].tolist()
    catch = hits[hits["kind"] == "catch"].iloc[0]
    catch_side = "left" if catch["left_method"] != "ground-truth" else "right"  # the side that is not the truth
    rows = [
        {"clip": study_clips[0], "WorkerId": "W1", "choice": "left"},
        {"clip": study_clips[1], "WorkerId": "W1", "choice": "right", "AssignmentStatus": "Submitted"},
        {"clip": study_clips[0], "WorkerId": "W2", "choice": "right", "AssignmentStatus": "Rejected",
         "RejectionTime": "Thu Dec 17 09:00:00 PST 2026", "RequesterFeedback": "answered in 2 s,\nevery clip left"},
        {"clip": study_clips[1], "WorkerId": "W3", "choice": "left", "AssignmentStatus": "Submitted",
         "Reject": "failed the catch trials, sorry"},
        {"clip": catch["clip_id"], "WorkerId": "W4", "choice": catch_side},  # fails the catch trial ...
        {"clip": study_clips[2], "WorkerId": "W4", "choice": "left"},        # ... and answers a study clip
        {"clip": study_clips[2], "WorkerId": "W5", "choice": "left", "Answer.clip_id": study_clips[3]},
    ]
    path = tmp_path / "Batch_1_batch_results.csv"
    _platform_file(path, built_study, rows)
    report = import_results(built_study, path, name="full")
    assert [r.line for r in report.rejected_assignments] == [4, 6]  # line 4's feedback runs onto line 5
    assert [r.worker_id for r in report.rejected_assignments] == ["W2", "W3"]
    assert [(r.worker_id, r.line) for r in report.invalid] == [("W5", 9)]  # the form sent back another clip
    stored = pd.read_csv(report.path, dtype=str, keep_default_na=False)
    assert sorted(zip(stored["worker_id"], stored["clip_id"])) == sorted(
        [("W1", study_clips[0]), ("W1", study_clips[1]), ("W4", catch["clip_id"]), ("W4", study_clips[2])])
    text = report.summary()
    assert "accepted 4" in text and "2 assignment(s) rejected on the platform" in text and "rejected 3" in text

    strict = import_results(built_study, path, name="full", drop_flagged=True)
    assert sorted(strict.accepted["worker_id"]) == ["W1", "W1"]
    assert [(r.worker_id, r.line) for r in strict.flagged] == [("W4", 7), ("W4", 8)]
    assert "1 of 1 catch trials" in strict.flagged[0].reason
    assert "2 answer(s) of raters flagged by the catch trials" in strict.summary()
    assert len(pd.read_csv(strict.path, dtype=str)) == 2  # the set was replaced, W4 left out


@pytest.mark.parametrize("encoding", ["flags", "json"])
def test_a_choice_serialised_as_flags_or_as_the_forms_json_is_read_the_same(built_study, tmp_path, encoding):
    import json

    clips = built_study.hits().loc[lambda h: h["kind"] == "study", "clip_id"].tolist()[:3]
    choices = ["left", "right", "not_playing"]
    frame = pd.DataFrame({"HITId": ["H1", "H2", "H3"], "AssignmentId": ["A1", "A2", "A3"], "WorkerId": "W1",
                          "Input.clip_id": clips})
    if encoding == "flags":
        for value in choices:
            frame[f"Answer.choice.{value}"] = ["true" if c == value else "false" for c in choices]
    else:
        frame["Answer.taskAnswers"] = [json.dumps([{"choice": {v: v == c for v in choices}, "clip_id": clip}])
                                       for c, clip in zip(choices, clips)]
    path = tmp_path / f"{encoding}.csv"
    frame.to_csv(path, index=False)
    report = import_results(built_study, path)
    assert report.rejected == 0 and list(report.accepted["choice"]) == choices


# crowd-form's flattened serialisation of the native inputs inside it, as public parsers of real
# results files read it: a radio or checkbox becomes "name.value" = checked, any other input
# "name" = value (docs/study.md)
SERIALISE_FORM = """
const out = {};
for (const el of document.querySelector('crowd-form').querySelectorAll('input[name], textarea[name], select[name]')) {
  if (el.type === 'radio' || el.type === 'checkbox') out[el.name + '.' + el.value] = el.checked;
  else out[el.name] = el.value;
}
return out;
"""


@needs_browser
def test_the_question_with_a_batch_row_sends_back_exactly_the_columns_that_import_reads(built_study, tmp_path,
                                                                                       browser):
    from selenium.webdriver.common.by import By

    batch_path, question_path = export_batch(built_study, "https://example.org/s1")
    row = pd.read_csv(batch_path, dtype=str).iloc[0]
    # what the platform does for one HIT: every ${column} replaced by the batch row's value
    page = question_path.read_text().replace("${clip_id}", row["clip_id"]).replace("${video_url}", row["video_url"])
    assert "${" not in page
    # the worker's browser fetches Amazon's crowd elements from its CDN; this machine has no network
    page = page.replace('<script src="https://assets.crowd.aws/crowd-html-elements.js"></script>', "")
    (tmp_path / "hit.html").write_text(page)
    browser.get((tmp_path / "hit.html").as_uri())
    assert browser.find_element(By.TAG_NAME, "video").get_attribute("src") == row["video_url"]
    browser.find_element(By.XPATH, "//label[normalize-space()='Right']").click()
    sent = browser.execute_script(SERIALISE_FORM)
    assert sent == {"choice.left": False, "choice.right": True, "choice.not_playing": False,
                    "clip_id": row["clip_id"]}

    answers = {f"Answer.{k}": str(v).lower() if isinstance(v, bool) else v for k, v in sorted(sent.items())}
    results = pd.DataFrame([{"HITId": "H1", "AssignmentId": "A1", "WorkerId": "W1", "AssignmentStatus": "Submitted",
                             "Input.clip_id": row["clip_id"], "Input.video_url": row["video_url"], **answers}])
    path = tmp_path / "results.csv"
    results.to_csv(path, index=False)
    report = import_results(built_study, path)
    hit = built_study.hits().set_index("clip_id").loc[row["clip_id"]]
    assert report.rejected == 0 and report.accepted[["choice", "chosen_method"]].values.tolist() == \
        [["right", hit["right_method"]]]


def test_reported_lines_are_where_records_start_past_line_breaks_and_blank_lines(tmp_path):
    from avatarbench.study.crowd import _record_lines

    path = tmp_path / "r.csv"
    path.write_text('HITId,RequesterFeedback\nH1,"two\nlines"\n\nH2,one\n')
    assert list(_record_lines(path, 2)) == [2, 5]
