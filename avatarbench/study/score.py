"""Scores of a perceptual study: MetaAvatar's perceptual score (PS) per method with a bootstrap
interval, Bradley-Terry strengths of all methods, inter-rater agreement (Fleiss' kappa) and the
catch trials that flag careless raters (docs/study.md, "Scores").

PS (MetaAvatar supplementary Sec. 5) of a method B against the reference, over the M ``study``
clips that pair B with the reference: ``PS = P / (A - N)`` with P the answers choosing B, N the
"not playing" answers and A all answers (A = 3M with 3 answers per clip: the supplementary's
``P / (3M - N)``); the reference's PS is 0.5 by definition. Below 0.5 the reference was chosen
more often, i.e. it looked more realistic; the supplementary's sentence says the opposite, which
contradicts its own formula.

Scores are computed from one answer source at a time (human or simulated), never both mixed.
`store_study_scores` writes them into the study's results store, where the suite's tables with
``perceptual: true`` show a PS column (`avatarbench.leaderboard.report`).
"""
from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from avatarbench.geometry import atomic_write_bytes
from avatarbench.leaderboard.report import perceptual_path
from avatarbench.study.folder import CHOICES, GROUND_TRUTH, SOURCES, Study, StudyError, StudyInfo

__all__ = ["StudyScores", "score_study", "store_study_scores", "perceptual_scores", "bradley_terry",
           "fleiss_agreement", "catch_report", "perceptual_path", "suite_name", "REFERENCE_PS", "CATCH_THRESHOLD",
           "BT_ALPHA", "SIMULATION_FILE"]

# the reference's PS, by definition: as often chosen as itself
REFERENCE_PS = 0.5
# a rater who picks the catch method over the ground truth in at least this share of their catch
# trials is flagged: a careful rater picks the ground truth nearly always, a coin flip half the time
CATCH_THRESHOLD = 0.5
# choix's regulariser: a small pseudo-comparison between every pair of methods, so strengths exist
# when a method wins (or loses) every comparison, where the maximum-likelihood estimate diverges
BT_ALPHA = 0.01
# where `avatarbench.study.simulate` records its settings, beside its answer set
SIMULATION_FILE = "simulated.json"
_LEVEL = 0.95
_PS_COLUMNS = ["method", "ps", "lo", "hi", "clips", "answers", "not_playing", "chosen"]
_BT_COLUMNS = ["method", "log_strength", "lo", "hi", "comparisons", "wins"]
_CATCH_COLUMNS = ["worker_id", "trials", "chose_catch", "not_playing", "share", "flagged"]


def _method_seed(method: str) -> int:
    """A stable number per method name, so a method's bootstrap does not depend on the others."""
    return zlib.crc32(method.encode())


def _keyed(answers: pd.DataFrame, hits: pd.DataFrame) -> pd.DataFrame:
    """Answers joined with the key (hits.csv): each answer's clip kind, sides and ``chosen``
    method ("" for not playing), checked: known clips and choices, one answer per rater and
    clip, and a stored ``chosen_method`` that agrees with the key."""
    where = answers["answer_set"] if "answer_set" in answers.columns else pd.Series("answers", index=answers.index)
    unknown = ~answers["clip_id"].isin(hits["clip_id"])
    if unknown.any():
        sets = ", ".join(sorted(set(where[unknown])))
        raise StudyError(f"answer set(s) {sets}: clip id(s) {', '.join(sorted(set(answers['clip_id'][unknown])))} "
                         "are not in hits.csv")
    bad = ~answers["choice"].isin(CHOICES)
    if bad.any():
        raise StudyError(f"answer set(s) {', '.join(sorted(set(where[bad])))}: unknown choice(s) "
                         f"{', '.join(sorted(set(answers['choice'][bad].astype(str))))}; choices: {', '.join(CHOICES)}")
    dup = answers.duplicated(["worker_id", "clip_id"], keep=False)
    if dup.any():
        pairs = answers[dup].drop_duplicates(["worker_id", "clip_id"])
        named = ", ".join(f"{w}/{c}" for w, c in zip(pairs["worker_id"], pairs["clip_id"]))
        raise StudyError(f"answer set(s) {', '.join(sorted(set(where[dup])))}: a rater answered the same clip more "
                         f"than once (worker/clip: {named}); keep one answer set per batch")
    key = hits.set_index("clip_id")[["kind", "left_method", "right_method"]]
    keyed = answers.join(key, on="clip_id")
    keyed["chosen"] = np.where(keyed["choice"] == "left", keyed["left_method"],
                               np.where(keyed["choice"] == "right", keyed["right_method"], ""))
    if "chosen_method" in keyed.columns:
        stored = keyed["chosen_method"].fillna("").astype(str)
        wrong = (stored != "") & (stored != keyed["chosen"])
        if wrong.any():
            row = keyed[wrong].iloc[0]
            raise StudyError(f"answer set {where[wrong].iloc[0]}: clip {row['clip_id']} answer {row['choice']!r} "
                             f"records method {row['chosen_method']!r}, hits.csv shows {row['chosen']!r} on that side")
    return keyed


def _study_clips(hits: pd.DataFrame, reference: str) -> pd.DataFrame:
    """The study clips (kind ``study``) with ``method``, the side that is not the reference."""
    study = hits[hits["kind"] == "study"]
    left, right = study["left_method"] == reference, study["right_method"] == reference
    stray = study[~(left ^ right)]
    if len(stray):
        raise StudyError(f"hits.csv: study clip(s) {', '.join(stray['clip_id'])} do not show the reference "
                         f"{reference!r} on exactly one side")
    return study.assign(method=np.where(left, study["right_method"], study["left_method"]))


def _interval(values: np.ndarray) -> tuple[float, float]:
    values = values[~np.isnan(values)]
    if not len(values):
        return math.nan, math.nan
    lo, hi = np.quantile(values, [(1 - _LEVEL) / 2, 1 - (1 - _LEVEL) / 2])
    return float(lo), float(hi)


def _ratio_bootstrap(chosen: np.ndarray, decisive: np.ndarray, n_resamples: int,
                     rng: np.random.Generator) -> tuple[float, float]:
    """Percentile interval of sum(chosen) / sum(decisive) over clips resampled with replacement."""
    if not len(chosen):
        return math.nan, math.nan
    idx = rng.integers(0, len(chosen), (n_resamples, len(chosen)))
    num, den = chosen[idx].sum(axis=1), decisive[idx].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = np.where(den > 0, num / np.where(den > 0, den, 1), np.nan)
    return _interval(ratios)


def perceptual_scores(answers: pd.DataFrame, hits: pd.DataFrame, reference: str, *, n_resamples: int = 2000,
                      seed: int = 0) -> pd.DataFrame:
    """PS of every method shown against ``reference`` in the study clips (catch trials never
    count): one row per method, the reference first (PS 0.5 by definition), then the methods
    in hits.csv's order, with ``ps`` = P / (A - N), the 95% percentile bootstrap interval
    ``lo``, ``hi`` (clips resampled with replacement, ``n_resamples`` times, numpy
    ``default_rng([seed, crc32(method)])``), ``clips`` (clips with at least one answer),
    ``answers`` (A), ``not_playing`` (N) and ``chosen`` (P). A method without answers gets NaN."""
    clips = _study_clips(hits, reference)
    keyed = _keyed(answers, hits)
    keyed = keyed[keyed["kind"] == "study"].join(clips.set_index("clip_id")["method"], on="clip_id")
    per_clip = (keyed.assign(answers=1, not_playing=(keyed["choice"] == "not_playing").astype(int),
                             chosen_method=(keyed["chosen"] == keyed["method"]).astype(int),
                             chosen_reference=(keyed["chosen"] == reference).astype(int))
                .groupby(["method", "clip_id"], sort=False)[["answers", "not_playing", "chosen_method",
                                                            "chosen_reference"]].sum().reset_index())
    rows = [{"method": reference, "ps": REFERENCE_PS, "lo": REFERENCE_PS, "hi": REFERENCE_PS,
             "clips": len(per_clip), "answers": int(per_clip["answers"].sum()),
             "not_playing": int(per_clip["not_playing"].sum()), "chosen": int(per_clip["chosen_reference"].sum())}]
    for method in dict.fromkeys(clips["method"]):
        g = per_clip[per_clip["method"] == method]
        p, a, n = (g[c].to_numpy(dtype=np.int64) for c in ("chosen_method", "answers", "not_playing"))
        decisive = int(a.sum() - n.sum())
        ps = p.sum() / decisive if decisive > 0 else math.nan
        lo, hi = _ratio_bootstrap(p, a - n, n_resamples, np.random.default_rng([seed, _method_seed(method)]))
        rows.append({"method": method, "ps": float(ps), "lo": lo, "hi": hi, "clips": len(g),
                     "answers": int(a.sum()), "not_playing": int(n.sum()), "chosen": int(p.sum())})
    return pd.DataFrame(rows, columns=_PS_COLUMNS)


def _fit_bradley_terry(wins: np.ndarray, alpha: float) -> np.ndarray:
    import choix

    return np.asarray(choix.ilsr_pairwise_dense(wins.astype(np.float64), alpha=alpha, max_iter=1000))


def bradley_terry(answers: pd.DataFrame, hits: pd.DataFrame, reference: str, *, include_catch: bool = False,
                  n_resamples: int = 2000, seed: int = 0, alpha: float = BT_ALPHA) -> pd.DataFrame:
    """Bradley-Terry log-strengths of every method (the reference included) from every decisive
    pairwise answer (not playing ignored), fitted with choix's ``ilsr_pairwise_dense`` and the
    regulariser ``alpha``, centred so the reference's is 0; a method chosen over another with
    probability q has log-strength log(q / (1 - q)) above it. Catch trials (ground truth vs
    the catch method) are left out unless ``include_catch``: they say who is careful, not
    how the methods compare. The 95% interval is a percentile bootstrap over clips (numpy
    ``default_rng([seed, 1])``); a resample without a method's comparisons leaves it out of
    that method's interval."""
    keyed = _keyed(answers, hits)
    used = hits[hits["kind"] == "study"] if not include_catch else hits[hits["kind"].isin(["study", "catch"])]
    keyed = keyed[keyed["clip_id"].isin(used["clip_id"]) & (keyed["choice"] != "not_playing")]
    methods = list(dict.fromkeys([reference, *used["left_method"], *used["right_method"]]))
    if reference not in set(used["left_method"]) | set(used["right_method"]):
        raise StudyError(f"hits.csv: no clip shows the reference {reference!r}")
    index = {m: i for i, m in enumerate(methods)}
    loser = pd.Series(np.where(keyed["choice"] == "left", keyed["right_method"], keyed["left_method"]),
                      index=keyed.index)
    clip_ids = list(dict.fromkeys(keyed["clip_id"]))
    clip_of = {c: i for i, c in enumerate(clip_ids)}
    per_clip = np.zeros((len(clip_ids), len(methods), len(methods)))
    np.add.at(per_clip, (keyed["clip_id"].map(clip_of).to_numpy(dtype=int),
                         keyed["chosen"].map(index).to_numpy(dtype=int), loser.map(index).to_numpy(dtype=int)), 1)

    def strengths(wins: np.ndarray) -> np.ndarray:
        params = _fit_bradley_terry(wins, alpha)
        compared = (wins.sum(axis=0) + wins.sum(axis=1)) > 0
        return np.where(compared, params - params[0], np.nan)

    wins = per_clip.sum(axis=0)
    point = strengths(wins) if wins.sum() else np.full(len(methods), np.nan)
    draws = np.full((n_resamples, len(methods)), np.nan)
    if len(clip_ids):
        rng = np.random.default_rng([seed, 1])
        for r in range(n_resamples):
            weight = np.bincount(rng.integers(0, len(clip_ids), len(clip_ids)), minlength=len(clip_ids))
            resampled = np.tensordot(weight, per_clip, axes=1)
            if resampled[0].sum() + resampled[:, 0].sum() > 0:  # the reference must be compared to centre on it
                draws[r] = strengths(resampled)
    rows = []
    for i, method in enumerate(methods):
        lo, hi = _interval(draws[:, i])
        if i == 0:
            lo = hi = 0.0 if not math.isnan(point[0]) else math.nan
        rows.append({"method": method, "log_strength": float(point[i]), "lo": lo, "hi": hi,
                     "comparisons": int(wins[i].sum() + wins[:, i].sum()), "wins": int(wins[i].sum())})
    return pd.DataFrame(rows, columns=_BT_COLUMNS)


def fleiss_agreement(answers: pd.DataFrame, hits: pd.DataFrame, raters_per_clip: int) -> dict:
    """Fleiss' kappa (statsmodels) of the study clips' answers, the categories being the side
    chosen (left, right, not playing). Kappa needs the same number of raters on every clip: a
    clip with more than ``raters_per_clip`` answers counts its first ``raters_per_clip`` (in
    answer-set order), a clip with fewer is left out (``clips_left_out``). ``kappa`` is None
    with no usable clip, fewer than 2 raters per clip, or when every answer is the same
    category (chance agreement is then 1 and kappa undefined)."""
    from statsmodels.stats.inter_rater import aggregate_raters, fleiss_kappa

    keyed = _keyed(answers, hits)
    keyed = keyed[keyed["kind"] == "study"]
    codes = keyed.assign(code=keyed["choice"].map({c: i for i, c in enumerate(CHOICES)}))
    sizes = codes.groupby("clip_id", sort=False).size()
    full = sizes.index[sizes >= raters_per_clip]
    out = {"kappa": None, "clips": int(len(full)), "raters_per_clip": int(raters_per_clip),
           "clips_left_out": int((sizes < raters_per_clip).sum())}
    if not len(full) or raters_per_clip < 2:
        return out
    firsts = codes[codes["clip_id"].isin(full)].groupby("clip_id", sort=False).head(raters_per_clip)
    matrix = np.stack([g["code"].to_numpy() for _, g in firsts.groupby("clip_id", sort=False)])
    table, _ = aggregate_raters(matrix, n_cat=len(CHOICES))
    with np.errstate(invalid="ignore", divide="ignore"):
        kappa = float(fleiss_kappa(table, method="fleiss"))
    out["kappa"] = None if math.isnan(kappa) else kappa
    return out


def catch_report(answers: pd.DataFrame, hits: pd.DataFrame, threshold: float = CATCH_THRESHOLD) -> pd.DataFrame:
    """Per rater with catch trials (the ground truth against the catch method): ``trials``
    answered, ``chose_catch`` (picked the catch method over the ground truth), ``not_playing``,
    ``share`` = chose_catch / trials (a "not playing" counts as a trial not failed) and
    ``flagged`` when share >= ``threshold``. Raters without catch trials are not listed."""
    catch = hits[hits["kind"] == "catch"]
    no_truth = catch[(catch["left_method"] != GROUND_TRUTH) & (catch["right_method"] != GROUND_TRUTH)]
    if len(no_truth):
        raise StudyError(f"hits.csv: catch clip(s) {', '.join(no_truth['clip_id'])} show no {GROUND_TRUTH!r} side")
    keyed = _keyed(answers, hits)
    keyed = keyed[keyed["kind"] == "catch"]
    if keyed.empty:
        return pd.DataFrame({"worker_id": pd.Series(dtype=str), "trials": pd.Series(dtype=int),
                             "chose_catch": pd.Series(dtype=int), "not_playing": pd.Series(dtype=int),
                             "share": pd.Series(dtype=float), "flagged": pd.Series(dtype=bool)})[_CATCH_COLUMNS]
    tally = (keyed.assign(trials=1, chose_catch=(~keyed["chosen"].isin(["", GROUND_TRUTH])).astype(int),
                          not_playing=(keyed["choice"] == "not_playing").astype(int))
             .groupby("worker_id", sort=False)[["trials", "chose_catch", "not_playing"]].sum().reset_index())
    tally["share"] = tally["chose_catch"] / tally["trials"]
    tally["flagged"] = tally["share"] >= threshold
    return tally[_CATCH_COLUMNS]


def suite_name(info: StudyInfo) -> str:
    """The name of the study's suite, under which its tables look for the scores: `StudyInfo`'s
    ``suite`` is the suite's source (a shipped name or a YAML file's path); `avatarbench study
    build` records the name in ``extra["suite_name"]``."""
    name = info.extra.get("suite_name") if isinstance(info.extra, dict) else None
    if name:
        return str(name)
    if info.suite.endswith((".yaml", ".yml")) and Path(info.suite).is_file():
        from avatarbench.benchmarks.suite import load_suite

        return load_suite(info.suite).name
    return info.suite


def _num(value) -> float | None:
    """A float for JSON: NaN becomes null."""
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)


@dataclass(frozen=True)
class StudyScores:
    """A study's scores from one answer ``source``: ``ps`` (`perceptual_scores`),
    ``bradley_terry``, ``fleiss`` (`fleiss_agreement`), ``catch`` (`catch_report`) with its
    ``catch_threshold``, the raters left out (``excluded``, when flagged raters were dropped),
    the number of ``raters`` and ``answers`` scored, and the bootstrap's ``n_resamples`` and
    ``seed``. ``simulation`` holds the simulated raters' settings (None for human answers);
    ``answers_per_clip`` the fewest and most answers a study clip got (the tables' "clips x
    raters" label needs them equal)."""

    info: StudyInfo
    folder: str
    source: str
    ps: pd.DataFrame
    bradley_terry: pd.DataFrame
    fleiss: dict
    catch: pd.DataFrame
    catch_threshold: float
    excluded: tuple[str, ...]
    raters: int
    answers: int
    n_resamples: int
    seed: int
    simulation: dict | None = None
    answers_per_clip: dict = field(default_factory=lambda: {"min": None, "max": None})

    @property
    def simulated(self) -> bool:
        return self.source == "simulated"

    def to_dict(self) -> dict:
        """The scores as `to_json` writes them (NaN as None)."""
        info = self.info
        ps = {r.method: {"ps": _num(r.ps), "ci95": [_num(r.lo), _num(r.hi)], "clips": int(r.clips),
                         "answers": int(r.answers), "not_playing": int(r.not_playing)}
              for r in self.ps.itertuples()}
        bt = {r.method: {"log_strength": _num(r.log_strength), "ci95": [_num(r.lo), _num(r.hi)],
                         "comparisons": int(r.comparisons), "wins": int(r.wins)}
              for r in self.bradley_terry.itertuples()}
        catch_raters = {str(r.worker_id): {"trials": int(r.trials), "chose_catch": int(r.chose_catch),
                                           "not_playing": int(r.not_playing), "share": float(r.share),
                                           "flagged": bool(r.flagged)} for r in self.catch.itertuples()}
        return {
            "study": {"folder": self.folder, "suite": suite_name(info), "suite_source": info.suite,
                      "reference": info.reference,
                      "methods": list(info.methods), "results": info.results, "results_commit": info.results_commit,
                      "raters_per_clip": info.raters_per_clip, "seed": info.seed, "budget": info.budget,
                      "catch_method": info.catch_method},
            "source": self.source, "simulated": self.simulated, "raters": self.raters, "answers": self.answers,
            "answers_per_clip": dict(self.answers_per_clip), "ps": ps, "bradley_terry": bt,
            "fleiss_kappa": dict(self.fleiss),
            "catch": {"method": info.catch_method, "threshold": self.catch_threshold,
                      "flagged": [w for w, r in catch_raters.items() if r["flagged"]], "excluded": list(self.excluded),
                      "raters": catch_raters},
            "bootstrap": {"resamples": self.n_resamples, "seed": self.seed, "level": _LEVEL, "over": "clips"},
            "simulation": self.simulation,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"

    def to_markdown(self) -> str:
        """The scores for a terminal: PS and Bradley-Terry tables, agreement, catch trials."""
        info = self.info
        who = "SIMULATED raters (computed from per-frame errors, not people)" if self.simulated else "human raters"
        lines = [f"**Perceptual study of {suite_name(info)}: {who}; {self.answers} answers from {self.raters} "
                 "raters**", "",
                 f"PS against {info.reference} (MetaAvatar supp. Sec. 5: P / (A - N); 0.5 is the reference's, below "
                 "0.5 the reference looked more realistic), 95% bootstrap interval over clips", "",
                 "| method | PS | 95% interval | clips | answers | not playing |", "|---|---|---|---|---|---|"]
        for r in self.ps.itertuples():
            interval = "-" if math.isnan(r.lo) else f"[{r.lo:.3f}, {r.hi:.3f}]"
            value = "-" if math.isnan(r.ps) else f"{r.ps:.3f}"
            lines.append(f"| {r.method} | {value} | {interval} | {r.clips} | {r.answers} | {r.not_playing} |")
        lines += ["", f"Bradley-Terry log-strengths (choix, alpha {BT_ALPHA}), {info.reference} = 0", "",
                  "| method | log-strength | 95% interval | comparisons | wins |", "|---|---|---|---|---|"]
        for r in self.bradley_terry.itertuples():
            value = "-" if math.isnan(r.log_strength) else f"{r.log_strength:+.3f}"
            interval = "-" if math.isnan(r.lo) else f"[{r.lo:+.3f}, {r.hi:+.3f}]"
            lines.append(f"| {r.method} | {value} | {interval} | {r.comparisons} | {r.wins} |")
        kappa = self.fleiss["kappa"]
        lines += ["", f"Fleiss' kappa: {'undefined' if kappa is None else f'{kappa:.3f}'} over {self.fleiss['clips']} "
                      f"clips with {self.fleiss['raters_per_clip']} raters ({self.fleiss['clips_left_out']} clips with "
                      "fewer left out)"]
        flagged = self.catch.loc[self.catch["flagged"].astype(bool), "worker_id"].tolist()
        if self.catch.empty:
            lines.append("Catch trials: none answered")
        else:
            lines.append(f"Catch trials ({GROUND_TRUTH} vs {info.catch_method}): {len(self.catch)} raters, "
                         f"{len(flagged)} flagged at >= {self.catch_threshold:.2f}"
                         + (f": {', '.join(map(str, flagged))}" if flagged else "")
                         + (f"; their answers are left out ({len(self.excluded)} raters)" if self.excluded else ""))
        return "\n".join(lines) + "\n"


def _read_simulation(study: Study) -> dict | None:
    path = study.answers_dir / SIMULATION_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise StudyError(f"{path}: not valid JSON ({exc})") from None


def score_study(study: Study, *, source: str | None = None, n_resamples: int = 2000, seed: int = 0,
                exclude_flagged: bool = False, catch_threshold: float = CATCH_THRESHOLD) -> StudyScores:
    """Score a study's answers of one ``source``: None picks ``human`` when any human answers
    are stored, else ``simulated``; the other source's answers are never used. With
    ``exclude_flagged`` every answer of a rater the catch trials flag is left out first. A
    `StudyError` says when there is nothing to score."""
    info, hits = study.info(), study.hits()
    stored = study.answers()
    odd = stored[~stored["source"].isin(SOURCES)]
    if len(odd):
        raise StudyError(f"answer set(s) {', '.join(sorted(set(odd['answer_set'])))}: unknown source(s) "
                         f"{', '.join(sorted(set(odd['source'].astype(str))))}; sources: {', '.join(SOURCES)}")
    if stored.empty:
        raise StudyError(f"{study.root}: no answers to score (`avatarbench study import` a crowd batch, export the "
                         "web study, or `avatarbench study simulate`)")
    if source is None:
        source = "human" if (stored["source"] == "human").any() else "simulated"
    elif source not in SOURCES:
        raise StudyError(f"unknown answer source {source!r}; sources: {', '.join(SOURCES)}")
    answers = stored[stored["source"] == source].reset_index(drop=True)
    if answers.empty:
        raise StudyError(f"{study.root}: no {source} answers (stored: "
                         f"{', '.join(sorted(set(stored['source'])))})")
    catch = catch_report(answers, hits, catch_threshold)
    excluded: tuple[str, ...] = ()
    if exclude_flagged:
        excluded = tuple(catch.loc[catch["flagged"].astype(bool), "worker_id"].astype(str))
        answers = answers[~answers["worker_id"].isin(excluded)].reset_index(drop=True)
        if answers.empty:
            raise StudyError(f"{study.root}: every {source} rater is flagged by the catch trials; nothing is left")
    study_ids = hits.loc[hits["kind"] == "study", "clip_id"]
    counts = answers[answers["clip_id"].isin(study_ids)].groupby("clip_id").size()
    spread = {"min": int(counts.min()), "max": int(counts.max())} if len(counts) else {"min": None, "max": None}
    return StudyScores(
        info=info, folder=str(study.root.resolve()), source=source,
        ps=perceptual_scores(answers, hits, info.reference, n_resamples=n_resamples, seed=seed),
        bradley_terry=bradley_terry(answers, hits, info.reference, n_resamples=n_resamples, seed=seed),
        fleiss=fleiss_agreement(answers, hits, info.raters_per_clip), catch=catch, catch_threshold=catch_threshold,
        excluded=excluded, raters=int(answers["worker_id"].nunique()), answers=len(answers),
        n_resamples=n_resamples, seed=seed, simulation=_read_simulation(study) if source == "simulated" else None,
        answers_per_clip=spread)


def store_study_scores(study: Study, scores: StudyScores) -> Path:
    """Write ``scores`` as JSON into the study's results store (``study.json``'s ``results``),
    at ``<results>/perceptual/<suite name>-<source>.json`` (`suite_name`), atomically; an
    earlier file of that suite and source is replaced."""
    results = Path(scores.info.results)
    if not results.is_dir():
        raise StudyError(f"{study.info_path}: its results store {results} is not a directory")
    path = perceptual_path(results, suite_name(scores.info), scores.source)
    atomic_write_bytes(path, scores.to_json().encode())
    return path
