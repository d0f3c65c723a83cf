"""The evaluate stage's config: which planners, under which controller and agents, in how many
shards (the rule itself is `sim.evaluation.evaluate_set`). No Prefect here (the run config
imports it before a flow's server is chosen); the tasks are in `evaluate_stage`."""

from __future__ import annotations

import dataclasses
from typing import Annotated, ClassVar

from r2lpl import configs
from r2lpl.sim import runner as sim_runner


@configs.stage_config
class EvaluateConfig:
    """Closed-loop evaluation: every planner x agents mode, the set cut into shards."""
    label: ClassVar[str] = "evaluate"

    planners: Annotated[list[str], configs.field(
        "planners evaluated besides the round's policy (log-replay, idm, pdm, ...)", min_length=1)
    ] = dataclasses.field(default_factory=lambda: ["pdm", "idm"])
    controller: Annotated[sim_runner.Controller, configs.field("the ego tracker")] = "lqr"
    agents: Annotated[list[sim_runner.AgentMode], configs.field(
        "log = non-reactive (NR), idm = reactive (R)", min_length=1)] = dataclasses.field(
        default_factory=lambda: ["log", "idm"])
    batch_size: Annotated[int, configs.field("scenarios simulated in lockstep", ge=1)] = 64
    shards: Annotated[int, configs.field(
        "units of parallel (and resumable) work per planner x agents", ge=1)] = 4
