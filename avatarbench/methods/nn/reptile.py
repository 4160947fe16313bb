"""Reptile (Nichol et al. 2018) as MetaAvatar uses it.

`reptile_step` is Alg. 1 of the MetaAvatar supplementary: from the meta-parameters phi, each of
M tasks runs m inner Adam steps to phi_m^(j); the outer update moves phi by
beta * mean_j (phi_m^(j) - phi). `modified_reptile_step` is Alg. 2: one task (a subject/cloth
type with a random number of its frames), m inner steps on losses over those frames (the
caller's ``loss(k)`` picks step k's mini-batch), outer update beta * (psi_m - psi_0).

The outer update is applied by an optimiser whose gradient is set to -(mean difference): with
``torch.optim.SGD(lr=beta)`` that is exactly the formula; MetaAvatar uses Adam for the outer
loop too (SGD did not converge for them), which the adapters follow. The outer optimiser is the
caller's, with its own parameter groups and rates (MetaAvatar's pose encoder keeps its rate
there); the inner optimiser is built from ``params``, groups and rates included.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch

__all__ = ["reptile_step", "modified_reptile_step", "inner_loop"]

Params = Sequence[torch.nn.Parameter] | Sequence[dict]  # tensors, or Adam parameter groups


def _flat(params: Params) -> list[torch.nn.Parameter]:
    params = list(params)
    if params and isinstance(params[0], dict):
        return [p for group in params for p in group["params"]]
    return params


def inner_loop(params: Params, loss: Callable[[int], torch.Tensor], steps: int, lr: float) -> list[float]:
    """``steps`` Adam steps from the parameters' current values (a fresh Adam per task, as
    Reptile restarts its inner optimiser); ``loss(k)`` computes the loss of step k. ``params``
    may be Adam parameter groups with their own ``lr`` (``lr`` is the default). Returns the
    losses."""
    params = list(params)
    if params and isinstance(params[0], dict):
        params = [{**g, "params": list(g["params"])} for g in params]
    opt = torch.optim.Adam(params, lr=lr)
    history = []
    for k in range(steps):
        opt.zero_grad(set_to_none=True)
        value = loss(k)
        value.backward()
        opt.step()
        history.append(float(value.detach()))
    return history


def _outer_update(params: Sequence[torch.nn.Parameter], start: list[torch.Tensor], delta: list[torch.Tensor],
                  outer_optimizer: torch.optim.Optimizer) -> None:
    with torch.no_grad():
        for p, p0, d in zip(params, start, delta):
            p.copy_(p0)
            p.grad = -d  # a descent step on -delta moves p towards the adapted parameters
    outer_optimizer.step()
    for p in params:
        p.grad = None


def reptile_step(params: Params, tasks: Sequence[Callable[[int], torch.Tensor]], *,
                 inner_steps: int, inner_lr: float, outer_optimizer: torch.optim.Optimizer) -> float:
    """One outer iteration of Alg. 1 over ``tasks`` (M task losses, each ``loss(step)``).

    Returns the mean final inner loss. The parameters end at the outer-updated phi.
    """
    groups, params = params, _flat(params)
    start = [p.detach().clone() for p in params]
    delta = [torch.zeros_like(p) for p in params]
    finals = []
    for task in tasks:
        with torch.no_grad():
            for p, p0 in zip(params, start):
                p.copy_(p0)
        finals.append(inner_loop(groups, task, inner_steps, inner_lr)[-1])
        with torch.no_grad():
            for d, p, p0 in zip(delta, params, start):
                d += (p - p0) / len(tasks)
    _outer_update(params, start, delta, outer_optimizer)
    return sum(finals) / len(finals)


def modified_reptile_step(params: Params, task: Callable[[int], torch.Tensor], *,
                          inner_steps: int, inner_lr: float, outer_optimizer: torch.optim.Optimizer) -> float:
    """One outer iteration of Alg. 2: ``inner_steps`` Adam steps on one task's mean loss from
    psi_0, then psi <- psi_0 + outer step towards psi_m. Returns the final inner loss."""
    groups, params = params, _flat(params)
    start = [p.detach().clone() for p in params]
    final = inner_loop(groups, task, inner_steps, inner_lr)[-1]
    with torch.no_grad():
        delta = [p - p0 for p, p0 in zip(params, start)]
    _outer_update(params, start, delta, outer_optimizer)
    return final
