"""The synthetic world: every type's generator, its situation from the tracks, determinism, splits.

One small set (one scenario per type, one city) is generated once for the module; the
checks read it back from FORMAT.md files.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from r2lpl.sim import maps, types
from r2lpl.sim import format as fmt
from r2lpl.sim.synthetic import splits, situations, world

CITY = (0,)
CURRENT = world.CURRENT_STEP


def _drive(s: types.Scenario):
    """Ego x, y, unwrapped heading and speed from the current step on."""
    tr, t0 = s.tracks, s.current_step
    h = tr.heading[0, t0:]
    v = tr.vx[0, t0:] * np.cos(h) + tr.vy[0, t0:] * np.sin(h)
    return tr.x[0, t0:], tr.y[0, t0:], np.unwrap(h), v


def _ahead(s: types.Scenario, max_along: float, max_lateral: float = 2.0) -> np.ndarray:
    """(N, T') objects within max_along ahead of the ego and max_lateral of its axis (ego frame)."""
    tr, t0 = s.tracks, s.current_step
    x, y, h, _ = _drive(s)
    dx, dy = tr.x[1:, t0:] - x, tr.y[1:, t0:] - y
    along = dx * np.cos(h) + dy * np.sin(h)
    lateral = -dx * np.sin(h) + dy * np.cos(h)
    return tr.valid[1:, t0:] & (along > 0) & (along < max_along) & (np.abs(lateral) < max_lateral)


def _road(s: types.Scenario) -> maps.RoadMap:
    """The generator's RoadMap of the scenario's map (the written map is the same data)."""
    return world.map_entry(s.metadata["catalog_seed"], s.metadata["map"]).road


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> tuple[types.ScenarioSet, pathlib.Path, splits.SplitReport]:
    out = tmp_path_factory.mktemp("synth") / "random"
    generated, report = splits.generate_split_with_report("synth-random", num=1, catalog_seeds=CITY)
    fmt.write_scenario_set(generated, out)
    read, skipped = fmt.read_scenario_set(out)
    assert not skipped
    return read, out, report


def test_every_type_yields_a_valid_set(sample) -> None:
    scenario_set, _, report = sample
    assert sorted(s.scenario_type for s in scenario_set.scenarios) == sorted(types.SCENARIO_TYPES)
    for s in scenario_set.scenarios:
        assert (s.num_steps, s.current_step, s.dt) == (171, CURRENT, 0.1)
        assert s.split == "synth-random" and s.source == "synthetic" and s.seed is not None
        assert s.tracks.valid[0].all() and s.categories[0] == types.ObjectCategory.EGO
        assert s.map_id in scenario_set.maps
        lanes = {lane.lane_id: lane for lane in scenario_set.maps[s.map_id].lanes}
        route = s.route_lane_ids
        assert all(b in lanes[a].successors for a, b in zip(route[:-1], route[1:])), \
            f"{s.scenario_id}: route is not a connected lane sequence"
    assert report.total == 14 and all(report.attempts[t] >= 1 for t in types.SCENARIO_TYPES)


def test_every_scenario_shows_its_type_from_the_tracks(sample) -> None:
    scenario_set, _, _ = sample
    for s in scenario_set.scenarios:
        ok, why = situations.check(s, _road(s))
        assert ok, f"{s.scenario_id}: {why}"


def _by_type(scenario_set: types.ScenarioSet, t: str) -> types.Scenario:
    return next(s for s in scenario_set.scenarios if s.scenario_type == t)


def test_independent_checks_of_a_few_types(sample) -> None:
    scenario_set, _, _ = sample
    # starting_left_turn: slow at the start, then about a quarter turn to the left
    _, _, h, v = _drive(_by_type(scenario_set, "starting_left_turn"))
    assert v[0] < 5.0 and math.radians(45) < h[-1] - h[0] < math.radians(135)
    # high_magnitude_speed: fast for most of the drive
    _, _, _, v = _drive(_by_type(scenario_set, "high_magnitude_speed"))
    assert np.median(v) >= 18.0
    # stationary_in_traffic: standing, at least two standing vehicles just ahead
    s = _by_type(scenario_set, "stationary_in_traffic")
    _, _, _, v = _drive(s)
    speed = np.hypot(s.tracks.vx[1:, CURRENT], s.tracks.vy[1:, CURRENT])
    vehicles = s.categories[1:] == types.ObjectCategory.VEHICLE
    assert v[0] < 0.5 and (_ahead(s, 35.0)[:, 0] & (speed < 0.5) & vehicles).sum() >= 2
    # behind_long_vehicle: a >= 10 m vehicle close ahead, going the ego's way, much of the drive
    s = _by_type(scenario_set, "behind_long_vehicle")
    x, y, h, _ = _drive(s)
    tr = s.tracks.map(lambda a: a[1:, CURRENT:])
    dist = np.hypot(tr.x - x, tr.y - y)
    ahead = ((tr.x - x) * np.cos(h) + (tr.y - y) * np.sin(h)) > 0
    same_way = np.abs(types.wrap_angle(tr.heading - h)) < math.radians(60)
    long = tr.valid & (tr.length >= 10.0) & (dist < 45.0) & ahead & same_way
    assert long.any(0).mean() >= 0.4
    # changing_lane: the ego ends a lane width or so sideways of where it started, in the same direction
    x, y, h, _ = _drive(_by_type(scenario_set, "changing_lane"))
    side = -(x[-1] - x[0]) * np.sin(h[0]) + (y[-1] - y[0]) * np.cos(h[0])
    along = (x[-1] - x[0]) * np.cos(h[0]) + (y[-1] - y[0]) * np.sin(h[0])
    assert abs(side) > 2.0 or abs(h[-1] - h[0]) > 0.3, "no sideways move (or the road bends)"
    assert along > 0


def test_expert_log_passes_the_generators_replay_check(sample) -> None:
    # The generator's promise is about its own check (`world.CHECK_REPLAY`: the plan from +0.1 s).
    # The benchmark's ``log-replay`` (from the logged pose now, the devkit's reference) cuts some
    # tight junction turns of these logs: on this sample 78.5 NR, 0 in three turning types (README).
    scenario_set, _, _ = sample
    scen = scenario_set.scenarios
    res = world.simulate_planner(scen, [_road(s) for s in scen], world.CHECK_REPLAY)  # LQR, NR
    assert res.metrics.score.mean() >= 0.85, res.metrics.score
    assert res.metrics.values["no_ego_at_fault_collisions"].min() == 1.0
    assert res.metrics.values["drivable_area_compliance"].min() == 1.0


def test_same_seed_gives_byte_identical_files(sample, tmp_path) -> None:
    _, first_dir, _ = sample
    kinds = ("traversing_pickup_dropoff",)
    again = splits.generate_split("synth-random", num=1, catalog_seeds=CITY, scenario_types=kinds)
    fmt.write_scenario_set(again, tmp_path / "a")
    fmt.write_scenario_set(splits.generate_split("synth-random", num=1, catalog_seeds=CITY, scenario_types=kinds),
                           tmp_path / "b")
    for name in fmt.FILES:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_a_scenario_is_the_same_when_generated_alone_or_in_the_full_set(sample) -> None:
    # Same seed and draw; the batch it is simulated in differs, which changes float rounding
    # (batched array code) at the 1e-14 m level, so this compares to 1e-9 m, not bytes.
    # Byte identity holds for the same invocation (the test above). Known open point.
    _, first_dir, _ = sample
    again = splits.generate_split("synth-random", num=1, catalog_seeds=CITY,
                                  scenario_types=("traversing_pickup_dropoff",))
    first, _ = fmt.read_scenario_set(first_dir)
    for s in again.scenarios:
        other = first.by_id(s.scenario_id)
        assert other.seed == s.seed
        np.testing.assert_allclose(other.tracks.x, s.tracks.x, rtol=0, atol=1e-9)


def test_splits_share_no_scenario_id_or_seed() -> None:
    ids, seeds = {}, {}
    for split in splits.SPLITS:
        counts = splits.candidate_counts(split, None if split != "synth-train" else 50)
        for k, (t, n) in enumerate(counts.items()):
            for i in range(n):
                ids.setdefault(splits.scenario_id(split, 0, t, i), set()).add(split)
                for a in (0, world.MAX_ATTEMPTS - 1):
                    seeds.setdefault(splits.scenario_seed(split, 0, k, i, a), set()).add(split)
    assert all(len(v) == 1 for v in ids.values())
    assert all(len(v) == 1 for v in seeds.values())
    # other split seeds never collide either
    assert splits.scenario_seed("synth-val", 1, 0, 0, 0) not in seeds


def test_different_splits_make_different_scenarios(sample) -> None:
    kind = ("traversing_pickup_dropoff",)
    a = splits.generate_split("synth-train", num=1, catalog_seeds=CITY, scenario_types=kind).scenarios[0]
    b = sample[0].by_id(splits.scenario_id("synth-random", 0, kind[0], 0))
    assert a.scenario_id != b.scenario_id and a.seed != b.seed
    assert a.split == "synth-train" and b.split == "synth-random"
    assert not np.array_equal(a.tracks.x[0], b.tracks.x[0])


def test_bad_split_arguments_are_one_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown split"):
        splits.per_type_counts("synth-nope")
    with pytest.raises(ValueError, match="--num"):
        splits.per_type_counts("synth-val", 0)


def test_hard_split_keeps_the_lowest_pdm_scores() -> None:
    kind = ("traversing_pickup_dropoff",)
    hard, report = splits.generate_split_with_report("synth-hard", num=1, catalog_seeds=CITY, scenario_types=kind)
    assert report.candidates[kind[0]] == splits.HARD_CANDIDATES // splits.HARD_KEEP and len(hard) == 1
    kept = hard.scenarios[0]
    assert kept.split == "synth-hard" and kept.metadata["pdm_score_nr"] == pytest.approx(report.hard_scores[kind[0]][0],
                                                                                           abs=1e-4)
