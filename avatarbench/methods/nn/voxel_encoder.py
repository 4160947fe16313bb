"""An IF-Net-style 3D convolutional encoder and multi-scale trilinear feature sampling.

IF-Net (Chibane et al., CVPR 2020) encodes a voxel grid with a stack of 3D conv blocks, each
halving the resolution, and describes a query point by the trilinearly sampled features of
every scale, the input grid included, read at the point and at 6 neighbours displaced by
``displacement`` along the axes. LVD uses it as the volumetric feature extractor f^3D.

Coordinates are normalised to [-1, 1]^3 and ordered (x, y, z); grids are indexed [z, y, x]
with voxel centres at ``linspace(-1, 1, R)`` (``align_corners=True``), as
`avatarbench.datasets.scan.distance_grid` writes them.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["IFNetEncoder", "sample_grid", "neighbour_offsets"]


def neighbour_offsets(displacement: float) -> torch.Tensor:
    """(7, 3) the point itself and its 6 axis neighbours at ``displacement`` (0: point only)."""
    if displacement <= 0:
        return torch.zeros(1, 3)
    eye = torch.eye(3) * displacement
    return torch.cat([torch.zeros(1, 3), eye, -eye])


def sample_grid(grid: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear samples of ``grid`` (B, C, D, H, W) at ``points`` (B, M, 3) normalised (x, y, z)
    -> (B, M, C). Points outside the cube read the border value."""
    g = points[:, :, None, None, :].to(grid.dtype)  # (B, M, 1, 1, 3)
    out = nn.functional.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, :, 0, 0].transpose(1, 2)


class IFNetEncoder(nn.Module):
    """3D conv encoder: a conv at full resolution to ``channels[0]``, then per further entry a
    max-pool halving the resolution and two 3x3x3 convs (ReLU): IF-Net's blocks without their
    batch norm (batches of a few scans make its statistics noisy). `features` concatenates the
    input grid's and every block's samples at the point and its neighbours:
    ``feature_size = (in_channels + sum(channels)) * n_offsets``."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 128, 128), in_channels: int = 1,
                 displacement: float = 0.0722):
        super().__init__()
        if not channels:
            raise ValueError("IFNetEncoder needs at least one block")
        self.blocks = nn.ModuleList()
        prev = in_channels
        for i, c in enumerate(channels):
            layers = [] if i == 0 else [nn.MaxPool3d(2)]
            layers += [nn.Conv3d(prev, c, 3, padding=1), nn.ReLU(inplace=True)]
            if i > 0:
                layers += [nn.Conv3d(c, c, 3, padding=1), nn.ReLU(inplace=True)]
            self.blocks.append(nn.Sequential(*layers))
            prev = c
        self.register_buffer("offsets", neighbour_offsets(displacement), persistent=False)
        self.feature_size = (in_channels + sum(channels)) * len(self.offsets)

    def forward(self, grid: torch.Tensor) -> list[torch.Tensor]:
        """Feature volumes of a grid (B, C_in, R, R, R): the input, then one per block."""
        volumes = [grid]
        x = grid
        for block in self.blocks:
            x = block(x)
            volumes.append(x)
        return volumes

    def features(self, volumes: list[torch.Tensor], points: torch.Tensor) -> torch.Tensor:
        """(B, M, feature_size) features of points (B, M, 3) from `forward`'s volumes."""
        b, m, _ = points.shape
        query = (points[:, :, None, :] + self.offsets.to(points)).reshape(b, m * len(self.offsets), 3)
        out = [sample_grid(v, query).reshape(b, m, -1) for v in volumes]
        return torch.cat(out, dim=-1)
