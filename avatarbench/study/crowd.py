"""Crowd-sourcing a study: the upload batch and question template out, the batch results in.

`export_batch` writes ``crowd/batch.csv`` (``clip_id, video_url``: one row per clip, catch
trials among them in a seeded order, indistinguishable) and ``crowd/question.html``, a question
template in the layout of MetaAvatar's Amazon Mechanical Turk study (supplementary Sec. 5,
Fig. 1): a title, the instruction, the side-by-side video and, on its right, the choices
left / right / not playing and a submit button. The template uses the platform's ``${name}``
placeholders for the batch's columns and answers with a native radio group ``choice``
(``left``, ``right`` or ``not_playing``) and a hidden ``clip_id`` inside a ``crowd-form`` with
``answer-format="flatten-objects"``, which the results file carries as ``Answer.choice.left``,
``Answer.choice.right``, ``Answer.choice.not_playing`` (true / false) and ``Answer.clip_id``
(the serialisation that public parsers of real results files read; docs/study.md).

`import_results` reads the platform's batch results file as it is downloaded (every column of
`PLATFORM_COLUMNS`, ``Input.*``, ``Answer.*``, ``Approve``, ``Reject``), maps every answer to
the method on the chosen side through ``hits.csv`` and stores the accepted ones as the human
answer set ``answers/crowd-<name>.csv``; it leaves out, and reports, assignments rejected on
the platform, duplicates (a worker answering a clip twice, in this file or in another human
answer set of the study), unknown clips, invalid choices and, when asked, every answer of a
worker the catch trials flag (`ImportReport`).
"""
from __future__ import annotations

import html
import re
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from avatarbench.geometry import atomic_write_bytes
from avatarbench.study.folder import ANSWER_COLUMNS, CHOICES, Study, StudyError

__all__ = ["export_batch", "import_results", "ImportReport", "RejectedAnswer", "RESULT_COLUMNS", "BATCH_COLUMNS",
           "PLATFORM_COLUMNS", "ANSWER_ENCODINGS", "QUESTION_TITLE", "QUESTION_INSTRUCTIONS"]

BATCH_COLUMNS = ("clip_id", "video_url")
# the columns a batch results file must have, besides the answer (`ANSWER_ENCODINGS`); the
# platform writes many more (`PLATFORM_COLUMNS`), of which `import_results` reads
# ``AssignmentStatus`` and ``SubmitTime``
RESULT_COLUMNS = ("HITId", "AssignmentId", "WorkerId", "Input.clip_id")
# the columns of Mechanical Turk's batch results file before its ``Input.*`` and ``Answer.*``
# columns (then ``Approve`` and ``Reject``, which a requester fills to approve or reject on upload)
PLATFORM_COLUMNS = ("HITId", "HITTypeId", "Title", "Description", "Keywords", "Reward", "CreationTime", "MaxAssignments",
                    "RequesterAnnotation", "AssignmentDurationInSeconds", "AutoApprovalDelayInSeconds", "Expiration",
                    "NumberOfSimilarHITs", "LifetimeInSeconds", "AssignmentId", "WorkerId", "AssignmentStatus",
                    "AcceptTime", "SubmitTime", "AutoApprovalTime", "ApprovalTime", "RejectionTime",
                    "RequesterFeedback", "WorkTimeInSeconds", "LifetimeApprovalRate", "Last30DaysApprovalRate",
                    "Last7DaysApprovalRate")
# how a results file may carry the choice: one column with the value (a native radio group
# in a flattened crowd-form), one true/false column per value (a radio group serialised as an
# object, then flattened), or the crowd-form's unflattened JSON in one column
ANSWER_ENCODINGS = ("Answer.choice", "Answer.choice.<value>", "Answer.taskAnswers")
# the random stream of the batch's row order: numpy default_rng([study seed, _BATCH_ORDER])
_BATCH_ORDER = 6

QUESTION_TITLE = "Cloth-deformation Evaluation"
# MetaAvatar's instructions (supplementary Fig. 1), in our words
QUESTION_INSTRUCTIONS = (
    "Each task shows two video clips side by side. Choose the clip, left or right, in which the "
    "deformation of the clothing looks more realistic.",
    "Give your choice with the buttons on the right and send it with the Submit button. If the video "
    "does not play, choose \u201cNot playing\u201d.",
)
_CHOICE_LABELS = {"left": "Left", "right": "Right", "not_playing": "Not playing"}


def _question_html() -> str:
    instructions = "".join(f"<p>{html.escape(p)}</p>" for p in QUESTION_INSTRUCTIONS)
    radios = "".join(
        f'<label class="choice"><input type="radio" name="choice" value="{c}" required> '
        f"{html.escape(_CHOICE_LABELS[c])}</label>" for c in CHOICES)
    return f"""<!-- avatarbench perceptual study: a question template for a crowd-sourcing batch.
     ${{clip_id}} and ${{video_url}} are filled from batch.csv. The flattened crowd-form sends the
     radio group back as Answer.choice.left, Answer.choice.right and Answer.choice.not_playing
     (true for the one chosen) and the clip as Answer.clip_id; avatarbench study import reads them. -->
<script src="https://assets.crowd.aws/crowd-html-elements.js"></script>
<style>
  .study {{ font-family: sans-serif; max-width: 1100px; }}
  .task {{ display: flex; gap: 24px; align-items: flex-start; }}
  .task video {{ flex: 1 1 auto; max-width: 800px; width: 100%; background: #fff; border: 1px solid #ccc; }}
  .choices {{ display: flex; flex-direction: column; gap: 12px; min-width: 160px; }}
  .choice {{ font-size: 1.1em; }}
</style>
<crowd-form answer-format="flatten-objects">
  <div class="study">
    <h2>{html.escape(QUESTION_TITLE)}</h2>
    <div class="instructions">{instructions}</div>
    <div class="task">
      <video src="${{video_url}}" controls autoplay loop muted playsinline></video>
      <div class="choices">
        {radios}
        <input type="hidden" name="clip_id" value="${{clip_id}}">
        <crowd-button form-action="submit" variant="primary">Submit</crowd-button>
      </div>
    </div>
  </div>
</crowd-form>
"""


def export_batch(study: Study, base_url: str) -> tuple[Path, Path]:
    """Write ``crowd/batch.csv`` (``clip_id``, ``video_url``: ``base_url`` joined with the
    clip's ``clips/<clip_id>.mp4``) and ``crowd/question.html`` in ``study``'s folder; returns
    both paths. Every clip is listed, catch trials too, in an order drawn from the study's
    seed (never hits.csv's, which groups a sequence's clips). Upload the study's ``clips/``
    folder so that ``base_url`` serves it."""
    info = study.info()
    hits = study.hits()
    base = str(base_url).strip()
    if not re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://\S+$", base):
        raise StudyError(f"base URL {base_url!r} is not an absolute URL (such as https://example.org/study/)")
    missing = [v for v in hits["video"] if not (study.root / v).is_file()]
    if missing:
        raise StudyError(f"{study.root}: {len(missing)} clip(s) missing, e.g. {missing[0]}; build the study again "
                         "to render them")
    order = np.random.default_rng([int(info.seed), _BATCH_ORDER]).permutation(len(hits))
    rows = hits.iloc[order]
    batch = pd.DataFrame({"clip_id": rows["clip_id"].to_numpy(),
                          "video_url": [base.rstrip("/") + "/" + v.lstrip("/") for v in rows["video"]]},
                         columns=list(BATCH_COLUMNS))
    crowd = study.root / "crowd"
    batch_path, question_path = crowd / "batch.csv", crowd / "question.html"
    atomic_write_bytes(batch_path, batch.to_csv(index=False).encode())
    atomic_write_bytes(question_path, _question_html().encode())
    return batch_path, question_path


@dataclass(frozen=True)
class RejectedAnswer:
    """One row of a results file that was not stored: its ``line`` in the file (the header is
    line 1), worker, clip, choice as given, and why."""

    line: int
    worker_id: str
    clip_id: str
    choice: str
    reason: str

    def describe(self) -> str:
        return (f"line {self.line}: worker {self.worker_id or '(none)'}, clip {self.clip_id or '(none)'}, "
                f"choice {self.choice or '(none)'}: {self.reason}")


@dataclass
class ImportReport:
    """What `import_results` did: ``accepted`` (the stored answers, `ANSWER_COLUMNS`), the
    rows left out: ``rejected_assignments`` (rejected by the requester on the platform),
    ``duplicates`` (same worker, same clip), ``unknown_clips``, ``invalid`` rows (a choice not
    in left | right | not_playing, no worker id, or an answer's clip id that is not its HIT's)
    and, with ``drop_flagged``, the answers of raters the catch trials ``flagged``; the answer
    set's ``name`` and ``path``."""

    name: str
    path: Path | None
    accepted: pd.DataFrame
    duplicates: list[RejectedAnswer] = field(default_factory=list)
    unknown_clips: list[RejectedAnswer] = field(default_factory=list)
    invalid: list[RejectedAnswer] = field(default_factory=list)
    source_file: Path | None = None
    rejected_assignments: list[RejectedAnswer] = field(default_factory=list)
    flagged: list[RejectedAnswer] = field(default_factory=list)

    @property
    def rejected(self) -> int:
        return (len(self.duplicates) + len(self.unknown_clips) + len(self.invalid) + len(self.rejected_assignments)
                + len(self.flagged))

    def summary(self, examples: int = 3) -> str:
        """A few lines: how many answers were accepted and where they went, and each kind of
        rejected row with its count and up to ``examples`` of them."""
        total = len(self.accepted) + self.rejected
        where = f" into {self.path}" if self.path is not None else ""
        lines = [f"{self.source_file or 'results'}: {total} answer(s); accepted {len(self.accepted)}{where} "
                 f"(answer set {self.name!r}); rejected {self.rejected}"]
        if len(self.accepted):
            per = self.accepted["choice"].value_counts()
            lines.append("  accepted choices: " + ", ".join(f"{c} {int(per.get(c, 0))}" for c in CHOICES))
        for label, rows in (("assignment(s) rejected on the platform (AssignmentStatus Rejected)",
                             self.rejected_assignments),
                            ("duplicate(s) (same worker, same clip; the first kept)", self.duplicates),
                            ("unknown clip(s) (not in hits.csv)", self.unknown_clips),
                            ("invalid row(s)", self.invalid),
                            ("answer(s) of raters flagged by the catch trials", self.flagged)):
            if rows:
                lines.append(f"  {len(rows)} {label}, e.g.")
                lines += [f"    {r.describe()}" for r in rows[:examples]]
        return "\n".join(lines)


_MTURK_TIME = re.compile(r"^\w{3} (\w{3}) (\d{1,2}) (\d{2}):(\d{2}):(\d{2}) ([A-Z]{2,5}) (\d{4})$")
_ZONES = {"UTC": 0, "GMT": 0, "PST": -8, "PDT": -7, "MST": -7, "MDT": -6, "CST": -6, "CDT": -5, "EST": -5,
          "EDT": -4}
_MONTHS = {m: i + 1 for i, m in enumerate(("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct",
                                           "Nov", "Dec"))}


def _utc_iso(text: str) -> str:
    """A results file's submit time as ISO 8601 UTC ("" when absent or unreadable): Mechanical
    Turk writes ``Wed Dec 16 06:30:10 PST 2026``; ISO times are read as they are."""
    text = (text or "").strip()
    if not text:
        return ""
    m = _MTURK_TIME.match(text)
    if m and m.group(1) in _MONTHS and m.group(6) in _ZONES:
        mon, day, hh, mm, ss, zone, year = m.groups()
        local = datetime(int(year), _MONTHS[mon], int(day), int(hh), int(mm), int(ss),
                         tzinfo=timezone(timedelta(hours=_ZONES[zone])))
        return local.astimezone(timezone.utc).isoformat(timespec="seconds")
    try:
        stamp = pd.Timestamp(text)
    except (ValueError, TypeError):
        return ""
    if pd.isna(stamp):
        return ""
    stamp = stamp.tz_localize("UTC") if stamp.tzinfo is None else stamp.tz_convert("UTC")
    return stamp.to_pydatetime().isoformat(timespec="seconds")


_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def _json_answer(text: str) -> dict:
    """The answer object of a crowd-form's unflattened ``Answer.taskAnswers`` (a JSON list of
    one object); {} when it is empty or unreadable (the row is then invalid)."""
    import json

    try:
        value = json.loads(text) if text.strip() else {}
    except ValueError:
        return {}
    if isinstance(value, list):
        value = value[0] if value else {}
    return value if isinstance(value, dict) else {}


def _one_choice(value) -> str:
    """A choice as serialised: the value itself, or an object of value -> checked flags (the
    one checked value; several or none joined, which no choice matches)."""
    if isinstance(value, dict):
        return "|".join(str(k) for k, on in value.items() if on is True or str(on).lower() == "true")
    return "" if value is None else str(value).strip()


def _answers(rows: pd.DataFrame, path: Path) -> tuple[pd.Series, pd.Series]:
    """Each row's choice as given and the clip id its form sent back ("" when it sends none),
    from whichever of `ANSWER_ENCODINGS` the file uses; `StudyError` when it has none."""
    echoed = rows["Answer.clip_id"].astype(str).str.strip() if "Answer.clip_id" in rows.columns else None
    flags = [c for c in rows.columns if c.startswith("Answer.choice.")]
    if "Answer.choice" in rows.columns:
        choices = rows["Answer.choice"].astype(str).str.strip()
    elif flags:
        choices = rows[flags].apply(lambda r: _one_choice({c[len("Answer.choice."):]: v for c, v in r.items()}), axis=1)
    elif "Answer.taskAnswers" in rows.columns:
        objects = rows["Answer.taskAnswers"].map(_json_answer)
        choices = objects.map(lambda o: _one_choice(o.get("choice")))
        if echoed is None:
            echoed = objects.map(lambda o: _one_choice(o.get("clip_id")))
    else:
        raise StudyError(f"{path}: no answer column: a batch results file carries the choice as "
                         f"{', '.join(ANSWER_ENCODINGS)} (export the question template with `avatarbench study "
                         "export` and use it as the project's layout)")
    return choices.astype(str), (echoed if echoed is not None else pd.Series("", index=rows.index)).astype(str)


def import_results(study: Study, results_csv: Path, *, name: str | None = None,
                   drop_flagged: bool = False) -> ImportReport:
    """Store a crowd-sourcing batch results file as the human answer set
    ``answers/crowd-<name>.csv`` (``name`` defaults to the file's stem) and report what was
    accepted and left out.

    The file is read as the platform writes it (`PLATFORM_COLUMNS`, ``Input.*``, ``Answer.*``,
    ``Approve``, ``Reject``; quoted fields may hold commas and line breaks); it needs
    `RESULT_COLUMNS` and an answer in one of `ANSWER_ENCODINGS`. Each row's ``Input.clip_id``
    is looked up in hits.csv and its choice mapped to the method on that side
    (``chosen_method``; "" for not_playing). Left out, in this order: an assignment the
    requester rejected on the platform (``AssignmentStatus`` ``Rejected``, or a reason in the
    ``Reject`` column); an unknown clip; an invalid row (a choice other than left | right |
    not_playing, no worker id, or a clip id sent back by the form that is not the HIT's); a
    duplicate, i.e. a worker's second answer to a clip in this file (the first is kept) or an
    answer to a clip the worker already answered in another human answer set. With
    ``drop_flagged``, every answer of a worker whom this file's catch trials flag
    (`avatarbench.study.score.catch_report`) is left out too. ``position`` numbers each
    worker's answers in submit order (``SubmitTime``, else file order), ``answered_at`` is the
    submit time in UTC. Importing the same file again replaces its answer set. Raises
    `StudyError` for a file that cannot be read, one missing a required column (named) or an
    answer column, an empty one, or one none of whose clips belong to this study."""
    results_csv = Path(results_csv)
    set_name = name if name is not None else results_csv.stem
    set_name = set_name if set_name.startswith("crowd-") else f"crowd-{set_name}"
    if not _NAME.match(set_name):
        raise StudyError(f"answer set name {set_name!r}: use letters, digits, '.', '_' and '-' only")
    hits = study.hits().set_index("clip_id")
    if not results_csv.is_file():
        raise StudyError(f"{results_csv}: no such results file")
    try:
        rows = pd.read_csv(results_csv, dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise StudyError(f"{results_csv}: not a readable CSV file ({type(exc).__name__}: {exc})") from None
    missing = [c for c in RESULT_COLUMNS if c not in rows.columns]
    if missing:
        raise StudyError(f"{results_csv}: missing required column(s) {', '.join(missing)} (a batch results file "
                         f"has {', '.join(RESULT_COLUMNS)} and an answer column)")
    if rows.empty:
        raise StudyError(f"{results_csv}: no answers (only a header)")
    # a quoted field may span lines: a row's line is where its record starts in the file
    rows = rows.assign(_line=_record_lines(results_csv, len(rows)))
    for col in RESULT_COLUMNS:
        rows[col] = rows[col].astype(str).str.strip()
    choices, echoed = _answers(rows, results_csv)
    known = rows["Input.clip_id"].isin(hits.index)
    if not known.any():
        raise StudyError(f"{results_csv}: none of its {len(rows)} answers' clips is in {study.hits_path}; are they "
                         "another study's results?")
    status = rows["AssignmentStatus"].str.strip() if "AssignmentStatus" in rows.columns else pd.Series("", index=rows.index)
    reject_reason = rows["Reject"].str.strip() if "Reject" in rows.columns else pd.Series("", index=rows.index)

    # the clips each worker already answered in the study's other human answer sets
    stored = study.answers(source="human")
    stored = stored[stored["answer_set"] != set_name]
    earlier = {(w, c): s for w, c, s in zip(stored["worker_id"], stored["clip_id"], stored["answer_set"])}

    submitted = rows["SubmitTime"].map(_utc_iso) if "SubmitTime" in rows.columns else pd.Series("", index=rows.index)
    rejected_assignments, duplicates, unknown, invalid, kept = [], [], [], [], []
    first_line: dict[tuple[str, str], int] = {}
    for i, r in rows.iterrows():
        worker, clip, raw = r["WorkerId"], r["Input.clip_id"], choices.loc[i]
        choice = raw.lower()

        def reject(into: list, reason: str) -> None:
            into.append(RejectedAnswer(int(r["_line"]), worker, clip, raw, reason))

        if status.loc[i].lower() == "rejected":
            reject(rejected_assignments, "the assignment was rejected on the platform")
        elif reject_reason.loc[i]:
            reject(rejected_assignments, f"marked for rejection in the Reject column ({reject_reason.loc[i]!r})")
        elif clip not in hits.index:
            reject(unknown, "clip not in this study's hits.csv")
        elif choice not in CHOICES:
            reject(invalid, f"choice must be one of {', '.join(CHOICES)}")
        elif not worker:
            reject(invalid, "no worker id")
        elif echoed.loc[i] and echoed.loc[i] != clip:
            reject(invalid, f"the form sent back clip {echoed.loc[i]!r}, not its HIT's Input.clip_id")
        elif (worker, clip) in first_line:
            reject(duplicates, f"this worker already answered this clip on line {first_line[(worker, clip)]}")
        elif (worker, clip) in earlier:
            reject(duplicates, f"this worker's answer to this clip is already stored in answer set "
                               f"{earlier[(worker, clip)]!r}")
        else:
            first_line[(worker, clip)] = int(r["_line"])
            hit = hits.loc[clip]
            chosen = {"left": hit["left_method"], "right": hit["right_method"], "not_playing": ""}[choice]
            kept.append({"clip_id": clip, "worker_id": worker, "choice": choice, "chosen_method": chosen,
                         "source": "human", "origin": "crowd", "answered_at": submitted.loc[i],
                         "position": 0, "assignment_id": r["AssignmentId"], "_line": int(r["_line"]), "_raw": raw})
    accepted = pd.DataFrame(kept, columns=[*ANSWER_COLUMNS, "_line", "_raw"])
    flagged: list[RejectedAnswer] = []
    if drop_flagged and len(accepted):
        from avatarbench.study.score import catch_report

        catch = catch_report(accepted, study.hits()).set_index("worker_id")
        out = set(catch.index[catch["flagged"].astype(bool)])
        for _, r in accepted[accepted["worker_id"].isin(out)].iterrows():
            c = catch.loc[r["worker_id"]]
            flagged.append(RejectedAnswer(int(r["_line"]), r["worker_id"], r["clip_id"], r["_raw"],
                                          f"the worker chose the catch method in {int(c.chose_catch)} of "
                                          f"{int(c.trials)} catch trials"))
        accepted = accepted[~accepted["worker_id"].isin(out)]
    if len(accepted):
        # each worker's answers in the order submitted (file order where times are missing)
        timed = accepted["answered_at"] != ""
        order_key = accepted["answered_at"].where(timed, "~")  # untimed after timed, then by line
        accepted = accepted.assign(_key=order_key).sort_values(["worker_id", "_key", "_line"])
        accepted["position"] = accepted.groupby("worker_id").cumcount() + 1
        accepted = accepted.sort_values("_line")
    accepted = accepted[list(ANSWER_COLUMNS)].reset_index(drop=True)
    accepted["position"] = accepted["position"].astype(int)
    path = study.write_answers(set_name, accepted)
    return ImportReport(name=set_name, path=path, accepted=accepted, duplicates=duplicates, unknown_clips=unknown,
                        invalid=invalid, source_file=results_csv, rejected_assignments=rejected_assignments,
                        flagged=sorted(flagged, key=lambda a: a.line))


def _record_lines(path: Path, n_records: int) -> np.ndarray:
    """The line of the file on which each of its ``n_records`` data records starts (the header
    is line 1): a quoted field with a line break makes a record span several lines."""
    import csv

    starts, header = [], False
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        reader = csv.reader(f)
        line = 1
        for row in reader:
            if row and header:  # blank lines are no records (pandas skips them too)
                starts.append(line)
            header = header or bool(row)
            line = reader.line_num + 1
    starts = starts[:n_records]
    return np.asarray(starts + [0] * (n_records - len(starts)), dtype=int)
