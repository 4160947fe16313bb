"""Learning-rate schedules."""
from __future__ import annotations

import torch

__all__ = ["constant_then_linear_decay"]


def constant_then_linear_decay(optimiser: torch.optim.Optimizer, constant_epochs: int, decay_epochs: int
                               ) -> torch.optim.lr_scheduler.LambdaLR:
    """The schedule of LVD's supplementary (step it once per epoch): the base learning rate for
    ``constant_epochs``, then a linear decay over ``decay_epochs`` that would reach 0 one epoch
    after the last."""
    def factor(epoch: int) -> float:
        if epoch < constant_epochs:
            return 1.0
        return max(0.0, 1 - (epoch - constant_epochs + 1) / (decay_epochs + 1))

    return torch.optim.lr_scheduler.LambdaLR(optimiser, factor)
