"""An IF-Net-style 3D convolutional encoder and multi-scale trilinear feature sampling.

IF-Net (Chibane et al., CVPR 2020) encodes a voxel grid with a stack of 3D conv blocks, each
halving the resolution, and describes a query point by the trilinearly sampled features of
every scale, the input grid included, read at the point and at 6 neighbours displaced by
``displacement`` along the axes. LVD uses it as the volumetric feature extractor f^3D (`IFNetEncoder`, the paper's text).
`LVDVoxelEncoder` is the encoder of LVD's official code instead (networks/LVD_voxels.py): 7
weight-normalised blocks of two convs, the first with stride 2, features read at the point only.

Coordinates are normalised to [-1, 1]^3 and ordered (x, y, z); grids are indexed [z, y, x]
with voxel centres at ``linspace(-1, 1, R)`` (``align_corners=True``), as
`avatarbench.datasets.scan.distance_grid` writes them.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["IFNetEncoder", "LVDVoxelEncoder", "VoxelFeatureEncoder", "sample_grid", "neighbour_offsets"]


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


class VoxelFeatureEncoder(nn.Module):
    """A stack of 3D conv ``blocks`` over a grid whose voxel centres span ``[-extent, extent]``
    per axis; a point is described by every volume's trilinear samples (the input's included)
    at the point and its axis neighbours: ``feature_size = (in_channels + sum(channels)) *
    n_offsets``. Subclasses build ``blocks``."""

    blocks: nn.ModuleList

    def __init__(self, channels: tuple[int, ...], in_channels: int, displacement: float, extent: float):
        super().__init__()
        if not channels:
            raise ValueError(f"{type(self).__name__} needs at least one block")
        if not extent > 0:
            raise ValueError(f"extent must be positive, got {extent}")
        self.extent = float(extent)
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
        query = query / self.extent
        out = [sample_grid(v, query).reshape(b, m, -1) for v in volumes]
        return torch.cat(out, dim=-1)


class IFNetEncoder(VoxelFeatureEncoder):
    """3D conv encoder: a conv at full resolution to ``channels[0]``, then per further entry a
    max-pool halving the resolution and two 3x3x3 convs (ReLU): IF-Net's blocks without their
    batch norm (batches of a few scans make its statistics noisy). `features` concatenates the
    input grid's and every block's samples at the point and its neighbours:
    ``feature_size = (in_channels + sum(channels)) * n_offsets``."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 128, 128), in_channels: int = 1,
                 displacement: float = 0.0722, extent: float = 1.0):
        super().__init__(channels, in_channels, displacement, extent=extent)
        self.blocks = nn.ModuleList()
        prev = in_channels
        for i, c in enumerate(channels):
            layers = [] if i == 0 else [nn.MaxPool3d(2)]
            layers += [nn.Conv3d(prev, c, 3, padding=1), nn.ReLU(inplace=True)]
            if i > 0:
                layers += [nn.Conv3d(c, c, 3, padding=1), nn.ReLU(inplace=True)]
            self.blocks.append(nn.Sequential(*layers))
            prev = c


class LVDVoxelEncoder(VoxelFeatureEncoder):
    """The encoder of LVD's official code (networks/LVD_voxels.py:17-30, 41-88): per entry of
    ``channels`` a block of two weight-normalised 3x3x3 convs with ReLU, the first block's
    first conv with stride 2 and a max-pool before every later block; features at the point
    only (no neighbours). The official channels are (32, 64, 96, 128, 128, 128, 128) over the
    7-channel squared-distance grid of 128^3 covering +-0.8 (`datasets.scan.
    squared_distance_channels`). The official code samples with ``align_corners=False`` on a
    grid written at voxel corners; here centres span ``[-extent, extent]`` with
    ``align_corners=True``, the same geometry without the half-voxel shift."""

    def __init__(self, channels: tuple[int, ...] = (32, 64, 96, 128, 128, 128, 128), in_channels: int = 7,
                 extent: float = 0.8):
        super().__init__(channels, in_channels, displacement=0.0, extent=extent)
        wn = nn.utils.parametrizations.weight_norm
        self.blocks = nn.ModuleList()
        prev = in_channels
        for i, c in enumerate(channels):
            layers = [nn.MaxPool3d(2)] if i > 0 else []
            layers += [wn(nn.Conv3d(prev, c, 3, stride=2 if i == 0 else 1, padding=1)), nn.ReLU(inplace=True),
                       wn(nn.Conv3d(c, c, 3, padding=1)), nn.ReLU(inplace=True)]
            self.blocks.append(nn.Sequential(*layers))
            prev = c
