"""The learning-rate schedule of pretraining (METHOD.md §3) and of the LPL round update (§6):
a linear warm-up, then a cosine decay to a floor, applied through `torch.optim.lr_scheduler`.

The two callers differ only in where the cosine ends (``decay_steps``): pretraining's reaches the
floor one step past its last step, the round update's at its last step. Each keeps its own, so
every step's rate, and so every checkpoint, is what it was.
"""

from __future__ import annotations

import math
from typing import Callable

import torch


def warmup_cosine(step: int, peak_lr: float, min_lr: float, warmup_steps: int, decay_steps: int) -> float:
    """The rate at optimiser step ``step`` (0-based): ``peak_lr * (step + 1) / warmup_steps`` for
    the first ``warmup_steps`` steps (none when 0), then cosine from ``peak_lr`` to ``min_lr``
    over ``decay_steps`` steps, and ``min_lr`` after."""
    if step < warmup_steps:
        return peak_lr * (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_lr + 0.5 * (peak_lr - min_lr) * (1.0 + math.cos(math.pi * progress))


def scheduler(optimizer: torch.optim.Optimizer, rate: Callable[[int], float]) -> torch.optim.lr_scheduler.LambdaLR:
    """A LambdaLR that gives every param group the rate ``rate(step)``: set for step 0 now, and
    for the next step by each ``.step()`` after ``optimizer.step()``.

    LambdaLR multiplies a base rate by the lambda's factor; with base 1 the factor is the rate
    itself, so the optimiser sees exactly the float ``rate`` returns (a peak times ``rate / peak``
    can differ from it in the last bit).
    """
    for group in optimizer.param_groups:
        group["initial_lr"] = 1.0  # LambdaLR's base rate (it keeps an initial_lr already set)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, rate)
