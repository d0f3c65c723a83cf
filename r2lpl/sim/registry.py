"""Planners by name (the runner, evaluation and the CLI name planners): the built-ins of
`planners`, ``pdm`` and ``pdm-privileged`` (`pdm.register`), and ``prefix:ARG`` planners, e.g.
``checkpoint:PATH``, which the program that uses them registers (the CLI and the evaluate task:
model.policy.register), so sim imports nothing above it and no module here imports this one back."""

from __future__ import annotations

from typing import Callable

from r2lpl.sim import pdm
from r2lpl.sim import planners as planners_lib

PLANNERS: dict[str, Callable[[], planners_lib.Planner]] = {
    planners_lib.LogReplayPlanner.name: planners_lib.LogReplayPlanner,
    planners_lib.ConstantVelocityPlanner.name: planners_lib.ConstantVelocityPlanner,
    planners_lib.IDMPlanner.name: planners_lib.IDMPlanner,
}
pdm.register(PLANNERS)
PLANNER_PREFIXES: dict[str, Callable[[str], planners_lib.Planner]] = {}


def make_planner(name: str) -> planners_lib.Planner:
    """A planner by registry name, or ``prefix:ARG`` through PLANNER_PREFIXES."""
    if name in PLANNERS:
        return PLANNERS[name]()
    prefix, sep, arg = name.partition(":")
    if sep and prefix in PLANNER_PREFIXES:
        return PLANNER_PREFIXES[prefix](arg)
    known = sorted(PLANNERS) + [f"{p}:ARG" for p in sorted(PLANNER_PREFIXES)]
    raise ValueError(f"unknown planner {name!r}: choose one of {', '.join(known)}")
