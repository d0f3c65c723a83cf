"""Stage `train` of a ROCL round r >= 1: π_{r-1} → π_r by lifelong policy learning (METHOD.md §6).

A thin wrapper over `model.lpl.train_round`: load the round's input checkpoint, the new
samples D_r (the retrieve stage's sample files), the replay memory M_r with its stored
responses (the previous memory stage's table + samples) and the expert-state samples the
expert mix is drawn from; train; write

- ``<run>/round=<r>/train/checkpoint.pt`` (model.checkpoint format; meta: the LPL config, the
  round's figures and loss history), and
- ``<run>/round=<r>/train/sample_losses.parquet`` (the ``sample_losses`` table: L_AS per sample
  per epoch, what the memory stage's h(x) averages).

Sample ids: new samples `memory.sample_id` (run, round, scenario, step); memory samples the id
stored in the memory table; expert samples `memory.expert_sample_id`. Round r's training
seeds with ``seed + r`` so rounds draw different shuffles and negatives.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Sequence

import numpy as np
import pyarrow as pa
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.storage import schemas
from r2lpl.tasks import common
from r2lpl.tasks import memory as memory_task
from r2lpl.tasks import memory_stage

if TYPE_CHECKING:
    from r2lpl.model import lpl

STAGE = "train"


def _load_samples(st, refs: Sequence[common.ArtifactRef]):
    from r2lpl.model import samples

    parts = [samples.SampleSet.load(st.abspath(r.rel_path)) for r in refs]
    parts = [p for p in parts if p.size]
    return samples.SampleSet.concat(parts) if parts else None


def sample_losses_table(result, new_ids: Sequence[str], memory_ids: Sequence[str], expert_ids: Sequence[str]
                        ) -> pa.Table:
    """The ``sample_losses`` table of a round's training (lpl.RoundTrainResult.sample_losses)."""
    sl = result.sample_losses
    id_of = {"new": new_ids, "memory": memory_ids, "expert": expert_ids}
    ids = [id_of[s][int(i)] for s, i in zip(sl.source.tolist(), sl.index.tolist())]
    der = [None if not np.isfinite(v) else float(v) for v in sl.loss_der.tolist()]
    table = pa.table({"sample_id": ids, "source": sl.source.tolist(), "epoch": sl.epoch.astype(np.int32),
                      "loss_as": sl.loss_as.astype(np.float64), "loss_der": pa.array(der, pa.float64())})
    return schemas.conform("sample_losses", table)


def train_policy(root: str, run: str, round_: int, checkpoint: common.ArtifactRef,
                 targets: Sequence[common.ArtifactRef], memory, expert: common.ArtifactRef | None,
                 cfg: "lpl.LPLConfig") -> common.StageResult:
    """The resumable ``train`` stage of round ``round_`` (see the module docstring).

    checkpoint: π_{r-1}; targets: the round's sample files (.npz, model.samples); memory: the
    previous `memory_stage.memory_update_task` result (or its two refs), None in round 1 or without
    memory; expert: an expert-state sample file, None for no expert mix; cfg: the run config's
    ``lpl`` section (round r trains with `LPLConfig.for_round`).
    """
    from r2lpl.model import checkpoint as checkpoint_lib
    from r2lpl.model import lpl

    st, cat = common.open_store(str(root))
    section = configs.key_section(cfg)
    cfg = cfg.for_round(round_)
    memory_files = list(memory_stage.memory_refs(memory)) if memory is not None else []
    inputs = [checkpoint.sha256, *(t.sha256 for t in targets), *(f.sha256 for f in memory_files),
              *([expert.sha256] if expert is not None else [])]

    def compute(key: str) -> list[common.ArtifactRef]:
        model, library, meta = checkpoint_lib.load_checkpoint(st.abspath(checkpoint.rel_path))
        new = _load_samples(st, targets)
        new_ids = ([] if new is None else [memory_task.sample_id(run, round_, s, t)
                                           for s, t in zip(new.scenario_id.tolist(), new.step.tolist())])
        mem_samples, response, memory_ids = None, None, []
        if memory is not None and cfg.replay_on:
            table, mem_samples = memory_stage.load_memory(root, memory)
            response = lpl.StoredResponse(*memory_task.memory_response(table))
            memory_ids = table.column("sample_id").to_pylist()
        expert_set = _load_samples(st, [expert]) if expert is not None else None
        expert_ids = ([] if expert_set is None else
                      [memory_task.expert_sample_id(s, t) for s, t in zip(expert_set.scenario_id.tolist(),
                                                                          expert_set.step.tolist())])
        for name, s in (("targets", new), ("memory", mem_samples), ("expert", expert_set)):
            if s is not None and s.library_id and s.library_id != library.id:
                raise ValueError(f"train round {round_}: {name} samples use anchor library {s.library_id}, but "
                                 f"checkpoint {checkpoint.rel_path} was trained with {library.id}")
        if not cfg.expert_only and (new is None or not new.has_positive.any()):
            return _unchanged(st, cat, key, run, round_, checkpoint, model, library, cfg)
        steps = common.progress(0, "steps")

        def on_step(info: dict) -> None:
            steps.total = info["total_steps"]
            steps.update(info["step"], f"loss {info['loss']:.4f}")

        result = lpl.train_round(model, new, mem_samples, response, expert_set, cfg, on_progress=on_step)
        summary = result.summary()
        common.logger().info("train round %d: %d steps, %.1f epochs, %.0f samples/s, final loss %.4f", round_,
                             result.steps, result.epochs, result.samples_per_s, summary["final_loss"] or float("nan"))
        rel_ck = st.artifact_path(run, round_, STAGE, "checkpoint", ext="pt")
        # no clock values in the file: a recomputed checkpoint is byte-identical (resume keeps
        # every later stage's key); the timings go to the log
        timing = ("seconds", "samples_per_s", "steps_per_s")
        out_meta = {"stage": "lpl", "round": int(round_), "parent": checkpoint.rel_path,
                    "parent_sha256": checkpoint.sha256, "parent_stage": meta.get("stage"),
                    "lpl_config": dataclasses.asdict(cfg),
                    "result": {k: v for k, v in summary.items() if k not in timing},
                    "history": [{k: v for k, v in h.items() if k not in timing} for h in result.history]}
        checkpoint_lib.save_checkpoint(st.abspath(rel_ck), model, library, out_meta)  # atomic
        rel_losses = st.artifact_path(run, round_, STAGE, "sample_losses")
        losses_table = sample_losses_table(result, new_ids, memory_ids, expert_ids)
        return [common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="checkpoint",
                                file=common.file_of(st, rel_ck), key=key, fmt="pt"),
                common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="sample_losses",
                                file=st.write_parquet(rel_losses, losses_table), key=key)]

    return common.run_stage(root, run=run, round_=round_, stage=STAGE, section=section, inputs=inputs,
                            compute=compute)


def _unchanged(st, cat, key: str, run: str, round_: int, parent: common.ArtifactRef, model, library, cfg
               ) -> list[common.ArtifactRef]:
    """A round that retrieved no target has nothing to learn (the policy made no mistake that
    could be corrected): π_r = π_{r-1}, re-saved with this round's meta, and no sample losses."""
    from r2lpl.model import checkpoint as checkpoint_lib

    common.logger().warning("train round %d: no new sample with a positive target; the policy is kept as it was",
                            round_)
    rel_ck = st.artifact_path(run, round_, STAGE, "checkpoint", ext="pt")
    checkpoint_lib.save_checkpoint(st.abspath(rel_ck), model, library, {
        "stage": "lpl", "round": int(round_), "parent": parent.rel_path, "parent_sha256": parent.sha256,
        "lpl_config": dataclasses.asdict(cfg), "skipped": "no new targets", "result": {"steps": 0}, "history": []})
    rel_losses = st.artifact_path(run, round_, STAGE, "sample_losses")
    return [common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="checkpoint",
                            file=common.file_of(st, rel_ck), key=key, fmt="pt"),
            common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="sample_losses",
                            file=st.write_parquet(rel_losses, schemas.empty("sample_losses")), key=key)]


def samples_of(results: Sequence[common.StageResult]) -> list[common.ArtifactRef]:
    """The sample files (``samples*.npz``) among retrieve stage results: `train_task`'s targets."""
    return [f for res in results for f in res.files
            if f.rel_path.rsplit("/", 1)[-1].startswith("samples") and f.rel_path.endswith(".npz")]


@task(name="lpl-train", cache_policy=NO_CACHE)
def train_task(root: str, run: str, round_: int, checkpoint: common.ArtifactRef,
               targets: list[common.ArtifactRef], memory: "common.StageResult | None",
               expert: common.ArtifactRef | None, cfg: "lpl.LPLConfig") -> common.StageResult:
    """METHOD.md §6 training of round ``round_`` → train/checkpoint.pt + train/sample_losses.parquet."""
    return train_policy(root, run, round_, checkpoint, targets, memory, expert, cfg)


def checkpoint_of(result: common.StageResult) -> common.ArtifactRef:
    """The new policy's checkpoint among a train result's files."""
    return result.file("/checkpoint.pt")

