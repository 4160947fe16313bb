"""NASA's part occupancy networks (Deng et al., ECCV 2020) and their blending.

One small MLP per body part reads the query point in that part's rest frame (the inverse of
the part's rest -> posed bone transform applied to the posed point) and outputs the part's
occupancy in [0, 1]; the parts are blended into one occupancy by a soft-max over the part
occupancies with constant ``k`` (official ``--soft_blend 5``) or by their maximum.

Each part network, as the official ``nasa_mlp`` (lib/model_utils.py:187-237): a dense layer to
``width`` and leaky ReLU (slope 0.1), three dense layers each added to its input before the
leaky ReLU (residual), a dense layer to one value and a sigmoid. Weights are Glorot-uniform and
biases zero, TensorFlow's ``tf.layers.dense`` defaults. The "D" (deformable) variant, the
official default (``--use_joint --projection``), also feeds each part the root joint expressed
in every part's frame (24 x 3 values), projected by one shared bias-free linear layer to 4
values per part (``reduce_dimension``, lib/model_utils.py:171-182, 240-248); the "R" (rigid)
variant reads the point alone. The 24 networks are evaluated together as batched matrix
products (weights stacked per part), which is the same function as 24 separate networks.
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["PartOccupancy", "blend_parts", "to_part_frames", "LEAKY_SLOPE", "ROOT_FEATURES"]

LEAKY_SLOPE = 0.1  # tf.nn.leaky_relu(alpha=0.1) in the official nasa_mlp
ROOT_FEATURES = 4  # reduce_dimension: 4 * n_parts outputs, 4 per part


def blend_parts(parts: torch.Tensor, constant: float, dim: int = -1) -> torch.Tensor:
    """Blend part occupancies ``parts`` (..., P, ...) along ``dim`` into one occupancy.

    ``constant`` >= 0: the soft-max blend sum_p softmax(constant * o)_p o_p (official
    ``--soft_blend``, default 5), which lies between the smallest and the largest part value
    and tends to the maximum as the constant grows; ``constant`` < 0: the maximum itself (the
    official flag's convention: a negative constant selects max blending)."""
    if constant < 0:
        return parts.amax(dim=dim)
    weights = torch.softmax(constant * parts, dim=dim)
    return (weights * parts).sum(dim=dim)


def to_part_frames(points: torch.Tensor, inverse_transforms: torch.Tensor) -> torch.Tensor:
    """Points in each part's rest frame.

    ``points`` (B, N, 3) posed, ``inverse_transforms`` (B, P, 4, 4) posed -> rest (the inverse
    of the bone transforms) -> (B, P, N, 3): inv(B_p) x for every part p."""
    rot, trans = inverse_transforms[..., :3, :3], inverse_transforms[..., :3, 3]
    return torch.einsum("bprc,bnc->bpnr", rot, points) + trans[:, :, None, :]


def _glorot(gen: torch.Generator, parts: int, fan_in: int, fan_out: int) -> torch.Tensor:
    bound = math.sqrt(6.0 / (fan_in + fan_out))
    return (torch.rand(parts, fan_in, fan_out, generator=gen) * 2 - 1) * bound


class PartOccupancy(nn.Module):
    """NASA's 24 part occupancy networks (module docstring), ``variant`` ``"rigid"`` or
    ``"deformable"``; ``seed`` fixes the initialisation."""

    def __init__(self, n_parts: int = 24, width: int = 40, variant: str = "deformable", seed: int = 0):
        super().__init__()
        if variant not in ("rigid", "deformable"):
            raise ValueError(f"variant must be 'rigid' or 'deformable', got {variant!r}")
        self.n_parts, self.width, self.variant = n_parts, width, variant
        gen = torch.Generator().manual_seed(seed)
        in_features = 3 + (ROOT_FEATURES if variant == "deformable" else 0)
        sizes = [(in_features, width), (width, width), (width, width), (width, width), (width, 1)]
        self.weights = nn.ParameterList([nn.Parameter(_glorot(gen, n_parts, a, b)) for a, b in sizes])
        self.biases = nn.ParameterList([nn.Parameter(torch.zeros(n_parts, 1, b)) for _, b in sizes])
        if variant == "deformable":
            # dense(72 -> 96, use_bias=False): the root in every part's frame -> 4 values per part
            self.root_projection = nn.Parameter(_glorot(gen, 1, 3 * n_parts, ROOT_FEATURES * n_parts)[0])

    def root_features(self, inverse_transforms: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
        """(B, P, 4): the projected root joint of the D variant; ``root`` (B, 3) posed."""
        in_frames = to_part_frames(root[:, None, :], inverse_transforms)[:, :, 0]  # (B, P, 3)
        flat = in_frames.reshape(len(root), -1) @ self.root_projection
        return flat.reshape(len(root), self.n_parts, ROOT_FEATURES)

    def forward(self, points: torch.Tensor, inverse_transforms: torch.Tensor,
                root: torch.Tensor | None = None) -> torch.Tensor:
        """Part occupancies (B, N, P) in [0, 1] of posed ``points`` (B, N, 3), given each
        frame's ``inverse_transforms`` (B, P, 4, 4) posed -> rest and, for the deformable
        variant, the posed root joint ``root`` (B, 3)."""
        b, n = points.shape[:2]
        if inverse_transforms.shape[1:] != (self.n_parts, 4, 4) or len(inverse_transforms) != b:
            raise ValueError(f"inverse_transforms must be ({b}, {self.n_parts}, 4, 4), "
                             f"got {tuple(inverse_transforms.shape)}")
        x = to_part_frames(points, inverse_transforms)  # (B, P, N, 3)
        if self.variant == "deformable":
            if root is None:
                raise ValueError("the deformable variant needs the posed root joint")
            feat = self.root_features(inverse_transforms, root)[:, :, None, :].expand(b, self.n_parts, n,
                                                                                         ROOT_FEATURES)
            x = torch.cat([x, feat], dim=-1)
        # parts lead: (P, B*N, F), so every layer is one batched matrix product over the parts
        x = x.permute(1, 0, 2, 3).reshape(self.n_parts, b * n, -1)
        # in-place bias, residual and activation: the activations are large and memory-bound
        # (measured 1.6x faster than out-of-place ops); autograd allows it, as baddbmm's backward
        # does not read its output and leaky ReLU's (positive slope) reads only its result
        w, bias = self.weights, self.biases
        x = nn.functional.leaky_relu_(torch.baddbmm(bias[0], x, w[0]), LEAKY_SLOPE)
        for i in range(1, len(w) - 1):
            y = torch.baddbmm(x, x, w[i])  # x + x W: the residual
            y += bias[i]
            x = nn.functional.leaky_relu_(y, LEAKY_SLOPE)
        x = torch.baddbmm(bias[-1], x, w[-1])
        return torch.sigmoid(x[..., 0]).reshape(self.n_parts, b, n).permute(1, 2, 0)
