"""The anchor-score loss of METHOD.md §3 and the candidate subsets it is computed over.

A training sample carries a sparse target set Y(s) = {(i, y_i)}, y_i >= 0 (ids -1 padded).
Training restricts the policy to a candidate subset C(s): every supervised anchor (the
teacher always among them) plus random anchors as negatives; `dense_candidate_targets`
lays the targets out over those candidates, `anchor_score_loss` is L_AS.
METHOD.md §6 (LPL) adds `der_loss`, the dark-experience replay term L_DER over a memory
sample's stored dimensions, and `lpl_objective`, the weighted sum of the round's four terms (and
our optional fifth).
"""

from __future__ import annotations

import typing
from typing import Literal

import torch

_POSITIVE_KEY = 3.0  # sort keys: positives first, then supervised zeros, then random anchors;
_SUPERVISED_KEY = 2.0  # a random part in [0, 1) orders each group (keys never tie in practice)
_TEACHER_KEY = 5.0
# Logit of a masked-out candidate: finite, so a row with every candidate masked stays NaN-free
# (uniform, then zeroed) in the forward and backward pass; exp() of it is exactly 0 otherwise.
_MASKED_LOGIT = -1e30


def mean_over_valid(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of values (B,) over valid (B,) rows; 0 (still in the graph) when none is valid."""
    valid = valid.to(values.dtype)
    return (values * valid).sum() / valid.sum().clamp(min=1.0)


TeacherTarget = Literal["argmax", "soft"]  # L_AS's first term: -log q^θ_{i*} (METHOD.md §3) | soft CE over P
TEACHER_TARGETS = typing.get_args(TeacherTarget)


def loss_positives(target_scores: torch.Tensor, candidate_mask: torch.Tensor,
                   positive_margin: float | torch.Tensor | None = None) -> torch.Tensor:
    """(B, C) bool, the positives P of L_AS: candidates with y > 0 and, with a margin,
    y >= y* - positive_margin (y* the sample's best score; METHOD.md §5.6: y > 0 holds for every
    valid anchor, so without a margin nearly every retrieved anchor is a positive). A (B, 1)
    tensor margin gives each row its own; inf in a row: every y > 0 of it."""
    mask = candidate_mask.bool()
    y = torch.where(mask, target_scores, torch.zeros((), dtype=target_scores.dtype))
    positive = mask & (y > 0)
    if positive_margin is not None:
        best = torch.where(positive, y, torch.full((), -torch.inf, dtype=y.dtype)).amax(dim=1, keepdim=True)
        margin = positive_margin.to(y.dtype) if torch.is_tensor(positive_margin) else float(positive_margin)
        positive &= y >= best - margin
    return positive


def positive_target(target_scores: torch.Tensor, positive: torch.Tensor, label_smoothing: float = 0.0
                    ) -> torch.Tensor:
    """(B, C) the soft teacher distribution over the positives P (ours, deviation from METHOD.md §3's
    single teacher i*): t_i = (1 - ls) y_i / sum_P y_j + ls / |P| on P, 0 elsewhere, so tied
    positives get equal mass whichever of them argmax would have named (the code's loss: label
    smoothing 0.1-0.2 over the positives). Rows without a positive are all 0."""
    y = torch.where(positive, target_scores, torch.zeros((), dtype=target_scores.dtype))
    q_y = y / y.sum(dim=1, keepdim=True).clamp(min=torch.finfo(y.dtype).tiny)
    count = positive.sum(dim=1, keepdim=True).clamp(min=1).to(y.dtype)
    t = (1.0 - label_smoothing) * q_y + label_smoothing / count
    return torch.where(positive, t, torch.zeros((), dtype=y.dtype))


def anchor_score_loss(logits: torch.Tensor, target_scores: torch.Tensor, candidate_mask: torch.Tensor,
                      eps: float = 1.0, lambda_kl: float = 0.1, positive_margin: float | torch.Tensor | None = None,
                      teacher_target: str = "argmax", label_smoothing: float = 0.0
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """L_AS of METHOD.md §3 per sample over its candidate subset.

    logits z (B, C); target_scores y (B, C) >= 0, 0 for negatives; candidate_mask (B, C) True
    for real candidates (padding False). With positives P = `loss_positives` (y_i > 0, and
    y_i >= y* - positive_margin when a margin is given):
      i*    = argmax_i y_i                      (the teacher; first on ties)
      q^Y_i = y_i / sum_{j in P} y_j            (i in P)
      q^θ_i = softmax(z_i / eps) over C
      L     = CE + lambda_kl * sum_{i in P} q^Y_i (log q^Y_i - log q^θ_i)
    with CE = -log q^θ_{i*} (teacher_target "argmax", METHOD.md) or, "soft" (ours), the soft
    cross-entropy -sum_P t_i log q^θ_i to `positive_target` (label_smoothing over P).
    Returns (loss (B,), teacher (B,) column of i*, -1 where the sample has no positive: its
    loss is 0 and `mean_over_valid(loss, teacher >= 0)` leaves it out).
    """
    if teacher_target not in TEACHER_TARGETS:
        raise ValueError(f"teacher_target {teacher_target!r}: choose one of {TEACHER_TARGETS}")
    mask = candidate_mask.bool()
    y = torch.where(mask, target_scores.to(logits.dtype), torch.zeros((), dtype=logits.dtype))
    positive = loss_positives(y, mask, positive_margin)
    has_positive = positive.any(dim=1)
    teacher = torch.where(has_positive, torch.argmax(torch.where(positive, y, -1.0), dim=1), -1)
    log_q_theta = torch.log_softmax((logits / eps).masked_fill(~mask, _MASKED_LOGIT), dim=1)  # (B, C)
    zero = torch.zeros((), dtype=y.dtype)
    if teacher_target == "soft":
        t = positive_target(y, positive, label_smoothing)
        ce = -torch.where(positive, t * log_q_theta, zero).sum(dim=1)
    else:
        ce = -log_q_theta.gather(1, teacher.clamp(min=0)[:, None])[:, 0]
    y_pos = torch.where(positive, y, zero)
    q_y = y_pos / y_pos.sum(dim=1, keepdim=True).clamp(min=torch.finfo(y.dtype).tiny)
    # 0 log 0 = 0: a positive whose q^Y underflows to 0 (a kernel target far out, float32) adds
    # nothing, instead of 0 * -inf = NaN in the loss (its gradient, -q^Y, was 0 either way)
    carries = positive & (q_y > 0)
    log_q_y = torch.log(torch.where(carries, q_y, torch.ones((), dtype=y.dtype)))  # 0 off P
    kl = torch.where(carries, q_y * (log_q_y - log_q_theta), zero).sum(dim=1)
    loss = torch.where(has_positive, ce + lambda_kl * kl, torch.zeros((), dtype=logits.dtype))
    return loss, teacher


def target_entropy(target_scores: torch.Tensor, candidate_mask: torch.Tensor,
                   positive_margin: float | None = None) -> torch.Tensor:
    """(B,) entropy [nats] of q^Y over the positives P (METHOD.md §3; `loss_positives`), NaN for a
    row without a positive: log |P| when q^Y is uniform, 0 for one positive."""
    y = target_scores.double()
    positive = loss_positives(y, candidate_mask, positive_margin)
    return distribution_entropy(torch.log(torch.where(positive, y, torch.ones((), dtype=y.dtype))), positive)


def distribution_entropy(log_weights: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) entropy [nats] of softmax(log_weights) over the masked dimensions (B, M); NaN where a
    row has none (the round diagnostics leave such rows out of their means)."""
    mask = mask.bool()
    log_p = torch.log_softmax(log_weights.double().masked_fill(~mask, _MASKED_LOGIT), dim=1)
    h = -torch.where(mask, log_p.exp() * log_p, torch.zeros((), dtype=log_p.dtype)).sum(dim=1)
    return torch.where(mask.any(dim=1), h, torch.full((), torch.nan, dtype=h.dtype))


def candidate_subset(target_ids: torch.Tensor, num_anchors: int, num_candidates: int,
                     generator: torch.Generator, target_scores: torch.Tensor | None = None,
                     num_negatives: int = 0) -> torch.Tensor:
    """Candidate anchors C(s) (B, min(num_candidates, K)) int64 for sparse targets (B, T), -1 padded.

    Supervised anchors come first (with target_scores given: the teacher, then the other
    positives by y, then the supervised zeros, so the teacher is always in), then random other
    anchors as negatives (METHOD.md §3, code: 128-256 candidates). At least
    min(num_negatives, C // 2) places go to random anchors when C < K: a retrieved sample can
    carry 256 positives, and a subset made of them alone never shows the policy an unsafe
    anchor, so nothing holds the logits of the other K - C down. A random anchor that is itself
    supervised keeps its y. Ids are distinct per row; the draw is deterministic given the generator.
    """
    ids = target_ids.long()
    bsz = ids.shape[0]
    width = min(int(num_candidates), int(num_anchors))
    key = torch.rand((bsz, num_anchors), generator=generator, dtype=torch.float64)
    supervised = ids >= 0
    rows = torch.arange(bsz)[:, None].expand_as(ids)
    boost = torch.full(ids.shape, _SUPERVISED_KEY, dtype=torch.float64)
    rank_key = torch.zeros(ids.shape, dtype=torch.float64)  # ties keep column order (stable sort)
    if target_scores is not None:
        y = torch.where(supervised, target_scores.double(), torch.zeros((), dtype=torch.float64))
        boost = torch.where(y > 0, _POSITIVE_KEY, _SUPERVISED_KEY)
        best = torch.argmax(torch.where(supervised, y, -1.0), dim=1)
        teacher = torch.zeros(ids.shape, dtype=torch.bool)
        teacher[torch.arange(bsz), best] = (y.gather(1, best[:, None])[:, 0] > 0)
        boost = torch.where(teacher, _TEACHER_KEY, boost)
        rank_key = boost * 4.0 + y.clamp(max=1.0)  # teacher, positives by y, supervised zeros
    kept = supervised
    if width < num_anchors:
        room = width - min(int(num_negatives), width // 2)  # supervised places
        order = torch.argsort(torch.where(supervised, rank_key, -torch.inf), dim=1, descending=True, stable=True)
        rank = torch.empty_like(order).scatter_(1, order, torch.arange(ids.shape[1]).expand(ids.shape).contiguous())
        kept = supervised & (rank < room)
    key[rows[kept], ids[kept]] += boost[kept]
    return torch.argsort(key, dim=1, descending=True, stable=True)[:, :width]


def dense_candidate_targets(candidates: torch.Tensor, target_ids: torch.Tensor, target_scores: torch.Tensor,
                            num_anchors: int) -> torch.Tensor:
    """y over the candidates (B, C) from sparse targets (B, T) (-1 padded); 0 for unsupervised."""
    bsz = target_ids.shape[0]
    dense = torch.zeros((bsz, num_anchors + 1), dtype=torch.float32)  # column K catches the padding
    ids = torch.where(target_ids >= 0, target_ids.long(), num_anchors)
    dense.scatter_(1, ids, target_scores.float())
    return dense[:, :num_anchors].gather(1, candidates)


def der_loss(logits_stored: torch.Tensor, stored_response: torch.Tensor, mask: torch.Tensor,
             eps_d: float = 1.0) -> torch.Tensor:
    """L_DER of METHOD.md §6 per memory sample (B,).

    logits_stored o_θ(x) (B, M): the policy's logits at the M stored anchors; stored_response
    u_x (B, M): the stored response at the same anchors (ours, as dark-experience replay: the
    policy's own logits when the sample entered the memory; the code: the retrieved scores over
    the <= 256 stored anchors); mask (B, M) True for real stored dimensions (padding False).
    A policy that reproduces u_x (up to a constant shift) has L = 0.
      p = softmax(u_x / eps_d), q = softmax(o_θ / eps_d), both over the masked dimensions
      L = KL(p || q) = sum_i p_i (log p_i - log q_i)
    A row with no stored dimension has loss 0; leave it out of a mean with `mask.any(1)`.
    """
    mask = mask.bool()
    log_q = torch.log_softmax((logits_stored / eps_d).masked_fill(~mask, _MASKED_LOGIT), dim=1)  # (B, M)
    u = stored_response.to(logits_stored.dtype)
    log_p = torch.log_softmax((u / eps_d).masked_fill(~mask, _MASKED_LOGIT), dim=1)
    kl = torch.where(mask, log_p.exp() * (log_p - log_q), torch.zeros((), dtype=log_q.dtype)).sum(dim=1)
    return torch.where(mask.any(dim=1), kl, torch.zeros((), dtype=log_q.dtype))


def lpl_objective(loss_new: torch.Tensor, loss_replay: torch.Tensor, loss_der: torch.Tensor,
                  loss_expert: torch.Tensor, lambda_rep: float = 1.0, lambda_der: float = 0.25,
                  lambda_e: float = 0.25, loss_expert_der: torch.Tensor | float = 0.0,
                  lambda_expert_der: float = 0.0) -> torch.Tensor:
    """METHOD.md §6: L = E_D L_AS + λ_rep E_M L_AS + λ_DER E_M L_DER + λ_E E_DE L_AS, from the four
    batch means (scalars; a term that is switched off or has no sample is passed as 0). Ours, off
    by default: + λ_ED E_DE L_DER against the round's starting policy (`LPLConfig.lambda_expert_der`)."""
    return (loss_new + lambda_rep * loss_replay + lambda_der * loss_der + lambda_e * loss_expert
            + lambda_expert_der * loss_expert_der)
