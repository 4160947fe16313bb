"""A perceptual-study folder: what every part of `avatarbench.study` reads and writes.

Layout of a study folder ``S`` (made by `avatarbench study build`):

- ``study.json``: the study's identity (`StudyInfo`): suite, results store and its commit,
  reference method, compared methods, raters per clip, seed, clip settings;
- ``hits.csv``: the key (`HIT_COLUMNS`), one row per side-by-side clip: which method is on
  which side. It is never shown to raters: the clips' file names are opaque ids;
- ``clips/<clip_id>.mp4``: the side-by-side videos (H.264);
- ``answers/<name>.csv``: answer sets (`ANSWER_COLUMNS`), one file per import, per web export
  or per simulation, each labelled ``human`` or ``simulated`` in its ``source`` column. Scores
  never mix the two sources.

MetaAvatar's study (supplementary Sec. 5): a rater sees the reference (MetaAvatar) and one
baseline on the same test sequence side by side, sides shuffled, and picks the clip whose
cloth deformation looks more realistic, or "Not playing"; 3 raters per clip.
"""
from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pandas as pd

from avatarbench.geometry import atomic_write_bytes

__all__ = ["StudyInfo", "StudyError", "Study", "HIT_COLUMNS", "ANSWER_COLUMNS", "CHOICES", "SOURCES",
           "STUDY_FORMAT", "GROUND_TRUTH", "open_study"]

STUDY_FORMAT = 1
# a rater's three answers, as the crowd-sourcing template and the web study name them
CHOICES = ("left", "right", "not_playing")
# where answers come from; scores are computed for one source at a time
SOURCES = ("human", "simulated")
# the pseudo-method of catch trials' ground-truth side: the dataset's own clothed meshes
GROUND_TRUTH = "ground-truth"

# hits.csv, one row per clip. kind: "study" (reference vs a method) or "catch" (ground truth vs a
# clearly worse method, to flag careless raters). left_cell / right_cell: the results-store cells
# whose predictions the sides show ("" for the ground truth). frames: the dataset frame indices
# shown, space separated, in order. video: the clip's path relative to the study folder.
HIT_COLUMNS = ("clip_id", "sequence", "left_method", "right_method", "kind", "split", "subject", "cloth_type",
               "action", "left_cell", "right_cell", "frames", "video")
# answers/<name>.csv, one row per answer. choice: one of CHOICES; chosen_method: the method on the
# chosen side ("" for not_playing); position: the answer's place in the rater's sequence of HITs
# (1-based); answered_at: ISO 8601 UTC; origin: crowd | web | simulate; assignment_id: the crowd
# platform's id where there is one.
ANSWER_COLUMNS = ("clip_id", "worker_id", "choice", "chosen_method", "source", "origin", "answered_at", "position",
                  "assignment_id")


class StudyError(ValueError):
    """A study folder or answer file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class StudyInfo:
    """``study.json``: which stored results a study shows and how it is run.

    ``results`` is the results store the clips were rendered from (absolute path), and
    ``results_commit`` the git commit its cells recorded (several, comma separated, if they
    differ). ``methods`` are the methods compared with ``reference``; ``catch_method`` is shown
    against the ground truth in catch trials (None: no catch trials)."""

    suite: str
    results: str
    results_commit: str
    reference: str
    methods: tuple[str, ...]
    raters_per_clip: int = 3
    seed: int = 0
    budget: str = "all"
    catch_method: str | None = "body-lbs"
    fps: float = 10.0
    size: int = 256
    created: str = ""
    format: int = STUDY_FORMAT
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_mapping(cls, data: dict, path: Path) -> "StudyInfo":
        if data.get("format") != STUDY_FORMAT:
            raise StudyError(f"{path}: study format {data.get('format')!r}; this avatarbench reads format "
                             f"{STUDY_FORMAT}")
        missing = [k for k in ("suite", "results", "results_commit", "reference", "methods") if k not in data]
        if missing:
            raise StudyError(f"{path}: missing key(s) {', '.join(missing)}")
        known = {f for f in cls.__dataclass_fields__}
        values = {k: v for k, v in data.items() if k in known}
        values["methods"] = tuple(values["methods"])
        return cls(**values)

    def to_json(self) -> str:
        data = asdict(self)
        data["methods"] = list(self.methods)
        return json.dumps(data, indent=2, sort_keys=True) + "\n"


def _require_columns(frame: pd.DataFrame, columns: tuple[str, ...], where: str) -> None:
    """A `StudyError` naming ``where`` and the columns of ``columns`` that ``frame`` lacks."""
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise StudyError(f"{where}: missing column(s) {', '.join(missing)}")


def _write_csv(path: Path, frame: pd.DataFrame) -> None:
    buf = io.StringIO()
    frame.to_csv(buf, index=False)
    atomic_write_bytes(path, buf.getvalue().encode())


class Study:
    """A study folder on disk: its `StudyInfo`, its HITs and its answer sets."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    @property
    def info_path(self) -> Path:
        return self.root / "study.json"

    @property
    def hits_path(self) -> Path:
        return self.root / "hits.csv"

    @property
    def clips_dir(self) -> Path:
        return self.root / "clips"

    @property
    def answers_dir(self) -> Path:
        return self.root / "answers"

    def info(self) -> StudyInfo:
        """``study.json``, checked."""
        if not self.info_path.is_file():
            raise StudyError(f"{self.root} is not a study folder: no study.json (make one with `avatarbench study "
                             f"build`)")
        try:
            data = json.loads(self.info_path.read_text())
        except json.JSONDecodeError as exc:
            raise StudyError(f"{self.info_path}: not valid JSON ({exc})") from None
        return StudyInfo.from_mapping(data, self.info_path)

    def write_info(self, info: StudyInfo) -> None:
        atomic_write_bytes(self.info_path, info.to_json().encode())

    def hits(self) -> pd.DataFrame:
        """``hits.csv`` with every column as text (``frames`` too), checked for its columns and
        unique clip ids."""
        if not self.hits_path.is_file():
            raise StudyError(f"{self.root}: no hits.csv")
        hits = pd.read_csv(self.hits_path, dtype=str, keep_default_na=False)
        _require_columns(hits, HIT_COLUMNS, str(self.hits_path))
        dup = hits["clip_id"][hits["clip_id"].duplicated()]
        if len(dup):
            raise StudyError(f"{self.hits_path}: clip id(s) {', '.join(sorted(set(dup)))} appear more than once")
        return hits

    def write_hits(self, hits: pd.DataFrame) -> None:
        _require_columns(hits, HIT_COLUMNS, "hits")
        _write_csv(self.hits_path, hits[list(HIT_COLUMNS)])

    def answer_files(self) -> list[Path]:
        return sorted(self.answers_dir.glob("*.csv")) if self.answers_dir.is_dir() else []

    def answers(self, source: str | None = None) -> pd.DataFrame:
        """Every stored answer (all answer sets concatenated), or those of one ``source``."""
        if source is not None and source not in SOURCES:
            raise StudyError(f"unknown answer source {source!r}; sources: {', '.join(SOURCES)}")
        frames = []
        for path in self.answer_files():
            df = pd.read_csv(path, dtype=str, keep_default_na=False)
            _require_columns(df, ANSWER_COLUMNS, str(path))
            frames.append(df[list(ANSWER_COLUMNS)].assign(answer_set=path.stem))
        if not frames:
            return pd.DataFrame(columns=[*ANSWER_COLUMNS, "answer_set"])
        answers = pd.concat(frames, ignore_index=True)
        answers["position"] = pd.to_numeric(answers["position"], errors="coerce").astype("Int64")
        return answers if source is None else answers[answers["source"] == source].reset_index(drop=True)

    def write_answers(self, name: str, answers: pd.DataFrame) -> Path:
        """Store an answer set as ``answers/<name>.csv`` (atomically; an existing set of that
        name is replaced). Every row must have a known choice and source."""
        _require_columns(answers, ANSWER_COLUMNS, "answers")
        bad = sorted(set(answers["choice"]) - set(CHOICES)) + sorted(set(answers["source"]) - set(SOURCES))
        if bad:
            raise StudyError(f"answers hold unknown choice(s) or source(s): {', '.join(map(str, bad))}")
        if answers["source"].nunique() > 1:
            raise StudyError("an answer set holds one source only (human or simulated), never both")
        path = self.answers_dir / f"{name}.csv"
        _write_csv(path, answers[list(ANSWER_COLUMNS)])
        return path


def open_study(root: str | Path) -> Study:
    """The study folder at ``root``, its study.json checked."""
    study = Study(root)
    study.info()
    return study
