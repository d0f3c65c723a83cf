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

The thin stage `memory_update_task` (bottom) reads the previous memory, the round's targets
and the train stage's sample losses, and writes ``memory/memory.parquet`` (the ``memory``
table) and ``memory/samples.npz`` (the memory's SampleSet; table row i is sample row i).
"""

from __future__ import annotations

import dataclasses
import posixpath
import re
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl.model import samples as samples_lib
from r2lpl.storage import schemas
from r2lpl.tasks import common

if TYPE_CHECKING:
    from r2lpl.pipeline import config as config_lib

REASON_ORDER = schemas.REASONS  # failure > risk > conflict
NO_REASON = "none"  # primary reason of a sample with no reason (not expected from mining)
CARRY_OVER = ("priority", "difficulty")


@dataclasses.dataclass(frozen=True)
class MemoryConfig:
    """METHOD.md §6 memory numbers (code) as defaults."""

    capacity: int = 4096  # C
    w_failure: float = 1.0  # w_F
    w_risk: float = 0.8  # w_R
    w_conflict: float = 0.6  # w_C
    w_near: float = 0.0  # w_s(near)
    w_recoverable: float = 0.2  # w_s(recoverable)
    w_far: float = 0.3  # w_s(far)
    w_ttc: float = 0.4
    tau_ttc_s: float = 1.0  # [s]
    w_q: float = 0.3
    tau_q: float = 0.15
    alpha: float = 1.0  # on N(h)
    beta: float = 1.0  # on N(u)
    carry_over: str = "priority"  # h of an old sample not revisited: its stored priority (METHOD.md) | difficulty

    def __post_init__(self) -> None:
        if self.capacity < 1:
            raise ValueError(f"memory config: capacity must be at least 1, got {self.capacity}")
        if self.tau_ttc_s <= 0 or self.tau_q <= 0:
            raise ValueError(f"memory config: tau_ttc_s and tau_q must be > 0, got {self.tau_ttc_s}, {self.tau_q}")
        if self.carry_over not in CARRY_OVER:
            raise ValueError(f"memory config: carry_over {self.carry_over!r}: choose one of {CARRY_OVER}")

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
_CARRIED = ("sample_id", "scenario_id", "scenario_type", "step", "reasons", "state_class", "min_ttc_s",
            "target_ids", "target_scores", "best_score")


def update_memory(previous: tuple[pa.Table, samples_lib.SampleSet] | None,
                  new: tuple[pa.Table, samples_lib.SampleSet], difficulty: Mapping[str, float], round_: int,
                  cfg: MemoryConfig = MemoryConfig(), samples_path: str | None = None,
                  responses: Mapping[str, Sequence[float]] | None = None
                  ) -> tuple[pa.Table, samples_lib.SampleSet]:
    """METHOD.md §6 memory update: M_{r+1} from M_r = ``previous`` (memory table, its SampleSet:
    table row i <-> sample row sample_index) and D_r = ``new`` (targets rows with the columns
    of _CARRIED, row i <-> sample row i; discarded frames already left out), given the h(x)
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
    new_rows = new_table.select(list(_CARRIED)).to_pylist()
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
            **{k: r[k] for k in _CARRIED}, "source_round": int(r["source_round"]),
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


def measured_responses(root: str, train: common.StageResult) -> dict[str, list[float]]:
    """The trained policy's logits at each new sample's target_ids, by sample id (the train
    stage's ``responses``; empty when it wrote none: a round that did not train)."""
    st, _ = common.open_store(str(root))
    refs = [f for f in train.files if posixpath.basename(f.rel_path) == "responses.parquet"]
    if not refs:
        return {}
    t = pq.read_table(st.abspath(refs[0].rel_path), columns=["sample_id", "response_logits"])
    return dict(zip(t.column("sample_id").to_pylist(), t.column("response_logits").to_pylist()))


# ============================================================================= the stage

STAGE = "memory"
_TARGETS_FILE = re.compile(r"^targets(-[^/]*)?\.parquet$")
_LOSSES_FILE = re.compile(r"^sample_losses(-[^/]*)?\.parquet$")
TRAIN_LOSS_SOURCES = ("new", "memory")  # sample_losses rows that measure h(x)


def memory_config(section: "config_lib.MemoryConfig | Mapping | None") -> MemoryConfig:
    """MemoryConfig from the run config's ``memory`` section (its fields of the same names)."""
    if section is None:
        return MemoryConfig()
    values = section.key_section() if hasattr(section, "key_section") else dict(section)
    names = {f.name for f in dataclasses.fields(MemoryConfig)}
    return MemoryConfig(**{k: v for k, v in values.items() if k in names})


def _section_dict(section) -> dict:
    if section is None:
        return {}
    return section.key_section() if hasattr(section, "key_section") else dict(section)


def memory_refs(memory: "common.StageResult | Sequence[common.ArtifactRef]"
                ) -> tuple[common.ArtifactRef, common.ArtifactRef]:
    """(memory table, memory samples) of a memory stage result (or its two refs)."""
    files = memory.files if isinstance(memory, common.StageResult) else tuple(memory)
    table = [f for f in files if f.rel_path.endswith("/memory.parquet")]
    npz = [f for f in files if f.rel_path.endswith("/samples.npz")]
    if len(table) != 1 or len(npz) != 1:
        raise ValueError(f"memory artifacts {[f.rel_path for f in files]}: expected one memory.parquet and one "
                         "samples.npz (the files of memory_update_task)")
    return table[0], npz[0]


def load_memory(root: str, memory) -> tuple[pa.Table, samples_lib.SampleSet]:
    """The memory table and its SampleSet from a memory stage result (or its refs)."""
    st, _ = common.open_store(str(root))
    table_ref, npz_ref = memory_refs(memory)
    table = pq.read_table(st.abspath(table_ref.rel_path))
    table = table.take(pa.array(np.argsort(table.column("sample_index").to_numpy(), kind="stable")))
    return table, samples_lib.SampleSet.load(st.abspath(npz_ref.rel_path))


def targets_tables(results: Sequence[common.StageResult]) -> list[common.ArtifactRef]:
    """The ``targets`` parquet files of the retrieve stage results."""
    out = [f for res in results for f in res.files if _TARGETS_FILE.match(posixpath.basename(f.rel_path))]
    if results and not out:
        raise ValueError(f"retrieve results {[r.stage for r in results]}: no targets*.parquet among their files")
    return out


def load_new_targets(root: str, run: str, round_: int, results: Sequence[common.StageResult]
                     ) -> tuple[pa.Table, samples_lib.SampleSet | None]:
    """D_r: the retrieved (not discarded) target rows of the round and their samples (row i <->
    row i), loaded through each row's sample_path / sample_index; sample_id set to `sample_id`
    of (run, round, scenario_id, step), the id the train stage measured h(x) under."""
    st, _ = common.open_store(str(root))
    tables = [pq.read_table(st.abspath(ref.rel_path)) for ref in targets_tables(results)]
    tables = [t for t in tables if t.num_rows]
    if not tables:
        return pa.table({k: [] for k in _CARRIED}), _empty_like(st, results)
    keep_cols = list(_CARRIED) + ["sample_path", "sample_index", "discarded"]
    table = pa.concat_tables([t.select(keep_cols).cast(tables[0].select(keep_cols).schema) for t in tables])
    rows = [r for r in table.to_pylist() if not r["discarded"] and r["sample_path"] is not None]
    by_path: dict[str, list[dict]] = {}
    for r in rows:
        by_path.setdefault(r["sample_path"], []).append(r)
    parts, ordered = [], []
    for path, group in by_path.items():
        parts.append(samples_lib.SampleSet.load(st.abspath(path)).take(np.array([r["sample_index"] for r in group])))
        ordered += group
    log = common.logger()
    for r in ordered:
        canonical = sample_id(run, round_, r["scenario_id"], r["step"])
        if r["sample_id"] != canonical:
            log.warning("memory: target %s renamed %s (ids are run/round/scenario/step)", r["sample_id"], canonical)
            r["sample_id"] = canonical
    if not ordered:
        return pa.table({k: [] for k in _CARRIED}), _empty_like(st, results)
    return pa.Table.from_pylist([{k: r[k] for k in _CARRIED} for r in ordered]), samples_lib.SampleSet.concat(parts)


def _empty_like(st, results: Sequence[common.StageResult]) -> samples_lib.SampleSet | None:
    """No sample of a retrieve shard: an empty SampleSet shaped like the shards' (None without one)."""
    npz = [f for res in results for f in res.files if f.rel_path.endswith(".npz")]
    return samples_lib.SampleSet.load(st.abspath(npz[0].rel_path)).take(slice(0, 0)) if npz else None


def measured_difficulty(root: str, train: common.StageResult) -> dict[str, float]:
    """h(x) by sample id from the train stage's sample_losses: the mean over the round's epoch
    rows of loss_as (new and memory samples)."""
    st, _ = common.open_store(str(root))
    refs = [f for f in train.files if _LOSSES_FILE.match(posixpath.basename(f.rel_path))]
    if not refs:
        raise ValueError(f"train result {train.stage}: no sample_losses.parquet among its files")
    t = pa.concat_tables([pq.read_table(st.abspath(r.rel_path), columns=["sample_id", "source", "loss_as"])
                          for r in refs])
    keep = np.isin(np.asarray(t.column("source").to_pylist(), dtype=object), TRAIN_LOSS_SOURCES)
    t = t.filter(pa.array(keep))
    if not t.num_rows:
        return {}
    agg = t.group_by("sample_id").aggregate([("loss_as", "mean")])
    return dict(zip(agg.column("sample_id").to_pylist(), agg.column("loss_as_mean").to_pylist()))


def update_memory_stage(root: str, run: str, round_: int, previous: common.StageResult | None,
                        targets: Sequence[common.StageResult], train: common.StageResult,
                        cfg_section) -> common.StageResult:
    """The resumable ``memory`` stage of round ``round_``: M_{r+1} (METHOD.md §6) →
    ``<run>/round=<r>/memory/memory.parquet`` + ``samples.npz``. Keyed on the config section,
    the previous memory's files, the round's targets files and the train stage's sample losses
    (not its checkpoint: the memory does not depend on the weights)."""
    st, cat = common.open_store(str(root))
    cfg = memory_config(cfg_section)
    prev_files = list(memory_refs(previous)) if previous is not None else []
    target_files = [f for res in targets for f in res.files]
    loss_files = [f for f in train.files if _LOSSES_FILE.match(posixpath.basename(f.rel_path))
                  or posixpath.basename(f.rel_path) == "responses.parquet"]
    inputs = [f.sha256 for f in (*prev_files, *target_files, *loss_files)]

    def compute(key: str) -> list[common.ArtifactRef]:
        prev = load_memory(root, previous) if previous is not None else None
        new_table, new_samples = load_new_targets(root, run, round_, targets)
        if new_table.num_rows == 0:  # nothing retrieved this round: the memory carries over
            if prev is None and new_samples is None:
                raise ValueError(f"memory update of round {round_}: no retrieved targets, no sample file and no "
                                 "previous memory to build a memory from")
            new_table = (prev[0] if prev is not None else schemas.empty("memory")).select(list(_CARRIED)).slice(0, 0)
            new_samples = new_samples if new_samples is not None else prev[1].take(slice(0, 0))
        rel_table = st.artifact_path(run, round_, STAGE, "memory")
        rel_npz = st.artifact_path(run, round_, STAGE, "samples", ext="npz")
        table, mem_samples = update_memory(prev, (new_table, new_samples), measured_difficulty(root, train),
                                           round_, cfg, samples_path=rel_npz,
                                           responses=measured_responses(root, train))
        mem_samples.save(st.abspath(rel_npz))  # atomic
        out = [common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="samples",
                               file=common.file_of(st, rel_npz, mem_samples.size), key=key, fmt="npz"),
               common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="memory",
                               file=st.write_parquet(rel_table, table), key=key)]
        common.logger().info("memory round %d: %d kept of a pool of %d new + %d old (capacity %d), %d buckets",
                             round_, table.num_rows, new_samples.size, 0 if prev is None else prev[1].size,
                             cfg.capacity, len(set(table.column("bucket").to_pylist())))
        return out

    return common.run_stage(root, run=run, round_=round_, stage=STAGE, section=_section_dict(cfg_section),
                            inputs=inputs, compute=compute)


@task(name="memory-update", cache_policy=NO_CACHE)
def memory_update_task(root: str, run: str, round_: int, previous: common.StageResult | None,
                       targets: list[common.StageResult], train: common.StageResult,
                       cfg_section: "config_lib.MemoryConfig") -> common.StageResult:
    """METHOD.md §6 memory update after round ``round_``'s training → M_{r+1}."""
    return update_memory_stage(root, run, round_, previous, targets, train, cfg_section)


__all__ = ["MemoryConfig", "utility", "minmax", "priority", "primary_reason", "bucket_key",
           "bucket_balanced_selection", "pool_difficulty", "update_memory", "memory_response", "sample_id",
           "expert_sample_id", "load_memory", "memory_update_task", "update_memory_stage"]
