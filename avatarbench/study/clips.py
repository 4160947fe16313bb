"""Side-by-side clips for the perceptual study: one test sequence, two sides, one video.

A side (`ClipSide`) is a method's stored predictions of the sequence's frames (the results
store's ``meshes/<cell>/<split>-<action>-<index>.npz``) or, for catch trials, the dataset's own
ground-truth clothed meshes (`GROUND_TRUTH`). `render_clip` shades both sides with the data clip
renderer (`avatarbench.datasets.render.shaded_image`: one lamp at the camera, one light clay
colour for every method, so colour never tells methods apart), from one fixed camera framed on
the ground truth (`avatarbench.datasets.preview.sequence_camera`, the data clips' framing widened
to fit every frame), so both sides share scale and position; it puts them left | right with a
thin separator and writes an H.264 MP4 (yuv420p, the libx264 that imageio-ffmpeg ships) atomically (`write_mp4`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from avatarbench.datasets.preview import sequence_camera, write_mp4
from avatarbench.study.folder import GROUND_TRUTH, StudyError

__all__ = ["ClipSide", "load_prediction", "side_meshes", "shade_meshes", "side_by_side", "render_clip", "SEPARATOR_PX",
           "SEPARATOR_GREY", "CLAY"]

# the strip between the two sides: thin, mid grey, so neither side's silhouette runs into the other
SEPARATOR_PX = 4
SEPARATOR_GREY = 96
# every side in the same colour: raters judge cloth deformation, not a method's palette
CLAY = (0.80, 0.78, 0.75)


@dataclass(frozen=True)
class ClipSide:
    """One side of a clip: ``method`` (or `GROUND_TRUTH`) on the test sequence (``split``,
    ``subject``, ``cloth_type``, ``action``) at dataset frame indices ``frames`` (in order);
    ``cell`` is the results-store cell holding the predictions ("" for the ground truth)."""

    method: str
    cell: str
    split: str
    subject: str
    cloth_type: str
    action: str
    frames: tuple[int, ...]

    @property
    def is_ground_truth(self) -> bool:
        return self.method == GROUND_TRUTH


def load_prediction(results_dir: str | Path, cell: str, split: str, action: str, index: int,
                    *, method: str = ""):
    """A stored predicted mesh (`avatarbench.geometry.Mesh`) of one frame, or a `StudyError`
    naming the cell (and ``method``) and the frame when its file is missing or unreadable."""
    from avatarbench.geometry import Mesh
    from avatarbench.leaderboard.store import ResultsStore

    path = ResultsStore(results_dir).prediction_path(cell, split, action, int(index))
    who = f"cell {cell}" + (f" ({method})" if method else "")
    if not path.is_file():
        raise StudyError(f"{who}: no stored prediction of frame {split} {action} #{int(index)} ({path}); "
                         "re-run the cell with `avatarbench run` (a frame whose predict failed stores no mesh)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return Mesh(z["vertices"], z["faces"], name=f"{path}")
    except Exception as exc:  # a damaged or foreign file: name it rather than crash deep in numpy
        raise StudyError(f"{who}: stored prediction {path} is unreadable ({type(exc).__name__}: {exc})") from None


def side_meshes(side: ClipSide, *, results_dir: str | Path, dataset) -> list:
    """The meshes one side shows, frame by frame: the stored predictions of ``side.cell``, or
    the dataset's ground-truth clothed meshes for `GROUND_TRUTH`."""
    if side.is_ground_truth:
        from avatarbench.datasets.dataset import FrameRef

        return [dataset.load(FrameRef(side.subject, side.cloth_type, side.action, int(i))).clothed
                for i in side.frames]
    if not side.cell:
        raise StudyError(f"{side.method}: a predicted side needs its results-store cell")
    return [load_prediction(results_dir, side.cell, side.split, side.action, i, method=side.method)
            for i in side.frames]


def shade_meshes(meshes: Iterable, camera, color: Sequence[float] = CLAY) -> list[np.ndarray]:
    """(H, W, 3) uint8 shaded images of ``meshes`` from ``camera``, every mesh in ``color``."""
    from avatarbench.datasets.render import shaded_image

    rgb = np.asarray(color, dtype=np.float64)
    return [shaded_image(m, camera, np.broadcast_to(rgb, (m.n_vertices, 3))) for m in meshes]


def side_by_side(left: np.ndarray, right: np.ndarray, *, separator: int = SEPARATOR_PX) -> np.ndarray:
    """One video frame: ``left`` | a ``separator`` px grey strip | ``right`` (same heights)."""
    if left.shape[0] != right.shape[0]:
        raise StudyError(f"the two sides differ in height ({left.shape[0]} and {right.shape[0]} px)")
    strip = np.full((left.shape[0], separator, 3), SEPARATOR_GREY, np.uint8)
    return np.ascontiguousarray(np.concatenate([left, strip, right], axis=1))


def render_clip(out: str | Path, left: ClipSide, right: ClipSide, *, results_dir: str | Path, dataset,
                fps: float, size: int = 256, ground_truth: list | None = None) -> Path:
    """Write the side-by-side clip of ``left`` and ``right`` (the same sequence and frames) to
    ``out``: both shaded from one camera framed on the sequence's ground truth
    (``ground_truth``, its clothed meshes, loaded from ``dataset`` when not given)."""
    key = lambda s: (s.split, s.subject, s.cloth_type, s.action, tuple(s.frames))  # noqa: E731
    if key(left) != key(right):
        raise StudyError(f"{out}: the two sides show different sequences or frames ({left.method}: "
                         f"{key(left)}, {right.method}: {key(right)})")
    if not left.frames:
        raise StudyError(f"{out}: no frames to show")
    truth = ground_truth
    if truth is None:
        truth = side_meshes(ClipSide(GROUND_TRUTH, "", *key(left)), results_dir=results_dir, dataset=dataset)
    camera = sequence_camera(truth, size)

    def images(side: ClipSide) -> list[np.ndarray]:
        meshes = truth if side.is_ground_truth else side_meshes(side, results_dir=results_dir, dataset=dataset)
        return shade_meshes(meshes, camera)

    left_images, right_images = images(left), images(right)  # both loaded before writing: no half clip
    return write_mp4(out, (side_by_side(a, b) for a, b in zip(left_images, right_images)), fps)
