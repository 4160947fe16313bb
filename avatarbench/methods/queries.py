"""What a method's `predict` receives, one query type per task.

An avatar method gets the pose of a test frame (`AvatarQuery`), a scan-registration method the
scan and the body model to fit (`ScanQuery`), an image method one view and the body model
(`ImageQuery`). None of them carries the ground truth, except `AvatarQuery.oracle_mesh` for
unranked references.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from avatarbench.datasets.frame import Frame
from avatarbench.geometry import Mesh

__all__ = ["AvatarQuery", "ScanQuery", "ImageQuery"]


def _frame_name(frame: Frame) -> str:
    return f"{frame.subject}/{frame.action}/{frame.index}"


@dataclass(frozen=True, eq=False)
class AvatarQuery:
    """A test frame of an avatar task: the pose to animate the fitted avatar to.

    ``pose`` (24, 3) axis-angle, ``transl`` (3,) metres, ``bone_transforms`` (24, 4, 4) rest
    -> posed, ``joints`` (24, 3) posed; ``depth_points`` / ``depth_normals`` (N, 3) where the
    method asks for depth (``inputs=("depth",)``). ``oracle_mesh`` is the ground truth, set only
    for methods whose spec is not ranked (the ground-truth oracle). ``pose_offsets`` (V, 3) are
    the body model's pose blend shapes for ``pose`` (`Frame.pose_offsets`), None for a model
    without them: a method that re-poses canonical clothing adds them as the body model does.
    """

    pose: np.ndarray
    transl: np.ndarray
    bone_transforms: np.ndarray
    joints: np.ndarray
    depth_points: np.ndarray | None = None
    depth_normals: np.ndarray | None = None
    oracle_mesh: Mesh | None = None
    pose_offsets: np.ndarray | None = None

    @classmethod
    def of_frame(cls, frame: Frame, *, oracle: bool = False) -> "AvatarQuery":
        """The query of a test frame: its pose and observations; the ground truth only for an
        oracle."""
        return cls(frame.pose, frame.transl, frame.bone_transforms, frame.joints, frame.depth_points,
                   frame.depth_normals, oracle_mesh=frame.clothed if oracle else None,
                   pose_offsets=frame.pose_offsets)


@dataclass(frozen=True, eq=False)
class ScanQuery:
    """A scan to register: ``scan_points`` (N, 3) metres and ``body``, the body model to fit
    (its topology and parameterisation, not the subject's shape). No pose, no skeleton."""

    scan_points: np.ndarray
    body: Any

    @classmethod
    def of_frame(cls, frame: Frame, body: Any) -> "ScanQuery":
        """The scan of a test frame."""
        if frame.scan_points is None:
            raise ValueError(f"{_frame_name(frame)}: frame has no scan")
        return cls(frame.scan_points, body)


@dataclass(frozen=True, eq=False)
class ImageQuery:
    """One image of a test frame: ``view`` (a `avatarbench.datasets.views.ViewImage`: normal
    map, silhouette, camera) and ``body``, the body model to fit. ``pose`` (24, 3) and
    ``transl`` (3,) are the ground truth's, set only for unranked references that ask for
    ``gt_pose`` (the mean body posed like the subject)."""

    view: Any
    body: Any
    pose: np.ndarray | None = None
    transl: np.ndarray | None = None

    @classmethod
    def of_frame(cls, frame: Frame, body: Any, yaw_deg: float, *, with_pose: bool = False) -> "ImageQuery":
        """The view of a test frame at ``yaw_deg``; ``with_pose`` adds the true pose."""
        if not frame.views or float(yaw_deg) not in frame.views:
            raise ValueError(f"{_frame_name(frame)}: frame has no view at yaw {yaw_deg}")
        pose, transl = (frame.pose, frame.transl) if with_pose else (None, None)
        return cls(frame.views[float(yaw_deg)], body, pose, transl)
