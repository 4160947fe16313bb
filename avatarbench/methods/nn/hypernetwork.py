"""MetaAvatar's hypernetwork: pose code -> residual weights of a SIREN.

One head per layer of the target SIREN, each ``code -> [Linear, LayerNorm, ReLU] x 2 -> Linear``
emitting that layer's weights and bias; the hidden Linears are He-normal initialised
(N(0, 2 / fan_in), as the official code's pytorch_prototyping ``FCBlock.init_weights``), the
last Linear of every head is zero-initialised and its output is added to the given base
weights (the meta-learned static SDF, frozen), so at initialisation the hypernetwork
reproduces the base network exactly.

`weight_norm_penalty` is MetaAvatar's regulariser on the hypernetwork's output: the L2 norm of
a frame's predicted weight matrices (base plus residual, biases excluded) over their number,
averaged over the frames.
"""
from __future__ import annotations

import torch
from torch import nn

from avatarbench.methods.nn.mlp import MLP
from avatarbench.methods.nn.siren import LayerWeights

__all__ = ["HyperNetwork", "PoseHyperSiren", "weight_norm_penalty"]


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
            MLP(code_dim, hidden, n_hidden, o * i + o, layer_norm=True, zero_last=True, init="he_normal")
            for o, i in self.shapes)

    def set_base(self, base: LayerWeights) -> None:
        """Replace the base weights (e.g. by a newly meta-learned static SDF)."""
        with torch.no_grad():
            for i, (w, b) in enumerate(base):
                getattr(self, f"base_w{i}").copy_(w)
                getattr(self, f"base_b{i}").copy_(b)

    def base(self) -> LayerWeights:
        return [(getattr(self, f"base_w{i}"), getattr(self, f"base_b{i}")) for i in range(len(self.shapes))]

    def forward(self, code: torch.Tensor) -> LayerWeights:
        out = []
        for (o, i), head, (w0, b0) in zip(self.shapes, self.heads, self.base()):
            flat = head(code)
            out.append((w0 + flat[:, : o * i].reshape(-1, o, i), b0 + flat[:, o * i:]))
        return out


class PoseHyperSiren(nn.Module):
    """MetaAvatar's model: a static SIREN (the meta-learned base), the hierarchical pose
    encoder, and a hypernetwork mapping the pose code to residual SIREN weights."""

    def __init__(self, width: int = 256, hidden: int = 5, hyper_hidden: int = 256, hyper_layers: int = 2,
                 pose_features: int = 6):
        super().__init__()
        from avatarbench.methods.nn.pose import HierarchicalPoseEncoder
        from avatarbench.methods.nn.siren import Siren

        self.static = Siren(3, width, hidden, 1)
        self.pose_encoder = HierarchicalPoseEncoder(pose_features)
        self.hyper = HyperNetwork(self.static.weights(), self.pose_encoder.out_features, hyper_hidden, hyper_layers)

    def weights(self, pose: torch.Tensor, rest_joints: torch.Tensor) -> LayerWeights:
        """Per-sample SIREN weights for poses (B, 24, 3) and rest joints (B, 24, 3)."""
        return self.hyper(self.pose_encoder(pose, rest_joints))


def weight_norm_penalty(weights: LayerWeights) -> torch.Tensor:
    """mean_b ||theta_b||_2 / n for batched weights [(W (B, out, in), b (B, out)), ...]: theta_b
    is frame b's weight matrices, flattened and concatenated (the biases are not counted), n
    their number of entries. The norm is not squared. MetaAvatar adds 1e2 times this to the
    loss of every inner step of Alg. 2 and of every fine-tuning step."""
    theta = torch.cat([w.reshape(w.shape[0], -1) for w, _ in weights], dim=1)
    return theta.norm(dim=-1).mean() / theta.shape[-1]
