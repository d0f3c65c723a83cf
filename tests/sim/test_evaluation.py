"""`sim.evaluation`'s per-scenario rows: what a drive hit first at fault, beside its metrics."""

from __future__ import annotations

import scenes
from r2lpl.sim import evaluation, types


def test_metric_rows_name_the_object_a_drive_hit_first_and_leave_clean_drives_null() -> None:
    # s-hit: constant velocity at 10 m/s into a pedestrian standing in the ego lane at x = 80;
    # s-clean: the same road, the pedestrian on the sidewalk-side lane far ahead of the drive
    ped = lambda y: dict(x=80.0, y=y, length=0.6, width=0.6, category=types.ObjectCategory.PEDESTRIAN)  # noqa: E731
    hit = scenes.straight_scenario("s-hit", speed_mps=10.0, others=[ped(0.0)])
    clean = scenes.straight_scenario("s-clean", speed_mps=10.0, others=[ped(3.5)])
    clean.tracks.x[1] += 200.0
    result = evaluation.evaluate_set(types.ScenarioSet([hit, clean], {"straight": scenes.straight_map()}),
                                     "constant-velocity")
    table = result.table
    rows = {r["scenario_id"]: r for r in table.to_pylist()}
    assert table.schema == evaluation.METRICS_SCHEMA
    # ego front at 20 + 2.588 + 10 t from the scenario start, the pedestrian's rear at 79.7
    assert rows["s-hit"]["at_fault_collision_object"] == "pedestrian"
    assert rows["s-hit"]["at_fault_collision_type"] == "stopped_track"
    assert abs(rows["s-hit"]["at_fault_collision_step"] - (79.7 - 22.588) / 10.0 / 0.1) <= 1
    assert rows["s-hit"]["no_ego_at_fault_collisions"] == 0.0
    assert [rows["s-clean"][k] for k in ("at_fault_collision_step", "at_fault_collision_type",
                                         "at_fault_collision_object")] == [None, None, None]
    assert rows["s-clean"]["no_ego_at_fault_collisions"] == 1.0
    assert result.summary["at_fault_collision_objects"] == {"pedestrian": 1}
