"""Round diagnostics (ours, README "Rules of the rounds"): what shows a round collapsing before
its closed-loop scores do, computed where the data already is (the train stage holds the
policy before and after training).

- `policy_response`: the policy's logits over each sample's stored anchors — dark-experience
  replay's stored response u_x (METHOD.md §6), taken when a sample enters the memory;
- `pick_figures`: what the argmax over all K anchors is worth on a sample set: top-1 against
  the best-scored anchors (tie-aware), whether it is one of L_AS's positives (within the margin
  of y*: under a soft target over P, a pick anywhere in P is what the loss asks for, so top-1
  alone can fall while the loss is met), its score relative to y*, and how far it lies from the
  logged expert future;
- `mean_target_entropy`, `mean_response_entropy`: how flat q^Y (METHOD.md §3) and the DER
  targets softmax(u_x / ε_d) are (log |P| nats: uniform);
- `held_out_scenarios`: a deterministic share of a round's scenarios kept out of its training,
  so top-1 on their retrieved frames measures whether the correction generalises.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import torch

from r2lpl.model import losses
from r2lpl.model import samples as samples_lib

EVAL_BATCH = 64  # samples per forward


def _batches(size: int, batch: int):
    for lo in range(0, size, batch):
        yield torch.arange(lo, min(lo + batch, size))


@torch.no_grad()
def policy_response(model: torch.nn.Module, sample_set: samples_lib.SampleSet, batch: int = EVAL_BATCH
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(ids (S, T) int64 -1 padded, logits (S, T) float32 0 where padded): o_θ(x) at each sample's
    stored anchors (its target_ids), the DER stored response u_x (METHOD.md §6)."""
    ids = np.asarray(sample_set.target_ids, np.int64)
    out = np.zeros(ids.shape, np.float32)
    if sample_set.size == 0:
        return ids, out
    was_training = model.training
    model.eval()
    feats = sample_set.features.to_torch()
    tid = torch.from_numpy(ids)
    for idx in _batches(sample_set.size, batch):
        z = model(feats.take(idx), tid[idx].clamp(min=0))  # (B, T)
        out[idx.numpy()] = torch.where(tid[idx] >= 0, z, torch.zeros((), dtype=z.dtype)).float().numpy()
    model.train(was_training)
    return ids, out


@dataclasses.dataclass(frozen=True)
class PickFigures:
    """The policy's argmax over all K anchors on the samples with a positive (all None without one)."""

    top1: float | None = None  # share whose pick carries y* (any of tied best anchors counts)
    in_positives: float | None = None  # share whose pick is in P (`losses.loss_positives`, the margin)
    score_ratio: float | None = None  # mean y(pick) / y*; 0 where the pick is not a stored candidate
    pick_distance_m: float | None = None  # mean over the 20 poses of |pick - expert future| [m]


@torch.no_grad()
def pick_figures(model: torch.nn.Module, sample_set: samples_lib.SampleSet, positive_margin: float | None,
                 batch: int = EVAL_BATCH) -> PickFigures:
    """`PickFigures` of ``model`` on ``sample_set``: the argmax over all K anchors against the
    sample's stored candidates and scores (P as L_AS takes it with ``positive_margin``), and its
    distance from the logged expert future (both in the ego frame, `SampleSet.expert_future`)."""
    sample_set = sample_set.take(sample_set.has_positive)
    if sample_set.size == 0:
        return PickFigures()
    was_training = model.training
    model.eval()
    feats = sample_set.features.to_torch()
    ids = np.asarray(sample_set.target_ids, np.int64)
    valid = ids >= 0
    y = np.where(valid, sample_set.target_scores, 0.0).astype(np.float64)
    positive = losses.loss_positives(torch.from_numpy(y), torch.from_numpy(valid), positive_margin).numpy()
    best = np.where(positive, y, -np.inf).max(1)  # y* (> 0: every row has a positive)
    poses = model.anchor_poses.detach().double().numpy()  # (K, 20, 3)
    hits, in_p = np.zeros(sample_set.size, bool), np.zeros(sample_set.size, bool)
    ratio, dist = np.zeros(sample_set.size), np.zeros(sample_set.size)
    for idx in _batches(sample_set.size, batch):
        pick = model(feats.take(idx)).argmax(dim=1).numpy()  # (B,) over all K
        i = idx.numpy()
        is_pick = valid[i] & (ids[i] == pick[:, None])  # (B, C) the stored candidate the pick is, if any
        hits[i] = (is_pick & (y[i] >= best[i, None])).any(1)
        in_p[i] = (is_pick & positive[i]).any(1)
        ratio[i] = np.where(is_pick, y[i], 0.0).max(1) / best[i]
        d = poses[pick, :, :2] - sample_set.expert_future[i, :, :2]
        dist[i] = np.linalg.norm(d, axis=-1).mean(-1)
    model.train(was_training)
    return PickFigures(float(hits.mean()), float(in_p.mean()), float(ratio.mean()), float(dist.mean()))


def mean_target_entropy(sample_set: samples_lib.SampleSet, positive_margin: float | None
                        ) -> tuple[float | None, float | None]:
    """(mean entropy of q^Y [nats], median |P|) over the samples with a positive, P as L_AS
    takes it (`losses.loss_positives`); (None, None) without one."""
    ids = torch.from_numpy(np.asarray(sample_set.target_ids, np.int64))
    y = torch.from_numpy(np.asarray(sample_set.target_scores, np.float64))
    h = losses.target_entropy(y, ids >= 0, positive_margin).numpy()
    count = losses.loss_positives(y, ids >= 0, positive_margin).sum(1).numpy()
    keep = np.isfinite(h)
    return (float(h[keep].mean()), float(np.median(count[keep]))) if keep.any() else (None, None)


def mean_response_entropy(anchor_ids: np.ndarray, values: np.ndarray, eps_d: float) -> float | None:
    """Mean entropy [nats] of the DER target softmax(u_x / ε_d) over each row's stored anchors
    (METHOD.md §6); None without a row that has one."""
    mask = torch.from_numpy(np.asarray(anchor_ids) >= 0)
    h = losses.distribution_entropy(torch.from_numpy(np.asarray(values, np.float64)) / eps_d, mask).numpy()
    keep = np.isfinite(h)
    return float(h[keep].mean()) if keep.any() else None


def held_out_scenarios(scenario_ids, fraction: float, salt: str) -> np.ndarray:
    """(S,) bool, True for the scenarios held out of training: those whose sha256 of
    '<salt>/<scenario_id>' falls in the lowest ``fraction`` of the hash range. Deterministic,
    independent of order and of the other scenarios; a new salt (the round) draws a new share."""
    ids = [str(s) for s in np.asarray(scenario_ids).tolist()]
    if fraction <= 0.0:
        return np.zeros(len(ids), bool)
    u = np.array([int.from_bytes(hashlib.sha256(f"{salt}/{s}".encode()).digest()[:8], "big") / 2.0 ** 64
                  for s in ids])
    return u < fraction
