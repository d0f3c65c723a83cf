"""The R² check: retrieved targets beat the policy's own choice from the mined states."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

import r2_fixtures as fx
import test_retrieve as tr
from r2lpl.pipeline import cli
from r2lpl.sim import format as fmt
from r2lpl.tasks import r2check, retrieve


@pytest.fixture(scope="module")
def blocked():
    sset = fx.blocked_set(2)
    return sset, fx.road_maps(sset), tr.fan_library(10.0)


def test_targets_avoid_the_collision_that_keep_going_runs_into(blocked) -> None:
    sset, rm, lib = blocked
    keep_going = fx.ScriptedPolicy(lib, tr.KEEP_SPEED)
    res = r2check.r2check(sset.scenarios, rm, keep_going)
    s = res.summary
    assert all(e["failure_kind"] == "collision" for e in res.events.to_pylist())
    # what it hit, at t_F: the stopped car ahead, from behind
    assert all((e["at_fault_collision_object"], e["at_fault_collision_type"], e["at_fault_collision_step"]) ==
               ("vehicle", "stopped_track", e["failure_step"]) for e in res.events.to_pylist())
    assert s["mined"] == res.targets.num_rows == s["retrieved"] + s["discarded"]
    assert s["by_reason"]["failure"]["frames"] > 0
    rs = s["resim"]
    assert rs["frames"] == s["retrieved"] > 0
    assert rs["own"]["collision"] > 0.9  # holding "keep going" hits the stopped car
    assert rs["target"]["collision"] < rs["own"]["collision"] - 0.5
    assert rs["target"]["off_road"] <= rs["own"]["off_road"] + 1e-9


def test_road_mode_keeps_every_frame_but_its_targets_still_collide(blocked) -> None:
    sset, rm, lib = blocked
    cfg = r2check.R2CheckConfig(retrieval=retrieve.RetrievalConfig(mode="road"))
    s = r2check.r2check(sset.scenarios, rm, fx.ScriptedPolicy(lib, tr.KEEP_SPEED), cfg).summary
    r2 = r2check.r2check(sset.scenarios, rm, fx.ScriptedPolicy(lib, tr.KEEP_SPEED)).summary
    assert s["mode"] == "road" and s["discarded"] == 0 and s["mined"] == r2["mined"]
    assert s["resim"]["target"]["failure"] > r2["resim"]["target"]["failure"]


def test_r2_command_prints_the_tables_and_writes_the_summary(tmp_path) -> None:
    path, _, _ = fx.tiny_checkpoint(tmp_path / "tiny.pt")
    fmt.write_scenario_set(fx.blocked_set(2), tmp_path / "set")
    out = tmp_path / "r2"
    res = CliRunner().invoke(cli.app, ["r2", "--checkpoint", str(path), "--scenarios", str(tmp_path / "set"),
                                       "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "mined frames by reason" in res.output and "policy's own choice" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "r2" and summary["mined"] > 0
    for name in ("rollout_steps", "rollout_events", "mined_frames", "targets", "resim"):
        assert (out / f"{name}.parquet").exists()
    assert (out / "samples.npz").exists() and (out / "anchors.npz").exists()
