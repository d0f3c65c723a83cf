"""Closed-loop runner: lockstep batches, ragged lengths, the protocol's information rules."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from r2lpl.sim import maps, metrics, planners, runner, types
from r2lpl.sim import registry

from scenes import straight_map, straight_scenario


@pytest.fixture(scope="module")
def road() -> dict[str, maps.RoadMap]:
    return {"straight": maps.RoadMap(straight_map(length_m=400.0))}


def _scenarios() -> list[types.Scenario]:
    a = straight_scenario("a", speed_mps=10.0, others=[dict(x=80.0, y=3.5, speed=9.0)])
    b = straight_scenario("b", speed_mps=6.0, num_steps=120, current_step=15,
                          others=[dict(x=70.0, y=0.0, speed=8.0), dict(x=40.0, y=3.5, speed=0.0)])
    c = straight_scenario("c", speed_mps=0.0)
    return [a, b, c]


def test_log_replay_with_perfect_controller_reproduces_the_log(road) -> None:
    batch = runner.make_batch(_scenarios()[:1], road)
    res = runner.simulate(batch, registry.make_planner("log-replay"), runner.SimConfig(controller="perfect"))
    sim = res.simulated[0]
    np.testing.assert_allclose(res.ego.x[0, 0, sim], batch.log.x[0, 0, sim], atol=1e-6)
    np.testing.assert_allclose(res.ego.y[0, 0, sim], batch.log.y[0, 0, sim], atol=1e-6)
    assert res.metrics.score[0] == pytest.approx(1.0)


def test_log_replay_with_lqr_scores_a_clean_drive_fully(road) -> None:
    batch = runner.make_batch(_scenarios()[:1], road)
    res = runner.simulate(batch, registry.make_planner("log-replay"), runner.SimConfig(controller="lqr"))
    sim = res.simulated[0]
    err = np.hypot(res.ego.x[0, 0, sim] - batch.log.x[0, 0, sim], res.ego.y[0, 0, sim] - batch.log.y[0, 0, sim])
    assert err.max() < 0.5
    assert res.metrics.score[0] == pytest.approx(1.0)


@pytest.mark.parametrize("agents", ["log", "idm"])
def test_batched_simulation_equals_one_scenario_at_a_time(road, agents: str) -> None:
    cfg = runner.SimConfig(controller="lqr", agents=agents)
    scen = _scenarios()
    together = runner.simulate(runner.make_batch(scen, road), registry.make_planner("idm"), cfg)
    for b, s in enumerate(scen):
        alone = runner.simulate(runner.make_batch([s], road), registry.make_planner("idm"), cfg)
        o = together.batch.offset[b]
        sim = alone.simulated[0]
        idx = np.flatnonzero(sim)
        np.testing.assert_allclose(together.ego.x[b, 0, idx + o], alone.ego.x[0, 0, idx], atol=1e-9)
        np.testing.assert_allclose(together.ego.y[b, 0, idx + o], alone.ego.y[0, 0, idx], atol=1e-9)
        for name in metrics.METRIC_NAMES:
            assert together.metrics.values[name][b] == pytest.approx(alone.metrics.values[name][0]), name
        assert together.metrics.score[b] == pytest.approx(alone.metrics.score[0])


def test_ragged_scenarios_are_masked_after_their_end(road) -> None:
    scen = _scenarios()
    res = runner.simulate(runner.make_batch(scen, road), registry.make_planner("constant-velocity"))
    b = 1  # 120 steps, current step 15: simulated for 104 steps, ends before the others
    assert res.simulated[b].sum() == scen[b].num_steps - scen[b].current_step
    last = res.batch.end[b] - 1
    assert not res.ego.valid[b, 0, last + 1:].any()
    assert res.simulated[0].sum() == scen[0].num_steps - scen[0].current_step


def test_non_reactive_agents_replay_their_log(road) -> None:
    res = runner.simulate(runner.make_batch(_scenarios(), road), registry.make_planner("idm"))
    v = res.batch.log.valid[:, 1:]
    np.testing.assert_array_equal(res.agents.x[:, 1:][v], res.batch.log.x[:, 1:][v])


class _Spy:
    """A planner that records what it was shown and drives at constant velocity."""

    name = "spy"
    privileged = False

    def __init__(self) -> None:
        self.seen: list[planners.Observation] = []
        self._cv = registry.make_planner("constant-velocity")

    def reset(self, batch) -> None:
        self._cv.reset(batch)

    def plan(self, obs: planners.Observation) -> planners.PlannedTrajectory:
        self.seen.append(obs)
        return self._cv.plan(obs)


def test_planner_sees_two_seconds_of_history_and_never_the_future(road) -> None:
    spy = _Spy()
    scen = _scenarios()[:1]
    runner.simulate(runner.make_batch(scen, road), spy)
    assert len(spy.seen) == scen[0].num_steps - scen[0].current_step - 1
    for obs in spy.seen[:5]:
        assert obs.expert_future is None
        assert obs.agents.shape[-1] == runner.HISTORY_STEPS + 1
        # the last history column is the objects' state *now*, from the log at this step
        np.testing.assert_array_equal(obs.agents.x[0, 1:, -1], scen[0].tracks.x[1:, obs.step])
        assert not obs.agents.valid[:, 0].any()  # the ego is not among the objects


def test_first_observation_is_what_a_planner_is_shown_at_the_first_simulated_step(road) -> None:
    spy = _Spy()
    batch = runner.make_batch(_scenarios()[:2], road)
    runner.simulate(batch, spy, runner.SimConfig(controller="perfect"))
    first = runner.first_observation(batch)
    assert first.step == spy.seen[0].step == batch.start
    np.testing.assert_array_equal(first.ego_state, spy.seen[0].ego_state)
    np.testing.assert_array_equal(first.agents.x, spy.seen[0].agents.x)
    np.testing.assert_array_equal(first.ego_history.valid, spy.seen[0].ego_history.valid)


def test_batches_by_map_have_one_map_each_in_a_fixed_order() -> None:
    scen = _scenarios()  # a, b, c on map "straight"
    other = [dataclasses.replace(s, scenario_id=f"{s.scenario_id}2", map_id="avenue") for s in scen]
    mixed = [x for pair in zip(scen, other) for x in pair]  # a, a2, b, b2, c, c2
    batches = runner.batches_by_map(mixed, 2)
    # maps in sorted order ("avenue" first), scenarios in the given order, at most 2 per batch
    assert [[s.scenario_id for s in b] for b in batches] == [["a2", "b2"], ["c2"], ["a", "b"], ["c"]]


def test_config_refuses_unknown_controller() -> None:
    with pytest.raises(ValueError, match="controller 'pid'"):
        runner.SimConfig(controller="pid")


def test_batch_of_mixed_dt_is_refused(road) -> None:
    a, b = _scenarios()[:2]
    b = dataclasses.replace(b, dt=0.05)
    with pytest.raises(ValueError, match="one dt"):
        runner.make_batch([a, b], road)
