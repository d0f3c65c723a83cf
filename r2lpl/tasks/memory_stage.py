"""Stage `memory` as a resumable task (METHOD.md §6 memory update, the rules in `memory`): reads
the previous memory, the round's targets and the train stage's sample losses, and writes
``memory/memory.parquet`` (the ``memory`` table) and ``memory/samples.npz`` (the memory's
SampleSet; table row i is sample row i)."""

from __future__ import annotations

import posixpath
import re
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.model import samples as samples_lib
from r2lpl.storage import schemas
from r2lpl.tasks import common
from r2lpl.tasks import memory as memory_lib


STAGE = "memory"
_TARGETS_FILE = re.compile(r"^targets(-[^/]*)?\.parquet$")
_LOSSES_FILE = re.compile(r"^sample_losses(-[^/]*)?\.parquet$")
TRAIN_LOSS_SOURCES = ("new", "memory")  # sample_losses rows that measure h(x)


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
        return pa.table({k: [] for k in memory_lib.CARRIED}), _empty_like(st, results)
    keep_cols = list(memory_lib.CARRIED) + ["sample_path", "sample_index", "discarded"]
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
        canonical = memory_lib.sample_id(run, round_, r["scenario_id"], r["step"])
        if r["sample_id"] != canonical:
            log.warning("memory: target %s renamed %s (ids are run/round/scenario/step)", r["sample_id"], canonical)
            r["sample_id"] = canonical
    if not ordered:
        return pa.table({k: [] for k in memory_lib.CARRIED}), _empty_like(st, results)
    table = pa.Table.from_pylist([{k: r[k] for k in memory_lib.CARRIED} for r in ordered])
    return table, samples_lib.SampleSet.concat(parts)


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


def measured_responses(root: str, train: common.StageResult) -> dict[str, list[float]]:
    """The trained policy's logits at each new sample's target_ids, by sample id (the train
    stage's ``responses``; empty when it wrote none: a round that did not train)."""
    st, _ = common.open_store(str(root))
    refs = [f for f in train.files if posixpath.basename(f.rel_path) == "responses.parquet"]
    if not refs:
        return {}
    t = pq.read_table(st.abspath(refs[0].rel_path), columns=["sample_id", "response_logits"])
    return dict(zip(t.column("sample_id").to_pylist(), t.column("response_logits").to_pylist()))


def update_memory_stage(root: str, run: str, round_: int, previous: common.StageResult | None,
                        targets: Sequence[common.StageResult], train: common.StageResult,
                        cfg: memory_lib.MemoryConfig) -> common.StageResult:
    """The resumable ``memory`` stage of round ``round_``: M_{r+1} (METHOD.md §6) →
    ``<run>/round=<r>/memory/memory.parquet`` + ``samples.npz``. Keyed on the config section,
    the previous memory's files, the round's targets files and the train stage's sample losses
    (not its checkpoint: the memory does not depend on the weights)."""
    st, cat = common.open_store(str(root))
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
            new_table = (prev[0] if prev is not None else schemas.empty("memory")).select(list(memory_lib.CARRIED))
            new_table = new_table.slice(0, 0)
            new_samples = new_samples if new_samples is not None else prev[1].take(slice(0, 0))
        rel_table = st.artifact_path(run, round_, STAGE, "memory")
        rel_npz = st.artifact_path(run, round_, STAGE, "samples", ext="npz")
        table, mem_samples = memory_lib.update_memory(prev, (new_table, new_samples), measured_difficulty(root, train),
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

    return common.run_stage(root, run=run, round_=round_, stage=STAGE, section=configs.key_section(cfg),
                            inputs=inputs, compute=compute)


@task(name="memory-update", cache_policy=NO_CACHE)
def memory_update_task(root: str, run: str, round_: int, previous: common.StageResult | None,
                       targets: list[common.StageResult], train: common.StageResult,
                       cfg: memory_lib.MemoryConfig) -> common.StageResult:
    """METHOD.md §6 memory update after round ``round_``'s training → M_{r+1}."""
    return update_memory_stage(root, run, round_, previous, targets, train, cfg)
