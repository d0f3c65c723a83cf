"""Stage `train` of a ROCL round r >= 1: π_{r-1} → π_r by lifelong policy learning (METHOD.md §6).

A thin wrapper over `model.lpl.train_round`: load the round's input checkpoint, the new
samples D_r (the retrieve stage's sample files), the replay memory M_r with its stored
responses (the previous memory stage's table + samples) and the expert-state samples the
expert mix is drawn from; train; write

- ``<run>/round=<r>/train/checkpoint.pt`` (model.checkpoint format; meta: the LPL config, the
  round's figures and loss history), and
- ``<run>/round=<r>/train/sample_losses.parquet`` (the ``sample_losses`` table: L_AS per sample
  per epoch, what the memory stage's h(x) averages),
- ``<run>/round=<r>/train/responses.parquet`` (the ``responses`` table: the trained policy's
  logits at every new sample's stored anchors, DER's u_x when the memory stage takes it in), and
- ``<run>/round=<r>/train/train_diagnostics.parquet`` (one row: the round diagnostics the
  policy before and after training gives, model.diagnostics; the catalog view
  ``round_diagnostics`` joins it with the round's targets).

A deterministic share of the round's scenarios (``holdout_fraction``, salted by the round) is
kept out of D_r: top-1 on their retrieved frames tells a correction that generalises from one
that is memorised. They still enter the memory.

Sample ids: new samples `memory.sample_id` (run, round, scenario, step); memory samples the id
stored in the memory table; expert samples `memory.expert_sample_id`. Round r's training
seeds with ``seed + r`` so rounds draw different shuffles and negatives.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Mapping, Sequence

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
                 cfg: "lpl.LPLConfig", base: common.ArtifactRef | None = None) -> common.StageResult:
    """The resumable ``train`` stage of round ``round_`` (see the module docstring).

    checkpoint: π_{r-1}; targets: the round's sample files (.npz, model.samples); memory: the
    previous `memory_stage.memory_update_task` result (or its two refs), None in round 1 or without
    memory; expert: an expert-state sample file, None for no expert mix; cfg: the run config's
    ``lpl`` section (round r trains with `LPLConfig.for_round`); base: π_0's checkpoint, read
    only where λ_ED holds the expert states to the base (`expert_der_reference = base`, round > 1).
    """
    from r2lpl.model import checkpoint as checkpoint_lib
    from r2lpl.model import lpl

    st, cat = common.open_store(str(root))
    section = configs.key_section(cfg)
    cfg = cfg.for_round(round_)
    memory_files = list(memory_stage.memory_refs(memory)) if memory is not None else []
    inputs = [checkpoint.sha256, *(t.sha256 for t in targets), *(f.sha256 for f in memory_files),
              *([expert.sha256] if expert is not None else [])]
    reference = _expert_reference(cfg, checkpoint, base)
    inputs += [reference.sha256] if reference is not None else []

    def compute(key: str) -> list[common.ArtifactRef]:
        model, library, meta = checkpoint_lib.load_checkpoint(st.abspath(checkpoint.rel_path))
        round_new = _load_samples(st, targets)
        new, held_out = split_held_out(round_new, cfg, round_)
        new_ids = ([] if new is None else [memory_task.sample_id(run, round_, s, t)
                                           for s, t in zip(new.scenario_id.tolist(), new.step.tolist())])
        mem_samples, response, memory_ids = None, None, []
        if memory is not None and cfg.replay_on:
            table, mem_samples = memory_stage.load_memory(root, memory)
            response = lpl.StoredResponse(*memory_task.memory_response(table, cfg.der_target))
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
        diag_sets = {"expert": expert_set, "train": new, "held_out": held_out}
        before = evaluate_sets(model, diag_sets, cfg)
        steps = common.progress(0, "steps")

        def on_step(info: dict) -> None:
            steps.total = info["total_steps"]
            steps.update(info["step"], f"loss {info['loss']:.4f}")

        reference_model = (None if reference is None else
                           checkpoint_lib.load_checkpoint(st.abspath(reference.rel_path), library)[0])
        result = lpl.train_round(model, new, mem_samples, response, expert_set, cfg, on_progress=on_step,
                                 expert_reference=reference_model)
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
        diag = diagnostics_row(before, evaluate_sets(model, diag_sets, cfg), round_new, new, held_out, response, cfg)
        refs = [common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="checkpoint",
                                file=common.file_of(st, rel_ck), key=key, fmt="pt"),
                common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name="sample_losses",
                                file=st.write_parquet(rel_losses, losses_table), key=key)]
        refs += _write_round_tables(st, cat, key, run, round_, model, round_new, diag, cfg)
        return sorted(refs, key=lambda r: r.rel_path)  # the order a cached result lists them in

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


# ----------------------------------------------------------------------------- round diagnostics


def split_held_out(round_new, cfg, round_: int):
    """(D_r to train on, the held-out samples or None): the samples of a deterministic
    ``holdout_fraction`` of the round's scenarios (`diagnostics.held_out_scenarios`, salted by
    the round, so every run of one round holds out the same scenarios). When that would leave
    nothing to learn, nothing is held out."""
    from r2lpl.model import diagnostics

    if round_new is None or cfg.expert_only:
        return round_new, None
    held = diagnostics.held_out_scenarios(round_new.scenario_id, cfg.holdout_fraction, f"round={int(round_)}")
    if not held.any() or not (round_new.has_positive & ~held).any():
        return round_new, None
    return round_new.take(~held), round_new.take(held)


def _diagnostic_subset(sample_set, cfg):
    """At most cfg.diagnostics_samples rows with a positive, the first of a seeded permutation."""
    if sample_set is None:
        return None
    pool = np.flatnonzero(sample_set.has_positive)
    pick = np.random.default_rng(cfg.seed + 104729).permutation(len(pool))[:cfg.diagnostics_samples]
    return sample_set.take(np.sort(pool[pick]))


def evaluate_sets(model, sets: Mapping, cfg) -> dict:
    """name -> `diagnostics.PickFigures` of the policy on each sample set (all None: no set)."""
    from r2lpl.model import diagnostics

    out = {}
    for name, sample_set in sets.items():
        sub = _diagnostic_subset(sample_set, cfg)
        out[name] = (diagnostics.pick_figures(model, sub, cfg.positive_margin) if sub is not None
                     else diagnostics.PickFigures())
    return out


def diagnostics_row(before: Mapping, after: Mapping, round_new, new, held_out, memory_response, cfg) -> dict:
    """The ``train_diagnostics`` row of a round (without the path columns)."""
    from r2lpl.model import diagnostics

    entropy, positives = (diagnostics.mean_target_entropy(new, cfg.positive_margin) if new is not None
                          else (None, None))
    der_h = (diagnostics.mean_response_entropy(memory_response.anchor_ids, memory_response.values, cfg.eps_d)
             if memory_response is not None and cfg.der_on else None)
    row = {"num_new": 0 if round_new is None else int(round_new.size),
           "num_trained": 0 if new is None else int(new.size),
           "num_held_out": 0 if held_out is None else int(held_out.size),
           "held_out_scenarios": 0 if held_out is None else len(set(held_out.scenario_id.tolist())),
           "q_y_entropy": entropy, "median_positives": positives, "der_target_entropy": der_h,
           "positive_margin": cfg.positive_margin, "teacher_target": cfg.teacher_target,
           "der_target": cfg.der_target}
    for name in ("expert", "train", "held_out"):
        for when, figures in (("before", before), ("after", after)):
            f = figures.get(name, diagnostics.PickFigures())
            row[f"{name}_top1_{when}"] = f.top1
            row[f"{name}_pick_in_p_{when}"] = f.in_positives
            row[f"{name}_pick_score_{when}"] = f.score_ratio
            if name == "expert":
                row[f"{name}_pick_distance_m_{when}"] = f.pick_distance_m
    return row


def _write_round_tables(st, cat, key: str, run: str, round_: int, model, round_new, diag: dict, cfg
                        ) -> list[common.ArtifactRef]:
    """The ``responses`` (the trained policy's logits at every new sample's stored anchors) and
    ``train_diagnostics`` files of the round; the latter with the entropy of the DER targets
    the new samples will carry in the memory (their logits, or their scores with der_target
    "scores")."""
    from r2lpl.model import diagnostics

    ids, logits = (diagnostics.policy_response(model, round_new) if round_new is not None
                   else (np.zeros((0, 1), np.int64), np.zeros((0, 1), np.float32)))
    sample_ids = ([] if round_new is None else [memory_task.sample_id(run, round_, s, t) for s, t in
                                                zip(round_new.scenario_id.tolist(), round_new.step.tolist())])
    keep = ids >= 0
    responses = pa.table({"sample_id": pa.array(sample_ids, pa.string()),
                          "target_ids": [r[k].tolist() for r, k in zip(ids, keep)],
                          "response_logits": [r[k].tolist() for r, k in zip(logits, keep)]})
    stored = logits if cfg.der_target == "logits" or round_new is None else round_new.target_scores
    diag = {**diag, "stored_response_entropy": diagnostics.mean_response_entropy(ids, stored, cfg.eps_d)}
    out = []
    for name, table in (("responses", schemas.conform("responses", responses)),
                        ("train_diagnostics", schemas.conform("train_diagnostics", pa.Table.from_pylist(
                            [diag], schema=schemas.SCHEMAS["train_diagnostics"])))):
        rel = st.artifact_path(run, round_, STAGE, name)
        out.append(common.register(cat, run=run, round_=round_, stage=STAGE, shard=None, name=name,
                                   file=st.write_parquet(rel, table), key=key))
    return out


def samples_of(results: Sequence[common.StageResult]) -> list[common.ArtifactRef]:
    """The sample files (``samples*.npz``) among retrieve stage results: `train_task`'s targets."""
    return [f for res in results for f in res.files
            if f.rel_path.rsplit("/", 1)[-1].startswith("samples") and f.rel_path.endswith(".npz")]


@task(name="lpl-train", cache_policy=NO_CACHE)
def train_task(root: str, run: str, round_: int, checkpoint: common.ArtifactRef,
               targets: list[common.ArtifactRef], memory: "common.StageResult | None",
               expert: common.ArtifactRef | None, cfg: "lpl.LPLConfig",
               base: common.ArtifactRef | None = None) -> common.StageResult:
    """METHOD.md §6 training of round ``round_`` → train/checkpoint.pt + train/sample_losses.parquet."""
    return train_policy(root, run, round_, checkpoint, targets, memory, expert, cfg, base)


def _expert_reference(cfg: "lpl.LPLConfig", checkpoint: common.ArtifactRef,
                      base: common.ArtifactRef | None) -> common.ArtifactRef | None:
    """π_0's checkpoint where λ_ED holds the expert states to the base and the round does not start
    from it (None: λ_ED's reference is the round's starting policy, as in round 1)."""
    if not cfg.expert_der_to_base:
        return None
    if base is None:
        raise ValueError("lpl.expert_der_reference = base: the train stage was given no base checkpoint (π_0)")
    return None if base.sha256 == checkpoint.sha256 else base


def checkpoint_of(result: common.StageResult) -> common.ArtifactRef:
    """The new policy's checkpoint among a train result's files."""
    return result.file("/checkpoint.pt")

