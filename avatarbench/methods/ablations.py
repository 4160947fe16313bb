"""MetaAvatar's ablations: pose-conditioned SDF networks without the hypernetwork.

Each reads the canonical point and the 23 relative joint rotations as unit quaternions (92
features), concatenated: `mlp` with raw xyz, `posenc` with the 8-frequency positional encoding
of xyz, `siren` a SIREN with SIREN's initialisation (``first_layer_fan_in: all``, the
default: the first layer's bound 1/n counts all 95 inputs; ``point``, the smoke preset's
deviation, draws the point's 3 columns with the bound of a 3-input SIREN). All are
meta-learned with Alg. 2 with phi* = 0 (no static initialisation) and fine-tuned like
MetaAvatar (supplementary Sec. 4).
The MLPs use ReLU (``activation: softplus`` gives IGR's softplus with beta 100: smoother
gradients, at 1.7x the cost of a ReLU step on CPU once denormals are flushed, see
`avatarbench.benchmarks.denormals`) and may start from IGR's geometric (sphere)
initialisation (``geometric_init``; the smoke preset uses it, as so few steps cannot grow a
surface from a random init); without it every layer's weights are He-normal, as the official
code initialises its ReLU and softplus networks. Their depth and width are not in the paper.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from avatarbench.methods.base import MethodSpec
from avatarbench.methods.canonical_sdf import CanonicalSDFAvatar, CanonicalSDFParameters, Field, load_presets
from avatarbench.methods.metaavatar import CITATION
from avatarbench.methods.params import parameters, training

if TYPE_CHECKING:
    import torch

__all__ = ["PoseMLP", "PosEncMLP", "PoseSiren", "MLPParameters", "SirenParameters", "geometric_init"]

_DESCRIPTION = ("MetaAvatar's ablation of Sec. 5.2: a pose-conditioned {} meta-learned with modified Reptile "
                "(Alg. 2) from phi* = 0.")
_N_POSE = 23 * 4


@parameters
class MLPParameters(CanonicalSDFParameters):
    """`CanonicalSDFParameters` plus the MLP's activation and initialisation (the network is
    built in `prepare`: training keys)."""

    activation: Literal["relu", "softplus"] = training("relu")
    geometric_init: bool = training(False)


@parameters
class SirenParameters(CanonicalSDFParameters):
    """`CanonicalSDFParameters` plus the bound of the first layer's point columns."""

    first_layer_fan_in: Literal["all", "point"] = training("all")


class _PoseConditioned(CanonicalSDFAvatar):
    Parameters = MLPParameters
    params: MLPParameters
    point_features = 3

    def encode_points(self, x: "torch.Tensor") -> "torch.Tensor":
        return x

    def build_network(self, in_features: int) -> "torch.nn.Module":
        from functools import partial

        from torch import nn

        from avatarbench.methods.nn.mlp import MLP

        activation = {"relu": nn.ReLU, "softplus": partial(nn.Softplus, beta=100.0)}[self.params.activation]
        # He-normal weights, as the official ReLU / softplus FCBlock (siren_modules.py:54, 58, 86-87, 460-463)
        net = MLP(in_features, self.params.sdf_width, self.params.sdf_hidden + 1, 1, activation=activation,
                  init="he_normal")
        if self.params.geometric_init:
            geometric_init(net, xyz_features=3)
        return net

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


def geometric_init(net, xyz_features: int = 3, radius: float = 0.5) -> None:
    """IGR's geometric initialisation of a softplus MLP: the SDF starts as that of a sphere of
    ``radius`` (normal hidden weights of std sqrt(2 / width), last layer mean sqrt(pi / width),
    bias -radius). Inputs after the first ``xyz_features`` (pose, encoding frequencies) start
    with zero weights, so the initial SDF is the sphere for every pose."""
    import math

    import torch

    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for i, layer in enumerate(linears):
            if i == len(linears) - 1:
                layer.weight.normal_(math.sqrt(math.pi) / math.sqrt(layer.in_features), 1e-4)
                layer.bias.fill_(-radius)
            else:
                layer.weight.normal_(0.0, math.sqrt(2.0) / math.sqrt(layer.out_features))
                layer.bias.zero_()
                if i == 0:
                    layer.weight[:, xyz_features:] = 0.0


class PoseMLP(_PoseConditioned):
    spec = MethodSpec(name="mlp", fits_on="depth", title="MLP (ablation)", inputs=("depth",), citation=CITATION,
                      description=_DESCRIPTION.format("MLP on xyz"), presets=load_presets("mlp"))


class PosEncMLP(_PoseConditioned):
    spec = MethodSpec(name="posenc", fits_on="depth", title="PosEnc (ablation)", inputs=("depth",), citation=CITATION,
                      description=_DESCRIPTION.format("MLP on the 8-frequency positional encoding of xyz"),
                      presets=load_presets("posenc"))
    point_features = 51

    def encode_points(self, x: "torch.Tensor") -> "torch.Tensor":
        from avatarbench.methods.nn.encoding import positional_encoding

        return positional_encoding(x, 8)


class PoseSiren(_PoseConditioned):
    spec = MethodSpec(name="siren", fits_on="depth", title="SIREN (ablation)", inputs=("depth",), citation=CITATION,
                      description=_DESCRIPTION.format("SIREN"), presets=load_presets("siren"))
    Parameters = SirenParameters
    params: SirenParameters

    def build_network(self, in_features: int) -> "torch.nn.Module":
        import torch

        from avatarbench.methods.nn.siren import Siren

        net = Siren(in_features, self.params.sdf_width, self.params.sdf_hidden, 1)
        if self.params.first_layer_fan_in == "point":
            # SIREN's first-layer bound 1/n over the point's 3 inputs and the 92 of the pose
            # leaves the point's frequencies ~30x below a 3-input SIREN's: too smooth for hands
            n = self.point_features
            with torch.no_grad():
                net.layers[0].weight[:, :n].uniform_(-1.0 / n, 1.0 / n)
        return net
