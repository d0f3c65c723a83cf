"""The one training loop, of pretraining (METHOD.md §3, `train.pretrain`) and of the LPL round
update (§6, `lpl.train_round`): epochs of batches, AdamW with a per-step learning rate, gradient
clipping, a step budget and a time budget.

What differs between the two is given as functions: how an epoch orders its rows
(``epoch_rows``), the loss of a batch (``batch_loss``: the round update adds its replay, DER and
expert-mix terms there), and what is recorded after a step and at an epoch's end. The loop draws
no random numbers itself, so the callers' generators see the very draws, in the very order,
they saw when each had its own loop.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, Protocol, Sequence

import torch

from r2lpl.model import schedule


class LoopConfig(Protocol):
    """The fields of `train.TrainConfig` and `lpl.LPLConfig` the loop reads."""

    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    grad_clip_norm: float | None
    max_steps: int | None
    time_budget_s: float | None


@dataclasses.dataclass(frozen=True)
class Step:
    """One finished optimiser step: its number (from 1), the planned total, the epoch (from 0),
    the learning rate it used, the batch's rows, its loss and what ``batch_loss`` returned beside
    it, and the training seconds so far (optimiser steps only)."""

    step: int
    total_steps: int
    epoch: int
    lr: float
    rows: Any
    loss: torch.Tensor
    extra: Any
    train_seconds: float


@dataclasses.dataclass(frozen=True)
class LoopResult:
    steps: int
    total_steps: int
    train_seconds: float


def planned_steps(num_rows: int, cfg: LoopConfig) -> int:
    """Steps of ``cfg.epochs`` passes over ``num_rows`` rows in batches, capped by ``max_steps``."""
    planned = cfg.epochs * math.ceil(num_rows / cfg.batch_size)
    return planned if cfg.max_steps is None else min(cfg.max_steps, planned)


def optimiser_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler, loss: torch.Tensor,
                   grad_clip_norm: float | None) -> None:
    """Backward, clip the gradient norm (when set), step the optimiser and the schedule."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip_norm is not None:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip_norm)
    optimizer.step()
    scheduler.step()


def optimise(model: torch.nn.Module, cfg: LoopConfig, num_rows: int, rate: Callable[[int, int], float],
             epoch_rows: Callable[[int], Sequence], batch_loss: Callable[[Any], tuple[torch.Tensor, Any]],
             after_step: Callable[[Step], None], end_epoch: Callable[[int, float, bool], None],
             t_start: float) -> LoopResult:
    """Train ``model`` in place: per epoch the rows ``epoch_rows(epoch)`` (``num_rows`` of them) in
    batches of ``cfg.batch_size``; per batch ``batch_loss(rows) -> (loss, extra)``, one AdamW step
    at ``rate(step, total_steps)``, then ``after_step``; ``end_epoch(epoch, lr, stopped)`` after
    each epoch. Stops at ``planned_steps`` or once ``cfg.time_budget_s`` has passed since
    ``t_start`` (a ``time.perf_counter`` value)."""
    total = planned_steps(num_rows, cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = schedule.scheduler(opt, lambda s: rate(s, total))
    step, train_seconds, lr, stop = 0, 0.0, cfg.lr, False
    for epoch in range(cfg.epochs):
        order = epoch_rows(epoch)
        for lo in range(0, len(order), cfg.batch_size):
            t0 = time.perf_counter()
            lr = sched.get_last_lr()[0]
            rows = order[lo:lo + cfg.batch_size]
            loss, extra = batch_loss(rows)
            optimiser_step(model, opt, sched, loss, cfg.grad_clip_norm)
            train_seconds += time.perf_counter() - t0
            step += 1
            after_step(Step(step, total, epoch, lr, rows, loss, extra, train_seconds))
            over_time = cfg.time_budget_s is not None and time.perf_counter() - t_start >= cfg.time_budget_s
            if step >= total or over_time:
                stop = True
                break
        end_epoch(epoch, lr, stop)
        if stop:
            break
    return LoopResult(step, total, train_seconds)
