"""Pictures and clips of dataset frames, so a person can look at the data.

`preview_grid` writes a PNG: for frames spread over subjects, cloth types and actions, the body
above and the clothed frame below, then a motion strip (frames of one sequence of a loose
garment). `sequence_clip` writes an MP4 of one sequence, the body beside the clothed frame.
Clothed surfaces are coloured by their offset from the body: skin where the offset is under
`GARMENT_MM`, cloth where it is above, so garments stand out from the bare parts.
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from avatarbench.datasets.render import Camera, shaded_image

__all__ = ["preview_grid", "sequence_clip", "sequence_camera", "write_mp4", "garment_colors", "GARMENT_MM"]

GARMENT_MM = 2.0
SKIN = np.array([0.86, 0.72, 0.62])
CLOTH = np.array([0.30, 0.45, 0.70])
GARMENT_COLORS = {"coat": np.array([0.22, 0.30, 0.52]), "top": np.array([0.72, 0.30, 0.28]),
                  "trousers": np.array([0.55, 0.55, 0.58])}


def garment_colors(clothed: np.ndarray, body: np.ndarray, labels: np.ndarray | None = None,
                   names: list[str] | None = None) -> np.ndarray:
    """(V, 3) per-vertex colours: skin where the clothed vertex is within `GARMENT_MM` of its
    body vertex, cloth beyond (blended over 2 mm); with the dataset's garment ``labels`` (V,)
    and their ``names`` instead, each garment in its own colour (a coat, a top, trousers) and
    skin where the labels say bare."""
    offset_mm = np.linalg.norm(clothed - body, axis=1) * 1000.0
    a = np.clip((offset_mm - GARMENT_MM) / 2.0, 0.0, 1.0)[:, None]
    cloth = np.broadcast_to(CLOTH, clothed.shape).copy()
    if labels is not None and names is not None:
        for i, name in enumerate(names):
            cloth[labels == i] = GARMENT_COLORS.get(name, CLOTH)
        a = (labels >= 0)[:, None].astype(np.float64)  # the labels say where each garment is
    return (1 - a) * SKIN + a * cloth


def _camera(frame, tile: tuple[int, int], yaw: float = 25.0, height: float | None = None) -> Camera:
    target = tuple(frame.clothed.bounds().mean(axis=0))
    height = float(np.ptp(frame.clothed.vertices[:, 1])) + 0.2 if height is None else height
    return Camera(width=tile[0], height=tile[1], focal=tile[1] * 3.0 / height, yaw_deg=yaw, target=target)


def _labels(dataset, frame) -> tuple[np.ndarray | None, list[str] | None]:
    try:
        return dataset.garment_labels(frame.subject, frame.cloth_type)
    except (KeyError, ValueError):
        return None, None


def _pair(dataset, frame, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    body = shaded_image(frame.body, cam, np.broadcast_to(SKIN, frame.body.vertices.shape))
    colors = garment_colors(frame.clothed.vertices, frame.body.vertices, *_labels(dataset, frame))
    return body, shaded_image(frame.clothed, cam, colors)


def _png(image: np.ndarray, out) -> Path:
    from PIL import Image

    from avatarbench.geometry import atomic_write_bytes

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    atomic_write_bytes(out, buf.getvalue())
    return Path(out)


def preview_grid(dataset_dir: str | Path, out: str | Path, *, n_frames: int = 6, tile=(160, 240), strip: int = 6) -> Path:
    """Render ``n_frames`` frames (evenly spread over the dataset) and, below them, ``strip``
    frames of one sequence of a loose garment (a coat's flare and swing; 0: no strip); write a PNG."""
    from avatarbench.datasets.cloth import LOOSE_CLOTH_TYPES
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.datasets.synthetic import SyntheticCape

    dataset = SyntheticCape(dataset_dir)
    refs = list(dataset.frame_refs())
    if not refs:
        raise DatasetError(f"{dataset_dir}: no frames to preview")
    # one frame from the middle of each sequence, interleaving actions, so the grid shows
    # different motions, subjects and cloth types rather than consecutive frames
    sequences: dict[tuple, list] = {}
    for r in refs:
        sequences.setdefault((r.subject, r.cloth_type, r.action), []).append(r)
    actions = list(dict.fromkeys(k[2] for k in sequences))
    seen: dict[str, int] = {}
    rank = {}
    for k in sequences:  # k-th sequence of its action
        rank[k] = seen.get(k[2], 0)
        seen[k[2]] = rank[k] + 1
    ordered = sorted(sequences, key=lambda k: (rank[k], actions.index(k[2])))
    chosen = [ordered[i] for i in np.linspace(0, len(ordered) - 1, min(n_frames, len(ordered))).round().astype(int)]
    picks = [sequences[k][len(sequences[k]) // 2] for k in chosen]
    columns = []
    for ref in picks:
        frame = dataset.load(ref)
        columns.append(np.concatenate(_pair(dataset, frame, _camera(frame, tile)), axis=0))
    grid = np.concatenate(columns, axis=1)
    if strip > 0:
        loose = [k for k in sequences if k[1] in LOOSE_CLOTH_TYPES] or list(sequences)
        # the most moving motion on show: prefer a walk or a kick of a loose garment
        key = next((k for a in ("walk", "kick", "run") for k in loose if k[2] == a), loose[0])
        seq = sequences[key]
        frames = [dataset.load(seq[i]) for i in np.linspace(0, len(seq) - 1, min(strip, len(seq))).round().astype(int)]
        height = max(float(np.ptp(f.clothed.vertices[:, 1])) for f in frames) + 0.2
        cells = [_pair(dataset, f, _camera(f, tile, yaw=70.0, height=height))[1] for f in frames]
        row = np.concatenate(cells, axis=1)
        width = max(grid.shape[1], row.shape[1])

        def widen(image):
            return np.pad(image, ((0, 0), (0, width - image.shape[1]), (0, 0)), constant_values=255)

        grid = np.concatenate([widen(grid), np.full((8, width, 3), 255, np.uint8), widen(row)], axis=0)
    return _png(grid, out)


# the clip view: yawed 30 degrees, so the body's depth (cloth swing) shows
CLIP_YAW_DEG = 30.0
# head room above and below the tallest frame (metres)
CLIP_MARGIN_M = 0.25


def sequence_camera(meshes: Sequence, size: int, *, yaw_deg: float = CLIP_YAW_DEG,
                    margin: float = CLIP_MARGIN_M, fit_width: bool = True):
    """The fixed camera of a sequence clip (a `avatarbench.datasets.render.Camera`), framed on
    ``meshes`` (the sequence's ground-truth clothed meshes): aimed at the mean of their
    bounding-box centres, the tallest of them plus ``margin`` filling the height; ``size`` px
    high and two thirds as wide, both rounded down to multiples of 16 (H.264 macroblocks).
    With ``fit_width`` the image widens (in steps of 16 px) until every mesh fits across it,
    so raised arms or a kick are not cut off at the edges. Without ``fit_width`` it is `sequence_clip`'s framing."""
    from avatarbench.datasets.errors import DatasetError

    if not meshes:
        raise DatasetError("a clip needs at least one frame to frame its camera on")
    height = max(float(np.ptp(m.vertices[:, 1])) for m in meshes) + margin
    tile_h = max(16, int(size) // 16 * 16)
    tile_w = max(16, tile_h * 2 // 3 // 16 * 16)
    centre = np.mean([m.bounds().mean(axis=0) for m in meshes], axis=0)
    camera = Camera(width=tile_w, height=tile_h, focal=tile_h * 3.0 / height, yaw_deg=yaw_deg,
                    target=tuple(float(c) for c in centre))
    if fit_width:
        m = camera.cam_to_world
        points = np.concatenate([mesh.vertices for mesh in meshes]) - m[:3, 3]
        cam = points @ m[:3, :3]  # world -> camera
        half = float(np.max(np.abs(camera.focal * cam[:, 0] / np.maximum(cam[:, 2], 1e-6))))
        needed = int(np.ceil((2 * half + 8) / 16)) * 16  # 4 px of air either side
        if needed > tile_w:
            camera = Camera(width=needed, height=tile_h, focal=camera.focal, yaw_deg=yaw_deg, target=camera.target)
    return camera


def write_mp4(out: str | Path, images: Iterable[np.ndarray], fps: float) -> Path:
    """Write (H, W, 3) uint8 ``images`` as an H.264 MP4 (yuv420p; libx264 from imageio-ffmpeg)
    at ``fps``, through a temporary file and a rename. Width and height must be even (yuv420p
    halves the chroma planes); they are kept as they are, never rescaled."""
    import imageio_ffmpeg

    from avatarbench.datasets.errors import DatasetError

    out = Path(out)
    images = iter(images)
    first = next(images, None)
    if first is None:
        raise DatasetError(f"{out}: a clip needs at least one frame")
    h, w = first.shape[:2]
    if h % 2 or w % 2:
        raise DatasetError(f"{out}: frames are {w}x{h} px; H.264 yuv420p needs even sizes")
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial-{os.getpid()}{out.suffix}")
    writer = imageio_ffmpeg.write_frames(str(partial), (w, h), fps=float(fps), codec="libx264",
                                         pix_fmt_out="yuv420p", macro_block_size=2, quality=7)
    try:
        writer.send(None)
        for image in (first, *images):
            if image.shape[:2] != (h, w):
                raise DatasetError(f"{out}: frame of {image.shape[1]}x{image.shape[0]} px in a {w}x{h} clip")
            writer.send(np.ascontiguousarray(image, dtype=np.uint8))
        writer.close()
        os.replace(partial, out)
    except BaseException:
        writer.close()
        partial.unlink(missing_ok=True)
        raise
    return out


def sequence_clip(dataset_dir: str | Path, out: str | Path, *, subject: str, action: str, cloth_type: str | None = None,
                  fps: float | None = None, size: int = 320) -> Path:
    """Write an MP4 (H.264, by the ffmpeg that imageio-ffmpeg ships) of one sequence: the body
    and the clothed frame side by side, from a fixed camera (`sequence_camera`), at the
    sequence's recorded frame rate unless ``fps`` is given (`write_mp4`)."""
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.datasets.synthetic import SyntheticCape

    dataset = SyntheticCape(dataset_dir)
    info = dataset.subject(subject)
    cloth = cloth_type or info["cloth_types"][0]
    if cloth not in info["cloth_types"]:
        raise DatasetError(f"{subject} does not wear {cloth!r}; it wears {', '.join(info['cloth_types'])}")
    refs = [r for r in dataset.frame_refs(subject) if r.cloth_type == cloth and r.action == action]
    if not refs:
        known = sorted({r.action for r in dataset.frame_refs(subject) if r.cloth_type == cloth})
        raise DatasetError(f"{subject}/{cloth}: no frames of action {action!r}; actions: {', '.join(known)}")
    recorded = dataset.manifest.get("sequences", {}).get(subject, {}).get(cloth, {}).get(action, {}).get("fps")
    rate = float(fps or recorded or 10.0)
    frames = [dataset.load(r) for r in refs]
    cam = sequence_camera([f.clothed for f in frames], size, fit_width=False)
    return write_mp4(out, (np.concatenate(_pair(dataset, f, cam), axis=1) for f in frames), rate)
