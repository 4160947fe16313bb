"""Inverse and forward skinning networks (MetaAvatar supplementary Sec. 1; LEAP, SCANimate).

The inverse network maps a posed point, conditioned on the posed point cloud it belongs to,
to weights over the 24 parts; the point is canonicalised by inverse LBS with the frame's bone
transforms, x_hat = (sum_b w_b B_b)^-1 x. The forward network maps a canonical point,
conditioned on the canonicalised cloud, to weights that pose it back. Both are trained on
posed clothed points of the training subjects with

    L = L_r + L_s + 10 L_skin

L_r: mean l2 distance between x and its re-projection (forward LBS of x_hat with the forward
weights); L_s: mean l1 distance between forward and inverse weights; L_skin: mean l1 distance of
both to the weights of the nearest point on the posed minimally-clothed body (barycentric).

Each network here is a PointNet global feature of the conditioning cloud (centred on its
bounding box, so translation-invariant) concatenated with a positional encoding of the query
point, decoded by an MLP and a softmax. (The official networks use a convolutional point
encoder with tri-plane features; this lighter encoder keeps CPU training feasible.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from avatarbench.datasets.lbs import skin
from avatarbench.methods.nn.encoding import encoded_size, positional_encoding
from avatarbench.methods.nn.mlp import MLP

__all__ = ["SkinningNet", "SkinningModel", "SkinningSample", "unskin", "nearest_body_weights",
           "train_skinning", "SKINNING_LOSS_WEIGHTS"]

SKINNING_LOSS_WEIGHTS = {"r": 1.0, "s": 1.0, "skin": 10.0}


def unskin(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Inverse LBS: canonical points x_hat with (sum_b w_b B_b) x_hat = x.

    ``points`` (B, N, 3), ``weights`` (B, N, J), ``transforms`` (B, J, 4, 4) -> (B, N, 3)."""
    blended = torch.einsum("bnj,bjrc->bnrc", weights, transforms)
    return torch.linalg.solve(blended[..., :3, :3], (points - blended[..., :3, 3])[..., None])[..., 0]


class SkinningNet(nn.Module):
    """(points (B, N, 3), cloud (B, M, 3)) -> skinning weights (B, N, n_parts), rows summing to 1."""

    def __init__(self, n_parts: int = 24, width: int = 128, n_hidden: int = 3, feature: int = 64,
                 n_frequencies: int = 4):
        super().__init__()
        self.n_frequencies = n_frequencies
        self.point_mlp = MLP(3, 64, 1, 128)
        self.feature = nn.Linear(128, feature)
        self.decoder = MLP(encoded_size(3, n_frequencies) + feature, width, n_hidden, n_parts)

    def forward(self, points: torch.Tensor, cloud: torch.Tensor) -> torch.Tensor:
        centre = 0.5 * (cloud.amin(dim=1, keepdim=True) + cloud.amax(dim=1, keepdim=True))
        g = self.feature(torch.relu(self.point_mlp(cloud - centre)).amax(dim=1))  # (B, feature)
        x = positional_encoding(points - centre, self.n_frequencies)
        logits = self.decoder(torch.cat([x, g[:, None].expand(-1, x.shape[1], -1)], dim=-1))
        return torch.softmax(logits, dim=-1)


class SkinningModel(nn.Module):
    """The inverse and forward networks together."""

    def __init__(self, **net_params):
        super().__init__()
        self.inverse = SkinningNet(**net_params)
        self.forward_net = SkinningNet(**net_params)

    def canonicalize(self, posed: torch.Tensor, transforms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed points (B, N, 3) -> canonical points (B, N, 3) and the inverse weights."""
        w = self.inverse(posed, posed)
        return unskin(posed, w, transforms), w

    def forward_weights(self, canonical: torch.Tensor, cloud: torch.Tensor | None = None) -> torch.Tensor:
        """Forward skinning weights of canonical points, conditioned on a canonical cloud
        (default: the points themselves)."""
        return self.forward_net(canonical, canonical if cloud is None else cloud)

    def repose(self, canonical: torch.Tensor, transforms: torch.Tensor, cloud: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward LBS of canonical points with the forward weights; returns points and weights."""
        w = self.forward_weights(canonical, cloud)
        return skin(canonical, w, transforms), w

    def reprojection_distance(self, posed: torch.Tensor, transforms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Canonicalise then re-pose: canonical points (B, N, 3) and each point's
        re-projection distance ||x - x_bar|| (B, N), in the input's units."""
        canonical, _ = self.canonicalize(posed, transforms)
        reposed, _ = self.repose(canonical, transforms, canonical.detach())
        return canonical, (reposed - posed).norm(dim=-1)

    def losses(self, posed: torch.Tensor, transforms: torch.Tensor, target_weights: torch.Tensor,
               weights: dict[str, float] = SKINNING_LOSS_WEIGHTS) -> dict[str, torch.Tensor]:
        """L_r, L_s, L_skin (module docstring) and their weighted ``total``."""
        canonical, w_inv = self.canonicalize(posed, transforms)
        reposed, w_fwd = self.repose(canonical, transforms, canonical.detach())
        terms = {
            "r": (reposed - posed).norm(dim=-1).mean(),
            "s": (w_fwd - w_inv).abs().sum(-1).mean(),
            "skin": ((w_inv - target_weights).abs().sum(-1) + (w_fwd - target_weights).abs().sum(-1)).mean(),
        }
        terms["total"] = sum(weights[k] * terms[k] for k in ("r", "s", "skin"))
        return terms


def nearest_body_weights(points: np.ndarray, body_vertices: np.ndarray, faces: np.ndarray,
                         weights: np.ndarray) -> np.ndarray:
    """(N, J) skinning weights of the closest point on the body surface to each point,
    interpolated barycentrically from the body's per-vertex ``weights`` (V, J)."""
    from avatarbench.geometry import Mesh
    from avatarbench.metrics.distances import SurfaceIndex

    _, face, closest = SurfaceIndex(Mesh(body_vertices, faces)).closest(points)
    tri = body_vertices[faces[face]]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, closest - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    denom = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-30, d00 * d11 - d01 * d01, 1.0)
    l1 = (d11 * d20 - d01 * d21) / denom
    l2 = (d00 * d21 - d01 * d20) / denom
    bary = np.clip(np.stack([1 - l1 - l2, l1, l2], 1), 0.0, 1.0)
    bary /= bary.sum(1, keepdims=True)
    return np.einsum("nk,nkj->nj", bary, weights[faces[face]])


@dataclass(frozen=True, eq=False)
class SkinningSample:
    """Training data of one posed frame: points (P, 3) on or near the posed clothed surface,
    their target weights (P, J), and the frame's bone transforms (J, 4, 4)."""

    points: np.ndarray
    target_weights: np.ndarray
    transforms: np.ndarray


def train_skinning(model: SkinningModel, samples: list[SkinningSample], *, steps: int, lr: float = 1e-4,
                   batch_frames: int = 12, n_points: int = 2048, seed: int = 0, device: str = "cpu",
                   progress: bool = False) -> list[float]:
    """Adam on L = L_r + L_s + 10 L_skin over random mini-batches of frames and points
    (the supplementary: lr 1e-4, 12 frames per batch). Returns the loss per step."""
    if not samples:
        raise ValueError("train_skinning: no training frames")
    rng = np.random.default_rng(seed)
    model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    history = []
    bar = _progress(steps, "skinning networks", progress)
    for _ in range(steps):
        pick = rng.choice(len(samples), size=min(batch_frames, len(samples)), replace=False)
        pts, tw, tr = [], [], []
        for i in pick:
            s = samples[i]
            idx = rng.choice(len(s.points), size=n_points, replace=len(s.points) < n_points)
            pts.append(s.points[idx]), tw.append(s.target_weights[idx]), tr.append(s.transforms)
        as_t = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32, device=device)  # noqa: E731
        loss = model.losses(as_t(pts), as_t(tr), as_t(tw))["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        bar.update(1)
    bar.close()
    model.eval()
    return history


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, leave=False)
