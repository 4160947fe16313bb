"""Learned vertex descent (LVD, Corona et al. ECCV 2022): the per-vertex displacement field,
its training targets, and the iteration v <- v + delta(v).

The field g(x, f(x)) maps a query point x and its local features to the displacement from x to
every body vertex, (N, 3) at once. Training targets are the true displacements clipped
component-wise at lambda (LVD: 18% of the scan's vertical size), which keeps early training
stable and makes far points step at most lambda per component. At inference each vertex i
reads only row i of the field at its own position (the "diagonal" of the N x N x 3 output).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import nn

__all__ = ["DisplacementField", "displacement_targets", "DescentTrace", "vertex_descent"]


def displacement_targets(points: torch.Tensor, vertices: torch.Tensor, clip: float) -> torch.Tensor:
    """(B, M, N, 3) ground-truth displacements vertices[b, j] - points[b, i], each component
    clipped to [-clip, clip]. ``points`` (B, M, 3), ``vertices`` (B, N, 3), same units."""
    if clip <= 0:
        raise ValueError(f"clip must be positive, got {clip}")
    return (vertices[:, None, :, :] - points[:, :, None, :]).clamp(-clip, clip)


class DisplacementField(nn.Module):
    """LVD's MLP with weight normalisation: [features, xyz] -> (N, 3) displacements.

    ``hidden``: the widths of the hidden layers (ReLU). The paper's text: 3 layers, (width,
    width); the official code (networks/LVD_voxels.py:33-38): 6, (2048, 4096, 4096, 4096,
    4096), `official_widths`. ``point_scale``: the point's coordinates enter the MLP multiplied
    by it (the official image network reads its points / 50). ``forward`` gives every vertex's displacement at every point
    (training); `diagonal` gives vertex i's displacement at point i only, without forming the
    N x N x 3 product."""

    def __init__(self, in_features: int, n_vertices: int, width: int = 512, hidden: tuple[int, ...] | None = None,
                 point_scale: float = 1.0):
        super().__init__()
        wn = nn.utils.parametrizations.weight_norm
        hidden = tuple(hidden) if hidden is not None else (width, width)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden widths must be positive, got {hidden}")
        if not point_scale > 0:
            raise ValueError(f"point_scale must be positive, got {point_scale}")
        self.n_vertices, self.point_scale = n_vertices, float(point_scale)
        layers, prev = [], in_features + 3
        for w in hidden:
            layers += [wn(nn.Linear(prev, w)), nn.ReLU(inplace=True)]
            prev = w
        self.hidden = nn.Sequential(*layers)
        self.out = wn(nn.Linear(prev, 3 * n_vertices))

    @staticmethod
    def official_widths(width: int) -> tuple[int, ...]:
        """The official head's hidden widths for its ``hidden_dim`` (2048): one layer of
        ``width``, four of twice that."""
        return (width,) + (2 * width,) * 4

    def forward(self, features: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """(B, M, N, 3) for features (B, M, F) at points (B, M, 3)."""
        h = self.hidden(torch.cat([features, points * self.point_scale], dim=-1))
        return self.out(h).unflatten(-1, (self.n_vertices, 3))

    def diagonal(self, features: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3): vertex i's displacement at points[:, i] (M = N)."""
        if points.shape[1] != self.n_vertices:
            raise ValueError(f"diagonal needs one point per vertex ({self.n_vertices}), got {points.shape[1]}")
        h = self.hidden(torch.cat([features, points * self.point_scale], dim=-1))  # (B, N, W)
        w = self.out.weight.view(self.n_vertices, 3, -1)  # rows 3i..3i+2 are vertex i's
        return torch.einsum("bnw,ncw->bnc", h, w) + self.out.bias.view(self.n_vertices, 3)


@dataclass
class DescentTrace:
    """Vertices after each iteration (iteration 0: the initialisation), seconds since the start
    at each, the mean update norm of each iteration, whether it converged, and the iteration
    cap it ran under (0: unknown)."""

    vertices: list[np.ndarray] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    mean_update: list[float] = field(default_factory=list)
    converged: bool = False
    max_iterations: int = 0

    @property
    def iterations(self) -> int:
        return len(self.mean_update)


def vertex_descent(step: Callable[[torch.Tensor], torch.Tensor], start: torch.Tensor, *, tolerance: float,
                   max_iterations: int, started: float | None = None) -> tuple[torch.Tensor, DescentTrace]:
    """Iterate v <- v + step(v) from ``start`` (B, N, 3) until the mean update norm falls below
    ``tolerance`` (same units) or ``max_iterations``. ``started``: a ``time.perf_counter()``
    value to count from (e.g. before the encoder ran, as LVD's convergence plot does)."""
    t0 = time.perf_counter() if started is None else started
    trace = DescentTrace(max_iterations=max_iterations)
    v = start
    trace.vertices.append(v[0].detach().cpu().numpy().astype(np.float64))
    trace.seconds.append(time.perf_counter() - t0)
    with torch.no_grad():
        for _ in range(max_iterations):
            delta = step(v)
            v = v + delta
            update = float(delta.norm(dim=-1).mean())
            trace.vertices.append(v[0].detach().cpu().numpy().astype(np.float64))
            trace.seconds.append(time.perf_counter() - t0)
            trace.mean_update.append(update)
            if update < tolerance:
                trace.converged = True
                break
    return v, trace
