"""The observations the harness renders for a method, as its spec's ``inputs`` ask.

``"depth"``: MetaAvatar's depth points of the clothed mesh. A test frame's camera yaws 45
degrees per frame index; a fitting frame's yaws 45 degrees per its place among the subject's
fitting frames (``view_index``), as MetaAvatar's fine-tuning loader turns it; a training
frame's yaw is random, seeded by the frame and the cell's seed only, so every method of a suite
sees the same observation (a method may render its training frames anew on every visit, as
MetaAvatar's family does: `avatarbench.datasets.render.rotated_view_hits`).
``"scan"``: a simulated scan of the clothed mesh (`avatarbench.datasets.scan`), seeded the same
way, for training and test frames alike.
``"image"``: normal-map / silhouette views of the clothed mesh (`avatarbench.datasets.views`):
LVD's yaws 0, 90, 180, 270 for a test frame, four evenly spread yaws from a seeded start for a
training frame. ``"gt_pose"`` is no rendering: it lets image queries carry the pose.
"""
from __future__ import annotations

import zlib

from avatarbench.methods.base import INPUTS

__all__ = ["observe", "training_view_seed", "INPUTS"]


def training_view_seed(seed: int, subject: str, cloth_type: str, action: str, index: int) -> int:
    """The camera seed of a fitting / training frame."""
    return zlib.crc32(f"{seed}/{subject}/{cloth_type}/{action}/{index}".encode())


def observe(frame, spec, seed: int, *, test: bool, view_index: int | None = None):
    """``frame`` with the observations ``spec.inputs`` names attached. ``view_index`` (a
    fitting frame's place among its subject's fitting frames, from 1) sets its depth view's
    yaw to 45 ``view_index`` degrees instead of the seeded random yaw."""
    frame_seed = training_view_seed(seed, frame.subject, frame.cloth_type, frame.action, frame.index)
    if "scan" in spec.inputs:
        from avatarbench.datasets.scan import frame_with_scan

        frame = frame_with_scan(frame, seed=frame_seed)
    if "depth" in spec.inputs:
        from avatarbench.datasets.render import frame_with_depth

        if test:
            frame = frame_with_depth(frame, view_index=frame.index)
        elif view_index is not None:
            frame = frame_with_depth(frame, view_index=view_index, seed=frame_seed)
        else:
            frame = frame_with_depth(frame, seed=frame_seed)
    if "image" in spec.inputs:
        from avatarbench.datasets.views import VIEW_YAWS, frame_with_views, training_yaws

        frame = frame_with_views(frame, VIEW_YAWS if test else training_yaws(frame_seed, len(VIEW_YAWS)))
    return frame
