"""A stacked-hourglass image encoder with group norm, and pixel-aligned feature sampling.

LVD's image variant (after PIFu) encodes the image with a stacked hourglass network (Newell et
al., ECCV 2016) trained from scratch, with batch norm replaced by group norm: a stride-2 stem,
then ``n_stacks`` hourglasses, each emitting a feature map at half the input resolution; a
query point is described by the bilinear samples of every stack's map at the point's
projection (LVD: 4 stacks of 256 channels, F = 1024). The point's own coordinates, its depth
included, are appended by the displacement field.

`PIFuHourglass` is the official code's filter instead (PIFu's ``HGFilter``, which LVD's
image network builds as ``HGFilter(4, 2, 4, 256, 'group', 'no_down', False)``): three-conv
blocks whose outputs are concatenated, average pooling down and bicubic upsampling in each
hourglass, and a linear 1x1 convolution giving every stack's output map.

Image coordinates follow ``grid_sample(align_corners=False)``: pixel u of a W-pixel row has its
centre at (2u + 1) / W - 1, the same at every resolution of the pyramid.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["StackedHourglass", "PIFuHourglass", "group_norm", "sample_pixels", "project_points"]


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
    """One hourglass of ``depth`` levels: a block at this scale plus a pooled branch (block, the
    next level or a block, block) upsampled back. ``averaging``: PIFu's (average pooling,
    bicubic upsampling with aligned corners); else max pooling and nearest upsampling."""

    def __init__(self, depth: int, channels: int, block: type[nn.Module], averaging: bool = False):
        super().__init__()
        self.averaging = averaging
        self.skip = block(channels, channels)
        self.down = block(channels, channels)
        self.inner = _Hourglass(depth - 1, channels, block, averaging) if depth > 1 else block(channels, channels)
        self.up = block(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = nn.functional
        pooled = f.avg_pool2d(x, 2, stride=2) if self.averaging else f.max_pool2d(x, 2)
        low = self.up(self.inner(self.down(pooled)))
        if self.averaging:
            return self.skip(x) + f.interpolate(low, scale_factor=2, mode="bicubic", align_corners=True)
        return self.skip(x) + f.interpolate(low, size=x.shape[-2:], mode="nearest")


def _check_size(images: torch.Tensor, depth: int) -> torch.Tensor:
    """``images``, or a clear error where a stride-2 stem and ``depth`` poolings do not divide them."""
    need = 2 ** (depth + 1)
    if images.shape[-1] % need or images.shape[-2] % need:
        raise ValueError(f"image size {tuple(images.shape[-2:])} must be divisible by {need} "
                         f"(stride-2 stem and {depth} hourglass levels)")
    return images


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
        self.stacks = nn.ModuleList(_Hourglass(depth, channels, _Residual) for _ in range(n_stacks))
        self.heads = nn.ModuleList(nn.Sequential(_Residual(channels, channels), nn.Conv2d(channels, channels, 1),
                                                 group_norm(channels), nn.ReLU(inplace=True))
                                   for _ in range(n_stacks))
        self.merges = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(n_stacks - 1))
        self.feature_size = channels * n_stacks

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(_check_size(images, self.depth))
        maps = []
        for i, (hourglass, head) in enumerate(zip(self.stacks, self.heads)):
            feature = head(hourglass(x))
            maps.append(feature)
            if i < len(self.merges):
                x = x + self.merges[i](feature)  # the next stack refines this one's features
        return maps


def _pifu_norm(channels: int) -> nn.GroupNorm:
    """PIFu's group norm: 32 groups; narrower test-sized networks fall back to `group_norm`."""
    return nn.GroupNorm(32, channels) if channels % 32 == 0 else group_norm(channels)


class _ThreeConvBlock(nn.Module):
    """PIFu's ``ConvBlock``: three pre-activated (norm, ReLU) bias-free 3x3 convolutions of
    c_out / 2, c_out / 4 and c_out / 4 channels, their outputs concatenated (c_out), plus the
    input, through a pre-activated bias-free 1x1 convolution where the widths differ."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        if c_out % 4:
            raise ValueError(f"a three-conv block needs c_out divisible by 4, got {c_out}")
        widths = (c_in, c_out // 2, c_out // 4, c_out // 4)
        self.stages = nn.ModuleList(
            nn.Sequential(_pifu_norm(a), nn.ReLU(inplace=False), nn.Conv2d(a, b, 3, padding=1, bias=False))
            for a, b in zip(widths[:-1], widths[1:]))
        self.skip = nn.Identity() if c_in == c_out else nn.Sequential(
            _pifu_norm(c_in), nn.ReLU(inplace=False), nn.Conv2d(c_in, c_out, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs, h = [], x
        for stage in self.stages:
            h = stage(h)
            outs.append(h)
        return torch.cat(outs, dim=1) + self.skip(x)


class PIFuHourglass(nn.Module):
    """The official LVD image filter (PIFu's ``HGFilter`` with group norm, no extra
    downsampling, linear outputs). ``forward(images (B, C_in, H, W))`` -> the ``n_stacks``
    output maps (B, channels, H/2, W/2).

    A stride-2 7x7 stem of channels / 4, then blocks to channels / 2, channels / 2 and
    channels (64, 128, 128, 256 at the official 256); per stack an hourglass, a block, a 1x1
    convolution with norm and ReLU, and a linear 1x1 convolution whose output is the stack's
    map; between stacks the next input is the previous one plus 1x1 maps of both. Conv
    weights start from N(0, 0.02) and biases from 0 (the official ``init_weights``)."""

    def __init__(self, in_channels: int = 4, channels: int = 256, n_stacks: int = 4, depth: int = 2):
        super().__init__()
        if n_stacks < 1 or depth < 1:
            raise ValueError(f"need n_stacks >= 1 and depth >= 1, got {n_stacks}, {depth}")
        if channels % 16:
            raise ValueError(f"the official filter needs channels divisible by 16, got {channels}")
        self.depth = depth
        quarter, half = channels // 4, channels // 2
        self.stem = nn.Sequential(nn.Conv2d(in_channels, quarter, 7, stride=2, padding=3), _pifu_norm(quarter),
                                  nn.ReLU(inplace=False), _ThreeConvBlock(quarter, half),
                                  _ThreeConvBlock(half, half), _ThreeConvBlock(half, channels))
        self.stacks = nn.ModuleList(_Hourglass(depth, channels, _ThreeConvBlock, averaging=True)
                                    for _ in range(n_stacks))
        self.heads = nn.ModuleList(nn.Sequential(_ThreeConvBlock(channels, channels), nn.Conv2d(channels, channels, 1),
                                                 _pifu_norm(channels), nn.ReLU(inplace=False))
                                   for _ in range(n_stacks))
        self.outputs = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(n_stacks))
        self.merge_heads = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(n_stacks - 1))
        self.merge_outputs = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(n_stacks - 1))
        self.feature_size = channels * n_stacks
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, 0.0, 0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(_check_size(images, self.depth))
        maps = []
        for i, (hourglass, head, output) in enumerate(zip(self.stacks, self.heads, self.outputs)):
            h = head(hourglass(x))
            out = output(h)
            maps.append(out)
            if i < len(self.merge_heads):
                x = x + self.merge_heads[i](h) + self.merge_outputs[i](out)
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
