"""NeRF positional encoding of coordinates."""
from __future__ import annotations

import math

import torch

__all__ = ["positional_encoding", "encoded_size"]


def encoded_size(in_features: int, n_frequencies: int = 8, include_input: bool = True) -> int:
    """Number of features `positional_encoding` returns."""
    return in_features * (2 * n_frequencies + int(include_input))


def positional_encoding(x: torch.Tensor, n_frequencies: int = 8, include_input: bool = True) -> torch.Tensor:
    """gamma(x) = (x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(2^(L-1) pi x)).

    ``x`` (..., C) -> (..., C (2 L + 1)) with ``L = n_frequencies`` (8 in MetaAvatar's PosEnc
    ablation: 51 features for xyz), frequencies per input channel, sines before cosines.
    """
    freqs = (2.0 ** torch.arange(n_frequencies, dtype=x.dtype, device=x.device)) * math.pi
    angles = (x[..., None, :] * freqs[:, None]).flatten(-2)  # (..., L*C), frequency-major
    parts = [x] if include_input else []
    return torch.cat(parts + [torch.sin(angles), torch.cos(angles)], dim=-1)
