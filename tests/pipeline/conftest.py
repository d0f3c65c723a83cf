"""Pipeline tests: one Prefect test server for the whole session, no outbound traffic."""

from __future__ import annotations

import os
import pathlib
import tempfile

# Before Prefect reads its settings: a private home, analytics and SDK telemetry off.
_HOME = tempfile.mkdtemp(prefix="r2lpl-prefect-home-")
os.environ.setdefault("PREFECT_HOME", _HOME)
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ["DO_NOT_TRACK"] = "1"
os.environ["PREFECT_CLOUD_ENABLE_ORCHESTRATION_TELEMETRY"] = "false"
os.environ["PREFECT_TELEMETRY_ENABLE_RESOURCE_METRICS"] = "false"
os.environ["PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT"] = "false"

import pytest  # noqa: E402

from r2lpl.sim import format as fmt  # noqa: E402
from r2lpl.sim import types  # noqa: E402

import scenes  # noqa: E402


@pytest.fixture(scope="session", autouse=False)
def prefect_api():
    """The session's Prefect test server; yields its API URL (for subprocesses)."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=60):
        yield PREFECT_API_URL.value()


def tiny_set(num: int = 6) -> types.ScenarioSet:
    """`num` short straight-road scenarios (6 s) on two small maps (so shards cut across maps)."""
    scen = []
    for i in range(num):
        s = scenes.straight_scenario(f"t{i}", speed_mps=6.0 + i, num_steps=61,
                                     map_id="straight" if i % 2 else "straight-b",
                                     others=[dict(x=40.0 + 5 * i, y=3.5, speed=7.0)])
        scen.append(s)
    return types.ScenarioSet(scen, {"straight": scenes.straight_map("straight", length_m=140.0),
                                    "straight-b": scenes.straight_map("straight-b", length_m=140.0, lanes=3)})


@pytest.fixture(scope="session")
def tiny_set_dir(tmp_path_factory) -> pathlib.Path:
    return fmt.write_scenario_set(tiny_set(), tmp_path_factory.mktemp("tiny-set") / "tiny")


def tiny_overrides(set_dir: pathlib.Path, *more: str) -> list[str]:
    """The tiny preset on the hand-built set: log-replay and idm, NR, 3 shards, threads."""
    return [f"scenarios.path={set_dir}", "evaluate.planners=[log-replay, idm]", "evaluate.agents=[log]",
            "evaluate.controller=perfect", "evaluate.shards=3", "evaluate.batch_size=4",
            "runner.task_runner=threads", "runner.workers=2", *more]
