"""MetaAvatar's ablations: pose-conditioned SDF networks without the hypernetwork.

Each reads the canonical point and the 23 relative joint rotations as unit quaternions (92
features), concatenated: `mlp` with raw xyz, `posenc` with the 8-frequency positional encoding
of xyz, `siren` a SIREN with SIREN's initialisation. All are meta-learned with Alg. 2 with
phi* = 0 (no static initialisation) and fine-tuned like MetaAvatar (supplementary Sec. 4).
The MLPs use softplus (beta 100) rather than ReLU, as IGR does, so the SDF's gradient (the
eikonal and normal terms) is smooth; their depth and width are not in the paper.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from avatarbench.methods.base import MethodSpec
from avatarbench.methods.canonical_sdf import CanonicalSDFAvatar, Field, load_presets

if TYPE_CHECKING:
    import torch

__all__ = ["PoseMLP", "PosEncMLP", "PoseSiren"]

_PAPER = ("Wang et al. MetaAvatar (NeurIPS 2021), ablation of Sec. 5.2: pose-conditioned {} trained with "
          "modified Reptile (Alg. 2) with phi* = 0")
_N_POSE = 23 * 4


class _PoseConditioned(CanonicalSDFAvatar):
    REQUIRED = CanonicalSDFAvatar.REQUIRED + ("meta_epochs", "inner_steps", "inner_lr", "outer_lr")
    point_features = 3

    def encode_points(self, x: "torch.Tensor") -> "torch.Tensor":
        return x

    def build_network(self, in_features: int) -> "torch.nn.Module":
        from functools import partial

        from torch import nn

        from avatarbench.methods.nn.mlp import MLP

        return MLP(in_features, self.p["sdf_width"], self.p["sdf_hidden"] + 1, 1, activation=partial(nn.Softplus, beta=100.0))

    def build(self) -> "torch.nn.Module":
        return self.build_network(self.point_features + _N_POSE)

    def field(self, pose: "torch.Tensor", joints: "torch.Tensor") -> Field:
        import torch

        from avatarbench.methods.nn.pose import relative_quaternions

        q = relative_quaternions(pose)

        def sdf(x: "torch.Tensor") -> "torch.Tensor":
            inputs = torch.cat([self.encode_points(x), q[:, None].expand(-1, x.shape[1], -1)], dim=-1)
            return self.model(inputs)[..., 0]

        return sdf

    def adapt_groups(self, lr: float) -> list[dict]:
        return [{"params": list(self.model.parameters()), "lr": lr}]


class PoseMLP(_PoseConditioned):
    spec = MethodSpec(name="mlp", title="MLP (ablation)", inputs=("depth",), paper=_PAPER.format("MLP on xyz"),
                      presets=load_presets("mlp"))


class PosEncMLP(_PoseConditioned):
    spec = MethodSpec(name="posenc", title="PosEnc (ablation)", inputs=("depth",),
                      paper=_PAPER.format("MLP on 8-frequency positional encoding"), presets=load_presets("posenc"))
    point_features = 51

    def encode_points(self, x: "torch.Tensor") -> "torch.Tensor":
        from avatarbench.methods.nn.encoding import positional_encoding

        return positional_encoding(x, 8)


class PoseSiren(_PoseConditioned):
    spec = MethodSpec(name="siren", title="SIREN (ablation)", inputs=("depth",), paper=_PAPER.format("SIREN"),
                      presets=load_presets("siren"))

    def build_network(self, in_features: int) -> "torch.nn.Module":
        from avatarbench.methods.nn.siren import Siren

        return Siren(in_features, self.p["sdf_width"], self.p["sdf_hidden"], 1)
