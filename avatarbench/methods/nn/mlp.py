"""Plain fully connected networks."""
from __future__ import annotations

from torch import nn

__all__ = ["MLP"]


class MLP(nn.Sequential):
    """``in -> [hidden, activation] * n_hidden -> out`` with PyTorch's default init.

    ``layer_norm`` adds a LayerNorm before each activation (the hypernetwork's heads);
    ``zero_last`` zero-initialises the last layer's weight and bias, so the network outputs 0
    until trained.
    """

    def __init__(self, in_features: int, hidden: int, n_hidden: int, out_features: int, *,
                 activation: type[nn.Module] = nn.ReLU, layer_norm: bool = False, zero_last: bool = False):
        layers: list[nn.Module] = []
        width = in_features
        for _ in range(n_hidden):
            layers.append(nn.Linear(width, hidden))
            if layer_norm:
                layers.append(nn.LayerNorm(hidden))
            layers.append(activation())
            width = hidden
        last = nn.Linear(width, out_features)
        if zero_last:
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        layers.append(last)
        super().__init__(*layers)
