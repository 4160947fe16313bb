"""Build a perceptual-study folder from a suite's stored predictions (`avatarbench study build`).

`plan_study` decides the study without rendering anything: the cells of the suite's avatar
methods at one data budget and seed, the test sequences (split, subject, cloth type, action: the
frames the reference stored predictions of, in frame order), one HIT per compared method and
sequence (the reference against it, sides drawn per clip from the seed, each method's clips
half with the reference on the left, half on the right), and catch trials (the ground truth
against a clearly worse method on a seeded share of the sequences). `build_study` renders each
HIT's side-by-side clip (`avatarbench.study.clips`) and writes the folder: ``study.json`` first
(it claims the folder), the clips, and ``hits.csv`` last (a folder without it is an
unfinished build; building the same study again reuses the clips already rendered).
"""
from __future__ import annotations

import hashlib
import json
import sys
import zlib
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from avatarbench.study.folder import GROUND_TRUTH, HIT_COLUMNS, Study, StudyError, StudyInfo

__all__ = ["build_study", "plan_study", "StudyPlan", "sequence_label"]

# the fields of study.json that are not the study's identity: rebuilding may differ in them
_NOT_IDENTITY = ("created",)
# streams of numpy default_rng([seed, STREAM, ...]): one per kind of random choice
_SEQUENCES, _SIDES, _CATCH, _CATCH_SIDES = 1, 2, 3, 4


def sequence_label(split: str, subject: str, cloth_type: str, action: str) -> str:
    """hits.csv's ``sequence``: ``<split>/<subject>/<cloth_type>/<action>``."""
    return f"{split}/{subject}/{cloth_type}/{action}"


@dataclass(frozen=True)
class StudyPlan:
    """What `build_study` will write: ``info`` (study.json) and ``hits`` (hits.csv, every
    `HIT_COLUMNS` column as text), the ``dataset`` the ground truth comes from, and the
    ``warnings`` printed while planning (a catch method without cells, a reference that
    misses a test subject)."""

    info: StudyInfo
    hits: pd.DataFrame
    dataset: object = field(repr=False)
    clip_fps: dict = field(default_factory=dict)  # clip_id -> the rate its video plays at
    warnings: tuple[str, ...] = ()


def _rng(seed: int, stream: int, *more: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream, *more])


def _name_key(name: str) -> int:
    """A stable integer for a method name, so one method's draws do not depend on which other
    methods are compared."""
    return zlib.crc32(name.encode())


def _avatar_methods(suite) -> dict[str, type]:
    """The suite's avatar methods (task ``avatar``), name -> class, in the suite's order; a
    method whose adapter cannot be loaded is left out (it has no predictions to show)."""
    from avatarbench.methods.registry import get_method

    out = {}
    for m in suite.methods:
        try:
            cls = get_method(m["name"])
        except Exception:  # a plugin not installed here
            continue
        if getattr(cls.spec, "task", "avatar") == "avatar":
            out[m["name"]] = cls
    return out


def _pick_budget(suite, budget: str | None) -> str:
    from avatarbench.datasets.dataset import BUDGETS

    budgets = [str(b) for b in suite.budgets]
    if budget is not None:
        if str(budget) not in budgets:
            raise StudyError(f"suite {suite.name!r} has no budget {budget!r}; its budgets: {', '.join(budgets)}")
        return str(budget)
    # the largest budget the suite runs: `BUDGETS` lists them from most frames to fewest
    return min(budgets, key=lambda b: BUDGETS.index(b) if b in BUDGETS else len(BUDGETS))


def _suite_dataset(suite, runs: pd.DataFrame, results_dir: Path):
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.datasets.registry import dataset_of_run

    mine = runs[runs["suite"].astype(str) == suite.name] if "suite" in runs.columns else runs.iloc[0:0]
    if mine.empty:
        raise StudyError(f"{results_dir}: no stored runs of suite {suite.name!r}; run `avatarbench run "
                         f"{suite.source if not suite.source.startswith('avatarbench:') else suite.name} "
                         f"--results {results_dir}` first")
    try:
        return dataset_of_run(mine.iloc[-1])
    except DatasetError as exc:
        raise StudyError(f"{results_dir}: the dataset suite {suite.name!r} was scored on cannot be opened "
                         f"({exc})") from None


def _reference_sequences(store, key: str, eval_splits: Sequence[str]) -> list[tuple[str, str, tuple[int, ...]]]:
    """(split, action, frames) of the test sequences a cell stored predictions of, in the
    suite's split order, actions in the order the cell ran them, frames ascending."""
    scores = store.read_cell("scores", key)
    for col, default in (("stage", ""), ("view", -1)):  # stores written before these columns
        if col not in scores.columns:
            scores = scores.assign(**{col: default})
    stored = scores[scores["mesh_sha256"].notna() & (scores["stage"].fillna("") == "")
                    & (scores["view"].fillna(-1).astype(int) == -1) & scores["split"].isin(list(eval_splits))]
    out = []
    for split in eval_splits:
        rows = stored[stored["split"] == split]
        for action in dict.fromkeys(rows["action"]):
            frames = tuple(sorted({int(f) for f in rows.loc[rows["action"] == action, "frame"]}))
            out.append((split, str(action), frames))
    return out


def _recorded_fps(dataset, subject: str, cloth_type: str, action: str) -> float | None:
    manifest = getattr(dataset, "manifest", None) or {}
    fps = manifest.get("sequences", {}).get(subject, {}).get(cloth_type, {}).get(action, {}).get("fps")
    return float(fps) if fps else None


def _balanced_sides(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool: whether the first method of each clip goes left; half of the clips each way
    (the odd one by a coin), the order drawn from ``rng``."""
    left = np.zeros(n, bool)
    left[: n // 2 + (int(rng.integers(2)) if n % 2 else 0)] = True
    return rng.permutation(left)


def _clip_id(seed: int, payload: dict) -> str:
    """An opaque id: a hash of the seed and what the clip shows, so file names reveal nothing
    and a changed clip gets a new name (a rebuild never reuses a stale video)."""
    text = json.dumps({"seed": int(seed), **payload}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def plan_study(suite: str | Path, results_dir: str | Path, *, reference: str = "metaavatar",
               methods: Sequence[str] | None = None, raters_per_clip: int = 3, seed: int = 0,
               budget: str | None = None, catch_method: str | None = "body-lbs", catch_share: float = 0.1,
               max_sequences: int | None = None, fps: float | None = None, size: int = 256,
               cell_seed: int | None = None) -> StudyPlan:
    """The study `build_study` makes with these arguments (see there), without rendering."""
    from avatarbench.benchmarks.runner import expand_cells
    from avatarbench.benchmarks.suite import SuiteError, load_suite
    from avatarbench.leaderboard.store import ResultsStore, StoreError

    if int(raters_per_clip) < 1:
        raise StudyError(f"raters per clip must be at least 1, got {raters_per_clip}")
    if not 0.0 <= float(catch_share) <= 1.0:
        raise StudyError(f"catch share must lie in [0, 1], got {catch_share}")
    if max_sequences is not None and int(max_sequences) < 1:
        raise StudyError(f"max sequences must be at least 1, got {max_sequences}")
    if int(size) < 16:
        raise StudyError(f"clip size must be at least 16 px, got {size}")
    if fps is not None and not float(fps) > 0:
        raise StudyError(f"fps must be positive, got {fps}")
    try:
        suite_obj = load_suite(suite)
    except SuiteError as exc:
        raise StudyError(str(exc)) from None
    results_dir = Path(results_dir).resolve()
    if not (results_dir / "runs").is_dir():
        raise StudyError(f"{results_dir}: not a results store (no runs/); run the suite with `avatarbench run`")
    warnings: list[str] = []
    store = ResultsStore(results_dir, warn=warnings.append)
    try:
        runs = store.read("runs")
    except StoreError as exc:
        raise StudyError(str(exc)) from None
    avatar = _avatar_methods(suite_obj)
    in_suite = [m["name"] for m in suite_obj.methods]
    twice = sorted({name for name in in_suite if in_suite.count(name) > 1})
    if twice:  # the study's clips and its PS column name methods, so one configuration each
        raise StudyError(f"suite {suite_obj.name!r} lists {', '.join(twice)} more than once; a study compares one "
                         "configuration per method: build it from a suite that lists the entry to compare once")
    if reference not in avatar:
        why = "is not an avatar method of" if reference in in_suite else "is not a method of"
        raise StudyError(f"reference {reference!r} {why} suite {suite_obj.name!r}; its avatar methods: "
                         f"{', '.join(avatar) or 'none'}")
    if methods is not None:
        methods = list(dict.fromkeys(methods))
        for m in methods:
            if m == reference:
                raise StudyError(f"method {m!r} is the reference; the reference is compared with the others")
            if m not in avatar:
                why = "is not an avatar method of" if m in in_suite else "is not a method of"
                raise StudyError(f"method {m!r} {why} suite {suite_obj.name!r}; its avatar methods: "
                                 f"{', '.join(avatar)}")
    budget_name = _pick_budget(suite_obj, budget)
    seed_of_cells = suite_obj.seeds[0] if cell_seed is None else int(cell_seed)
    if seed_of_cells not in suite_obj.seeds:
        raise StudyError(f"suite {suite_obj.name!r} runs no seed {seed_of_cells}; its seeds: "
                         f"{', '.join(map(str, suite_obj.seeds))}")
    dataset = _suite_dataset(suite_obj, runs, results_dir)

    wanted = [reference, *(methods if methods is not None else [m for m in avatar if m != reference])]
    if catch_method is not None and catch_method in avatar and catch_method not in wanted:
        wanted.append(catch_method)
    try:
        expanded = expand_cells(suite_obj, dataset, wanted)
    except (SuiteError, ValueError, KeyError) as exc:  # a method the suite cannot run here (its preset, its protocol)
        raise StudyError(f"suite {suite_obj.name!r}: {exc}") from None
    cells = [c for c in expanded if str(c.budget) == budget_name and c.seed == seed_of_cells]
    ok: dict[tuple[str, str, str], str] = {}  # (method, subject, cloth) -> key of a stored ok cell
    keys: dict[tuple[str, str, str], str] = {}
    for c in cells:
        keys[(c.method, c.subject, c.cloth_type)] = c.key
        state = store.check(c.key)
        if state is not None and state.status == "ok":
            ok[(c.method, c.subject, c.cloth_type)] = c.key
    where = f"budget {budget_name}, seed {seed_of_cells}"

    def has_cells(m: str) -> bool:
        return any(k[0] == m for k in ok)

    if not has_cells(reference):
        raise StudyError(f"{results_dir}: no stored ok cells of the reference {reference!r} in suite "
                         f"{suite_obj.name!r} ({where}); run `avatarbench run {suite_obj.name} --methods {reference}`")
    if methods is None:  # every avatar method with results, less oracles that read the ground truth
        methods = [m for m in avatar if m != reference and avatar[m].spec.ranked and has_cells(m)]
    if not methods:
        raise StudyError(f"suite {suite_obj.name!r}: no method besides the reference {reference!r} has stored ok "
                         f"cells ({where}); nothing to compare")

    # the test sequences: those the reference stored predictions of, cell by cell in suite order
    sequences = []  # (split, subject, cloth, action, frames, reference key)
    for c in cells:
        if c.method != reference:
            continue
        key = ok.get((c.method, c.subject, c.cloth_type))
        if key is None:
            warnings.append(f"the reference {reference!r} has no stored ok cell for {c.subject}/{c.cloth_type} "
                            f"({where}): its sequences are left out of the study")
            continue
        try:
            seqs = _reference_sequences(store, key, suite_obj.eval_splits)
        except StoreError as exc:
            raise StudyError(str(exc)) from None
        sequences += [(split, c.subject, c.cloth_type, action, frames, key) for split, action, frames in seqs]
    if not sequences:
        raise StudyError(f"the reference {reference!r} stored no predicted meshes of test frames ({where})")
    if max_sequences is not None and len(sequences) > int(max_sequences):
        keep = np.sort(_rng(seed, _SEQUENCES).choice(len(sequences), int(max_sequences), replace=False))
        sequences = [sequences[i] for i in keep]

    lacking = [f"{m} has no stored ok cell for {s[1]}/{s[2]} ({where}; cell {keys.get((m, s[1], s[2]), '?')}), "
               f"which sequence {sequence_label(*s[:4])} needs"
               for m in methods for s in sequences if (m, s[1], s[2]) not in ok]
    if lacking:
        raise StudyError(f"{len(lacking)} HIT(s) lack a method's cell: " + "; ".join(dict.fromkeys(lacking)))

    def hit_row(kind: str, first: tuple[str, str], second: tuple[str, str], first_left: bool, s) -> dict:
        (lm, lc), (rm, rc) = (first, second) if first_left else (second, first)
        split, subject, cloth, action, frames, _ = s
        frames_text = " ".join(str(f) for f in frames)
        clip = _clip_id(seed, {"kind": kind, "sequence": sequence_label(split, subject, cloth, action),
                               "left": [lm, lc], "right": [rm, rc], "frames": frames_text, "size": int(size),
                               "fps": None if fps is None else float(fps)})
        return {"clip_id": clip, "sequence": sequence_label(split, subject, cloth, action), "left_method": lm,
                "right_method": rm, "kind": kind, "split": split, "subject": subject, "cloth_type": cloth,
                "action": action, "left_cell": lc, "right_cell": rc, "frames": frames_text,
                "video": f"clips/{clip}.mp4"}

    per_sequence: list[list[dict]] = [[] for _ in sequences]
    for m in methods:
        sides = _balanced_sides(len(sequences), _rng(seed, _SIDES, _name_key(m)))
        for i, s in enumerate(sequences):
            per_sequence[i].append(hit_row("study", (reference, s[5]), (m, ok[(m, s[1], s[2])]), bool(sides[i]), s))
    if catch_method is not None:
        eligible = [i for i, s in enumerate(sequences) if (catch_method, s[1], s[2]) in ok]
        if not eligible:
            warnings.append(f"catch method {catch_method!r} has no stored ok cells for the study's sequences "
                            f"({where}{'' if catch_method in avatar else '; it is not an avatar method of the suite'})"
                            ": no catch trials")
        else:
            n = min(len(eligible), max(1, int(round(float(catch_share) * len(sequences)))))
            chosen = sorted(_rng(seed, _CATCH).choice(eligible, n, replace=False).tolist())
            sides = _balanced_sides(n, _rng(seed, _CATCH_SIDES))
            for j, i in enumerate(chosen):
                s = sequences[i]
                worse = (catch_method, ok[(catch_method, s[1], s[2])])
                per_sequence[i].append(hit_row("catch", (GROUND_TRUTH, ""), worse, bool(sides[j]), s))
    hits = pd.DataFrame([r for rows in per_sequence for r in rows], columns=list(HIT_COLUMNS))
    dup = hits["clip_id"][hits["clip_id"].duplicated()]
    if len(dup):  # two identical HITs; cannot happen unless the store repeats a sequence
        raise StudyError(f"two HITs show the same clip ({', '.join(sorted(set(dup)))})")

    # real time: the sequence's recorded rate over the step between the frames shown
    clip_fps = {}
    first = sequences[0]
    recorded = _recorded_fps(dataset, first[1], first[2], first[3]) or 10.0  # study.json's rate, real time
    for _, h in hits.iterrows():
        if fps is not None:
            clip_fps[h["clip_id"]] = float(fps)
            continue
        frames = [int(f) for f in h["frames"].split()]
        step = float(np.median(np.diff(frames))) if len(frames) > 1 else 1.0
        rate = _recorded_fps(dataset, h["subject"], h["cloth_type"], h["action"]) or 10.0
        clip_fps[h["clip_id"]] = rate / max(step, 1.0)
    used = {k for col in ("left_cell", "right_cell") for k in hits[col] if k}
    commits = sorted({str(c) for c in runs.loc[runs["cell"].isin(used), "git_commit"] if isinstance(c, str) and c}) \
        if "git_commit" in runs.columns else []
    info = StudyInfo(
        suite=suite_obj.source if not suite_obj.source.startswith("avatarbench:") else suite_obj.name,
        results=str(results_dir), results_commit=",".join(commits) or "unknown", reference=reference,
        methods=tuple(methods), raters_per_clip=int(raters_per_clip), seed=int(seed), budget=budget_name,
        catch_method=catch_method if (hits["kind"] == "catch").any() else None,
        fps=float(fps) if fps is not None else recorded, size=int(size),
        extra={"suite_name": suite_obj.name, "cell_seed": int(seed_of_cells), "catch_share": float(catch_share),
               "max_sequences": None if max_sequences is None else int(max_sequences),
               "real_time": fps is None, "clip_fps": clip_fps, "dataset_version": str(dataset.version),
               "sequences": len(sequences)})
    return StudyPlan(info=info, hits=hits, dataset=dataset, clip_fps=clip_fps, warnings=tuple(warnings))


def _identity(info: StudyInfo) -> dict:
    data = json.loads(info.to_json())
    return {k: v for k, v in data.items() if k not in _NOT_IDENTITY}


def _claim_folder(out_dir: Path, info: StudyInfo) -> StudyInfo:
    """Refuse an ``out_dir`` holding anything but this same study; returns the info to write
    (an existing study keeps its creation time)."""
    if not out_dir.exists():
        return info
    if not out_dir.is_dir():
        raise StudyError(f"{out_dir}: exists and is not a folder")
    if not any(out_dir.iterdir()):
        return info
    study = Study(out_dir)
    if not study.info_path.is_file():
        raise StudyError(f"{out_dir}: not empty and not a study folder (no study.json); choose an empty or new folder")
    old = study.info()
    mine, theirs = _identity(info), _identity(old)
    differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if differ:
        raise StudyError(f"{out_dir} already holds a different study (it differs in {', '.join(differ)}); "
                         "build into an empty folder, or repeat that study's own arguments to finish it")
    return replace(info, created=old.created or info.created)


def build_study(suite: str | Path, results_dir: str | Path, out_dir: str | Path, *, reference: str = "metaavatar",
                methods: Sequence[str] | None = None, raters_per_clip: int = 3, seed: int = 0,
                budget: str | None = None, catch_method: str | None = "body-lbs", catch_share: float = 0.1,
                max_sequences: int | None = None, fps: float | None = None, size: int = 256,
                progress: bool = True, cell_seed: int | None = None, sequence_videos: bool = False) -> Study:
    """Render a perceptual study of ``suite``'s stored predictions in ``results_dir`` into
    ``out_dir`` and return it.

    ``suite``: a shipped suite name or a YAML path. The cells are those of the suite's avatar
    methods at ``budget`` (default: the largest the suite runs, ``all``) and ``cell_seed``
    (default: the suite's first seed). Each test sequence the reference stored predictions of
    (its frames in order; at most ``max_sequences``, a seeded sample) gets one HIT per method
    of ``methods`` (default: every ranked avatar method of the suite with stored ok cells,
    less the reference; oracles such as gt-oracle only when named), the reference on a side
    drawn from ``seed``; ``catch_share`` of the sequences (at least one) get a catch trial,
    the ground truth against ``catch_method`` (None: none; a catch method without cells is
    skipped with a warning). Clips are ``size`` px high per side and play at ``fps`` (default:
    real time, the dataset's recorded rate over the step between the frames shown). With
    ``sequence_videos`` every method shown also gets a video of its own per sequence,
    ``videos/<method>/<split>-<subject>-<cloth type>-<action>.mp4`` (one side, same camera).

    Raises `StudyError` for an unknown reference or method, a reference without stored ok
    cells, a method lacking a cell a sequence needs, a missing predicted mesh, or an
    ``out_dir`` that holds anything but this same study (building the same study again
    reuses the clips already rendered)."""
    from tqdm import tqdm

    from avatarbench.datasets.preview import sequence_camera, write_mp4
    from avatarbench.study.clips import ClipSide, shade_meshes, side_by_side, side_meshes

    plan = plan_study(suite, results_dir, reference=reference, methods=methods, raters_per_clip=raters_per_clip,
                      seed=seed, budget=budget, catch_method=catch_method, catch_share=catch_share,
                      max_sequences=max_sequences, fps=fps, size=size, cell_seed=cell_seed)
    for warning in plan.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    out_dir = Path(out_dir)
    info = _claim_folder(out_dir, replace(plan.info, created=datetime.now(timezone.utc).isoformat(timespec="seconds")))
    study = Study(out_dir)
    study.write_info(info)  # first: it marks the folder as this study's
    study.clips_dir.mkdir(parents=True, exist_ok=True)
    results = Path(info.results)
    def own_video(method: str, sequence: str) -> Path:
        return out_dir / "videos" / method / f"{sequence.replace('/', '-')}.mp4"

    todo = plan.hits[[not (out_dir / h["video"]).is_file()
                      or (sequence_videos and any(not own_video(m, h["sequence"]).is_file()
                                                  for m in (h["left_method"], h["right_method"]) if m != GROUND_TRUTH))
                      for _, h in plan.hits.iterrows()]]
    bar = tqdm(total=len(todo), desc="study clips", unit="clip", disable=not progress, file=sys.stderr)
    try:
        for _, group in todo.groupby("sequence", sort=False):
            first = group.iloc[0]
            frames = tuple(int(f) for f in first["frames"].split())
            where = (first["split"], first["subject"], first["cloth_type"], first["action"], frames)
            truth = side_meshes(ClipSide(GROUND_TRUTH, "", *where), results_dir=results, dataset=plan.dataset)
            camera = sequence_camera(truth, info.size)
            shaded: dict[tuple[str, str], list[np.ndarray]] = {}  # the reference shows in every HIT of a sequence

            def images(method: str, cell: str) -> list[np.ndarray]:
                if (method, cell) not in shaded:
                    meshes = truth if method == GROUND_TRUTH else \
                        side_meshes(ClipSide(method, cell, *where), results_dir=results, dataset=plan.dataset)
                    shaded[(method, cell)] = shade_meshes(meshes, camera)
                return shaded[(method, cell)]

            for _, h in group.iterrows():
                bar.set_postfix_str(h["sequence"])
                left, right = images(h["left_method"], h["left_cell"]), images(h["right_method"], h["right_cell"])
                write_mp4(out_dir / h["video"], (side_by_side(a, b) for a, b in zip(left, right)),
                          plan.clip_fps[h["clip_id"]])
                for method, cell in ((h["left_method"], h["left_cell"]), (h["right_method"], h["right_cell"])):
                    if sequence_videos and method != GROUND_TRUTH and not own_video(method, h["sequence"]).is_file():
                        write_mp4(own_video(method, h["sequence"]), images(method, cell), plan.clip_fps[h["clip_id"]])
                bar.update(1)
    finally:
        bar.close()
    study.write_hits(plan.hits)  # last: a folder with hits.csv is a finished build
    return study
