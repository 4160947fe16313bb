"""The IGR / SIREN signed-distance loss (Gropp et al. 2020; Sitzmann et al. 2020).

For on-surface points x_s (with normals n, when known) and off-surface points x_o:

    L = w_sdf    * sum_s |f(x_s)|
      + w_inter  * sum_o exp(-100 |f(x_o)|)
      + w_normal * sum_s (1 - cos(grad f(x_s), n_s))
      + w_grad   * sum_all | ||grad f(x)|| - 1 |

each sum divided by the number of counted points of the batch (on plus off surface), as SIREN
averages every term over all points. SIREN's weights: 3e3, 1e2, 1e2, 5e1. Surface points
outside ``valid`` (e.g. depth points whose re-projection failed) leave the surface and normal
terms; with ``filtered="dropped"`` they count in no term, with ``"off_surface"`` (MetaAvatar's
fine-tuning loss, ``sdf_with_mask`` in its utils/loss_functions.py:74-102) they count as
off-surface points in the exp term, and the eikonal term averages over every point, valid or
not, while the other terms are still divided by the number of valid points.
"""
from __future__ import annotations

from typing import Callable, Literal

import torch

__all__ = ["SIREN_SDF_WEIGHTS", "sdf_loss", "sdf_and_gradient"]

SIREN_SDF_WEIGHTS = {"sdf": 3e3, "inter": 1e2, "normal": 1e2, "grad": 5e1}


def sdf_and_gradient(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor,
                     create_graph: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """``f(x)`` (..., N) and its spatial gradient (..., N, 3), differentiable (for the
    eikonal and normal terms) when ``create_graph``."""
    x = x if x.requires_grad else x.detach().requires_grad_(True)
    f = fn(x)
    f = f[..., 0] if f.shape[-1] == 1 and f.dim() == x.dim() else f
    (g,) = torch.autograd.grad(f.sum(), x, create_graph=create_graph)
    return f, g


def sdf_loss(sdf: torch.Tensor, gradient: torch.Tensor, on_surface: torch.Tensor, *,
             normals: torch.Tensor | None = None, valid: torch.Tensor | None = None,
             filtered: Literal["dropped", "off_surface"] = "dropped",
             weights: dict[str, float] = SIREN_SDF_WEIGHTS) -> dict[str, torch.Tensor]:
    """The weighted terms and their ``total``, as defined in the module docstring.

    Args:
        sdf: (..., N) predicted values; gradient: (..., N, 3) their spatial gradients.
        on_surface: (..., N) bool, True for surface samples (target value 0).
        normals: (..., N, 3) unit normals of the surface samples, or None to drop the term
            (MetaAvatar fine-tunes on depth points without normals).
        valid: (..., N) bool mask of points to count; None counts all.
        filtered: what the points outside ``valid`` still enter: ``dropped`` nothing,
            ``off_surface`` the exp and eikonal terms (see the module docstring).
        weights: term weights, keys ``sdf``, ``inter``, ``normal``, ``grad``.
    """
    on = on_surface.bool()
    keep = torch.ones_like(on) if valid is None else valid.bool()
    count = keep.sum().clamp(min=1)
    if filtered == "dropped":
        off, grad_k, grad_count = ~on & keep, keep.to(sdf.dtype), count
    elif filtered == "off_surface":
        off, grad_k, grad_count = ~(on & keep), torch.ones_like(sdf), sdf.numel()
    else:
        raise ValueError(f"filtered must be 'dropped' or 'off_surface', got {filtered!r}")
    on_k, off_k = (on & keep).to(sdf.dtype), off.to(sdf.dtype)
    terms = {
        "sdf": weights["sdf"] * (sdf.abs() * on_k).sum() / count,
        "inter": weights["inter"] * (torch.exp(-100.0 * sdf.abs()) * off_k).sum() / count,
        "grad": weights["grad"] * ((gradient.norm(dim=-1) - 1.0).abs() * grad_k).sum() / grad_count,
    }
    if normals is not None:
        cos = torch.nn.functional.cosine_similarity(gradient, normals, dim=-1)
        terms["normal"] = weights["normal"] * ((1.0 - cos) * on_k).sum() / count
    terms["total"] = sum(terms.values())
    return terms
