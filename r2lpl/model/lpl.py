"""One round of lifelong policy learning (METHOD.md §6, LPL): train π_r on the round's targets.

`train_round` minimises

    L = E_{D_r} L_AS + λ_rep E_{M_r} L_AS + λ_DER E_{M_r} L_DER + λ_E E_{D_E^r} L_AS

with D_r the round's new (retrieved) samples, M_r the replay memory (each sample with its
stored response u_x), D_E^r a deterministic subsample of expert-state samples (the expert
mix), L_AS the anchor-score loss (METHOD.md §3, `losses.anchor_score_loss`; ours by default:
positives within ``positive_margin`` of y*, a soft teacher over them with label smoothing) and
L_DER the dark-experience replay term (`losses.der_loss`; u_x the policy's stored logits). Per optimiser step: a shuffled batch of the
epoch's stream D_r ∪ D_E^r (batch 24) and a memory batch of the same size drawn from M_r
(cycling through a shuffled order, so every memory sample is replayed about equally often);
one forward over both; AdamW, cosine decay 8e-5 → 1e-5 (code).

It also measures what the memory update needs: every sample's L_AS each time training sees
it, so h(x) = mean L_AS seen during this round (`RoundTrainResult.difficulty`).

The baselines of METHOD.md §7 are flags of the same loop (`VARIANTS`): no memory (both M_r
terms off), no DER, no expert mix; R²-style SFT = all three off; expert-log SFT = the expert
samples themselves as D (`expert_only`). Same inputs + config + seed → the same weights (one
torch.Generator drives shuffles, the expert subsample, memory draws and negatives).
"""

from __future__ import annotations

import dataclasses
import math
import time
import typing
from typing import Annotated, Callable, ClassVar, Literal, Optional

import numpy as np
import torch

from r2lpl import configs
from r2lpl.model import diagnostics, loop, losses
from r2lpl.model import samples as samples_lib
from r2lpl.model import schedule

SOURCES = ("new", "memory", "expert")  # sample_losses.source values: D_r, M_r, D_E^r
DerTarget = Literal["logits", "scores"]  # u_x: the policy's stored logits (DER) | the retrieved scores (code)
DER_TARGETS = typing.get_args(DerTarget)


@configs.stage_config
class LPLConfig:
    """METHOD.md §6 numbers as defaults (paper, or its code where marked); the rest is ours.
    Baselines (METHOD.md §7): R²-style SFT = use_memory, use_der, use_expert_mix all false;
    expert-log SFT = expert_only; R²LPL without expert mix = use_expert_mix false."""
    label: ClassVar[str] = "lpl"

    lambda_rep: Annotated[float, configs.field("λ_rep on E_M L_AS (paper)", ge=0.0)] = 1.0
    lambda_der: Annotated[float, configs.field("λ_DER on E_M L_DER (paper)", ge=0.0)] = 0.25
    eps_d: Annotated[float, configs.field("ε_d, DER softmax temperature (paper)", gt=0.0)] = 1.0
    expert_mix_ratio: Annotated[float, configs.field("|D_E^r| = ratio x |D_r| ... (paper)", ge=0.0)] = 0.25
    lambda_e: Annotated[float, configs.field("λ_E on E_DE L_AS (paper)", ge=0.0)] = 0.25
    expert_cap: Annotated[int, configs.field("... and at most this many expert samples (paper)", ge=1)] = 20_000
    epochs: Annotated[int, configs.field("passes per round (paper)", ge=1)] = 20
    batch_size: Annotated[int, configs.field("samples of D_r ∪ D_E^r per step (paper)", ge=1)] = 24
    memory_batch_size: Annotated[Optional[int], configs.field(
        "memory samples per step; None: batch_size (code: the same size)", ge=1)] = None
    lr: Annotated[float, configs.field("AdamW, cosine from lr ... (code); 0 measures without learning", ge=0.0)] = 8e-5
    min_lr: Annotated[float, configs.field("... to this floor at the last step (code)", ge=0.0)] = 1e-5
    warmup_steps: Annotated[int, configs.field(
        "linear warm-up steps (ours; the round starts from a trained policy)", ge=0)] = 0
    weight_decay: Annotated[float, configs.field("AdamW (code, as pretraining)", ge=0.0)] = 0.01
    num_candidates: Annotated[int, configs.field("candidate subset C(s) of L_AS (METHOD.md §3, code: 128-256)",
                                                 ge=1)] = 256
    num_negatives: Annotated[int, configs.field(
        "... of which at least this many (<= C/2) are random anchors (ours, losses.candidate_subset)", ge=0)] = 128
    eps: Annotated[float, configs.field("softmax temperature of q^θ in L_AS", gt=0.0)] = 1.0
    lambda_kl: Annotated[float, configs.field("λ_KL in L_AS (paper)", ge=0.0)] = 0.1
    # deviations from METHOD.md §3/§6 (ours; README "rules of the rounds")
    positive_margin: Annotated[Optional[float], configs.field(
        "[score units] positives of L_AS: y >= y* - margin; None: every y > 0 (METHOD.md)", ge=0.0)] = 0.05
    teacher_target: Annotated[losses.TeacherTarget, configs.field(
        "L_AS's first term: soft CE over the positives | argmax -log q^θ_{i*} (METHOD.md)")] = "soft"
    label_smoothing: Annotated[float, configs.field(
        "share of the soft target spread evenly over the positives (code: 0.1-0.2)", ge=0.0, lt=1.0)] = 0.1
    der_target: Annotated[DerTarget, configs.field(
        "u_x of L_DER: the policy's own logits at memory entry (DER) | the retrieved scores (code)")] = "logits"
    lambda_expert_der: Annotated[float, configs.field(
        "λ_ED on E_{D_E^r} KL(softmax(o_{r-1}/ε_d) ‖ softmax(o_θ/ε_d)) at each expert sample's target "
        "anchors: the expert states keep the round's starting policy's response, as L_DER does for M_r, "
        "which is empty in round 1 (ours); 0: METHOD.md", ge=0.0)] = 0.0
    expert_der_reference: Annotated[Literal["round_start", "base"], configs.field(
        "o of λ_ED's term: the round's starting policy π_{r-1} | the run's base π_0, so the expert states "
        "are held to the base in every round instead of to a policy that drifted in the rounds before "
        "(ours; the train stage loads π_0)")] = "round_start"
    expert_positives: Annotated[Literal["margin", "all"], configs.field(
        "positives of the expert mix's L_AS: within positive_margin as every sample | every target, "
        "as pretraining trains them (the preset's kernel over the nearest anchors; ours)")] = "margin"
    ego_state_dropout: Annotated[Optional[float], configs.field(
        "the planner's ego state dropout while a round trains (model.planner.PlannerConfig); None: the "
        "checkpoint's own (the cpu base's 0.75, from pretraining)", ge=0.0, le=1.0)] = None
    holdout_fraction: Annotated[float, configs.field(
        "share of the round's scenarios kept out of D_r (held-out top-1); 0: none", ge=0.0, lt=1.0)] = 0.1
    diagnostics_samples: Annotated[int, configs.field(
        "samples per set the round diagnostics evaluate (model.diagnostics)", ge=1)] = 256
    # variants (METHOD.md §7)
    use_memory: Annotated[bool, configs.field("both M_r terms (replay L_AS and DER); off: no memory")] = True
    use_der: Annotated[bool, configs.field("the λ_DER term; off: replay without DER")] = True
    use_expert_mix: Annotated[bool, configs.field("the λ_E term; off: no expert mix")] = True
    expert_only: Annotated[bool, configs.field(
        "expert-log SFT: the expert samples (<= expert_cap) are D, nothing else")] = False
    seed: Annotated[int, configs.field("round r trains with seed + r (`for_round`)", ge=0)] = 0
    max_steps: Annotated[Optional[int], configs.field(
        "stop after this many optimiser steps per round (demos, tests)", ge=1)] = None
    time_budget_s: Annotated[Optional[float], configs.field(
        "[s] stop once a round's training has run this long", gt=0.0)] = None
    grad_clip_norm: Annotated[Optional[float], configs.field(
        "gradient-norm clipping, as pretraining (ours)", gt=0.0)] = 1.0
    torch_threads: Annotated[int, configs.field(
        "intra-op threads while training (see model.train.TrainConfig)", ge=1)] = 1

    def for_round(self, round_: int) -> "LPLConfig":
        """The config round ``round_`` trains with: seeded ``seed + round_``, so rounds draw
        different shuffles and negatives."""
        return dataclasses.replace(self, seed=self.seed + int(round_))

    @property
    def memory_batch(self) -> int:
        return self.batch_size if self.memory_batch_size is None else self.memory_batch_size

    @property
    def replay_on(self) -> bool:
        return self.use_memory and not self.expert_only

    @property
    def der_on(self) -> bool:
        return self.replay_on and self.use_der

    @property
    def expert_mix_on(self) -> bool:
        return self.use_expert_mix and not self.expert_only

    @property
    def expert_der_to_base(self) -> bool:
        """λ_ED's term holds the expert states to π_0 (a later round's trainer must be given it)."""
        return self.lambda_expert_der > 0 and self.expert_der_reference == "base" and not self.expert_only

    @classmethod
    def variant(cls, name: str, **fields) -> "LPLConfig":
        """The METHOD.md §7 configuration ``name`` (a key of VARIANTS), other fields as given."""
        if name not in VARIANTS:
            raise ValueError(f"unknown LPL variant {name!r}: choose one of {', '.join(VARIANTS)}")
        return cls(**{**VARIANTS[name], **fields})


_ALL_OFF = {"use_memory": False, "use_der": False, "use_expert_mix": False}
VARIANTS: dict[str, dict] = {
    "r2lpl": {},  # R²LPL full
    "r2lpl-no-expert": {"use_expert_mix": False},  # R²LPL without expert mix
    "r2lpl-no-der": {"use_der": False},  # replay without DER (ablation)
    "r2-sft": dict(_ALL_OFF),  # R²-style SFT: R² targets, no memory, no DER, no expert mix
    "road-sft": dict(_ALL_OFF),  # RoaD-style SFT: the same training on RoaD targets (retrieval mode "road")
    "expert-sft": {**_ALL_OFF, "expert_only": True},  # expert-log SFT: the expert states only
}


@dataclasses.dataclass(frozen=True)
class StoredResponse:
    """u_x of each memory sample (METHOD.md §6): (S, W) anchor ids (-1 padded) and the response
    values at them: the policy's logits when the sample entered the memory (``der_target``
    "logits", `policy_response`), or the retrieved scores over the <= 256 stored anchors (code)."""

    anchor_ids: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        if self.anchor_ids.shape != self.values.shape or self.anchor_ids.ndim != 2:
            raise ValueError(f"stored response: anchor_ids {self.anchor_ids.shape} and values "
                             f"{self.values.shape} must be the same (S, W) shape")

    @classmethod
    def of_targets(cls, sample_set: samples_lib.SampleSet) -> "StoredResponse":
        """The code's choice: the stored targets themselves are the response."""
        return cls(np.asarray(sample_set.target_ids, np.int64), np.asarray(sample_set.target_scores, np.float32))


@dataclasses.dataclass(frozen=True)
class SampleLosses:
    """Per sample per epoch of the round (what the ``sample_losses`` table holds): ``source``
    (R,) one of SOURCES, ``index`` (R,) the row in that source's SampleSet (for the expert mix:
    in the full expert set), ``epoch`` (R,) from 0, ``visits`` (R,) times seen that epoch,
    ``loss_as`` (R,) mean L_AS over them, ``loss_der`` (R,) mean L_DER (NaN: not a memory
    sample, or DER off)."""

    source: np.ndarray
    index: np.ndarray
    epoch: np.ndarray
    visits: np.ndarray
    loss_as: np.ndarray
    loss_der: np.ndarray


@dataclasses.dataclass
class RoundTrainResult:
    """What a round's training produced. ``difficulty`` (|D_r|,) h(x) of each new sample = mean
    L_AS seen during this round: the mean over the epochs that saw it of that epoch's mean L_AS
    (a new sample is seen once an epoch, so this is the plain mean; a memory sample may be
    replayed several times an epoch), NaN where it was never seen (no positive target, or a
    step/time budget stopped the round first); ``visits`` the epochs that saw it;
    ``memory_difficulty`` / ``memory_visits`` (|M_r|,) the same for the memory samples (NaN:
    not replayed); ``expert_index`` the rows of the expert set in D_E^r."""

    model: torch.nn.Module
    difficulty: np.ndarray
    visits: np.ndarray
    memory_difficulty: np.ndarray
    memory_visits: np.ndarray
    expert_index: np.ndarray
    sample_losses: SampleLosses
    history: list[dict]  # per optimiser step: step, epoch, lr, loss and its four terms
    epochs: float  # passes over the stream D_r ∪ D_E^r (fractional when stopped early)
    steps: int
    samples_per_s: float  # rows forwarded (batch + memory batch) per second of training
    steps_per_s: float
    seconds: float
    num_new: int  # new samples trained on (with a positive target)
    num_memory: int
    num_expert: int

    def summary(self) -> dict:
        """The plain-JSON figures (no arrays, no model)."""
        last = self.history[-1] if self.history else {}
        return {"steps": self.steps, "epochs": self.epochs, "samples_per_s": self.samples_per_s,
                "steps_per_s": self.steps_per_s, "seconds": self.seconds, "num_new": self.num_new,
                "num_memory": self.num_memory, "num_expert": self.num_expert,
                "final_loss": last.get("loss"), "mean_difficulty": _nanmean(self.difficulty)}


def _nanmean(x: np.ndarray) -> float | None:
    return float(np.nanmean(x)) if np.isfinite(x).any() else None


# --------------------------------------------------------------------------- schedule and sets

def learning_rate(step: int, total_steps: int, cfg: LPLConfig) -> float:
    """lr at optimiser step ``step`` (0-based): optional linear warm-up, then cosine from cfg.lr
    to cfg.min_lr at the last step (METHOD.md §6, code)."""
    return schedule.warmup_cosine(step, cfg.lr, cfg.min_lr, cfg.warmup_steps,
                                  max(1, total_steps - 1 - cfg.warmup_steps))


def expert_mix_size(num_new: int, num_expert: int, cfg: LPLConfig) -> int:
    """|D_E^r| = min(round(ratio x |D_r|), expert_cap, available) (METHOD.md §6); with
    expert_only, every available expert sample up to the cap."""
    if cfg.expert_only:
        return min(num_expert, cfg.expert_cap)
    if not cfg.expert_mix_on:
        return 0
    return min(int(math.floor(cfg.expert_mix_ratio * num_new + 0.5)), cfg.expert_cap, num_expert)  # half up


def expert_subsample(expert: samples_lib.SampleSet, num_new: int, cfg: LPLConfig) -> np.ndarray:
    """Sorted rows of ``expert`` (among those with a positive target) forming D_E^r: a uniform
    draw without replacement of `expert_mix_size` rows, fixed by cfg.seed."""
    pool = np.flatnonzero(expert.has_positive)
    size = expert_mix_size(num_new, len(pool), cfg)
    gen = torch.Generator().manual_seed(cfg.seed + 7919)  # its own stream: independent of the budget
    pick = torch.randperm(len(pool), generator=gen)[:size].numpy()
    return np.sort(pool[pick]).astype(np.int64)


# --------------------------------------------------------------------------- training

def train_round(model: torch.nn.Module, new: samples_lib.SampleSet | None, memory: samples_lib.SampleSet | None,
                memory_response: StoredResponse | None, expert: samples_lib.SampleSet | None, cfg: LPLConfig,
                on_progress: Callable[[dict], None] | None = None,
                expert_reference: torch.nn.Module | None = None) -> RoundTrainResult:
    """Train ``model`` (an AnchorPlanner, in place) for one round; returns it with the figures.

    new = D_r; memory = M_r with memory_response = u_x per memory row (default: its targets);
    expert = the expert-state samples D_E^r is drawn from. Samples without a positive target
    carry no loss and are never drawn. on_progress(info) after every step. expert_reference: the
    policy whose logits λ_ED's term holds the expert states to (None: ``model`` before its first
    step, π_{r-1}; the train stage passes π_0 for ``expert_der_reference = base``).
    """
    if cfg.expert_only:
        if expert is None or not expert.size:
            raise ValueError("lpl expert_only (expert-log SFT) needs expert samples: pass the expert sample set")
    elif new is None or not new.has_positive.any():
        raise ValueError("no new sample has a positive target: nothing to learn this round")
    library_ids = {s.library_id for s in (new, memory, expert) if s is not None and s.library_id}
    if len(library_ids) > 1:
        raise ValueError(f"new, memory and expert samples use different anchor libraries {sorted(library_ids)}: "
                         "rebuild them with one library")
    if memory is not None and memory_response is not None and len(memory_response.anchor_ids) != memory.size:
        raise ValueError(f"stored response has {len(memory_response.anchor_ids)} rows for {memory.size} memory samples")
    deterministic, threads = torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()
    planner_cfg = model.cfg
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(cfg.torch_threads)
    if cfg.ego_state_dropout is not None:  # the round's own; the checkpoint keeps the planner's
        model.cfg = dataclasses.replace(planner_cfg, ego_state_dropout=cfg.ego_state_dropout)
    try:
        return _train(model, new, memory, memory_response, expert, cfg, on_progress, expert_reference)
    finally:
        model.cfg = planner_cfg
        torch.use_deterministic_algorithms(deterministic)
        torch.set_num_threads(threads)


@dataclasses.dataclass
class _Rows:
    """Every sample of the round in one table: new rows [0, n), expert [n, n + e), memory after."""

    feats: object  # SceneFeatures (torch)
    target_ids: torch.Tensor  # (N, T)
    target_scores: torch.Tensor  # (N, T)
    response_ids: torch.Tensor  # (m, W) memory rows only
    response_values: torch.Tensor
    num_new: int
    num_expert: int
    num_memory: int
    new_source: str  # "new", or "expert" when the expert samples are D (expert-log SFT)
    expert_response: StoredResponse | None = None  # o_{r-1} at the expert rows' target anchors (λ_ED on)

    def source_of(self, g: np.ndarray) -> np.ndarray:
        """(R,) source names of global rows g."""
        names = np.asarray([self.new_source, "memory", "expert"], dtype=str)
        return names[np.where(g < self.num_new, 0, np.where(g < self.num_new + self.num_expert, 2, 1))]


def _layout(new, memory, memory_response, expert, cfg) -> tuple[_Rows, np.ndarray, np.ndarray]:
    """(rows, expert_index, local index of every global row). With expert_only the expert
    subsample takes the place of D_r (weight 1) and there is no expert mix."""
    num_new_pos = 0 if new is None else int(new.has_positive.sum())
    expert_index = (expert_subsample(expert, num_new_pos, cfg) if expert is not None
                    else np.zeros(0, np.int64))
    parts: list[samples_lib.SampleSet] = []
    if cfg.expert_only:
        parts.append(expert.take(expert_index))
        num_new, num_expert, new_local = len(expert_index), 0, expert_index
    else:
        num_new, num_expert, new_local = new.size, len(expert_index), np.arange(new.size)
        parts.append(new)
        if num_expert:
            parts.append(expert.take(expert_index))
    num_memory = memory.size if memory is not None and cfg.replay_on else 0
    if num_memory:
        parts.append(memory)
    both = samples_lib.SampleSet.concat(parts)
    if num_memory:
        resp = memory_response or StoredResponse.of_targets(memory)
        r_ids = torch.from_numpy(resp.anchor_ids.astype(np.int64))
        r_val = torch.from_numpy(resp.values.astype(np.float32))
    else:
        r_ids, r_val = torch.zeros((0, 1), dtype=torch.int64), torch.zeros((0, 1))
    local = np.concatenate([new_local, expert_index[:num_expert], np.arange(num_memory)]).astype(np.int64)
    rows = _Rows(both.features.to_torch(), torch.from_numpy(both.target_ids), torch.from_numpy(both.target_scores),
                 r_ids, r_val, num_new, num_expert, num_memory, "expert" if cfg.expert_only else "new")
    return rows, expert_index, local


def _stored_logits(model, feats_mem, logits_mem: torch.Tensor, cand_mem: torch.Tensor,
                   resp_ids: torch.Tensor) -> torch.Tensor:
    """o_θ at the stored anchors (B, W): gathered from the L_AS forward where every stored id is
    a candidate (the usual case: stored ids are the supervised ones, always candidates), else
    a second forward over the stored ids."""
    valid = resp_ids >= 0
    match = resp_ids[:, :, None] == cand_mem[:, None, :]  # (B, W, C)
    if bool((match.any(-1) | ~valid).all()):
        return logits_mem.gather(1, match.to(torch.int8).argmax(-1))
    return model(feats_mem, resp_ids.clamp(min=0))


def _der_term(model, feats, logits: torch.Tensor, cand: torch.Tensor, resp_ids: torch.Tensor,
              resp_values: torch.Tensor, eps_d: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(per row (B,), batch mean) of L_DER against a stored response (ids, values) for the rows
    whose L_AS forward gave ``logits`` over ``cand``: the memory's, and λ_ED's expert rows."""
    o = _stored_logits(model, feats, logits, cand, resp_ids)  # (B, W)
    r_mask = resp_ids >= 0
    der = losses.der_loss(o, resp_values, r_mask, eps_d)
    return der, losses.mean_over_valid(der, r_mask.any(1))


@dataclasses.dataclass(frozen=True)
class _BatchTerms:
    """One step's batch (global rows ``idx`` = the stream batch, then ``mem`` the memory batch)
    and its loss terms; ``loss_as`` (B,) per row, ``der`` (Bm,) per memory row (None: off)."""

    idx: torch.Tensor
    mem: np.ndarray
    loss_as: torch.Tensor
    der: torch.Tensor | None
    l_new: torch.Tensor
    l_rep: torch.Tensor
    l_der: torch.Tensor
    l_exp: torch.Tensor
    l_exp_der: torch.Tensor  # λ_ED's term (0: off)


def round_terms(model, rows: _Rows, main: np.ndarray, mem: np.ndarray, n: int, e: int, k: int, cfg: LPLConfig,
                gen: torch.Generator) -> _BatchTerms:
    """METHOD.md §6's terms on one step's batch: E_{D_r} L_AS and E_{D_E^r} L_AS over the stream
    batch ``main``, and E_M L_AS and E_M L_DER over the memory batch ``mem``, from one forward."""
    idx = torch.from_numpy(np.concatenate([main, mem]))
    ids, scores = rows.target_ids[idx], rows.target_scores[idx]
    cand = losses.candidate_subset(ids, k, cfg.num_candidates, gen, scores, cfg.num_negatives)  # (B, C)
    y = losses.dense_candidate_targets(cand, ids, scores, k)  # (B, C)
    feats = rows.feats.take(idx)
    logits = model(feats, cand)  # (B, C)
    margin = cfg.positive_margin
    if margin is not None and cfg.expert_positives == "all" and e:
        margin = torch.where(((idx >= n) & (idx < n + e))[:, None], torch.inf, float(margin))  # (B, 1)
    loss_as, teacher = losses.anchor_score_loss(logits, y, torch.ones_like(cand, dtype=torch.bool),
                                                cfg.eps, cfg.lambda_kl, margin,
                                                cfg.teacher_target, cfg.label_smoothing)
    valid = teacher >= 0
    b = len(main)
    is_new = torch.from_numpy(main < n)
    zero = logits.new_zeros(())
    l_new = losses.mean_over_valid(loss_as[:b], valid[:b] & is_new)
    l_exp = losses.mean_over_valid(loss_as[:b], valid[:b] & ~is_new) if e else zero
    l_exp_der = zero
    sel = np.flatnonzero(main >= n)  # the expert rows of the stream batch
    if rows.expert_response is not None and len(sel):
        at = main[sel] - n
        _, l_exp_der = _der_term(model, feats.take(torch.from_numpy(sel)), logits[sel], cand[sel],
                                 torch.from_numpy(rows.expert_response.anchor_ids[at]),
                                 torch.from_numpy(rows.expert_response.values[at]), cfg.eps_d)
    l_rep, l_der, der = zero, zero, None
    if len(mem):
        l_rep = losses.mean_over_valid(loss_as[b:], valid[b:])
        if cfg.der_on:
            at = torch.from_numpy(mem - n - e)
            der, l_der = _der_term(model, feats.take(slice(b, None)), logits[b:], cand[b:],
                                   rows.response_ids[at], rows.response_values[at], cfg.eps_d)
    return _BatchTerms(idx, mem, loss_as, der, l_new, l_rep, l_der, l_exp, l_exp_der)


def _train(model, new, memory, memory_response, expert, cfg: LPLConfig, on_progress,
           expert_reference=None) -> RoundTrainResult:
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)  # dropout, if any
    gen = torch.Generator().manual_seed(cfg.seed)  # shuffles, memory draws, negatives
    rows, expert_index, local = _layout(new, memory, memory_response, expert, cfg)
    n, e, m = rows.num_new, rows.num_expert, rows.num_memory
    if cfg.lambda_expert_der > 0 and e:  # o_{r-1} (or π_0's) before the first step, as the memory stores its responses
        reference = model if expert_reference is None else expert_reference
        rows.expert_response = StoredResponse(*diagnostics.policy_response(reference, expert.take(expert_index)))
    has_pos = ((rows.target_ids >= 0) & (rows.target_scores > 0)).any(1).numpy()
    stream = np.flatnonzero(has_pos[:n + e])  # D_r ∪ D_E^r rows that carry a loss
    mem_rows = n + e + np.flatnonzero(has_pos[n + e:])  # memory rows that carry a loss
    k = int(model.cfg.num_anchors)
    model.train()

    num_rows = n + e + m
    seen_sum, seen_cnt = np.zeros(num_rows), np.zeros(num_rows, np.int64)  # epoch means, epochs seen
    records: list[tuple[np.ndarray, ...]] = []  # per epoch: (rows, visits, loss_as, loss_der)
    ep = {}  # this epoch's sums: loss_as, visits, loss_der per global row
    mem_cycle = {"order": np.zeros(0, np.int64), "ptr": 0}
    history: list[dict] = []
    forwarded, passes = 0, 0.0

    def epoch_rows(epoch: int) -> np.ndarray:
        ep.update(sum=np.zeros(num_rows), cnt=np.zeros(num_rows, np.int64), der=np.zeros(num_rows))
        return stream[torch.randperm(len(stream), generator=gen).numpy()]

    def memory_batch() -> np.ndarray:
        """The next rows of a shuffled cycle over M_r (every memory sample replayed about equally often)."""
        if not len(mem_rows):
            return np.zeros(0, np.int64)
        want = min(cfg.memory_batch, len(mem_rows))
        if mem_cycle["ptr"] + want > len(mem_cycle["order"]):
            order = np.concatenate([mem_cycle["order"][mem_cycle["ptr"]:],
                                    mem_rows[torch.randperm(len(mem_rows), generator=gen).numpy()]])
            mem_cycle.update(order=_dedupe_head(order, want), ptr=0)
        lo = mem_cycle["ptr"]
        mem_cycle["ptr"] = lo + want
        return mem_cycle["order"][lo:lo + want]

    def batch_loss(main: np.ndarray) -> tuple[torch.Tensor, _BatchTerms]:
        terms = round_terms(model, rows, main, memory_batch(), n, e, k, cfg, gen)
        total_loss = losses.lpl_objective(terms.l_new, terms.l_rep, terms.l_der, terms.l_exp,
                                          cfg.lambda_rep, cfg.lambda_der, cfg.lambda_e,
                                          terms.l_exp_der, cfg.lambda_expert_der)
        return total_loss, terms

    def after_step(st: loop.Step) -> None:
        nonlocal forwarded, passes
        terms: _BatchTerms = st.extra
        g = terms.idx.numpy()
        np.add.at(ep["sum"], g, terms.loss_as.detach().double().numpy())
        np.add.at(ep["cnt"], g, 1)
        if terms.der is not None:
            np.add.at(ep["der"], terms.mem, terms.der.detach().double().numpy())
        forwarded += len(g)
        passes += len(st.rows) / max(len(stream), 1)
        info = {"step": st.step, "total_steps": st.total_steps, "epoch": st.epoch, "lr": st.lr,
                "loss": float(st.loss.detach()), "loss_new": float(terms.l_new.detach()),
                "loss_replay": float(terms.l_rep.detach()), "loss_der": float(terms.l_der.detach()),
                "loss_expert": float(terms.l_exp.detach()), "loss_expert_der": float(terms.l_exp_der.detach()),
                "samples_per_s": forwarded / max(st.train_seconds, 1e-9)}
        history.append(info)
        if on_progress:
            on_progress(info)

    def end_epoch(epoch: int, lr: float, stopped: bool) -> None:
        ep_sum, ep_cnt, ep_der = ep["sum"], ep["cnt"], ep["der"]
        hit = np.flatnonzero(ep_cnt)
        der_mean = np.where((hit >= n + e) & cfg.der_on, ep_der[hit] / ep_cnt[hit], np.nan)
        records.append((hit, ep_cnt[hit], ep_sum[hit] / ep_cnt[hit], der_mean, np.full(len(hit), epoch)))
        seen_sum[hit] += ep_sum[hit] / ep_cnt[hit]  # h averages the epoch means (what sample_losses holds)
        seen_cnt[hit] += 1

    stats = loop.optimise(model, cfg, len(stream), lambda s, total: learning_rate(s, total, cfg), epoch_rows,
                          batch_loss, after_step, end_epoch, t_start)
    step, train_seconds = stats.steps, stats.train_seconds
    model.eval()

    h = np.where(seen_cnt > 0, seen_sum / np.maximum(seen_cnt, 1), np.nan)
    cat = [np.concatenate([r[i] for r in records]) for i in range(5)]
    g = cat[0].astype(np.int64)
    table = SampleLosses(rows.source_of(g), local[g], cat[4].astype(np.int64), cat[1].astype(np.int64),
                         cat[2].astype(np.float64), cat[3].astype(np.float64))
    difficulty, visits = h[:n], seen_cnt[:n]
    if cfg.expert_only:  # D was the expert subsample: h over the full expert set's rows
        difficulty, visits = np.full(expert.size, np.nan), np.zeros(expert.size, np.int64)
        difficulty[expert_index], visits[expert_index] = h[:n], seen_cnt[:n]
    mem_size = memory.size if memory is not None else 0
    mem_h, mem_v = np.full(mem_size, np.nan), np.zeros(mem_size, np.int64)
    if m:
        mem_h, mem_v = h[n + e:], seen_cnt[n + e:]
    return RoundTrainResult(
        model=model, difficulty=difficulty, visits=visits, memory_difficulty=mem_h, memory_visits=mem_v,
        expert_index=expert_index, sample_losses=table, history=history, epochs=passes, steps=step,
        samples_per_s=forwarded / max(train_seconds, 1e-9), steps_per_s=step / max(train_seconds, 1e-9),
        seconds=time.perf_counter() - t_start, num_new=int(has_pos[:n].sum()), num_memory=int(len(mem_rows)),
        num_expert=int(has_pos[n:n + e].sum()))


def _dedupe_head(order: np.ndarray, want: int) -> np.ndarray:
    """Reorder so the first ``want`` rows are distinct (a cycle's leftover tail plus a fresh
    shuffle can repeat a row within one memory batch): later duplicates move back, order kept."""
    head, seen, rest = [], set(), []
    for r in order.tolist():
        if len(head) < want and r not in seen:
            head.append(r)
            seen.add(r)
        else:
            rest.append(r)
    return np.asarray(head + rest, np.int64)
