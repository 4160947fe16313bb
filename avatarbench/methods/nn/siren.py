"""SIREN: sine-activated MLPs with SIREN's initialisation, and a functional forward pass that
takes the weights as tensors (per sample, for the hypernetwork).

Sitzmann et al. 2020: every hidden layer computes sin(omega (W x + b)) with omega = 30; the first
layer's weights are U(-1/n, 1/n) and every later layer's U(-sqrt(6/n)/omega, sqrt(6/n)/omega),
n the layer's fan-in; the last layer is linear.
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["Siren", "siren_forward", "LayerWeights"]

LayerWeights = list[tuple[torch.Tensor, torch.Tensor]]  # [(W (out, in), b (out,)), ...], batched: (B, ...)


class Siren(nn.Module):
    """``in_features -> hidden x (n_hidden + 1 sine layers) -> out_features`` (linear last).

    MetaAvatar's static SDF is ``Siren(3, 256, 5, 1)``: seven linear layers.
    """

    def __init__(self, in_features: int = 3, hidden: int = 256, n_hidden: int = 5, out_features: int = 1,
                 omega: float = 30.0):
        super().__init__()
        self.omega = omega
        widths = [in_features] + [hidden] * (n_hidden + 1) + [out_features]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        with torch.no_grad():
            for i, layer in enumerate(self.layers):
                n = layer.in_features
                bound = 1.0 / n if i == 0 else math.sqrt(6.0 / n) / omega
                layer.weight.uniform_(-bound, bound)

    def weights(self) -> LayerWeights:
        """The layers' (W, b) as a list, in order (the form `siren_forward` takes)."""
        return [(layer.weight, layer.bias) for layer in self.layers]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return siren_forward(x, self.weights(), self.omega)


def siren_forward(x: torch.Tensor, weights: LayerWeights, omega: float = 30.0) -> torch.Tensor:
    """Evaluate a SIREN given its weights.

    ``x`` (N, in) with unbatched weights, or (B, N, in) with weights batched per sample
    (W (B, out, in), b (B, out)); returns (..., N, out). Sine on every layer but the last.
    """
    h = x
    for i, (w, b) in enumerate(weights):
        if w.dim() == 3 and w.shape[0] == 1 and h.dim() == 3:  # one sample: one large GEMM
            h = torch.nn.functional.linear(h[0], w[0], b[0])[None]
        elif w.dim() == 3:
            h = torch.baddbmm(b[:, None, :], h, w.transpose(1, 2))
        else:
            h = torch.nn.functional.linear(h, w, b)
        if i < len(weights) - 1:
            h = torch.sin(omega * h)
    return h
