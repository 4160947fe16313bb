"""A stacked-hourglass image encoder with group norm, and pixel-aligned feature sampling.

LVD's image variant (after PIFu) encodes the image with a stacked hourglass network (Newell et
al., ECCV 2016) trained from scratch, with batch norm replaced by group norm: a stride-2 stem,
then ``n_stacks`` hourglasses, each emitting a feature map at half the input resolution; a
query point is described by the bilinear samples of every stack's map at the point's
projection (LVD: 4 stacks of 256 channels, F = 1024). The point's own coordinates, its depth
included, are appended by the displacement field.

Image coordinates follow ``grid_sample(align_corners=False)``: pixel u of a W-pixel row has its
centre at (2u + 1) / W - 1, the same at every resolution of the pyramid.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["StackedHourglass", "group_norm", "sample_pixels", "project_points"]


def group_norm(channels: int) -> nn.GroupNorm:
    """Group norm with up to 32 groups of at least 4 channels, dividing ``channels``."""
    groups = max(1, min(32, channels // 4))
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


class _Residual(nn.Module):
    """Pre-activation residual block: (GN, ReLU, 3x3 conv) twice, 1x1 skip if widths differ."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.body = nn.Sequential(group_norm(c_in), nn.ReLU(inplace=False), nn.Conv2d(c_in, c_out, 3, padding=1),
                                  group_norm(c_out), nn.ReLU(inplace=True), nn.Conv2d(c_out, c_out, 3, padding=1))
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.skip(x) + self.body(x)


class _Hourglass(nn.Module):
    """One hourglass of ``depth`` levels: a residual branch at this scale plus a max-pooled
    branch recursing one level down and upsampled back (nearest)."""

    def __init__(self, depth: int, channels: int):
        super().__init__()
        self.skip = _Residual(channels, channels)
        self.down = _Residual(channels, channels)
        self.inner = _Hourglass(depth - 1, channels) if depth > 1 else _Residual(channels, channels)
        self.up = _Residual(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        low = self.up(self.inner(self.down(nn.functional.max_pool2d(x, 2))))
        return self.skip(x) + nn.functional.interpolate(low, size=x.shape[-2:], mode="nearest")


class StackedHourglass(nn.Module):
    """``forward(images (B, C_in, H, W))`` -> a list of ``n_stacks`` feature maps (B, channels,
    H/2, W/2). H and W must be divisible by 2^(depth + 1)."""

    def __init__(self, in_channels: int = 4, channels: int = 256, n_stacks: int = 4, depth: int = 4):
        super().__init__()
        if n_stacks < 1 or depth < 1:
            raise ValueError(f"need n_stacks >= 1 and depth >= 1, got {n_stacks}, {depth}")
        self.depth = depth
        self.stem = nn.Sequential(nn.Conv2d(in_channels, channels // 2, 7, stride=2, padding=3),
                                  group_norm(channels // 2), nn.ReLU(inplace=True), _Residual(channels // 2, channels))
        self.stacks = nn.ModuleList(_Hourglass(depth, channels) for _ in range(n_stacks))
        self.heads = nn.ModuleList(nn.Sequential(_Residual(channels, channels), nn.Conv2d(channels, channels, 1),
                                                 group_norm(channels), nn.ReLU(inplace=True))
                                   for _ in range(n_stacks))
        self.merges = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(n_stacks - 1))
        self.feature_size = channels * n_stacks

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        need = 2 ** (self.depth + 1)
        if images.shape[-1] % need or images.shape[-2] % need:
            raise ValueError(f"image size {tuple(images.shape[-2:])} must be divisible by {need} "
                             f"(stride-2 stem and {self.depth} hourglass levels)")
        x = self.stem(images)
        maps = []
        for i, (hourglass, head) in enumerate(zip(self.stacks, self.heads)):
            feature = head(hourglass(x))
            maps.append(feature)
            if i < len(self.merges):
                x = x + self.merges[i](feature)  # the next stack refines this one's features
        return maps


def sample_pixels(maps: list[torch.Tensor], uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of each map (B, C_k, h, w) at image coordinates ``uv`` (B, M, 2) in
    [-1, 1] (x right, y down; align_corners=False), concatenated: (B, M, sum C_k). Points
    outside the image read zeros."""
    g = uv[:, :, None, :]
    out = [nn.functional.grid_sample(m, g.to(m.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
           for m in maps]
    return torch.cat([o[:, :, :, 0].transpose(1, 2) for o in out], dim=-1)


def project_points(points: torch.Tensor, a: float, b: float, c: float) -> torch.Tensor:
    """(B, M, 2) image coordinates of points (B, M, 3) in a view's normalised camera frame:
    ``(a x / (b + z) + c, a y / (b + z) + c)`` (`avatarbench.datasets.views.ViewImage.projection`)."""
    depth = (b + points[..., 2:3]).clamp_min(1e-3)  # points behind the camera stay finite
    return a * points[..., :2] / depth + c
