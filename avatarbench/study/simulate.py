"""Simulated raters: answers for every HIT of a study computed from the stored per-frame errors,
so the whole study path (scores, tables) runs end to end without people, in smoke runs and CI.

Noise model (docs/study.md, "Simulated raters"): for a clip, each side's error e is the mean of
``metric`` (a lower-is-better distance) over the clip's frames in the results store (the
ground-truth side of a catch trial has error 0). A simulated rater perceives each side as
``(e + floor) * exp(noise * z)``, z an independent standard normal per side, and picks the side
that looks smaller (a tie by a fair coin); with probability ``not_playing`` it answers "not
playing" instead. The noise is relative (well above the floor, sides 1 and 2 cm apart are as
easy to tell as 2 and 4 cm); ``floor`` is the error below which a difference cannot be seen,
so a near-perfect method is not told from the ground truth at once. ``noise`` 0 always picks the lower-error side; the
larger ``noise``, the more often raters pick the worse side and the nearer to 0.5 a PS comes.
Every rater's draws for a clip come from numpy ``default_rng([seed, rater, crc32(clip_id)])``,
so a clip's answers depend on neither the other clips nor their order.

The answers are stored as ``answers/simulated.csv`` with source ``simulated`` (origin
``simulate``, raters ``sim-1``, ``sim-2``, ...) and the settings in ``answers/simulated.json``;
scores label them as simulated and never mix them with human answers.
"""
from __future__ import annotations

import json
import zlib
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from avatarbench.geometry import atomic_write_bytes
from avatarbench.study.folder import ANSWER_COLUMNS, GROUND_TRUTH, Study, StudyError

__all__ = ["simulate_raters", "clip_errors", "SIMULATED_SET", "DEFAULT_NOISE", "DEFAULT_NOT_PLAYING",
           "DEFAULT_FLOOR"]

# the answer set simulated raters write (answers/<name>.csv), replaced by each simulation
SIMULATED_SET = "simulated"
# log-normal sigma: a rater confuses two sides whose perceived errors differ by 30% about a quarter
# of the time (Phi(-log 1.3 / (0.3 sqrt 2)) = 0.27), sides 2x apart one time in 20
DEFAULT_NOISE = 0.3
# the just-visible error, in the metric's unit (1 mm for the cm distances)
DEFAULT_FLOOR = 0.1
# the share of "not playing" answers: a video that failed to load for a crowd rater
DEFAULT_NOT_PLAYING = 0.02


def _frames(text: str, clip_id: str) -> list[int]:
    try:
        frames = [int(f) for f in str(text).split()]
    except ValueError:
        raise StudyError(f"hits.csv: clip {clip_id}: frames {text!r} are not space-separated frame indices") from None
    if not frames:
        raise StudyError(f"hits.csv: clip {clip_id} lists no frames")
    return frames


def clip_errors(study: Study, metric: str = "chamfer_cm") -> pd.DataFrame:
    """Per HIT (hits.csv order) the mean ``metric`` of each side over the clip's frames, read
    from the study's results store: columns ``clip_id``, ``left_error``, ``right_error`` (0 for
    the ground truth). A `StudyError` names a cell, frame or metric the store lacks."""
    from avatarbench.leaderboard.store import ResultsStore, StoreError

    info, hits = study.info(), study.hits()
    results = Path(info.results)
    if not results.is_dir():
        raise StudyError(f"{study.info_path}: its results store {results} is not a directory")
    store = ResultsStore(results, warn=lambda message: None)
    cache: dict[str, pd.DataFrame] = {}

    def cell_scores(cell: str, clip_id: str) -> pd.DataFrame:
        if cell not in cache:
            if not store.finished(cell):
                raise StudyError(f"hits.csv: clip {clip_id}: the results store {results} has no finished cell "
                                 f"{cell!r} (its scores are needed to simulate raters)")
            try:
                scores = store.read_cell("scores", cell)
            except StoreError as exc:
                raise StudyError(f"hits.csv: clip {clip_id}: {exc}") from None
            cache[cell] = scores[scores["metric"] == metric]
        return cache[cell]

    def side_error(method: str, cell: str, hit) -> float:
        if method == GROUND_TRUTH:
            return 0.0
        if not cell:
            raise StudyError(f"hits.csv: clip {hit.clip_id}: side {method!r} names no results cell")
        frames = _frames(hit.frames, hit.clip_id)
        scores = cell_scores(cell, hit.clip_id)
        rows = scores[(scores["split"] == hit.split) & (scores["action"] == hit.action)
                      & scores["frame"].astype(int).isin(frames)]
        missing = sorted(set(frames) - set(rows["frame"].astype(int)))
        if missing:
            raise StudyError(f"hits.csv: clip {hit.clip_id}: cell {cell!r} has no {metric} scores for {hit.split} "
                             f"{hit.action} frame(s) {' '.join(map(str, missing))} in {results}")
        # frames weigh the same even where a frame has several rows (views)
        return float(rows.groupby("frame")["value"].mean().mean())

    out = [{"clip_id": hit.clip_id, "left_error": side_error(hit.left_method, hit.left_cell, hit),
            "right_error": side_error(hit.right_method, hit.right_cell, hit)} for hit in hits.itertuples()]
    return pd.DataFrame(out, columns=["clip_id", "left_error", "right_error"])


def simulate_raters(study: Study, *, raters: int = 3, noise: float = DEFAULT_NOISE,
                    not_playing: float = DEFAULT_NOT_PLAYING, metric: str = "chamfer_cm", seed: int = 0,
                    floor: float = DEFAULT_FLOOR) -> Path:
    """Answer every HIT of ``study`` by ``raters`` simulated raters (the module's noise model)
    and store the answers as ``answers/simulated.csv`` (replacing an earlier simulation), the
    settings in ``answers/simulated.json``; returns the answer file's path. Each rater sees the
    HITs in its own random order (``position``)."""
    if raters < 1:
        raise StudyError(f"simulate: raters must be at least 1, got {raters}")
    if noise < 0 or floor < 0 or not 0 <= not_playing <= 1:
        raise StudyError(f"simulate: noise and floor must be >= 0 and not_playing within [0, 1], got noise {noise}, "
                         f"floor {floor}, not_playing {not_playing}")
    from avatarbench.metrics.declarations import UnknownMetric, metric_info

    try:
        if metric_info(metric).higher_is_better:
            raise StudyError(f"simulate: metric {metric!r} is higher-is-better; raters pick the side with the lower "
                             "error of a distance such as chamfer_cm or p2s_cm")
    except UnknownMetric as exc:
        raise StudyError(f"simulate: {exc}") from None
    hits = study.hits()
    if hits.empty:
        raise StudyError(f"{study.hits_path}: no HITs to answer")
    errors = clip_errors(study, metric)
    answered_at = datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    rows = []
    for rater in range(1, raters + 1):
        order = np.random.default_rng([seed, rater]).permutation(len(hits))
        position = np.empty(len(hits), dtype=int)
        position[order] = np.arange(1, len(hits) + 1)
        for k, (hit, err) in enumerate(zip(hits.itertuples(), errors.itertuples())):
            rng = np.random.default_rng([seed, rater, zlib.crc32(hit.clip_id.encode())])
            # every draw is made whatever the settings, so answers change smoothly with them
            skip, z, coin = rng.random(), rng.standard_normal(2), rng.random()
            left = (err.left_error + floor) * np.exp(noise * z[0])
            right = (err.right_error + floor) * np.exp(noise * z[1])
            if skip < not_playing:
                choice = "not_playing"
            elif left == right:
                choice = "left" if coin < 0.5 else "right"
            else:
                choice = "left" if left < right else "right"
            chosen = {"left": hit.left_method, "right": hit.right_method}.get(choice, "")
            rows.append({"clip_id": hit.clip_id, "worker_id": f"sim-{rater}", "choice": choice,
                         "chosen_method": chosen, "source": "simulated", "origin": "simulate",
                         "answered_at": answered_at, "position": int(position[k]), "assignment_id": ""})
    answers = pd.DataFrame(rows, columns=list(ANSWER_COLUMNS))
    settings = {"raters": raters, "noise": noise, "not_playing": not_playing, "metric": metric, "seed": seed,
                "floor": floor,
                "model": "each side seen as (its mean error over the clip's frames + floor) * exp(noise * N(0, 1)); "
                         "the smaller is chosen; 'not playing' with probability not_playing",
                "simulated_at": answered_at}
    path = study.write_answers(SIMULATED_SET, answers)
    atomic_write_bytes(study.answers_dir / f"{SIMULATED_SET}.json",
                       (json.dumps(settings, indent=2, sort_keys=True) + "\n").encode())
    return path
