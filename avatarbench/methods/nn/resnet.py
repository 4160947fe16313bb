"""A small ResNet image encoder (global feature vector), for parameter-regression baselines.

Basic residual blocks (two 3x3 convs) with group norm instead of batch norm (batches here are
a few images), a stride-2 stem, one stride-2 stage per entry of ``channels``, and global
average pooling: ResNet-18's layout when ``channels = (64, 128, 256, 512)`` and
``blocks_per_stage = 2``.
"""
from __future__ import annotations

import torch
from torch import nn

from avatarbench.methods.nn.hourglass import group_norm

__all__ = ["ResNetEncoder"]


class _BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False), group_norm(c_out),
                                  nn.ReLU(inplace=True), nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
                                  group_norm(c_out))
        self.skip = (nn.Identity() if stride == 1 and c_in == c_out else
                     nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), group_norm(c_out)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.skip(x) + self.body(x))


class ResNetEncoder(nn.Module):
    """``forward(images (B, C_in, H, W))`` -> (B, channels[-1]) globally pooled features."""

    def __init__(self, in_channels: int = 4, channels: tuple[int, ...] = (64, 128, 256, 512),
                 blocks_per_stage: int = 2):
        super().__init__()
        if not channels or blocks_per_stage < 1:
            raise ValueError("ResNetEncoder needs at least one stage of at least one block")
        self.stem = nn.Sequential(nn.Conv2d(in_channels, channels[0], 7, stride=2, padding=3, bias=False),
                                  group_norm(channels[0]), nn.ReLU(inplace=True))
        layers, prev = [], channels[0]
        for i, c in enumerate(channels):
            for k in range(blocks_per_stage):
                layers.append(_BasicBlock(prev, c, 2 if (k == 0 and i > 0) else 1))
                prev = c
        self.stages = nn.Sequential(*layers)
        self.feature_size = channels[-1]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(images)).mean(dim=(-2, -1))
