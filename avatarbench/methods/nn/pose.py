"""Pose inputs of pose-conditioned networks.

* `relative_quaternions`: the 23 non-root joint rotations (SMPL's pose parameters are already
  relative to each joint's parent) as unit quaternions, the input of MetaAvatar's MLP / PosEnc /
  SIREN ablations (92 features).
* `HierarchicalPoseEncoder`: MetaAvatar's encoder along the kinematic tree. Each joint's small
  MLP reads its rotation (flattened matrix), its rest-pose position, its bone length and its
  parent's feature; the root's "parent" is a linear map of all rotations and joints, and the
  root's own rotation (global orientation) is replaced by the identity. The per-joint features
  are concatenated (24 x 6 = 144 features by default).
"""
from __future__ import annotations

import torch
from torch import nn

from avatarbench.datasets.skeleton import N_PARTS, SMPL_PARENTS

__all__ = ["relative_quaternions", "HierarchicalPoseEncoder"]


def relative_quaternions(pose: torch.Tensor) -> torch.Tensor:
    """(B, 24, 3) axis-angle -> (B, 92): joints 1..23 as unit quaternions (w, x, y, z), w >= 0
    (q and -q are the same rotation; the sign is fixed so the input is a function of the pose)."""
    from kornia.geometry.conversions import axis_angle_to_quaternion

    q = axis_angle_to_quaternion(pose[:, 1:].reshape(-1, 3))
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(pose.shape[0], -1)


class HierarchicalPoseEncoder(nn.Module):
    """(rotations (B, 24, 3) axis-angle, rest joints (B, 24, 3)) -> (B, 24 * feature_dim).

    Rest joints should be in the same normalised frame as the network's query points; they
    depend on the subject, not the pose.
    """

    def __init__(self, feature_dim: int = 6, parents: tuple[int, ...] = SMPL_PARENTS):
        super().__init__()
        self.parents = parents
        self.feature_dim = feature_dim
        n = len(parents)
        self.global_feature = nn.Linear(n * 12, feature_dim)
        per_joint = 9 + 3 + 1 + feature_dim
        self.joint_mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(per_joint, per_joint), nn.ReLU(), nn.Linear(per_joint, feature_dim))
            for _ in parents)

    @property
    def out_features(self) -> int:
        return len(self.parents) * self.feature_dim

    def forward(self, pose: torch.Tensor, rest_joints: torch.Tensor) -> torch.Tensor:
        from kornia.geometry.conversions import axis_angle_to_rotation_matrix

        b = pose.shape[0]
        rot = axis_angle_to_rotation_matrix(pose.reshape(-1, 3)).reshape(b, N_PARTS, 9)
        rot = torch.cat([torch.eye(3, dtype=rot.dtype, device=rot.device).reshape(1, 1, 9).expand(b, 1, 9),
                         rot[:, 1:]], dim=1)  # the root's global orientation is not a shape cue
        parent_of = torch.tensor([max(p, 0) for p in self.parents], device=pose.device)
        bone = rest_joints - rest_joints[:, parent_of]
        bone[:, 0] = rest_joints[:, 0]
        length = bone.norm(dim=-1, keepdim=True)
        features: list[torch.Tensor] = [None] * len(self.parents)  # type: ignore[list-item]
        root_parent = self.global_feature(torch.cat([rot, rest_joints], dim=-1).reshape(b, -1))
        for j, p in enumerate(self.parents):  # SMPL order lists every parent before its children
            parent = root_parent if p < 0 else features[p]
            features[j] = self.joint_mlps[j](torch.cat([rot[:, j], rest_joints[:, j], length[:, j], parent], dim=-1))
        return torch.cat(features, dim=-1)
