"""Linear blend skinning in torch: axis-angle rotations, the kinematic chain, skinning.

Conventions are SMPL's: each part rotation is an axis-angle vector in its parent's frame,
which is world-aligned in the rest pose; a bone transform ``A_k`` (4x4) maps a rest-pose point
rigidly attached to part k to its posed position, so a vertex is posed by
``v' = sum_k w_k A_k v`` (then translated). Everything is batched and differentiable.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

__all__ = ["axis_angle_to_matrix", "PosedBody", "forward_kinematics", "skin", "pose_feature"]

_SMALL_ANGLE = 1e-4


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3) by Rodrigues' formula.

    ``R = I + (sin t / t) K + ((1 - cos t) / t^2) K^2`` with ``K`` the cross-product matrix of
    the vector and ``t`` its length; small angles use the Taylor series, so a zero vector gives
    exactly the identity and gradients stay finite there.
    """
    if axis_angle.shape[-1] != 3:
        raise ValueError(f"axis-angle vectors must have a last dimension of 3, got {tuple(axis_angle.shape)}")
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis_angle.shape[:-1], 3, 3)
    theta2 = (axis_angle * axis_angle).sum(-1)
    small = theta2 < _SMALL_ANGLE**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


@dataclass(frozen=True)
class PosedBody:
    """Output of `BodyModel.pose`: ``vertices`` (B, V, 3), ``bone_transforms`` (B, J, 4, 4)
    (rest -> posed, translation included) and ``joints`` (B, J, 3) posed joint positions."""

    vertices: torch.Tensor
    bone_transforms: torch.Tensor
    joints: torch.Tensor


def forward_kinematics(
    rotations: torch.Tensor, joints: torch.Tensor, parents: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """World transforms of each part from local rotations.

    Args:
        rotations: (B, J, 3, 3) local rotation of each part in its parent's frame.
        joints: (B, J, 3) rest joint positions; ``parents[k] < k`` (root has -1).

    Returns:
        ``bone_transforms`` (B, J, 4, 4), mapping rest positions to posed ones, and posed
        ``joints`` (B, J, 3).
    """
    b, j = rotations.shape[:2]
    if joints.shape[:2] != (b, j) or len(parents) != j:
        raise ValueError(f"rotations {tuple(rotations.shape)}, joints {tuple(joints.shape)} and "
                         f"{len(parents)} parents disagree")
    offsets = joints.clone()
    offsets[:, 1:] = joints[:, 1:] - joints[:, list(parents[1:])]
    local = torch.zeros(b, j, 4, 4, dtype=rotations.dtype, device=rotations.device)
    local[..., :3, :3] = rotations
    local[..., :3, 3] = offsets
    local[..., 3, 3] = 1.0
    world = [local[:, 0]]
    for k in range(1, j):
        if not 0 <= parents[k] < k:
            raise ValueError(f"parents must precede their children; part {k} has parent {parents[k]}")
        world.append(world[parents[k]] @ local[:, k])
    world_t = torch.stack(world, dim=1)
    posed_joints = world_t[..., :3, 3]
    # A_k = G_k [I | -j_k]: subtract the rest joint so A_k acts on rest-pose coordinates.
    transforms = world_t.clone()
    transforms[..., :3, 3] = posed_joints - (world_t[..., :3, :3] @ joints[..., None])[..., 0]
    return transforms, posed_joints


def skin(vertices: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Blend rest ``vertices`` (B, V, 3) by ``weights`` (V, J) or (B, V, J) and bone
    ``transforms`` (B, J, 4, 4): ``v'_i = sum_k w_ik A_k v_i``."""
    if weights.ndim == 2:
        weights = weights.unsqueeze(0).expand(transforms.shape[0], -1, -1)
    blended = torch.einsum("bvj,bjrc->bvrc", weights, transforms)
    return (blended[..., :3, :3] @ vertices[..., None])[..., 0] + blended[..., :3, 3]


def pose_feature(rotations: torch.Tensor) -> torch.Tensor:
    """SMPL's pose blend-shape input: ``(R_k - I)`` of every non-root part, flattened,
    (B, 9 * (J - 1))."""
    eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    return (rotations[:, 1:] - eye).reshape(rotations.shape[0], -1)
