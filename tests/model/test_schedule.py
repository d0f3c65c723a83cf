"""The warm-up + cosine schedule (model/schedule.py): every step's rate, as pretraining and the
LPL round update saw it, is bit for bit the formula each had before the shared scheduler."""

from __future__ import annotations

import math

import pytest
import torch

from r2lpl.model import lpl, schedule, train


def _old_pretrain_lr(step: int, total_steps: int, cfg: train.TrainConfig) -> float:  # model/train.py, before
    warm = train.warmup_steps(total_steps, cfg)
    if step < warm:
        return cfg.lr * (step + 1) / warm
    rest = max(1, total_steps - warm)
    progress = min(1.0, (step - warm) / rest)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


def _old_lpl_lr(step: int, total_steps: int, cfg: lpl.LPLConfig) -> float:  # model/lpl.py, before
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    rest = max(1, total_steps - 1 - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / rest)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


def _optimiser_rates(total: int, rate) -> list[float]:
    """The rate each optimiser step ran with, driven as the training loops drive it."""
    p = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.AdamW([p], lr=0.123, weight_decay=0.01)
    sched = schedule.scheduler(opt, rate)
    seen = []
    for _ in range(total):
        seen.append(opt.param_groups[0]["lr"])
        assert sched.get_last_lr() == [seen[-1]]
        p.sum().backward()
        opt.step()
        sched.step()
    return seen


PRETRAIN = [train.TrainConfig(), train.preset_train_config("tiny"), train.preset_train_config("cpu"),
            train.TrainConfig(lr=3e-4, min_lr=2e-6, warmup_steps=7, warmup_fraction=0.5)]
LPL = [lpl.LPLConfig(), lpl.LPLConfig(warmup_steps=5, lr=1e-3, min_lr=1e-4), lpl.LPLConfig(lr=0.0, min_lr=0.0)]
TOTALS = (1, 2, 3, 17, 200, 1234)


CASES = ([("pretraining", train.learning_rate, _old_pretrain_lr, c) for c in PRETRAIN]
         + [("round update", lpl.learning_rate, _old_lpl_lr, c) for c in LPL])


@pytest.mark.parametrize("caller, rate, old_rate, cfg", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_each_callers_rates_are_its_old_formula_bit_for_bit(caller, rate, old_rate, cfg) -> None:
    for total in TOTALS:
        old = [old_rate(i, total, cfg) for i in range(total + 2)]
        assert [rate(i, total, cfg) for i in range(total + 2)] == old, caller
        assert _optimiser_rates(total, lambda s: rate(s, total, cfg)) == old[:total], caller


def test_the_two_end_conventions() -> None:
    """Pretraining's cosine reaches its floor one step past the last step, the round update's at it."""
    t, total = train.TrainConfig(lr=1e-3, min_lr=1e-5, warmup_steps=10), 100
    r = lpl.LPLConfig(lr=1e-3, min_lr=1e-5)
    assert train.learning_rate(total - 1, total, t) > t.min_lr and train.learning_rate(total, total, t) == t.min_lr
    assert lpl.learning_rate(total - 1, total, r) == r.min_lr and lpl.learning_rate(0, total, r) == r.lr
