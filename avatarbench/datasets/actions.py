"""Procedural motions: joint-angle trajectories for the 24-part skeleton, within joint limits.

Angles are anatomical (flexion, abduction, twist) and turned into axis-angle rotations about
axes taken from the rest skeleton, so the same action works on any body shape and on any
rest pose (Anny's A-pose or SMPL's T-pose). Rotations are in each parent's rest frame, which is
world-aligned (Y up, the body facing +Z), as `BodyModel.pose` expects.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from avatarbench.datasets.skeleton import N_PARTS, SMPL_PART_NAMES, part_index

__all__ = ["ACTIONS", "ACTION_SECONDS", "action_poses", "action_pose_at", "JOINT_LIMITS_DEG"]

# largest rotation angle per part (degrees); poses are clipped to these
JOINT_LIMITS_DEG = {
    "pelvis": 60, "left_hip": 120, "right_hip": 120, "spine1": 35, "left_knee": 140,
    "right_knee": 140, "spine2": 35, "left_ankle": 40, "right_ankle": 40, "spine3": 35,
    "left_foot": 30, "right_foot": 30, "neck": 40, "left_collar": 25, "right_collar": 25,
    "head": 40, "left_shoulder": 150, "right_shoulder": 150, "left_elbow": 145,
    "right_elbow": 145, "left_wrist": 60, "right_wrist": 60, "left_hand": 30, "right_hand": 30,
}  # fmt: skip

X, Y, Z = np.eye(3)


class _PoseBuilder:
    """Accumulates anatomical rotations for one frame."""

    def __init__(self, joints: np.ndarray):
        self.joints = joints
        self.rot = [Rotation.identity() for _ in range(N_PARTS)]

    def _axis_rotate(self, part: str, axis: np.ndarray, degrees: float) -> None:
        j = part_index(part)
        self.rot[j] = Rotation.from_rotvec(np.deg2rad(degrees) * axis) * self.rot[j]

    def _bone(self, part: str, child: str) -> np.ndarray:
        d = self.joints[part_index(child)] - self.joints[part_index(part)]
        return d / np.linalg.norm(d)

    def swing(self, part: str, child: str, toward: np.ndarray, degrees: float) -> None:
        """Rotate the bone part -> child toward a direction (flexion, abduction, raising)."""
        axis = np.cross(self._bone(part, child), toward)
        self._axis_rotate(part, axis / np.linalg.norm(axis), degrees)

    def twist(self, part: str, degrees: float) -> None:
        """Rotate about the vertical axis (torso and neck twists)."""
        self._axis_rotate(part, Y, degrees)

    # anatomical shorthands (side is "left" or "right")
    def hip_flex(self, side, deg):  # thigh forward
        self.swing(f"{side}_hip", f"{side}_knee", Z, deg)

    def hip_abduct(self, side, deg):  # leg out sideways
        self.swing(f"{side}_hip", f"{side}_knee", X if side == "left" else -X, deg)

    def knee_flex(self, side, deg):  # shin backwards
        self.swing(f"{side}_knee", f"{side}_ankle", -Z, deg)

    def ankle_flex(self, side, deg):  # toes up
        self._axis_rotate(f"{side}_ankle", -X, deg)

    def shoulder_raise(self, side, deg):  # arm up sideways
        self.swing(f"{side}_shoulder", f"{side}_elbow", Y, deg)

    def shoulder_flex(self, side, deg):  # arm forward
        self.swing(f"{side}_shoulder", f"{side}_elbow", Z, deg)

    def elbow_flex(self, side, deg):  # forearm forward / up (negative straightens)
        self.swing(f"{side}_elbow", f"{side}_wrist", Z, deg)

    def spine_bend(self, deg):  # forward, spread over the three spine parts
        for p in ("spine1", "spine2", "spine3"):
            self._axis_rotate(p, X, deg / 3)

    def rotvecs(self) -> np.ndarray:
        out = np.stack([r.as_rotvec() for r in self.rot])
        limits = np.deg2rad([JOINT_LIMITS_DEG[p] for p in SMPL_PART_NAMES])
        norm = np.linalg.norm(out, axis=1)
        scale = np.where(norm > limits, limits / np.maximum(norm, 1e-12), 1.0)
        return out * scale[:, None]


def _wave(p):  # a full cycle over the phase p in [0, 1)
    return np.sin(2 * np.pi * p)


def _rise(p):  # 0 -> 1 -> 0 over one cycle
    return 0.5 * (1 - np.cos(2 * np.pi * p))


def _walk(b: _PoseBuilder, p: float, speed: float = 1.0):
    s = _wave(p)
    for side, sign in (("left", 1), ("right", -1)):
        b.hip_flex(side, 25 * speed * sign * s)
        b.knee_flex(side, 10 + 35 * speed * _rise(p + (0.0 if side == "left" else 0.5) + 0.1) ** 2)
        b.shoulder_flex(side, -20 * speed * sign * s)
        b.elbow_flex(side, 10 + 10 * speed)
    b.twist("spine2", 5 * s)


def _run(b, p):
    _walk(b, p, speed=1.6)
    b.spine_bend(10)
    for side in ("left", "right"):
        # about 50 degrees in all: at a sprinter's 90 the body model's own skinning folds the
        # inside of the elbow through itself (on the 13k-vertex topology, over 0.5% of the
        # vertices already at 75 degrees)
        b.elbow_flex(side, 20)


def _squat(b, p):
    s = _rise(p)
    for side in ("left", "right"):
        b.hip_flex(side, 60 * s)
        b.knee_flex(side, 75 * s)
        b.ankle_flex(side, -15 * s)
        b.shoulder_flex(side, 70 * s)
    b.spine_bend(20 * s)


def _arm_raise(b, p):
    s = _rise(p)
    for side in ("left", "right"):
        b.shoulder_raise(side, 110 * s)
        b.elbow_flex(side, -30 * s)


def _twist(b, p):
    s = _wave(p)
    for part in ("spine1", "spine2", "spine3"):
        b.twist(part, 12 * s)
    for side in ("left", "right"):
        b.shoulder_raise(side, 25)


def _jumping_jacks(b, p):
    s = _rise(p)
    for side in ("left", "right"):
        b.shoulder_raise(side, 130 * s)
        b.hip_abduct(side, 20 * s)
        b.elbow_flex(side, -20 * s)


def _kick(b, p):
    kicking = "left" if p < 0.5 else "right"
    s = _rise((2 * p) % 1.0)
    b.hip_flex(kicking, 55 * s)
    b.knee_flex(kicking, 45 * np.sin(np.pi * s) ** 2)
    for side in ("left", "right"):
        b.shoulder_raise(side, 30)
        b.elbow_flex(side, 40)


def _reach(b, p):
    side = "left" if p < 0.5 else "right"
    s = _rise((2 * p) % 1.0)
    b.shoulder_flex(side, 95 * s)
    b.elbow_flex(side, -35 * s)
    b.spine_bend(15 * s)
    b.twist("spine3", (-12 if side == "left" else 12) * s)


def _bend(b, p):
    s = _rise(p)
    b.spine_bend(60 * s)
    for side in ("left", "right"):
        b.hip_flex(side, 40 * s)
        b.shoulder_flex(side, 55 * s)


def _random_pose(b, p):
    """An independent plausible pose per frame (for body fitting, where frames are not a
    motion): each limb and the torso get random anatomical angles within moderate ranges,
    drawn from a generator seeded by the frame's phase, so a frame is reproducible."""
    rng = np.random.default_rng(int(p * 2**31))
    for side in ("left", "right"):
        b.hip_flex(side, rng.uniform(-20, 70))
        b.hip_abduct(side, rng.uniform(0, 25))
        b.knee_flex(side, rng.uniform(0, 80))
        b.shoulder_raise(side, rng.uniform(-10, 120))
        b.shoulder_flex(side, rng.uniform(-30, 80))
        b.elbow_flex(side, rng.uniform(-20, 100))
    b.spine_bend(rng.uniform(-10, 35))
    b.twist("spine2", rng.uniform(-20, 20))
    b.twist("pelvis", rng.uniform(-30, 30))
    b.twist("neck", rng.uniform(-25, 25))


ACTIONS: dict[str, Callable[[_PoseBuilder, float], None]] = {
    "walk": _walk, "run": _run, "squat": _squat, "arm_raise": _arm_raise, "twist": _twist,
    "jumping_jacks": _jumping_jacks, "kick": _kick, "reach": _reach, "bend": _bend,
    "random_pose": _random_pose,
}  # fmt: skip


# Length of one cycle of each motion in seconds, so that motions are continuous in time and
# frames are recorded at a frame rate (frames per cycle / these seconds). `random_pose` is not
# a motion: its frames are independent poses, with no time between them.
ACTION_SECONDS: dict[str, float] = {
    "walk": 1.2, "run": 0.8, "squat": 2.4, "arm_raise": 2.0, "twist": 2.0, "jumping_jacks": 1.2,
    "kick": 2.4, "reach": 3.0, "bend": 3.0, "random_pose": 0.0,
}  # fmt: skip


def action_pose_at(action: str, phase: float, rest_joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (24, 3) axis-angle and translation (3,) of an action at a phase (a fraction of
    its cycle; only its fractional part counts), for any phase, so a simulator can drive the
    body between recorded frames."""
    if action not in ACTIONS:
        raise KeyError(f"unknown action {action!r}; known: {', '.join(ACTIONS)}")
    p = float(phase) % 1.0
    builder = _PoseBuilder(rest_joints)
    ACTIONS[action](builder, p)
    transl = np.zeros(3)
    if action == "jumping_jacks":
        transl[1] = 0.06 * np.sin(np.pi * ((2 * p) % 1.0))
    return builder.rotvecs(), transl


def action_poses(action: str, n_frames: int, rest_joints: np.ndarray, *, cycles: int = 1,
                 phase: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (T, 24, 3) axis-angle and translations (T, 3) of an action over ``n_frames``.

    ``rest_joints`` (24, 3) give the limb axes. ``cycles`` repetitions of the motion, starting
    at ``phase`` (fraction of a cycle). Translations are zero except the jumping-jack bounce;
    the dataset builder adds the vertical offset that keeps the feet on the floor.
    """
    if action not in ACTIONS:
        raise KeyError(f"unknown action {action!r}; known: {', '.join(ACTIONS)}")
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    rot = np.zeros((n_frames, N_PARTS, 3))
    transl = np.zeros((n_frames, 3))
    for t in range(n_frames):
        rot[t], transl[t] = action_pose_at(action, phase + cycles * t / n_frames, rest_joints)
    return rot, transl
