"""The scenarios stage's config: which set a run works on (a synthetic split, generated and
seeded, or a FORMAT.md folder). No Prefect here (the run config imports it before a flow's
server is chosen); the resumable task is `scenarios_stage.scenarios_task`."""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Annotated, ClassVar, Optional

from r2lpl import configs
from r2lpl.sim import types
from r2lpl.sim.synthetic import splits


@configs.stage_config
class ScenariosConfig:
    """Which scenario set: a synthetic split (generated, seeded), or a FORMAT.md folder."""
    label: ClassVar[str] = "scenarios"

    split: Annotated[splits.Split, configs.field("the synthetic split to generate")] = "synth-random"
    num: Annotated[Optional[int], configs.field("scenarios per type; None: the split's", ge=1)] = 1
    seed: Annotated[int, configs.field("split seed: same seed, byte-identical files", ge=0)] = 0
    scenario_types: Annotated[Optional[list[str]], configs.field(
        "a subset of the 14 scenario types (small sets); None: all")] = None
    catalog_seeds: Annotated[list[int], configs.field("the \"cities\" the maps come from")] = dataclasses.field(
        default_factory=lambda: list(splits.CATALOG_SEEDS))
    path: Annotated[Optional[str], configs.field("an existing scenario set folder instead of generating")] = None
    workers: Annotated[int, configs.field("worker processes generating the set", ge=1)] = 1
    not_keyed: ClassVar[tuple[str, ...]] = ("workers",)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.scenario_types or ()) - set(types.SCENARIO_TYPES))
        if unknown:
            raise ValueError(f"unknown scenario types {unknown}")

    @property
    def set_name(self) -> str:
        """Folder name of the set in the store: the split (and seed), or the source folder's name."""
        if self.path:
            return pathlib.Path(self.path).name or "scenarios"
        return self.split if not self.seed else f"{self.split}-s{self.seed}"
