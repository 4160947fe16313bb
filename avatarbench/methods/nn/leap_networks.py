"""LEAP's networks (Mihajlovic et al., CVPR 2021): PointNet-style body encoders, conditional
batch-norm blocks, forward / inverse skinning networks and the occupancy decoder.

Written from the facts of the official code (neuralbodies/leap, leap/modules/*.py): layer
sizes, activations, initialisation, the structure code's propagation along the kinematic
tree and the blending of per-bone features by a point's skinning weights. Tensors are laid
out (B, T, F) (batch, points, features) rather than the official (B, F, T); a 1x1 Conv1d is a
Linear on the last axis, and BatchNorm1d over (B, F, T) normalises each feature over the
batch and the points, as `CBatchNorm` does on the flattened (B * T, F).

One change of computation, not of result: where a conditional batch-norm's code is the same
for every point of a body (the skinning networks), its scale and shift are computed once per
body rather than once per point (the official code repeats the code along the points).

MetaAvatar's extension (supplementary Sec. 3.2): a one-hot cloth type is concatenated to
LEAP's global feature (shape code and structure code) before the per-bone projection
(`LocalFeatureEncoder`).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from avatarbench.methods.nn.skinning import unskin

__all__ = ["CBatchNorm", "ResnetBlockFC", "ResnetPointNet", "CResnetBlock", "LBSNet", "ForwardLBS", "InverseLBS",
           "BoneMLP", "StructureEncoder", "LocalFeatureEncoder", "OccupancyNet", "LEAPOccupancy", "weights_l1",
           "occupancy_loss"]


class CBatchNorm(nn.Module):
    """Conditional batch norm: ``gamma(c) * BN(x) + beta(c)``, BN without affine parameters
    (official layers.py:21-62). ``gamma`` / ``beta`` are linear in ``c`` and start at 1 / 0
    (their weights zero). ``x`` (B, T, F); ``c`` (B, C) (one code per body) or (B, T, C)."""

    def __init__(self, c_dim: int, f_dim: int):
        super().__init__()
        self.conv_gamma = nn.Linear(c_dim, f_dim)
        self.conv_beta = nn.Linear(c_dim, f_dim)
        self.bn = nn.BatchNorm1d(f_dim, affine=False)
        nn.init.zeros_(self.conv_gamma.weight)
        nn.init.zeros_(self.conv_beta.weight)
        nn.init.ones_(self.conv_gamma.bias)
        nn.init.zeros_(self.conv_beta.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        b, t, f = x.shape
        net = self.bn(x.reshape(b * t, f)).reshape(b, t, f)
        gamma, beta = self.conv_gamma(c), self.conv_beta(c)
        if c.ndim == 2:  # a code per body: the same scale and shift for all its points
            gamma, beta = gamma[:, None], beta[:, None]
        return gamma * net + beta


class ResnetBlockFC(nn.Module):
    """``shortcut(x) + fc_1(relu(fc_0(relu(x))))``, ``fc_1`` zero-initialised; the shortcut is a
    bias-free linear map when the sizes differ (official layers.py:121-163)."""

    def __init__(self, size_in: int, size_out: int | None = None, size_h: int | None = None):
        super().__init__()
        size_out = size_in if size_out is None else size_out
        size_h = min(size_in, size_out) if size_h is None else size_h
        self.fc_0 = nn.Linear(size_in, size_h)
        self.fc_1 = nn.Linear(size_h, size_out)
        self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out, bias=False)
        nn.init.zeros_(self.fc_1.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dx = self.fc_1(torch.relu(self.fc_0(torch.relu(x))))
        return (x if self.shortcut is None else self.shortcut(x)) + dx


class ResnetPointNet(nn.Module):
    """PointNet with ResNet blocks and max-pooling (official layers.py:65-118): points (B, N, 3)
    -> a global code (B, out_dim). Five blocks from 2 x hidden to hidden features, each but the
    last followed by concatenating the max over the points."""

    def __init__(self, out_dim: int, hidden_dim: int):
        super().__init__()
        self.fc_pos = nn.Linear(3, 2 * hidden_dim)
        self.blocks = nn.ModuleList([ResnetBlockFC(2 * hidden_dim, hidden_dim) for _ in range(5)])
        self.fc_c = nn.Linear(hidden_dim, out_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        net = self.blocks[0](self.fc_pos(points))
        for block in self.blocks[1:]:
            pooled = net.max(dim=1, keepdim=True)[0].expand_as(net)
            net = block(torch.cat([net, pooled], dim=-1))
        return self.fc_c(torch.relu(net.max(dim=1)[0]))


class CResnetBlock(nn.Module):
    """``x + fc_1(relu(CBN_1(fc_0(relu(CBN_0(x, c))), c)))``, ``fc_1`` zero-initialised
    (official layers.py:166-212, equal sizes)."""

    def __init__(self, c_dim: int, size: int):
        super().__init__()
        self.bn_0, self.bn_1 = CBatchNorm(c_dim, size), CBatchNorm(c_dim, size)
        self.fc_0, self.fc_1 = nn.Linear(size, size), nn.Linear(size, size)
        nn.init.zeros_(self.fc_1.weight)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        net = self.fc_0(torch.relu(self.bn_0(x, c)))
        return x + self.fc_1(torch.relu(self.bn_1(net, c)))


class LBSNet(nn.Module):
    """The skinning decoder shared by both directions (official encoders.py:39-84): a point
    (B, T, 3) -> linear to ``hidden`` -> 3 conditional ResNet blocks -> CBN, ReLU -> linear to
    ``n_parts`` -> softmax, conditioned on a body code (B, C) from `condition`. ``zero_last``
    zero-initialises the output layer: with a body prior the network starts as the prior."""

    def __init__(self, c_dim: int, n_parts: int, hidden: int, pn_dim: int, zero_last: bool = False):
        super().__init__()
        self.point_encoder = ResnetPointNet(pn_dim, hidden)
        self.fc_p = nn.Linear(3, hidden)
        self.blocks = nn.ModuleList([CResnetBlock(c_dim, hidden) for _ in range(3)])
        self.bn = CBatchNorm(c_dim, hidden)
        self.fc_out = nn.Linear(hidden, n_parts)
        if zero_last:
            nn.init.zeros_(self.fc_out.weight)
            nn.init.zeros_(self.fc_out.bias)

    def weights(self, points: torch.Tensor, code: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """Skinning weights (B, T, n_parts) of ``points`` (B, T, 3) under body codes (B, C);
        with ``prior`` weights (B, T, n_parts) the network's output corrects them
        (`avatarbench.methods.nn.skinning.with_body_prior`)."""
        from avatarbench.methods.nn.skinning import with_body_prior

        net = self.fc_p(points)
        for block in self.blocks:
            net = block(net, code)
        return with_body_prior(self.fc_out(torch.relu(self.bn(net, code))), prior)


class ForwardLBS(LBSNet):
    """Canonical points -> forward skinning weights, conditioned on the PointNet code of the
    canonical body's vertices (official modules.py:96-129; code size ``pn_dim``)."""

    def __init__(self, n_parts: int = 24, hidden: int = 200, pn_dim: int = 100, zero_last: bool = False):
        super().__init__(pn_dim, n_parts, hidden, pn_dim, zero_last)

    def condition(self, canonical_body: torch.Tensor) -> torch.Tensor:
        """The body code (B, pn_dim) of canonical body vertices (B, N, 3)."""
        return self.point_encoder(canonical_body)

    def forward(self, points: torch.Tensor, canonical_body: torch.Tensor, prior: torch.Tensor | None = None
                ) -> torch.Tensor:
        return self.weights(points, self.condition(canonical_body), prior)


class InverseLBS(LBSNet):
    """Posed points -> inverse skinning weights, conditioned on the PointNet codes of the
    canonical and the posed body (one shared encoder) and an MLP code of the bone transforms'
    top 3 x 4 rows, ``n_parts * 12 -> 100 -> 100 -> trans_dim`` with ReLUs (official
    modules.py:7-69)."""

    def __init__(self, n_parts: int = 24, hidden: int = 200, pn_dim: int = 100, trans_dim: int = 80,
                 zero_last: bool = False):
        super().__init__(2 * pn_dim + trans_dim, n_parts, hidden, pn_dim, zero_last)
        self.fc_fwd = nn.Sequential(nn.Linear(n_parts * 12, 100), nn.ReLU(), nn.Linear(100, 100), nn.ReLU(),
                                    nn.Linear(100, trans_dim))

    def condition(self, canonical_body: torch.Tensor, posed_body: torch.Tensor,
                  transforms: torch.Tensor) -> torch.Tensor:
        """The body code (B, 2 pn_dim + trans_dim) of canonical and posed body vertices
        (B, N, 3) and bone transforms (B, J, 4, 4)."""
        b = transforms.shape[0]
        return torch.cat([self.point_encoder(canonical_body), self.point_encoder(posed_body),
                          self.fc_fwd(transforms[..., :3, :].reshape(b, -1))], dim=-1)

    def forward(self, points: torch.Tensor, canonical_body: torch.Tensor, posed_body: torch.Tensor,
                transforms: torch.Tensor, prior: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Inverse weights (B, T, J) and the canonical points (B, T, 3) they unskin to."""
        w = self.weights(points, self.condition(canonical_body, posed_body, transforms), prior)
        return w, unskin(points, w, transforms)


class BoneMLP(nn.Module):
    """One bone's encoder: cat(bone input, parent feature) -> linear (same width), ReLU ->
    linear to the feature size, ReLU (official layers.py:5-18)."""

    def __init__(self, bone_dim: int, feature_dim: int):
        super().__init__()
        n = bone_dim + feature_dim
        self.net = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, feature_dim), nn.ReLU())

    def forward(self, bone: torch.Tensor, parent_feature: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([bone, parent_feature], dim=-1))


class StructureEncoder(nn.Module):
    """LEAP's structure code (official encoders.py:173-225): each bone's input is its local
    rotation (9), its rest offset from the parent joint (3; the root's rest position) and the
    offset's length (1); bone k's `BoneMLP` reads it with its parent's feature, the root's with
    a linear projection of all bones' rotations and offsets (the "bone prior"), so features
    flow from the root down the kinematic tree. Returns (B, J * feature_dim)."""

    def __init__(self, feature_dim: int, parents: Sequence[int]):
        super().__init__()
        self.parents = tuple(int(p) for p in parents)
        for k, p in enumerate(self.parents):
            if not (p == -1 if k == 0 else 0 <= p < k):
                raise ValueError(f"parents must list the root first (-1) and each parent before its child; "
                                 f"part {k} has parent {p}")
        n = len(self.parents)
        self.feature_dim = feature_dim
        self.proj_bone_prior = nn.Linear(n * 12, feature_dim)
        self.net = nn.ModuleList([BoneMLP(13, feature_dim) for _ in range(n)])

    @property
    def out_dim(self) -> int:
        """Size of the code: parts x feature size."""
        return len(self.parents) * self.feature_dim

    def per_bone(self, rotations: torch.Tensor, rel_joints: torch.Tensor) -> torch.Tensor:
        """Per-bone features (B, J, feature_dim) of local rotations (B, J, 3, 3) and rest
        offsets (B, J, 3)."""
        b, j = rel_joints.shape[:2]
        bone = torch.cat([rotations.reshape(b, j, 9), rel_joints], dim=-1)  # B x J x 12
        prior = self.proj_bone_prior(bone.reshape(b, -1))
        inputs = torch.cat([bone, rel_joints.norm(dim=-1, keepdim=True)], dim=-1)
        features: list[torch.Tensor] = []
        for k, mlp in enumerate(self.net):
            p = self.parents[k]
            features.append(mlp(inputs[:, k], prior if p < 0 else features[p]))
        return torch.stack(features, dim=1)

    def forward(self, rotations: torch.Tensor, rel_joints: torch.Tensor) -> torch.Tensor:
        return self.per_bone(rotations, rel_joints).flatten(1)


class LocalFeatureEncoder(nn.Module):
    """The global feature (B, z_dim) -> one feature per bone by a per-bone linear map (the
    official grouped 1x1 convolution, encoders.py:271-327, whose default init this keeps:
    U(+-1/sqrt(z_dim)) for weights and biases), blended per point by its skinning weights."""

    def __init__(self, n_parts: int, z_dim: int, feature_len: int):
        super().__init__()
        bound = 1.0 / z_dim ** 0.5
        self.weight = nn.Parameter(torch.empty(n_parts, z_dim, feature_len).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_parts, feature_len).uniform_(-bound, bound))

    def per_bone(self, global_feature: torch.Tensor) -> torch.Tensor:
        """(B, z_dim) -> per-bone features (B, J, feature_len)."""
        return torch.einsum("bz,jzf->bjf", global_feature, self.weight) + self.bias

    def forward(self, global_feature: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Per-point features (B, T, feature_len) for skinning weights (B, T, J)."""
        return torch.bmm(weights, self.per_bone(global_feature))


class OccupancyNet(nn.Module):
    """The occupancy decoder (official encoders.py:87-133): a canonical point -> linear to
    ``hidden`` -> 5 x (CBN, ReLU, linear) -> CBN, ReLU -> linear to 1 logit, every CBN
    conditioned on the point's local feature and its cycle distance (c_dim = feature_len + 1)."""

    def __init__(self, feature_len: int, hidden: int = 256):
        super().__init__()
        c_dim = feature_len + 1
        self.fc_p = nn.Linear(3, hidden)
        self.fcs = nn.ModuleList([nn.Linear(hidden, hidden) for _ in range(5)])
        self.bns = nn.ModuleList([CBatchNorm(c_dim, hidden) for _ in range(6)])
        self.fc_out = nn.Linear(hidden, 1)

    def forward(self, canonical_points: torch.Tensor, local_feature: torch.Tensor,
                cycle_distance: torch.Tensor) -> torch.Tensor:
        """Occupancy logits (B, T)."""
        c = torch.cat([local_feature, cycle_distance], dim=-1)
        net = self.fc_p(canonical_points)
        for fc, bn in zip(self.fcs, self.bns[:-1]):
            net = fc(torch.relu(bn(net, c)))
        return self.fc_out(torch.relu(self.bns[-1](net, c)))[..., 0]


class LEAPOccupancy(nn.Module):
    """LEAP's occupancy model (official encoders.py:330-396, without the unused pose encoder of
    its config, ``pose_encoder: null``): the global feature is the shape code (PointNet of the
    canonical body, ``shape_dim``), the structure code (J x ``structure_dim``) and, MetaAvatar's
    extension, the one-hot cloth type (``n_cloth``; 0 for none)."""

    def __init__(self, parents: Sequence[int], n_cloth: int, *, shape_dim: int = 100, shape_hidden: int = 128,
                 structure_dim: int = 6, feature_len: int = 120, hidden: int = 256):
        super().__init__()
        self.n_cloth = n_cloth
        self.shape_encoder = ResnetPointNet(shape_dim, shape_hidden)
        self.structure_encoder = StructureEncoder(structure_dim, parents)
        z_dim = shape_dim + self.structure_encoder.out_dim + n_cloth
        self.local_feature_encoder = LocalFeatureEncoder(len(parents), z_dim, feature_len)
        self.onet = OccupancyNet(feature_len, hidden)

    def bone_features(self, canonical_body: torch.Tensor, rotations: torch.Tensor, rel_joints: torch.Tensor,
                      cloth: torch.Tensor) -> torch.Tensor:
        """Per-bone features (B, J, feature_len) of a body: canonical vertices (B, N, 3), local
        rotations (B, J, 3, 3), rest offsets (B, J, 3) and cloth one-hots (B, n_cloth)."""
        parts = [self.shape_encoder(canonical_body), self.structure_encoder(rotations, rel_joints)]
        if self.n_cloth:
            parts.append(cloth)
        return self.local_feature_encoder.per_bone(torch.cat(parts, dim=-1))

    def decode(self, bone_features: torch.Tensor, canonical_points: torch.Tensor, weights: torch.Tensor,
               cycle_distance: torch.Tensor) -> torch.Tensor:
        """Occupancy logits (B, T) of canonical points (B, T, 3) with skinning weights (B, T, J)
        and cycle distances (B, T, 1), given `bone_features`."""
        return self.onet(canonical_points, torch.bmm(weights, bone_features), cycle_distance)


def weights_l1(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The official skinning loss: l1 over the parts, mean over points and bodies
    (leap_trainer.py:92, 112)."""
    return (predicted - target).abs().sum(-1).mean()


def occupancy_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The official occupancy loss: squared error of sigmoid occupancies, summed over a body's
    points, mean over bodies (leap_trainer.py:194-199)."""
    return ((torch.sigmoid(logits) - target) ** 2).sum(-1).mean()
