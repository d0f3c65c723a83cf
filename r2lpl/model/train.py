"""Pretraining the base policy π_0 on expert-state samples (METHOD.md §3 "Pretraining").

`pretrain` minimises the anchor-score loss L_AS over candidate subsets (every supervised
anchor plus random negatives) with AdamW, a linear warm-up and cosine decay to a floor, and
writes the checkpoint. Same samples + config + seed → the same weights (one torch.Generator
drives shuffling and negatives; deterministic algorithms on).

The stage around it (anchor library, expert samples, this training, from one config) is
`tasks.pretrain`.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Callable

import numpy as np
import torch

from r2lpl import atomic, jsonable
from r2lpl.model import anchors as anchors_lib
from r2lpl.model import checkpoint as checkpoint_lib
from r2lpl.model import loop, losses
from r2lpl.model import perturb as perturb_lib
from r2lpl.model import planner as planner_lib
from r2lpl.model import samples as samples_lib
from r2lpl.model import schedule
from r2lpl.sim import types


TRAIN_TOP1_SAMPLES = 2048


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Pretraining hyper-parameters; defaults are METHOD.md §3's (paper / code)."""

    epochs: int = 30
    batch_size: int = 72
    lr: float = 1e-4  # peak learning rate after warm-up
    warmup_steps: int = 1000  # paper; capped at warmup_fraction of the planned steps (small budgets)
    warmup_fraction: float = 0.1
    weight_decay: float = 0.01  # AdamW (code)
    min_lr: float = 1e-5  # cosine floor (code)
    num_candidates: int = 256  # candidate subset C(s) (code: 128-256)
    num_negatives: int = 128  # ... of which at least this many (<= C/2) are random anchors (ours, losses.candidate_subset)
    eps: float = 1.0  # softmax temperature of q^θ
    lambda_kl: float = 0.1  # paper
    # L_AS's first term (model.losses.anchor_score_loss): "argmax" -log q^θ_{i*} (METHOD.md §3) or
    # "soft" (ours) the cross-entropy to t = (1 - ls) y / sum y + ls / |P| over the positives
    teacher_target: str = "argmax"
    label_smoothing: float = 0.0
    seed: int = 0
    max_steps: int | None = None  # stop after this many optimiser steps (demos, tests)
    time_budget_s: float | None = None  # stop once training has run this long [s]
    eval_batch_size: int = 128
    eval_every_epochs: int = 1  # validation figures every this many epochs (and after the last)
    # gradient-norm clipping (ours; METHOD.md is silent): guards the early steps against the
    # gradient spikes a freshly initialised anchor MLP shows (measured up to 80x the median)
    grad_clip_norm: float | None = 1.0
    # intra-op threads while training: on a shared or small CPU one thread is both faster (no
    # spinning against other processes: 10x and more measured on a loaded 2-core machine) and
    # bitwise reproducible; raise it on a dedicated machine
    torch_threads: int = 1

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "num_candidates", "eval_batch_size", "torch_threads",
                     "eval_every_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"train config: {name} must be at least 1, got {getattr(self, name)}")
        if self.teacher_target not in losses.TEACHER_TARGETS:
            raise ValueError(f"train config: teacher_target {self.teacher_target!r}: choose one of "
                             f"{losses.TEACHER_TARGETS}")
        if not 0.0 <= self.label_smoothing < 1.0:
            raise ValueError(f"train config: label_smoothing must be in [0, 1), got {self.label_smoothing}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"train config: max_steps must be at least 1, got {self.max_steps}")


@dataclasses.dataclass(frozen=True)
class PretrainResult:
    """What pretraining produced; `to_dict` is the JSON report."""

    checkpoint_path: pathlib.Path
    steps: int
    epochs: float  # passes over the training samples (fractional when stopped early)
    step_loss: list[float]  # training L_AS per optimiser step
    history: list[dict]  # per epoch: epoch, step, train_loss, val_loss, val_top1, lr, seconds
    train_loss: float  # mean over the last epoch's steps
    val_loss: float | None  # L_AS on the validation samples (candidate subsets, fixed seed)
    val_top1: float | None  # argmax over all K anchors == teacher, on validation samples
    train_top1: float  # the same on (up to TRAIN_TOP1_SAMPLES of) the training samples
    samples_per_s: float  # training samples per second of training (evaluation excluded)
    seconds: float
    num_samples: int  # training samples with a positive target (the others carry no loss)
    num_skipped: int  # training samples without a positive target

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["checkpoint_path"] = str(self.checkpoint_path)
        return d


# --------------------------------------------------------------------------- schedule

# Per preset, what differs from the paper's schedule (TrainConfig's defaults). The small presets
# see ~25k samples, not nuPlan's millions: at lr 1e-4 with 1000 warm-up steps a cpu planner was
# still far from converged after 30 epochs (3.5k steps, train loss 2.20, falling); lr 5e-4 with
# 300 warm-up steps reached 1.71 in 12 epochs.
# The cpu and paper presets train with the soft cross-entropy over the positives, to the
# "gaussian" kernel targets of their pretraining (model.targets.PRESET_STRATEGY: measured there).
PRESET_OVERRIDES: dict[str, dict] = {
    "tiny": {"lr": 5e-4, "warmup_steps": 300, "epochs": 20},
    "cpu": {"lr": 5e-4, "warmup_steps": 300, "epochs": 12,  # hidden 64: 12 epochs fit the hour
            "teacher_target": "soft"},
    "paper": {"teacher_target": "soft"},
}


# Per preset, the state perturbation of the pretraining samples (model.perturb, issue 17): half
# the expert states get a perturbed copy (PlanTF's p = 0.5). On the cpu base, with the planner
# preset's recipe, it added +0.8 / +4.2 NR / R on synth-random and +3.5 / +9.4 on synth-hard
# (README, "A base that reads the scene"). The tiny preset (tests, smoke runs) keeps none.
PRESET_PERTURB: dict[str, perturb_lib.PerturbConfig] = {
    "tiny": perturb_lib.PerturbConfig(),
    "cpu": perturb_lib.PerturbConfig(fraction=0.5),
    "paper": perturb_lib.PerturbConfig(fraction=0.5),
}


def preset_perturb_config(preset: str) -> perturb_lib.PerturbConfig:
    """The PerturbConfig a preset's pretraining samples are made with (PRESET_PERTURB)."""
    if preset not in PRESET_PERTURB:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESET_PERTURB)}")
    return PRESET_PERTURB[preset]


def preset_train_config(preset: str, **overrides) -> TrainConfig:
    """TrainConfig for a planner preset (PRESET_OVERRIDES), then ``overrides`` (None = keep)."""
    if preset not in PRESET_OVERRIDES:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESET_OVERRIDES)}")
    fields = {**PRESET_OVERRIDES[preset], **{k: v for k, v in overrides.items() if v is not None}}
    return TrainConfig(**fields)


def learning_rate(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """METHOD.md §3 schedule at optimiser step ``step`` (0-based): linear warm-up to cfg.lr over
    min(warmup_steps, warmup_fraction x total) steps, then cosine decay to cfg.min_lr at the end."""
    warm = warmup_steps(total_steps, cfg)
    return schedule.warmup_cosine(step, cfg.lr, cfg.min_lr, warm, max(1, total_steps - warm))


def warmup_steps(total_steps: int, cfg: TrainConfig) -> int:
    """The paper's 1000 warm-up steps, scaled down when the whole budget is small."""
    return max(1, min(cfg.warmup_steps, int(round(cfg.warmup_fraction * total_steps))))


# --------------------------------------------------------------------------- batches

def _batch_loss(model: torch.nn.Module, feats, sample_ids: torch.Tensor, target_ids: torch.Tensor,
                target_scores: torch.Tensor, num_anchors: int, cfg: TrainConfig, generator: torch.Generator
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """L_AS per sample (B,) and whether it counts (B,) for the samples sample_ids."""
    ids, scores = target_ids[sample_ids], target_scores[sample_ids]
    cand = losses.candidate_subset(ids, num_anchors, cfg.num_candidates, generator, scores, cfg.num_negatives)  # (B, C)
    y = losses.dense_candidate_targets(cand, ids, scores, num_anchors)  # (B, C)
    logits = model(feats.take(sample_ids), cand)  # (B, C)
    loss, teacher = losses.anchor_score_loss(logits, y, torch.ones_like(cand, dtype=torch.bool), cfg.eps,
                                             cfg.lambda_kl, teacher_target=cfg.teacher_target,
                                             label_smoothing=cfg.label_smoothing)
    return loss, teacher >= 0


@torch.no_grad()
def evaluate(model: torch.nn.Module, sample_set: samples_lib.SampleSet, num_anchors: int, cfg: TrainConfig
             ) -> tuple[float, float]:
    """(L_AS over candidate subsets drawn with a fixed seed, top-1 over all K vs the teacher)
    on the samples that have a positive; NaN for an empty set."""
    sample_set = sample_set.take(sample_set.has_positive)
    if sample_set.size == 0:
        return float("nan"), float("nan")
    was_training = model.training
    model.eval()
    feats = sample_set.features.to_torch()
    tid, tsc = torch.from_numpy(sample_set.target_ids), torch.from_numpy(sample_set.target_scores)
    teacher = torch.from_numpy(sample_set.teacher)
    gen = torch.Generator().manual_seed(cfg.seed + 1)  # the same negatives at every evaluation
    loss_sum, hits = 0.0, 0
    for lo in range(0, sample_set.size, cfg.eval_batch_size):
        idx = torch.arange(lo, min(lo + cfg.eval_batch_size, sample_set.size))
        loss, _ = _batch_loss(model, feats, idx, tid, tsc, num_anchors, cfg, gen)
        loss_sum += float(loss.sum())
        hits += int((model(feats.take(idx)).argmax(dim=1) == teacher[idx]).sum())  # (B, K) logits
    model.train(was_training)
    return loss_sum / sample_set.size, hits / sample_set.size


def kinematic_baseline_top1(train: samples_lib.SampleSet, val: samples_lib.SampleSet) -> float:
    """Open-loop top-1 of a planner that sees only its own motion: each validation sample takes
    the teacher of the training sample nearest in standardised [speed, acceleration, steering]
    (1-nearest neighbour). A scene model that does not beat it has learnt to extrapolate."""
    import scipy.spatial

    tr, va = train.take(train.has_positive), val.take(val.has_positive)
    if tr.size == 0 or va.size == 0:
        return float("nan")
    x = tr.features.ego_dynamics.astype(np.float64)
    mu, sd = x.mean(0), x.std(0) + 1e-9
    _, nearest = scipy.spatial.cKDTree((x - mu) / sd).query((va.features.ego_dynamics - mu) / sd)
    return float(np.mean(tr.teacher[nearest] == va.teacher))


# --------------------------------------------------------------------------- training

def pretrain(sample_set: samples_lib.SampleSet, val_samples: samples_lib.SampleSet | None,
             library: anchors_lib.AnchorLibrary, planner_cfg: planner_lib.PlannerConfig, train_cfg: TrainConfig,
             out_dir: str | pathlib.Path, on_progress: Callable[[dict], None] | None = None) -> PretrainResult:
    """Train an AnchorPlanner on expert samples and write OUT_DIR/planner.pt.

    Per step: a shuffled batch, its candidate subsets (all supervised anchors + random
    negatives), L_AS averaged over samples with a positive; AdamW with `learning_rate`.
    on_progress(info) after every step with step, total_steps, epoch, loss, lr, samples_per_s.
    """
    for name, s in (("training", sample_set), ("validation", val_samples)):
        if s is not None and s.library_id and s.library_id != library.id:
            raise ValueError(f"{name} samples were built with anchor library {s.library_id}, not {library.id}: "
                             "rebuild the samples with this library")
    num_skipped = int((~sample_set.has_positive).sum())
    train = sample_set.take(sample_set.has_positive)
    if train.size == 0:
        raise ValueError("no training sample has a positive target: nothing to learn")
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    deterministic, threads = torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(train_cfg.torch_threads)
    try:
        return _train(train, val_samples, library, planner_cfg, train_cfg, out_dir, on_progress, num_skipped)
    finally:
        torch.use_deterministic_algorithms(deterministic)
        torch.set_num_threads(threads)


def _train(train: samples_lib.SampleSet, val_samples, library, planner_cfg, cfg: TrainConfig,
           out_dir: pathlib.Path, on_progress, num_skipped: int) -> PretrainResult:
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)  # model initialisation
    gen = torch.Generator().manual_seed(cfg.seed)  # shuffling and negatives
    model = planner_lib.AnchorPlanner(planner_cfg, torch.from_numpy(library.poses))
    model.train()
    num, k = train.size, library.size
    feats = train.features.to_torch()
    tid, tsc = torch.from_numpy(train.target_ids), torch.from_numpy(train.target_scores)

    seen = 0
    step_loss: list[float] = []
    epoch_losses: list[float] = []
    history: list[dict] = []

    def epoch_rows(epoch: int) -> torch.Tensor:
        epoch_losses.clear()
        return torch.randperm(num, generator=gen)

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, None]:
        loss, valid = _batch_loss(model, feats, idx, tid, tsc, k, cfg, gen)
        return losses.mean_over_valid(loss, valid), None

    def after_step(s: loop.Step) -> None:
        nonlocal seen
        seen += len(s.rows)
        value = float(s.loss.detach())
        step_loss.append(value)
        epoch_losses.append(value)
        if on_progress:
            on_progress({"step": s.step, "total_steps": s.total_steps, "epoch": s.epoch + 1, "loss": value,
                         "lr": s.lr, "samples_per_s": seen / max(s.train_seconds, 1e-9)})

    def end_epoch(epoch: int, lr: float, stopped: bool) -> None:
        due = stopped or epoch + 1 == cfg.epochs or (epoch + 1) % cfg.eval_every_epochs == 0
        val_loss, val_top1 = (evaluate(model, val_samples, k, cfg)
                              if due and val_samples is not None and val_samples.size else (None, None))
        history.append({"epoch": epoch + 1, "step": len(step_loss), "train_loss": float(np.mean(epoch_losses)),
                        "val_loss": val_loss, "val_top1": val_top1, "lr": lr,
                        "seconds": time.perf_counter() - t_start})

    stats = loop.optimise(model, cfg, num, lambda s, total: learning_rate(s, total, cfg), epoch_rows, batch_loss,
                          after_step, end_epoch, t_start)
    step, train_seconds = stats.steps, stats.train_seconds

    # top-1 on the training samples (at most TRAIN_TOP1_SAMPLES: a full-K forward each)
    _, train_top1 = evaluate(model, train.take(slice(0, TRAIN_TOP1_SAMPLES)), k, cfg)
    last = history[-1]  # the last epoch is always evaluated
    path = out_dir / "planner.pt"
    result = PretrainResult(path, step, seen / num, step_loss, history, last["train_loss"], last["val_loss"],
                            last["val_top1"], train_top1, seen / max(train_seconds, 1e-9),
                            time.perf_counter() - t_start, num, num_skipped)
    # No clock values and no paths in the file: the same inputs give the same bytes wherever the
    # store lies (the timings are in the result, the log and the catalog's stage_runs).
    unstable = ("step_loss", "seconds", "samples_per_s", "checkpoint_path")
    kept = {key: v for key, v in result.to_dict().items() if key not in unstable}
    kept["history"] = [{key: v for key, v in h.items() if key != "seconds"} for h in history]
    meta = {"stage": "pretrain", "train_config": dataclasses.asdict(cfg), "result": kept, "step_loss": step_loss}
    checkpoint_lib.save_checkpoint(path, model, library, meta)
    return result


# --------------------------------------------------------------------------- the stage

def split_holdout(scenario_set: types.ScenarioSet, every: int = 10) -> tuple[types.ScenarioSet, types.ScenarioSet]:
    """(train, held out): every ``every``-th scenario (by position) held out for the
    validation loss; a set of one scenario holds none out."""
    held = [s for i, s in enumerate(scenario_set.scenarios) if len(scenario_set) > 1 and i % every == every - 1]
    if len(scenario_set) > 1 and not held:
        held = [scenario_set.scenarios[-1]]
    keep_ids = {s.scenario_id for s in held}
    rest = [s for s in scenario_set.scenarios if s.scenario_id not in keep_ids]
    maps = scenario_set.maps
    return (types.ScenarioSet(rest, {m: maps[m] for m in {s.map_id for s in rest}}),
            types.ScenarioSet(held, {m: maps[m] for m in {s.map_id for s in held}}))


def build_library(scenario_set: types.ScenarioSet, k: int, seed: int = 0, stride_steps: int = 5
                  ) -> anchors_lib.AnchorLibrary:
    """The anchor library (k-means, METHOD.md §1) of a scenario set's expert futures; a small set
    falls back to every step's future when strided ones hold fewer distinct futures than k."""
    for stride in dict.fromkeys((stride_steps, 1)):
        futures = anchors_lib.expert_futures(scenario_set, stride_steps=stride)
        try:
            return anchors_lib.build_anchor_library(futures, k, seed=seed)
        except ValueError:
            if stride == 1:
                raise
    raise AssertionError("unreachable")


def write_report(figures: dict, path: str | pathlib.Path) -> pathlib.Path:
    """The figures as JSON (NaN written as null)."""
    path = pathlib.Path(path)
    return atomic.write_text(path, json.dumps(jsonable.nan_to_null(figures), indent=2, sort_keys=True) + "\n")
