"""Exponential moving average of the weights (`TrainConfig.weight_average_epochs`).

After every optimiser step the averaged weights w̄ follow the trained ones w:

    w̄ ← β_n w̄ + (1 − β_n) w,   β_n = min(β, n / (n + 1)),   β = exp(−1 / (τ S))

with n the number of updates so far (so the first updates are a plain running mean and the
initial weights are forgotten at once), τ = ``weight_average_epochs`` the time constant in
epochs and S the optimiser steps per epoch. The validation, the early stopping and the saved
checkpoint use w̄; the optimiser keeps stepping w (Polyak–Juditsky averaging; as
``torch.optim.swa_utils.get_ema_multi_avg_fn``, with the start-up mean of
``AveragedModel``). Under ±25 % targets the mini-batch gradients carry a large noise that
the last steps leave in w; w̄ averages it over about τ epochs (docs/results.md, "25 % noise").
Only parameters are averaged (the models have no running statistics: no batch norm).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

__all__ = ["WeightAverage"]

_PREFIX = "averaged."


class WeightAverage:
    """The moving average w̄ of a model's parameters (see the module docstring).

    Args:
        model: the trained model (its parameters, by name, are averaged).
        epochs: τ, the time constant in epochs (> 0).
        steps_per_epoch: S, optimiser steps per epoch (≥ 1).
    """

    def __init__(self, model: nn.Module, epochs: float, steps_per_epoch: int) -> None:
        if not (math.isfinite(epochs) and epochs > 0):
            raise ValueError(f"WeightAverage: epochs must be > 0, got {epochs}")
        if steps_per_epoch < 1:
            raise ValueError(f"WeightAverage: steps_per_epoch must be >= 1, got {steps_per_epoch}")
        self.decay = math.exp(-1.0 / (epochs * steps_per_epoch))
        self.updates = 0
        self.averaged: dict[str, torch.Tensor] = {
            name: p.detach().clone() for name, p in model.named_parameters()
        }

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One step: w̄ ← β_n w̄ + (1 − β_n) w (after ``optimizer.step()``)."""
        self.updates += 1
        beta = min(self.decay, (self.updates - 1) / self.updates)
        names = list(self.averaged)
        params = dict(model.named_parameters())
        torch._foreach_lerp_(
            [self.averaged[n] for n in names], [params[n].detach() for n in names], 1.0 - beta
        )

    @contextmanager
    def applied(self, model: nn.Module) -> Iterator[nn.Module]:
        """``model`` holding w̄ inside the block, its trained weights w again after it."""
        params = dict(model.named_parameters())
        kept = {n: p.detach().clone() for n, p in params.items()}
        with torch.no_grad():
            for n, p in params.items():
                p.copy_(self.averaged[n])
        try:
            yield model
        finally:
            with torch.no_grad():
                for n, p in params.items():
                    p.copy_(kept[n])

    def tensors(self) -> dict[str, torch.Tensor]:
        """w̄ for the resume state (keys ``averaged.<parameter name>``)."""
        return {
            _PREFIX + n: v.detach().cpu().contiguous().clone() for n, v in self.averaged.items()
        }

    def restore(self, tensors: dict[str, torch.Tensor], updates: int) -> None:
        """Continue from a resume state's `tensors` and update count."""
        got = {k[len(_PREFIX) :]: v for k, v in tensors.items() if k.startswith(_PREFIX)}
        if set(got) != set(self.averaged):
            raise ValueError("the resume state's averaged weights do not match the model")
        for n, v in got.items():
            self.averaged[n].copy_(v)
        self.updates = int(updates)
