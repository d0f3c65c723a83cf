"""The replay memory update after a round's training (METHOD.md §6, "Memory update").

Plain functions, each one rule of METHOD.md §6:

  utility                    u(x) = sum_g w_g [g in reasons] + w_s(class) + w_ttc [1 - TTC/tau_ttc]_+
                                    + w_q [1 - y*/tau_q]_+
  minmax                     N, min-max over the pool
  priority                   rho = alpha N(h) + beta N(u)
  primary_reason             failure > risk > conflict
  bucket_key                 (scenario type, state class, primary reason)
  pool_difficulty            h(x) for every pool sample (measured, or carried over)
  bucket_balanced_selection  capacity split evenly over the buckets, unused quota redistributed
  update_memory              M_{r+1} from M_r and D_r: pool, h, u, rho, buckets, selection

What we do where METHOD.md leaves room (each also said where it happens):
- Pool P = Unique(M_r ∪ D_r) by sample id; a new sample whose id is already in memory
  replaces the old row (its target is the fresh one).
- h(x) of a new sample is its mean L_AS this round (the train stage's ``sample_losses``); a
  new sample training never reached (a step or time budget stopped the round first) gets the
  mean h of the new samples it did reach (0 if none). A memory sample replayed this round gets
  its mean L_AS too (``revisited``); one not replayed gets its stored priority, as METHOD.md
  says (``carry_over = "priority"``; ``"difficulty"`` carries the stored h instead).
- A missing TTC (nothing on course) or y* adds nothing to u(x).
- N of a constant is 0 for every sample (it orders nothing).
- Inside a bucket: highest priority first, ties by pool order (memory before new, each in
  its stored order). The remainder of an even split goes one slot each to the buckets whose
  sample after the even share has the highest priority (the best samples it can add).
- The stored response u_x (DER, METHOD.md §6 "ours") is the policy's own logits at the
  sample's stored anchors when it enters the memory: the train stage's ``responses`` of the
  round's trained policy, kept unchanged while the sample stays (``response_logits``; NULL
  when none was recorded: no DER term for it). ``memory_response(table, "scores")`` gives the
  code's alternative, the retrieved scores (target_ids / target_scores), for the ablation.

Pure functions, no Prefect: the resumable task is `memory_stage.memory_update_task`.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal, Mapping, Sequence

import numpy as np
import pyarrow as pa

from r2lpl import configs
from r2lpl.model import samples as samples_lib
from r2lpl.storage import schemas

REASON_ORDER = schemas.REASONS  # failure > risk > conflict
NO_REASON = "none"  # primary reason of a sample with no reason (not expected from mining)


@configs.stage_config
class MemoryConfig:
    """METHOD.md §6 memory numbers (code) as defaults."""
    label: ClassVar[str] = "memory"

    capacity: Annotated[int, configs.field("C: samples the memory keeps", ge=1)] = 4096
    w_failure: Annotated[float, configs.field("w_F: utility of a failure reason")] = 1.0
    w_risk: Annotated[float, configs.field("w_R: utility of a risk reason")] = 0.8
    w_conflict: Annotated[float, configs.field("w_C: utility of a conflict reason")] = 0.6
    w_near: Annotated[float, configs.field("w_s(near): utility of a near state")] = 0.0
    w_recoverable: Annotated[float, configs.field("w_s(recoverable)")] = 0.2
    w_far: Annotated[float, configs.field("w_s(far)")] = 0.3
    w_ttc: Annotated[float, configs.field("w_ttc on [1 - TTC / tau_ttc]_+")] = 0.4
    tau_ttc_s: Annotated[float, configs.field("[s] tau_ttc", gt=0.0)] = 1.0
    w_q: Annotated[float, configs.field("w_q on [1 - y* / tau_q]_+")] = 0.3
    tau_q: Annotated[float, configs.field("tau_q", gt=0.0)] = 0.15
    alpha: Annotated[float, configs.field("alpha on N(h) in the priority")] = 1.0
    beta: Annotated[float, configs.field("beta on N(u) in the priority")] = 1.0
    carry_over: Annotated[Literal["priority", "difficulty"], configs.field(
        "h of an old sample not revisited: its stored priority (METHOD.md) | its stored difficulty")] = "priority"

    def reason_weight(self, reason: str) -> float:
        return {"failure": self.w_failure, "risk": self.w_risk, "conflict": self.w_conflict}[reason]

    def class_weight(self, state_class: str) -> float:
        try:
            return {"near": self.w_near, "recoverable": self.w_recoverable, "far": self.w_far}[state_class]
        except KeyError:
            raise ValueError(f"state class {state_class!r}: expected one of {schemas.STATE_CLASSES}") from None


# ----------------------------------------------------------------------------- ids


def sample_id(run: str, round_: int, scenario_id: str, step: int) -> str:
    """The stable id '<run>/<round>/<scenario_id>/<step>' of a mined state (targets, memory and
    sample_losses tables)."""
    return f"{run}/{int(round_)}/{scenario_id}/{int(step)}"


def expert_sample_id(scenario_id: str, step: int) -> str:
    """The id of an expert-state sample in ``sample_losses`` ('expert/<scenario_id>/<step>')."""
    return f"expert/{scenario_id}/{int(step)}"


# ----------------------------------------------------------------------------- the rules


def utility(reasons: Sequence[Sequence[str]], state_class: Sequence[str], min_ttc_s: Sequence[float | None],
            y_star: Sequence[float | None], cfg: MemoryConfig = MemoryConfig()) -> np.ndarray:
    """METHOD.md §6 u(x) (P,) = sum_g w_g [g in reasons(x)] + w_s(class) + w_ttc [1 - TTC/tau_ttc]_+
    + w_q [1 - y*/tau_q]_+; a missing (None / NaN) TTC or y* adds 0."""
    ttc = np.array([np.nan if v is None else v for v in min_ttc_s], dtype=np.float64)
    ys = np.array([np.nan if v is None else v for v in y_star], dtype=np.float64)
    u = np.array([sum(cfg.reason_weight(g) for g in set(r)) + cfg.class_weight(c)
                  for r, c in zip(reasons, state_class, strict=True)], dtype=np.float64)
    u += cfg.w_ttc * np.nan_to_num(np.maximum(0.0, 1.0 - ttc / cfg.tau_ttc_s), nan=0.0)
    u += cfg.w_q * np.nan_to_num(np.maximum(0.0, 1.0 - ys / cfg.tau_q), nan=0.0)
    return u.reshape(len(state_class))


def minmax(x: np.ndarray) -> np.ndarray:
    """METHOD.md §6 N: (x - min) / (max - min) over the pool; all zeros when x is constant."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x.copy()
    lo, hi = x.min(), x.max()
    return (x - lo) / (hi - lo) if hi - lo > 1e-12 else np.zeros_like(x)


def priority(h: np.ndarray, u: np.ndarray, cfg: MemoryConfig = MemoryConfig()) -> np.ndarray:
    """METHOD.md §6 rho = alpha N(h) + beta N(u), N min-max over the pool P."""
    return cfg.alpha * minmax(h) + cfg.beta * minmax(u)


def primary_reason(reasons: Sequence[str]) -> str:
    """METHOD.md §6 bucket key part: the highest reason by failure > risk > conflict
    ('none' for no reason)."""
    for g in REASON_ORDER:
        if g in reasons:
            return g
    unknown = sorted(set(reasons) - set(REASON_ORDER))
    if unknown:
        raise ValueError(f"unknown mining reason(s) {unknown}: expected a subset of {REASON_ORDER}")
    return NO_REASON


def bucket_key(scenario_type: str, state_class: str, reasons: Sequence[str]) -> str:
    """METHOD.md §6 bucket (scenario type, state class, primary reason) as '<type>|<class>|<reason>'."""
    return f"{scenario_type}|{state_class}|{primary_reason(reasons)}"


def bucket_balanced_selection(buckets: Sequence[str], priority_: np.ndarray, capacity: int) -> np.ndarray:
    """METHOD.md §6 bucket-balanced selection: indices of the kept pool samples, highest priority
    first (ties by index).

    If |P| <= capacity every sample is kept. Otherwise the capacity is split evenly over the
    non-empty buckets (the remainder one slot each to the buckets whose sample after the even
    share has the highest priority, ties by bucket name), each bucket fills its quota with its highest-priority
    samples, and the quota a bucket cannot use goes back to be split over the others, repeatedly,
    until the capacity is filled or the pool is exhausted.
    """
    prio = np.asarray(priority_, dtype=np.float64)
    num = len(prio)
    assert len(buckets) == num, "one bucket per pool sample"
    by_rank = np.lexsort((np.arange(num), -prio))  # highest priority first, ties by index
    if num <= capacity:
        return by_rank.astype(np.int64)
    groups: dict[str, list[int]] = {}
    for i in by_rank.tolist():
        groups.setdefault(str(buckets[i]), []).append(i)
    taken = {b: 0 for b in groups}
    remaining, active = int(capacity), sorted(groups)
    while remaining > 0 and active:
        share, extra = divmod(remaining, len(active))
        def next_after_share(b: str) -> float:  # the sample an extra slot would add to bucket b
            j = taken[b] + share
            return prio[groups[b][j]] if j < len(groups[b]) else -np.inf
        by_next = sorted(active, key=lambda b: (-next_after_share(b), b))
        for rank, b in enumerate(by_next):
            got = min(share + (rank < extra), len(groups[b]) - taken[b])
            taken[b] += got
            remaining -= got
        active = [b for b in active if taken[b] < len(groups[b])]
    kept = np.array([i for b in groups for i in groups[b][:taken[b]]], dtype=np.int64)
    return kept[np.lexsort((kept, -prio[kept]))]


def pool_difficulty(is_new: np.ndarray, measured: np.ndarray, stored_priority: np.ndarray,
                    stored_difficulty: np.ndarray, cfg: MemoryConfig = MemoryConfig()) -> np.ndarray:
    """METHOD.md §6 h(x) over the pool (P,): the mean L_AS measured this round (``measured``,
    NaN where training did not see the sample); for an unseen new sample the mean measured h of
    the new samples (0 if none was seen); for an old sample not revisited its stored priority
    (``carry_over = "priority"``, METHOD.md) or stored difficulty."""
    is_new = np.asarray(is_new, bool)
    measured = np.asarray(measured, np.float64)
    seen = np.isfinite(measured)
    new_seen = measured[is_new & seen]
    fill_new = float(new_seen.mean()) if len(new_seen) else 0.0
    carried = stored_priority if cfg.carry_over == "priority" else stored_difficulty
    return np.where(seen, measured, np.where(is_new, fill_new, np.asarray(carried, np.float64)))


# ----------------------------------------------------------------------------- the update

# Columns a pool row carries from the targets (new) or memory (old) table.
CARRIED = ("sample_id", "scenario_id", "scenario_type", "step", "reasons", "state_class", "min_ttc_s",
            "target_ids", "target_scores", "best_score")


def update_memory(previous: tuple[pa.Table, samples_lib.SampleSet] | None,
                  new: tuple[pa.Table, samples_lib.SampleSet], difficulty: Mapping[str, float], round_: int,
                  cfg: MemoryConfig = MemoryConfig(), samples_path: str | None = None,
                  responses: Mapping[str, Sequence[float]] | None = None
                  ) -> tuple[pa.Table, samples_lib.SampleSet]:
    """METHOD.md §6 memory update: M_{r+1} from M_r = ``previous`` (memory table, its SampleSet:
    table row i <-> sample row sample_index) and D_r = ``new`` (targets rows with the columns
    of CARRIED, row i <-> sample row i; discarded frames already left out), given the h(x)
    measured in round ``round_``'s training (``difficulty`` by sample id) and the trained
    policy's logits at each new sample's target_ids (``responses`` by sample id: DER's stored
    response; an old row keeps the one it entered with).

    Returns (the ``memory`` table, schema order, row i <-> row i of the memory SampleSet, with
    sample_path = ``samples_path`` and sample_index = i; the memory SampleSet), highest
    priority first.
    """
    new_table, new_samples = new
    if new_table.num_rows != new_samples.size:
        raise ValueError(f"memory update: {new_table.num_rows} target rows but {new_samples.size} samples")
    new_rows = new_table.select(list(CARRIED)).to_pylist()
    new_ids = {r["sample_id"] for r in new_rows}
    if len(new_ids) != len(new_rows):
        raise ValueError("memory update: the round's targets repeat a sample_id; ids must be unique")
    old_rows: list[dict] = []
    parts: list[samples_lib.SampleSet] = []
    if previous is not None and previous[0].num_rows:
        old_table, old_samples = previous
        rows = old_table.to_pylist()
        keep = [r for r in rows if r["sample_id"] not in new_ids]  # P = Unique(M_r ∪ D_r): D_r wins
        old_rows = keep
        parts.append(old_samples.take(np.array([r["sample_index"] for r in keep], np.int64)))
    parts.append(new_samples)
    responses = responses or {}
    pool_rows = old_rows + [dict(r, source_round=int(round_), difficulty=np.nan, priority=np.nan,
                                 response_logits=_response_of(r, responses.get(r["sample_id"])))
                            for r in new_rows]
    pool_samples = samples_lib.SampleSet.concat(parts)
    is_new = np.r_[np.zeros(len(old_rows), bool), np.ones(len(new_rows), bool)]

    ids = [r["sample_id"] for r in pool_rows]
    measured = np.array([difficulty.get(i, np.nan) for i in ids], np.float64)
    stored_prio = np.array([r["priority"] for r in pool_rows], np.float64)
    stored_h = np.array([r["difficulty"] for r in pool_rows], np.float64)
    h = pool_difficulty(is_new, measured, stored_prio, stored_h, cfg)
    u = utility([r["reasons"] or [] for r in pool_rows], [r["state_class"] for r in pool_rows],
                [r["min_ttc_s"] for r in pool_rows], [r["best_score"] for r in pool_rows], cfg)
    rho = priority(h, u, cfg)
    buckets = [bucket_key(r["scenario_type"], r["state_class"], r["reasons"] or []) for r in pool_rows]
    kept = bucket_balanced_selection(buckets, rho, cfg.capacity)

    out_rows = []
    for j, i in enumerate(kept.tolist()):
        r = pool_rows[i]
        out_rows.append({
            **{k: r[k] for k in CARRIED}, "source_round": int(r["source_round"]),
            "response_logits": r.get("response_logits"),
            "sample_path": samples_path, "sample_index": j, "primary_reason": primary_reason(r["reasons"] or []),
            "difficulty": float(h[i]), "revisited": bool(np.isfinite(measured[i])), "utility": float(u[i]),
            "priority": float(rho[i]), "bucket": buckets[i]})
    schema = schemas.SCHEMAS["memory"]
    table = pa.Table.from_pylist(out_rows, schema=schema) if out_rows else schema.empty_table()
    return schemas.conform("memory", table), pool_samples.take(kept)


def _response_of(row: Mapping, logits: Sequence[float] | None) -> list[float] | None:
    """The stored logits of a new row, checked to lie over its target_ids."""
    if logits is None:
        return None
    if len(logits) != len(row["target_ids"]):
        raise ValueError(f"memory update: sample {row['sample_id']}: {len(logits)} response logits for "
                         f"{len(row['target_ids'])} target anchors (responses and targets disagree)")
    return [float(v) for v in logits]


def memory_response(table: pa.Table, der_target: str = "logits") -> tuple[np.ndarray, np.ndarray]:
    """u_x of each memory row as (S, W) int64 ids -1 padded and float32 values, rows ordered by
    sample_index: ``der_target`` "logits" the stored policy logits at target_ids (a row without
    them gets no stored dimension: ids all -1, so no DER term), "scores" the retrieved scores
    (the code's stored response)."""
    if der_target not in ("logits", "scores"):
        raise ValueError(f"memory response: der_target {der_target!r}: choose logits or scores")
    order = np.argsort(np.asarray(table.column("sample_index").to_numpy(zero_copy_only=False)), kind="stable")
    ids = table.column("target_ids").to_pylist()
    if der_target == "scores":
        values = table.column("target_scores").to_pylist()
    else:
        values = (table.column("response_logits").to_pylist() if "response_logits" in table.column_names
                  else [None] * len(ids))
    width = max([len(x) for x in ids] + [1])
    out_ids = np.full((len(ids), width), -1, np.int64)
    out_val = np.zeros((len(ids), width), np.float32)
    for row, i in enumerate(order.tolist()):
        if values[i] is None:
            continue
        out_ids[row, :len(ids[i])] = ids[i]
        out_val[row, :len(values[i])] = values[i]
    return out_ids, out_val


__all__ = ["MemoryConfig", "utility", "minmax", "priority", "primary_reason", "bucket_key",
           "bucket_balanced_selection", "pool_difficulty", "update_memory", "memory_response", "sample_id",
           "expert_sample_id"]
