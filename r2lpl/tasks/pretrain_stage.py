"""Stage `pretrain`: the base planner pi_0 by imitation of the expert (METHOD.md §1-3).

Thin wrappers over the rule's steps (`tasks.pretrain`), each a resumable stage of round 0:
1. `make_anchors`: `pretrain.build_library` over the training set's expert futures
   (``pretrain/anchors.npz``);
2. `make_samples`: `pretrain.split_holdout` and `pretrain.expert_samples_of`
   (``pretrain/samples-train.npz``, ``samples-val.npz``);
3. `train_planner`: `pretrain.train_planner` → ``train/checkpoint.pt`` (model.checkpoint format).
With ``base_checkpoint`` set, steps 1 and 3 take that checkpoint's library and weights instead.
Outside round 0, `make_set_samples` makes the expert-state samples of a whole set (expert-log
SFT trains on the rounds' own set: ``round=<r>/expert-samples/``).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil

import pydantic
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.tasks import common
from r2lpl.tasks import pretrain as pretrain_lib
from r2lpl.tasks import scenarios_stage as scenarios_task

ROUND = 0  # pi_0 is the input of round 1


class PretrainRef(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(frozen=True)

    anchors: common.ArtifactRef
    samples_train: common.ArtifactRef
    samples_val: common.ArtifactRef | None
    checkpoint: common.ArtifactRef


def _section(cfg: pretrain_lib.PretrainConfig, *fields: str) -> dict:
    return {k: v for k, v in configs.key_section(cfg).items() if k in fields}


def make_anchors(root: str, run: str, scen: scenarios_task.ScenarioSetRef,
                 cfg: pretrain_lib.PretrainConfig) -> common.ArtifactRef:
    from r2lpl.model import anchors

    st, cat = common.open_store(root)

    def compute(key: str) -> list[common.ArtifactRef]:
        if cfg.base_checkpoint:
            lib = base_model(cfg)[1]
        else:
            lib = pretrain_lib.build_library(scenarios_task.load_set(root, scen), cfg)
        rel = st.artifact_path(run, ROUND, "pretrain", "anchors", ext="npz")
        anchors.save_library(lib, st.abspath(rel))  # atomic
        return [common.register(cat, run=run, round_=ROUND, stage="anchors", shard=None, name="anchors",
                                file=common.file_of(st, rel, lib.size), key=key, fmt="npz")]

    res = common.run_stage(root, run=run, round_=ROUND, stage="anchors",
                           section=_section(cfg, "preset", "seed", "stride_steps", "base_checkpoint"),
                           inputs=[scen.sha256, *base_inputs(cfg)], compute=compute)
    return res.files[0]


def base_model(cfg: pretrain_lib.PretrainConfig):
    """(model, library, meta) of ``base_checkpoint``, refused (one line naming the field and
    the file) when it is missing, unreadable or made with another preset."""
    from r2lpl.model import checkpoint, planner

    path = cfg.base_checkpoint
    try:
        model, lib, meta = checkpoint.load_checkpoint(path)
    except ValueError as e:
        raise ValueError(f"pretrain.base_checkpoint: {e}") from None
    want = planner.PlannerConfig.preset(cfg.preset)
    have = dataclasses.replace(model.cfg, num_anchors=want.num_anchors)
    if have != want:
        raise ValueError(f"pretrain.base_checkpoint: {path}: a planner unlike preset {cfg.preset!r}; "
                         f"give a {cfg.preset} checkpoint or set pretrain.preset to its preset")
    return model, lib, meta


def base_inputs(cfg: pretrain_lib.PretrainConfig) -> list[str]:
    """The base checkpoint's sha256 as a stage input (so a changed file is not reused)."""
    from r2lpl.storage import store

    if not cfg.base_checkpoint:
        return []
    if not os.path.isfile(cfg.base_checkpoint):
        raise ValueError(f"pretrain.base_checkpoint: {cfg.base_checkpoint}: no such file; "
                         "give the path of a saved checkpoint (planner.pt)")
    return [store.sha256_file(cfg.base_checkpoint)]


def make_samples(root: str, run: str, scen: scenarios_task.ScenarioSetRef, anchors_ref: common.ArtifactRef,
                 cfg: pretrain_lib.PretrainConfig) -> tuple[common.ArtifactRef, common.ArtifactRef | None]:
    from r2lpl.model import anchors

    st, cat = common.open_store(root)

    def compute(key: str) -> list[common.ArtifactRef]:
        train_set, val_set = pretrain_lib.split_holdout(scenarios_task.load_set(root, scen), cfg)
        library = anchors.load_library(st.abspath(anchors_ref.rel_path))
        out = []
        for part_name, part_set in (("train", train_set), ("val", val_set)):
            if not len(part_set):  # a one-scenario set holds nothing out: no validation samples
                continue
            part = pretrain_lib.expert_samples_of(part_set, library, cfg, perturbed=part_name == "train",
                                                  on_batch=common.progress(len(part_set), "scenarios"))
            rel = st.artifact_path(run, ROUND, "pretrain", "samples", shard=part_name, ext="npz")
            part.save(st.abspath(rel))  # atomic
            out.append(common.register(cat, run=run, round_=ROUND, stage="samples", shard=part_name, name="samples",
                                       file=common.file_of(st, rel, len(part)), key=key, fmt="npz"))
        return out

    res = common.run_stage(root, run=run, round_=ROUND, stage="samples",
                           section=_section(cfg, "preset", "stride_steps", "val_fraction", "target_strategy"),
                           inputs=[scen.sha256, anchors_ref.sha256], compute=compute)
    val = [f for f in res.files if f.rel_path.endswith("/samples-val.npz")]
    return res.file("/samples-train.npz"), (val[0] if val else None)


def make_set_samples(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef,
                     anchors_ref: common.ArtifactRef, cfg: pretrain_lib.PretrainConfig) -> common.ArtifactRef:
    """Expert-state samples of a whole scenario set (no hold-out), made as pretraining makes them:
    ``round=<r>/expert-samples/samples-<set>.npz``. Expert-log SFT (METHOD.md §7) fine-tunes on
    the benchmark scenarios' expert states: the rounds' own set."""
    from r2lpl.model import anchors

    st, cat = common.open_store(root)

    def compute(key: str) -> list[common.ArtifactRef]:
        library = anchors.load_library(st.abspath(anchors_ref.rel_path))
        scenario_set = scenarios_task.load_set(root, scen)
        part = pretrain_lib.expert_samples_of(scenario_set, library, cfg,
                                              on_batch=common.progress(len(scenario_set), "scenarios"))
        rel = st.artifact_path(run, round_, "expert-samples", "samples", shard=scen.name, ext="npz")
        part.save(st.abspath(rel))  # atomic
        return [common.register(cat, run=run, round_=round_, stage="expert-samples", shard=scen.name,
                                name="samples", file=common.file_of(st, rel, len(part)), key=key, fmt="npz")]

    res = common.run_stage(root, run=run, round_=round_, stage="expert-samples",
                           section=_section(cfg, "preset", "stride_steps", "target_strategy"),
                           inputs=[scen.sha256, anchors_ref.sha256], compute=compute)
    return res.files[0]


def train_planner(root: str, run: str, anchors_ref: common.ArtifactRef, samples_train: common.ArtifactRef,
                  samples_val: common.ArtifactRef | None, cfg: pretrain_lib.PretrainConfig) -> common.ArtifactRef:
    from r2lpl.model import anchors, samples

    st, cat = common.open_store(root)
    log = common.logger()

    def compute(key: str) -> list[common.ArtifactRef]:
        rel = st.artifact_path(run, ROUND, "train", "checkpoint", ext="pt")
        if cfg.base_checkpoint:  # the given base, copied in whole (atomic)
            base_model(cfg)
            log.info("pretrain: starting from base checkpoint %s", cfg.base_checkpoint)
            copied = st.write_with(rel, lambda tmp: shutil.copyfile(cfg.base_checkpoint, tmp))
            return [common.register(cat, run=run, round_=ROUND, stage="train", shard=None, name="checkpoint",
                                    file=copied, key=key, fmt="pt")]
        library = anchors.load_library(st.abspath(anchors_ref.rel_path))
        work = pathlib.Path(st.abspath(rel)).with_name(f".pretrain-{key[:12]}")
        shutil.rmtree(work, ignore_errors=True)
        steps = common.progress(0, "steps", label="pretrain training")

        def on_step(info: dict) -> None:
            steps.total = info["total_steps"]
            steps.update(info["step"], f"loss {info['loss']:.4f}")

        result = pretrain_lib.train_planner(
            samples.SampleSet.load(st.abspath(samples_train.rel_path)),
            samples.SampleSet.load(st.abspath(samples_val.rel_path)) if samples_val else None,
            library, cfg, work, on_progress=on_step)
        log.info("pretrain: %d steps, train loss %.4f, %.0f samples/s", result.steps, result.train_loss,
                 result.samples_per_s)
        os.replace(result.checkpoint_path, st.abspath(rel))  # same folder tree: an atomic rename
        shutil.rmtree(work, ignore_errors=True)
        return [common.register(cat, run=run, round_=ROUND, stage="train", shard=None, name="checkpoint",
                                file=common.file_of(st, rel), key=key, fmt="pt")]

    res = common.run_stage(root, run=run, round_=ROUND, stage="train",
                           section=_section(cfg, "preset", "epochs", "batch_size", "learning_rate", "seed", "train",
                                            "base_checkpoint"),
                           inputs=[anchors_ref.sha256, samples_train.sha256, *base_inputs(cfg)]
                           + ([samples_val.sha256] if samples_val else []),
                           compute=compute)
    return res.files[0]


# ----------------------------------------------------------------------------- Prefect tasks


@task(name="anchors", cache_policy=NO_CACHE)
def anchors_task(root: str, run: str, scen: scenarios_task.ScenarioSetRef,
                 cfg: pretrain_lib.PretrainConfig) -> common.ArtifactRef:
    """K-means anchor library of the training set."""
    return make_anchors(root, run, scen, cfg)


@task(name="expert-samples", cache_policy=NO_CACHE)
def samples_task(root: str, run: str, scen: scenarios_task.ScenarioSetRef, anchors_ref: common.ArtifactRef,
                 cfg: pretrain_lib.PretrainConfig) -> tuple[common.ArtifactRef, common.ArtifactRef | None]:
    """Expert-state samples (train, val)."""
    return make_samples(root, run, scen, anchors_ref, cfg)


@task(name="set-expert-samples", cache_policy=NO_CACHE)
def set_samples_task(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef,
                     anchors_ref: common.ArtifactRef, cfg: pretrain_lib.PretrainConfig) -> common.ArtifactRef:
    """Expert-state samples of the rounds' own scenario set (expert-log SFT)."""
    return make_set_samples(root, run, round_, scen, anchors_ref, cfg)


@task(name="pretrain", cache_policy=NO_CACHE)
def train_task(root: str, run: str, anchors_ref: common.ArtifactRef, samples_train: common.ArtifactRef,
               samples_val: common.ArtifactRef | None, cfg: pretrain_lib.PretrainConfig) -> common.ArtifactRef:
    """Imitation pretraining → the base checkpoint."""
    return train_planner(root, run, anchors_ref, samples_train, samples_val, cfg)
