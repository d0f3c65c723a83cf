"""The pretrain stage: its config and its rule, the base planner pi_0 by imitation of the
expert (METHOD.md §1-3), each step one function of a `PretrainConfig`:

1. `build_library`: k-means anchor library of expert futures (model.anchors);
2. `split_holdout` and `expert_samples_of`: expert-state samples, train/val by scenario
   (model.samples.expert_samples; the training part with the preset's perturbed copies);
3. `train_planner`: the preset's schedule with the section's fields (`train_config`) →
   OUT/planner.pt (model.train.pretrain).

The pipeline's resumable stages (`pretrain_stage`) call these one by one; `r2lpl pretrain`
calls `pretrain_from_scenarios`, the same steps in one process. No Prefect here (the run
config imports this module before a flow's server is chosen).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Annotated, Any, Callable, ClassVar, Optional

from r2lpl import configs
from r2lpl.model import anchors as anchors_lib
from r2lpl.model import targets as targets_lib
from r2lpl.tasks import scenarios as scenarios_lib


@configs.stage_config
class PretrainConfig:
    """Imitation pretraining of the anchor planner on expert samples (model.train.pretrain)."""
    label: ClassVar[str] = "pretrain"

    preset: Annotated[anchors_lib.Preset, configs.field(
        "planner size and anchor count K (model.planner.PlannerConfig.preset, model.anchors.PRESET_K)")] = "cpu"
    scenarios: Annotated[scenarios_lib.ScenariosConfig, configs.field("the pretraining scenario set")
                         ] = scenarios_lib.ScenariosConfig(split="synth-train", num=4)
    val_fraction: Annotated[float, configs.field("scenarios held out for the validation loss", ge=0.0, lt=1.0)
                            ] = 0.1
    stride_steps: Annotated[int, configs.field("expert samples every this many steps", ge=1)] = 5
    epochs: Annotated[Optional[int], configs.field(
        "passes over the samples; None: the planner preset's schedule (model.train.PRESET_OVERRIDES)", ge=1)] = None
    batch_size: Annotated[Optional[int], configs.field(
        "samples per optimiser step; None: the planner preset's (model.train.TrainConfig)", ge=1)] = None
    learning_rate: Annotated[Optional[float], configs.field("peak learning rate; None: the preset's", gt=0.0)
                             ] = None
    # the presets' strategies and the measurements behind them: model.targets.PRESET_STRATEGY
    target_strategy: Annotated[Optional[targets_lib.Strategy], configs.field(
        "expert-state targets (METHOD.md §3, model.targets.TargetConfig.strategy); None: the preset's "
        "(model.targets.PRESET_STRATEGY)")] = None
    seed: Annotated[int, configs.field("seed of the library, initialisation and batches", ge=0)] = 0
    train: Annotated[dict[str, Any], configs.field("further model.train.TrainConfig fields, passed through")
                     ] = dataclasses.field(default_factory=dict)
    # the variants of one experiment share one base
    base_checkpoint: Annotated[Optional[str], configs.field(
        "a trained checkpoint to start from instead of pretraining (its anchor library becomes the run's; "
        "expert samples for the expert mix are still made from `scenarios`)")] = None


def build_library(scenario_set, cfg: PretrainConfig) -> anchors_lib.AnchorLibrary:
    """Step 1: the anchor library (K of the preset) of a set's expert futures at the section's stride."""
    from r2lpl.model import train

    return train.build_library(scenario_set, anchors_lib.PRESET_K[cfg.preset], seed=cfg.seed,
                               stride_steps=cfg.stride_steps)


def planner_config(preset: str, library):
    """The preset's PlannerConfig, sized to the library (a small set may give fewer anchors)."""
    from r2lpl.model import planner

    planner_cfg = planner.PlannerConfig.preset(preset)
    if planner_cfg.num_anchors != library.size:
        planner_cfg = dataclasses.replace(planner_cfg, num_anchors=library.size)
    return planner_cfg


def holdout_every(val_fraction: float) -> int:
    """model.train.split_holdout's ``every`` for a validation fraction (0: a huge period)."""
    return max(2, int(round(1.0 / val_fraction))) if val_fraction > 0 else 10**9


def split_holdout(scenario_set, cfg: PretrainConfig):
    """Step 2a: (train, held out) scenarios, ``val_fraction`` of them held out (model.train.split_holdout)."""
    from r2lpl.model import train

    return train.split_holdout(scenario_set, holdout_every(cfg.val_fraction))


def target_config(cfg: PretrainConfig) -> targets_lib.TargetConfig:
    """The expert-state targets of the section: its target_strategy, else the preset's."""
    return targets_lib.TargetConfig(strategy=targets_lib.pretrain_strategy(cfg.preset, cfg.target_strategy))


def expert_samples_of(scenario_set, library, cfg: PretrainConfig, perturbed: bool = False,
                      on_batch: Callable[[int], None] | None = None):
    """Step 2b: expert-state samples of a ScenarioSet with the section's stride and target strategy
    and the preset's features (what both the pretraining samples and expert-log SFT's are made
    with); ``perturbed``: with the preset's perturbed copies (model.train.PRESET_PERTURB), as the
    pretraining's training samples are made."""
    from r2lpl.model import perturb, samples, train

    return samples.expert_samples(scenario_set, library, planner_config(cfg.preset, library).features,
                                  target_config(cfg),
                                  stride_steps=cfg.stride_steps, workers=cfg.scenarios.workers,
                                  on_batch=on_batch,
                                  perturb_cfg=train.preset_perturb_config(cfg.preset) if perturbed
                                  else perturb.PerturbConfig())


def train_config(cfg: PretrainConfig) -> Any:
    """model.train.TrainConfig from the section: the planner preset's schedule
    (`train.preset_train_config`), the section's named fields where given, then ``train:``
    passed through (a field TrainConfig does not have is refused in one line)."""
    from r2lpl.model import train

    unknown = sorted(set(cfg.train) - {f.name for f in dataclasses.fields(train.TrainConfig)})
    if unknown:
        raise ValueError(f"pretrain.train: unknown field {unknown[0]!r}: give fields of model.train.TrainConfig")
    ours = {"epochs": cfg.epochs, "batch_size": cfg.batch_size, "lr": cfg.learning_rate, "seed": cfg.seed}
    return train.preset_train_config(cfg.preset, **{**ours, **cfg.train})


def train_planner(train_samples, val_samples, library, cfg: PretrainConfig, out_dir: str | pathlib.Path,
                  on_progress: Callable[[dict], None] | None = None):
    """Step 3: model.train.pretrain with the preset's planner (sized to the library) and
    `train_config` → OUT/planner.pt; returns its PretrainResult."""
    from r2lpl.model import train

    return train.pretrain(train_samples, val_samples, library, planner_config(cfg.preset, library),
                          train_config(cfg), out_dir, on_progress=on_progress)


def pretrain_from_scenarios(train_set, val_set, cfg: PretrainConfig, out_dir: str | pathlib.Path,
                            on_stage: Callable[[str, int], Callable[[int], None] | None] | None = None,
                            on_progress: Callable[[dict], None] | None = None) -> dict:
    """The whole stage in one process (`r2lpl pretrain`): OUT/anchors.npz from train_set (less
    its held-out scenarios when val_set is None), expert samples (validation samples from
    val_set, else from the held-out scenarios; never perturbed), OUT/planner.pt. Returns the
    figures (dict) the CLI reports; on_stage(name, total) may return a per-scenario progress
    callback for the sampling steps."""
    from r2lpl.model import train

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target_cfg = target_config(cfg)
    figures: dict = {"preset": cfg.preset, "targets": {"strategy": target_cfg.strategy,
                                                       "num_nearest": target_cfg.num_nearest},
                     "train_config": dataclasses.asdict(train_config(cfg))}
    t0 = time.perf_counter()
    if val_set is None:
        train_set, val_set = split_holdout(train_set, cfg)
        figures["validation"] = f"held out {len(val_set)} training scenarios"
    else:
        figures["validation"] = f"{len(val_set)} validation scenarios"
    library = build_library(train_set, cfg)
    anchors_lib.save_library(library, out_dir / "anchors.npz")
    figures["library"] = {"id": library.id, "k": library.size, "seconds": time.perf_counter() - t0}
    figures["perturb"] = dataclasses.asdict(train.preset_perturb_config(cfg.preset))

    def sample(name: str, scenario_set, perturbed: bool = False):
        if not len(scenario_set):
            return None
        t = time.perf_counter()
        out = expert_samples_of(scenario_set, library, cfg, perturbed,
                                on_stage(name, len(scenario_set)) if on_stage else None)
        secs = time.perf_counter() - t
        figures[name] = {"scenarios": len(scenario_set), "samples": out.size, "seconds": secs,
                         "samples_per_s": out.size / max(secs, 1e-9),
                         "with_positive": int(out.has_positive.sum())}
        return out

    train_samples = sample("train_samples", train_set, perturbed=True)
    val_samples = sample("val_samples", val_set)
    result = train_planner(train_samples, val_samples, library, cfg, out_dir, on_progress)
    figures["train"] = {k: v for k, v in result.to_dict().items() if k != "step_loss"}
    figures["seconds"] = time.perf_counter() - t0
    return figures
