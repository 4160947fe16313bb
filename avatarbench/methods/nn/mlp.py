"""Plain fully connected networks."""
from __future__ import annotations

from typing import Literal

from torch import nn

__all__ = ["MLP"]


class MLP(nn.Sequential):
    """``in -> [hidden, activation] * n_hidden -> out``.

    ``layer_norm`` adds a LayerNorm before each activation (the hypernetwork's heads);
    ``zero_last`` zero-initialises the last layer's weight and bias, so the network outputs 0
    until trained. ``init``: ``default`` keeps PyTorch's initialisation (weights
    U(+-1/sqrt(fan_in))); ``he_normal`` draws every layer's weights (the last one's too, unless
    zeroed) from N(0, 2 / fan_in), as the SIREN code MetaAvatar builds on does
    (``kaiming_normal_(mode="fan_in", nonlinearity="relu")``); biases keep PyTorch's init.
    """

    def __init__(self, in_features: int, hidden: int, n_hidden: int, out_features: int, *,
                 activation: type[nn.Module] = nn.ReLU, layer_norm: bool = False, zero_last: bool = False,
                 init: Literal["default", "he_normal"] = "default"):
        layers: list[nn.Module] = []
        width = in_features
        for _ in range(n_hidden):
            layers.append(nn.Linear(width, hidden))
            if layer_norm:
                layers.append(nn.LayerNorm(hidden))
            layers.append(activation())
            width = hidden
        last = nn.Linear(width, out_features)
        if init == "he_normal":
            for layer in [m for m in layers if isinstance(m, nn.Linear)] + [last]:
                nn.init.kaiming_normal_(layer.weight, a=0.0, mode="fan_in", nonlinearity="relu")
        elif init != "default":
            raise ValueError(f"init must be 'default' or 'he_normal', got {init!r}")
        if zero_last:
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        layers.append(last)
        super().__init__(*layers)
