"""MetaAvatar's hypernetwork: pose code -> residual weights of a SIREN.

One head per layer of the target SIREN, each ``code -> [Linear, LayerNorm, ReLU] x 2 -> Linear``
emitting that layer's weights and bias; the last Linear of every head is zero-initialised and
its output is added to the given base weights (the meta-learned static SDF, frozen), so at
initialisation the hypernetwork reproduces the base network exactly.
"""
from __future__ import annotations

import torch
from torch import nn

from avatarbench.methods.nn.mlp import MLP
from avatarbench.methods.nn.siren import LayerWeights

__all__ = ["HyperNetwork"]


class HyperNetwork(nn.Module):
    """``forward(code (B, code_dim)) -> [(W (B, out, in), b (B, out)), ...]`` = base + residual.

    ``base``: the target network's weights (copied and frozen as buffers); the shapes of the
    output follow it.
    """

    def __init__(self, base: LayerWeights, code_dim: int, hidden: int = 256, n_hidden: int = 2):
        super().__init__()
        self.shapes = [tuple(w.shape) for w, _ in base]
        for i, (w, b) in enumerate(base):
            self.register_buffer(f"base_w{i}", w.detach().clone())
            self.register_buffer(f"base_b{i}", b.detach().clone())
        self.heads = nn.ModuleList(
            MLP(code_dim, hidden, n_hidden, o * i + o, layer_norm=True, zero_last=True) for o, i in self.shapes)

    def base(self) -> LayerWeights:
        return [(getattr(self, f"base_w{i}"), getattr(self, f"base_b{i}")) for i in range(len(self.shapes))]

    def forward(self, code: torch.Tensor) -> LayerWeights:
        out = []
        for (o, i), head, (w0, b0) in zip(self.shapes, self.heads, self.base()):
            flat = head(code)
            out.append((w0 + flat[:, : o * i].reshape(-1, o, i), b0 + flat[:, o * i:]))
        return out
