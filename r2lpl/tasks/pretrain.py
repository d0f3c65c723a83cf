"""The pretrain stage's config: the base planner's preset, its set, samples and schedule (the
rule itself is `model.train.pretrain`). No Prefect here (the run config imports it before a
flow's server is chosen); the tasks are in `pretrain_stage`."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, ClassVar, Optional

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
    batch_size: Annotated[int, configs.field("samples per optimiser step", ge=1)] = 64
    learning_rate: Annotated[Optional[float], configs.field("peak learning rate; None: the preset's", gt=0.0)
                             ] = None
    # the default and the measurement behind it: model.targets.PRETRAIN_STRATEGY
    target_strategy: Annotated[targets_lib.Strategy, configs.field(
        "expert-state targets (METHOD.md §3, model.targets.TargetConfig.strategy)")] = targets_lib.PRETRAIN_STRATEGY
    seed: Annotated[int, configs.field("seed of the library, initialisation and batches", ge=0)] = 0
    train: Annotated[dict[str, Any], configs.field("further model.train.TrainConfig fields, passed through")
                     ] = dataclasses.field(default_factory=dict)
    # the variants of one experiment share one base
    base_checkpoint: Annotated[Optional[str], configs.field(
        "a trained checkpoint to start from instead of pretraining (its anchor library becomes the run's; "
        "expert samples for the expert mix are still made from `scenarios`)")] = None
