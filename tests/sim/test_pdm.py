"""PDM-Closed planner (r2lpl.sim.pdm) in closed loop on small maps built in code."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from r2lpl.sim import controller, maps, pdm, planners, runner, scorer, types

from scenes import straight_map, straight_scenario

S = controller.StateIndex
SPEED_LIMIT_MPS = 15.0  # [m/s] on every plain lane of the test maps
STOP_LINE_X_M = 100.0  # [m] start of the junction map's connector (the light's stop line)
RED_STEPS = 100  # [steps] the light is red for 10 s from the current step, then green
RED_START_SHIFT_M = 25.0  # [m] the red-light ego starts 38 m before the stop line


def _lane(lane_id: str, kind: str, start: float, end: float, successors=(), limit=SPEED_LIMIT_MPS) -> types.Lane:
    x = np.linspace(start, end, int((end - start) // 5) + 1)
    c = np.stack([x, np.zeros_like(x)], 1)
    half = np.array([0.0, 1.75])
    return types.Lane(lane_id, kind, "rb_" + lane_id, c, c + half, c - half, 3.5, limit,
                      successors=list(successors))


def junction_map() -> types.MapData:
    """Lane a (x 0..100) -> connector c (100..130, no speed limit of its own) -> lane b (130..500)."""
    return types.MapData("junction", [_lane("a", "lane", 0.0, STOP_LINE_X_M, ["c"]),
                                      _lane("c", "lane_connector", STOP_LINE_X_M, 130.0, ["b"], None),
                                      _lane("b", "lane", 130.0, 500.0)])


def cut_in_scenario(scenario_id: str = "cut_in") -> types.Scenario:
    """Ego on lane0 at 10 m/s; a car 18 m ahead (centres) on lane1 at 5 m/s moves into lane0
    between 1 s and 3 s after the current step (its log; a constant-velocity forecast sees it late)."""
    ahead_m, speed_mps = 18.0, 5.0
    ego_now_m = 20.0 + 2.0 * 10.0  # straight_scenario: x at step 0 + 2 s of history
    scen = straight_scenario(scenario_id, speed_mps=10.0,
                             others=[dict(x=ego_now_m + ahead_m - 2.0 * speed_mps, y=3.5, speed=speed_mps)])
    t = (np.arange(scen.num_steps) - scen.current_step) * scen.dt  # [s] from now
    phase = np.clip((t - 1.0) / 2.0, 0.0, 1.0)
    tr = scen.tracks
    tr.y[1] = 3.5 * 0.5 * (1.0 + np.cos(np.pi * phase))
    tr.vy[1] = np.gradient(tr.y[1], scen.dt)
    tr.heading[1] = np.arctan2(tr.vy[1], tr.vx[1])
    return scen


def scenes() -> dict[str, types.Scenario]:
    red = straight_scenario("red_light", speed_mps=8.0, map_id="junction")
    red.tracks.x[0] += RED_START_SHIFT_M
    states = np.full(red.num_steps, types.TrafficLight.GREEN, np.int8)
    states[:red.current_step + RED_STEPS] = types.TrafficLight.RED
    red = dataclasses.replace(red, route_lane_ids=["a", "c", "b"], traffic_lights={"c": states})
    return {
        "empty": straight_scenario("empty", speed_mps=10.0),
        "stopped_lead": straight_scenario("stopped_lead", speed_mps=10.0, others=[dict(x=100.0, y=0.0, speed=0.0)]),
        "red_light": red,
        "cut_in": cut_in_scenario(),
    }


@pytest.fixture(scope="module")
def road() -> dict[str, maps.RoadMap]:
    return {"straight": maps.RoadMap(straight_map(length_m=600.0, speed_limit_mps=SPEED_LIMIT_MPS)),
            "junction": maps.RoadMap(junction_map())}


def _simulate(road, scen: list[types.Scenario], privileged: bool = False) -> runner.SimulationResult:
    planner = pdm.PDMPlanner(privileged=privileged)
    return runner.simulate(runner.make_batch(scen, road), planner)


@pytest.fixture(scope="module")
def alone(road) -> dict[str, runner.SimulationResult]:
    """Every scene simulated on its own with ``pdm`` (shared by the tests below)."""
    return {name: _simulate(road, [s]) for name, s in scenes().items()}


def _values(res: runner.SimulationResult, b: int = 0) -> dict[str, float]:
    return {k: float(v[b]) for k, v in res.metrics.values.items()}


def test_follows_an_empty_road_at_the_speed_limit(alone) -> None:
    res = alone["empty"]
    speed = res.ego_states[0, res.simulated[0], S.VELOCITY]
    assert 14.0 < speed[-1] <= SPEED_LIMIT_MPS + 0.1
    assert np.abs(res.ego.y[0, 0, res.simulated[0]]).max() < 0.1  # on the centreline
    assert res.metrics.score[0] == pytest.approx(1.0), _values(res)


def test_stops_behind_a_stopped_lead_without_collision(alone) -> None:
    res = alone["stopped_lead"]
    last = res.batch.end[0] - 1
    gap = (100.0 - 0.5 * 4.5) - (res.ego.x[0, 0, last] + 0.5 * types.EGO.length_m)  # [m] bumper to bumper
    assert res.metrics.values["no_ego_at_fault_collisions"][0] == 1
    assert 0.2 < gap < 4.0
    assert res.ego_states[0, last, S.VELOCITY] < 0.2
    assert res.metrics.values["time_to_collision_within_bound"][0] == 1


def test_stops_for_a_red_connector_and_goes_on_green(alone) -> None:
    res = alone["red_light"]
    start = res.batch.start
    front = res.ego.x[0, 0] + 0.5 * types.EGO.length_m
    assert front[start:start + RED_STEPS].max() < STOP_LINE_X_M + 0.3  # never past the line while red
    assert res.ego_states[0, start + RED_STEPS, S.VELOCITY] < 0.2  # waiting at the light
    last = res.batch.end[0] - 1
    assert res.ego.x[0, 0, last] > STOP_LINE_X_M + 5.0 and res.ego_states[0, last, S.VELOCITY] > 2.0
    assert res.metrics.values["no_ego_at_fault_collisions"][0] == 1
    assert res.metrics.values["drivable_area_compliance"][0] == 1


def test_privileged_reacts_to_a_cut_in_earlier(road, alone) -> None:
    blind = alone["cut_in"]
    seer = _simulate(road, [cut_in_scenario()], privileged=True)

    def first_braking_s(res) -> float:
        accel = res.ego_states[0, res.batch.start:, S.ACCELERATION]
        return float(np.argmax(accel < -0.5)) * res.batch.dt

    assert first_braking_s(seer) + 0.5 < first_braking_s(blind)
    assert seer.metrics.values["no_ego_at_fault_collisions"][0] == 1
    assert seer.metrics.values["time_to_collision_within_bound"][0] == 1
    assert seer.metrics.score[0] > blind.metrics.score[0]


def test_batched_planning_equals_planning_each_scene_alone(road, alone) -> None:
    named = scenes()
    together = _simulate(road, list(named.values()))
    for b, name in enumerate(named):
        one = alone[name]
        sim = one.simulated[0]
        np.testing.assert_allclose(together.ego.x[b, 0, sim], one.ego.x[0, 0, sim], atol=1e-6)
        np.testing.assert_allclose(together.ego.y[b, 0, sim], one.ego.y[0, 0, sim], atol=1e-6)
        assert together.metrics.score[b] == pytest.approx(one.metrics.score[0], abs=1e-6), name


def _observation(road, scen: list[types.Scenario], steps: int = 5) -> planners.Observation:
    """The observation a planner gets ``steps`` steps into the simulation of scen."""
    seen: list[planners.Observation] = []

    class Spy(pdm.PDMPlanner):
        def plan(self, obs):
            seen.append(obs)
            return super().plan(obs)

    batch = runner.make_batch(scen, road)
    batch = dataclasses.replace(batch, end=np.minimum(batch.end, batch.start + steps + 1))
    runner.simulate(batch, Spy())
    return seen[-1]


def test_batched_score_equals_the_scorer_per_scene(road) -> None:
    named = scenes()
    obs = _observation(road, [named["stopped_lead"], named["red_light"], named["cut_in"]])
    planner = pdm.PDMPlanner()
    cfg, k = planner.cfg, planner.cfg.num_proposal_steps
    rng = np.random.default_rng(0)
    per = 8  # candidates per scene
    route, _ = planner._route_paths(obs)
    forecasts = planner.forecast(obs, k)
    scene = np.repeat(np.arange(len(obs.maps)), per)
    st = obs.ego_state[scene]
    # candidates: constant speed and yaw rate from the current state
    speed = rng.uniform(0.0, 16.0, len(scene))[:, None] * np.ones(k)
    yaw = np.cumsum(np.full((len(scene), k), 0.1) * rng.uniform(-0.2, 0.2, len(scene))[:, None], 1)
    heading = st[:, None, S.HEADING] + yaw
    x = st[:, None, S.X] + np.cumsum(speed * np.cos(heading) * 0.1, 1)
    y = st[:, None, S.Y] + np.cumsum(speed * np.sin(heading) * 0.1, 1)
    states = np.zeros((len(scene), k, controller.NUM_STATES))
    states[..., S.X], states[..., S.Y], states[..., S.HEADING], states[..., S.VELOCITY] = x, y, heading, speed
    # arcs near each candidate's centre at its first and last step: the routes run along +x from 0
    guess, _ = controller.rear_axle_to_center(x[:, [0, -1]], y[:, [0, -1]], heading[:, [0, -1]])
    got = pdm.score_proposals(states, scene, forecasts, obs.categories, obs.maps, route, guess, cfg.scorer)
    for b in range(len(obs.maps)):
        rows = scene == b
        want = scorer.score_candidates(states[rows][..., :3], speed[rows], forecasts.map(lambda a: a[b]),
                                       obs.categories[b], obs.maps[b], obs.routes[b], cfg.scorer,
                                       ego_accel=states[rows][..., S.ACCELERATION])
        for name, value in got.components.items():  # PDM's terms (the scorer's extra ones are off in PDM_CLOSED)
            atol = 1e-3 if name == "progress" else 0.0
            np.testing.assert_allclose(value[rows], want.components[name], atol=atol, err_msg=name)
        np.testing.assert_allclose(got.q[rows], want.q, atol=1e-3)
    for name in ("no_at_fault_collision", "drivable_area", "ttc"):  # the candidates exercise each
        assert 0.0 < got.components[name].mean() < 1.0, name


def test_one_fit_tracker_stays_near_the_devkit_tracker(road) -> None:
    obs = _observation(road, [scenes()["cut_in"]])
    planner = pdm.PDMPlanner()
    plan = planner.plan(obs)
    k = planner.cfg.num_proposal_steps  # compared over the first 4 s of the 8 s plan
    fast = pdm.simulate_proposals(obs.ego_state, plan.poses, planner.cfg)[:, :k]
    devkit = dataclasses.replace(planner.cfg, refit_each_step=True)
    slow = pdm.simulate_proposals(obs.ego_state, plan.poses, devkit)[:, :k]
    assert np.hypot(*(fast[..., :2] - slow[..., :2]).reshape(-1, 2).T).max() < 0.1  # [m] over 4 s
    assert np.abs(fast[..., S.VELOCITY] - slow[..., S.VELOCITY]).max() < 0.1  # [m/s]


def test_selection_prefers_faster_ties_and_brakes_when_nothing_is_feasible() -> None:
    fraction = np.array([[0.2, 0.6, 1.0]] * 3)
    offset = np.zeros((3, 3))
    q = np.array([[0.5, 0.9, 0.9], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    no_collision = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    choice, brake = pdm.select_proposals(q, no_collision, fraction, offset)
    np.testing.assert_array_equal(choice, [2, 0, 1])  # faster tie; slowest; slowest without collision
    np.testing.assert_array_equal(brake, [False, True, False])


def test_plan_is_a_pose_now_and_eight_seconds_of_uniform_rear_axle_poses(road) -> None:
    obs = _observation(road, [scenes()["empty"]], steps=1)
    plan = pdm.PDMPlanner().plan(obs)
    assert plan.poses.shape == (1, 81, 3)
    assert plan.times_s[0] == 0.0  # the pose now, on the path (with_pose_now)
    np.testing.assert_allclose(np.diff(plan.times_s), 0.1)
    assert plan.times_s[-1] == pytest.approx(8.0)
    without = pdm.PDMPlanner(pdm.PDMConfig(pose_now=False)).plan(obs)
    np.testing.assert_allclose(without.poses, plan.poses[:, 1:])
    # the rear axle sits 1.461 m behind the box centre, which rides the lane centreline y = 0
    np.testing.assert_allclose(plan.poses[0, :, 1], 0.0, atol=1e-6)


def test_privileged_without_objects_future_warns_and_forecasts_constant_velocity(road) -> None:
    obs = _observation(road, [scenes()["cut_in"]], steps=1)
    with pytest.warns(UserWarning, match="objects_future"):
        seer = pdm.PDMPlanner(privileged=True).plan(obs)
    blind = pdm.PDMPlanner().plan(obs)
    np.testing.assert_allclose(seer.poses, blind.poses)


def test_register_adds_both_planners() -> None:
    registry: dict = {}
    pdm.register(registry)
    assert sorted(registry) == ["pdm", "pdm-privileged"]
    assert [registry[n]().privileged for n in ("pdm", "pdm-privileged")] == [False, True]
    assert registry["pdm-privileged"]().name == "pdm-privileged"


def test_logged_forecast_continues_at_constant_velocity_past_the_log() -> None:
    future = types.Trajectory.zeros((1, 2, 3))  # now and two logged steps
    future.x[0, 1] = [0.0, 1.0, 2.5]
    future.vx[0, 1] = [10.0, 12.0, 15.0]
    future.valid[0, 1] = True
    out = pdm.logged_forecast(future, 5, 0.1)
    np.testing.assert_allclose(out.x[0, 1], [1.0, 2.5, 4.0, 5.5, 7.0])  # then 15 m/s from the last step
    assert out.valid[0, 1].all() and not out.valid[0, 0].any()
    cv = pdm.constant_velocity_forecast(future.map(lambda a: a[..., 0]), 3, 0.1)
    np.testing.assert_allclose(cv.x[0, 1], [1.0, 2.0, 3.0])
