"""SCANimate's networks (Saito et al., CVPR 2021): skinning fields, the pose mask, the IGR SDF.

Facts from the official code (shunsukesaito/SCANimate; file:line in docs/methods/scanimate.md):

* `scanimate_encoding`: the NeRF-style embedder of lib/net_util.py (the input, then
  ``sin(2^k x), cos(2^k x)`` for k < d, no factor pi), ``d_size`` 4 in configs/example.yaml;
* `SkipMLP`: lib/model/MLP.py, 1x1 convolutions = linear layers per point, the input
  concatenated again before the layers in ``res_layers``, the activation after every layer but
  the last, weight normalisation on every layer but the last when asked;
* `SkinningField`: the forward (canonical) and inverse (posed, with a per-frame latent code)
  skinning networks of lib/model/LBSNet.py: width 256, softmax over the 24 parts, weights
  initialised N(0, 0.02) with zero biases (``init_net``, lib/net_util.py);
* `pose_map`: ``get_posemap('both', 24, parents, n_traverse=4, normalize=True)``;
* `PoseMaskedSDF`: the IGR SDF of lib/model/IGRSDFNet.py (softplus beta 100, weight norm,
  geometric init), its pose input masked per point by the skinning weights through the pose map;
* `distorted_triangles` / `boundary_triangles`: ``compute_valid_tri`` of lib/data/CapeDataset.py.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import nn

from avatarbench.datasets.skeleton import SMPL_PARENTS

__all__ = ["scanimate_encoding", "SkipMLP", "SkinningField", "pose_map", "pose_features", "masked_pose",
           "PoseMaskedSDF", "blend_transforms", "apply_transforms", "convex_triangles", "distorted_triangles",
           "boundary_triangles", "normalise_to_box"]


def scanimate_encoding(x: torch.Tensor, n_frequencies: int) -> torch.Tensor:
    """``(x, sin(2^0 x), cos(2^0 x), ..., sin(2^(d-1) x), cos(2^(d-1) x))`` of (..., C) -> (...,
    C (2 d + 1)): the official embedder (no factor pi, frequencies 2^0 .. 2^(d-1), sine and
    cosine per frequency). ``n_frequencies`` 0 returns ``x``."""
    parts = [x]
    for k in range(n_frequencies):
        parts += [torch.sin(x * 2.0 ** k), torch.cos(x * 2.0 ** k)]
    return torch.cat(parts, dim=-1)


class SkipMLP(nn.Module):
    """Per-point MLP ``channels[0] -> ... -> channels[-1]``; the layers whose index is in
    ``skip_layers`` read their input concatenated with the network's input. ``activation``
    follows every layer but the last; ``weight_norm`` wraps every layer but the last."""

    def __init__(self, channels: Sequence[int], skip_layers: Sequence[int] = (), activation: nn.Module | None = None,
                 weight_norm: bool = False):
        super().__init__()
        self.skip_layers = tuple(skip_layers)
        self.layers = nn.ModuleList()
        n = len(channels) - 1
        for i in range(n):
            width = channels[i] + (channels[0] if i in self.skip_layers else 0)
            layer = nn.Linear(width, channels[i + 1])
            if weight_norm and i != n - 1:
                layer = nn.utils.parametrizations.weight_norm(layer)
            self.layers.append(layer)
        self.activation = activation if activation is not None else nn.LeakyReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x
        for i, layer in enumerate(self.layers):
            y = layer(torch.cat([y, x], -1) if i in self.skip_layers else y)
            if i != len(self.layers) - 1:
                y = self.activation(y)
        return y


def normalise_to_box(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``2 (x - lo) / (hi - lo) - 1``: the official bounding-box normalisation."""
    return 2.0 * (x - lo) / (hi - lo) - 1.0


class SkinningField(nn.Module):
    """Skinning weights (B, N, 24) of points normalised to their box (B, N, 3): the encoded
    point (and a latent code (B, G) when ``latent_size`` > 0), an MLP ``in -> width x 3 -> 24``
    with a skip into the third layer, leaky ReLU, softmax over the parts. With ``prior``
    weights the output corrects them (`avatarbench.methods.nn.skinning.with_body_prior`;
    ``zero_last`` zeroes the last layer so that the field starts as the prior)."""

    def __init__(self, width: int = 256, n_frequencies: int = 4, latent_size: int = 0, n_parts: int = 24,
                 zero_last: bool = False):
        super().__init__()
        self.n_frequencies, self.latent_size = n_frequencies, latent_size
        d_in = 3 * (2 * n_frequencies + 1) + latent_size
        self.mlp = SkipMLP([d_in, width, width, width, n_parts], skip_layers=(2,), activation=nn.LeakyReLU())
        for layer in self.mlp.layers:  # init_net: N(0, 0.02) weights, zero biases
            nn.init.normal_(layer.weight, 0.0, 0.02)
            nn.init.zeros_(layer.bias)
        if zero_last:
            nn.init.zeros_(self.mlp.layers[-1].weight)

    def forward(self, x_normalised: torch.Tensor, latent: torch.Tensor | None = None,
                prior: torch.Tensor | None = None) -> torch.Tensor:
        from avatarbench.methods.nn.skinning import with_body_prior

        h = scanimate_encoding(x_normalised, self.n_frequencies)
        if self.latent_size:
            if latent is None:
                raise ValueError("this skinning field reads a latent code; none was given")
            h = torch.cat([h, latent[:, None, :].expand(-1, h.shape[1], -1)], -1)
        return with_body_prior(self.mlp(h), prior)


def pose_map(parents: Sequence[int] = SMPL_PARENTS, n_traverse: int = 4, normalize: bool = True) -> torch.Tensor:
    """The official ``get_posemap('both', ...)`` (lib/net_util.py): (J, J - 1), column ``i`` for
    the pose of joint ``i + 1`` (the root's is not an input). It is 1 in the row of joint
    ``i + 1`` itself and of each of its first ``n_traverse`` ancestors (the root included when
    reached), columns normalised to sum 1. A point with weights ``w`` (J,) sees joint ``k``'s
    pose scaled by ``(w @ map)[k - 1]``: the share of its weight on ``k`` and ``k``'s ancestors;
    a point bound to one bone ``j`` thus sees the poses of ``j`` and of its descendants up to
    ``n_traverse`` generations below."""
    n = len(parents)
    out = torch.zeros(n, n - 1)
    for i in range(n - 1):
        out[i + 1, i] += 1.0
        parent = parents[i + 1]
        for _ in range(n_traverse):
            out[parent, i] += 1.0
            if parent == 0:
                break
            parent = parents[parent]
    if normalize:
        out /= out.sum(0, keepdim=True) + 1e-16
    return out


def pose_features(pose: torch.Tensor) -> torch.Tensor:
    """The official pose input (``batch_rod2quat``): per non-root joint of an axis-angle pose
    (B, 24, 3) the quaternion less identity ``(sin(t/2) a, cos(t/2) - 1)`` -> (B, 23, 4)."""
    aa = pose[:, 1:]
    angle = torch.norm(aa + 1e-16, dim=-1, keepdim=True)
    axis = aa / angle
    return torch.cat([axis * torch.sin(angle / 2), torch.cos(angle / 2) - 1.0], -1)


def masked_pose(features: torch.Tensor, weights: torch.Tensor, posemap: torch.Tensor) -> torch.Tensor:
    """Per-point pose input (B, N, 23 * 4): ``features`` (B, 23, 4) scaled per point by
    ``weights`` (B, N, 24) @ ``posemap`` (24, 23)."""
    mask = weights @ posemap  # (B, N, 23)
    return (features[:, None] * mask[..., None]).flatten(-2)


class PoseMaskedSDF(nn.Module):
    """The canonical IGR SDF (positive outside): the encoded normalised point (clamped to the
    box), a latent code and the masked pose through ``in -> w, w, w, w', w, w -> 1`` with the
    input again before the fifth layer (w' = 343 at width 512, scaled with the width), softplus
    beta 100, weight normalisation but on the last layer, IGR's geometric initialisation as the
    official code applies it (`_geometric_init`)."""

    def __init__(self, width: int = 512, n_frequencies: int = 4, latent_size: int = 64, n_pose: int = 23 * 4,
                 bottleneck: int | None = None):
        super().__init__()
        self.n_frequencies, self.latent_size = n_frequencies, latent_size
        d_in = 3 * (2 * n_frequencies + 1) + latent_size + n_pose
        mid = bottleneck if bottleneck is not None else max(1, round(width * 343 / 512))
        channels = [d_in, width, width, width, mid, width, width, 1]
        self.mlp = SkipMLP(channels, skip_layers=(4,), activation=nn.Softplus(beta=100, threshold=20), weight_norm=True)
        self._geometric_init()
        self.latent = nn.Parameter(torch.zeros(latent_size))  # lat_vecs_igr: one code, zero-initialised

    def _geometric_init(self) -> None:
        """IGR's geometric initialisation as it acts in the official code: ``init_mlp_geometric``
        (lib/net_util.py:357-369) sets the last layer's weights to sqrt(pi / fan_in) and its bias
        to -1, and every other bias to 0; it also writes N(0, sqrt(2 / fan_out)) into the other
        layers' ``weight``, but under weight normalisation that tensor is recomputed from the
        direction and magnitude before each forward pass, so those layers keep PyTorch's default
        weights. Mirrored here: default weights, zero biases, the geometric last layer."""
        with torch.no_grad():
            for layer in self.mlp.layers:
                fan_out, fan_in = layer.weight.shape
                if fan_out == 1:
                    layer.weight.fill_(math.sqrt(math.pi / fan_in))
                    layer.bias.fill_(-1.0)
                else:
                    layer.bias.zero_()

    def forward(self, x_normalised: torch.Tensor, pose_input: torch.Tensor) -> torch.Tensor:
        """SDF (B, N) at normalised points (B, N, 3) with their masked pose (B, N, 92)."""
        h = scanimate_encoding(x_normalised.clamp(-1.0, 1.0), self.n_frequencies)
        parts = [h]
        if self.latent_size:
            parts.append(self.latent.expand(*h.shape[:-1], -1))
        return self.mlp(torch.cat(parts + [pose_input], -1))[..., 0]


def blend_transforms(weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Per-point blended transforms (B, N, 4, 4) of weights (B, N, J) and bones (B, J, 4, 4)."""
    out = torch.einsum("bnj,bjrc->bnrc", weights, transforms).clone()
    out[..., 3, :] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=out.dtype, device=out.device)
    return out


def apply_transforms(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``t`` (B, N, 4, 4) applied to points (B, N, 3)."""
    return (t[..., :3, :3] @ x[..., None])[..., 0] + t[..., :3, 3]


def convex_triangles(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, *, threshold: float = 0.2,
                     norm_factor: float = 10.0) -> np.ndarray:
    """(F,) True for triangles whose three corners are "convex" by the official
    ``computeMeanCurvature`` (lib/geo_util.py:60-116) and ``compute_convex``
    (lib/data/CapeDataset.py:317-334): per edge of each face ``(dv . dn) / |dv|^2`` (positions and
    vertex normals), averaged over a vertex's edge incidences, ``H = mean / (2 norm_factor) +
    0.5``; a vertex is convex when ``-H < threshold``."""
    c_sum = np.zeros(len(vertices))
    count = np.zeros(len(vertices))
    for a, b in ((1, 2), (2, 0), (0, 1)):
        dv = vertices[faces[:, a]] - vertices[faces[:, b]]
        dn = normals[faces[:, a]] - normals[faces[:, b]]
        c = (dv * dn).sum(1) / ((dv * dv).sum(1) + 1e-8)
        for end in (a, b):
            np.add.at(c_sum, faces[:, end], c)
            np.add.at(count, faces[:, end], 1.0)
    h = c_sum / np.maximum(count, 1.0) / (2.0 * norm_factor) + 0.5
    convex = -h < threshold
    return convex[faces].all(1)


def distorted_triangles(posed: np.ndarray, canonical: np.ndarray, faces: np.ndarray, *, max_stretch: float = 2.0,
                        min_stretch: float = 0.1, convex: np.ndarray | None = None,
                        concave_stretch: float = 3.0) -> np.ndarray:
    """(F,) True for triangles whose canonicalisation stretches an edge by more than
    ``max_stretch`` or shrinks one below ``min_stretch`` (edge length canonical / posed), the
    official test of ``compute_valid_tri`` (lib/data/CapeDataset.py:410-424). With ``convex``
    (F,) flags (`convex_triangles`), as there, ``max_stretch`` applies to the convex triangles
    and ``concave_stretch`` to the others."""
    def edges(v):
        t = v[faces]
        return np.stack([np.linalg.norm(t[:, a] - t[:, b], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))], 1)

    ratio = edges(canonical) / np.maximum(edges(posed), 1e-12)
    longest = ratio.max(1)
    stretched = longest > max_stretch
    if convex is not None:
        stretched = (stretched & convex) | (longest > concave_stretch)
    return stretched | (ratio.min(1) < min_stretch)


def boundary_triangles(faces: np.ndarray) -> np.ndarray:
    """(F,) True for triangles with a corner on the boundary of the surface ``faces`` (a vertex
    of an edge not shared by exactly two of them): the official ``detectBoundary`` step that
    also drops the ring around every removed triangle."""
    if len(faces) == 0:
        return np.zeros(0, dtype=bool)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    on_boundary = np.zeros(int(faces.max()) + 1, dtype=bool)
    on_boundary[uniq[counts != 2].ravel()] = True
    return on_boundary[faces].any(1)
